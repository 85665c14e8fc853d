"""register_node: registers a source PointCloud2 against a target PointCloud2 online.

A thin adapter: clouds are decoded and paired in the executor's callbacks, registration runs in one
worker thread (so parameter services and subscriptions stay responsive), and each pair's result goes
out as a TransformStamped and a PoseWithCovarianceStamped (the same pose with the covariance of its final
ICP; both only when the pair did not fail), a confidence and a failure flag (Float32 / Bool, no header),
and ``~/result``: a DiagnosticArray carrying the confidence and the failure flag stamped with the source
cloud's stamp, for every formed pair, so a consumer pairs them with the pose by stamp.
An optional ``~/hypothesis`` (e.g. a SLAM loop-closure guess) joins its pair's candidates and gets its
own score on ``~/hypothesis_confidence``. SIGINT and SIGTERM stop the process cleanly at any moment,
start-up included (exit status 0; see ``Stopper``). See docs/node.md for topics, parameters, QoS, the
confidence definition and stopping, docs/replay.md for the loop-closure recipe.
"""

from __future__ import annotations

# ruff: noqa: E402 - the node process arms its SIGINT/SIGTERM handlers (below) before the heavy imports.
import ctypes
import os
import re
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Deque, Dict, List, Optional

NODE_NAME = "register_node"


# --------------------------------------------------------------------------------------------------
# Signals: armed before anything heavy is imported, so SIGINT / SIGTERM at any moment stop the process
# cleanly (exit status 0, no traceback). Plain standard library, no ROS.
# --------------------------------------------------------------------------------------------------
class StopRequested(BaseException):
    """Raised in the main thread by a SIGINT/SIGTERM that arrives while the node is being built.

    A BaseException (like KeyboardInterrupt), so the start-up code's ``except Exception`` lets it by.
    """


def exit_now(status: int = 0) -> None:
    """End the process at once: flush Python's and C's output, then ``os._exit`` (no interpreter
    teardown: torch and Open3D take seconds to finalise, and an abandoned registration thread may still run).
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # a closed or broken stream: nothing more to say anyway
            pass
    try:
        ctypes.CDLL(None).fflush(None)   # rcutils writes its log lines with C stdio
    except Exception:
        pass
    os._exit(status)


class Stopper:
    """SIGINT and SIGTERM handling of the node process, by phase of its life.

    rclpy's own handlers (``rclpy.init`` installs them for SIGINT and SIGTERM) shut the context down
    from another thread while callbacks and the registration worker still publish, and raise
    KeyboardInterrupt anywhere in the main thread, start-up and clean-up included; main() therefore
    initialises rclpy without them and this class decides instead:

    - ``imports`` (before rclpy.init): nothing to clean up, the process exits 0 at once;
    - ``startup`` (rclpy initialised, the node being built: torch, Open3D, evaluator, warm-up): raises
      StopRequested in the main thread; main() shuts rclpy down and exits 0. While a module is being
      imported the handler only notes the signal and :meth:`checkpoint` raises it after the import
      (at the next start-up phase): an extension module's import can run the interrupted Python frame
      from C++, and an exception raised there crosses the C++ frame (pybind11: std::terminate, exit -6);
    - ``running``: only notes the signal; main()'s spin loop sees it within SPIN_S (the signal handler
      only runs between callbacks' Python bytecodes, it never interrupts a publish) and stops in order;
    - a second signal, in any phase, ends the process at once (exit 0).

    Handlers are installed even where SIGINT arrives ignored (a ``node &`` job of a non-interactive
    shell, e.g. ``make demo``, which stops the node with ``kill -INT``), as rclpy does.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: Optional[int] = None
        self.phase = "imports"
        self.armed = False

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def arm(self) -> None:
        if self.armed or threading.current_thread() is not threading.main_thread():
            return
        for s in self.SIGNALS:
            signal.signal(s, self._handle)
        self.armed = True

    def _handle(self, signum, _frame) -> None:
        if self.signum is not None or self.phase == "imports":
            self.signum = self.signum or signum
            exit_now(0)
        self.signum = signum
        if self.phase == "startup" and not _importing(_frame):
            raise StopRequested(signal.Signals(signum).name)

    def checkpoint(self) -> None:
        """At start-up, raise the StopRequested of a signal that arrived during an import."""
        if self.phase == "startup" and self.signum is not None:
            raise StopRequested(self.name)


def _importing(frame) -> bool:
    """Whether ``frame`` runs inside an import (importlib's frames are on its stack)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


STOPPER = Stopper()
# The node's own process (``python -m deep_pe_ros.ros.node``, the ``register_node`` console script or
# ``ros2 run``) arms at once; importing this module anywhere else (tests, launch) changes no handler.
if __name__ == "__main__" or os.path.basename(sys.argv[0] if sys.argv else "") == NODE_NAME:
    STOPPER.arm()

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Bool, Float32

from deep_pe_ros.config import ConfigError, evaluator_identity
from deep_pe_ros.covariance import as_ros as covariance_as_ros
from deep_pe_ros.geometry import matrix_to_quaternion, quaternion_to_matrix, transform_points
from deep_pe_ros.ros import params as P
from deep_pe_ros.ros import stamps
from deep_pe_ros.ros.pointcloud2 import PointCloudError, read_xyz, to_pointcloud2
from deep_pe_ros.startup import Phases
from deep_pe_ros.structures import Cloud, verdict

USAGE = """usage: register_node [-h] [--ros-args -p NAME:=VALUE ... --params-file FILE ...]

