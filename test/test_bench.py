"""A tiny ``deep-pe bench`` run produces every table, the CSVs and the plot; broken peers are reported.

The fast tests feed hand-made records to ``write_report`` (groups, failure detection, calibration) or run
``_pair_record`` / ``run_bench`` on stand-ins for the pipeline (object success rule, manifest order).
"""

from __future__ import annotations

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest

from deep_pe_ros.geometry import make_T
from deep_pe_ros.structures import Candidates
from deep_pe_ros.tools.bench import peers as peers_mod
from deep_pe_ros.tools.bench import runner as runner_mod
from deep_pe_ros.tools.bench.report import (
    _gate,
    failure_detection,
    failure_scenes,
    groups_of,
    overlap_bin,
    write_report,
)
from deep_pe_ros.tools.bench.runner import BenchOptions, run_bench
from deep_pe_ros.tools.data import generate


@pytest.fixture(scope="module")
def tiny_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench_data")
    hi = generate("indoor", "test", 2, 0, root / "indoor_hi", bin="hi", progress=False)
    return [hi]


class _BrokenPeer:
    name = "broken"

    def __init__(self):
        raise ImportError("libbroken.so: cannot open shared object file")


@pytest.mark.slow
def test_tiny_bench_writes_every_table(tiny_sets, tmp_path, monkeypatch):
    monkeypatch.setitem(peers_mod.PEERS, "broken", _BrokenPeer)
    out = tmp_path / "out"
    opts = BenchOptions(data=[str(d) for d in tiny_sets], out=str(out), evaluators=["cc", "mae", "fs_tcd", "deep_pe"],
                        peers=["fgr", "broken"], lambdas=[0.3, 0.5], deltas=[0.2, 1.0], max_correspondences=800,
                        progress=False)
    md = run_bench(opts)
    for heading in ("Table 1 analog", "Table 2 analog", "Table 6 analog", "Table B analog", "Fig. 1b analog",
                    "correspondence quality", "Registration recall by kind and overlap bin",
                    "Failure detection: confidence and gates", "Calibration: reliability and ECE"):
        assert heading in md, heading
    assert "oracle" in md
    for name in ("rr_by_group.csv", "failure_detection.csv", "ece.csv", "reliability.csv", "reliability_indoor_hi.png"):
        assert (out / name).exists(), name
    assert "broken | unavailable (libbroken.so" in md
    for name in ("report.md", "results.csv", "records.jsonl", "rr_by_inlier_ratio.png", "rr_vs_delta.csv"):
        assert (out / name).exists(), name
    assert (out / "rr_by_inlier_ratio.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    recs = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert len(recs) == 2 and {"cc", "mae", "fs_tcd", "fgr"} <= set(recs[0]["methods"])
    # Resuming with the same options reuses every record instead of recomputing.
    before = (out / "records.jsonl").read_text()
    assert "resumed from records.jsonl" not in md
    md = run_bench(opts)
    assert (out / "records.jsonl").read_text() == before
    pair_s = sum(r["pair_wall_ms"] for r in recs) / 1e3
    assert f"(0 pairs run now; 2 resumed from records.jsonl, {pair_s:.0f} s of pair time when they ran)" in md


@pytest.mark.slow
def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="not a directory"):
        run_bench(BenchOptions(data=[str(tmp_path / "nope")], out=str(tmp_path / "o"), peers=[]))
    with pytest.raises(ValueError, match="unknown"):
        run_bench(BenchOptions(data=[str(tmp_path)], out=str(tmp_path / "o"), evaluators=["magic"], peers=[]))
    with pytest.raises(ValueError, match="unknown"):
        peers_mod.load_peers(["nope"])


# --- hand-made records -------------------------------------------------------------------------------------


def _method(success, confidence=None, failed=False, reason="", gate=None, rre=1.0, rte=0.01):
    m = {"success": success, "rre_deg": rre, "rte_m": rte, "confidence": confidence, "failed": failed,
         "reason": reason, "evaluation_ms": 1.0, "refine_ms": 1.0, "violation": None, "total_ms": 10.0,
         "success_by_delta": {"0.4": success}}
    if gate is not None:
        m["gate"] = gate
    return m


