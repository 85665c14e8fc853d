"""Object-scale data (laser-triangulation scans around statuettes) and the ``none`` hard-negative bin."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from deep_pe_ros.tools.data import BINS, VOXEL, add_cli, generate, iter_pairs, overlap_ratio, run_cli
from deep_pe_ros.tools.data.generate import KINDS, SPLITS
from deep_pe_ros.tools.data.objects import TriangulationScanner, icosphere, make_object
from deep_pe_ros.tools.data.pairs import ObjectParams
from deep_pe_ros.tools.data.primitives import MeshBuilder
from deep_pe_ros.tools.data.sensors import raycasting_scene


def _files(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@pytest.fixture(scope="module")
def object_hi(tmp_path_factory):
    return generate("object", "test", 3, 0, tmp_path_factory.mktemp("obj_hi"), bin="hi", progress=False)


@pytest.fixture(scope="module")
def object_lo(tmp_path_factory):
    return generate("object", "test", 3, 0, tmp_path_factory.mktemp("obj_lo"), bin="lo", progress=False)


@pytest.fixture(scope="module")
def object_none(tmp_path_factory):
    return generate("object", "test", 4, 0, tmp_path_factory.mktemp("obj_none"), bin="none", progress=False)


# --- object pairs ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name,bin", [("object_hi", "hi"), ("object_lo", "lo")])
def test_object_pairs_in_bin_and_fields(name, bin, request):
    d = request.getfixturevalue(name)
    man = json.loads((d / "manifest.json").read_text())
    lo, hi = BINS[bin]
    assert man["kind"] == "object" and man["voxel"] == VOXEL["object"] == 0.002 and man["num_pairs"] == 3
    assert man["params"]["scanner"]["baseline"] == [0.05, 0.15]
    for entry, pair in zip(man["pairs"], iter_pairs(d)):
        assert pair["kind"] == "object" and pair["voxel"] == 0.002 and pair["sensor"] == {}
        assert lo <= entry["overlap"] <= hi
        assert abs(overlap_ratio(pair["src"], pair["tgt"], pair["T"], pair["voxel"]) - pair["overlap"]) < 1e-3
        assert abs(entry["overlap"] - max(entry["overlap_src_tgt"], entry["overlap_tgt_src"])) < 1e-5
        T = pair["T"]
        assert T.dtype == np.float64 and T.shape == (4, 4)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
        assert np.allclose(T[3], [0, 0, 0, 1])
        for key in ("src", "tgt"):
            pts = pair[key]
            assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3
            assert 500 <= len(pts) <= 40000 and np.isfinite(pts).all()
            assert (pts[:, 2] > 0.05).all()  # scanner frame: in front of the camera, z forward
            assert np.linalg.norm(pts, axis=1).max() < 1.5  # object-scale stand-off (<= 1 m)
            # an 8-30 cm object; a base plate reaches 1.4x its half-diagonal: at most 0.6 m across
            assert np.ptp(pts, axis=0).max() < 0.6


@pytest.mark.parametrize("name", ["object_hi", "object_lo"])
def test_object_ground_truth_brings_overlap_together(name, request):
    voxel = VOXEL["object"]
    for pair in iter_pairs(request.getfixturevalue(name)):
        T = pair["T"]
        s = pair["src"].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        d, _ = cKDTree(pair["tgt"].astype(np.float64)).query(s)
        near = d < 1.5 * voxel
        assert near.mean() > 0.05
        assert np.median(d[near]) < 2 * voxel
        assert overlap_ratio(pair["src"], pair["tgt"], T, voxel) == pytest.approx(pair["overlap"], abs=1e-6)
        shifted = T.copy()
        shifted[:3, 3] += [0.015, -0.010, 0.008]  # ten voxels off (smooth surfaces slide: not just a few)
        assert overlap_ratio(pair["src"], pair["tgt"], shifted, voxel) < 0.7 * pair["overlap"]


def test_object_same_seed_same_bytes(tmp_path, object_hi):
    again = generate("object", "test", 3, 0, tmp_path / "a", bin="hi", progress=False)
    assert _files(again) == _files(object_hi)


def test_object_scenes_differ_from_other_kinds_and_splits(tmp_path, object_hi):
    assert "object" in KINDS
    other = generate("object", "val", 1, 0, tmp_path / "v", bin="hi", progress=False)
    man = json.loads((other / "manifest.json").read_text())
    assert man["scene_seeds"][0] == SPLITS["val"]
    a = next(iter_pairs(object_hi))
    b = next(iter_pairs(other))
    assert a["src"].shape != b["src"].shape or not np.array_equal(a["src"], b["src"])


# --- shapes and scanner ----------------------------------------------------------------------------
def test_objects_are_smooth_closed_and_object_sized():
    V, F = icosphere(3)
    assert np.allclose(np.linalg.norm(V, axis=1), 1.0) and len(F) == 20 * 4 ** 3
    for seed in range(4):
        obj = make_object(np.random.default_rng(seed))
        ext = np.ptp(obj.vertices, axis=0).max()
        # the relief adds millimetres; a base plate spans up to 1.4x the object's xy diagonal (≈ 2x its size)
        assert 0.08 <= obj.size <= 0.30 and ext <= (2.0 * obj.size if obj.plate else obj.size + 0.01)
        assert obj.vertices[:, 2].min() > -0.02  # stands on z = 0 (a base plate may reach below)
        e = obj.vertices[obj.triangles[:, [0, 1, 2]]] - obj.vertices[obj.triangles[:, [1, 2, 0]]]
        assert np.median(np.linalg.norm(e, axis=-1)) < 0.004  # finely tessellated: millimetre-smooth


def test_bump_relief_is_local_and_the_wave_relief_is_kept():
    """Bumps displace the surface along its normals by about a millimetre, each only within three radii
    of its centre (with few bumps most of the surface stays put); ``relief`` picks bumps or waves.
    """
    from deep_pe_ros.tools.data.objects import surface_bumps, surface_detail, vertex_normals

    V, F = icosphere(5)
    V = V * 0.1
    moved = surface_bumps(np.random.default_rng(0), V, F)
    h = ((moved - V) * vertex_normals(V, F)).sum(1)
    assert np.allclose(np.linalg.norm(np.cross(moved - V, vertex_normals(V, F)), axis=1), 0.0, atol=1e-9)
    assert 2e-4 < h.std() < 3e-3                                        # millimetre relief everywhere
    few = surface_bumps(np.random.default_rng(0), V, F, spacing=0.05)    # a handful of bumps
    hf = np.abs(((few - V) * vertex_normals(V, F)).sum(1))
    assert (hf > 1e-6).mean() < 0.5
    a = make_object(np.random.default_rng(3), relief="waves")
    rng = np.random.default_rng(3)
    b = make_object(rng, relief="bumps")
    assert a.vertices.shape == b.vertices.shape and not np.allclose(a.vertices, b.vertices)
    assert surface_detail(np.random.default_rng(1), V, F, 0.0) is V
    with pytest.raises(ValueError, match="relief"):
        make_object(np.random.default_rng(0), relief="fractal")


def _wall_scene(occluder: bool):
    mb = MeshBuilder()
    mb.quad(np.array([[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [1.0, 1.0, 0.5], [-1.0, 1.0, 0.5]]))
    if occluder:  # a 2 cm tab in front of the laser (at x = +0.1), outside every camera ray
        mb.quad(np.array([[0.09, -0.01, 0.05], [0.11, -0.01, 0.05], [0.11, 0.01, 0.05], [0.09, 0.01, 0.05]]))
    return raycasting_scene(*mb.arrays())


@pytest.mark.parametrize("occluder", [False, True])
def test_scanner_needs_camera_and_laser_to_see_a_point(occluder):
    scanner = TriangulationScanner()
    p = scanner.render(_wall_scene(occluder), np.eye(4), np.random.default_rng(0), baseline=0.1, half_tan=0.3,
                       spacing=0.002, distance=0.5, graze_deg=85.0, noise=0.0, holes=0, dropout=0.0)
    assert np.allclose(p[:, 2], 0.5, atol=1e-5)  # camera frame, wall at depth 0.5
    shadow = (p[:, 0] > 0.01) & (p[:, 0] < 0.14) & (np.abs(p[:, 1]) < 0.09)
    lit = (p[:, 0] < -0.01) & (np.abs(p[:, 1]) < 0.09)
    assert lit.sum() > 1000
    if occluder:  # the camera sees the wall there, the laser does not reach it
        assert shadow.sum() == 0
    else:
        assert shadow.sum() > 1000


def test_scanner_grazing_cutoff_noise_and_holes():
    scanner = TriangulationScanner()
    mb = MeshBuilder()  # a plane tilted by 80 deg away from the camera
    a = np.deg2rad(80.0)
    u, n = np.array([np.cos(a), 0.0, np.sin(a)]), np.array([0.0, 1.0, 0.0])
    c = np.array([0.0, 0.0, 0.5])
    mb.quad(np.array([c - u - n, c + u - n, c + u + n, c - u + n]))
    scene = raycasting_scene(*mb.arrays())
    kw = dict(baseline=0.0, half_tan=0.02, spacing=0.0005, distance=0.5, holes=0, dropout=0.0, noise=0.0)
    assert len(scanner.render(scene, np.eye(4), np.random.default_rng(0), graze_deg=75.0, **kw)) == 0
    assert len(scanner.render(scene, np.eye(4), np.random.default_rng(0), graze_deg=85.0, **kw)) > 100
    flat = _wall_scene(False)
    kw.update(baseline=0.1, graze_deg=85.0, half_tan=0.2, spacing=0.002)
    clean = scanner.render(flat, np.eye(4), np.random.default_rng(0), **kw)
    kw.update(noise=0.0003, holes=3)
    noisy = scanner.render(flat, np.eye(4), np.random.default_rng(0), **kw)
    assert len(noisy) < len(clean)
    assert 0.0002 < np.std(noisy[:, 2]) < 0.0004


# --- the none bin ----------------------------------------------------------------------------------
def test_object_none_bin(object_none):
    man = json.loads((object_none / "manifest.json").read_text())
    assert man["bin"] == "none" and man["num_pairs"] == 4 and BINS["none"] == (0.0, 0.02)
    for entry, pair in zip(man["pairs"], iter_pairs(object_none)):
        assert entry["overlap"] < 0.02
        assert overlap_ratio(pair["src"], pair["tgt"], pair["T"], pair["voxel"]) < 0.02
        assert np.allclose(pair["T"][:3, :3] @ pair["T"][:3, :3].T, np.eye(3), atol=1e-9)
        assert len(pair["src"]) >= 500 and len(pair["tgt"]) >= 500
    assert {e["tgt_object"] for e in man["pairs"]} <= {0, 1}


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
def test_none_bin_other_kinds(tmp_path, kind):
    d = generate(kind, "test", 1, 0, tmp_path / kind, bin="none", progress=False)
    man = json.loads((d / "manifest.json").read_text())
    for entry, pair in zip(man["pairs"], iter_pairs(d)):
        assert entry["overlap"] < 0.02 and pair["kind"] == kind
        assert overlap_ratio(pair["src"], pair["tgt"], pair["T"], pair["voxel"]) < 0.02
    if kind == "outdoor":
        assert man["params"]["distance"]["none"] == [60.0, 150.0] and man["pairs"][0]["distance"] >= 60.0


def test_outdoor_manifest_params_unchanged_outside_none():
    from deep_pe_ros.tools.data.pairs import OutdoorParams
    assert set(OutdoorParams().to_dict()["distance"]) == {"hi", "lo", "any"}
    assert set(ObjectParams().to_dict()) >= {"scanner", "size", "az_step_deg", "max_points"}


def test_cli_object_none(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="deep-pe")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["data", "generate", "--kind", "object", "--split", "train", "--pairs", "1",
                              "--out", str(tmp_path / "g"), "--bin", "none", "--quiet"])
    assert run_cli(args) == 0
    assert "wrote 1 object pairs" in capsys.readouterr().out


def test_cli_relief_choice(tmp_path):
    """--relief waves gives the object generator before the bumps (its manifest says which); the
    option is for objects only, a one-line error otherwise.
    """
    parser = argparse.ArgumentParser(prog="deep-pe")
    add_cli(parser.add_subparsers(dest="command"))
    base = ["data", "generate", "--split", "val", "--pairs", "1", "--bin", "hi", "--quiet"]
    out = {}
    for relief in ("waves", "bumps", "fine"):
        args = parser.parse_args(base + ["--kind", "object", "--relief", relief, "--out", str(tmp_path / relief)])
        assert run_cli(args) == 0
        man = json.loads((tmp_path / relief / "manifest.json").read_text())
        assert man["params"]["relief"] == relief
        out[relief] = np.load(tmp_path / relief / "pair_00000.npz")["src"]
    assert out["waves"].shape != out["bumps"].shape or not np.allclose(out["waves"], out["bumps"])
    assert out["fine"].shape != out["bumps"].shape or not np.allclose(out["fine"], out["bumps"])
    args = parser.parse_args(base + ["--kind", "indoor", "--relief", "waves", "--out", str(tmp_path / "i")])
    with pytest.raises(ValueError, match="relief: only for --kind object"):
        run_cli(args)


def test_directed_overlap_bins_by_the_sources_share(tmp_path):
    """--overlap directed bins object pairs by the source's share seen by the target (the real dev set's
    rule); the default keeps the larger of both directions, so existing sets do not change. "none" pairs
    share nothing in either direction under both rules.
    """
    parser = argparse.ArgumentParser(prog="deep-pe")
    add_cli(parser.add_subparsers(dest="command"))
    base = ["data", "generate", "--kind", "object", "--split", "val", "--quiet", "--pairs-per-scene", "4"]
    args = parser.parse_args(base + ["--pairs", "4", "--bin", "lo", "--overlap", "directed",
                                     "--out", str(tmp_path / "d")])
    assert run_cli(args) == 0
    man = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert man["params"]["overlap"] == "directed"
    lo, hi = BINS["lo"]
    for entry, pair in zip(man["pairs"], iter_pairs(tmp_path / "d")):
        assert lo <= entry["overlap"] <= hi
        assert abs(entry["overlap"] - entry["overlap_src_tgt"]) < 1e-5
        directed = overlap_ratio(pair["src"], pair["tgt"], pair["T"], pair["voxel"], symmetric=False)
        assert abs(directed - entry["overlap"]) < 1e-3
    args = parser.parse_args(base + ["--pairs", "2", "--bin", "none", "--overlap", "directed",
                                     "--out", str(tmp_path / "n")])
    assert run_cli(args) == 0
    for e in json.loads((tmp_path / "n" / "manifest.json").read_text())["pairs"]:
        assert max(e["overlap_src_tgt"], e["overlap_tgt_src"]) <= BINS["none"][1]
    assert ObjectParams().overlap == "max"
    args = parser.parse_args(["data", "generate", "--kind", "indoor", "--split", "val", "--pairs", "1", "--quiet",
                              "--overlap", "directed", "--out", str(tmp_path / "i")])
    with pytest.raises(ValueError, match="overlap: only for --kind object"):
        run_cli(args)
    with pytest.raises(ValueError, match="overlap: one of"):
        generate("object", "val", 1, 0, tmp_path / "x", bin="lo", progress=False,
                 params=ObjectParams(overlap="both"))


def test_cli_plate_probability(tmp_path):
    """--plate 0 gives objects without the flat base plate (recorded in the manifest, per pair and in the
    params); a value outside [0, 1] or another kind is a one-line error.
    """
    parser = argparse.ArgumentParser(prog="deep-pe")
    add_cli(parser.add_subparsers(dest="command"))
    base = ["data", "generate", "--split", "val", "--pairs", "4", "--bin", "hi", "--quiet"]
    for plate, want in (("0", False), ("1", True)):
        out = tmp_path / f"p{plate}"
        assert run_cli(parser.parse_args(base + ["--kind", "object", "--plate", plate, "--out", str(out)])) == 0
        man = json.loads((out / "manifest.json").read_text())
        assert man["params"]["plate"] == float(plate)
        assert [e["plate"] for e in man["pairs"]] == [want] * 4
    with pytest.raises(ValueError, match=r"^plate: a probability in \[0, 1\], not 1.5$"):
        run_cli(parser.parse_args(base + ["--kind", "object", "--plate", "1.5", "--out", str(tmp_path / "x")]))
    with pytest.raises(ValueError, match="plate: only for --kind object"):
        run_cli(parser.parse_args(base + ["--kind", "indoor", "--plate", "0", "--out", str(tmp_path / "i")]))
