"""``deep-pe register`` end to end, as a user runs it: JSON contract, real pair, every bad-input path, the
exit status (0 / 3 / 2), the flags generated from the node's parameter table, --output / --aligned, --version.
"""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import metadata

import numpy as np
import pytest


def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "deep_pe_ros.tools.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def files(tmp_path_factory, real_pair):
    d = tmp_path_factory.mktemp("cli")
    np.save(d / "src.npy", real_pair["src"])
    real_pair["tgt"].tofile(d / "tgt_raw")  # not used: just a file with no known suffix
    np.savez(d / "tgt.npz", points=real_pair["tgt"])
    np.savetxt(d / "T.txt", real_pair["T"])
    np.save(d / "T.npy", real_pair["T"])
    return d


@pytest.fixture(scope="module")
def cc_run(files):
    """The real pair with the cc evaluator and the preset's ICP: the baseline several tests compare with.
    λ = 0.065, as the docs tell CC users: λ applies to the inlier-fraction proxy, as in the node.
    """
    return _run("register", files / "src.npy", files / "tgt.npz", "--evaluator", "cc", "--gt", files / "T.txt",
                "--json", "--lambda", "0.065")


def test_register_json_real_pair(cc_run):
    proc = cc_run
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)          # exactly one JSON object on stdout
    assert set(out) >= {"transform", "confidence", "failed", "evaluator", "num_correspondences", "num_candidates",
                        "timings_ms", "rre_deg", "rte_m", "success"}
    assert np.asarray(out["transform"]).shape == (4, 4)
    assert out["evaluator"] == "cc" and out["confidence"] is None and out["failed"] is False
    assert out["rre_deg"] < 15 and out["rte_m"] < 0.3 and out["success"] is True
    assert "total" in out["timings_ms"] and out["num_candidates"] == out["num_correspondences"] // 5
    assert 0.065 <= out["inlier_fraction"] < 0.5


def test_lambda_flags_a_confidence_less_evaluator_as_the_node_does(files, cc_run):
    """CC has no confidence: the node publishes the inlier fraction in its place and flags it below λ, and so
    does the CLI (exit 3, the same reason), with the same transform as at a λ that passes.
    """
    from types import SimpleNamespace

    from deep_pe_ros.structures import verdict

    proc = _run("register", files / "src.npy", files / "tgt.npz", "--evaluator", "cc", "--json")   # λ = 0.5
    assert proc.returncode == 3, proc.stderr
    out, base = json.loads(proc.stdout), json.loads(cc_run.stdout)
    assert out["failed"] is True and out["confidence"] is None
    assert out["reason"] == f"confidence {out['inlier_fraction']:.3f} below lambda 0.500"
    assert out["transform"] == base["transform"]
    res = SimpleNamespace(confidence=None, failed=False, reason="", best=3, num_correspondences=2500,
                          inlier_fraction=out["inlier_fraction"])
    assert verdict(res, 0.5) == (out["inlier_fraction"], True, out["reason"])     # the node's rule
    assert verdict(res, 0.065) == (out["inlier_fraction"], False, "")


def test_register_trust_head_and_raw_network(files, tmp_path):
    """Default Deep-PE reports the calibrated confidence with the network's own output and the support;
    ``--calibration none`` is the raw network; a bad head file is one line, exit 2.
    """
    head = _run("register", files / "src.npy", files / "tgt.npz", "--gt", files / "T.txt", "--json")
    raw = _run("register", files / "src.npy", files / "tgt.npz", "--gt", files / "T.txt", "--json",
               "--calibration", "none")
    assert head.returncode == 0 and raw.returncode == 0, head.stderr + raw.stderr
    h, r = json.loads(head.stdout), json.loads(raw.stdout)
    assert h["success"] and not h["failed"] and 0.5 <= h["confidence"] <= 1.0
    assert 0.0 <= h["network_confidence"] <= 1.0 and h["support"] >= 1 and "evaluation.trust" in h["timings_ms"]
    assert r["network_confidence"] == r["confidence"] and "support" not in r and r["success"]
    (tmp_path / "bad.trust.json").write_text("{}")
    bad = _run("register", files / "src.npy", files / "tgt.npz", "--calibration", tmp_path / "bad.trust.json")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "trust head" in bad.stderr


