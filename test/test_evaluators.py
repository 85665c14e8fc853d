import numpy as np
import pytest

from deep_pe_ros.config import preset
from deep_pe_ros.evaluators import PairContext, available, get_evaluator
from deep_pe_ros.geometry import make_T, rotation_about
from deep_pe_ros.matching import match
from deep_pe_ros.structures import Candidates, Features


def _context(seed=0, n=600):
    """A constructed pair: the target is the source under T_true plus noise, descriptors nearly shared."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
    T_true = make_T(rotation_about([0.2, 1, 0.3], 0.6), np.array([0.3, -0.2, 0.5]))
    tgt = (xyz @ T_true[:3, :3].T + T_true[:3, 3]).astype(np.float32) + rng.normal(0, 0.005, (n, 3)).astype(
        np.float32)
    desc = np.abs(rng.normal(size=(n, 33))).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    noisy = desc + rng.normal(0, 0.02, desc.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    fs = Features(xyz, np.zeros_like(xyz), desc, 0.05)
    ft = Features(tgt, np.zeros_like(tgt), noisy, 0.05)
    cfg = preset("indoor")
    corr = match(fs, ft, max_correspondences=n, k_rel=cfg.fs_tcd_k_rel)
    # Corrupt 70 % of the matches so counting is not trivially perfect.
    bad = rng.random(len(corr)) < 0.7
    corr.Q[bad] = rng.uniform(-1.5, 1.5, (bad.sum(), 3))
    return PairContext(source=fs, target=ft, corr=corr, config=cfg), T_true


def _wrong_poses(T_true):
    out = [T_true]
    for axis, deg, shift in (([0, 0, 1], 30, 0.4), ([1, 0, 0], 90, 0.2), ([0, 1, 0], 180, 0.0),
                             ([1, 1, 0], 0.0, 0.5), ([0, 0, 1], 45, 0.3)):
        T = T_true.copy()
        T[:3, :3] = rotation_about(axis, np.deg2rad(deg)) @ T_true[:3, :3]
        T[:3, 3] += shift
        out.append(T)
    return Candidates.from_transforms(np.stack(out))


@pytest.mark.parametrize("name", ["cc", "mae", "mse", "fs_tcd"])
def test_each_evaluator_prefers_the_true_pose(name):
    ctx, T_true = _context()
    cands = _wrong_poses(T_true)
    scores = get_evaluator(name, ctx.config).score(cands, ctx).score
    assert scores.shape == (len(cands),)
    assert int(np.argmax(scores)) == 0, scores
    assert scores[0] > scores[1:].max()


def test_margin_scores_hand_computed():
    ctx, T_true = _context(n=50)
    tau = ctx.config.inlier_threshold
    cands = Candidates.from_transforms(T_true[None])
    r = np.linalg.norm(ctx.corr.P @ T_true[:3, :3].T + T_true[:3, 3] - ctx.corr.Q, axis=1)
    m = np.clip(1 - r / tau, 0, None)
    cfg = ctx.config
    assert get_evaluator("cc", cfg).score(cands, ctx).score[0] == pytest.approx((r < tau).sum())
    assert get_evaluator("mae", cfg).score(cands, ctx).score[0] == pytest.approx(m.sum(), rel=1e-4)
    assert get_evaluator("mse", cfg).score(cands, ctx).score[0] == pytest.approx((m * m).sum(), rel=1e-4)


def test_registry_and_unknown_name():
    assert {"cc", "mae", "mse", "fs_tcd", "deep_pe"} <= set(available())
    with pytest.raises(ValueError, match="unknown"):
        get_evaluator("nope", preset("indoor"))
