"""benchmarks/trust/fit_visibility.py: fits the free-space stage on generated pairs, refuses real data."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from deep_pe_ros.confidence import TrustHead
from deep_pe_ros.data.generate import generate
from deep_pe_ros.model.weights import WEIGHTS_DIR

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks" / "trust"))
import fit_visibility  # noqa: E402


def test_fit_visibility_writes_a_signed_stage_and_caches_rows(tmp_path, one_torch_thread):
    data = generate("indoor", "val", 3, 50, tmp_path / "val" / "indoor_hi", bin="hi", progress=False)
    head = tmp_path / "h.trust.json"
    shutil.copy(WEIGHTS_DIR / "deep_pe_indoor.trust.json", head)
    args = ["--weights", str(WEIGHTS_DIR / "deep_pe_indoor.pt"), "--head", str(head), "--passes", "2",
            "--cache", str(tmp_path / "rows.jsonl"), str(data)]
    assert fit_visibility.main(args) == 0
    h = TrustHead.load(head)
    assert h.vis_w is not None and h.vis_w[0] >= 0 and h.vis_w[1] <= 0
    assert [p["pass"] for p in h.meta["visibility"]["passes"]] == [1, 2]
    rows = (tmp_path / "rows.pass1.jsonl").read_text().splitlines()
    assert len(rows) == 3 and (tmp_path / "rows.pass2.jsonl").exists()
    assert fit_visibility.main(args) == 0                         # from the cache: no new rows
    assert len((tmp_path / "rows.pass1.jsonl").read_text().splitlines()) == 3


def test_fit_visibility_refuses_real_data(tmp_path):
    real = tmp_path / "real" / "dev"
    real.mkdir(parents=True)
    with pytest.raises(SystemExit, match="real data"):
        fit_visibility.main(["--weights", "w.pt", "--head", "h.json", "--cache", str(tmp_path / "c.jsonl"), str(real)])