def test_register_human_report_with_npy_gt(files):
    proc = _run("register", files / "src.npy", files / "tgt.npz", "--evaluator", "mae", "--gt", files / "T.npy",
                "--lambda", "0.065")
    assert proc.returncode == 0, proc.stderr
    assert "RRE" in proc.stdout and "success True" in proc.stdout
    assert "n/a (evaluator has none; inlier fraction" in proc.stdout and "failed         False" in proc.stdout


@pytest.mark.parametrize("case", ["missing", "format", "empty", "bad_matrix", "not_rigid", "bad_value", "nan"])
def test_bad_input_one_line_nonzero(files, tmp_path, case):
    src, tgt, gt, extra = files / "src.npy", files / "tgt.npz", None, []
    if case == "missing":
        src = tmp_path / "nope.ply"
    elif case == "format":
        src = files / "tgt_raw"
    elif case == "empty":
        np.save(tmp_path / "empty.npy", np.zeros((0, 3), np.float32))
        src = tmp_path / "empty.npy"
    elif case == "nan":
        np.save(tmp_path / "nan.npy", np.full((100, 3), np.nan, np.float32))
        src = tmp_path / "nan.npy"
    elif case == "bad_matrix":
        (tmp_path / "gt.txt").write_text("1 2 3\n4 5 6\n")
        gt = tmp_path / "gt.txt"
    elif case == "not_rigid":
        np.savetxt(tmp_path / "gt.txt", np.eye(4) * 2)
        gt = tmp_path / "gt.txt"
    elif case == "bad_value":
        extra = ["--delta", "1.5"]
    args = ["register", src, tgt, *extra] + (["--gt", gt] if gt else [])
    proc = _run(*args)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("deep-pe: error:"), proc.stderr
    assert proc.stdout == ""


def test_usage_errors():
    assert _run().returncode != 0
    assert _run("register").returncode != 0
    help_ = _run("--help")
    assert help_.returncode == 0 and "register" in help_.stdout


# ------------------------------------------------------------------ flags generated from the node's table
def _parse(*argv):
    from deep_pe_ros.tools.cli import build_parser

    return build_parser(plugins=False).parse_args(["register", "a.npy", "b.npy", *map(str, argv)])


def _other_value(p, default):
    """A valid value of row ``p`` that differs from the indoor preset's, as (flag argv, expected field)."""
    from deep_pe_ros.tools.cli import flag_name

    flag = flag_name(p)
    if p.kind is bool:
        return ([flag] if not default else ["--no-" + flag[2:]]), not default
    if p.kind is list:
        value = tuple(0.5 + i for i in range(len(default)))
        return [f"{flag}=" + ",".join(map(str, value))], value
    if p.choices:
        value = "none" if p.name == "sensor_model" else next(c for c in p.choices if c != default)
        return [flag, value], value
    if p.name == "candidate_sources":         # comma-separated names, not a file
        return [flag, "sc2pcr,ransac"], "sc2pcr,ransac"
    if p.kind is str:
        return [flag, "some/file.pt"], "some/file.pt"
    lo, hi = p.range if p.range is not None else (0, 10)
    value = p.kind(lo + 1) if p.kind is int else lo + 0.3 * (hi - lo)
    if value == default:
        value = p.kind(lo + 2) if p.kind is int else lo + 0.2 * (hi - lo)
    return [flag, str(value)], value


