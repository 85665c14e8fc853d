"""PointCloud2 codec: every datatype, layouts, byte orders, organized clouds and every malformed case.

Messages are packed point by point with ``struct`` so the expected bytes do not share code with the
numpy decoder under test.
"""

import array
import math
import struct

import numpy as np
import pytest

from deep_pe_ros.ros import pointcloud2 as pc2
from deep_pe_ros.ros.pointcloud2 import PointCloudError, describe, read_xyz, to_pointcloud2

DATATYPES, FLOAT32, FLOAT64 = pc2.DATATYPES, pc2.FLOAT32, pc2.FLOAT64
INT8, INT16, INT32, UINT8, UINT16, UINT32 = pc2.INT8, pc2.INT16, pc2.INT32, pc2.UINT8, pc2.UINT16, pc2.UINT32

sensor_msgs = pytest.importorskip("sensor_msgs.msg")
PointCloud2, PointField = sensor_msgs.PointCloud2, sensor_msgs.PointField

STRUCT = {INT8: "b", UINT8: "B", INT16: "h", UINT16: "H", INT32: "i", UINT32: "I", FLOAT32: "f", FLOAT64: "d"}


def pack_cloud(points, fields, point_step, *, height=1, row_pad=0, bigendian=False, pad_byte=0xAB):
    """Build a PointCloud2; ``fields`` is [(name, datatype, offset)], ``points`` rows follow ``fields``."""
    points = list(points)
    width = len(points) // height
    row_step = width * point_step + row_pad
    buf = bytearray([pad_byte]) * (row_step * height)
    order = ">" if bigendian else "<"
    for i, row in enumerate(points):
        base = (i // width) * row_step + (i % width) * point_step
        for (_, dt, off), v in zip(fields, row):
            struct.pack_into(order + STRUCT[dt], buf, base + off, v)
    msg = PointCloud2()
    msg.header.frame_id = "cam"
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=n, datatype=dt, offset=off, count=1) for n, dt, off in fields]
    msg.point_step, msg.row_step = point_step, row_step
    msg.is_bigendian = bigendian
    msg.data = bytes(buf)
    return msg


def xyz_fields(dt, size):
    return [("x", dt, 0), ("y", dt, size), ("z", dt, 2 * size)]


@pytest.mark.parametrize("bigendian", [False, True], ids=["le", "be"])
@pytest.mark.parametrize("dt", sorted(DATATYPES), ids=lambda d: STRUCT[d])
def test_every_datatype_both_byte_orders(dt, bigendian):
    size = struct.calcsize(STRUCT[dt])
    signed = STRUCT[dt] in "bhifd"
    vals = [(1, 2, 3), (0, 5, 7), ((-4 if signed else 4), 100, 127)]
    if dt in (UINT16, INT16, UINT32, INT32):
        vals.append((300, (-1234 if signed else 1234), 32000))
    if dt in (FLOAT32, FLOAT64):
        vals.append((0.5, -2.25, 1e3))
    msg = pack_cloud(vals, xyz_fields(dt, size), 3 * size, bigendian=bigendian)
    got = read_xyz(msg)
    assert got.dtype == np.float64 and got.shape == (len(vals), 3)
    np.testing.assert_array_equal(got, np.array(vals, dtype=np.float64))


def test_offsets_padding_and_extra_fields():
    # z first, x at an unaligned offset, y as float64, an intensity and rgb field in between.
    fields = [("z", FLOAT32, 0), ("intensity", UINT8, 4), ("x", FLOAT32, 5), ("y", FLOAT64, 12),
              ("rgb", UINT32, 20)]
    rows = [(3.0, 9, 1.0, 2.0, 0xFF00FF), (-6.5, 1, 4.25, -5.0, 7)]
    msg = pack_cloud(rows, fields, point_step=32)
    got = read_xyz(msg)
    np.testing.assert_array_equal(got, [[1.0, 2.0, 3.0], [4.25, -5.0, -6.5]])


