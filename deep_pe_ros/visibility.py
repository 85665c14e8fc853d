"""Free-space reasoning: sensor models, range images (z-buffers) and per-pose visibility statistics.

A range sensor that returned a surface at range r along a ray has also seen the space in front of it
empty. So if a candidate pose puts source points clearly *in front of* the target's observed surface
(nearer the target sensor, by more than ``margin``), the target would have seen them, and the pose is
suspect (on real scans: ≤ 0.2 % of points at the true pose, 5–40 % at wrong winners). This needs the
target sensor's model and origin: a cloud in its sensor frame has the sensor at its origin (REP 103/105),
so only intrinsics / resolution are configured.

The range image stores, per pixel, the *smallest* observed range in a (2w+1)² window. That makes the
test conservative at depth edges and between LiDAR rings (a point between two beams is compared with
the nearer of them), so a correctly placed point is almost never "in front". Pixels with no return are
unknown, not free: no return may be absorption, a grazing surface or a dropout.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Optional, Union

import numpy as np

# torch is imported inside the functions that use it, so validating a sensor (CLI arguments, node
# parameters) stays free of its ~1 s import.
if TYPE_CHECKING:
    import torch

SENSOR_MODELS = ("none", "pinhole", "spherical", "parallel")


class SensorError(ValueError):
    """A sensor description that cannot be used; the message says which field."""


def _int(a, valid):
    import torch
    return torch.where(valid, a, torch.zeros_like(a)).long()


@dataclass(frozen=True)
class Pinhole:
    """Depth camera in its optical frame (x right, y down, z forward); range = depth z."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    min_range: float = 0.0
    max_range: float = math.inf

    kind = "pinhole"

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float, **kw) -> "Pinhole":
        if not (0 < hfov_deg < 180 and 0 < vfov_deg < 180):
            raise SensorError(f"pinhole: need fx/fy or hfov_deg and vfov_deg in (0, 180) "
                              f"(got {hfov_deg}, {vfov_deg})")
        fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        fy = 0.5 * height / math.tan(math.radians(vfov_deg) / 2)
        return cls(width, height, fx, fy, 0.5 * (width - 1), 0.5 * (height - 1), **kw)

    def validate(self) -> "Pinhole":
        if self.width < 1 or self.height < 1:
            raise SensorError(f"pinhole: width and height must be >= 1 (got {self.width}x{self.height})")
        if not (self.fx > 0 and self.fy > 0):
            raise SensorError(f"pinhole: fx and fy must be > 0 (got {self.fx}, {self.fy})")
        return self

    @property
    def shape(self):
        return self.height, self.width

    def project(self, xyz):
        """(row, col, range, valid) of points (..., 3) in the sensor frame (torch tensors)."""
        import torch
        z = xyz[..., 2]
        zs = torch.where(z.abs() > 1e-9, z, torch.full_like(z, 1e-9))
        col = torch.round(self.fx * xyz[..., 0] / zs + self.cx)
        row = torch.round(self.fy * xyz[..., 1] / zs + self.cy)
        valid = (z > max(self.min_range, 1e-6)) & (z <= self.max_range)
        valid &= (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height)
        return _int(row, valid), _int(col, valid), z, valid

    def to_dict(self) -> dict:
        return {"model": "pinhole", **{k: v for k, v in asdict(self).items() if math.isfinite(v)}}