def test_every_config_param_is_a_register_flag_that_reaches_the_config():
    """Each Config-backed row of the node's table is a flag named after it, typed like it, and its value
    lands in the very Config field the node would set; a flag left out keeps the preset's value.
    """
    from deep_pe_ros.config import preset
    from deep_pe_ros.ros import params as P
    from deep_pe_ros.tools.cli import register_config

    base = preset("indoor")
    assert register_config(_parse()) == base
    assert len(P.CONFIG_PARAMS) >= 30
    for p in P.CONFIG_PARAMS:
        default = getattr(base, p.field)
        argv, expected = _other_value(p, default)
        assert expected != default, p.name
        cfg = register_config(_parse(*argv))
        got = getattr(cfg, p.field)
        assert (tuple(got) if p.kind is list else got) == expected, (p.name, argv, got)
        if p.name != "config":        # one flag changes one field (config changes the preset's)
            changed = {f for f, v in cfg.to_dict().items() if v != base.to_dict()[f]}
            assert changed == {p.field}, (p.name, changed)


def test_icp_iters_flag_and_node_only_rows():
    from deep_pe_ros.ros import params as P
    from deep_pe_ros.tools.cli import register_config

    assert register_config(_parse("--icp-iters", "0")).icp_iters == 0
    assert register_config(_parse()).icp_iters == 20
    assert register_config(_parse("--config", "outdoor", "--lambda", "0.25")).lambda_ == 0.25
    assert register_config(_parse("--config", "outdoor")).voxel_size == 0.30
    for p in P.PARAMS:
        if p.field is None:             # node-only (pairing, sync_slop, QoS ...): not register flags
            with pytest.raises(SystemExit):
                _parse("--" + p.name.replace("_", "-"), "1")


def test_importing_the_cli_and_the_table_imports_no_ros():
    """The table lives in the ROS adapter package, but importing it (and register --help) loads no rclpy."""
    code = ("import sys, deep_pe_ros.ros.params, deep_pe_ros.tools.cli as c; "
            "c.build_parser(plugins=False).format_help(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('rclpy', 'rcl_interfaces', 'torch', 'open3d')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


# ------------------------------------------------------------------ what is not a cloud
def _write_ply(path, pts):
    head = f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n" \
           "property float z\nend_header\n"
    path.write_text(head + "".join(f"{x} {y} {z}\n" for x, y, z in pts))


@pytest.mark.parametrize("case", ["T.txt", "T.npy", "npz_key", "four_rows", "nine_points", "nan_rows", "tiny_ply"])
def test_matrix_or_tiny_cloud_refused_before_heavy_imports(files, tmp_path, case):
    rng = np.random.default_rng(7)
    src = {"T.txt": files / "T.txt", "T.npy": files / "T.npy", "npz_key": f"{tmp_path / 'm.npz'}:T"}.get(case)
    np.savez(tmp_path / "m.npz", points=rng.uniform(size=(50, 3)), T=np.loadtxt(files / "T.txt"))
    if case == "four_rows":               # 4x4 but not a transform: four points
        np.save(tmp_path / "c.npy", rng.uniform(size=(4, 4)))
    elif case == "nine_points":
        np.save(tmp_path / "c.npy", rng.uniform(size=(9, 3)).astype(np.float32))
    elif case == "nan_rows":              # 30 rows, 9 of them finite
        pts = rng.uniform(size=(30, 3))
        pts[9:, 1] = np.nan
        np.save(tmp_path / "c.npy", pts)
    elif case == "tiny_ply":
        _write_ply(tmp_path / "c.ply", rng.uniform(size=(5, 3)))
    src = src or (tmp_path / ("c.ply" if case == "tiny_ply" else "c.npy"))
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "deep_pe_ros.tools.cli", "register", str(src),
                           str(files / "tgt.npz")], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not ln.startswith("import time:")]
    assert proc.returncode == 2 and len(lines) == 1 and proc.stdout == "", proc.stderr[-2000:]
    why = {"four_rows": ": 4 finite point(s); a cloud needs at least 10",
           "nine_points": ": 9 finite point(s); a cloud needs at least 10",
           "nan_rows": ": 9 finite point(s); a cloud needs at least 10",
           "tiny_ply": ": 5 point(s) in the .ply header; a cloud needs at least 10"}.get(
        case, ": a 4x4 transform (last row 0 0 0 1), not a point cloud")
    assert lines[0] == f"deep-pe: error: {src}{why}", lines[0]
    imported = {ln.rsplit("|", 1)[1].strip().split(".")[0] for ln in proc.stderr.splitlines()
                if ln.startswith("import time:") and ln.count("|") == 2}
    assert "deep_pe_ros" in imported and not imported & {"torch", "open3d"}


