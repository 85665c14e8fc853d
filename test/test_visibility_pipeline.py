"""Free-space reasoning end to end on generated pairs: pair-file sensors, fsv in the pipeline, CLI, bench."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from deep_pe_ros import visibility as vis
from deep_pe_ros.config import preset
from deep_pe_ros.geometry import make_T, rotation_about
from deep_pe_ros.pipeline import Pipeline, prepare
from deep_pe_ros.structures import Cloud
from deep_pe_ros.tools.data import load_pair
from deep_pe_ros.tools.data.generate import generate

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    root = tmp_path_factory.mktemp("vis")
    indoor = generate("indoor", "test", 4, 0, root / "indoor", bin="hi", progress=False)
    outdoor = generate("outdoor", "test", 1, 0, root / "outdoor", progress=False)
    return {"indoor": sorted(indoor.glob("pair_*.npz")), "outdoor": sorted(outdoor.glob("pair_*.npz"))}


def _prepared(path):
    p = load_pair(path)
    cfg = preset(p["kind"], voxel_size=p["voxel"] if np.isfinite(p["voxel"]) else None)
    prep = prepare(Cloud(p["src"], sensor=p["sensor"]), Cloud(p["tgt"], sensor=p["sensor"]), cfg)
    return p, cfg, prep


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
def test_true_pose_barely_violates_and_a_wrong_one_does(pairs, kind):
    p, cfg, prep = _prepared(pairs[kind][0])
    pv = vis.from_config(prep.ctx, cfg)
    assert pv is not None and pv.symmetric
    T = p["T"]
    true = pv.statistics(T[None, :3, :3], T[None, :3, 3], cfg.visibility_margin)
    assert true.violation[0] < 0.005 and true.agreement[0] > 0.1
    # Turn the source 30° about the target sensor's vertical axis (y down for the camera, z up for the LiDAR).
    axis = np.array([0.0, 1.0, 0.0]) if kind == "indoor" else np.array([0.0, 0.0, 1.0])
    wrong = make_T(rotation_about(axis, np.deg2rad(30.0)), np.zeros(3)) @ T
    bad = pv.statistics(wrong[None, :3, :3], wrong[None, :3, 3], cfg.visibility_margin)
    assert bad.violation[0] > 10 * max(true.violation[0], 1e-3)


def test_fsv_registers_a_generated_pair_and_reports_the_violation(pairs):
    from deep_pe_ros.metrics import is_success

    p, cfg, _ = _prepared(pairs["indoor"][2])   # (the first two have no correct candidate at all)
    res = Pipeline(cfg.replace(evaluator="fsv"), warmup=False).register(
        Cloud(p["src"], sensor=p["sensor"]), Cloud(p["tgt"], sensor=p["sensor"]))
    assert bool(is_success(res.transform, p["T"], "indoor"))
    assert res.visibility is not None and res.visibility < 0.01
    assert "evaluation.range_images" in res.timings_ms


def test_max_violation_fails_a_violating_pose(pairs):
    """Verification of a hypothesis 30° off: fsv still picks the truth, and the gate flags nothing at the
    true pose; forcing the hypothesis as the only candidate gets it failed by max_violation.
    """
    from deep_pe_ros.pipeline import select
    from deep_pe_ros.structures import Candidates

    p, cfg, prep = _prepared(pairs["indoor"][0])
    wrong = make_T(rotation_about(np.array([0.0, 1.0, 0.0]), np.deg2rad(30.0)), np.zeros(3)) @ p["T"]
    prep.candidates = Candidates.from_transforms(wrong[None])
    prep.cc = np.array([100.0])
    from deep_pe_ros.evaluators import get_evaluator

    gated = cfg.replace(evaluator="cc", max_violation=0.02, refine_iters=0, min_inliers=0)
    res = select(prep, get_evaluator("cc", gated), gated)
    assert res.failed and "free-space violation" in res.reason and res.visibility > 0.02
    off = gated.replace(max_violation=0.0)
    assert not select(prep, get_evaluator("cc", off), off).failed
    assert res.gate and not select(prep, get_evaluator("cc", off), off).gate

    # With a confidence below λ the reason is the confidence, but the gate is still judged: at a
    # lower λ the same pose would fail by free space (what the benchmark's failure tables need).
    from deep_pe_ros.evaluators import Evaluator
    from deep_pe_ros.structures import Scores

    class Unsure(Evaluator):
        name, has_confidence = "unsure", True

        def score(self, candidates, ctx):
            return Scores(score=np.full(len(candidates), 0.1), confidence=np.full(len(candidates), 0.1))

    low = select(prep, Unsure(gated), gated)
    assert low.failed and low.reason.startswith("confidence") and low.gate
    assert not select(prep, Unsure(off), off).gate


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "deep_pe_ros.tools.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_cli_fsv_with_pair_file_sensor_and_refusal_without(pairs):
    f = str(pairs["indoor"][3])
    T = load_pair(f)["T"]
    # λ 0: the node's λ on the inlier-fraction proxy stays out of this test of the free-space gate
    out = _cli("register", f + ":src", f + ":tgt", "--evaluator", "fsv", "--json", "--lambda", "0")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert np.allclose(np.array(res["transform"])[:3, 3], T[:3, 3], atol=0.3)
    assert 0.0 <= res["violation"] < 0.05
    bad = _cli("register", f + ":src", f + ":tgt", "--evaluator", "fsv", "--sensor-model", "none")
    assert bad.returncode == 2 and "needs a sensor model" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = _cli("register", f + ":src", f + ":tgt", "--evaluator", "fsv", "--sensor-model", "pinhole")
    assert bad.returncode == 2 and "sensor_model" in bad.stderr and "Traceback" not in bad.stderr
    cfg_sensor = _cli("register", f + ":src", f + ":tgt", "--evaluator", "fsv", "--json", "--sensor-model", "pinhole",
                      "--sensor-width", "160", "--sensor-height", "120", "--sensor-hfov-deg", "60",
                      "--sensor-vfov-deg", "45", "--sensor-max-range", "4.5", "--lambda", "0")
    assert cfg_sensor.returncode == 0, cfg_sensor.stderr
    assert json.loads(cfg_sensor.stdout)["violation"] == pytest.approx(res["violation"], abs=1e-6)


def test_bench_fsv_row_and_unavailable_without_sensor(pairs, tmp_path):
    from deep_pe_ros.tools.bench.runner import BenchOptions, run_bench

    d = tmp_path / "set"
    d.mkdir()
    for i, src in enumerate(pairs["indoor"]):
        z = dict(np.load(src, allow_pickle=False))
        if i == 1:
            z.pop("sensor")                        # a pair that does not know its sensor
        np.savez(d / src.name, **z)
    md = run_bench(BenchOptions(data=[str(d)], out=str(tmp_path / "out"), evaluators=["cc", "fsv"], peers=[],
                                deltas=[0.4], lambdas=[0.5], progress=False))
    recs = [json.loads(line) for line in (tmp_path / "out" / "records.jsonl").read_text().splitlines()]
    assert "fsv" in recs[0]["methods"] and recs[0]["methods"]["fsv"]["violation"] is not None
    assert "fsv" in recs[1]["unavailable"] and "no sensor model" in recs[1]["unavailable"]["fsv"]
    assert "fsv" in md and "max_violation gate" in md
    assert (tmp_path / "out" / "violation_of_chosen_pose.png").exists()


def test_shipped_visibility_weights_use_the_pair_sensor(pairs):
    import torch

    from deep_pe_ros.metrics import is_success
    from deep_pe_ros.model.weights import WEIGHTS_DIR

    path = WEIGHTS_DIR / "deep_pe_indoor_visibility.pt"
    p, cfg, prep = _prepared(pairs["indoor"][2])
    vcfg = cfg.replace(evaluator="deep_pe", weights=str(path))
    pipe = Pipeline(vcfg, warmup=False)
    assert pipe.evaluator.arch.visibility
    res = pipe.register(Cloud(p["src"], sensor=p["sensor"]), Cloud(p["tgt"], sensor=p["sensor"]))
    assert bool(is_success(res.transform, p["T"], "indoor")) and not res.failed
    geom, _ = pipe.evaluator.prepare(prep.ctx)
    assert geom.vis is not None and geom.vis.source_image is not None      # both range images (symmetric)
    T = torch.as_tensor(p["T"], dtype=torch.float32)
    f = pipe.evaluator.model.visibility_features(geom, T[None, :3, :3], T[None, :3, 3])
    assert float(f[0, 2]) > 0.05                    # source coarse points observable in the target image
    assert float(f[0, 0]) < 0.2                     # and barely violating at the true pose


class _FreeSpaceJudge:
    """A stand-in evaluator: confidences as given, and a free-space stage that punishes violation."""

    name = "judge"
    has_confidence = True
    has_free_space_stage = True

    def __init__(self, conf):
        self.conf = np.asarray(conf, np.float64)

    def score(self, candidates, ctx):
        from deep_pe_ros.structures import Scores

        return Scores(score=self.conf.copy(), confidence=self.conf.copy())

    def chosen_confidence(self, confidence, violation):
        return confidence if violation is None else max(0.0, confidence - 10.0 * violation)


@pytest.mark.parametrize("rerank", [1, 2])
def test_free_space_rerank_prefers_the_less_confident_pose_that_does_not_violate(pairs, rerank):
    """The head's favourite (30° off: it would have been seen in free space) loses to the second one
    (the true pose) when the two most confident are tested; with free_space_rerank 1 it wins.
    """
    from deep_pe_ros.pipeline import Prepared, select
    from deep_pe_ros.structures import Candidates

    p, cfg, prep = _prepared(pairs["indoor"][0])
    T = p["T"]
    wrong = make_T(rotation_about(np.array([0.0, 1.0, 0.0]), np.deg2rad(30.0)), np.zeros(3)) @ T
    cands = Candidates.from_transforms(np.stack([wrong, T]))
    two = Prepared(ctx=prep.ctx, candidates=cands, cc=np.array([20.0, 10.0]), timings_ms={})
    cfg = cfg.replace(delta=1.0, free_space_rerank=rerank)
    res = select(two, _FreeSpaceJudge([0.9, 0.8]), cfg)
    if rerank == 1:
        assert res.best == 0 and res.visibility > 0.05 and res.confidence < 0.5
    else:
        assert res.best == 1 and res.visibility < 0.005 and res.confidence == pytest.approx(0.8, abs=0.05)


def test_violation_and_confidence_are_those_of_the_published_pose(pairs):
    """The free-space test judges the pose after the final ICP (what is published), not the one before."""
    from deep_pe_ros import icp, sc2pcr
    from deep_pe_ros.pipeline import Prepared, select
    from deep_pe_ros.structures import Candidates

    p, cfg, prep = _prepared(pairs["indoor"][0])
    wrong = make_T(rotation_about(np.array([0.0, 1.0, 0.0]), np.deg2rad(12.0)), np.zeros(3)) @ p["T"]
    one = Prepared(ctx=prep.ctx, candidates=Candidates.from_transforms(wrong[None]), cc=np.array([10.0]),
                   timings_ms={})
    cfg = cfg.replace(delta=1.0, free_space_rerank=1)
    pv = vis.from_config(prep.ctx, cfg)

    def violation(T):
        return float(pv.statistics(T[None, :3, :3], T[None, :3, 3], cfg.visibility_margin).violation[0])

    before = sc2pcr.refine(wrong, prep.ctx.corr.P, prep.ctx.corr.Q, cfg.refine_threshold, cfg.refine_iters)
    after = icp.refine_pair(before, prep.ctx, cfg)
    assert abs(violation(after) - violation(before)) > 1e-3          # ICP moved it enough to tell them apart
    judge = _FreeSpaceJudge([0.9])
    res = select(one, judge, cfg)
    np.testing.assert_allclose(res.transform, after)
    assert res.visibility == pytest.approx(violation(after))
    assert res.confidence == pytest.approx(judge.chosen_confidence(0.9, violation(after)))
    off = select(one, judge, cfg.replace(icp_iters=0))
    assert off.visibility == pytest.approx(violation(before))
