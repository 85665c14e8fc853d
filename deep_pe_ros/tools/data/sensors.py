"""Simulated range sensors on Open3D's ``RaycastingScene``: a pinhole depth camera and a spinning LiDAR.

Both return points in the sensor frame (sensor at the origin) with the sensor's noise and dropout applied,
so a cloud looks like what the real device would publish, not like samples of the mesh.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Optional

import numpy as np

if TYPE_CHECKING:
    import open3d as o3d


def raycasting_scene(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    import open3d as o3d  # here, not at module import: ``deep-pe data --help`` stays cheap

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    return scene


def cast(scene, origins: np.ndarray, directions: np.ndarray):
    """Ray parameter (in units of |direction|, inf on a miss) and |cos| of the incidence angle."""
    import open3d as o3d

    rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], 1).astype(np.float32)
    out = scene.cast_rays(o3d.core.Tensor(rays))
    t = out["t_hit"].numpy().astype(np.float64)
    n = out["primitive_normals"].numpy().astype(np.float64)
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    cos = np.abs((n * d).sum(1))
    return t, cos


def _keep_mask(rng: np.random.Generator, cos: np.ndarray, lo: float, hi: float, dropout: float) -> np.ndarray:
    """Grazing-angle dropout: no return below ``lo`` (|cos| of incidence), certain return above ``hi``."""
    p = np.clip((cos - lo) / max(hi - lo, 1e-9), 0.0, 1.0) * (1.0 - dropout)
    return rng.random(len(cos)) < p


@dataclass(frozen=True)
class PinholeCamera:
    """Depth camera, 3DMatch-like (structured light / ToF), optical frame: x right, y down, z forward."""

    width: int = 160
    height: int = 120
    hfov_deg: float = 60.0
    vfov_deg: float = 45.0
    min_range: float = 0.3        # on depth z, metres
    max_range: float = 4.5
    noise_a: float = 0.002        # sigma(z) = a + b z^2 (Kinect-style axial noise)
    noise_b: float = 0.0025
    graze_lo: float = 0.12        # |cos| of incidence below which nothing returns (~83 deg)
    graze_hi: float = 0.35        # ... above which a return is certain up to ``dropout``
    dropout: float = 0.02

    @property
    def fx(self) -> float:
        return 0.5 * self.width / np.tan(np.deg2rad(self.hfov_deg) / 2)

    @property
    def fy(self) -> float:
        return 0.5 * self.height / np.tan(np.deg2rad(self.vfov_deg) / 2)

    @property
    def cx(self) -> float:
        return 0.5 * (self.width - 1)

    @property
    def cy(self) -> float:
        return 0.5 * (self.height - 1)

    def directions(self) -> np.ndarray:
        """Per-pixel rays with z = 1, so the ray parameter is the depth z."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.stack([(u.ravel() - self.cx) / self.fx, (v.ravel() - self.cy) / self.fy,
                         np.ones(u.size)], 1)

    def render(self, scene, cam_to_world: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy points (n, 3) float64 in this camera's optical frame."""
        d_cam = self.directions()
        R, c = cam_to_world[:3, :3], cam_to_world[:3, 3]
        z, cos = cast(scene, c, d_cam @ R.T)
        ok = np.isfinite(z) & (z >= self.min_range) & (z <= self.max_range)
        z, cos, d_cam = z[ok], cos[ok], d_cam[ok]
        keep = _keep_mask(rng, cos, self.graze_lo, self.graze_hi, self.dropout)
        z, d_cam = z[keep], d_cam[keep]
        z = z + rng.normal(size=len(z)) * (self.noise_a + self.noise_b * z * z)
        return d_cam * z[:, None]

    def sensor_dict(self, fused_views: int = 1) -> dict:
        return {"model": "pinhole", "width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "min_range": self.min_range, "max_range": self.max_range,
                "frame": "optical (x right, y down, z forward) of the fragment's first camera",
                "fused_views": int(fused_views),
                "note": "fragment fuses several views; the pinhole model is exact only for the first one",
                "depth_noise_sigma": f"{self.noise_a} + {self.noise_b} * z^2"}

    def params(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class SpinningLidar:
    """HDL-64E-like spinning LiDAR in the REP-103 sensor frame (x forward, y left, z up)."""

    v_fov_deg: tuple = (-24.9, 2.0)
    beams: int = 64
    h_res_deg: float = 0.35
    min_range: float = 2.5        # returns off the ego car are cut, as in KITTI
    max_range: float = 80.0
    range_sigma: float = 0.02
    graze_lo: float = 0.02
    graze_hi: float = 0.08
    dropout: float = 0.03
    beam_jitter_deg: float = 0.02  # per-beam elevation calibration error of the device

    def directions(self, rng: np.random.Generator) -> np.ndarray:
        el = np.deg2rad(np.linspace(self.v_fov_deg[0], self.v_fov_deg[1], self.beams)
                        + rng.normal(0.0, self.beam_jitter_deg, self.beams))
        az = np.deg2rad(np.arange(0.0, 360.0, self.h_res_deg))
        E, A = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)

    def render(self, scene, sensor_to_world: np.ndarray, rng: np.random.Generator,
               directions: Optional[np.ndarray] = None) -> np.ndarray:
        """Noisy points (n, 3) float64 in the LiDAR frame (unit directions: ray parameter = range).

        Pass the ``directions`` of one sensor for all scans of a drive: its beam calibration error is a
        property of the device, not of the scan.
        """
        d = self.directions(rng) if directions is None else directions
        R, c = sensor_to_world[:3, :3], sensor_to_world[:3, 3]
        r, cos = cast(scene, c, d @ R.T)
        ok = np.isfinite(r) & (r >= self.min_range) & (r <= self.max_range)
        r, cos, d = r[ok], cos[ok], d[ok]
        keep = _keep_mask(rng, cos, self.graze_lo, self.graze_hi, self.dropout)
        r, d = r[keep], d[keep]
        r = r + rng.normal(0.0, self.range_sigma, len(r))
        return d * r[:, None]

    def sensor_dict(self) -> dict:
        return {"model": "spherical", "v_fov_deg": list(self.v_fov_deg), "v_res": self.beams,
                "h_res_deg": self.h_res_deg, "min_range": self.min_range, "max_range": self.max_range,
                "frame": "REP-103 LiDAR frame (x forward, y left, z up), sensor at origin",
                "range_noise_sigma": self.range_sigma}

    def params(self) -> dict:
        d = asdict(self)
        d["v_fov_deg"] = list(self.v_fov_deg)
        return d


# Beam layouts of common spinning LiDARs (datasheet vertical field of view, beams, horizontal step at 10 Hz;
# the HDL-64E step is the generator's long-standing 0.35 deg, KITTI-like after its 0.1 m downsampling).
LIDARS = {
    "hdl64": SpinningLidar(),
    "hdl32": SpinningLidar(v_fov_deg=(-30.67, 10.67), beams=32, h_res_deg=0.16, max_range=100.0),
    "vlp16": SpinningLidar(v_fov_deg=(-15.0, 15.0), beams=16, h_res_deg=0.2, max_range=100.0),
    "os128": SpinningLidar(v_fov_deg=(-22.5, 22.5), beams=128, h_res_deg=360.0 / 1024, max_range=120.0),
}


def sensor_json(d: dict) -> str:
    return json.dumps(d, sort_keys=True)