def test_organized_cloud_with_row_padding_and_nans():
    h, w = 3, 4
    rows = []
    for r in range(h):
        for c in range(w):
            rows.append((float(c), float(r), 1.0 + r * w + c))
    rows[5] = (math.nan, 1.0, 1.0)          # dropped
    rows[10] = (1.0, math.inf, 1.0)         # dropped
    msg = pack_cloud(rows, xyz_fields(FLOAT32, 4) + [("pad", UINT8, 12)], point_step=16, height=h,
                     row_pad=7, pad_byte=0xFF)
    assert msg.row_step == w * 16 + 7
    got = read_xyz(msg)
    keep = [i for i in range(h * w) if i not in (5, 10)]
    np.testing.assert_array_equal(got, np.array(rows, dtype=np.float64)[keep])
    # Keeping non-finite points preserves the full row-major grid.
    assert read_xyz(msg, skip_nonfinite=False).shape == (h * w, 3)
    # The grid position of each kept point (the organized cloud's own range image).
    pts, pixels = read_xyz(msg, return_pixels=True)
    np.testing.assert_array_equal(pts, got)
    np.testing.assert_array_equal(pixels, np.array([divmod(i, w) for i in keep]))
    flat = pack_cloud(rows[:4], xyz_fields(FLOAT32, 4), point_step=12, height=1)
    assert read_xyz(flat, return_pixels=True)[1] is None       # unorganized: no grid


def test_big_endian_organized_float64():
    rows = [(float(i), -float(i), 0.125 * i) for i in range(6)]
    msg = pack_cloud(rows, xyz_fields(FLOAT64, 8), point_step=24, height=2, row_pad=8, bigendian=True)
    np.testing.assert_array_equal(read_xyz(msg), np.array(rows))


def test_rclpy_array_data_and_raw_bytes_agree():
    rows = [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)]
    msg = pack_cloud(rows, xyz_fields(FLOAT32, 4), 12)
    assert isinstance(msg.data, array.array)   # what rclpy hands to a callback
    np.testing.assert_array_equal(read_xyz(msg), rows)


def test_encoder_round_trip_and_layout():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(1000, 3)).astype(np.float32)
    msg = to_pointcloud2(pts, frame_id="map")
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 1000, 12, 12000)
    assert [f.name for f in msg.fields] == ["x", "y", "z"] and msg.is_dense and not msg.is_bigendian
    assert msg.header.frame_id == "map"
    np.testing.assert_array_equal(read_xyz(msg, dtype=np.float32), pts)
    assert "1000x1" in describe(msg)


def test_decoder_is_vectorised():
    import time

    msg = to_pointcloud2(np.random.default_rng(1).normal(size=(300_000, 3)))
    t0 = time.perf_counter()
    assert read_xyz(msg).shape == (300_000, 3)
    assert time.perf_counter() - t0 < 1.0


def _good():
    return pack_cloud([(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)], xyz_fields(FLOAT32, 4), 12)


def _with(**changes):
    msg = _good()
    for k, v in changes.items():
        setattr(msg, k, v)
    return msg


MALFORMED = {
    "empty width": (lambda: _with(width=0, row_step=0, data=b""), "empty"),
    "empty height": (lambda: _with(height=0, data=b""), "empty"),
    "no z field": (lambda: _with(fields=[PointField(name="x", datatype=FLOAT32, offset=0, count=1),
                                         PointField(name="y", datatype=FLOAT32, offset=4, count=1)]),
                   "no field z"),
    "no fields": (lambda: _with(fields=[]), "no field x/y/z"),
    "datatype 0": (lambda: _with(fields=[PointField(name=n, datatype=0 if n == "y" else FLOAT32,
                                                    offset=4 * i, count=1) for i, n in enumerate("xyz")]),
                   "unsupported"),
    "datatype 9": (lambda: _with(fields=[PointField(name=n, datatype=9, offset=4 * i, count=1)
                                         for i, n in enumerate("xyz")]), "unsupported"),
    "short data": (lambda: _with(data=bytes(20)), r"data has 20 bytes, expected row_step\*height"),
    "short organized data": (lambda: _with(height=2, width=1, row_step=16, data=bytes(24)), "32"),
    "row_step too small": (lambda: _with(row_step=12), "row_step"),
    "point_step zero": (lambda: _with(point_step=0), "point_step"),
    "field past point_step": (lambda: _with(point_step=10, row_step=20), "does not fit"),
    "all NaN": (lambda: to_pointcloud2(np.full((5, 3), np.nan)), "no finite points"),
    "all Inf": (lambda: to_pointcloud2(np.full((5, 3), np.inf)), "no finite points"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_raises_pointcloud_error(case):
    make, words = MALFORMED[case]
    with pytest.raises(PointCloudError, match=words) as info:
        read_xyz(make())
    assert isinstance(info.value, ValueError) and "\n" not in str(info.value)
