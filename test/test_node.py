"""register_node: pairing and parameter logic in-process, then the real node over Fast DDS.

Multi-process tests (marked ``ros``) start ``python -m deep_pe_ros.ros.node`` as a subprocess in a
per-run ROS domain (see ros_helpers) and talk to it from a client node in this process. They use the
``cc`` evaluator for speed; its confidence is the inlier-fraction proxy (about 0.1 on the real pair),
so they run with lambda = LAMBDA.
"""

import py_compile
import re
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
import ros_helpers as rh
import yaml

from deep_pe_ros.config import DEVICES, EVALUATORS, PRESETS, Config, ConfigError, preset
from deep_pe_ros.geometry import invert, random_rotation, rre_deg, rte_m, transform_points
from deep_pe_ros.ros import params as P
from deep_pe_ros.ros.node import Entry, KeyedThrottle, Pairer
from deep_pe_ros.structures import published_confidence as confidence_of

LAMBDA = 0.065   # between the cc proxy of a good real pair (0.08-0.10) and of zero overlap (0.045)
LAUNCH = rh.REPO / "launch_configs"


# ------------------------------------------------------------------------------------------ pairing
def _e(sec: float, frame: str = "f") -> Entry:
    return Entry(stamp_ns=int(round(sec * 1e9)), frame=frame, header=None, points=np.zeros((1, 3)))


def test_synchronized_pairs_within_slop_in_either_order():
    p = Pairer("synchronized", slop_ns=50_000_000)
    assert p.add_target(_e(1.0, "map")) is None
    pair = p.add_source(_e(1.03, "cam"))
    assert pair is not None and pair.target.frame == "map" and pair.source.frame == "cam"
    assert p.add_source(_e(2.0)) is None          # source first this time
    assert p.add_target(_e(2.06)) is None         # 60 ms > slop: no pair, both wait
    pair = p.add_target(_e(2.01))
    assert pair is not None and pair.target.stamp_ns == 2_010_000_000
    # The unmatched 2.06 target still waits: it is newer than the pair, a later source may match it.
    assert [e.stamp_ns for e in p.targets] == [2_060_000_000] and not p.sources and p.unpaired == 0


def test_synchronized_picks_closest_and_prunes_stale():
    p = Pairer("synchronized", slop_ns=100_000_000)
    for s in (1.0, 1.5, 2.0):
        p.add_target(_e(s))
    pair = p.add_source(_e(1.55))
    assert pair.target.stamp_ns == 1_500_000_000
    assert [e.stamp_ns for e in p.targets] == [2_000_000_000]   # 1.0 can never pair in order now
    assert p.unpaired == 1


def test_buffers_are_bounded():
    p = Pairer("synchronized", slop_ns=0, keep=3)
    for i in range(10):
        p.add_source(_e(float(i)))
    assert len(p.sources) == 3 and p.unpaired == 7


def test_latest_target_pairs_every_source_and_holds_one_early_source():
    p = Pairer("latest_target")
    assert p.add_source(_e(0.5)) is None and p.add_source(_e(0.7)) is None   # no target yet
    pair = p.add_target(_e(0.0, "map"))
    assert pair.source.stamp_ns == 700_000_000 and p.unpaired == 1
    assert p.add_source(_e(9.0)).target.frame == "map"
    p.add_target(_e(10.0, "map2"))
    assert p.add_source(_e(11.0)).target.frame == "map2"


def test_confidence_definition():
    assert confidence_of(SimpleNamespace(confidence=0.8)) == pytest.approx(0.8)
    assert confidence_of(SimpleNamespace(confidence=1.7)) == 1.0
    proxy = SimpleNamespace(confidence=None, best=1, cc=np.array([3, 40]), num_correspondences=200,
                            inlier_fraction=0.25)
    assert confidence_of(proxy) == pytest.approx(0.25)         # the refined pose's inlier fraction
    del proxy.inlier_fraction
    assert confidence_of(proxy) == pytest.approx(0.2)          # else the winner's CC over all matches
    none = SimpleNamespace(confidence=None, best=-1, cc=np.zeros(0), num_correspondences=0)
    assert confidence_of(none) == 0.0


