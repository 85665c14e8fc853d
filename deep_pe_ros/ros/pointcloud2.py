"""sensor_msgs/PointCloud2 ⇄ numpy without sensor_msgs_py.

Decoding builds one strided numpy view per coordinate straight over the message buffer (offset =
field offset, strides = (row_step, point_step)), so any field layout, padding, byte order, row padding
and all eight PointField datatypes cost one vectorised copy. sensor_msgs_py is not used even when
installed: its ``read_points`` ignores ``row_step`` padding of organized clouds and raises plain
errors, and one code path is easier to trust than two.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

# PointField datatype constants (sensor_msgs/msg/PointField) → numpy scalar type.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES = {
    INT8: np.int8, UINT8: np.uint8, INT16: np.int16, UINT16: np.uint16,
    INT32: np.int32, UINT32: np.uint32, FLOAT32: np.float32, FLOAT64: np.float64,
}
DATATYPE_NAMES = {INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16",
                  INT32: "INT32", UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64"}


class PointCloudError(ValueError):
    """A PointCloud2 message that cannot be turned into xyz points; the message says why."""


def field_dtype(datatype: int, bigendian: bool) -> np.dtype:
    """The numpy dtype of one PointField element in the message's byte order."""
    if datatype not in DATATYPES:
        raise PointCloudError(f"unsupported PointField datatype {datatype} (expected 1..8)")
    return np.dtype(DATATYPES[datatype]).newbyteorder(">" if bigendian else "<")


def _buffer(data) -> memoryview:
    """The message's data as a flat byte view (rclpy gives array.array('B'); tests may pass bytes)."""
    if isinstance(data, np.ndarray):
        return memoryview(np.ascontiguousarray(data, dtype=np.uint8)).cast("B")
    try:
        return memoryview(data).cast("B")
    except TypeError:
        return memoryview(bytes(data))


def read_xyz(msg, fields: Sequence[str] = ("x", "y", "z"), dtype=np.float64,
             skip_nonfinite: bool = True, return_pixels: bool = False):
    """(N, 3) points of a PointCloud2, row-major over (height, width); NaN/Inf points dropped.

    ``return_pixels``: also return the (N, 2) row/column of each kept point in an organized cloud
    (height > 1), None for an unorganized one — the grid is the cloud's own range image.

    Integer fields are cast, not scaled. Raises PointCloudError for anything that is not a usable cloud:
    empty, no x/y/z field, unsupported datatype, a field beyond point_step, row_step smaller
    than a row, data shorter than row_step*height, or no finite point left.
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height <= 0 or width <= 0:
        raise PointCloudError(f"empty cloud (width={width}, height={height})")
    if point_step <= 0:
        raise PointCloudError(f"point_step must be > 0, got {point_step}")
    if row_step < width * point_step:
        raise PointCloudError(
            f"row_step {row_step} is smaller than width*point_step = {width * point_step}")
    buf = _buffer(msg.data)
    need = row_step * height
    if len(buf) < need:
        raise PointCloudError(
            f"data has {len(buf)} bytes, expected row_step*height = {row_step}*{height} = {need}")
    by_name = {}
    for f in msg.fields:
        by_name.setdefault(f.name, f)  # first definition wins, as in PCL
    missing = [n for n in fields if n not in by_name]
    if missing:
        have = ", ".join(f.name for f in msg.fields) or "none"
        raise PointCloudError(f"no field {'/'.join(missing)} (fields: {have})")
    big = bool(msg.is_bigendian)
    out = np.empty((height, width, len(fields)), dtype=dtype)
    for i, name in enumerate(fields):
        f = by_name[name]
        try:
            dt = field_dtype(int(f.datatype), big)
        except PointCloudError as e:
            raise PointCloudError(f"field '{name}': {e}") from None
        if int(f.offset) < 0 or int(f.offset) + dt.itemsize > point_step:
            raise PointCloudError(f"field '{name}' (offset {f.offset}, {dt.itemsize} bytes) does not fit "
                                  f"in point_step {point_step}")
        view = np.ndarray((height, width), dtype=dt, buffer=buf, offset=int(f.offset),
                          strides=(row_step, point_step))
        with np.errstate(invalid="ignore"):   # a signalling NaN warns in the cast; NaNs are dropped below
            out[:, :, i] = view
    pts = out.reshape(-1, len(fields))
    pixels = None
    if return_pixels and height > 1:
        rows, cols = np.divmod(np.arange(height * width), width)
        pixels = np.stack([rows, cols], 1)
    if skip_nonfinite:
        total = len(pts)
        keep = np.isfinite(pts).all(axis=1)
        pts = pts[keep]
        pixels = pixels[keep] if pixels is not None else None
        if len(pts) == 0:
            raise PointCloudError(f"no finite points (all {total} are NaN/Inf)")
    return (pts, pixels) if return_pixels else pts


def to_pointcloud2(points: np.ndarray, frame_id: str = "", stamp=None):
    """An unorganized x/y/z FLOAT32 PointCloud2 (point_step 12, little-endian) from (N, 3) points."""
    from sensor_msgs.msg import PointCloud2, PointField

    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3), dtype="<f4")
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.height = 1
    msg.width = int(len(pts))
    msg.fields = [PointField(name=n, offset=4 * i, datatype=FLOAT32, count=1) for i, n in enumerate("xyz")]
    msg.is_bigendian = False
    msg.point_step = 12
    msg.row_step = 12 * msg.width
    msg.is_dense = bool(np.isfinite(pts).all())
    msg.data = pts.tobytes()
    return msg


def describe(msg) -> str:
    """One-line summary of a cloud's layout, for log messages."""
    fields = ",".join(
        f"{f.name}:{DATATYPE_NAMES.get(int(f.datatype), f.datatype)}@{f.offset}" for f in msg.fields)
    return (f"{msg.width}x{msg.height} point_step={msg.point_step} row_step={msg.row_step} "
            f"bigendian={bool(msg.is_bigendian)} fields=[{fields}] bytes={len(msg.data)}")
