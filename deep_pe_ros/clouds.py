"""Loading point clouds from files, cleaning them, and voxel down-sampling."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from .structures import Cloud

SUFFIXES = (".ply", ".pcd", ".npy", ".npz", ".bin", ".txt", ".xyz")


class CloudError(ValueError):
    """A cloud that cannot be used (missing, unknown format, empty, degenerate)."""


def clean(points: np.ndarray, what: str = "cloud", return_mask: bool = False):
    """Keep finite rows of an (N, ≥3) array as float32 xyz; refuse empty or degenerate clouds.

    ``return_mask``: also return which input rows were kept (to carry per-point data along).
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise CloudError(f"{what}: expected an N×3 array (or more columns), got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number) or np.issubdtype(pts.dtype, np.complexfloating):
        raise CloudError(f"{what}: point array is not real numbers ({pts.dtype})")
    # Finite as float32, the type the pipeline runs in: 1e308 is finite in float64 but inf here.
    with np.errstate(over="ignore", invalid="ignore"):
        pts = pts[:, :3].astype(np.float32)
    keep = np.isfinite(pts).all(axis=1)
    pts = pts[keep]
    if len(pts) == 0:
        raise CloudError(f"{what}: no finite points")
    return (pts, keep) if return_mask else pts


def check_extent(points: np.ndarray, voxel_size: float, what: str = "cloud") -> None:
    """A cloud needs at least a few voxels of 3-D extent for features and poses to mean anything."""
    if len(points) < 3:
        raise CloudError(f"{what}: only {len(points)} point(s)")
    extent = points.max(axis=0) - points.min(axis=0)
    if np.count_nonzero(extent > voxel_size) < 2:
        raise CloudError(f"{what}: degenerate (extent {np.round(extent, 4).tolist()} m at voxel {voxel_size} m)")


def _load_pcd(path: Path) -> np.ndarray:
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    return np.asarray(pc.points)


def split_spec(path: str | Path) -> Tuple[Path, Optional[str]]:
    """A cloud spec as (file, npz key): ``FILE.npz:KEY`` names array KEY of FILE (when no file is called
    that whole); any other path is the file itself, key None.
    """
    p = Path(path)
    if not p.exists() and ".npz:" in str(path):
        head, _, key = str(path).rpartition(":")
        return Path(head), key
    return p, None


def read_text(path: str | Path) -> np.ndarray:
    """A whitespace-separated text table as a 2-D float array, (0, ·) for an empty file.

    numpy warns on an empty file; callers say so in their own one-line error, so the warning is dropped.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.loadtxt(path, ndmin=2)


def load(path: str | Path, frame: str = "", key: Optional[str] = None) -> Cloud:
    """Load ``.ply``, ``.pcd``, ``.npy``/``.npz`` (N×3+, first three columns xyz), KITTI ``.bin`` or text.

    ``FILE.npz:KEY`` picks an array of an ``.npz`` (e.g. ``pair.npz:tgt`` of a generated pair file).
    """
    p, key = split_spec(path) if key is None else (Path(path), key)
    if not p.exists():
        raise CloudError(f"{p}: no such file")
    if p.is_dir():
        raise CloudError(f"{p}: is a directory, not a point cloud file")
    suffix = p.suffix.lower()
    sensor = None
    try:
        if suffix in (".ply", ".pcd"):
            pts = _load_pcd(p)
            if len(pts) == 0:
                raise CloudError(f"{p}: no points could be read (empty or not a valid {suffix} file)")
        elif suffix == ".npy":
            pts = np.load(p, allow_pickle=False)
        elif suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                names = list(z.keys())
                if "sensor" in names:        # pair files record their sensor (visibility reasoning)
                    import json

                    try:
                        sensor = json.loads(str(z["sensor"])) or None
                    except ValueError:
                        sensor = None
                    names.remove("sensor")
                name = key or next((n for n in ("points", "xyz", "src", "pcd") if n in names),
                                   names[0] if names else None)
                if name is None or name not in names:
                    raise CloudError(f"{p}: no array {key or 'points'} (has {names})")
                pts = z[name]
        elif suffix == ".bin":
            raw = np.fromfile(p, dtype=np.float32)
            if raw.size == 0 or raw.size % 4:
                raise CloudError(f"{p}: KITTI .bin size {raw.size * 4} B is not a multiple of 16 (x y z i float32)")
            pts = raw.reshape(-1, 4)
        elif suffix in (".txt", ".xyz"):
            pts = read_text(p)
            if pts.size == 0:
                raise CloudError(f"{p}: no points (empty text file)")
        else:
            raise CloudError(f"{p}: unknown point cloud format {suffix or '(none)'} (use {', '.join(SUFFIXES)})")
    except CloudError:
        raise
    except Exception as exc:  # a corrupt file: report it in one line
        raise CloudError(f"{p}: cannot read ({type(exc).__name__}: {exc})") from None
    return Cloud(points=clean(pts, str(p)), frame=frame or p.stem, sensor=sensor)


def save(path: str | Path, points: np.ndarray) -> None:
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".npy":
        np.save(p, np.asarray(points, np.float32))
    elif suffix == ".npz":
        np.savez_compressed(p, points=np.asarray(points, np.float32))
    elif suffix == ".bin":
        pts = np.asarray(points, np.float32)
        np.hstack([pts[:, :3], np.zeros((len(pts), 1), np.float32)]).tofile(p)
    elif suffix in (".txt", ".xyz"):
        np.savetxt(p, np.asarray(points, np.float64)[:, :3], fmt="%.7f")
    elif suffix in (".ply", ".pcd"):
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)[:, :3]))
        o3d.io.write_point_cloud(str(p), pc)
    else:
        raise CloudError(f"{p}: unknown point cloud format {suffix}")


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel, at the centroid of its points (Open3D's voxel grid, in C++)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pc.voxel_down_sample(float(voxel_size)).points, dtype=np.float32)
