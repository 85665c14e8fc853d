"""The speed-ups that must not change a single result: matching only the sampled source rows and Open3D
FPFH for the kept coarse rows only (the count GEMM of SC2-PCR: test_kernels.py).
"""

import numpy as np
import pytest
from test_sc2pcr import _problem

from deep_pe_ros import matching, sc2pcr
from deep_pe_ros.model.extractor import _fpfh
from deep_pe_ros.structures import Features


def _features(n, seed):
    rng = np.random.default_rng(seed)
    desc = np.abs(rng.normal(size=(n, 33))).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    xyz = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    return Features(xyz, np.zeros_like(xyz), desc, 0.05)


@pytest.mark.parametrize("k_rel", [0, 5])
def test_uniform_matching_of_sampled_rows_equals_match_all_then_sample(k_rel):
    fs, ft = _features(900, 0), _features(700, 1)
    corr = matching.match(fs, ft, max_correspondences=300, k_rel=k_rel, seed=7)
    # The former order of work: every source row matched, then a seeded uniform subset kept.
    idx, dist = matching._knn(fs.fpfh, ft.fpfh, max(1, k_rel))
    keep = np.sort(np.random.default_rng(7).choice(900, 300, replace=False))
    np.testing.assert_array_equal(corr.src_idx, keep)
    np.testing.assert_array_equal(corr.tgt_idx, idx[keep, 0])
    np.testing.assert_array_equal(corr.fdist, dist[keep, 0])
    np.testing.assert_array_equal(corr.Q, ft.xyz[idx[keep, 0]])
    if k_rel:
        np.testing.assert_array_equal(corr.knn_idx, idx[keep])      # aligned with the rows
    else:
        assert corr.knn_idx is None
    small = matching.match(fs, ft, max_correspondences=5000, seed=7)     # below the budget: every row
    np.testing.assert_array_equal(small.src_idx, np.arange(900))


def test_evidence_selections_align_the_feature_neighbours_with_rows():
    fs, ft = _features(500, 2), _features(400, 3)
    corr = matching.match(fs, ft, max_correspondences=200, k_rel=4, selection="ratio")
    idx, _ = matching._knn(fs.fpfh, ft.fpfh, 4)
    np.testing.assert_array_equal(corr.knn_idx, idx[corr.src_idx])
    np.testing.assert_array_equal(corr.tgt_idx, idx[corr.src_idx, 0])


def test_coarse_fpfh_of_kept_rows_equals_the_full_pass_in_their_order():
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 1, (1500, 3))
    pts[:700, 2] = 0.0                                   # a floor and a wall give the normals structure
    pts[700:1200, 0] = 0.0
    rows = rng.choice(1500, 90, replace=False)          # unsorted, like farthest-point samples
    n_all, d_all = _fpfh(pts, 0.1, 0.25, (0.5, 0.5, 2.0))
    n_rows, d_rows = _fpfh(pts, 0.1, 0.25, (0.5, 0.5, 2.0), rows=rows)
    np.testing.assert_array_equal(n_rows, n_all)
    np.testing.assert_allclose(d_rows, d_all[rows], atol=1e-6)


def _has_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.skipif(_has_cuda(), reason="checks the error of a machine without CUDA")
def test_cuda_without_a_gpu_is_a_clear_error():
    fs, ft = _features(50, 5), _features(40, 6)
    with pytest.raises(RuntimeError, match="no CUDA device"):
        matching.match(fs, ft, 20, device="cuda")
    corr = matching.match(fs, ft, 20, device="auto")       # auto falls back to the CPU
    np.testing.assert_array_equal(corr.tgt_idx, matching.match(fs, ft, 20).tgt_idx)


@pytest.mark.skipif(not _has_cuda(), reason="no CUDA device")
def test_matching_and_sc2pcr_on_cuda_match_the_cpu():
    fs, ft = _features(900, 0), _features(700, 1)
    cpu = matching.match(fs, ft, 300, seed=7)
    gpu = matching.match(fs, ft, 300, seed=7, device="cuda")
    np.testing.assert_array_equal(gpu.src_idx, cpu.src_idx)
    np.testing.assert_array_equal(gpu.tgt_idx, cpu.tgt_idx)
    rng = np.random.default_rng(3)
    P = rng.uniform(-2, 2, (600, 3)).astype(np.float32)
    Q = P + np.float32(0.5)
    Q[300:] = rng.uniform(-2, 2, (300, 3))
    a = sc2pcr.generate(P, Q, 0.1, 0.1, device="cpu")
    b = sc2pcr.generate(P, Q, 0.1, 0.1, device="cuda")
    np.testing.assert_allclose(b.T, a.T, atol=1e-3)


