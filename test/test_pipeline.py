import numpy as np
import pytest

from deep_pe_ros.clouds import CloudError
from deep_pe_ros.config import ConfigError, preset
from deep_pe_ros.evaluators import get_evaluator
from deep_pe_ros.metrics import pose_errors
from deep_pe_ros.pipeline import Pipeline, prepare, select, shortlist
from deep_pe_ros.structures import Cloud


def test_real_pair_registers_with_cc(real_pair):
    res = Pipeline(preset("indoor", evaluator="cc")).register(Cloud(real_pair["src"]), Cloud(real_pair["tgt"]))
    rre, rte = pose_errors(res.transform, real_pair["T"])
    assert rre < 15 and rte < 0.3
    assert not res.failed and res.confidence is None
    assert len(res.candidates) == res.num_correspondences // 5
    assert set(res.timings_ms) >= {"features", "matching", "sc2pcr", "evaluation", "refine", "total"}


def test_every_evaluator_shares_the_candidates(real_pair):
    cfg = preset("indoor")
    prep = prepare(real_pair["src"], real_pair["tgt"], cfg, need_knn=True)
    for name in ("cc", "mae", "mse", "fs_tcd"):
        res = select(prep, get_evaluator(name, cfg), cfg)
        assert res.candidates is prep.candidates
        rre, rte = pose_errors(res.transform, real_pair["T"])
        assert rre < 15 and rte < 0.3, name


def test_delta_shortlist():
    cfg = preset("indoor", delta=0.4)
    cc = np.array([5, 9, 1, 9, 3, 0, 7, 2, 8, 4], float)
    sl = shortlist(cc, cfg)
    assert list(sl) == [1, 3, 8, 6]                  # ⌈0.4·10⌉ = 4, ties keep the earlier
    assert list(shortlist(np.append(cc, 0.0), cfg, num_hypotheses=1))[-1] == 10


def test_hypothesis_is_scored(real_pair):
    pipe = Pipeline(preset("indoor", evaluator="cc"))
    score_true, _, res = pipe.verify(real_pair["src"], real_pair["tgt"], real_pair["T"])
    bad = real_pair["T"].copy()
    bad[:3, 3] += 1.0
    score_bad, _, _ = pipe.verify(real_pair["src"], real_pair["tgt"], bad)
    assert score_true > score_bad
    assert score_true >= 0.8 * res.scores.max()


def test_bad_inputs_raise_clear_errors():
    pipe = Pipeline(preset("indoor", evaluator="cc"))
    with pytest.raises(CloudError, match="no finite points"):
        pipe.register(np.full((10, 3), np.nan), np.zeros((10, 3)))
    flat = np.zeros((100, 3))
    flat[:, 0] = np.linspace(0, 1, 100)
    with pytest.raises(CloudError, match="degenerate"):
        pipe.register(flat, flat)


def test_no_overlap_pair_fails_cleanly():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (3000, 3))
    b = rng.uniform(0, 1, (3000, 3)) * [1, 1, 0.01]
    res = Pipeline(preset("indoor", evaluator="cc", min_inliers=200)).register(a, b)
    assert res.failed and res.reason


def test_config_validation_and_scaling():
    with pytest.raises(ConfigError, match="delta"):
        preset("indoor", delta=0.0)
    with pytest.raises(ConfigError, match="evaluator"):
        preset("indoor", evaluator="magic")
    with pytest.raises(ConfigError, match="not a parameter"):
        preset("indoor", nonsense=1)
    small = preset("indoor", voxel_size=0.002)
    assert small.d_thr == pytest.approx(0.004) and small.t == pytest.approx(0.004)
    assert preset("outdoor").inlier_threshold == pytest.approx(0.6)
    assert preset("outdoor").refine_threshold == pytest.approx(1.2)
    assert preset("indoor", inlier_threshold_m=0.07).inlier_threshold == pytest.approx(0.07)


def test_preset_files_match_their_presets_where_both_set_a_value():
    """A launch file and the library preset it names agree on the matching and candidate settings (the
    outdoor preset's 5000 correspondences and learned descriptor, the others' 2500 and FPFH).
    """
    from pathlib import Path

    import yaml

    for name in ("indoor", "outdoor", "object"):
        path = Path(__file__).resolve().parents[1] / "launch_configs" / f"{name}.yaml"
        values = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
        cfg = preset(values["config"])
        for key in ("max_correspondences", "features", "candidate_sources", "delta", "shortlist_prescore",
                    "shortlist_raw_top", "k", "blas_threads"):
            assert values[key] == getattr(cfg, key), (name, key)
    assert preset("outdoor").max_correspondences == 5000 and preset("indoor").max_correspondences == 2500
    assert (preset("outdoor").shortlist_raw_top, preset("indoor").shortlist_raw_top,
            preset("object").shortlist_raw_top) == (5, 0, 0)


def test_unchanged_target_is_described_once(real_pair, one_torch_thread):
    """Keyframe / latched-map use: the second pair against the same target reuses its keypoints, FPFH,
    Deep-PE features and range image, and registers exactly as a fresh pipeline would.
    """
    from deep_pe_ros.pipeline import Pipeline
    from deep_pe_ros.structures import Cloud

    cfg = preset("indoor")
    pipe = Pipeline(cfg, warmup=False)
    tgt = Cloud(real_pair["tgt"], frame="map")
    first = pipe.register(real_pair["src"], tgt)
    src2 = real_pair["src"][::2]
    second = pipe.register(src2, tgt)
    assert not first.target_reused and second.target_reused and pipe.target_reuses == 1
    # Deep-PE's neighbour grid over the target's fine points and its target-side encodings too
    assert pipe.evaluator.target_state_reuses == 1
    fresh = Pipeline(cfg, warmup=False).register(src2, tgt)
    assert np.allclose(second.transform, fresh.transform, atol=1e-6)
    assert second.confidence == pytest.approx(fresh.confidence, abs=1e-6)
    assert np.array_equal(second.confidences, fresh.confidences)          # every candidate, bit for bit
    # another target (or the same points in another frame) is described anew
    third = pipe.register(src2, Cloud(real_pair["tgt"], frame="other"))
    assert not third.target_reused and pipe.target_reuses == 1 and pipe.evaluator.target_state_reuses == 1
    # the same target with another k: its keypoints are reused, Deep-PE's grid and encodings are not
    pipe.config = cfg.replace(k=8)
    fourth = pipe.register(src2, Cloud(real_pair["tgt"], frame="other"))
    assert fourth.target_reused and pipe.evaluator.target_state_reuses == 1
    assert np.array_equal(fourth.confidences, Pipeline(cfg.replace(k=8), warmup=False).register(
        src2, Cloud(real_pair["tgt"], frame="other")).confidences)
