"""Normals and FPFH from one neighbour search, described only where a descriptor is used.

Open3D's ``estimate_normals`` + ``compute_fpfh_feature`` search the k-d tree three times (normals, SPFH,
FPFH) and describe every keypoint, although only the sampled source keypoints are ever matched. Here
one hybrid search (the ``max_nn`` nearest within the FPFH radius, as Open3D's hybrid search returns them)
serves all three: the normal neighbourhood is its prefix within the normal radius. SPFH is computed for
every point (each query's neighbours need theirs) and the final FPFH weighting only for the rows asked
for. The formulas follow Open3D's (pair features, 11 bins per angle, 100/(n−1) increments, inverse
squared-distance weights, SPFH of the point itself added), so the descriptors equal Open3D's up to
floating point and the trained evaluator sees the inputs it was trained on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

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


def normals(xyz: np.ndarray, nb: Neighbourhoods, radius: float, max_nn: int,
            viewpoint: Optional[Sequence[float]] = None) -> np.ndarray:
    """PCA normals over the ≤ ``max_nn`` nearest within ``radius`` (a prefix of the FPFH neighbourhood).

    Fewer than 3 neighbours give (0, 0, 1), as Open3D does; with ``viewpoint`` every normal points toward
    the sensor.
    """
    x = np.asarray(xyz, np.float64)
    k = min(max_nn, nb.idx.shape[1])
    use = nb.valid[:, :k] & (nb.d2[:, :k] <= radius * radius)
    cnt = use.sum(1)
    safe = np.where(use, nb.idx[:, :k], 0)
    w = use.astype(np.float64)[..., None]
    pts = x[safe] * w
    mean = pts.sum(1) / np.maximum(cnt, 1)[:, None]
    cov = np.einsum("nki,nkj->nij", pts, x[safe] * w) / np.maximum(cnt, 1)[:, None, None]
    cov -= mean[:, :, None] * mean[:, None, :]
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]
    n[cnt < 3] = (0.0, 0.0, 1.0)
    if viewpoint is not None:
        flip = np.einsum("ni,ni->n", n, np.asarray(viewpoint, np.float64) - x) < 0
        n[flip] *= -1.0
    return n


def spfh(xyz: np.ndarray, nrm: np.ndarray, nb: Neighbourhoods) -> np.ndarray:
    """Simplified point feature histograms (N, 33) of every point, Open3D's pair-feature convention."""
    x = np.asarray(xyz, np.float64)
    n = np.asarray(nrm, np.float64)
    N, K = nb.idx.shape
    valid = nb.valid.copy()
    valid[:, 0] = False                                   # the point itself
    rows, cols = np.nonzero(valid)
    j = nb.idx[rows, cols]
    p1, n1, p2, n2 = x[rows], n[rows], x[j], n[j]
    dp = p2 - p1
    dist = np.linalg.norm(dp, axis=1)
    ok = dist > 0
    dist = np.where(ok, dist, 1.0)
    a1 = np.einsum("ij,ij->i", n1, dp) / dist
    a2 = np.einsum("ij,ij->i", n2, dp) / dist
    swap = np.abs(a1) < np.abs(a2)                       # acos|a1| > acos|a2|: start from the other point
    s = swap[:, None]
    m1, m2 = np.where(s, n2, n1), np.where(s, n1, n2)
    dp = np.where(s, -dp, dp)
    f2 = np.where(swap, -a2, a1)
    v = np.cross(dp, m1)
    vn = np.linalg.norm(v, axis=1)
    ok &= vn > 0
    v /= np.where(vn > 0, vn, 1.0)[:, None]
    w = np.cross(m1, v)
    f1 = np.einsum("ij,ij->i", v, m2)
    f0 = np.arctan2(np.einsum("ij,ij->i", w, m2), np.einsum("ij,ij->i", m1, m2))
    f0, f1, f2 = (np.where(ok, f, 0.0) for f in (f0, f1, f2))  # degenerate pairs count as zeros
    cnt = valid.sum(1) + 1                                # Open3D: 100 / (found − 1), self included
    incr = (100.0 / np.maximum(cnt - 1, 1))[rows]
    out = np.zeros(N * 3 * BINS, np.float64)
    for b, (f, lo, span) in enumerate(((f0, -np.pi, 2 * np.pi), (f1, -1.0, 2.0), (f2, -1.0, 2.0))):
        h = np.clip(np.floor(BINS * (f - lo) / span), 0, BINS - 1).astype(np.int64)
        out += np.bincount(rows * 3 * BINS + b * BINS + h, weights=incr, minlength=N * 3 * BINS)
    return out.reshape(N, 3 * BINS)


def fpfh(sp: np.ndarray, nb: Neighbourhoods, rows: Optional[np.ndarray] = None) -> np.ndarray:
    """FPFH (M, 33) of ``rows`` (all when None): neighbours' SPFH weighted by 1/d², each of the three
    11-bin blocks scaled to sum to 100, plus the point's own SPFH (Open3D's variant of the paper's formula).
    """
    r = np.arange(len(sp)) if rows is None else np.asarray(rows, np.int64)
    idx, d2 = nb.idx[r, 1:], nb.d2[r, 1:]
    use = np.isfinite(d2) & (d2 > 0)
    w = np.where(use, 1.0 / np.where(use, d2, 1.0), 0.0)
    g = sp[np.where(use, idx, 0)] * w[..., None]          # (M, K−1, 33)
    acc = g.sum(1).reshape(len(r), 3, BINS)
    tot = acc.sum(2, keepdims=True)
    acc = np.where(tot > 0, acc * (100.0 / np.where(tot > 0, tot, 1.0)), acc)
    out = acc.reshape(len(r), 3 * BINS) + sp[r]
    out[~(nb.valid[r, 1:].any(1))] = 0.0                  # no neighbour: Open3D leaves the row empty
    return out
