"""SC2-PCR candidate generation: one pose per seed from second-order spatial compatibility.

Follows the SC2-PCR paper (Chen et al., CVPR 2022) and its reference code (ZhiChen902/SC2-PCR): seeds
are ranked by the leading eigenvector of the first-order soft compatibility, picked by NMS in source
space, grown by second-order compatibility computed **only for the seed rows** (an S×N GEMM, never
N×N×N), and solved with spectrally weighted Kabsch, all seeds in one batch.
"""

from __future__ import annotations

import warnings

import numpy as np

from .devices import resolve_device
from .geometry import weighted_kabsch
from .kernels import CountProduct
from .structures import Candidates


def _centred(X):
    """Points minus their mean: centring keeps float32 distances precise on LiDAR scales."""
    return X - X.mean(dim=0, keepdim=True)


def _pdist(X):
    """N×N Euclidean distances of centred points: the full-matrix expression that :class:`Compatibility`
    computes a block of rows at a time.
    """
    import torch

    X = _centred(X)
    return torch.cdist(X, X)


def _soft(c, d_thr: float):
    """First-order soft compatibility max(0, 1 − c²/d_thr²), squared by a product rather than ``pow``."""
    return (c * c).mul_(-1.0 / (d_thr * d_thr)).add_(1.0).clamp_(min=0.0)


# SC2-PCR's first power iteration runs on a sparse (CSR) matrix on the CPU from this many correspondences:
# there the dense N×N float32 matrix (100 MB at N = 5000) is read once per iteration from memory, while the
# compatible pairs it holds are a few per cent of it. Below, the dense matrix mostly stays in the caches.
SPARSE_POWER_MIN_N = 4000
SPARSE_POWER_MAX_DENSITY = 0.3       # more compatible pairs than this: the dense product after all
POWER_PATHS = ("auto", "dense", "sparse")
BLOCK_ROWS = 256                     # rows of the distance matrices held at once (cache-sized)


def power_path(n: int, device, forced: str = "auto") -> str:
    """``dense`` or ``sparse`` for the N×N power iteration (``forced`` unless ``auto``)."""
    if forced not in POWER_PATHS:
        raise ValueError(f"power iteration path must be one of {', '.join(POWER_PATHS)}, not {forced!r}")
    if forced != "auto":
        return forced
    return "sparse" if getattr(device, "type", str(device)) == "cpu" and n >= SPARSE_POWER_MIN_N else "dense"