Registers each source cloud against a target cloud (SC2-PCR candidates, picked by an evaluator) and
publishes the source->target transform, a confidence in [0, 1] and a failure flag.

Subscribes:  source_cloud, target_cloud       sensor_msgs/PointCloud2 (remap them)
             ~/hypothesis                     geometry_msgs/TransformStamped (optional pose guess;
                                              header.stamp = its source cloud's stamp)
Publishes:   ~/transform                      geometry_msgs/TransformStamped (target <- source)
             ~/pose                           geometry_msgs/PoseWithCovarianceStamped (the same pose,
                                              covariance of its final ICP)
             ~/confidence                     std_msgs/Float32
             ~/failure                        std_msgs/Bool
             ~/result                         diagnostic_msgs/DiagnosticArray (confidence and failure
                                              stamped with the source stamp, every pair)
             ~/hypothesis_confidence          std_msgs/Float32 (score of each ~/hypothesis)
             ~/aligned_cloud                  sensor_msgs/PointCloud2 (publish_aligned_cloud)
             /diagnostics                     diagnostic_msgs/DiagnosticArray (1 Hz)

Parameters:
{params}
"""


# --------------------------------------------------------------------------------------------------
# Pairing: plain Python (no ROS types), so it is unit-tested directly.
# --------------------------------------------------------------------------------------------------
@dataclass
class Entry:
    """One received cloud: its header and either its points or why it could not be decoded."""

    stamp_ns: int
    frame: str
    header: object
    points: Optional[np.ndarray] = None
    error: str = ""
    received: float = field(default_factory=time.monotonic)
    pixels: Optional[np.ndarray] = None     # row/col of each point of an organized cloud


@dataclass
class Pair:
    """A source and the target it is registered against."""

    source: Entry
    target: Entry
    formed: float = field(default_factory=time.monotonic)


class Pairer:
    """Forms pairs from incoming clouds in ``synchronized`` or ``latest_target`` mode.

    synchronized: a new cloud pairs with the buffered cloud of the other topic whose stamp is closest,
    if within ``slop_ns``; buffered clouds older than a formed pair (minus slop) can no longer pair in
    order and are discarded. latest_target: every source pairs with the newest target; a source that
    arrives before any target waits (only the newest one) until a target comes.
    """

    def __init__(self, mode: str = "synchronized", slop_ns: int = 50_000_000, keep: int = 8):
        self.mode, self.slop_ns = mode, int(slop_ns)
        self.sources: Deque[Entry] = deque()
        self.targets: Deque[Entry] = deque()
        self.latest_target: Optional[Entry] = None
        self.pending_source: Optional[Entry] = None
        self.keep = keep
        self.unpaired = 0   # clouds discarded without ever forming a pair

    def reset(self, mode: Optional[str] = None, slop_ns: Optional[int] = None) -> None:
        self.mode = mode or self.mode
        self.slop_ns = self.slop_ns if slop_ns is None else int(slop_ns)
        self.unpaired += len(self.sources) + len(self.targets)
        self.sources.clear()
        self.targets.clear()
        if self.mode != "latest_target":
            self.latest_target, self.pending_source = None, None

    def add_source(self, e: Entry) -> Optional[Pair]:
        if self.mode == "latest_target":
            if self.latest_target is None:
                self.unpaired += self.pending_source is not None
                self.pending_source = e
                return None
            return Pair(e, self.latest_target)
        t = self._take_match(e, self.targets)
        if t is None:
            self._buffer(self.sources, e)
            return None
        return Pair(e, t)

    def add_target(self, e: Entry) -> Optional[Pair]:
        if self.mode == "latest_target":
            self.latest_target = e
            if self.pending_source is not None:
                s, self.pending_source = self.pending_source, None
                return Pair(s, e)
            return None
        s = self._take_match(e, self.sources)
        if s is None:
            self._buffer(self.targets, e)
            return None
        return Pair(s, e)

    def _buffer(self, buf: Deque[Entry], e: Entry) -> None:
        buf.append(e)
        while len(buf) > self.keep:
            buf.popleft()
            self.unpaired += 1

    def _take_match(self, e: Entry, others: Deque[Entry]) -> Optional[Entry]:
        if not others:
            return None
        best = min(others, key=lambda o: abs(o.stamp_ns - e.stamp_ns))
        if abs(best.stamp_ns - e.stamp_ns) > self.slop_ns:
            return None
        others.remove(best)
        horizon = min(best.stamp_ns, e.stamp_ns) - self.slop_ns
        for buf in (self.sources, self.targets):
            stale = [o for o in buf if o.stamp_ns < horizon]
            for o in stale:
                buf.remove(o)
            self.unpaired += len(stale)
        return best


@dataclass
class Hypothesis:
    """An external pose guess (target <- source) for the pair whose source stamp it carries."""

    stamp_ns: int
    T: np.ndarray
    frame: str = ""
    child_frame: str = ""
    received: float = field(default_factory=time.monotonic)


class HypothesisBuffer:
    """Hypotheses waiting for their pair: bounded (oldest evicted, counted), matched by stamp within slop.

    A hypothesis may arrive before its clouds (it waits here) or after its pair was registered (the node
    then finds the pair among the recent ones and verifies it on its own).
    """

    def __init__(self, keep: int = 10, slop_ns: int = 50_000_000):
        self.keep, self.slop_ns = int(keep), int(slop_ns)
        self.items: Deque[Hypothesis] = deque()
        self.dropped = 0

    def __len__(self) -> int:
        return len(self.items)

    def add(self, h: Hypothesis) -> None:
        self.items.append(h)
        while len(self.items) > self.keep:
            self.items.popleft()
            self.dropped += 1

    def take(self, stamp_ns: int) -> Optional[Hypothesis]:
        """Remove and return the hypothesis closest to ``stamp_ns`` (within slop; oldest on ties)."""
        best = None
        for h in self.items:
            d = abs(h.stamp_ns - stamp_ns)
            if d <= self.slop_ns and (best is None or d < abs(best.stamp_ns - stamp_ns)):
                best = h
        if best is not None:
            self.items.remove(best)
        return best


def find_pair(pairs, stamp_ns: int, slop_ns: int) -> Optional[Pair]:
    """The pair whose source stamp is closest to ``stamp_ns``, if within ``slop_ns`` (newest on ties)."""
    best = None
    for p in reversed(pairs):
        d = abs(p.source.stamp_ns - stamp_ns)
        if d <= slop_ns and (best is None or d < abs(best.source.stamp_ns - stamp_ns)):
            best = p
    return best


def hypothesis_confidence(res) -> float:
    """Published ~/hypothesis_confidence: the score of the external hypothesis (the last candidate).

    The evaluator's calibrated confidence of it when there is one (Deep-PE); otherwise a proxy on the
    scale of ~/confidence's: the hypothesis's inlier fraction, i.e. the share of putative correspondences
    within the inlier threshold under the (unrefined) hypothesis (``Result.cc`` of that candidate over
    ``num_correspondences``). 0 when there is nothing to score.
    """
    cands = getattr(res, "candidates", None)
    idx = (len(cands) - 1) if cands is not None else -1
    if idx < 0:
        return 0.0
    conf = res.candidate_confidence(idx) if hasattr(res, "candidate_confidence") else None
    if conf is not None and np.isfinite(conf):
        return float(np.clip(conf, 0.0, 1.0))
    n = int(getattr(res, "num_correspondences", 0) or 0)
    cc = getattr(res, "cc", None)
    if n <= 0 or cc is None or idx >= len(cc):
        return 0.0
    frac = float(cc[idx]) / n
    return float(np.clip(frac, 0.0, 1.0)) if np.isfinite(frac) else 0.0


class KeyedThrottle:
    """Per-kind rate limit for warnings: one line per kind of problem per period, with a skip count.

    rclpy's ``throttle_duration_sec`` keys on the call site, so one malformed kind would hide another.
    """

    def __init__(self, period_s: float = 5.0):
        self.period_s = period_s
        self._last: Dict[str, float] = {}
        self._skipped: Dict[str, int] = {}

    def __call__(self, log: Callable[[str], None], key: str, msg: str) -> bool:
        key = re.sub(r"\d+", "#", key)
        now = time.monotonic()
        if now - self._last.get(key, -1e18) < self.period_s:
            self._skipped[key] = self._skipped.get(key, 0) + 1
            return False
        skipped = self._skipped.pop(key, 0)
        self._last[key] = now
        log(msg + (f" ({skipped} similar suppressed)" if skipped else ""))
        return True


# --------------------------------------------------------------------------------------------------
# The node
# --------------------------------------------------------------------------------------------------
class StartupError(RuntimeError):
    """The node cannot run with the given parameters or weights; the message is one line."""


class RegisterNode(Node):
    """Subscribes two clouds, registers pairs in a worker thread, publishes pose/confidence/failure."""

    def __init__(self, startup: Optional[Phases] = None, **kwargs):
        """``startup``: the phases timed so far (``main`` passes interpreter, imports and rclpy.init);
        the node adds its own and logs the breakdown just before ``ready``.
        """
        startup = startup or Phases(first=None)
        # Publishing ends for good at close(); the lock makes a publish and close() exclusive, so no
        # publish ever reaches a destroyed publisher or a shut-down context.
        self._pub_lock = threading.Lock()
        self._closed = False
        self._diag_timer = None
        super().__init__(NODE_NAME, allow_undeclared_parameters=False,
                         automatically_declare_parameters_from_overrides=False, **kwargs)
        self._throttle = KeyedThrottle(5.0)
        self._declare_parameters()
        values = self._values()
        try:
            self._cfg = P.config_from(values)
        except ConfigError as e:
            raise StartupError(str(e)) from None
        startup.mark("parameters")
        self._pipe = self._make_pipeline(self._cfg, startup)
        self._run_cfg = self._cfg       # the Config the worker's pipeline runs with
        self._next_pipe = None          # rebuilt by a parameter change, swapped in by the worker
        self._next_cfg = None
        self._candidate = None
        self._pairing_lock = threading.Lock()
        self._pairer = Pairer(values["pairing"], int(values["sync_slop"] * 1e9))
        self._last_target_key = None
        self._stats = dict(source_clouds=0, target_clouds=0, malformed_clouds=0, pairs_formed=0,
                           pairs_processed=0, pairs_dropped=0, pairs_failed=0, hypotheses_received=0,
                           hypotheses_scored=0, target_reuses=0)
        # Loop-closure hypotheses: waiting ones, recently registered pairs (for late hypotheses) and
        # verification jobs of such late hypotheses; one lock so a hypothesis is never missed.
        self._hyp_lock = threading.Lock()
        self._hyps = HypothesisBuffer(10, int(values["sync_slop"] * 1e9))
        self._recent: Deque[Pair] = deque(maxlen=4)
        self._verify_jobs: Deque = deque()
        self._verify_dropped = 0
        self._last: Dict[str, object] = {}

        live = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST,
                          reliability=(ReliabilityPolicy.RELIABLE if values["reliable_qos"]
                                       else ReliabilityPolicy.BEST_EFFORT),
                          durability=DurabilityPolicy.VOLATILE)
        self._latched_qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                                       reliability=ReliabilityPolicy.RELIABLE,
                                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._latched_sub = None
        self.create_subscription(PointCloud2, "source_cloud", self._on_source, live)
        self.create_subscription(PointCloud2, "target_cloud", self._on_target, live)
        self.create_subscription(TransformStamped, "~/hypothesis", self._on_hypothesis,
                                 QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                                            reliability=ReliabilityPolicy.RELIABLE))
        self._update_latched_subscription(values["pairing"])
        self._pub_tf = self.create_publisher(TransformStamped, "~/transform", 10)
        self._pub_conf = self.create_publisher(Float32, "~/confidence", 10)
        self._pub_fail = self.create_publisher(Bool, "~/failure", 10)
        self._pub_pose = self.create_publisher(PoseWithCovarianceStamped, "~/pose", 10)
        self._pub_result = self.create_publisher(DiagnosticArray, "~/result", 10)
        self._pub_aligned = self.create_publisher(PointCloud2, "~/aligned_cloud", 2)
        self._pub_hyp = self.create_publisher(Float32, "~/hypothesis_confidence", 10)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)

        self._cv = threading.Condition()
        self._slot: Optional[Pair] = None
        self._busy = False
        self._stop = False
        self._worker = threading.Thread(target=self._work, name="registration", daemon=True)
        self._worker.start()

        self.add_pre_set_parameters_callback(self._expand_preset)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        startup.mark("topics")
        self.get_logger().info(f"start-up {startup.summary()}")
        paths = compute_paths(self._cfg)
        self.get_logger().info(
            f"ready: evaluator={self._cfg.evaluator} config={self._cfg.preset} "
            f"voxel={self._cfg.voxel_size:g} m sensor={self._cfg.sensor_model} pairing={values['pairing']} "
            f"qos={'reliable' if values['reliable_qos'] else 'best_effort'}" + (f" paths: {paths}" if paths else ""))

    # ---------------------------------------------------------------- parameters
    def _declare_parameters(self) -> None:
        """Declare every row of the table; fail on parameter overrides nobody declared."""
        first = P.BY_NAME["config"]
        name = self.declare_parameter(first.name, "indoor", P.descriptor(first)).value
        bad = P.check_choice("config", name)
        if bad:
            raise StartupError(bad)
        base = P.preset(name)
        for p in P.PARAMS[1:]:
            self.declare_parameter(p.name, p.default_from(base), P.descriptor(p))
        for p in P.PARAMS:
            bad = P.check_choice(p.name, self.get_parameter(p.name).value)
            if bad:
                raise StartupError(bad)
        # rclpy silently ignores overrides (params file, -p) for undeclared names; a typo in a
        # params file would go unnoticed, so refuse them. _parameter_overrides holds exactly the
        # overrides addressed to this node (rclpy keeps no public accessor).
        overrides = getattr(self, "_parameter_overrides", {})
        unknown = sorted(n for n in overrides if not self.has_parameter(n))
        if unknown:
            raise StartupError(f"unknown parameter(s) {', '.join(unknown)} "
                               f"(declared: {', '.join(p.name for p in P.PARAMS)})")

    def _values(self, changes: Optional[List[Parameter]] = None) -> Dict[str, object]:
        values = {p.name: self.get_parameter(p.name).value for p in P.PARAMS}
        for c in changes or []:
            values[c.name] = c.value
        return values

    def _make_pipeline(self, cfg, startup: Optional[Phases] = None):
        """A warmed-up Pipeline; at start-up (``startup`` given) its imports, evaluator and warm-up
        are timed as phases of their own.
        """
        try:
            if startup is not None:
                import torch  # noqa: F401 - timed here: the largest single piece of start-up

                startup.mark("import torch")
                import open3d  # noqa: F401

                startup.mark("import open3d")
            from deep_pe_ros.pipeline import Pipeline

            if startup is not None:
                startup.mark("import library")
            pipe = Pipeline(cfg)
        except (ConfigError, RuntimeError, OSError, ValueError, ImportError) as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise StartupError(f"cannot create pipeline ({cfg.evaluator}): {msg}") from None
        if startup is not None:
            for name, seconds in pipe.startup_s.items():
                startup.add(name, seconds)
        return pipe

    def _expand_preset(self, changes: List[Parameter]) -> List[Parameter]:
        """Setting ``config`` also resets the preset-derived parameters (unless set alongside)."""
        out = list(changes)
        names = {c.name for c in changes}
        for c in changes:
            if c.name == "config" and P.check_choice("config", c.value) is None:
                for name, value in P.preset_values(c.value).items():
                    if name not in names:
                        out.append(Parameter(name, value=value))
        return out

    def _validate_parameters(self, changes: List[Parameter]) -> SetParametersResult:
        """Accept a change only if the resulting Config validates and its pipeline can be built."""
        values = self._values(changes)
        for c in changes:
            bad = P.check_choice(c.name, c.value)
            if bad:
                return SetParametersResult(successful=False, reason=bad)
        try:
            cfg = P.config_from(values)
        except ConfigError as e:
            return SetParametersResult(successful=False, reason=str(e))
        pipe = None
        # A new evaluator identity means new weights or trust head: build it here so a bad path is refused
        # now (the same fields Pipeline.config rebuilds its evaluator for).
        if evaluator_identity(cfg) != evaluator_identity(self._cfg):
            try:
                pipe = self._make_pipeline(cfg)
            except StartupError as e:
                return SetParametersResult(successful=False, reason=str(e))
        self._candidate = (cfg, pipe)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, changes: List[Parameter]) -> None:
        """Hand the accepted Config (and a rebuilt pipeline) to the worker for its next pair."""
        cand, self._candidate = getattr(self, "_candidate", None), None
        if cand is not None:
            cfg, pipe = cand
            with self._cv:
                self._cfg = cfg
                if pipe is not None:
                    self._next_pipe, self._next_cfg = pipe, None
                elif self._next_pipe is not None:
                    self._next_pipe.config = cfg
                else:
                    self._next_cfg = cfg
        if {c.name for c in changes} & {"pairing", "sync_slop"}:
            v = self._values()
            with self._pairing_lock:
                self._pairer.reset(v["pairing"], int(v["sync_slop"] * 1e9))
            with self._hyp_lock:
                self._hyps.slop_ns = int(v["sync_slop"] * 1e9)
            self._update_latched_subscription(v["pairing"])
        self.get_logger().info("parameters set: " + ", ".join(f"{c.name}={c.value!r}" for c in changes))

    def _update_latched_subscription(self, pairing: str) -> None:
        """latest_target also subscribes the target reliable + transient-local, to get a latched map.

        No single QoS receives both: a volatile subscription gets no history from a transient-local
        publisher, and a transient-local one is incompatible with volatile publishers. So the live
        subscription serves ordinary publishers and this one a latched target published before the
        node started (the duplicate copy is skipped in _on_target). Its incompatible-QoS event with
        volatile publishers is expected and silenced here.
        """
        want = pairing == "latest_target"
        if want and self._latched_sub is None:
            self._latched_sub = self.create_subscription(
                PointCloud2, "target_cloud", self._on_target, self._latched_qos,
                event_callbacks=SubscriptionEventCallbacks(incompatible_qos=lambda _e: None,
                                                           use_default_callbacks=False))
        elif not want and self._latched_sub is not None:
            self.destroy_subscription(self._latched_sub)
            self._latched_sub = None

    # ---------------------------------------------------------------- input
    def _warn(self, key: str, msg: str) -> None:
        if not self._closed:       # a registration that outlives close() says nothing more
            self._throttle(self.get_logger().warning, key, msg)

    def _publish(self, pub, msg) -> bool:
        """Publish unless the node is closed or its context shut down (then drop ``msg``, say nothing)."""
        with self._pub_lock:
            if self._closed:
                return False
            try:
                pub.publish(msg)
            except Exception:   # RCLError / InvalidHandle: the context went away under us (shut down elsewhere)
                if self.context.ok():
                    raise
                return False
        return True

    def _decode(self, msg: PointCloud2, topic: str) -> Entry:
        e = Entry(stamp_ns=stamps.stamp_ns(msg.header.stamp), frame=msg.header.frame_id, header=msg.header)
        try:
            e.points, e.pixels = read_xyz(msg, return_pixels=True)
        except PointCloudError as err:
            e.error = f"{topic}: {err}"
            self._stats["malformed_clouds"] += 1
            self._warn(topic + str(err), f"unusable {topic} (stamp {e.stamp_ns * 1e-9:.3f}): {err}")
        if not e.frame:
            self._warn(topic + "frame", f"{topic} has an empty header.frame_id; outputs will carry "
                       "an empty frame too")
        return e

    def _on_source(self, msg: PointCloud2) -> None:
        self._stats["source_clouds"] += 1
        e = self._decode(msg, "source_cloud")
        with self._pairing_lock:
            pair = self._pairer.add_source(e)
        if pair is not None:
            self._dispatch(pair)

    def _on_target(self, msg: PointCloud2) -> None:
        # In latest_target mode both target subscriptions deliver a cloud from a reliable
        # transient-local publisher; the second copy is skipped.
        if self._latched_sub is not None:
            key = (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id, msg.width,
                   msg.height, len(msg.data))
            if key == self._last_target_key:
                return
            self._last_target_key = key
        self._stats["target_clouds"] += 1
        e = self._decode(msg, "target_cloud")
        with self._pairing_lock:
            pair = self._pairer.add_target(e)
        if pair is not None:
            self._dispatch(pair)

    def _on_hypothesis(self, msg: TransformStamped) -> None:
        """Buffer a hypothesis for its pair, or verify a pair already registered (a late hypothesis)."""
        ns = stamps.stamp_ns(msg.header.stamp)
        q = msg.transform.rotation
        t = msg.transform.translation
        quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
        tr = np.array([t.x, t.y, t.z], dtype=np.float64)
        if not (np.isfinite(quat).all() and np.isfinite(tr).all()) or np.linalg.norm(quat) < 1e-6:
            self._warn("hypothesis", f"ignored hypothesis at stamp {ns * 1e-9:.3f}: non-finite "
                       "translation or zero quaternion")
            return
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix(quat)
        T[:3, 3] = tr
        h = Hypothesis(ns, T, msg.header.frame_id, msg.child_frame_id)
        with self._hyp_lock:
            self._stats["hypotheses_received"] += 1
            pair = find_pair(self._recent, ns, self._hyps.slop_ns)
            if pair is None:
                self._hyps.add(h)
                return
        self._queue_verify(pair, h)

    def _queue_verify(self, pair: Pair, h: Hypothesis) -> None:
        with self._cv:
            self._verify_jobs.append((pair, h))
            while len(self._verify_jobs) > 10:
                self._verify_jobs.popleft()
                self._verify_dropped += 1
            self._cv.notify()

    def _dispatch(self, pair: Pair) -> None:
        """Queue a pair for the worker (one slot: a newer pair replaces a waiting one)."""
        self._stats["pairs_formed"] += 1
        bad = pair.source.error or pair.target.error
        if bad:
            self._publish_failure(pair, bad)
            with self._hyp_lock:
                h = self._hyps.take(pair.source.stamp_ns)
                self._recent.append(pair)
            if h is not None:
                self._publish_hypothesis(0.0)
            return
        with self._cv:
            if self._slot is not None:
                self._stats["pairs_dropped"] += 1
            self._slot = pair
            self._cv.notify()

    # ---------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            with self._cv:
                while self._slot is None and not self._verify_jobs and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                # A late hypothesis's verification goes first: a SLAM back end is waiting on it.
                job = self._verify_jobs.popleft() if self._verify_jobs else None
                pair = None
                if job is None:
                    pair, self._slot = self._slot, None
                self._busy = True
                if self._next_pipe is not None:
                    self._pipe, self._run_cfg, self._next_pipe = self._next_pipe, self._cfg, None
                if self._next_cfg is not None:
                    cfg, self._next_cfg = self._next_cfg, None
                    try:
                        self._pipe.config = cfg
                        self._run_cfg = cfg
                    except Exception as err:  # keep registering with the previous parameters
                        if not self._closed:
                            self.get_logger().error(f"parameters not applied: {err}")
                pipe, cfg = self._pipe, self._run_cfg
            try:
                if job is not None:
                    self._verify(job[0], job[1], pipe)
                else:
                    self._process(pair, pipe, cfg)
                    self._after_pair(pair, pipe)
            except Exception as err:  # the node must outlive any single pair
                if self._stop:
                    return
                reason = f"{type(err).__name__}: {err}".splitlines()[0]
                self._warn("worker" + type(err).__name__, f"registration raised {reason}")
                if job is None:
                    self._publish_failure(pair, reason)
            finally:
                with self._cv:
                    self._busy = False

    def _process(self, pair: Pair, pipe, cfg) -> None:
        src, tgt = pair.source, pair.target
        with self._hyp_lock:
            hyp = self._hyps.take(src.stamp_ns)
        if hyp is not None:
            self._check_frames(pair, hyp)
        try:
            res = pipe.register(Cloud(points=src.points, frame=src.frame, pixels=src.pixels),
                                Cloud(points=tgt.points, frame=tgt.frame, pixels=tgt.pixels),
                                hypotheses=None if hyp is None else hyp.T[None])
        except ValueError as err:
            reason = str(err).splitlines()[0] if str(err) else "cannot register"
            self._warn("register" + reason, f"pair at stamp {src.stamp_ns * 1e-9:.3f} not registered: "
                       f"{reason}")
            self._publish_failure(pair, reason)
            if hyp is not None:
                self._publish_hypothesis(0.0)
            return
        except Exception:
            if hyp is not None:
                self._publish_hypothesis(0.0)
            raise
        conf, failed, reason = verdict(res, cfg.lambda_)
        if self._stop:        # closed while this pair was registered: its result goes nowhere
            return
        if not failed:
            tf = self._transform_msg(pair, res.transform)
            self._publish(self._pub_tf, tf)
            self._publish(self._pub_pose, self._pose_msg(tf, getattr(res, "covariance", None)))
            if self.get_parameter("publish_aligned_cloud").value:
                moved = transform_points(res.transform, src.points)
                self._publish(self._pub_aligned, to_pointcloud2(moved, tgt.frame, src.header.stamp))
        self._publish(self._pub_conf, Float32(data=conf))
        self._publish(self._pub_fail, Bool(data=failed))
        self._publish(self._pub_result, self._result_msg(pair, conf, failed, reason, res))
        if hyp is not None:
            self._publish_hypothesis(hypothesis_confidence(res))
        with self._cv:
            self._stats["pairs_processed"] += 1
            self._stats["pairs_failed"] += failed
            self._stats["target_reuses"] += bool(getattr(res, "target_reused", False))
            self._last = dict(latency_ms=(time.monotonic() - pair.formed) * 1e3, confidence=conf,
                              failed=failed, reason=reason, timings=dict(res.timings_ms or {}),
                              correspondences=int(res.num_correspondences or 0), violation=res.visibility,
                              network_confidence=getattr(res, "raw_confidence", None),
                              support=getattr(res, "support", None))
        if failed:
            self._warn("failed", f"pair at stamp {src.stamp_ns * 1e-9:.3f} failed: {reason}")

    def _after_pair(self, pair: Pair, pipe) -> None:
        """Remember the pair for late hypotheses; verify one that came in while it was registered."""
        with self._hyp_lock:
            self._recent.append(pair)
            late = self._hyps.take(pair.source.stamp_ns)
        if late is not None:
            self._verify(pair, late, pipe)

    def _verify(self, pair: Pair, hyp: Hypothesis, pipe) -> None:
        """Score a hypothesis that arrived after its pair was registered; publishes only its score."""
        if pair.source.error or pair.target.error:
            self._publish_hypothesis(0.0)
            return
        self._check_frames(pair, hyp)
        try:
            res = pipe.register(Cloud(points=pair.source.points, frame=pair.source.frame, pixels=pair.source.pixels),
                                Cloud(points=pair.target.points, frame=pair.target.frame, pixels=pair.target.pixels),
                                hypotheses=hyp.T[None])
        except Exception as err:
            reason = f"{type(err).__name__}: {err}".splitlines()[0]
            self._warn("verify" + type(err).__name__, f"hypothesis at stamp {hyp.stamp_ns * 1e-9:.3f} "
                       f"not scored: {reason}")
            self._publish_hypothesis(0.0)
            return
        self._publish_hypothesis(hypothesis_confidence(res))

    def _check_frames(self, pair: Pair, hyp: Hypothesis) -> None:
        if (hyp.frame and hyp.frame != pair.target.frame) or (hyp.child_frame and hyp.child_frame != pair.source.frame):
            self._warn("hypothesis frames", f"hypothesis {hyp.frame!r} <- {hyp.child_frame!r} at stamp "
                       f"{hyp.stamp_ns * 1e-9:.3f} names other frames than its pair ({pair.target.frame!r} <- "
                       f"{pair.source.frame!r}); used as given")

    def _publish_hypothesis(self, value: float) -> None:
        if not self._publish(self._pub_hyp, Float32(data=float(value))):
            return
        with self._cv:
            self._stats["hypotheses_scored"] += 1

    def _publish_failure(self, pair: Pair, reason: str) -> None:
        if not self._publish(self._pub_conf, Float32(data=0.0)):
            return
        self._publish(self._pub_fail, Bool(data=True))
        self._publish(self._pub_result, self._result_msg(pair, 0.0, True, reason))
        with self._cv:
            self._stats["pairs_failed"] += 1
            self._last = dict(latency_ms=(time.monotonic() - pair.formed) * 1e3, confidence=0.0,
                              failed=True, reason=reason, timings={}, correspondences=0)

    def _transform_msg(self, pair: Pair, T: np.ndarray) -> TransformStamped:
        m = TransformStamped()
        m.header.stamp = pair.source.header.stamp
        m.header.frame_id = pair.target.frame
        m.child_frame_id = pair.source.frame
        T = np.asarray(T, dtype=np.float64)
        m.transform.translation.x, m.transform.translation.y, m.transform.translation.z = (
            float(v) for v in T[:3, 3])
        q = matrix_to_quaternion(T[:3, :3])
        r = m.transform.rotation
        r.x, r.y, r.z, r.w = (float(v) for v in q)
        return m

    @staticmethod
    def _pose_msg(tf: TransformStamped, cov) -> PoseWithCovarianceStamped:
        """``~/pose``: the header and pose of the pair's ``~/transform`` message ``tf`` (the source frame's
        origin and orientation in the target frame) with the final ICP's covariance
        (deep_pe_ros/covariance.py), row-major.
        """
        m = PoseWithCovarianceStamped()
        m.header = tf.header
        p, tr = m.pose.pose, tf.transform.translation
        p.position.x, p.position.y, p.position.z = tr.x, tr.y, tr.z
        p.orientation = tf.transform.rotation
        m.pose.covariance = covariance_as_ros(cov)
        return m

    def _result_msg(self, pair: Pair, conf: float, failed: bool, reason: str, res=None) -> DiagnosticArray:
        """``~/result``: the pair's confidence and failure flag with the source stamp (header.stamp and the
        ``stamp`` value) and the target frame, so a consumer can pair them with ``~/pose`` by stamp.
        """
        st = DiagnosticStatus(name=f"{self.get_name()}: result", hardware_id=pair.source.frame)
        st.level = DiagnosticStatus.ERROR if failed else DiagnosticStatus.OK
        st.message = (reason or "failed") if failed else "registered"
        stamp_ns = pair.source.stamp_ns
        kv = {"confidence": f"{conf:.6f}", "failed": "true" if failed else "false",
              "stamp": stamps.format_stamp(stamp_ns)}
        if res is not None:
            if getattr(res, "raw_confidence", None) is not None:
                kv["network_confidence"] = f"{res.raw_confidence:.6f}"
            if getattr(res, "support", None) is not None:
                kv["support"] = str(int(res.support))
            if getattr(res, "inlier_fraction", None) is not None and getattr(res, "best", -1) >= 0:
                kv["inlier_fraction"] = f"{res.inlier_fraction:.6f}"
        st.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        arr = DiagnosticArray(status=[st])
        if pair.source.header is not None:
            arr.header.stamp = pair.source.header.stamp
        else:
            arr.header.stamp.sec, arr.header.stamp.nanosec = divmod(stamp_ns, stamps.NS_PER_S)
        arr.header.frame_id = pair.target.frame
        return arr

    # ---------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        if self._closed:
            return
        with self._cv:
            stats, last = dict(self._stats), dict(self._last)
            queued, busy = self._slot is not None, self._busy
            stats["hypotheses_dropped"] = self._verify_dropped
        with self._pairing_lock:
            stats["clouds_unpaired"] = self._pairer.unpaired
        with self._hyp_lock:
            stats["hypotheses_waiting"] = len(self._hyps)
            stats["hypotheses_dropped"] += self._hyps.dropped
        st = DiagnosticStatus(name=f"{self.get_name()}: registration", hardware_id="")
        st.level = DiagnosticStatus.WARN if last.get("failed") else DiagnosticStatus.OK
        st.message = ("last pair failed: " + str(last.get("reason", ""))) if last.get("failed") else (
            "ok" if last else "waiting for clouds")
        kv = [KeyValue(key=k, value=str(v)) for k, v in stats.items()]
        kv += [KeyValue(key="queued", value=str(int(queued))), KeyValue(key="busy", value=str(int(busy))),
               KeyValue(key="evaluator", value=self._cfg.evaluator)]
        if last:
            kv += [KeyValue(key="last_latency_ms", value=f"{last['latency_ms']:.1f}"),
                   KeyValue(key="last_confidence", value=f"{last['confidence']:.4f}"),
                   KeyValue(key="last_correspondences", value=str(last["correspondences"]))]
            if last.get("violation") is not None:
                kv.append(KeyValue(key="last_free_space_violation", value=f"{last['violation']:.4f}"))
            if last.get("network_confidence") is not None:      # Deep-PE before the trust head
                kv.append(KeyValue(key="last_network_confidence", value=f"{last['network_confidence']:.4f}"))
            if last.get("support") is not None:
                kv.append(KeyValue(key="last_support", value=str(last["support"])))
            kv += [KeyValue(key=f"time_{k}_ms", value=f"{v:.1f}") for k, v in last["timings"].items()]
        st.values = kv
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._publish(self._pub_diag, arr)

    # ---------------------------------------------------------------- shutdown
    def close(self, join_s: float = 5.0) -> bool:
        """Stop for good: no publish from here on, diagnostics timer destroyed, worker told to stop and
        given ``join_s`` to end; a pair being registered then is dropped (its result is not published).
        True if the worker has ended (else it is abandoned: it only computes and publishes nothing).
        """
        with self._pub_lock:
            self._closed = True
        with self._cv:
            self._stop = True
            self._slot = None
            self._verify_jobs.clear()
            self._cv.notify_all()
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        if threading.current_thread() is not self._worker:
            self._worker.join(timeout=join_s)
        return not self._worker.is_alive()

    def destroy_node(self):
        if not self._closed:
            self.close()
        return super().destroy_node()


def usage() -> str:
    return USAGE.format(params=P.usage())


def compute_paths(cfg=None) -> str:
    """The compute paths chosen for this machine (``deep_pe_ros.kernels.describe()``; for ``cfg``'s device,
    ``count_gemm`` and ``blas_threads`` when given), for the ready line; "" where that module or function
    does not exist.
    """
    try:
        from deep_pe_ros import kernels

        describe = kernels.describe
    except (ImportError, AttributeError):
        return ""
    try:
        try:
            if cfg is None:
                raise TypeError
            from deep_pe_ros.devices import resolve_device

            dev, gemm = resolve_device(cfg.device), getattr(cfg, "count_gemm", None)
            try:
                text = describe(dev, gemm, blas=getattr(cfg, "blas_threads", 0))
            except TypeError:       # a describe() without the BLAS argument
                text = describe(dev, gemm)
        except TypeError:           # a describe() without those arguments
            text = describe()
        text = str(text).strip()
    except Exception as err:  # the ready line must not fail over its description
        return f"unknown ({type(err).__name__}: {err})".splitlines()[0]
    return text.splitlines()[0] if text else ""


SPIN_S = 0.2        # the spin loop's wait: how soon a signal is acted on when no callback is due
STOP_JOIN_S = 1.0   # how long a stop waits for a registration in progress before abandoning it


def main(args: Optional[List[str]] = None) -> int:
    """Console script ``register_node``: spin until SIGINT / SIGTERM; exit 1 with one line if it cannot start.

    ``args`` is a full argv, program name first (default ``sys.argv``), as rclpy.init() expects. A stop by
    signal, at any moment, ends the process with status 0 (see Stopper): once rclpy is initialised, main()
    ends the process itself (``exit_now``) instead of returning.
    """
    STOPPER.arm()
    argv = list(sys.argv if args is None else args)
    user = argv[1:]
    if "--ros-args" in user:
        user = user[:user.index("--ros-args")]
    if any(a in ("-h", "--help") for a in user):
        print(usage())
        return 0
    if user:
        print(f"{NODE_NAME}: unexpected argument(s) {' '.join(user)}\n\n{usage()}", file=sys.stderr)
        return 2

    startup = Phases(first="python + rclpy imports", on_mark=STOPPER.checkpoint)
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    STOPPER.phase = "startup"
    node = None
    executor = None
    status = 0
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        startup.mark("rclpy.init")
        try:
            node = RegisterNode(startup)
            STOPPER.checkpoint()      # a signal deferred by the last import of the start-up
        except Exception as err:  # one readable line instead of a traceback
            if STOPPER.requested:    # the signal's StopRequested was swallowed and turned into this
                raise StopRequested(STOPPER.name) from None
            text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            print(f"{NODE_NAME}: cannot start: {text}", file=sys.stderr)
            status = 1
        else:
            STOPPER.phase = "running"
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            while not STOPPER.requested and rclpy.ok():
                executor.spin_once(timeout_sec=SPIN_S)
    except (StopRequested, KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        STOPPER.phase = "stopping"
        _stop(node, executor, rclpy)
    if status:
        return status
    exit_now(0)
    return 0


def _stop(node: Optional[RegisterNode], executor, rclpy) -> None:
    """The orderly end: log why, stop the executor, close the node (publishing, timer, worker), destroy
    it, shut rclpy down. Runs once, in the main thread; a second signal meanwhile exits at once.
    """
    try:
        if node is not None:
            if STOPPER.requested:
                node.get_logger().info(f"{STOPPER.name}: stopping")
            if executor is not None:
                executor.shutdown(timeout_sec=1.0)
            busy = node._busy
            if not node.close(join_s=STOP_JOIN_S) and busy:
                node.get_logger().info("a registration in progress was abandoned")
            node.destroy_node()
        elif STOPPER.requested:
            from rclpy.logging import get_logger

            get_logger(NODE_NAME).info(f"{STOPPER.name} during start-up: stopping")
        rclpy.try_shutdown()
    except Exception as err:  # the process ends anyway; say what went wrong in one line
        print(f"{NODE_NAME}: while stopping: {type(err).__name__}: {err}".splitlines()[0], file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