def test_keyed_throttle_separates_kinds():
    lines = []
    th = KeyedThrottle(period_s=60.0)
    assert th(lines.append, "a 12 bytes", "first a")
    assert not th(lines.append, "a 99 bytes", "second a")   # digits do not make a new kind
    assert th(lines.append, "b", "first b")
    assert lines == ["first a", "first b"]


# ------------------------------------------------------------------------------------------ parameters
def test_parameter_table_matches_config():
    fields = {f for f in Config.__dataclass_fields__}
    names = [p.name for p in P.PARAMS]
    assert len(names) == len(set(names))
    assert {"delta", "k", "t", "lambda", "voxel_size", "config", "evaluator", "weights", "device",
            "max_correspondences", "pairing", "sync_slop", "publish_aligned_cloud",
            "reliable_qos"} <= set(names)
    for p in P.CONFIG_PARAMS:
        assert p.field in fields, p.name
        if p.range is not None:      # every in-range interior value must be a valid Config
            mid = p.kind((p.range[0] + p.range[1]) / 2)
            preset("indoor", **{p.field: mid})
    assert P.BY_NAME["evaluator"].choices == EVALUATORS
    assert P.BY_NAME["device"].choices == DEVICES
    assert P.BY_NAME["config"].choices == PRESETS
    with pytest.raises(ConfigError, match="^delta:"):
        P.config_from({"config": "indoor", "delta": 0.0})
    cfg = P.config_from({"config": "outdoor", "lambda": 0.3, "t": 0.0})
    assert cfg.voxel_size == preset("outdoor").voxel_size and cfg.lambda_ == 0.3
    assert set(P.preset_values("outdoor")) == {p.name for p in P.PARAMS if p.preset_derived}


def test_ready_line_paths_part(monkeypatch):
    """``paths: <kernels.describe()>`` on the ready line; left out where the module or function is missing."""
    import deep_pe_ros
    from deep_pe_ros.ros import node as N

    monkeypatch.delattr(deep_pe_ros, "kernels", raising=False)
    monkeypatch.setitem(sys.modules, "deep_pe_ros.kernels", None)          # import fails
    assert N.compute_paths() == ""
    monkeypatch.setitem(sys.modules, "deep_pe_ros.kernels", SimpleNamespace())   # no describe()
    assert N.compute_paths(preset("indoor")) == ""
    monkeypatch.setitem(sys.modules, "deep_pe_ros.kernels", SimpleNamespace(describe=lambda: "count_gemm=x\nmore"))
    assert N.compute_paths(preset("indoor")) == "count_gemm=x"            # describe() without arguments
    seen = SimpleNamespace(describe=lambda device=None, forced=None: f"on {device.type}, {forced}")
    monkeypatch.setitem(sys.modules, "deep_pe_ros.kernels", seen)
    assert N.compute_paths(preset("indoor", device="cpu", count_gemm="float32")) == "on cpu, float32"

    def broken():
        raise RuntimeError("no probe")
    monkeypatch.setitem(sys.modules, "deep_pe_ros.kernels", SimpleNamespace(describe=broken))
    assert N.compute_paths() == "unknown (RuntimeError: no probe)"


def test_launch_file_compiles():
    py_compile.compile(str(LAUNCH / "register.launch.py"), doraise=True)


@pytest.mark.parametrize("name", ["indoor.yaml", "outdoor.yaml", "object.yaml"])
def test_params_file_keys_are_declared_parameters(name):
    """Load the YAML through --params-file into a real node; every key must arrive as declared."""
    import rclpy

    rh.setup_ros_env()
    path = LAUNCH / name
    values = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    ctx = rclpy.Context()
    # cc instead of the file's deep_pe so the check does not depend on shipped weights.
    rclpy.init(args=["register_node", "--ros-args", "--params-file", str(path), "-p", "evaluator:=cc"],
               context=ctx)
    node = None
    try:
        from deep_pe_ros.ros.node import RegisterNode

        node = RegisterNode(context=ctx)
        undeclared = [k for k in values if not node.has_parameter(k)]
        assert not undeclared, undeclared
        for key, value in values.items():
            if key != "evaluator":
                assert node.get_parameter(key).value == value, key
        assert set(values) == {p.name for p in P.PARAMS}, "params file should list every parameter"
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.shutdown(context=ctx)