class Compatibility:
    """What SC2-PCR reads from the two distance matrices, made one block of rows at a time.

    ``C`` = |D_Q − D_P| (length consistency, pose-free), ``near`` = D_P < nms_radius (source-space NMS),
    ``tight`` = C < d_thr / 2 as int8 (the second-order count's 0/1 matrix), and with ``sparse`` the
    first-order soft compatibility max(0, 1 − C²/d_thr²) as CSR rows. D_P and D_Q are never held whole:
    at N = 5000 they were two 100 MB matrices read and written by every elementwise pass. Each block's
    distances are the rows of the full ``_pdist`` bit for bit (``test_exact_speedups.py``), and every
    elementwise expression is the one the dense code applied, so C, near and tight are the same arrays.
    """

    def __init__(self, P, Q, d_thr: float, nms_radius: float, sparse: bool, block: int = BLOCK_ROWS):
        import torch

        N = len(P)
        Pc, Qc = _centred(P), _centred(Q)
        self.d_thr = float(d_thr)
        self.C = torch.empty((N, N), dtype=P.dtype, device=P.device)
        self.near = torch.empty((N, N), dtype=torch.bool, device=P.device)
        tight = torch.empty((N, N), dtype=torch.bool, device=P.device)
        self.tight = tight.view(torch.int8)             # the same bytes: 0/1 as int8, no copy
        cols, vals, counts = [], [], []
        for i in range(0, N, block):
            dp = torch.cdist(Pc[i:i + block], Pc)
            c = torch.sub(torch.cdist(Qc[i:i + block], Qc), dp, out=self.C[i:i + block]).abs_()
            torch.lt(dp, nms_radius, out=self.near[i:i + block])
            torch.lt(c, 0.5 * d_thr, out=tight[i:i + block])
            if sparse:
                flat = torch.nonzero((c < d_thr).view(-1)).squeeze(1)      # row-major: CSR order
                vals.append(_soft(c.view(-1)[flat], d_thr))
                cols.append(flat % N)
                counts.append(torch.bincount(flat // N, minlength=len(c)))
        self.M = None
        if sparse and sum(len(v) for v in vals) <= SPARSE_POWER_MAX_DENSITY * N * N:
            crow = torch.zeros(N + 1, dtype=torch.int64, device=P.device)
            torch.cumsum(torch.cat(counts), 0, out=crow[1:])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")    # torch: "Sparse CSR tensor support is in beta state"
                self.M = torch.sparse_csr_tensor(crow, torch.cat(cols), torch.cat(vals), (N, N),
                                                 check_invariants=False)

    @property
    def path(self) -> str:
        return "dense" if self.M is None else "sparse"

    def first_order(self):
        """The first-order soft compatibility (diagonal kept = 1): CSR rows, or the dense N×N matrix."""
        return self.M if self.M is not None else _soft(self.C, self.d_thr)


def _power_iteration(M, n_pow: int):
    """Leading eigenvector of non-negative M (…×n×n), batched, early stop when iterates agree."""
    import torch

    x = torch.ones(M.shape[:-1] + (1,), dtype=M.dtype, device=M.device)
    for _ in range(n_pow):
        y = M @ x
        y = y / (torch.linalg.vector_norm(y, dim=-2, keepdim=True) + 1e-6)
        done = torch.allclose(y, x)
        x = y
        if done:
            break
    return x[..., 0]


# Below this N every key (at most N·(N+1) + N) fits in int32.
KEY32_MAX_N = 46339


def _topk_key(sc2, cols, seed_cols, n: int, comp):
    """Integer ranking key (int32 below KEY32_MAX_N, else int64): the seed itself first, then
    compatible j by SC² count and lower index, then (only to fill a set of fewer than k1) incompatible
    j by lower index.

    An exact integer key makes the k1 sets independent of torch's unstable top-k tie order.
    """
    import torch

    dt = torch.int32 if n < KEY32_MAX_N else torch.int64     # same order, half the bytes to rank
    c = cols.to(dt)
    key = torch.where(comp, sc2.to(dt) * (n + 1) + (n - c), -1 - c)
    return torch.where(cols == seed_cols[:, None], torch.full_like(key, torch.iinfo(dt).max), key)


def _seed_scores(comp: "Compatibility", n_pow: int, block: int = BLOCK_ROWS):
    """Seed scores x (leading eigenvector of the first-order soft compatibility, diagonal kept = 1) and,
    for NMS in source space, the largest x within ``nms_radius`` of each correspondence.

    The dense matrix is ``_soft`` of C; the sparse one holds the same entries, and its products differ
    from the dense ones by float rounding only (the order of the sums). NMS reads the boolean ``near`` a
    block at a time: where(near, x, 0) is the x·[d < r] the dense code formed.
    """
    import torch

    M = comp.first_order()
    x = _power_iteration(M, n_pow)
    del M
    zero = x.new_zeros(())
    neigh_max = torch.cat([torch.where(comp.near[i:i + block], x[None, :], zero).amax(dim=1)
                           for i in range(0, len(x), block)])
    return x, neigh_max


def _consensus_sets(C, Ht, sd, d_thr: float, k1: int, chunk: int = 256, count_gemm: str = "auto"):
    """The k1 members of each seed's consensus set: top second-order compatibility SC²(s, j) = number
    of correspondences tightly (< d_thr/2) compatible with both s and j, over the j compatible with s.

    ``Ht``: the tight relation C < d_thr/2 as int8 (``Compatibility.tight``). One S×N GEMM of it, in
    chunks of seeds so the S×N count matrix never exists whole. (A gathered sparse sum over each seed's
    compatible set was measured 5-10x slower on the CPU than a float32 GEMM.) ``kernels.CountProduct``
    runs it as an int8, a float32 or a sparse-rows product, whichever is fastest on this machine for
    these rows; the counts are the same.
    """
    import torch

    N = C.shape[0]
    cols = torch.arange(N, device=C.device)[None, :]
    out = torch.empty((len(sd), k1), dtype=torch.long, device=C.device)
    count = CountProduct(Ht, count_gemm)
    for s0 in range(0, len(sd), chunk):
        seeds = sd[s0:s0 + chunk]
        sc2 = count(Ht[seeds])
        key = _topk_key(sc2, cols.expand_as(sc2), seeds, N, C[seeds] < d_thr)
        out[s0:s0 + chunk] = torch.topk(key, k1, dim=1, sorted=True).indices
    return out


def generate(P: np.ndarray, Q: np.ndarray, d_thr: float, nms_radius: float, seed_ratio: float = 0.2,
             k1: int = 30, k2: int = 20, n_pow: int = 10, device: str = "auto",
             count_gemm: str = "auto", power: str = "auto") -> Candidates:
    """All S = ⌊seed_ratio·N⌋ candidate poses (source → target) for correspondences P[i] ↔ Q[i].

    ``power``: the first power iteration's matrix, ``dense``, ``sparse`` or ``auto`` (:func:`power_path`).
    """
    import torch

    N = len(P)
    if N < 3:
        return Candidates.empty()
    dev = resolve_device(device)
    S = max(1, int(np.floor(seed_ratio * N)))
    if k1 > N:
        k1 = k2 = min(4, N)
    k2 = min(k2, k1)
    with torch.no_grad():
        Pt = torch.as_tensor(np.asarray(P, dtype=np.float32), device=dev)
        Qt = torch.as_tensor(np.asarray(Q, dtype=np.float32), device=dev)
        comp = Compatibility(Pt, Qt, d_thr, nms_radius, power_path(N, dev, power) == "sparse")
        C = comp.C
        x, neigh_max = _seed_scores(comp, n_pow)
        comp.near = comp.M = None
        masked = x * (x >= neigh_max)
        xs, ms = x.cpu().numpy(), masked.cpu().numpy()
        order = np.lexsort((np.arange(N), -xs, -ms))  # stable: local maxima, then raw score, then index
        seeds = order[:S].astype(np.int64)
        sd = torch.as_tensor(seeds, device=dev)

        K1 = _consensus_sets(C, comp.tight, sd, d_thr, k1, count_gemm=count_gemm)
        comp.tight = None

        # Stage 2: inside each k1 set, rank members by the anchor's row of the local second-order matrix.
        C1 = C[K1[:, :, None], K1[:, None, :]]        # S×k1×k1
        h = (C1 < d_thr).float()
        g = torch.einsum("sa,sab->sb", h[:, 0, :], h)
        g[:, 0] = float("inf")
        # Stable descending order on CPU: torch's sort is not stable everywhere.
        sel_np = np.argsort(-g.cpu().numpy(), axis=1, kind="stable")[:, :k2]
        sel = torch.as_tensor(sel_np, device=dev)
        K2 = torch.gather(K1, 1, sel)
        C2 = torch.gather(torch.gather(C1, 1, sel[:, :, None].expand(-1, -1, k1)), 2,
                          sel[:, None, :].expand(-1, k2, -1))
        m = (1.0 - C2 * C2 / (d_thr * d_thr)).clamp_(min=0.0)
        m.diagonal(dim1=1, dim2=2).zero_()
        w = _power_iteration(m, n_pow)
        w = w / (w.sum(dim=1, keepdim=True) + 1e-6)
        K2n = K2.cpu().numpy()
        wn = w.cpu().numpy()
    P = np.asarray(P)
    Q = np.asarray(Q)
    R, t = weighted_kabsch(P[K2n], Q[K2n], wn)
    return Candidates(R=R, t=t, seeds=seeds)


def residuals_sq(R: np.ndarray, t: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Squared residuals ‖R p + t − q‖² of every correspondence under every pose, S×N, by GEMMs.

    Expands the square into one S×9 and two S×3 GEMMs, so no S×N×3 tensor is formed; data are centred so the
    cancellation stays far below the thresholds.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    cp, cq = P.mean(0), Q.mean(0)
    Pc, Qc = P - cp, Q - cq
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    tc = t + np.einsum("sij,j->si", R, cp) - cq      # pose in the centred coordinates
    W = np.einsum("ni,nj->nij", Qc, Pc).reshape(len(P), 9).astype(np.float32)
    out = -2.0 * (R.reshape(-1, 9).astype(np.float32) @ W.T)
    out += (2.0 * np.einsum("sij,si->sj", R, tc)).astype(np.float32) @ Pc.T.astype(np.float32)
    out -= (2.0 * tc).astype(np.float32) @ Qc.T.astype(np.float32)
    out += (np.einsum("ij,ij->i", Pc, Pc) + np.einsum("ij,ij->i", Qc, Qc)).astype(np.float32)[None, :]
    out += np.einsum("si,si->s", tc, tc).astype(np.float32)[:, None]
    np.maximum(out, 0.0, out=out)
    return out


def refine(T: np.ndarray, P: np.ndarray, Q: np.ndarray, threshold: float, iters: int = 20) -> np.ndarray:
    """IRLS on the putative correspondences with Cauchy-like weights (reference ``post_refinement``)."""
    T = np.asarray(T, dtype=np.float64).copy()
    P64 = np.asarray(P, dtype=np.float64)
    Q64 = np.asarray(Q, dtype=np.float64)
    prev = 0
    for _ in range(iters):
        r = np.linalg.norm(P64 @ T[:3, :3].T + T[:3, 3] - Q64, axis=1)
        inl = r < threshold
        cnt = int(inl.sum())
        if abs(cnt - prev) < 1 or cnt < 3:
            break
        prev = cnt
        w = 1.0 / (1.0 + (r[inl] / threshold) ** 2)
        R, t = weighted_kabsch(P64[inl], Q64[inl], w)
        T[:3, :3], T[:3, 3] = R, t
    return T