def _record(name, oracle, methods, set_name="dev", kind="object", overlap=0.5):
    return {"set": set_name, "pair": name, "kind": kind, "overlap": overlap, "voxel": 0.002, "lambda": 0.5,
            "inlier_ratio": 0.1, "num_correspondences": 100, "num_candidates": 10, "oracle": oracle,
            "oracle_in_shortlist": oracle, "timings_ms": {"features": 1.0, "matching": 1.0, "sc2pcr": 1.0},
            "methods": methods, "unavailable": {}}


def _opts(tmp_path, lambdas=(0.1, 0.5, 0.7)):
    return BenchOptions(data=[], out=str(tmp_path), peers=[], lambdas=list(lambdas), deltas=[0.4], progress=False)


# Five pairs: A, B failure scenes (no correct candidate); C a wrong choice although a correct candidate
# exists; D, E correct. deep_pe: B is flagged by the free-space gate whatever λ; D's failure is its
# confidence. cc has no confidence: its failed flag alone counts.
FIVE = [
    ("A", False, _method(False, 0.2, True, "confidence 0.200 below lambda 0.500", False), _method(False, failed=True)),
    ("B", False, _method(False, 0.8, True, "free-space violation 12.0 % above max_violation 5.0 %", True),
     _method(False)),
    ("C", True, _method(False, 0.6), _method(False, failed=True, reason="only 3 inliers (min_inliers 10)")),
    ("D", True, _method(True, 0.4, True, "confidence 0.400 below lambda 0.500", False), _method(True)),
    ("E", True, _method(True, 0.9), _method(True, failed=True, reason="free-space violation 9.0 %")),
]


def _five(**kw):
    return [_record(n, o, {"deep_pe": dp, "cc": cc}, **kw) for n, o, dp, cc in FIVE]


def test_groups_by_kind_and_overlap_bin():
    recs = [_record("o1", True, {}, overlap=0.05), _record("o2", True, {}, overlap=0.2),
            _record("o3", True, {}, overlap=0.5), _record("o4", True, {}, overlap=0.30),
            _record("k1", True, {}, kind="outdoor", overlap=0.4),
            _record("i1", True, {}, set_name="indoor_lo", kind="indoor", overlap=0.15),
            _record("i2", True, {}, set_name="indoor_lo", kind="indoor", overlap=0.35)]
    g = groups_of(recs)
    assert list(g) == ["dev/object", "dev/object < 10 %", "dev/object 10–30 %", "dev/object > 30 %",
                       "dev/outdoor", "dev/outdoor > 30 %", "indoor_lo 10–30 %", "indoor_lo > 30 %"]
    assert [r["pair"] for r in g["dev/object > 30 %"]] == ["o3", "o4"]     # 0.30 belongs to "> 30 %"
    assert [r["pair"] for r in g["dev/object"]] == ["o1", "o2", "o3", "o4"]
    assert overlap_bin(float("nan")) == "overlap unknown"


def test_report_tables_per_group(tmp_path):
    recs = _five(overlap=0.5) + [_record("L", True, {"deep_pe": _method(True, 0.9), "cc": _method(False)},
                                         overlap=0.2),
                                 _record("K", True, {"deep_pe": _method(True, 0.9), "cc": _method(True)},
                                         kind="outdoor", overlap=0.6)]
    recs[-1]["unavailable"] = {"fsv": "unavailable (no sensor model)"}
    md = write_report(recs, _opts(tmp_path), tmp_path, machine="test", wall_s=0.0)
    assert "object: 15° and 6 voxels (the 3DMatch 15° / 0.3 m rule scaled to the object's voxel; 1.2 cm at 2 mm)" in md
    assert "### Registration recall by kind and overlap bin" in md
    header = next(line for line in md.splitlines() if line.startswith("| method | dev/object RR (%)"))
    assert "dev/object 10–30 % RR (%)" in header and "dev/outdoor > 30 % RR (%)" in header
    assert "fsv | unavailable (no sensor model)" in md
    rows = {(r["group"], r["method"]): r for r in csv.DictReader((tmp_path / "rr_by_group.csv").open())}
    assert float(rows[("dev", "deep_pe")]["rr"]) == pytest.approx(100 * 4 / 7)
    assert float(rows[("dev/object > 30 %", "deep_pe")]["rr"]) == pytest.approx(40.0)
    assert float(rows[("dev/object 10–30 %", "cc")]["rr"]) == 0.0
    assert float(rows[("dev/object > 30 %", "oracle")]["rr"]) == pytest.approx(60.0)
    assert float(rows[("dev/outdoor > 30 %", "cc")]["rr"]) == 100.0
    # FSRR, RR vs δ and data tables carry the groups too.
    assert "| deep_pe | dev/object > 30 % | 2 / 2 |" in md
    assert "| deep_pe | dev/object 10–30 % | 100.0 |" in md
    fs = list(csv.DictReader((tmp_path / "fsrr.csv").open()))
    assert {r["group"] for r in fs} >= {"dev", "dev/object > 30 %", "dev/outdoor"}


