"""Two-level point features for Deep-PE: a coarse level that asks and a fine level that answers.

The paper takes both levels from a pretrained GeoTransformer, which we do not have. This extractor builds
them from geometry alone (FPFH at two scales), behind a small interface (``extract(ctx)`` → one
:class:`TwoLevel` per cloud) so a learned backbone can replace it without touching the network.

* fine level  P̃/Q̃: the pipeline's keypoints (voxel v, normals oriented to the sensor, unit FPFH at 5v),
  thinned by farthest-point sampling to a spacing of ``fine_spacing_factor``·v (1.5v), at most
  ``fine_points``: an even density whatever the cloud's size, so "how many neighbours within t" means
  the same on every pair, and ~6 rather than ~12 neighbours per query keeps scoring fast;
* coarse level P̂/Q̂: the keypoints re-sampled on a ``coarse_voxel_factor``·v grid, normals at twice that
  spacing, FPFH with a ``coarse_fpfh_factor``·v radius (a wider context), then FPS to ``coarse_points``.
  With ``kind="fpfh_ms"`` each coarse point also carries the fine FPFH of its nearest keypoint, so the
  attention can compare like with like (33 + 33 channels); ``kind="fpfh"`` keeps the coarse FPFH only.

Everything is pose-independent and computed once per pair, then kept in ``ctx.cache``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, Sequence, Tuple

import numpy as np

from ..features import fpfh

KINDS = ("fpfh", "fpfh_ms")


@dataclass
class TwoLevel:
    """Coarse (queries) and fine (keys/values) points of one cloud, in that cloud's own frame."""

    coarse_xyz: np.ndarray      # (Nc, 3) float32
    coarse_desc: np.ndarray     # (Nc, Dc) float32
    coarse_normals: np.ndarray  # (Nc, 3) float32, oriented toward the sensor
    fine_xyz: np.ndarray        # (Nf, 3) float32
    fine_desc: np.ndarray       # (Nf, Df) float32
    fine_normals: np.ndarray    # (Nf, 3) float32


class Extractor(Protocol):
    """Anything that turns a pair context into two-level features for the source and the target."""

    key: str
    coarse_dim: int
    fine_dim: int

    def extract(self, ctx) -> Tuple[TwoLevel, TwoLevel]: ...


def farthest_point_sample(xyz: np.ndarray, n: int, min_dist: float = 0.0) -> np.ndarray:
    """Indices of up to ``n`` farthest-point samples, stopping early once every point lies within
    ``min_dist`` of a sample (so the level has an even spacing of about ``min_dist`` where it can).

    Starts at the point nearest the centroid so the result does not depend on the order of the points.
    """
    m = len(xyz)
    if m <= n and min_dist <= 0:
        return np.arange(m, dtype=np.int64)
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    n = min(n, m)
    x = np.asarray(xyz, dtype=np.float32)
    px, py, pz = (np.ascontiguousarray(x[:, i]) for i in range(3))
    out = np.empty(n, dtype=np.int64)
    cur = int(np.argmin(((x - x.mean(0)) ** 2).sum(1)))
    dist = np.full(m, np.inf, dtype=np.float32)
    a = np.empty(m, dtype=np.float32)
    b = np.empty(m, dtype=np.float32)
    stop = float(min_dist) ** 2
    for i in range(n):      # in-place per-axis arithmetic: ~10x faster than the obvious broadcast
        out[i] = cur
        np.subtract(px, px[cur], out=a)
        np.multiply(a, a, out=a)
        for p in (py, pz):
            np.subtract(p, p[cur], out=b)
            np.multiply(b, b, out=b)
            a += b
        np.minimum(dist, a, out=dist)
        cur = int(np.argmax(dist))
        if dist[cur] < stop:
            return out[:i + 1]
    return out


def _fpfh(points: np.ndarray, normal_radius: float, fpfh_radius: float, viewpoint, max_nn: int = 100,
          rows: Optional[np.ndarray] = None):
    """Oriented normals of every point and unit-norm FPFH of ``rows`` (all when None), by Open3D.

    Describing only the rows that are kept skips Open3D's final weighting for the others (its SPFH
    pass still covers their neighbourhoods); the rows get exactly the descriptors a full pass gives.
    """
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    if viewpoint is not None:
        pc.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))
    if rows is None:
        desc = np.asarray(fpfh(pc, fpfh_radius, max_nn), dtype=np.float32)
    else:       # Open3D returns the rows in ascending index order, whatever order they are asked in
        rows = np.asarray(rows, np.int64)
        asc = np.unique(rows)
        desc = np.asarray(fpfh(pc, fpfh_radius, max_nn, asc), dtype=np.float32)
        desc = desc[np.searchsorted(asc, rows)].copy()
    desc /= np.linalg.norm(desc, axis=1, keepdims=True) + 1e-6
    return np.asarray(pc.normals, dtype=np.float32), np.nan_to_num(desc)


