"""FPFH descriptors (Open3D) on voxel-downsampled keypoints, with normals oriented to the sensor; the learned
matching descriptor (``descriptor.py``) is added on top of them when ``features`` is ``learned``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from .clouds import CloudError, check_extent, voxel_downsample
from .structures import Features


def _o3d():
    import open3d as o3d

    return o3d


def keypoint_cloud(points: np.ndarray, voxel_size: float, normal_radius: float, normal_max_nn: int = 30,
                   viewpoint: Optional[Sequence[float]] = (0, 0, 0), max_keypoints: int = 0, rng_seed: int = 0,
                   what: str = "cloud"):
    """The keypoints ``compute`` describes, as an Open3D cloud with its (float64) oriented normals."""
    o3d = _o3d()
    xyz = voxel_downsample(points, voxel_size)
    check_extent(xyz, voxel_size, what)
    if max_keypoints and len(xyz) > max_keypoints:
        # Without replacement (the SC2-PCR reference samples with replacement and duplicates points).
        keep = np.sort(np.random.default_rng(rng_seed).choice(len(xyz), max_keypoints, replace=False))
        xyz = xyz[keep]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=normal_max_nn))
    if viewpoint is not None:
        pc.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))
    return xyz, pc


def fpfh(pc, radius: float, max_nn: int, rows: Optional[np.ndarray] = None) -> np.ndarray:
    """FPFH (n×33 float64) of an Open3D cloud with normals, or of its ascending ``rows`` only.

    Open3D's tensor-API FPFH runs on every core (the legacy one used one: per cloud 72 → 39 ms median
    over the real pair and the dev clouds) and returns the same rows bit for bit on most clouds, whatever
    the thread count; on some real scans a few dozen rows differ from the legacy function
    (``docs/findings.md``).
    """
    o3d = _o3d()
    tp = o3d.t.geometry.PointCloud.from_legacy(pc, o3d.core.float64)
    kw = {} if rows is None else {"indices": o3d.core.Tensor(np.asarray(rows, np.int64))}
    return o3d.t.pipelines.registration.compute_fpfh_feature(tp, max_nn=int(max_nn), radius=float(radius), **kw).numpy()


def compute(points: np.ndarray, voxel_size: float, normal_radius: float, fpfh_radius: float,
            normal_max_nn: int = 30, fpfh_max_nn: int = 100, viewpoint: Optional[Sequence[float]] = (0, 0, 0),
            max_keypoints: int = 0, rng_seed: int = 0, what: str = "cloud") -> Features:
    """Down-sample at ``voxel_size`` and describe each keypoint with a unit-norm 33-D FPFH.

    Normals are oriented toward ``viewpoint`` (the sensor origin): Open3D leaves their sign arbitrary,
    and consistent signs roughly triple the inlier ratio of FPFH matches on real scans.
    """
    xyz, pc = keypoint_cloud(points, voxel_size, normal_radius, normal_max_nn, viewpoint, max_keypoints, rng_seed,
                             what)
    desc = np.asarray(fpfh(pc, fpfh_radius, fpfh_max_nn), dtype=np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True) + 1e-6
    if not np.isfinite(desc).all():
        raise CloudError(f"{what}: FPFH produced non-finite values")
    normals = np.asarray(pc.normals, dtype=np.float32)
    return Features(xyz=xyz, normals=normals, fpfh=desc, voxel_size=float(voxel_size))


def from_config(points: np.ndarray, config, viewpoint=None, what: str = "cloud") -> Features:
    vp = None if not config.orient_normals else (config.viewpoint if viewpoint is None else viewpoint)
    return compute(points, config.voxel_size, config.normal_radius, config.fpfh_radius,
                   config.normal_max_nn, config.fpfh_max_nn, vp, config.max_keypoints, config.seed, what)


def describe_learned(f: Features, config, rows: Optional[np.ndarray] = None) -> None:
    """Give ``f`` the learned matching descriptor (``features: learned``) of ``rows`` (None = every row).

    Only the rows that matching reads are described: the source's seeded subset, every target keypoint.
    A target reused from an earlier pair keeps its descriptors.
    """
    if rows is None and f.memo.get("desc_all"):
        return
    from . import descriptor

    model = descriptor.get(config.descriptor_weights, config.device)
    d = model.describe(f.xyz, f.normals, f.fpfh, f.voxel_size, rows)
    if rows is not None:
        full = np.zeros((len(f), model.dim), np.float32)
        full[rows] = d
        d = full
    f.desc = d
    f.memo["desc_all"] = rows is None