@pytest.mark.parametrize("remap", ["__ns:=/robot1", "__node:=register_map"])
def test_shipped_params_files_reach_a_namespaced_or_renamed_node(remap):
    """The shipped files are keyed ``/**``: a node keyed by its name alone silently drops the whole preset
    when it is namespaced or renamed (ROS applies a file's keys by fully qualified node name).
    """
    import rclpy

    rh.setup_ros_env()
    ctx = rclpy.Context()
    rclpy.init(args=["register_node", "--ros-args", "-r", remap, "--params-file", str(LAUNCH / "outdoor.yaml"),
                     "-p", "evaluator:=cc"], context=ctx)
    node = None
    try:
        from deep_pe_ros.ros.node import RegisterNode

        node = RegisterNode(context=ctx)
        assert node.get_fully_qualified_name() in ("/robot1/register_node", "/register_map")
        assert node.get_parameter("config").value == "outdoor" and node.get_parameter("voxel_size").value == 0.3
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_unknown_params_file_key_is_refused(tmp_path):
    import rclpy

    from deep_pe_ros.ros.node import RegisterNode, StartupError

    rh.setup_ros_env()
    bad = tmp_path / "typo.yaml"
    bad.write_text("register_node:\n  ros__parameters:\n    evaluator: cc\n    voxle_size: 0.1\n")
    ctx = rclpy.Context()
    rclpy.init(args=["register_node", "--ros-args", "--params-file", str(bad)], context=ctx)
    try:
        with pytest.raises(StartupError, match="voxle_size"):
            RegisterNode(context=ctx)
    finally:
        rclpy.shutdown(context=ctx)


