"""Covariance of the final ICP pose (deep_pe_ros/covariance.py): degenerate and well-posed scenes, noise,
frame consistency, Monte Carlo against Open3D's ICP, the GTSAM conversion, and the pipeline's Result.

The scenes are planes sampled on a jittered grid at the keypoint spacing with exact normals (a little
tilt noise, as normal estimation has), so every test is deterministic and needs no FPFH.
"""

from __future__ import annotations

import numpy as np
import pytest

from deep_pe_ros import covariance as C
from deep_pe_ros.geometry import invert, make_T, rotation_about, transform_points
from deep_pe_ros.structures import Features

VOXEL = 0.05
DIST = 1.5 * VOXEL
T_TRUE = make_T(rotation_about([0.2, -0.3, 1.0], np.deg2rad(12.0)), [0.4, -0.2, 0.1])   # source -> target


def _plane(rng, origin, u, v, normal, h=VOXEL):
    """Points on origin + a·u + b·v (|u|, |v| = extents) on a jittered grid of spacing ``h``; their normal."""
    u, v = np.asarray(u, float), np.asarray(v, float)
    na, nb = max(int(np.linalg.norm(u) / h), 1), max(int(np.linalg.norm(v) / h), 1)
    a, b = np.meshgrid((np.arange(na) + 0.5) / na, (np.arange(nb) + 0.5) / nb, indexing="ij")
    a = a.ravel() + rng.uniform(-0.4, 0.4, a.size) / na
    b = b.ravel() + rng.uniform(-0.4, 0.4, b.size) / nb
    pts = np.asarray(origin, float) + a[:, None] * u + b[:, None] * v
    return pts, np.tile(np.asarray(normal, float) / np.linalg.norm(normal), (len(pts), 1))


def corridor(rng, length=20.0, end_wall=False):
    """Two parallel walls (y = ±1) and a floor, long along x; optionally a wall closing one end."""
    parts = [_plane(rng, [0, -1, 0], [length, 0, 0], [0, 0, 2.5], [0, 1, 0]),
             _plane(rng, [0, 1, 0], [length, 0, 0], [0, 0, 2.5], [0, -1, 0]),
             _plane(rng, [0, -1, 0], [length, 0, 0], [0, 2, 0], [0, 0, 1])]
    if end_wall:
        parts.append(_plane(rng, [length, -1, 0], [0, 2, 0], [0, 0, 2.5], [-1, 0, 0]))
    return parts


def room(rng, size=(4.0, 3.0, 2.5)):
    """A closed box: every translation and rotation is constrained."""
    X, Y, Z = size
    return [_plane(rng, [0, 0, 0], [X, 0, 0], [0, Y, 0], [0, 0, 1]),
            _plane(rng, [0, 0, Z], [X, 0, 0], [0, Y, 0], [0, 0, -1]),
            _plane(rng, [0, 0, 0], [X, 0, 0], [0, 0, Z], [0, 1, 0]),
            _plane(rng, [0, Y, 0], [X, 0, 0], [0, 0, Z], [0, -1, 0]),
            _plane(rng, [0, 0, 0], [0, Y, 0], [0, 0, Z], [1, 0, 0]),
            _plane(rng, [X, 0, 0], [0, Y, 0], [0, 0, Z], [-1, 0, 0])]