def test_failure_detection_figures(tmp_path):
    recs = _five()
    d = failure_detection(recs, "deep_pe", 0.5)
    assert (d["failure_scenes_flagged"], d["failure_scenes"]) == (2, 2)
    assert (d["wrong_flagged"], d["wrong"]) == (2, 3)
    assert (d["correct_flagged"], d["correct"]) == (1, 2)
    d = failure_detection(recs, "deep_pe", 0.1)                     # only B's gate
    assert (d["failure_scenes_flagged_rate"], d["wrong_flagged_rate"], d["correct_flagged_rate"]) == (0.5, 1 / 3, 0)
    d = failure_detection(recs, "cc", None)                         # its failed flag
    assert (d["failure_scenes_flagged"], d["wrong_flagged"], d["correct_flagged"]) == (1, 2, 1)

    md = write_report(recs, _opts(tmp_path), tmp_path, machine="test", wall_s=0.0)
    assert "## Failure detection: confidence and gates" in md
    assert "### At the run's default λ = 0.5" in md
    # if calibrated: flagged A (0.2), B (gate, 0.8), D (0.4) hold 1.4 of the 2.9 expected correct answers
    assert ("| dev | deep_pe | confidence < 0.5 or gate | 100.0 % (2/2) | 66.7 % (2/3) | 50.0 % (1/2) | "
            "48.3 %; 50.0 / 66.7 %; 0.64 | 0 |") in md
    assert ("| dev | cc | failed flag (no confidence, any λ) | 50.0 % (1/2) | 66.7 % (2/3) | 50.0 % (1/2) | "
            "– | 0 |") in md
    assert "| deep_pe | dev | 2 / 3 / 2 | 50 / 33 / 0 | 100 / 67 / 50 | 100 / 100 / 50 |" in md
    assert "### Evaluators without a confidence (failed flag, independent of λ)" in md
    rows = list(csv.DictReader((tmp_path / "failure_detection.csv").open()))
    dp = {r["lambda"]: r for r in rows if r["method"] == "deep_pe" and r["group"] == "dev"}
    assert set(dp) == {"0.1", "0.5", "0.7"}
    assert float(dp["0.7"]["wrong_flagged_rate"]) == 1.0
    assert float(dp["0.5"]["correct_flagged_rate"]) == 0.5
    assert float(dp["0.5"]["false_alarms_if_calibrated_expected"]) == pytest.approx(1.4 / 2.9)
    assert float(dp["0.1"]["false_alarms_if_calibrated_expected"]) == pytest.approx(0.8 / 2.9)     # B's gate only
    cc = [r for r in rows if r["method"] == "cc" and r["group"] == "dev"]
    assert len(cc) == 1 and cc[0]["lambda"] == "" and float(cc[0]["failure_scenes_flagged_rate"]) == 0.5


def test_gate_of_records_without_gate_field():
    assert not _gate({"failed": True, "confidence": 0.3}, 0.5)          # older records: a confidence failure
    assert _gate({"failed": True, "confidence": 0.7}, 0.5)
    assert _gate({"failed": True, "confidence": 0.3, "reason": "only 2 inliers"}, 0.5)
    assert not _gate({"failed": False, "confidence": 0.3}, 0.5)