def test_help_prints_usage_and_exits_zero():
    cmd = [sys.executable, "-m", "deep_pe_ros.ros.node"]
    out = subprocess.run(cmd + ["--help"], cwd=rh.REPO, env=rh.child_env(), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage: register_node" in out.stdout and "sync_slop" in out.stdout
    bad = subprocess.run(cmd + ["--bogus"], cwd=rh.REPO, env=rh.child_env(), capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "unexpected argument" in bad.stderr


@pytest.mark.ros
def test_unloadable_weights_exit_with_one_line(tmp_path):
    node = rh.NodeProcess({"evaluator": "deep_pe", "weights": str(tmp_path / "missing.pt")})
    try:
        node.proc.wait(timeout=90)
        log = node.log()
        assert node.proc.returncode == 1, log
        lines = [ln for ln in log.splitlines() if "cannot start" in ln]
        assert len(lines) == 1 and "Traceback" not in log, log
    finally:
        node.stop()


# ------------------------------------------------------------------------------------------ live node
@pytest.fixture(scope="module")
def real():
    pair = rh.load_real_pair()
    if pair is None:
        pytest.skip(f"real pair {rh.REAL_PAIR} not present (shared/data/real is absent)")
    return pair


def _moved_source(real, seed: int):
    """The real source moved by a known rigid motion A; ground truth becomes T·A⁻¹."""
    src, tgt, T = real
    rng = np.random.default_rng(seed)
    A = np.eye(4)
    A[:3, :3] = random_rotation(rng, max_deg=60.0)
    A[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return transform_points(A, src), T @ invert(A)


def _assert_pose(msg, T_gt, st, frames=("map", "camera")):
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (st.sec, st.nanosec)
    assert (msg.header.frame_id, msg.child_frame_id) == frames
    T = rh.transform_to_matrix(msg)
    assert rre_deg(T[:3, :3], T_gt[:3, :3]) < 15.0 and rte_m(T[:3, 3], T_gt[:3, 3]) < 0.3, T


def _malformed_clouds(good):
    base = rh.cloud_msg(good, "camera", rh.stamp(0))

    def variant(**changes):
        m = rh.cloud_msg(good, "camera", rh.stamp(0))
        for k, v in changes.items():
            setattr(m, k, v)
        return m

    fields_no_z = list(base.fields[:2])
    bad_type = [type(f)(name=f.name, offset=f.offset, datatype=42, count=1) for f in base.fields]
    return {
        "empty": variant(width=0, row_step=0, data=b""),
        "no xyz": variant(fields=fields_no_z),
        "bad datatype": variant(fields=bad_type),
        "short data": variant(data=bytes(base.data[:-12])),
        "nan only": rh.cloud_msg(np.full((50, 3), np.nan), "camera", rh.stamp(0)),
    }


@pytest.fixture(scope="class")
def sync_node(real, ros_context):
    node = rh.NodeProcess({"evaluator": "cc", "pairing": "synchronized", "sync_slop": 0.05, "lambda": LAMBDA})
    client = rh.Client("sync_client", context=ros_context)
    try:
        node.wait_ready()
        client.wait_connected()
        client.warm_up(rh.cloud_msg(real[1][:500], "map", rh.stamp(1)))
        yield node, client
        assert node.alive(), node.log()
    finally:
        client.close()
        node.stop()


@pytest.mark.ros
class TestSynchronized:
    """One node in synchronized pairing serves every test of the class (torn down after it)."""

    def test_sync_registers_real_pair(self, sync_node, real):
        node, client = sync_node
        src, T_gt = _moved_source(real, seed=1)
        st = rh.stamp(100, 250)
        client.publish_pair(rh.cloud_msg(src, "camera", st), rh.cloud_msg(real[1], "map", st))
        client.wait_results(1)
        assert client.failures == [False], node.log()
        assert 0.0 <= client.confidences[0] <= 1.0 and client.confidences[0] >= LAMBDA
        _assert_pose(client.transforms[-1], T_gt, st)
        # The ready line names the compute paths chosen for this machine (deep_pe_ros.kernels).
        ready = [ln for ln in node.log().splitlines() if "ready:" in ln]
        assert len(ready) == 1 and re.search(r" paths: \S", ready[0]), ready

    def test_sync_slop_decides_what_pairs(self, sync_node, real):
        node, client = sync_node
        src, T_gt = _moved_source(real, seed=2)
        n0, t0 = client.n_results(), len(client.transforms)
        far_src = rh.stamp(200, 0)
        far_tgt = rh.stamp(200, 200_000_000)   # 200 ms apart: outside slop, never pairs
        client.publish_pair(rh.cloud_msg(src, "camera", far_src), rh.cloud_msg(real[1], "map", far_tgt))
        near = rh.stamp(201, 30_000_000)   # 30 ms after its target: within slop 50 ms
        client.publish_pair(rh.cloud_msg(src, "camera", near), rh.cloud_msg(real[1], "map", rh.stamp(201, 0)))
        client.wait_results(n0 + 1)
        time.sleep(1.0)
        assert client.n_results() == n0 + 1 and len(client.transforms) == t0 + 1
        _assert_pose(client.transforms[-1], T_gt, near)

    def test_zero_overlap_pair_fails(self, sync_node, real):
        node, client = sync_node
        _, tgt, _ = real
        axis = np.argmax(np.ptp(tgt, axis=0))
        cut = np.median(tgt[:, axis])
        part_a = tgt[tgt[:, axis] < cut - 0.5]     # two disjoint halves of the same scan, 1 m apart
        part_b = tgt[tgt[:, axis] > cut + 0.5]
        n0, t0 = client.n_results(), len(client.transforms)
        st = rh.stamp(300)
        client.publish_pair(rh.cloud_msg(part_a, "camera", st), rh.cloud_msg(part_b, "map", st))
        client.wait_results(n0 + 1)
        assert client.failures[-1] is True and client.confidences[-1] < LAMBDA
        assert len(client.transforms) == t0, "no transform is published for a failed pair"

    def test_malformed_input_keeps_node_alive(self, sync_node, real):
        node, client = sync_node
        src, tgt, _ = real
        for i, (name, bad) in enumerate(_malformed_clouds(src[:2000]).items()):
            for as_source in (True, False):
                n0 = client.n_results()
                st = rh.stamp(400 + 2 * i + int(as_source))
                good = rh.cloud_msg(tgt[:2000], "map", st)
                bad.header.stamp = st
                client.publish_pair(bad, good) if as_source else client.publish_pair(good, bad)
                client.wait_results(n0 + 1, timeout=20)
                assert client.failures[-1] is True and client.confidences[-1] == 0.0, (name, as_source)
                assert node.alive(), node.log()
        assert "unusable source_cloud" in node.log() and "unusable target_cloud" in node.log()
        # An empty frame id only warns; the pair still registers.
        src_m, T_gt = _moved_source(real, seed=3)
        st = rh.stamp(500)
        n0 = client.n_results()
        client.publish_pair(rh.cloud_msg(src_m, "", st), rh.cloud_msg(tgt, "map", st))
        client.wait_results(n0 + 1)
        assert client.failures[-1] is False, node.log()
        _assert_pose(client.transforms[-1], T_gt, st, frames=("map", ""))
        assert "empty header.frame_id" in node.log()

    def test_parameter_updates_validated_through_service(self, sync_node):
        from rclpy.parameter import Parameter

        node, client = sync_node
        params = client.parameters()

        def set_(**kv):
            res = client.call(params.set_parameters([Parameter(k, value=v) for k, v in kv.items()]))
            return res.results

        def get(*names):
            return [v.double_value if v.type == 3 else v.string_value if v.type == 4 else v.integer_value
                    for v in client.call(params.get_parameters(list(names))).values]

        for bad in ({"delta": 1.5}, {"delta": 0.0}, {"k": 0}, {"voxel_size": -1.0}, {"evaluator": "bogus"},
                    {"pairing": "sometimes"}, {"lambda": 2.0}, {"k": 3.5}, {"reliable_qos": True}):
            (r,) = set_(**bad)
            assert not r.successful and r.reason, bad
        # Weights that cannot be loaded are refused with the loader's reason; atomically, nothing changes.
        req = [Parameter("evaluator", value="deep_pe"), Parameter("weights", value="/nonexistent/w.pt")]
        r = client.call(params.set_parameters_atomically(req)).result
        assert not r.successful and "w.pt" in r.reason, r.reason
        (r,) = set_(delta=0.0)
        assert "delta" in r.reason
        assert get("delta", "k", "evaluator", "weights") == [0.4, 16, "cc", ""]
        listed = client.call(params.list_parameters([], 0)).result.names
        assert {p.name for p in P.PARAMS} <= set(listed)
        # config resets the preset-derived values; later entries of the same request still win.
        assert set_(config="outdoor")[0].successful
        assert get("voxel_size", "lambda") == [0.3, 0.5]
        assert all(r.successful for r in set_(config="indoor", voxel_size=0.05, **{"lambda": LAMBDA}))
        assert get("config", "voxel_size", "lambda") == ["indoor", 0.05, LAMBDA]
        assert node.alive()

    def test_burst_keeps_one_queued_and_counts_drops(self, sync_node, real):
        node, client = sync_node
        src, tgt, _ = real
        sub = np.random.default_rng(0).choice(len(src), 8000, replace=False)
        d0 = client.last_diag()
        n0 = client.n_results()
        src_msgs = [rh.cloud_msg(src[sub], "camera", rh.stamp(600 + i)) for i in range(20)]
        tgt_msgs = [rh.cloud_msg(tgt, "map", rh.stamp(600 + i)) for i in range(20)]
        for s, t in zip(src_msgs, tgt_msgs):
            client.publish_pair(s, t)
            time.sleep(0.01)

        def settled():
            d = client.last_diag()
            formed = int(d.get("pairs_formed", 0)) - int(d0.get("pairs_formed", 0))
            dropped = int(d.get("pairs_dropped", 0)) - int(d0.get("pairs_dropped", 0))
            return (formed > 0 and d.get("busy") == "0" and d.get("queued") == "0"
                    and client.n_results() - n0 == formed - dropped)
        assert rh.wait_until(settled, 90.0), (client.last_diag(), client.n_results() - n0)
        d = client.last_diag()
        formed = int(d["pairs_formed"]) - int(d0["pairs_formed"])
        dropped = int(d["pairs_dropped"]) - int(d0["pairs_dropped"])
        assert formed >= 5 and dropped >= 1 and formed - dropped <= formed // 2 + 1, d
        queued = [kv.value for m in client.diagnostics for kv in m.status[0].values if kv.key == "queued"]
        assert set(queued) <= {"0", "1"}
        assert {"last_latency_ms", "time_total_ms", "pairs_processed", "pairs_failed"} <= set(d)

    def test_learned_features_at_run_time(self, sync_node, real):
        """``features: learned`` set through the parameter service registers the real pair; a descriptor
        file that does not exist is refused with its name; FPFH comes back the same way.
        """
        from rclpy.parameter import Parameter

        node, client = sync_node
        params = client.parameters()

        def set_(**kv):
            return client.call(params.set_parameters([Parameter(k, value=v) for k, v in kv.items()])).results

        assert rh.wait_until(lambda: client.last_diag().get("busy") == "0", 60.0)
        req = [Parameter("features", value="learned"), Parameter("descriptor_weights", value="/nonexistent/d.pt")]
        r = client.call(params.set_parameters_atomically(req)).result
        assert not r.successful and "d.pt" in r.reason, r.reason
        (r,) = set_(features="learned")
        assert r.successful, r.reason
        src, T_gt = _moved_source(real, seed=7)
        st = rh.stamp(900)
        n0 = client.n_results()
        client.publish_pair(rh.cloud_msg(src, "camera", st), rh.cloud_msg(real[1], "map", st))
        client.wait_results(n0 + 1)
        assert client.failures[-1] is False, node.log()
        _assert_pose(client.transforms[-1], T_gt, st)
        # the learned descriptor did run: its stage is timed on /diagnostics
        assert rh.wait_until(lambda: "time_descriptor_ms" in client.last_diag(), 10.0), client.last_diag()
        (r,) = set_(features="fpfh")
        assert r.successful and node.alive()


@pytest.fixture(scope="class")
def latest_node(real, ros_context):
    """The target is latched (reliable + transient-local) and published before the node exists."""
    client = rh.Client("latest_client", context=ros_context, latched_target=True)
    client.pub_tgt.publish(rh.cloud_msg(real[1], "map", rh.stamp(7)))
    node = rh.NodeProcess({"evaluator": "cc", "pairing": "latest_target", "reliable_qos": True,
                           "lambda": LAMBDA})
    try:
        node.wait_ready()
        client.wait_connected()
        client.warm_up()
        yield node, client
        assert node.alive(), node.log()
    finally:
        client.close()
        node.stop()


@pytest.mark.ros
class TestLatestTarget:
    """A node in latest_target pairing with reliable QoS; the target is latched."""

    def test_latest_target_registers_every_source_against_latched_target(self, latest_node, real):
        from rclpy.parameter import Parameter

        from deep_pe_ros.ros.pointcloud2 import read_xyz

        node, client = latest_node
        params = client.parameters()
        (r,) = client.call(params.set_parameters([Parameter("publish_aligned_cloud", value=True)])).results
        assert r.successful
        for i, seed in enumerate((11, 12)):
            src, T_gt = _moved_source(real, seed)
            st = rh.stamp(700 + i, 5)
            client.pub_src.publish(rh.cloud_msg(src, "camera", st))
            client.wait_results(i + 1)
            assert client.failures[-1] is False, node.log()
            _assert_pose(client.transforms[-1], T_gt, st)
        aligned = client.aligned[-1]
        assert aligned.header.frame_id == "map" and aligned.header.stamp == st
        moved = read_xyz(aligned)
        assert len(moved) == len(src)
        assert np.median(np.linalg.norm(moved - transform_points(T_gt, src), axis=1)) < 0.3
        # One latched target served every pair; its second copy (two subscriptions) was ignored.
        processed = lambda: client.last_diag().get("pairs_processed") == "2"  # noqa: E731
        assert rh.wait_until(processed, 5.0), client.last_diag()
        assert client.last_diag()["target_clouds"] == "1"
        # ...and was described once: the second pair reused its keypoints and FPFH
        assert client.last_diag()["target_reuses"] == "1", client.last_diag()

    def test_demo_publisher_scores_the_node(self, latest_node, real):
        """`make demo` in small: the demo streams pairs with ground truth and scores every answer."""
        node, _ = latest_node
        out = subprocess.run([sys.executable, "-m", "deep_pe_ros.ros.demo_publisher", "--pairs", "2"],
                             cwd=rh.REPO, env=rh.child_env(), capture_output=True, text=True, timeout=150)
        assert out.returncode == 0, out.stdout + out.stderr + node.log()
        assert "2/2 answered, 2 within RRE < 15 deg" in out.stdout, out.stdout
