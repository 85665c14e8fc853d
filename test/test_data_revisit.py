"""LiDAR revisit pairs (``--kind outdoor --bin revisit``): distance range, headings, ground truth, sensor
height, seeds of the committed sets, argument errors, and the bench report's distance / heading bins.

The fixture is the first 12 pairs (3 streets) of the committed test set ``datasets/test/outdoor_revisit``
(benchmarks/run.sh): a data set is a prefix of a larger one with the same seed.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from deep_pe_ros.geometry import make_T, rotation_about
from deep_pe_ros.tools.bench.report import groups_of, revisit_bins, write_report
from deep_pe_ros.tools.bench.runner import BenchOptions
from deep_pe_ros.tools.data import SPLITS, RevisitParams, add_cli, generate, iter_pairs, run_cli, split_range
from deep_pe_ros.tools.data.generate import scene_seed
from deep_pe_ros.tools.data.pairs import revisit_direction, voxel_down

REPO = Path(__file__).resolve().parents[1]
SEED = 50000          # the revisit sets' offset in their split (benchmarks/run.sh, training/run.sh)


@pytest.fixture(scope="module")
def revisits(tmp_path_factory):
    d = generate("outdoor", "test", 12, SEED, tmp_path_factory.mktemp("revisit"), bin="revisit", progress=False)
    return d, json.loads((d / "manifest.json").read_text())


def _yaw_deg(R: np.ndarray) -> float:
    return float(np.rad2deg(np.arctan2(R[1, 0], R[0, 0])) % 360.0)


def test_revisit_pairs_are_5_to_30_m_apart(revisits):
    d, man = revisits
    assert man["bin"] == "revisit" and man["num_pairs"] == 12 and len(man["scene_seeds"]) == 3
    assert man["params"]["revisit"]["distance"] == [5.0, 30.0] and "heading_definition" in man
    dist = []
    for entry, pair in zip(man["pairs"], iter_pairs(d)):
        t = float(np.linalg.norm(pair["T"][:3, 3]))
        assert 5.0 <= t <= 30.0 and abs(entry["distance"] - t) < 1e-3
        assert 0.10 <= pair["overlap"] <= 1.0
        dist.append(t)
    assert max(dist) - min(dist) > 12.0          # spread over the range, not one separation


def test_headings_cover_all_directions_and_match_the_ground_truth(revisits):
    d, man = revisits
    heads = []
    for entry, pair in zip(man["pairs"], iter_pairs(d)):
        # heading_deg: the target sensor's yaw in the source frame, the rotation of T^-1 (up to tilt)
        yaw = _yaw_deg(pair["T"][:3, :3].T)
        assert abs((yaw - entry["heading_deg"] + 180.0) % 360.0 - 180.0) < 0.01
        assert entry["direction"] == revisit_direction(entry["heading_deg"])
        heads.append(entry["heading_deg"])
    dirs = [e["direction"] for e in man["pairs"]]
    assert {"same", "crossing", "opposite"} <= set(dirs), dirs
    assert len(set(np.floor(np.array(heads) / 90.0).astype(int))) == 4, heads   # every quadrant of [0, 360)
    assert revisit_direction(180.0) == "opposite" and revisit_direction(350.0) == "same"
    assert revisit_direction(-90.0) == "crossing"


def _plane_residual(src, tgt, T) -> float:
    """Median distance of T·src (voxel centroids) to the plane through its 8 nearest target points."""
    s = voxel_down(src.astype(np.float64), 0.3) @ T[:3, :3].T + T[:3, 3]
    dist, idx = cKDTree(tgt).query(s, k=8, distance_upper_bound=0.5)
    ok = np.isfinite(dist).all(1)
    nb = tgt[idx[ok]].astype(np.float64)
    c = nb.mean(1)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb - c[:, None], nb - c[:, None]))
    return float(np.median(np.abs(((s[ok] - c) * vec[:, :, 0]).sum(1))))


def test_ground_truth_maps_the_overlap_onto_the_target(revisits):
    d, _ = revisits
    wrong = make_T(rotation_about([0.2, 0.3, 1.0], np.deg2rad(1.0)), [0.3, -0.2, 0.15])
    for k, pair in enumerate(iter_pairs(d)):
        if k % 3:                                  # four pairs are enough
            continue
        good = _plane_residual(pair["src"], pair["tgt"], pair["T"])
        assert good < 0.03, good                   # range noise 2 cm per point
        assert _plane_residual(pair["src"], pair["tgt"], wrong @ pair["T"]) > 3 * good


def test_sensor_height_is_realistic(revisits):
    d, man = revisits
    lo, hi = man["params"]["revisit"]["height"]
    assert 1.3 <= lo < 1.73 < hi <= 2.2              # car roof mounts around KITTI's 1.73 m
    heights = []
    for entry, pair in zip(man["pairs"], iter_pairs(d)):
        assert lo <= entry["sensor_height"] <= hi
        p = pair["src"]
        near = (np.hypot(p[:, 0], p[:, 1]) < 6.0) & (p[:, 2] < -1.0)   # the ground ring around the car
        heights.append(-float(np.median(p[near, 2])))
        assert abs(heights[-1] - entry["sensor_height"]) < 0.15
    assert max(heights) - min(heights) > 0.1


def _generate_commands():
    """(file, split, seed, pairs, bin, out, lidar) of every `data generate --kind outdoor` in the two run.sh
    files.
    """
    out = []
    for f in ("benchmarks/run.sh", "training/run.sh"):
        for line in (REPO / f).read_text().splitlines():
            if "--kind outdoor" not in line or line.lstrip().startswith("#"):
                continue
            opt = dict(re.findall(r"--(split|seed|pairs|bin|out|lidar) (\S+)", line))
            gen = re.match(r"\s*gen (\S+)", line)            # benchmarks/run.sh: gen OUT ARGS...
            opt.setdefault("out", gen.group(1) if gen else "")
            out.append((f, opt["split"], int(opt["seed"]), int(opt["pairs"]), opt.get("bin", "any"), opt["out"],
                        opt.get("lidar", "hdl64")))
    return out


def test_revisit_sets_use_seeds_disjoint_from_training_and_each_other():
    cmds = _generate_commands()
    rv = {c[5]: c for c in cmds if c[4] == "revisit"}
    assert {c[1] for c in rv.values()} == {"train", "val", "test"}, rv      # train: the outdoor head's ranking
    test_set = next(c for c in rv.values() if c[1] == "test")
    assert test_set[0] == "benchmarks/run.sh" and test_set[5] == "datasets/test/outdoor_revisit"
    assert test_set[3] == 60 and any(c[1] == "val" and c[0] == "training/run.sh" for c in rv.values())

    def scenes(c):  # every scene seed the set can use (the generator gives up after max(40, 25 * pairs))
        return range(scene_seed(c[1], c[2], 0), scene_seed(c[1], c[2], max(40, 25 * c[3]) - 1) + 1)

    train = split_range("train")
    for c in rv.values():
        r = scenes(c)
        assert r.start >= SPLITS[c[1]] and r.stop <= split_range(c[1]).stop
        if c[1] != "train":
            assert r.start >= train.stop                  # a val or test revisit is never on a training street
        for other in cmds:
            if other[5] != c[5] and other[1] == c[1]:     # another outdoor set of the same split
                if other[1:5] == c[1:5] and other[6] != c[6]:
                    continue    # the same set scanned with another LiDAR layout (benchmarks/lidar_beams)
                o = scenes(other)
                assert r.stop <= o.start or o.stop <= r.start, (c, other)
    assert any(c[6] != "hdl64" for c in cmds)             # the layout study's sets are among the parsed ones


@pytest.mark.parametrize("kwargs,match", [
    ({"kind": "indoor"}, "only for --kind outdoor"),
    ({"kind": "object"}, "only for --kind outdoor"),
    ({"bin": "any", "params": "revisit"}, "need bin revisit"),
])
def test_revisit_argument_errors(tmp_path, kwargs, match):
    from deep_pe_ros.tools.data import OutdoorParams

    args = {"kind": "outdoor", "split": "test", "pairs": 1, "seed": 0, "out": tmp_path / "f", "bin": "revisit",
            "progress": False, **kwargs}
    if args.get("params") == "revisit":
        args["params"] = OutdoorParams(revisit=RevisitParams())
    with pytest.raises(ValueError, match=match):
        generate(**args)
    assert not list(tmp_path.glob("f/pair_*.npz"))


@pytest.mark.parametrize("knob", [{"distance": (30.0, 5.0)}, {"distance": (0.0, 10.0)}, {"height": (2.0, 1.5)},
                                  {"heading_deg": (0.0, 400.0)}, {"heading_deg": (90.0, 90.0)}])
def test_malformed_revisit_params(knob):
    with pytest.raises(ValueError, match=next(iter(knob)).split("_")[0]):
        RevisitParams(**knob)


def _parse(tmp_path, *extra):
    parser = argparse.ArgumentParser(prog="deep-pe")
    add_cli(parser.add_subparsers(dest="command"))
    return parser.parse_args(["data", "generate", "--kind", "outdoor", "--split", "val", "--pairs", "1",
                              "--out", str(tmp_path / "g"), "--quiet", *extra])


def test_cli_revisit_and_its_distance_option(tmp_path, capsys):
    args = _parse(tmp_path, "--bin", "revisit", "--distance", "6,9", "--seed", str(SEED))
    assert run_cli(args) == 0
    out = capsys.readouterr().out
    assert "wrote 1 outdoor pairs" in out and "m apart" in out
    man = json.loads((tmp_path / "g" / "manifest.json").read_text())
    assert man["params"]["revisit"]["distance"] == [6.0, 9.0] and 6.0 <= man["pairs"][0]["distance"] <= 9.0
    for extra, match in ((("--bin", "revisit", "--distance", "30,5"), "distance: need 0 < min < max"),
                         (("--bin", "revisit", "--distance", "ten"), "distance: expected MIN,MAX"),
                         (("--bin", "revisit", "--distance", "1,2,3"), "distance: expected MIN,MAX"),
                         (("--bin", "any", "--distance", "5,30"), "only for --kind outdoor --bin revisit")):
        with pytest.raises(ValueError, match=match):
            run_cli(_parse(tmp_path, *extra))


def test_cli_lidar_beam_layouts(tmp_path):
    """--lidar vlp16 scans the same street with 16 beams over +-15 deg: the scans hold only those elevations
    (the sensor record says so), fewer points than the default HDL-64E, and --lidar with revisit distances
    works together; another kind refuses it.
    """
    from deep_pe_ros.tools.data.store import load_pair

    elev = {}
    for lidar in ("hdl64", "vlp16"):
        out = tmp_path / lidar
        assert run_cli(_parse(out, "--bin", "revisit", "--distance", "6,9", "--seed", str(SEED), "--lidar", lidar)) == 0
        man = json.loads((out / "g" / "manifest.json").read_text())
        assert man["params"]["revisit"]["distance"] == [6.0, 9.0]
        p = load_pair(out / "g" / "pair_00000.npz")
        src = p["src"].astype(np.float64)
        elev[lidar] = (np.degrees(np.arcsin(src[:, 2] / np.linalg.norm(src, axis=1))), p["sensor"], len(src))
    e16, s16, n16 = elev["vlp16"]
    assert s16["v_res"] == 16 and s16["v_fov_deg"] == [-15.0, 15.0] and man["params"]["lidar"]["beams"] == 16
    assert -15.5 < e16.min() and e16.max() < 15.5 and len(np.unique(np.round(e16))) <= 31
    assert elev["hdl64"][1]["v_res"] == 64 and elev["hdl64"][0].min() < -20 and n16 < elev["hdl64"][2]
    parser = argparse.ArgumentParser(prog="deep-pe")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["data", "generate", "--kind", "indoor", "--split", "val", "--pairs", "1", "--lidar",
                              "vlp16", "--out", str(tmp_path / "i"), "--quiet"])
    with pytest.raises(ValueError, match="lidar: only for --kind outdoor"):
        run_cli(args)


# --- the bench report's bins --------------------------------------------------------------------------------
def _rec(name, distance, direction, ok):
    m = {"success": ok, "rre_deg": 1.0, "rte_m": 0.1, "confidence": 0.9 if ok else 0.2, "failed": not ok,
         "reason": "", "gate": False, "evaluation_ms": 5.0, "refine_ms": 5.0, "violation": None, "total_ms": 100.0}
    return {"set": "outdoor_revisit", "pair": name, "kind": "outdoor", "overlap": 0.5, "voxel": 0.3, "lambda": 0.5,
            "inlier_ratio": 0.02, "num_correspondences": 500, "num_candidates": 20, "oracle": ok,
            "oracle_in_shortlist": ok, "timings_ms": {"features": 1.0, "matching": 1.0, "sc2pcr": 1.0},
            "methods": {"deep_pe": m}, "unavailable": {}, "distance": distance, "direction": direction}


def test_bench_report_bins_revisits_by_distance_and_direction(tmp_path):
    recs = [_rec("a", 6.0, "same", True), _rec("b", 12.0, "opposite", False), _rec("c", 25.0, "crossing", True),
            _rec("d", 19.9, "opposite", True)]
    assert revisit_bins(recs[0]) == ["5–10 m", "same direction"]
    assert revisit_bins({"distance": 12.0}) == []
    g = groups_of(recs)
    assert list(g) == ["outdoor_revisit > 30 %", "outdoor_revisit 5–10 m", "outdoor_revisit 10–20 m",
                       "outdoor_revisit 20–30 m", "outdoor_revisit same direction",
                       "outdoor_revisit crossing (45–135°)", "outdoor_revisit opposite direction"]
    assert [r["pair"] for r in g["outdoor_revisit 10–20 m"]] == ["b", "d"]
    assert [r["pair"] for r in g["outdoor_revisit opposite direction"]] == ["b", "d"]
    assert "outdoor_revisit < 5 m" not in g
    opts = BenchOptions(data=[], out=str(tmp_path), peers=[], lambdas=[0.5], deltas=[0.4], progress=False)
    md = write_report(recs, opts, tmp_path, machine="test", wall_s=0.0)
    section = md.split("## LiDAR revisits: by distance and relative heading", 1)[1].split("\n## ", 1)[0]
    assert "| outdoor_revisit opposite direction | 2 | deep_pe | 50 | 50 / 50 | 100 % (1/1) | 0 % (0/1) | 100 |" \
        in section
    plain = [_rec("x", 12.0, None, True)]
    assert "LiDAR revisits" not in write_report(plain, opts, tmp_path, machine="test", wall_s=0.0)
