import numpy as np
import pytest

from deep_pe_ros import sc2pcr
from deep_pe_ros.geometry import random_rotation, rre_deg, rte_m, weighted_kabsch


def _problem(n, outlier_ratio, seed=0, noise=0.01):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
    R = random_rotation(rng)
    t = rng.normal(size=3)
    Q = (P @ R.T + t).astype(np.float32) + rng.normal(0, noise, (n, 3)).astype(np.float32)
    out = rng.random(n) < outlier_ratio
    Q[out] = rng.uniform(-2, 2, (out.sum(), 3)) + t
    return P, Q, R, t, ~out


@pytest.mark.parametrize("outliers", [0.90, 0.95])
def test_recovers_known_transform_with_heavy_outliers(outliers):
    P, Q, R, t, inl = _problem(2000, outliers, seed=3)
    assert inl.mean() < 0.11
    cands = sc2pcr.generate(P, Q, d_thr=0.1, nms_radius=0.1)
    assert len(cands) == 400                       # ⌊0.2·N⌋ poses, one per seed
    cc = (sc2pcr.residuals_sq(cands.R, cands.t, P, Q) < 0.01).sum(axis=1)
    best = int(np.argmax(cc))
    assert rre_deg(cands.R[best], R) < 2.0
    assert rte_m(cands.t[best], t) < 0.05
    T = sc2pcr.refine(cands.T[best], P, Q, 0.1)
    assert rre_deg(T[:3, :3], R) < 0.5 and rte_m(T[:3, 3], t) < 0.02


def test_candidates_are_rotations_and_finite():
    P, Q, *_ = _problem(300, 0.99, seed=1)
    c = sc2pcr.generate(P, Q, 0.1, 0.1)
    assert np.isfinite(c.R).all() and np.isfinite(c.t).all()
    np.testing.assert_allclose(np.linalg.det(c.R), 1.0, atol=1e-6)
    np.testing.assert_allclose(c.R @ np.swapaxes(c.R, 1, 2), np.tile(np.eye(3), (len(c), 1, 1)), atol=1e-6)


def test_deterministic_and_seeds_unique():
    P, Q, *_ = _problem(800, 0.9, seed=2)
    a = sc2pcr.generate(P, Q, 0.1, 0.1)
    b = sc2pcr.generate(P, Q, 0.1, 0.1)
    np.testing.assert_array_equal(a.seeds, b.seeds)
    np.testing.assert_allclose(a.R, b.R)
    assert len(np.unique(a.seeds)) == len(a.seeds)


def test_tiny_inputs():
    assert len(sc2pcr.generate(np.zeros((2, 3)), np.zeros((2, 3)), 0.1, 0.1)) == 0
    P, Q, *_ = _problem(10, 0.0, seed=4)
    c = sc2pcr.generate(P, Q, 0.1, 0.1)            # k1 > N falls back to sets of 4
    assert len(c) == 2


def test_residuals_gemm_matches_direct():
    P, Q, *_ = _problem(500, 0.5, seed=5)
    P = P + np.float32(50.0)                       # far from the origin, as LiDAR points are
    Q = Q + np.float32(50.0)
    c = sc2pcr.generate(P, Q, 0.1, 0.1)
    direct = np.linalg.norm(np.einsum("sij,nj->sni", c.R, P) + c.t[:, None] - Q[None], axis=2) ** 2
    np.testing.assert_allclose(sc2pcr.residuals_sq(c.R, c.t, P, Q), direct, atol=2e-3, rtol=1e-4)


def test_weighted_kabsch_reflection_and_zero_weights():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 3))
    R = random_rotation(rng)
    B = A @ R.T + 1.0
    R2, t2 = weighted_kabsch(A, B, np.zeros(20))   # all-zero weights fall back to uniform
    np.testing.assert_allclose(R2, R, atol=1e-6)
    np.testing.assert_allclose(t2, np.ones(3), atol=1e-5)
    Rm, _ = weighted_kabsch(A, -A, np.ones(20))    # a mirror is not a rotation: det stays +1
    assert np.linalg.det(Rm) == pytest.approx(1.0)


def test_power_iteration_path_rule():
    import torch

    cpu = torch.device("cpu")
    assert sc2pcr.power_path(sc2pcr.SPARSE_POWER_MIN_N, cpu) == "sparse"
    assert sc2pcr.power_path(sc2pcr.SPARSE_POWER_MIN_N - 1, cpu) == "dense"
    assert sc2pcr.power_path(10_000, "cuda") == "dense"             # GPUs keep the dense product
    assert sc2pcr.power_path(100, cpu, "sparse") == "sparse" and sc2pcr.power_path(10_000, cpu, "dense") == "dense"
    with pytest.raises(ValueError, match="power iteration"):
        sc2pcr.power_path(100, cpu, "csr")


def test_sparse_power_iteration_gives_the_dense_candidates_and_is_repeatable():
    """The sparse product differs from the dense one by float rounding only: seeds whose scores tie to
    within that rounding may swap, the rest are the same seeds with the same poses, and both find the
    true pose; two sparse runs agree exactly.
    """
    P, Q, R, t, inl = _problem(1500, 0.8, seed=11)
    dense = sc2pcr.generate(P, Q, 0.1, 0.1, device="cpu", power="dense")
    sparse = sc2pcr.generate(P, Q, 0.1, 0.1, device="cpu", power="sparse")
    again = sc2pcr.generate(P, Q, 0.1, 0.1, device="cpu", power="sparse")
    np.testing.assert_array_equal(again.T, sparse.T)
    same = sparse.seeds == dense.seeds
    assert same.mean() > 0.95
    np.testing.assert_allclose(sparse.T[same], dense.T[same], atol=1e-4)
    for c in (dense, sparse):
        inliers = (np.linalg.norm(np.einsum("sij,nj->sni", c.R, P) + c.t[:, None] - Q, axis=2) < 0.05).sum(1)
        best = int(np.argmax(inliers))
        assert rre_deg(c.R[best], R) < 2.0 and np.linalg.norm(c.t[best] - t) < 0.05
    assert sc2pcr.generate(P, Q, 0.1, 0.1, device="cpu").T.shape == dense.T.shape   # auto: dense below 4000
