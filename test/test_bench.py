"""A tiny ``deep-pe bench`` run produces every table, the CSVs and the plot; broken peers are reported."""

from __future__ import annotations

import json

import pytest

from deep_pe_ros.bench import peers as peers_mod
from deep_pe_ros.bench.runner import BenchOptions, run_bench
from deep_pe_ros.data import generate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench_data")
    hi = generate("indoor", "test", 2, 0, root / "indoor_hi", bin="hi", progress=False)
    return [hi]


class _BrokenPeer:
    name = "broken"

    def __init__(self):
        raise ImportError("libbroken.so: cannot open shared object file")


def test_tiny_bench_writes_every_table(tiny_sets, tmp_path, monkeypatch):
    monkeypatch.setitem(peers_mod.PEERS, "broken", _BrokenPeer)
    out = tmp_path / "out"
    opts = BenchOptions(data=[str(d) for d in tiny_sets], out=str(out), evaluators=["cc", "mae", "fs_tcd", "deep_pe"],
                        peers=["fgr", "broken"], lambdas=[0.3, 0.5], deltas=[0.2, 1.0], max_correspondences=800,
                        progress=False)
    md = run_bench(opts)
    for heading in ("Table 1 analog", "Table 2 analog", "Table 6 analog", "Table B analog", "Fig. 1b analog",
                    "correspondence quality"):
        assert heading in md, heading
    assert "oracle" in md
    assert "broken | unavailable (libbroken.so" in md
    for name in ("report.md", "results.csv", "records.jsonl", "rr_by_inlier_ratio.png", "rr_vs_delta.csv"):
        assert (out / name).exists(), name
    assert (out / "rr_by_inlier_ratio.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    recs = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert len(recs) == 2 and {"cc", "mae", "fs_tcd", "fgr"} <= set(recs[0]["methods"])
    # Resuming with the same options reuses every record instead of recomputing.
    before = (out / "records.jsonl").read_text()
    run_bench(opts)
    assert (out / "records.jsonl").read_text() == before


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="not a directory"):
        run_bench(BenchOptions(data=[str(tmp_path / "nope")], out=str(tmp_path / "o"), peers=[]))
    with pytest.raises(ValueError, match="unknown"):
        run_bench(BenchOptions(data=[str(tmp_path)], out=str(tmp_path / "o"), evaluators=["magic"], peers=[]))
    with pytest.raises(ValueError, match="unknown"):
        peers_mod.load_peers(["nope"])
