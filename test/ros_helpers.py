"""Helpers for the multi-process ROS tests: an isolated DDS domain, the node as a subprocess, a client node.

The PyPI ROS wheels need no sourced setup file: ``ros_wheels_bootstrapper`` (a .pth file in the venv)
re-executes every Python start with LD_LIBRARY_PATH pointing at the wheels' bundled libraries, and
rmw_fastrtps_cpp is the default RMW. What tests must set themselves is isolation: a ROS_DOMAIN_ID
per test run, localhost-only discovery and the shared-memory transport, so parallel runs and other
machines never cross-talk.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL_PAIR = Path(os.environ.get("DEEP_PE_REAL_PAIR", REPO.parent / "shared" / "data" / "real" / "3dmatch_demo.npz"))
NODE = "register_node"

_DOMAIN: Optional[int] = None


def domain_id() -> int:
    """One ROS domain per test run: $DEEP_PE_TEST_DOMAIN_ID, else random in [1, 200] (pid-seeded)."""
    global _DOMAIN
    if _DOMAIN is None:
        env = os.environ.get("DEEP_PE_TEST_DOMAIN_ID")
        _DOMAIN = int(env) if env else random.Random(os.getpid() ^ time.time_ns()).randint(1, 200)
    return _DOMAIN


def setup_ros_env(env: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    """Isolation variables, applied to ``env`` (default: this process's environment) and returned.

    Must run before rclpy.init() of a context in this process: rcl reads them at init.
    """
    env = os.environ if env is None else env
    env["ROS_DOMAIN_ID"] = str(domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    # Shared memory only: no packet leaves the host, and large best-effort clouds are not lost in
    # 212 kB loopback socket buffers (UDP loses most back-to-back 200 kB messages here).
    env.setdefault("FASTDDS_BUILTIN_TRANSPORTS", "SHM")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    return env


def child_env() -> Dict[str, str]:
    """Environment of a node subprocess: isolation plus the source tree on PYTHONPATH."""
    env = setup_ros_env(dict(os.environ))
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                                        if p])
    return env


def load_real_pair():
    """(src, tgt, T) of the shared 3DMatch pair, or None when it is absent."""
    if not REAL_PAIR.exists():
        return None
    d = np.load(REAL_PAIR)
    return d["src"].astype(np.float64), d["tgt"].astype(np.float64), d["T"].astype(np.float64)


class NodeProcess:
    """``python -m deep_pe_ros.ros.node`` in its own process, output kept in a temporary log file."""

    def __init__(self, params: Optional[Dict[str, object]] = None, extra: Optional[List[str]] = None):
        args = [sys.executable, "-m", "deep_pe_ros.ros.node", "--ros-args"]
        for k, v in (params or {}).items():
            v = str(v).lower() if isinstance(v, bool) else v
            args += ["-p", f"{k}:={v}"]
        args += list(extra or [])
        self.log_file = tempfile.NamedTemporaryFile("w+", prefix="register_node_", suffix=".log",
                                                    delete=False)
        self.proc = subprocess.Popen(args, cwd=REPO, env=child_env(), stdout=self.log_file,
                                     stderr=subprocess.STDOUT, text=True)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        return Path(self.log_file.name).read_text(errors="replace")

    def wait_ready(self, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if "ready:" in self.log():
                return
            if not self.alive():
                raise AssertionError(f"node exited with {self.proc.returncode}:\n{self.log()}")
            time.sleep(0.1)
        raise AssertionError(f"node not ready after {timeout} s:\n{self.log()}")

    def stop(self) -> int:
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        os.unlink(self.log_file.name)
        return self.proc.returncode


class Client:
    """A node in the test process that feeds clouds to register_node and records everything it says."""

    def __init__(self, name: str = "test_client", *, context=None, reliable_source: bool = True,
                 latched_target: bool = False, node: str = NODE):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Bool, Float32

        self.node = rclpy.create_node(name, context=context)
        rel = ReliabilityPolicy.RELIABLE if reliable_source else ReliabilityPolicy.BEST_EFFORT
        self.pub_src = self.node.create_publisher(PointCloud2, "source_cloud",
                                                  QoSProfile(depth=5, reliability=rel))
        tgt_qos = (QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL) if latched_target
                   else QoSProfile(depth=5, reliability=rel))
        self.pub_tgt = self.node.create_publisher(PointCloud2, "target_cloud", tgt_qos)
        self.lock = threading.Lock()
        self.transforms: List = []
        self.confidences: List[float] = []
        self.failures: List[bool] = []
        self.diagnostics: List = []
        self.aligned: List = []
        out = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.subs = [
            self.node.create_subscription(TransformStamped, f"/{node}/transform",
                                          lambda m: self._add(self.transforms, m), out),
            self.node.create_subscription(Float32, f"/{node}/confidence",
                                          lambda m: self._add(self.confidences, m.data), out),
            self.node.create_subscription(Bool, f"/{node}/failure",
                                          lambda m: self._add(self.failures, m.data), out),
            self.node.create_subscription(DiagnosticArray, "/diagnostics",
                                          lambda m: self._add(self.diagnostics, m), out),
        ]
        self.node.create_subscription(PointCloud2, f"/{node}/aligned_cloud",
                                      lambda m: self._add(self.aligned, m), out)
        self.executor = SingleThreadedExecutor(context=self.node.context)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()

    def _add(self, lst: list, item) -> None:
        with self.lock:
            lst.append(item)

    def wait_connected(self, timeout: float = 30.0, target: bool = True) -> None:
        """Wait until register_node subscribes our clouds and publishes its outputs to us."""
        def ok():
            return (self.pub_src.get_subscription_count() >= 1
                    and (not target or self.pub_tgt.get_subscription_count() >= 1)
                    and all(s.get_publisher_count() >= 1 for s in self.subs))
        assert wait_until(ok, timeout), "register_node did not connect"

    def warm_up(self, target_msg=None, timeout: float = 30.0) -> None:
        """Exchange throw-away pairs until one result comes back, then forget them.

        "Matched" on our side does not mean the node's best-effort reader has matched our writer yet
        (discovery is asymmetric), so the first clouds can vanish. A NaN-only source fails at once,
        without a registration, so each try is cheap.
        """
        nan = cloud_msg(np.full((10, 3), np.nan), "camera", stamp(1))
        end, sec = time.monotonic() + timeout, 1
        while time.monotonic() < end and self.n_results() == 0:
            nan.header.stamp = stamp(sec)
            if target_msg is not None:
                target_msg.header.stamp = stamp(sec)
                self.pub_tgt.publish(target_msg)
            self.pub_src.publish(nan)
            wait_until(lambda: self.n_results() > 0, 1.0)
            sec += 1
        assert self.n_results() > 0, "register_node never answered a warm-up pair"

        def settled():
            d = self.last_diag()
            return bool(d) and d["busy"] == "0" and d["queued"] == "0" and (
                self.n_results() == int(d["pairs_formed"]) - int(d["pairs_dropped"]))
        assert wait_until(settled, 10.0), self.last_diag()
        with self.lock:
            for lst in (self.transforms, self.confidences, self.failures):
                lst.clear()

    def publish_pair(self, src_msg, tgt_msg) -> None:
        self.pub_tgt.publish(tgt_msg)
        time.sleep(0.01)
        self.pub_src.publish(src_msg)

    def n_results(self) -> int:
        with self.lock:
            return len(self.failures)

    def wait_results(self, n: int, timeout: float = 60.0) -> None:
        assert wait_until(lambda: self.n_results() >= n, timeout), (
            f"expected {n} results, got {self.n_results()}")
        time.sleep(0.2)   # the transform and confidence of the same pair may still be in flight

    def last_diag(self) -> Dict[str, str]:
        with self.lock:
            if not self.diagnostics:
                return {}
            st = self.diagnostics[-1].status[0]
        return {kv.key: kv.value for kv in st.values}

    def parameters(self, node: str = NODE):
        from rclpy.parameter_client import AsyncParameterClient

        client = AsyncParameterClient(self.node, node)
        assert client.wait_for_services(timeout_sec=20.0), "parameter services not available"
        return client

    def open_hypotheses(self):
        """A reliable publisher of the node's ``~/hypothesis``, the list its ``~/hypothesis_confidence``
        values land in, and a check that both ends are matched.
        """
        from geometry_msgs.msg import TransformStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float32

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub = self.node.create_publisher(TransformStamped, f"/{NODE}/hypothesis", qos)
        scores: list = []
        sub = self.node.create_subscription(Float32, f"/{NODE}/hypothesis_confidence",
                                            lambda m: self._add(scores, m.data), qos)
        return pub, scores, lambda: pub.get_subscription_count() >= 1 and sub.get_publisher_count() >= 1

    def call(self, future, timeout: float = 20.0):
        assert wait_until(future.done, timeout), "service call timed out"
        return future.result()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self._spin.join(timeout=2.0)
        self.node.destroy_node()


def wait_until(cond: Callable[[], bool], timeout: float, period: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(period)
    return bool(cond())


def stamp(sec: int, nanosec: int = 0):
    from builtin_interfaces.msg import Time

    return Time(sec=sec, nanosec=nanosec)


def cloud_msg(points, frame: str, st):
    from deep_pe_ros.ros.pointcloud2 import to_pointcloud2

    return to_pointcloud2(points, frame_id=frame, stamp=st)


def hypothesis_msg(M: np.ndarray, st, parent: str, child: str):
    """A ``~/hypothesis`` TransformStamped: ``M`` maps ``child`` (source) points into ``parent`` (target)."""
    from geometry_msgs.msg import TransformStamped

    from deep_pe_ros.geometry import matrix_to_quaternion

    m = TransformStamped()
    m.header.stamp, m.header.frame_id, m.child_frame_id = st, parent, child
    m.transform.translation.x, m.transform.translation.y, m.transform.translation.z = (float(v) for v in M[:3, 3])
    r = m.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in matrix_to_quaternion(M[:3, :3]))
    return m


def transform_to_matrix(m) -> np.ndarray:
    from deep_pe_ros.geometry import quaternion_to_matrix

    q = m.transform.rotation
    t = m.transform.translation
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w]))
    T[:3, 3] = [t.x, t.y, t.z]
    return T