def test_calibration_table_and_plot(tmp_path):
    md = write_report(_five(), _opts(tmp_path), tmp_path, machine="test", wall_s=0.0)
    assert "## Calibration: reliability and ECE" in md
    # conf 0.2, 0.8, 0.6 wrong, 0.4, 0.9 right: |0-.2| + |0-.8| + |0-.6| + |1-.4| + |1-.9| over 5 = 0.46
    ece = {(r["group"], r["method"]): float(r["ece"]) for r in csv.DictReader((tmp_path / "ece.csv").open())}
    assert ece[("dev", "deep_pe")] == pytest.approx(0.46)
    assert ("dev", "cc") not in ece
    row = next(r for r in csv.DictReader((tmp_path / "ece.csv").open()) if r["method"] == "deep_pe")
    null_med, null_p90, p = (float(row[k]) for k in ("ece_if_calibrated_median", "ece_if_calibrated_p90", "p_value"))
    # five confidences each in its own bin: a calibrated draw's ECE is mean |y_i - c_i|, at most 0.48 here
    assert 0.0 < null_med <= null_p90 <= 0.48 and 0.0 < p < 1.0
    assert (f"| deep_pe | dev | 5 | 0.580 | 40.0 | 0.460 | {null_med:.3f} / {null_p90:.3f} | {p:.2f} | "
            "0 0 1 0 1 0 1 0 1 1 |") in md
    rel = [r for r in csv.DictReader((tmp_path / "reliability.csv").open()) if r["group"] == "dev"]
    assert len(rel) == 10 and [int(r["pairs"]) for r in rel] == [0, 0, 1, 0, 1, 0, 1, 0, 1, 1]
    assert (tmp_path / "reliability_dev.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![reliability dev](reliability_dev.png)" in md


# --- the runner on stand-ins for the pipeline ----------------------------------------------------------------


class _Corr:
    def __init__(self):
        self.P = np.zeros((4, 3))
        self.Q = np.zeros((4, 3))

    def __len__(self):
        return len(self.P)


@pytest.mark.parametrize("voxel, chosen_ok", [(0.002, False), (0.003, True)])
def test_object_success_uses_the_pair_voxel(monkeypatch, voxel, chosen_ok):
    """1 cm off passes at a 2 mm voxel (1.2 cm), 1.5 cm fails; at 3 mm (1.8 cm) both pass."""
    T_1cm, T_15mm = make_T(np.eye(3), np.array([0.010, 0, 0])), make_T(np.eye(3), np.array([0.015, 0, 0]))
    cands = Candidates.from_transforms(np.stack([T_15mm, T_1cm]))
    prep = SimpleNamespace(ctx=SimpleNamespace(corr=_Corr(), source=None, target=None), candidates=cands,
                           cc=np.array([5.0, 4.0]),
                           timings_ms={"features": 1.0, "matching": 1.0, "sc2pcr": 1.0}, num_hypotheses=0)
    monkeypatch.setattr(runner_mod, "prepare", lambda *a, **k: prep)
    monkeypatch.setattr("deep_pe_ros.visibility.from_config", lambda *a: None)
    monkeypatch.setattr(runner_mod, "refine", lambda T, *a: T)
    monkeypatch.setattr(runner_mod.icp, "refine", lambda T, *a: T)
    ev = SimpleNamespace(score=lambda c, ctx: SimpleNamespace(score=np.array([1.0, 0.0])))   # prefers 1.5 cm
    monkeypatch.setattr(runner_mod, "get_evaluator", lambda name, cfg: ev)
    res = SimpleNamespace(transform=T_15mm, confidence=0.9, failed=True, best=0, shortlist=np.array([0, 1]),
                          reason="free-space violation 7.0 % above max_violation 5.0 %", visibility=0.07, gate=True,
                          timings_ms={"evaluation": 1.0, "refine": 1.0})
    monkeypatch.setattr(runner_mod, "select", lambda *a: res)
    pair = {"kind": "object", "T": np.eye(4), "voxel": voxel, "overlap": 0.5, "name": "dragon", "sensor": {},
            "src": np.zeros((4, 3), np.float32), "tgt": np.zeros((4, 3), np.float32)}
    opts = BenchOptions(data=[], out="", evaluators=["deep_pe"], peers=[], deltas=[1.0], progress=False)
    rec = runner_mod._pair_record(pair, "dev", opts, runner_mod._Evaluators(opts), {})
    m = rec["methods"]["deep_pe"]
    assert rec["oracle"] is True                    # the 1 cm candidate is correct at either voxel
    assert m["success"] is chosen_ok and m["chosen_correct"] is chosen_ok
    assert m["success_by_delta"] == {"1.0": chosen_ok}
    assert m["gate"] is True and m["reason"].startswith("free-space")
    assert rec["voxel"] == voxel and rec["lambda"] == 0.5


def test_manifest_order_limit_and_pairs_glob(tmp_path, monkeypatch):
    d = tmp_path / "dev"
    d.mkdir()
    names = ["kitti_b", "dragon_z", "dragon_a", "kitti_a"]
    for n in names:
        np.savez(d / f"{n}.npz", src=np.zeros((3, 3)), tgt=np.zeros((3, 3)), T=np.eye(4), kind="object",
                 voxel=0.002, overlap=0.5)
    (d / "manifest.json").write_text(json.dumps({"pairs": [{"file": f"{n}.npz", "kind": "object"} for n in names]}))
    seen = []

    def fake(pair, set_name, opts, evs, peers):
        seen.append(pair["name"])
        return _record(pair["name"], True, {"cc": _method(True)}, set_name=set_name)

    monkeypatch.setattr(runner_mod, "_pair_record", fake)
    base = dict(data=[str(d)], evaluators=["cc"], peers=[], lambdas=[0.5], deltas=[0.4], progress=False)
    run_bench(BenchOptions(out=str(tmp_path / "o1"), limit=2, **base))
    assert seen == ["kitti_b", "dragon_z"]
    seen.clear()
    md = run_bench(BenchOptions(out=str(tmp_path / "o2"), pairs="dragon_*", **base))
    assert seen == ["dragon_z", "dragon_a"] and "Pairs: dev 2." in md
    with pytest.raises(ValueError, match="no pair file matches"):
        run_bench(BenchOptions(out=str(tmp_path / "o3"), pairs="bunny_*", **base))


def test_extra_row_head_per_preset():
    """An extra row can name weights and a trust head per preset (mixed indoor / outdoor sets)."""
    def h(spec, name):
        return runner_mod.for_preset(spec, name, "auto")

    assert h("indoor:a.json,outdoor:b.json", "outdoor") == "b.json"
    assert h("indoor:a.json,outdoor:b.json", "indoor") == "a.json"
    assert h("indoor:a.json", "object") == "auto"                  # unnamed preset: its shipped head
    assert h("none", "indoor") == "none" and h("x.trust.json", "outdoor") == "x.trust.json" and h("", "indoor") == ""
    assert runner_mod.for_preset("object:ft.pt", "outdoor", "") == ""   # weights: unnamed preset = shipped


def test_resume_signature_follows_the_models(tmp_path):
    """Records made with another head or weights file are not resumed as if they were this run's."""
    head = tmp_path / "h.trust.json"
    head.write_text("{}")
    opts = BenchOptions(data=[], out=str(tmp_path), extra_weights={"x": f"@object:{head}"})
    a = opts.signature()
    assert opts.signature() == a
    head.write_text('{"refitted": true}')
    assert opts.signature() != a
    assert BenchOptions(data=[], out=str(tmp_path)).signature() != a


def test_resume_digest_counts_the_descriptor_when_a_run_matches_with_it(tmp_path):
    """The outdoor preset matches with the learned descriptor: a default run depends on its weights file."""
    digest = {f: BenchOptions(data=[], out=str(tmp_path), features=f).models_digest()
              for f in (None, "fpfh", "learned")}
    assert digest[None] == digest["learned"] != digest["fpfh"]


def test_a_pair_that_the_final_icp_registers_without_a_correct_candidate_is_a_correct_answer(tmp_path):
    """No correct candidate, but a correct published pose: flagging it would be a false alarm."""
    rescued = _record("F", False, {"deep_pe": _method(True, 0.9), "cc": _method(True)})
    recs = _five() + [rescued]
    d = failure_detection(recs, "deep_pe", 0.5)
    assert (d["failure_scenes_flagged"], d["failure_scenes"]) == (2, 2)     # A and B, as without F
    assert (d["correct_flagged"], d["correct"], d["rescued"]) == (1, 3, 1)
    assert failure_scenes(recs, np.array([False, False, False, True, True, True])).tolist() == \
        [True, True, False, False, False, False]
    md = write_report(recs, _opts(tmp_path), tmp_path, machine="test", wall_s=0.0)
    row = next(line for line in md.splitlines() if line.startswith("| dev | deep_pe | confidence < 0.5 or gate |"))
    assert row.startswith("| dev | deep_pe | confidence < 0.5 or gate | 100.0 % (2/2) | 66.7 % (2/3) | 33.3 % (1/3) | ")
    assert row.endswith(" | 1 |")                    # the rescued pair, after the false alarms if calibrated
    fs = [r for r in csv.DictReader((tmp_path / "fsrr.csv").open())
          if r["method"] == "deep_pe" and r["group"] == "dev" and r["lambda"] == "0.5"]
    assert fs[0]["failure_scenes"] == "2" and float(fs[0]["fsrr"]) == 0.5     # B is flagged by its gate only
