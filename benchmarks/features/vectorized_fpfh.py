"""Study: FPFH from one shared neighbour search, vectorized, against Open3D's own numbers (issue 12).

One hybrid search (the ``max_nn`` nearest within the FPFH radius, as Open3D's hybrid search returns them)
serves normals (its prefix within the normal radius), SPFH and FPFH; SPFH is computed for every point
and the final weighting only for the rows asked for. The formulas follow Open3D's, and the result equals
Open3D's to ~1e-13 except where rounding puts an angle of exactly ±π in the other end bin. Measured on
this 2-core CPU it is not faster than Open3D's C++/OpenMP code, so the pipeline keeps Open3D; this
script reproduces the comparison:

    .venv/bin/python benchmarks/features/vectorized_fpfh.py PAIR.npz [VOXEL]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

BINS = 11


@dataclass
class Neighbourhoods:
    """The ``max_nn`` nearest neighbours of every point within ``radius`` (row i starts with i itself)."""

    idx: np.ndarray     # (N, K) int64, N marks "none"
    d2: np.ndarray      # (N, K) float64 squared distances, inf marks "none"
    radius: float

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.d2)


def neighbourhoods(xyz: np.ndarray, radius: float, max_nn: int) -> Neighbourhoods:
    from scipy.spatial import cKDTree

    x = np.asarray(xyz, np.float64)
    k = int(min(max_nn, len(x)))
    d, idx = cKDTree(x).query(x, k=k, distance_upper_bound=radius, workers=-1)
    d = np.asarray(d, np.float64).reshape(len(x), k)
    return Neighbourhoods(idx=np.asarray(idx, np.int64).reshape(len(x), k), d2=d * d, radius=float(radius))


def normals(xyz, nb, radius, max_nn, viewpoint=None):
    x = np.asarray(xyz, np.float64)
    N = len(x)
    k = min(max_nn, nb.idx.shape[1])
    use = nb.valid[:, :k] & (nb.d2[:, :k] <= radius * radius)
    r, c = np.nonzero(use)
    A = sparse.csr_matrix((np.ones(len(r)), (r, nb.idx[r, c])), shape=(N, N))
    cnt = np.asarray(A.sum(1)).ravel()
    feats = np.concatenate([x, (x[:, :, None] * x[:, None, :]).reshape(N, 9)], 1)
    m = A @ feats / np.maximum(cnt, 1)[:, None]
    mean = m[:, :3]
    cov = m[:, 3:].reshape(N, 3, 3) - mean[:, :, None] * mean[:, None, :]
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0].copy()
    n[cnt < 3] = (0.0, 0.0, 1.0)
    if viewpoint is not None:
        flip = np.einsum("ni,ni->n", n, np.asarray(viewpoint, np.float64) - x) < 0
        n[flip] *= -1.0
    return n


def spfh_soa(xyz, nrm, nb, block=128):
    """SPFH (N, 33) of every point, in blocks of rows with one array per coordinate (cache-sized)."""
    return _soa_rows(xyz, nrm, nb, 0, block)


def _soa_rows(xyz, nrm, nb, off, block):
    x = np.asarray(xyz, np.float64)
    n = np.asarray(nrm, np.float64)
    N, K = nb.idx.shape
    X = [np.ascontiguousarray(np.r_[x[:, c], 0.0]) for c in range(3)]
    M = [np.ascontiguousarray(np.r_[n[:, c], 0.0]) for c in range(3)]
    valid = nb.valid.copy()
    valid[:, 0] = False
    cnt = valid.sum(1)
    incr = 100.0 / np.maximum(cnt, 1)
    out = np.zeros((N, 3 * BINS))
    idx_all = nb.idx
    for s in range(0, N, block):
        e = min(N, s + block)
        idx = idx_all[s:e]
        ok = valid[s:e]
        own = slice(off + s, off + e)
        d0, d1, d2 = (X[c][idx] - x[own, c, None] for c in range(3))
        m0, m1, m2 = (M[c][idx] for c in range(3))
        p0, p1, p2 = (n[own, c, None] for c in range(3))
        dist = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        ok = ok & (dist > 0)
        inv = 1.0 / np.where(ok, dist, 1.0)
        a1 = (p0 * d0 + p1 * d1 + p2 * d2) * inv
        a2 = (m0 * d0 + m1 * d1 + m2 * d2) * inv
        c = p0 * m0 + p1 * m1 + p2 * m2
        t = (d0 * (p1 * m2 - p2 * m1) + d1 * (p2 * m0 - p0 * m2) + d2 * (p0 * m1 - p1 * m0)) * inv
        swap = np.abs(a1) < np.abs(a2)
        a = np.where(swap, a2, a1)
        den = np.sqrt(np.maximum(1.0 - a * a, 0.0))
        ok &= den > 0
        y = np.where(swap, a2 * c - a1, a2 - a1 * c)
        f0 = np.arctan2(y, c * den)
        f1 = t / np.where(den > 0, den, 1.0)
        f2 = np.where(swap, -a2, a1)
        w = np.where(valid[s:e], incr[s:e, None], 0.0)
        rows = np.arange(e - s)[:, None] * (3 * BINS)
        h0 = np.clip(np.floor(BINS * (np.where(ok, f0, 0.0) + np.pi) / (2 * np.pi)), 0, BINS - 1).astype(np.int64)
        h1 = np.clip(np.floor(BINS * (np.where(ok, f1, 0.0) + 1.0) * 0.5), 0, BINS - 1).astype(np.int64)
        h2 = np.clip(np.floor(BINS * (np.where(ok, f2, 0.0) + 1.0) * 0.5), 0, BINS - 1).astype(np.int64)
        ww = np.broadcast_to(w, h0.shape).ravel()
        acc = np.bincount((rows + h0).ravel(), ww, (e - s) * 3 * BINS)
        acc += np.bincount((rows + BINS + h1).ravel(), ww, (e - s) * 3 * BINS)
        acc += np.bincount((rows + 2 * BINS + h2).ravel(), ww, (e - s) * 3 * BINS)
        out[s:e] = acc.reshape(e - s, 3 * BINS)
    return out


def fpfh(sp, nb, rows=None):
    N = len(sp)
    r = np.arange(N) if rows is None else np.asarray(rows, np.int64)
    d2 = nb.d2[r, 1:]
    use = np.isfinite(d2) & (d2 > 0)
    rr, cc = np.nonzero(use)
    W = sparse.csr_matrix((1.0 / d2[rr, cc], (rr, nb.idx[r, 1:][rr, cc])), shape=(len(r), N))
    acc = (W @ sp).reshape(len(r), 3, BINS)
    tot = acc.sum(2, keepdims=True)
    acc = np.where(tot > 0, acc * (100.0 / np.where(tot > 0, tot, 1.0)), acc)
    out = acc.reshape(len(r), 3 * BINS) + sp[r]
    out[~(nb.valid[r, 1:].any(1))] = 0.0
    return out


def main(argv=None) -> int:
    import sys
    import time

    import open3d as o3d

    from deep_pe_ros.clouds import voxel_downsample

    argv = sys.argv[1:] if argv is None else argv
    v = float(argv[1]) if len(argv) > 1 else 0.05
    xyz = voxel_downsample(np.load(argv[0])["src"], v).astype(np.float64)

    def best(f, n=5):
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            out = f()
            ts.append((time.perf_counter() - t0) * 1e3)
        return out, min(ts)

    def open3d_pass():
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        f = o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
        return np.asarray(pc.normals), np.asarray(f.data).T

    (n0, f0), t_o3d = best(open3d_pass)
    nb, t_nb = best(lambda: neighbourhoods(xyz, 5 * v, 100))
    n1, t_n = best(lambda: normals(xyz, nb, 2 * v, 30, np.zeros(3)))
    sp, t_sp = best(lambda: spfh_soa(xyz, n1, nb, 128))
    f1, t_f = best(lambda: fpfh(sp, nb))
    print(f"{len(xyz)} keypoints at {v} m; best of 5, ms")
    print(f"Open3D normals + FPFH: {t_o3d:.0f}")
    print(f"vectorized: search {t_nb:.0f} + normals {t_n:.0f} + SPFH {t_sp:.0f} + FPFH {t_f:.0f} = "
          f"{t_nb + t_n + t_sp + t_f:.0f}")
    off = np.abs(f1 - f0).max(1) > 1e-6
    print(f"rows that differ from Open3D by > 1e-6: {off.sum()} of {len(off)} (an angle at exactly ±π "
          f"falls in the other end bin); normals agree in sign: {((n0 * n1).sum(1) > 0).all()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