def test_point_floor_is_ten_finite_points(tmp_path):
    from deep_pe_ros.tools.cli import MIN_POINTS, CliError, check_cloud_file

    rng = np.random.default_rng(3)
    assert MIN_POINTS == 10
    for n, ok in ((9, False), (10, True)):
        pts = np.vstack([rng.uniform(size=(n, 3)), np.full((5, 3), np.inf)])
        np.save(tmp_path / "c.npy", pts)
        np.savetxt(tmp_path / "c.txt", pts[:n])
        for f in ("c.npy", "c.txt"):
            if ok:
                check_cloud_file(str(tmp_path / f))
            else:
                with pytest.raises(CliError, match="9 finite point"):
                    check_cloud_file(str(tmp_path / f))


@pytest.mark.parametrize("case", ["output_two_pairs", "aligned_two_pairs", "aligned_suffix", "output_folder",
                                  "out_of_range", "pose_length", "node_only_flag"])
def test_bad_register_options_one_line_exit_2(files, tmp_path, case):
    pair = [files / "src.npy", files / "tgt.npz"]
    args = {"output_two_pairs": [*pair, *pair, "--output", tmp_path / "T.txt"],
            "aligned_two_pairs": [*pair, *pair, "--aligned", tmp_path / "a.npy"],
            "aligned_suffix": [*pair, "--aligned", tmp_path / "a.obj"],
            "output_folder": [*pair, "--output", tmp_path / "nope" / "T.txt"],
            "out_of_range": [*pair, "--icp-iters", "1001"],
            "pose_length": [*pair, "--sensor-pose", "1,2,3"],
            "node_only_flag": [*pair, "--sync-slop", "0.1"]}[case]
    proc = _run("register", *args)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and ": error: " in lines[0], proc.stderr
    assert proc.stdout == "" and "Traceback" not in proc.stderr
    assert {"output_two_pairs": "--output: applies to one pair", "aligned_two_pairs": "--aligned: applies to one",
            "aligned_suffix": "unknown point cloud format .obj", "output_folder": "no such folder",
            "out_of_range": "--icp-iters: must be in [0, 1000]", "pose_length": "sensor_pose: must have six",
            "node_only_flag": "unrecognized arguments"}[case] in lines[0]
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ exit status, --output, --aligned
def test_icp_off_output_and_aligned_round_trip(files, tmp_path_factory, cc_run):
    """``--icp-iters 0`` reaches the pipeline (another transform than the preset's 20 iterations), the
    written transform is exactly the JSON one in the format --gt reads, and the aligned cloud is the source
    moved by it.
    """
    from deep_pe_ros.clouds import load
    from deep_pe_ros.tools.cli import load_matrix

    d = tmp_path_factory.mktemp("out")
    proc = _run("register", files / "src.npy", files / "tgt.npz", "--evaluator", "cc", "--icp-iters", "0",
                "--gt", files / "T.txt", "--json", "--output", d / "T_est.txt", "--aligned", d / "aligned.ply",
                "--verbose", "--count-gemm", "float32", "--lambda", "0.065")
    assert proc.returncode == 0, proc.stderr
    assert "paths: count_gemm=float32 (forced)" in proc.stderr      # --verbose names the compute path
    out, base = json.loads(proc.stdout), json.loads(cc_run.stdout)
    assert out["success"] and not out["failed"]
    assert np.abs(np.asarray(out["transform"]) - np.asarray(base["transform"])).max() > 1e-4   # no ICP step
    T = load_matrix(str(d / "T_est.txt"))
    assert np.array_equal(T, np.asarray(out["transform"]))
    src = np.load(files / "src.npy").astype(np.float64)
    aligned = load(d / "aligned.ply").points
    assert aligned.shape == src.shape
    np.testing.assert_allclose(aligned, src @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    assert np.abs(aligned - src).max() > 0.1          # it did move


@pytest.fixture(scope="module")
def no_overlap(files):
    """Two disjoint halves of the real target, 1 m apart (as test_node's zero-overlap pair)."""
    tgt = np.load(files / "tgt.npz")["points"]
    axis = np.argmax(np.ptp(tgt, axis=0))
    cut = np.median(tgt[:, axis])
    np.save(files / "part_a.npy", tgt[tgt[:, axis] < cut - 0.5])
    np.save(files / "part_b.npy", tgt[tgt[:, axis] > cut + 0.5])
    return files / "part_a.npy", files / "part_b.npy"


def test_no_overlap_pair_exits_3_with_the_report(no_overlap, tmp_path):
    """Registered but flagged as failed: exit 3, the JSON still printed, and --output / --aligned (.npy,
    .npz) still written.
    """
    from deep_pe_ros.clouds import load
    from deep_pe_ros.tools.cli import load_matrix

    a, b = no_overlap
    proc = _run("register", a, b, "--json", "--output", tmp_path / "T.npy", "--aligned", tmp_path / "al.npz")
    assert proc.returncode == 3, proc.stderr
    out = json.loads(proc.stdout)
    assert out["failed"] is True and out["confidence"] < 0.5 and "below lambda" in out["reason"]
    T = load_matrix(str(tmp_path / "T.npy"))
    assert np.array_equal(T, np.asarray(out["transform"]))
    src = np.load(a).astype(np.float64)
    np.testing.assert_allclose(load(tmp_path / "al.npz").points, src @ T[:3, :3].T + T[:3, 3], atol=1e-5)


def test_several_pairs_exit_3_when_any_fails(files, no_overlap):
    a, b = no_overlap
    proc = _run("register", files / "src.npy", files / "tgt.npz", a, b, "--json")
    assert proc.returncode == 3, proc.stderr
    good, bad = [json.loads(line) for line in proc.stdout.splitlines()]
    assert good["failed"] is False and bad["failed"] is True


# ------------------------------------------------------------------ --version
def _expected_version():
    try:
        return metadata.version("deep_pe_ros")
    except metadata.PackageNotFoundError:
        return "0.1.0"


def test_version_is_fast_and_right():
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "deep_pe_ros.tools.cli", "--version"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == f"deep-pe {_expected_version()}\n"
    imported = {ln.rsplit("|", 1)[1].strip().split(".")[0] for ln in proc.stderr.splitlines()
                if ln.startswith("import time:") and ln.count("|") == 2}
    assert "deep_pe_ros" in imported and not imported & {"torch", "open3d"}


def test_version_falls_back_without_metadata(monkeypatch):
    import deep_pe_ros
    from deep_pe_ros.tools import cli

    def missing(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(metadata, "version", missing)
    assert cli.version() == getattr(deep_pe_ros, "__version__", "0.1.0") == "0.1.0"


def test_docs_list_every_generated_flag():
    """docs/cli.md's flag table names every Config-backed parameter's flag (and no node-only one)."""
    from pathlib import Path

    from deep_pe_ros.ros import params as P
    from deep_pe_ros.tools.cli import flag_name

    doc = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    rows = {line.split("|")[1].strip().split(" / ")[0].strip("`") for line in doc.splitlines()
            if line.startswith("| `--")}
    assert rows == {flag_name(p) for p in P.CONFIG_PARAMS}
    assert all(f"\n| {s} | " in doc for s in ("0", "3", "2", "130"))     # the exit status table