def _voxel_down(points: np.ndarray, voxel: float) -> np.ndarray:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    return np.asarray(pc.voxel_down_sample(voxel).points, dtype=np.float32)


class FPFHExtractor:
    """Two-level FPFH features (see the module docstring); parameters are architecture hyper-params."""

    def __init__(self, coarse_points: int = 256, fine_points: int = 2048, kind: str = "fpfh_ms",
                 coarse_voxel_factor: float = 2.0, coarse_fpfh_factor: float = 10.0,
                 fine_spacing_factor: float = 1.5):
        if kind not in KINDS:
            raise ValueError(f"feature kind must be one of {', '.join(KINDS)}, not {kind!r}")
        self.coarse_points = int(coarse_points)
        self.fine_points = int(fine_points)
        self.kind = kind
        self.coarse_voxel_factor = float(coarse_voxel_factor)
        self.coarse_fpfh_factor = float(coarse_fpfh_factor)
        self.fine_spacing_factor = float(fine_spacing_factor)
        self.coarse_dim = 66 if kind == "fpfh_ms" else 33
        self.fine_dim = 33
        self.key = (f"deep_pe/two_level/{kind}/{self.coarse_points}/{self.fine_points}/"
                    f"{self.coarse_voxel_factor}/{self.coarse_fpfh_factor}/{self.fine_spacing_factor}")

    def describe(self, xyz: np.ndarray, normals: np.ndarray, fpfh: np.ndarray, voxel: float,
                 viewpoint: Optional[Sequence[float]] = (0.0, 0.0, 0.0)) -> TwoLevel:
        """Both levels of one cloud from its keypoints (voxel ``voxel``), normals and fine FPFH."""
        xyz = np.asarray(xyz, dtype=np.float32)
        fine = farthest_point_sample(xyz, self.fine_points, self.fine_spacing_factor * voxel)
        cv = self.coarse_voxel_factor * voxel
        cxyz = _voxel_down(xyz, cv) if len(xyz) else xyz
        sel = farthest_point_sample(cxyz, self.coarse_points)
        if len(cxyz) >= 3:      # FPFH only for the coarse points that are kept
            cnorm, cdesc = _fpfh(cxyz, 2.0 * cv, self.coarse_fpfh_factor * voxel, viewpoint, rows=sel)
            cnorm = cnorm[sel]
        else:   # too few points for normals: keep shapes valid, the network sees empty geometry
            cnorm = np.zeros((len(sel), 3), np.float32)
            cdesc = np.zeros((len(sel), 33), np.float32)
        cxyz = cxyz[sel]
        if self.kind == "fpfh_ms":
            from scipy.spatial import cKDTree

            if len(xyz):
                _, nn = cKDTree(xyz).query(cxyz, k=1)
                near = fpfh[nn]
            else:
                near = np.zeros((len(cxyz), 33), np.float32)
            cdesc = np.concatenate([cdesc, near], axis=1)
        return TwoLevel(coarse_xyz=cxyz.astype(np.float32), coarse_desc=cdesc.astype(np.float32),
                        coarse_normals=cnorm.astype(np.float32), fine_xyz=xyz[fine].copy(),
                        fine_desc=np.asarray(fpfh, np.float32)[fine].copy(),
                        fine_normals=np.asarray(normals, np.float32)[fine].copy())

    def extract(self, ctx) -> Tuple[TwoLevel, TwoLevel]:
        """(source, target) two-level features of a pair context, memoised in ``ctx.cache``."""
        hit = ctx.cache.get(self.key)
        if hit is not None:
            return hit
        cfg = ctx.config
        out = []
        for feats, cloud in ((ctx.source, getattr(ctx, "source_cloud", None)),
                             (ctx.target, getattr(ctx, "target_cloud", None))):
            vp = None
            if cfg.orient_normals:
                vp = cfg.viewpoint
                if cloud is not None and getattr(cloud, "viewpoint", None) is not None:
                    vp = cloud.viewpoint
            voxel = feats.voxel_size or cfg.voxel_size
            memo = getattr(feats, "memo", None)
            key = (self.key, voxel, None if vp is None else tuple(np.asarray(vp, np.float64).tolist()))
            if memo is not None and key in memo:        # a target reused across pairs
                out.append(memo[key])
                continue
            two = self.describe(feats.xyz, feats.normals, feats.fpfh, voxel, vp)
            if memo is not None:
                memo[key] = two
            out.append(two)
        ctx.cache[self.key] = tuple(out)
        return ctx.cache[self.key]