@dataclass(frozen=True)
class Spherical:
    """Spinning LiDAR in its REP-103 frame (x forward, y left, z up); rows = beams, cols = azimuth bins.

    Beams are assumed evenly spread over ``[v_min_deg, v_max_deg]`` (row 0 = lowest beam); columns
    cover ``h_fov_deg`` starting at azimuth ``h_min_deg`` (counter-clockwise from x).
    """

    rows: int
    cols: int
    v_min_deg: float
    v_max_deg: float
    h_fov_deg: float = 360.0
    h_min_deg: float = 0.0
    min_range: float = 0.0
    max_range: float = math.inf

    kind = "spherical"

    @classmethod
    def from_resolution(cls, beams: int, h_res_deg: float, v_fov_deg=(-24.9, 2.0), h_fov_deg: float = 360.0,
                        **kw) -> "Spherical":
        cols = max(1, int(round(h_fov_deg / h_res_deg)))
        return cls(int(beams), cols, float(v_fov_deg[0]), float(v_fov_deg[1]), float(h_fov_deg), **kw)

    def validate(self) -> "Spherical":
        if self.rows < 1 or self.cols < 1:
            raise SensorError(f"spherical: rows and cols must be >= 1 (got {self.rows}x{self.cols})")
        if not self.v_max_deg > self.v_min_deg:
            raise SensorError(f"spherical: v_max_deg must exceed v_min_deg (got {self.v_min_deg}..{self.v_max_deg})")
        if not 0 < self.h_fov_deg <= 360:
            raise SensorError(f"spherical: h_fov_deg must be in (0, 360] (got {self.h_fov_deg})")
        return self

    @property
    def shape(self):
        return self.rows, self.cols

    def project(self, xyz):
        import torch
        x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
        r = torch.sqrt(x * x + y * y + z * z)
        el = torch.rad2deg(torch.asin((z / r.clamp(min=1e-9)).clamp(-1.0, 1.0)))
        az = torch.remainder(torch.rad2deg(torch.atan2(y, x)) - self.h_min_deg, 360.0)
        span = self.v_max_deg - self.v_min_deg
        row = torch.round((el - self.v_min_deg) / span * (self.rows - 1)) if self.rows > 1 else torch.zeros_like(el)
        col = torch.floor(az / (self.h_fov_deg / self.cols) + 0.5)
        if self.h_fov_deg >= 360.0:
            col = torch.remainder(col, self.cols)
        valid = (r > max(self.min_range, 1e-6)) & (r <= self.max_range)
        valid &= (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)
        return _int(row, valid), _int(col, valid), r, valid

    def to_dict(self) -> dict:
        return {"model": "spherical", **{k: v for k, v in asdict(self).items() if math.isfinite(v)}}


