import warnings

import numpy as np
import pytest

from deep_pe_ros import clouds
from deep_pe_ros.clouds import CloudError


def _pts(n=500, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3)).astype(np.float32)


@pytest.mark.parametrize("suffix", [".npy", ".npz", ".ply", ".pcd", ".bin", ".txt"])
def test_round_trip_every_format(tmp_path, suffix):
    pts = _pts()
    path = tmp_path / f"cloud{suffix}"
    clouds.save(path, pts)
    got = clouds.load(path)
    assert got.points.shape == (500, 3)
    np.testing.assert_allclose(got.points, pts, atol=1e-5)


def test_extra_columns_and_nan_dropped(tmp_path):
    pts = np.hstack([_pts(100), np.ones((100, 2), np.float32)])
    pts[3, 1] = np.nan
    pts[7, 0] = np.inf
    np.save(tmp_path / "c.npy", pts)
    got = clouds.load(tmp_path / "c.npy")
    assert got.points.shape == (98, 3)


def test_kitti_bin_layout(tmp_path):
    raw = np.arange(40, dtype=np.float32).reshape(10, 4)
    raw.tofile(tmp_path / "scan.bin")
    got = clouds.load(tmp_path / "scan.bin")
    np.testing.assert_array_equal(got.points, raw[:, :3])


def test_npz_key_selection(tmp_path):
    np.savez(tmp_path / "p.npz", src=_pts(50), tgt=_pts(60, 1))
    assert len(clouds.load(tmp_path / "p.npz")) == 50
    assert len(clouds.load(tmp_path / "p.npz", key="tgt")) == 60
    with pytest.raises(CloudError, match="no array"):
        clouds.load(tmp_path / "p.npz", key="nope")


@pytest.mark.parametrize("name,content,match", [
    ("missing.npy", None, "no such file"),
    ("c.xyzw", b"1 2 3", "unknown point cloud format"),
    ("bad.npy", b"not numpy at all", "cannot read"),
    ("empty.ply", b"", "no points"),
    ("short.bin", b"\x00" * 12, "multiple of 16"),
    ("empty.txt", b"", "no points"),
    ("comments.xyz", b"# x y z\n", "no points"),
])
def test_bad_files(tmp_path, name, content, match):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with warnings.catch_warnings(record=True) as seen:      # the one-line error is all the user sees
        warnings.simplefilter("always")
        with pytest.raises(CloudError, match=match):
            clouds.load(path)
    assert not seen, [str(w.message) for w in seen]


def test_clean_rejects_empty_and_bad_shapes():
    with pytest.raises(CloudError, match="no finite points"):
        clouds.clean(np.full((5, 3), np.nan))
    with pytest.raises(CloudError, match="N×3"):
        clouds.clean(np.zeros((5, 2)))
    with pytest.raises(CloudError, match="N×3"):
        clouds.clean(np.zeros(5))


def test_degenerate_extent():
    line = np.zeros((100, 3), np.float32)
    line[:, 0] = np.linspace(0, 1, 100)
    with pytest.raises(CloudError, match="degenerate"):
        clouds.check_extent(line, 0.05)
    clouds.check_extent(_pts(), 0.05)


def test_voxel_downsample_centroids():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.51, 0.51, 0.51]], np.float32)
    out = clouds.voxel_downsample(pts, 0.1)
    assert len(out) == 2
    got = sorted(map(tuple, np.round(out, 4)))
    assert got[0] == pytest.approx((0.02, 0.02, 0.02), abs=1e-4)