def _features(parts, rng, noise, tilt_deg=1.0, T=None):
    """Keypoints of ``parts`` (world = target frame) with Gaussian noise, expressed in the frame that T maps
    into the world (source frame for T = T_TRUE, target frame for T = I); normals tilted by ``tilt_deg``.
    """
    xyz = np.concatenate([p for p, _ in parts])
    n = np.concatenate([q for _, q in parts])
    xyz = xyz + rng.normal(scale=noise, size=xyz.shape)
    n = n + rng.normal(scale=np.deg2rad(tilt_deg), size=n.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    inv = np.eye(4) if T is None else invert(T)
    return Features(xyz=transform_points(inv, xyz).astype(np.float32), normals=(n @ inv[:3, :3].T).astype(np.float32),
                    fpfh=np.zeros((len(xyz), 33), np.float32), voxel_size=VOXEL)


def _pair(scene, seed, noise=0.003, **kw):
    """(source, target) Features of ``scene``: two independent samplings, the source in the frame of T_TRUE."""
    rng = np.random.default_rng(seed)
    tgt = _features(scene(np.random.default_rng(seed + 1000), **kw), rng, noise)
    src = _features(scene(np.random.default_rng(seed + 2000), **kw), rng, noise, T=T_TRUE)
    return src, tgt


def _assert_spd(cov):
    assert cov.shape == (6, 6) and np.isfinite(cov).all()
    assert np.allclose(cov, cov.T, rtol=0, atol=1e-12 * np.abs(cov).max())
    assert np.linalg.eigvalsh(cov).min() > 0


def _std(cov):
    """σ per axis: x, y, z in m, rot x, y, z in rad."""
    return np.sqrt(np.diag(cov))


# ---------------------------------------------------------------------------------------------- scenes
def test_corridor_axis_is_the_uncertain_direction():
    src, tgt = _pair(corridor, 0)
    cov = C.icp_covariance(T_TRUE, src, tgt, DIST)
    _assert_spd(cov)
    var = np.diag(cov)
    assert var[0] >= 100 * max(var[1], var[2]), var       # along the corridor vs across it
    assert var[0] <= C.UNOBSERVABLE_STD_M ** 2 * (1 + 1e-9)
    # Across it, and every rotation (the walls and the floor fix them): precise given x (the information
    # form); the marginal σ also carries x's 100 m through the null direction's small tilt (normal noise).
    given_x = 1.0 / np.sqrt(np.diag(np.linalg.inv(cov)))
    assert np.all(given_x[1:3] < 0.001) and np.all(given_x[3:] < np.deg2rad(0.05)), given_x
    assert np.all(_std(cov)[1:3] < VOXEL) and np.all(_std(cov)[3:] < np.deg2rad(2.0)), _std(cov)


def test_closed_room_is_finite_positive_definite_and_small():
    src, tgt = _pair(room, 1)
    cov = C.icp_covariance(T_TRUE, src, tgt, DIST)
    _assert_spd(cov)
    s = _std(cov)
    assert np.all(s[:3] < 0.002) and np.all(s[3:] < np.deg2rad(0.1)), s
    # Neither far-fetched: about noise / sqrt(points per constraining wall), not zero.
    assert np.all(s[:3] > 1e-5), s


def test_more_noise_gives_a_larger_covariance():
    covs = [C.icp_covariance(T_TRUE, *_pair(room, 2, noise=noise), DIST) for noise in (0.002, 0.008)]
    lo, hi = (np.diag(c) for c in covs)
    assert np.all(hi > lo), (lo, hi)
    assert np.trace(covs[1]) > 8 * np.trace(covs[0])          # variance ∝ σ²: 16× for 4× the noise


def test_covariance_follows_a_change_of_target_frame():
    """Target frame moved by G (rotation and translation): every pose becomes G·T and the covariance turns
    with G's rotation, blockwise; a lever arm measured from the wrong origin would break this.
    """
    src, tgt = _pair(corridor, 3, end_wall=True)
    cov = C.icp_covariance(T_TRUE, src, tgt, DIST)
    assert np.diag(cov)[0] > 2 * np.diag(cov)[1]              # anisotropic: the test can see a rotation
    G = make_T(rotation_about([1.0, 2.0, -0.5], np.deg2rad(70.0)), [3.0, -5.0, 2.0])
    moved = Features(xyz=transform_points(G, tgt.xyz.astype(np.float64)).astype(np.float32),
                     normals=(tgt.normals.astype(np.float64) @ G[:3, :3].T).astype(np.float32), fpfh=tgt.fpfh,
                     voxel_size=VOXEL)
    cov_g = C.icp_covariance(G @ T_TRUE, src, moved, DIST)
    A = np.kron(np.eye(2), G[:3, :3])
    want = A @ cov @ A.T
    assert np.allclose(cov_g, want, rtol=1e-3, atol=1e-6 * np.abs(want).max())
    R = G[:3, :3]
    assert np.allclose(cov_g[:3, :3], R @ cov[:3, :3] @ R.T, rtol=1e-3, atol=1e-6 * np.abs(want).max())


def test_degenerate_geometry_is_capped_not_infinite():
    rng = np.random.default_rng(4)
    plane = lambda r: [_plane(r, [0, 0, 0], [6, 0, 0], [0, 6, 0], [0, 0, 1])]  # noqa: E731
    tgt = _features(plane(np.random.default_rng(5)), rng, 0.0, tilt_deg=0.0)
    src = _features(plane(np.random.default_rng(6)), rng, 0.0, tilt_deg=0.0, T=T_TRUE)
    cov = C.icp_covariance(T_TRUE, src, tgt, DIST)
    _assert_spd(cov)
    var = np.diag(cov)
    # A noise-free plane: x, y and the rotation about its normal are unobservable, at the documented caps.
    assert np.allclose(var[[0, 1]], C.UNOBSERVABLE_STD_M ** 2, rtol=1e-6), var
    assert np.isclose(var[5], C.UNOBSERVABLE_STD_RAD ** 2, rtol=1e-6), var
    assert var[2] < 1e-6 and var[3] < 1e-6 and var[4] < 1e-6, var   # z, tilt: fixed (σ at its floor)
    # Fewer than 7 pairs, none at all, an empty cloud, a non-finite pose: every direction unobservable.
    few = Features(xyz=src.xyz[:5], normals=src.normals[:5], fpfh=src.fpfh[:5], voxel_size=VOXEL)
    empty = Features(xyz=np.zeros((0, 3), np.float32), normals=np.zeros((0, 3), np.float32),
                     fpfh=np.zeros((0, 33), np.float32), voxel_size=VOXEL)
    far = make_T(np.eye(3), [100.0, 0.0, 0.0])
    for args in ((T_TRUE, few, tgt), (far, src, tgt), (T_TRUE, empty, tgt), (np.full((4, 4), np.nan), src, tgt)):
        assert np.array_equal(C.icp_covariance(args[0], args[1], args[2], DIST), C.unobservable())


def test_monte_carlo_spread_of_open3d_icp_matches_the_prediction():
    """Over noise realisations, where Open3D's point-to-plane ICP lands scatters about as predicted: here
    1.3-2× the predicted variance, the optimism the docstring owns to (neighbouring pairs share target
    points, which the independence assumption ignores); bounds 0.5-4× for 30 samples.
    """
    from deep_pe_ros.icp import refine

    deltas, preds = [], []
    for seed in range(30):
        src, tgt = _pair(room, 100 + seed, noise=0.01, size=(3.0, 2.5, 2.0))
        T = refine(T_TRUE, src, tgt, DIST, 30)
        dR = T[:3, :3] @ T_TRUE[:3, :3].T                     # left, fixed-axis: R = exp([dθ]×) R_true
        from scipy.spatial.transform import Rotation

        deltas.append(np.concatenate([T[:3, 3] - T_TRUE[:3, 3], Rotation.from_matrix(dR).as_rotvec()]))
        preds.append(np.diag(C.icp_covariance(T, src, tgt, DIST)))
    emp = np.mean(np.square(deltas), axis=0)
    pred = np.mean(preds, axis=0)
    ratio = emp / pred
    assert np.all((ratio > 0.5) & (ratio < 4.0)), ratio


# ---------------------------------------------------------------------------------------------- GTSAM
def _random_spd(rng, scale_t=0.01, scale_r=0.0087):
    A = rng.normal(size=(6, 6)) * np.array([scale_t] * 3 + [scale_r] * 3)[:, None]
    return A @ A.T + np.diag([scale_t ** 2] * 3 + [scale_r ** 2] * 3) * 0.1


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def test_conversion_to_gtsam_tangent_matches_sampled_perturbations():
    """Both ways: left/fixed-axis (dt, dθ) samples applied to T, read back in GTSAM's T·Exp(ξ) coordinates
    (Pose3.localCoordinates), and GTSAM samples applied and read back as (dt, dθ): the empirical covariances
    are the converted ones, and not those of a mapping without the rotation or the block swap.
    """
    gtsam = pytest.importorskip("gtsam")
    from scipy.linalg import expm
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    T = make_T(rotation_about([0.3, -1.0, 0.4], np.deg2rad(75.0)), [2.0, -1.0, 0.5])
    cov = _random_spd(rng)
    want = C.to_right_rot_trans(cov, T)
    base = gtsam.Pose3(T)
    n = 4000
    d = rng.multivariate_normal(np.zeros(6), cov, n)
    xi = np.array([base.localCoordinates(gtsam.Pose3(make_T(expm(_hat(e[3:])) @ T[:3, :3], T[:3, 3] + e[:3])))
                   for e in d])
    emp = np.cov(xi.T)
    scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))
    assert np.abs(emp - want).max() / scale.max() < 0.1, np.abs(emp - want) / scale
    swap = np.zeros((6, 6))
    swap[:3, 3:] = swap[3:, :3] = np.eye(3)                   # the block swap alone, no rotation
    naive = swap @ cov @ swap.T
    assert np.abs(emp - naive).max() / scale.max() > 0.3
    # The other way: ξ ~ N(0, want) applied on the right, read back as the fixed-axis perturbation.
    xs = rng.multivariate_normal(np.zeros(6), want, n)
    back = []
    for x in xs:
        M = base.compose(gtsam.Pose3.Expmap(x)).matrix()
        back.append(np.concatenate([M[:3, 3] - T[:3, 3], Rotation.from_matrix(M[:3, :3] @ T[:3, :3].T).as_rotvec()]))
    emp_back = np.cov(np.array(back).T)
    scale_b = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.abs(emp_back - cov).max() / scale_b.max() < 0.1


# ---------------------------------------------------------------------------------------------- pipeline
def test_pipeline_result_and_cli_json_carry_the_covariance():
    from deep_pe_ros.config import preset
    from deep_pe_ros.pipeline import Pipeline
    from deep_pe_ros.ros.demo_publisher import synthetic_pair
    from deep_pe_ros.tools.cli import _result_dict

    src, tgt, T_gt = synthetic_pair(0, density=120.0)
    res = Pipeline(preset("indoor", evaluator="cc"), warmup=False).register(src, tgt)
    assert res.best >= 0
    _assert_spd(res.covariance)
    assert np.all(_std(res.covariance)[:3] < VOXEL) and "covariance" in res.timings_ms
    out = _result_dict(res, bool(res.failed), res.reason)
    assert np.array_equal(np.asarray(out["covariance"]), res.covariance)
    assert C.as_ros(res.covariance) == [float(v) for v in res.covariance.ravel()]
    assert C.as_ros(None) == [float(v) for v in C.unobservable().ravel()]
