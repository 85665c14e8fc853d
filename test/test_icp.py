"""The final point-to-plane ICP: it tightens a pose that is close, leaves a hopeless one alone, and is
the last step of every registration (and of the benchmark's δ sweep) unless ``icp_iters`` is 0.
"""

import numpy as np
import pytest

from deep_pe_ros import features as feat
from deep_pe_ros import icp
from deep_pe_ros.config import ConfigError, preset
from deep_pe_ros.evaluators import get_evaluator
from deep_pe_ros.geometry import make_T, rotation_about
from deep_pe_ros.metrics import pose_errors
from deep_pe_ros.pipeline import prepare, select


def _box_corner(n: int = 6000, seed: int = 0) -> np.ndarray:
    """Three orthogonal walls and a bump: every translation and rotation is observable by point-to-plane."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 2.0, (n, 2))
    third = n // 3
    pts = np.zeros((n, 3))
    pts[:third, :2] = u[:third]
    pts[third:2 * third, [0, 2]] = u[third:2 * third]
    pts[2 * third:, 1:] = u[2 * third:]
    bump = np.linalg.norm(pts[:third, :2] - 1.0, axis=1) < 0.4
    pts[:third][bump, 2] += 0.1 * np.cos(np.linalg.norm(pts[:third][bump, :2] - 1.0, axis=1) * np.pi / 0.8)
    return pts + rng.normal(0.0, 0.002, pts.shape)


@pytest.fixture(scope="module")
def keypoints():
    cfg = preset("indoor")
    pts = _box_corner()
    T_gt = make_T(rotation_about(np.array([0.3, 1.0, 0.2]), np.radians(20)), np.array([0.4, -0.2, 0.3]))
    moved = pts @ T_gt[:3, :3].T + T_gt[:3, 3]
    src = feat.from_config(pts, cfg, viewpoint=(1.0, 1.0, 1.0))
    tgt = feat.from_config(moved, cfg, viewpoint=tuple(T_gt[:3, :3] @ np.ones(3) + T_gt[:3, 3]))
    return cfg, src, tgt, T_gt


def test_icp_tightens_a_close_pose(keypoints):
    cfg, src, tgt, T_gt = keypoints
    off = make_T(rotation_about(np.array([1.0, 0.0, 1.0]), np.radians(1.5)), np.array([0.02, -0.015, 0.01]))
    T0 = off @ T_gt
    rre0, rte0 = pose_errors(T0, T_gt)
    T = icp.refine(T0, src, tgt, cfg.icp_distance, cfg.icp_iters)
    rre, rte = pose_errors(T, T_gt)
    assert rre < 0.25 * rre0 and rte < 0.25 * rte0, (rre0, rte0, rre, rte)


def test_icp_is_reproducible_bit_for_bit_and_leaves_the_thread_limit_alone(keypoints):
    """Open3D's multi-threaded ICP sums in a scheduling-dependent order (poses ~1e-15 apart run to run);
    a registration must not depend on that, so the ICP runs on one thread and restores the limit.
    """
    import open3d as o3d

    cfg, src, tgt, T_gt = keypoints
    T0 = make_T(rotation_about(np.array([0.0, 1.0, 1.0]), np.radians(2.0)), np.array([0.03, 0.0, -0.02])) @ T_gt
    before = o3d.utility.get_max_threads()
    runs = {icp.refine(T0, src, tgt, cfg.icp_distance, cfg.icp_iters).tobytes() for _ in range(8)}
    assert len(runs) == 1
    assert o3d.utility.get_max_threads() == before


def test_icp_off_or_out_of_reach_returns_the_pose_unchanged(keypoints):
    cfg, src, tgt, T_gt = keypoints
    T0 = make_T(np.eye(3), np.array([0.01, 0.0, 0.0])) @ T_gt
    assert np.array_equal(icp.refine(T0, src, tgt, cfg.icp_distance, 0), T0)
    far = make_T(np.eye(3), np.array([50.0, 0.0, 0.0])) @ T_gt          # no keypoint within one voxel
    assert np.array_equal(icp.refine(far, src, tgt, cfg.icp_distance, 20), far)


def test_the_pipeline_ends_with_icp_and_icp_iters_0_turns_it_off(real_pair):
    cfg = preset("indoor", evaluator="cc")
    prep = prepare(real_pair["src"], real_pair["tgt"], cfg)
    ev = get_evaluator("cc", cfg)
    with_icp = select(prep, ev, cfg)
    without = select(prep, ev, cfg.replace(icp_iters=0))
    assert with_icp.best == without.best                   # the same candidate is chosen ...
    expected = icp.refine(without.transform, prep.ctx.source, prep.ctx.target, cfg.icp_distance, cfg.icp_iters)
    np.testing.assert_array_equal(with_icp.transform, expected)          # ... and ICP is its last step
    assert not np.allclose(with_icp.transform, without.transform)
    for res in (with_icp, without):
        rre, rte = pose_errors(res.transform, real_pair["T"])
        assert rre < 15 and rte < 0.3


def test_icp_parameters_are_validated():
    with pytest.raises(ConfigError, match="icp_iters"):
        preset("indoor", icp_iters=-1)
    with pytest.raises(ConfigError, match="icp_factor"):
        preset("indoor", icp_factor=0.0)
    assert preset("indoor").icp_distance == pytest.approx(0.05)
    assert preset("outdoor", icp_distance_m=0.5).icp_distance == 0.5


def test_icp_returns_a_pose_the_caller_owns(keypoints):
    """Open3D hands its matrix back read-only; the published pose must be an ordinary array."""
    cfg, src, tgt, T_gt = keypoints
    T0 = make_T(rotation_about(np.array([1.0, 0.0, 0.0]), np.radians(1.0)), np.array([0.01, 0.0, 0.0])) @ T_gt
    T = icp.refine(T0, src, tgt, cfg.icp_distance, cfg.icp_iters)
    assert not np.array_equal(T, T0) and T.flags.writeable and T.flags.owndata
