"""The learned matching descriptor: invariance by construction, the rows it describes, the parameter."""

from __future__ import annotations

import numpy as np
import pytest

from deep_pe_ros import descriptor, features, matching
from deep_pe_ros.config import ConfigError, preset
from deep_pe_ros.geometry import random_rotation
from deep_pe_ros.pipeline import prepare
from deep_pe_ros.structures import Cloud


def _surface(n=4000, seed=0):
    """A bumpy open surface (a height field), so every patch differs from its neighbours."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    z = 0.15 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1]) + 0.05 * np.sin(9 * xy[:, 1])
    return np.c_[xy, z + 2.0].astype(np.float32)


def _features(points, voxel=0.05):
    cfg = preset("indoor", voxel_size=voxel)
    return features.from_config(points, cfg, viewpoint=(0.0, 0.0, 0.0))


def test_patch_inputs_are_rotation_and_scale_invariant():
    pts = _surface()
    f = _features(pts)
    x, m = descriptor.patch_inputs(f.xyz, f.normals, f.fpfh, f.voxel_size, None, 32, 6.0)
    R = random_rotation(np.random.default_rng(1))
    for scale in (1.0, 3.0):
        xyz2 = scale * (f.xyz.astype(np.float64) @ R.T)
        x2, m2 = descriptor.patch_inputs(xyz2, f.normals @ R.T, f.fpfh, scale * f.voxel_size, None, 32, 6.0)
        assert np.array_equal(m, m2)
        np.testing.assert_allclose(x2, x, atol=1e-4)
    assert m.sum(1).min() >= 1 and m[:, 0].all()            # the centre is always its own first neighbour
    assert x.shape == (len(f), 32, descriptor.GEOMETRY_CHANNELS + descriptor.FPFH_CHANNELS)


def test_shipped_descriptor_is_invariant_and_unit():
    pts = _surface()
    f = _features(pts)
    model = descriptor.get()
    rows = np.arange(0, len(f), 7)
    d = model.describe(f.xyz, f.normals, f.fpfh, f.voxel_size, rows)
    R = random_rotation(np.random.default_rng(2))
    d2 = model.describe(f.xyz @ R.T, f.normals @ R.T, f.fpfh, f.voxel_size, rows)
    assert d.shape == (len(rows), model.dim)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(d2, d, atol=1e-4)
    # describing a subset gives the same rows as describing everything
    np.testing.assert_allclose(model.describe(f.xyz, f.normals, f.fpfh, f.voxel_size)[rows], d, atol=1e-6)


def test_learned_features_describe_only_the_matched_source_rows():
    rng = np.random.default_rng(3)
    src = _surface(6000, seed=4)
    R = random_rotation(rng, max_deg=30)
    tgt = (src @ R.T + np.array([0.1, -0.05, 0.02])).astype(np.float32)
    cfg = preset("indoor", voxel_size=0.03, max_correspondences=300, features="learned", evaluator="cc")
    prep = prepare(Cloud(src), Cloud(tgt), cfg)
    fs, ft = prep.ctx.source, prep.ctx.target
    assert len(fs) > 300
    rows = matching.source_rows(len(fs), 300, cfg.seed)
    described = np.linalg.norm(fs.desc, axis=1) > 0
    assert np.array_equal(np.nonzero(described)[0], rows)
    assert (np.linalg.norm(ft.desc, axis=1) > 0).all()
    assert np.array_equal(prep.ctx.corr.src_idx, rows)
    assert "descriptor" in prep.timings_ms
    # with FPFH (the indoor preset's), no descriptor is computed
    plain = prepare(Cloud(src), Cloud(tgt), cfg.replace(features="fpfh"))
    assert plain.ctx.source.desc is None and "descriptor" not in plain.timings_ms


def test_features_parameter_is_validated():
    with pytest.raises(ConfigError, match="features"):
        preset("indoor", features="sift")
    # the presets' choice (benchmarks/features): learned for LiDAR, FPFH for rooms and objects
    assert [preset(n).features for n in ("indoor", "object", "outdoor")] == ["fpfh", "fpfh", "learned"]


def test_missing_descriptor_weights_is_a_clear_error(tmp_path):
    with pytest.raises(Exception, match="descriptor weights not found"):
        descriptor.LearnedDescriptor(str(tmp_path / "none.pt"))
    # the parameter is refused when it is set, not at the first registration
    with pytest.raises(ConfigError, match="descriptor_weights: file not found"):
        preset("indoor", features="learned", descriptor_weights=str(tmp_path / "none.pt"))
    assert preset("indoor", descriptor_weights=str(tmp_path / "none.pt")).features == "fpfh"   # unused: not checked


def test_indexed_forward_equals_the_training_forward():
    import torch

    f = _features(_surface())
    model = descriptor.get()
    rows = np.arange(0, len(f), 5)
    x, m = descriptor.patch_inputs(f.xyz, f.normals, f.fpfh, f.voxel_size, rows, model.k, model.radius_factor)
    with torch.no_grad():
        ref = model.net(torch.from_numpy(x), torch.from_numpy(m), torch.from_numpy(f.fpfh[rows])).numpy()
    np.testing.assert_allclose(model.describe(f.xyz, f.normals, f.fpfh, f.voxel_size, rows), ref, atol=1e-5)


def test_union_of_descriptors_keeps_every_fpfh_match_once():
    rng = np.random.default_rng(5)
    src = _surface(5000, seed=6)
    R = random_rotation(rng, max_deg=30)
    tgt = (src @ R.T + np.array([0.05, 0.0, 0.1])).astype(np.float32)
    cfg = preset("indoor", voxel_size=0.03, max_correspondences=400, evaluator="cc")
    fpfh = prepare(Cloud(src), Cloud(tgt), cfg).ctx.corr
    both = prepare(Cloud(src), Cloud(tgt), cfg.replace(features="fpfh+learned")).ctx.corr
    learned = prepare(Cloud(src), Cloud(tgt), cfg.replace(features="learned")).ctx.corr
    n = len(fpfh)
    assert np.array_equal(both.src_idx[:n], fpfh.src_idx) and np.array_equal(both.tgt_idx[:n], fpfh.tgt_idx)
    pairs = set(zip(both.src_idx.tolist(), both.tgt_idx.tolist()))
    assert len(pairs) == len(both)                                        # no match twice
    assert pairs == set(zip(fpfh.src_idx.tolist(), fpfh.tgt_idx.tolist())) | set(
        zip(learned.src_idx.tolist(), learned.tgt_idx.tolist()))
    assert n < len(both) <= 2 * n
    np.testing.assert_allclose(both.Q, tgt_points(both, prepare(Cloud(src), Cloud(tgt), cfg).ctx.target))


def tgt_points(corr, target):
    return target.xyz[corr.tgt_idx]