@dataclass(frozen=True)
class Parallel:
    """Parallel-projection range scanner looking along +z of its frame: a laser-triangulation or
    structured-light object scanner far from its small object, where every ray is nearly parallel.
    Pixels are ``pixel`` metres on a side, column 0 / row 0 start at x = ``x0`` / y = ``y0``; range = z
    (it may be negative: only differences of range are ever compared).
    """

    rows: int
    cols: int
    pixel: float
    x0: float
    y0: float

    kind = "parallel"

    def validate(self) -> "Parallel":
        if self.rows < 1 or self.cols < 1 or not self.pixel > 0:
            raise SensorError(f"parallel: rows, cols must be >= 1 and pixel > 0 (got {self.rows}x{self.cols}, "
                              f"{self.pixel})")
        return self

    @property
    def shape(self):
        return self.rows, self.cols

    def project(self, xyz):
        import torch
        col = torch.floor((xyz[..., 0] - self.x0) / self.pixel)
        row = torch.floor((xyz[..., 1] - self.y0) / self.pixel)
        r = xyz[..., 2]
        valid = torch.isfinite(r) & (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)
        return _int(row, valid), _int(col, valid), r, valid

    @classmethod
    def covering(cls, points: np.ndarray, pixel: float, pad: int = 8) -> "Parallel":
        """The grid that covers ``points`` (x, y) with ``pad`` empty pixels on every side."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        lo = p[:, :2].min(0) - pad * pixel
        n = np.ceil((p[:, :2].max(0) + pad * pixel - lo) / pixel).astype(int) + 1
        return cls(int(n[1]), int(n[0]), float(pixel), float(lo[0]), float(lo[1])).validate()

    def to_dict(self) -> dict:
        return {"model": "parallel", **asdict(self)}


SensorModel = Union[Pinhole, Spherical, Parallel]


def _num(d: dict, key: str, default=None) -> float:
    v = d.get(key, default)
    if v is None:
        raise SensorError(f"{d.get('model')}: missing {key!r}")
    try:
        return float(v)
    except (TypeError, ValueError):
        raise SensorError(f"{d.get('model')}: {key!r} must be a number, not {v!r}") from None


def sensor_from_dict(d: Optional[dict]) -> Optional[SensorModel]:
    """A sensor model from a dict (pair files, ROS parameters); None for no/``none`` model.

    pinhole: width, height and either fx, fy (cx, cy default to the image centre) or hfov_deg, vfov_deg.
    spherical: rows (or v_res / beams), v_fov_deg [min, max] (or v_min_deg, v_max_deg), and cols or
    h_res_deg; optional h_fov_deg (360), h_min_deg. Both: optional min_range / max_range (0 = none).
    parallel: rows, cols, pixel, x0, y0, no range limits (see :class:`Parallel`; built by
    :func:`parallel_scanner`).
    """
    if not d:
        return None
    model = str(d.get("model", "none")).lower()
    if model == "none":
        return None
    if model == "parallel":
        return Parallel(int(_num(d, "rows")), int(_num(d, "cols")), _num(d, "pixel"), _num(d, "x0"),
                        _num(d, "y0")).validate()
    rng = {"min_range": _num(d, "min_range", 0.0)}
    mx = _num(d, "max_range", 0.0)
    rng["max_range"] = mx if mx > 0 else math.inf
    if model == "pinhole":
        w, h = int(_num(d, "width")), int(_num(d, "height"))
        if d.get("fx") not in (None, 0, 0.0):
            fy = _num(d, "fy", d.get("fx"))
            cx, cy = d.get("cx"), d.get("cy")
            cx = 0.5 * (w - 1) if cx in (None, "") or float(cx) < 0 else float(cx)
            cy = 0.5 * (h - 1) if cy in (None, "") or float(cy) < 0 else float(cy)
            return Pinhole(w, h, _num(d, "fx"), fy, cx, cy, **rng).validate()
        return Pinhole.from_fov(w, h, _num(d, "hfov_deg"), _num(d, "vfov_deg"), **rng).validate()
    if model == "spherical":
        rows = d.get("rows", d.get("v_res", d.get("beams")))
        if rows is None:
            raise SensorError("spherical: missing 'rows' (number of beams)")
        if "v_fov_deg" in d:
            vf = d["v_fov_deg"]
            if not isinstance(vf, (list, tuple)) or len(vf) != 2:
                raise SensorError(f"spherical: v_fov_deg must be [min, max], not {vf!r}")
            vmin, vmax = float(vf[0]), float(vf[1])
        else:
            vmin, vmax = _num(d, "v_min_deg"), _num(d, "v_max_deg")
        hfov = _num(d, "h_fov_deg", 360.0)
        if d.get("cols"):
            cols = int(_num(d, "cols"))
        else:
            hres = _num(d, "h_res_deg")
            if hres <= 0:
                raise SensorError("spherical: h_res_deg must be > 0")
            cols = max(1, int(round(hfov / hres)))
        return Spherical(int(float(rows)), cols, vmin, vmax, hfov, _num(d, "h_min_deg", 0.0), **rng).validate()
    raise SensorError(f"sensor model must be one of {', '.join(SENSOR_MODELS)}, not {model!r}")


def _t(a, dtype=None) -> torch.Tensor:
    """A tensor of ``a``; a read-only array (a caller's ``np.frombuffer`` data, an Open3D matrix) is
    copied, since torch cannot share read-only memory and warns about it (once per process, mid-log).
    """
    import torch

    arr = np.asarray(a)
    if not arr.flags.writeable:
        arr = arr.copy()
    return torch.as_tensor(arr, dtype=torch.float32 if dtype is None else dtype)


def project(sensor: SensorModel, xyz: np.ndarray):
    """Numpy front end of ``sensor.project``: (row, col, range, valid) arrays of points (..., 3)."""
    import torch
    r, c, rng, ok = sensor.project(_t(xyz, torch.float64))
    return r.numpy(), c.numpy(), rng.numpy(), ok.numpy()


@dataclass
class RangeImage:
    """Per-pixel smallest observed range in a window (inf = nothing observed there)."""

    sensor: SensorModel
    ranges: torch.Tensor     # (H, W) float32, window-min filtered
    raw: torch.Tensor        # (H, W) float32, per-pixel nearest return before filtering

    @classmethod
    def build(cls, points: np.ndarray, sensor: SensorModel, window: int = 1,
              pixels: Optional[np.ndarray] = None) -> "RangeImage":
        """z-buffer of ``points`` (sensor frame). ``pixels`` (n, 2) row/col: an organized cloud's own
        grid (height > 1), used as is instead of re-projecting.
        """
        import torch
        H, W = sensor.shape
        pts = _t(np.asarray(points, np.float64).reshape(-1, 3), torch.float64)
        row, col, rng, ok = sensor.project(pts)
        if pixels is not None:
            rc = torch.as_tensor(np.asarray(pixels, np.int64).reshape(-1, 2))
            if len(rc) != len(pts):
                raise SensorError(f"pixels: {len(rc)} rows for {len(pts)} points")
            if len(rc) and (int(rc[:, 0].max()) >= H or int(rc[:, 1].max()) >= W):
                pixels = None        # the cloud's grid is not the sensor model's: project instead
        if pixels is not None:
            row, col = rc[:, 0], rc[:, 1]
            ok = torch.isfinite(rng) & (rng > 0) & (row >= 0) & (row < H) & (col >= 0) & (col < W)
        raw = torch.full((H * W,), float("inf"), dtype=torch.float32)
        raw = raw.scatter_reduce(0, (row * W + col)[ok], rng[ok].float(), "amin")
        return cls.from_raw(raw.view(H, W), sensor, window)

    @classmethod
    def from_raw(cls, raw, sensor: SensorModel, window: int = 1) -> "RangeImage":
        """From a per-pixel nearest-return image (e.g. one saved with the training cache)."""
        import torch
        raw = torch.as_tensor(raw, dtype=torch.float32)
        return cls(sensor=sensor, ranges=_window_min(raw, int(window), wrap=_wraps(sensor)), raw=raw)

    @property
    def coverage(self) -> float:
        """Share of pixels with a return (a sanity number for logs and tests)."""
        import torch
        return float(torch.isfinite(self.raw).float().mean())


def _wraps(sensor: SensorModel) -> bool:
    return isinstance(sensor, Spherical) and sensor.h_fov_deg >= 360.0


def _window_min(img: torch.Tensor, w: int, wrap: bool = False) -> torch.Tensor:
    """Min over a (2w+1)² window; columns wrap around for a full-circle LiDAR."""
    import torch
    if w <= 0:
        return img.clone()
    inf = float("inf")
    x = torch.nn.functional.pad(img, (0, 0, w, w), value=inf)
    x = torch.cat([x[:, -w:], x, x[:, :w]], 1) if wrap else torch.nn.functional.pad(x, (w, w), value=inf)
    # min = −maxpool(−x): one pass over the image
    return -torch.nn.functional.max_pool2d(-x[None, None], 2 * w + 1, stride=1)[0, 0]


@dataclass
class Visibility:
    """Per-candidate shares of the tested points (each (S,), fractions of all tested points).

    ``violation``: clearly in front of the observed surface (the sensor would have seen it);
    ``agreement``: within ``margin`` of it; ``occluded``: behind it; the rest is unknown (outside the
    field of view, out of range or at a pixel with no return).
    """

    violation: np.ndarray
    agreement: np.ndarray
    occluded: np.ndarray
    known: np.ndarray


def _signed_gap(image: RangeImage, X: torch.Tensor):
    import torch
    row, col, rng, valid = image.sensor.project(X)
    obs = image.ranges.reshape(-1).index_select(0, (row * image.ranges.shape[1] + col).reshape(-1))
    obs = obs.view(row.shape)
    known = valid & torch.isfinite(obs)
    gap = torch.where(known, obs - rng, torch.zeros_like(rng))
    return gap, known


def signed_gap(image: RangeImage, xyz: np.ndarray):
    """(observed − own) range of points (..., 3) in the image's sensor frame, and whether it is known.

    Positive = the point is in front of what the sensor saw there (free space).
    """
    gap, known = _signed_gap(image, _t(xyz))
    return gap.numpy().astype(np.float64), known.numpy()


def _poses(R, t):
    return _t(np.asarray(R, np.float64).reshape(-1, 3, 3)), _t(np.asarray(t, np.float64).reshape(-1, 3))


def _moved(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    import torch
    return torch.matmul(points, R.transpose(1, 2)) + t[:, None, :]


def statistics(image: RangeImage, points: np.ndarray, R: np.ndarray, t: np.ndarray, margin: float,
               chunk: int = 64) -> Visibility:
    """Visibility of ``points`` (source frame) moved by each pose (R (S,3,3), t (S,3)) into ``image``'s frame."""
    import torch
    Rt, tt = _poses(R, t)
    pts = _t(np.asarray(points, np.float64).reshape(-1, 3))
    S, n = len(Rt), max(len(pts), 1)
    out = {k: torch.zeros(S, dtype=torch.float64) for k in ("violation", "agreement", "occluded", "known")}
    with torch.no_grad():
        for s in range(0, S, chunk):
            gap, known = _signed_gap(image, _moved(pts, Rt[s:s + chunk], tt[s:s + chunk]))
            out["violation"][s:s + chunk] = (known & (gap > margin)).sum(1) / n
            out["agreement"][s:s + chunk] = (known & (gap.abs() <= margin)).sum(1) / n
            out["occluded"][s:s + chunk] = (known & (gap < -margin)).sum(1) / n
            out["known"][s:s + chunk] = known.sum(1) / n
    return Visibility(**{k: v.numpy() for k, v in out.items()})


def _inverse(R: np.ndarray, t: np.ndarray):
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    Rt = np.transpose(R, (0, 2, 1))
    return Rt, -np.einsum("sij,sj->si", Rt, np.asarray(t, np.float64).reshape(-1, 3))


@dataclass
class PairVisibility:
    """Range images of one pair (built once) and the points each side tests against the other."""

    target_image: RangeImage
    source_points: np.ndarray
    source_image: Optional[RangeImage] = None
    target_points: Optional[np.ndarray] = None
    sensor_pose: Optional[np.ndarray] = None    # (4, 4) sensor → cloud frame; None = at the origin

    def _in_sensor(self, R, t):
        """Poses into the cloud frame followed by cloud → sensor frame."""
        R = np.asarray(R, np.float64).reshape(-1, 3, 3)
        t = np.asarray(t, np.float64).reshape(-1, 3)
        if self.sensor_pose is None:
            return R, t
        Ri = self.sensor_pose[:3, :3].T
        return Ri @ R, (t - self.sensor_pose[:3, 3]) @ Ri.T

    @property
    def symmetric(self) -> bool:
        return self.source_image is not None and self.target_points is not None

    def statistics(self, R: np.ndarray, t: np.ndarray, margin: float) -> Visibility:
        """Source into the target image under (R, t); with both images also target into source under
        the inverse, and the two averaged (each direction weighs the same, whatever its point count).
        """
        a = statistics(self.target_image, self.source_points, *self._in_sensor(R, t), margin)
        if not self.symmetric:
            return a
        b = statistics(self.source_image, self.target_points, *self._in_sensor(*_inverse(R, t)), margin)
        return Visibility(**{k: 0.5 * (getattr(a, k) + getattr(b, k)) for k in a.__dataclass_fields__})

    def point_gaps(self, points, R, t, inverse: bool = False):
        """Signed gaps (S, n) and known flags (torch) of arbitrary points of one side (e.g. Deep-PE's
        coarse points): source points into the target image, or (``inverse``) target points into the
        source's image under the inverse pose.
        """
        import torch
        pts = points if isinstance(points, torch.Tensor) else _t(points)
        pts = pts.float().cpu()
        if inverse:
            if self.source_image is None:
                z = torch.zeros((len(R), len(pts)))
                return z, z.bool()
            R, t = _inverse(R, t)
        Rt, tt = _poses(*self._in_sensor(R, t))
        return _signed_gap(self.source_image if inverse else self.target_image, _moved(pts, Rt, tt))


@dataclass
class EitherSense:
    """One pair seen by a parallel scanner looking along +z (``plus``) or along -z (``minus``) of the
    cloud frames. Which one is not known, and both scans share the scanner, so each pose is charged the
    sense under which it violates less: the true pose is near 0 % in the right sense, while a wrong one
    has to be clear of free space in either sense to pass.
    """

    plus: PairVisibility
    minus: PairVisibility

    def statistics(self, R: np.ndarray, t: np.ndarray, margin: float) -> Visibility:
        a, b = self.plus.statistics(R, t, margin), self.minus.statistics(R, t, margin)
        pick = b.violation < a.violation
        return Visibility(**{k: np.where(pick, getattr(b, k), getattr(a, k)) for k in a.__dataclass_fields__})


_FLIP_Z = np.diag([1.0, -1.0, -1.0, 1.0])   # a sensor frame looking along -z of the cloud frame (x kept)


def parallel_scanner(ctx, cfg) -> Optional[EitherSense]:
    """The pair as seen by a parallel-projection scanner along the cloud frames' z axis, in either sense
    (:class:`EitherSense`), with pixels of one voxel and a Config's window and point budget (memoised in
    ctx.cache, like :func:`from_config`); None without both raw clouds.

    For object scans that carry no sensor model: a turntable or arm scan is stored in its scanner's
    frame, whose z axis is the viewing direction (the optical-frame convention, REP 103).
    """
    key = f"visibility/parallel/{cfg.visibility_window}/{cfg.visibility_points}/{cfg.voxel_size}"
    if key in ctx.cache:
        return ctx.cache[key]
    tc, sc = ctx.target_cloud, ctx.source_cloud
    out = None
    if tc is not None and sc is not None and len(tc.points) and len(sc.points):
        both = np.concatenate([np.asarray(tc.points, np.float64), np.asarray(sc.points, np.float64)])
        sides = []
        for E in (None, _FLIP_Z):
            pts = both if E is None else both @ E[:3, :3]          # cloud frame -> that sensor frame
            model = Parallel.covering(pts, float(cfg.voxel_size)).to_dict()
            sides.append(pair_visibility(ctx, cfg.visibility_window, model, cfg.visibility_points, True, E))
        out = EitherSense(*sides)
    ctx.cache[key] = out
    return out


def cloud_sensor(cloud, override: Optional[dict] = None) -> Optional[SensorModel]:
    """The sensor model of a Cloud: ``override`` (a configured model, or ``{"model": "none"}``) wins
    over ``cloud.sensor``.
    """
    d = override if override else getattr(cloud, "sensor", None)
    return sensor_from_dict(d) if d else None


def subsample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """At most ``n`` rows, a seeded uniform subset (the violation share barely moves, the cost does)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if n <= 0 or len(points) <= n:
        return points
    return points[np.sort(np.random.default_rng(seed).choice(len(points), n, replace=False))]


def pair_visibility(ctx, window: int = 1, override: Optional[dict] = None, max_points: int = 2000,
                    symmetric: bool = True, sensor_pose: Optional[np.ndarray] = None) -> Optional[PairVisibility]:
    """Range images of a PairContext's clouds (memoised in ctx.cache); None without a target sensor.

    The target image comes from the raw target cloud (denser than the keypoints); the tested points are
    (at most ``max_points`` of) the keypoints. The source image (symmetric form) needs the source's
    sensor model too.
    """
    E = None if sensor_pose is None or np.allclose(sensor_pose, np.eye(4)) else np.asarray(sensor_pose, np.float64)
    key = (f"visibility/{window}/{max_points}/{symmetric}/{sorted(override.items()) if override else None}/"
           f"{None if E is None else E.round(9).tolist()}")
    if key in ctx.cache:
        return ctx.cache[key]
    tc, sc = ctx.target_cloud, ctx.source_cloud
    ts = cloud_sensor(tc, override) if tc is not None else None
    out = None
    def in_sensor(points):
        p = np.asarray(points, np.float64)
        return p if E is None else (p - E[:3, 3]) @ E[:3, :3]

    if ts is not None:
        memo = getattr(ctx.target, "memo", None)      # the target's image survives across pairs
        mkey = ("range_image", key, repr(ts))
        timg = memo.get(mkey) if memo is not None else None
        if timg is None:
            timg = RangeImage.build(in_sensor(tc.points), ts, window, getattr(tc, "pixels", None))
            if memo is not None:
                memo[mkey] = timg
        ss = cloud_sensor(sc, override) if (sc is not None and symmetric) else None
        simg = RangeImage.build(in_sensor(sc.points), ss, window, getattr(sc, "pixels", None)) \
            if ss is not None else None
        out = PairVisibility(target_image=timg, source_points=subsample(ctx.source.xyz, max_points),
                             source_image=simg,
                             target_points=subsample(ctx.target.xyz, max_points) if simg is not None else None,
                             sensor_pose=E)
    ctx.cache[key] = out
    return out


def from_config(ctx, cfg, window: Optional[int] = None) -> Optional[PairVisibility]:
    """``pair_visibility`` with the sensor, window (unless given), point budget and mount of a Config."""
    from .geometry import make_T, rpy_to_matrix

    pose = [float(x) for x in cfg.sensor_pose]
    E = make_T(rpy_to_matrix(*pose[3:]), np.asarray(pose[:3])) if any(pose) else None
    return pair_visibility(ctx, cfg.visibility_window if window is None else window, cfg.sensor_override(),
                           cfg.visibility_points,
                           cfg.visibility_symmetric, E)