@pytest.mark.parametrize("block", [256, 100, 5000])
@pytest.mark.parametrize("n,seed", [(600, 0), (1200, 1)])
def test_blockwise_compatibility_and_seed_scores_equal_the_plain_expressions(n, seed, block):
    """SC2-PCR builds C, the NMS mask and the tight relation a block of rows at a time (D_P and D_Q are
    never held whole): the same arrays, and the same seed scores, as the full-matrix expressions.
    """
    import torch

    P, Q = (torch.as_tensor(a) for a in _problem(n, 0.7, seed)[:2])     # 30 % inliers under a random pose
    DP = sc2pcr._pdist(P)
    C = sc2pcr._pdist(Q).sub_(DP).abs_()
    d_thr, r = 0.1, 0.15
    comp = sc2pcr.Compatibility(P, Q, d_thr, r, sparse=False, block=block)
    assert torch.equal(comp.C, C) and torch.equal(comp.near, DP < r)
    assert torch.equal(comp.tight, (C < 0.5 * d_thr).to(torch.int8)) and comp.path == "dense"
    M = torch.square(C).mul_(-1.0 / (d_thr * d_thr)).add_(1.0).clamp_(min=0.0)
    x_ref = sc2pcr._power_iteration(M, 10)
    nms_ref = torch.where(DP < r, x_ref[None, :], torch.zeros(())).amax(dim=1)
    x, nms = sc2pcr._seed_scores(comp, 10, block=block)
    assert torch.equal(x, x_ref) and torch.equal(nms, nms_ref)
    # The sparse matrix holds the same entries; its product differs from the dense one by rounding only.
    sp = sc2pcr.Compatibility(P, Q, d_thr, r, sparse=True, block=block)
    assert sp.path == "sparse" and torch.equal(sp.M.to_dense(), M) and torch.equal(sp.C, C)
    xs, _ = sc2pcr._seed_scores(sp, 10, block=block)
    torch.testing.assert_close(xs, x_ref, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("n", [50, 700])
def test_int32_consensus_keys_rank_like_int64(n):
    import torch

    rng = np.random.default_rng(n)
    s = 40
    sc2 = torch.as_tensor(rng.integers(0, n, (s, n)), dtype=torch.int32)
    comp = torch.as_tensor(rng.random((s, n)) < 0.4)
    seeds = torch.as_tensor(rng.choice(n, s, replace=False))
    cols = torch.arange(n)[None, :].expand(s, n)
    key = sc2pcr._topk_key(sc2, cols, seeds, n, comp)
    assert key.dtype == torch.int32
    ref = torch.where(comp, sc2.long() * (n + 1) + (n - cols), -1 - cols)
    ref = torch.where(cols == seeds[:, None], torch.full_like(ref, torch.iinfo(torch.int64).max), ref)
    # keys are distinct within a row, so the top-k sets and their order are fully determined
    assert torch.equal(torch.topk(key, 30, dim=1, sorted=True).indices, torch.topk(ref, 30, dim=1, sorted=True).indices)
    assert sc2pcr._topk_key(sc2, cols, seeds, sc2pcr.KEY32_MAX_N, comp).dtype == torch.int64


@pytest.mark.parametrize("k", [1, 4])
@pytest.mark.parametrize("rows", [1100, 2500])
def test_feature_knn_does_not_depend_on_the_block_size(k, rows):
    """Matching runs its GEMM in row blocks sized for the cache: the same floats as one block (the old
    4096-row default held every pair's 2500 rows in one block).
    """
    rng = np.random.default_rng(3)
    A = rng.random((rows, 33), dtype=np.float32)
    B = rng.random((1700, 33), dtype=np.float32)
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    B /= np.linalg.norm(B, axis=1, keepdims=True)
    idx, dist = matching._knn(A, B, k, chunk=4096)
    i2, d2 = matching._knn(A, B, k)                     # the CPU default, CPU_CHUNK rows a block
    assert matching.CPU_CHUNK < rows
    np.testing.assert_array_equal(i2, idx)
    np.testing.assert_array_equal(d2, dist)


def test_fpfh_is_open3d_fpfh_on_every_thread_count():
    """features.fpfh (Open3D's tensor API, every core) is the legacy FPFH on a generic cloud, full and for
    chosen rows, and does not depend on the thread count.
    """
    import open3d as o3d

    from deep_pe_ros.features import fpfh
    from deep_pe_ros.icp import one_open3d_thread

    rng = np.random.default_rng(5)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.random((2500, 3))))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    legacy = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=0.15, max_nn=100)).data).T
    full = fpfh(pc, 0.15, 100)
    np.testing.assert_allclose(full, legacy, rtol=0, atol=1e-9)
    rows = np.array([0, 7, 1200, 2499])
    np.testing.assert_array_equal(fpfh(pc, 0.15, 100, rows), full[rows])
    with one_open3d_thread():
        np.testing.assert_array_equal(fpfh(pc, 0.15, 100), full)
