"""demo_publisher: streams cloud pairs with known ground truth to register_node and scores its answers.

Each pair is the shared real 3DMatch pair (when ../shared/data/real/3dmatch_demo.npz or --data
exists) or a built-in synthetic room, with the source moved by a random known rigid motion and cropped
by a random plane. The target goes out (latched) on ``target_cloud``, then the source with the same
stamp on ``source_cloud``, and the ground truth on ``~/ground_truth``. Unless --no-wait, the demo waits
for the node's answer to each pair and prints confidence, failure flag and RRE/RTE.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

from deep_pe_ros import geometry as G

# In a source checkout the shared real pair lies beside the repository (../shared/data/real); an installed
# package falls back to the built-in synthetic room. DEEP_PE_REAL_PAIR overrides both.
REAL_PAIR = Path(os.environ.get("DEEP_PE_REAL_PAIR",
                                Path(__file__).resolve().parents[2].parent / "shared/data/real/3dmatch_demo.npz"))


# --------------------------------------------------------------------------------------------------
# Pairs
# --------------------------------------------------------------------------------------------------
def _box(rng, size, center, yaw, density):
    """Points on the surface of a yawed box (all six faces, area-weighted)."""
    sx, sy, sz = size
    faces = [((sy, sz), 0), ((sy, sz), 0), ((sx, sz), 1), ((sx, sz), 1), ((sx, sy), 2), ((sx, sy), 2)]
    pts = []
    for i, ((a, b), axis) in enumerate(faces):
        n = max(4, int(a * b * density))
        uv = rng.uniform(-0.5, 0.5, (n, 2)) * [a, b]
        p = np.zeros((n, 3))
        other = [k for k in range(3) if k != axis]
        p[:, other[0]], p[:, other[1]] = uv[:, 0], uv[:, 1]
        p[:, axis] = (0.5 if i % 2 else -0.5) * size[axis]
        pts.append(p)
    p = np.concatenate(pts)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return p @ R.T + center


def _cylinder(rng, radius, height, center, density):
    n = int(2 * np.pi * radius * height * density)
    a = rng.uniform(0, 2 * np.pi, n)
    side = np.stack([radius * np.cos(a), radius * np.sin(a), rng.uniform(0, height, n)], 1)
    m = int(np.pi * radius ** 2 * density)
    r, b = radius * np.sqrt(rng.uniform(0, 1, m)), rng.uniform(0, 2 * np.pi, m)
    top = np.stack([r * np.cos(b), r * np.sin(b), np.full(m, height)], 1)
    return np.concatenate([side, top]) + center


def _sphere(rng, radius, center, density):
    n = int(4 * np.pi * radius ** 2 * density)
    v = rng.normal(size=(n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True) + center


def synthetic_pair(seed: int = 0, density: float = 250.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A furnished 6 m x 5 m room seen from two overlapping viewpoints: (src, tgt, T src->tgt)."""
    rng = np.random.default_rng(seed)
    L, W, H = 6.0, 5.0, 2.5
    parts = [np.column_stack([rng.uniform(0, L, int(L * W * density)), rng.uniform(0, W, int(L * W * density)),
                              np.zeros(int(L * W * density))])]
    for x0, y0, x1, y1 in ((0, 0, L, 0), (0, W, L, W), (0, 0, 0, W)):   # three walls
        length = np.hypot(x1 - x0, y1 - y0)
        n = int(length * H * density)
        u = rng.uniform(0, 1, n)
        parts.append(np.column_stack([x0 + u * (x1 - x0), y0 + u * (y1 - y0), rng.uniform(0, H, n)]))
    for _ in range(7):
        size = rng.uniform([0.3, 0.3, 0.3], [1.2, 0.9, 1.4])
        center = [rng.uniform(0.6, L - 0.6), rng.uniform(0.6, W - 0.6), size[2] / 2]
        parts.append(_box(rng, size, np.array(center), rng.uniform(0, np.pi), density))
    for _ in range(3):
        r, h = rng.uniform(0.1, 0.3), rng.uniform(0.5, 2.0)
        parts.append(_cylinder(rng, r, h, np.array([rng.uniform(0.5, L - 0.5), rng.uniform(0.5, W - 0.5), 0]),
                               density))
    for _ in range(2):
        r = rng.uniform(0.15, 0.4)
        parts.append(_sphere(rng, r, np.array([rng.uniform(0.5, L - 0.5), rng.uniform(0.5, W - 0.5), r + 0.6]),
                             density))
    world = np.concatenate(parts) + rng.normal(scale=0.003, size=(sum(len(p) for p in parts), 3))
    tgt = world[world[:, 0] < 4.0]                     # target sensor frame = world
    src_world = world[world[:, 0] > 1.8]
    B = G.make_T(G.random_rotation(rng, max_deg=40.0), rng.uniform(-1.0, 1.0, 3))   # source frame pose in world
    return G.transform_points(G.invert(B), src_world), tgt, B


def base_pair(data: Optional[Path], synthetic: bool) -> Tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    path = data or REAL_PAIR
    if not synthetic and path.exists():
        d = np.load(path)
        return d["src"].astype(np.float64), d["tgt"].astype(np.float64), d["T"].astype(np.float64), str(path)
    if data is not None and not synthetic:
        raise SystemExit(f"demo_publisher: {data} not found")
    src, tgt, T = synthetic_pair()
    return src, tgt, T, "built-in synthetic room"


def make_pairs(src, tgt, T, n: int, seed: int, max_deg: float = 45.0, crop: float = 0.15):
    """Make n (source, target, ground truth) pairs: the source moved by a random rigid A, cropped by a plane.

    Ground truth source->target becomes T·A⁻¹. Pair 0 is the pair as given.
    """
    rng = np.random.default_rng(seed)
    out = [(src, tgt, T)]
    for _ in range(n - 1):
        A = G.make_T(G.random_rotation(rng, max_deg=max_deg), rng.uniform(-0.5, 0.5, 3))
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        proj = (src - src.mean(0)) @ d
        keep = proj < np.quantile(proj, 1.0 - rng.uniform(0.0, crop))
        out.append((G.transform_points(A, src[keep]), tgt, T @ G.invert(A)))
    return out


def zero_overlap_pair(tgt):
    """Two halves of the target, 1 m apart along its longest axis: no overlap, no true pose (None)."""
    axis = int(np.argmax(np.ptp(tgt, axis=0)))
    cut = np.median(tgt[:, axis])
    return tgt[tgt[:, axis] < cut - 0.5], tgt[tgt[:, axis] > cut + 0.5], None


# --------------------------------------------------------------------------------------------------
# ROS
# --------------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="demo_publisher", description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=10, help="number of pairs to send (default 10)")
    p.add_argument("--data", type=Path, default=None,
                   help=f"npz with src, tgt, T (default {REAL_PAIR} when present, else synthetic)")
    p.add_argument("--synthetic", action="store_true", help="use the built-in synthetic room")
    p.add_argument("--node", default="register_node", help="name of the register node (default %(default)s)")
    p.add_argument("--source-frame", default="camera")
    p.add_argument("--target-frame", default="map")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--with-failure", action="store_true",
                   help="make the last pair one without overlap (the node should flag it)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for each answer")
    p.add_argument("--connect-timeout", type=float, default=60.0, help="seconds to wait for the node")
    p.add_argument("--no-wait", action="store_true", help="stream open-loop at --period, do not score")
    p.add_argument("--period", type=float, default=1.0, help="seconds between pairs with --no-wait")
    return p


class Demo:
    """Publisher of pairs + recorder of the node's answers."""

    def __init__(self, node_name: str):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Bool, Float32

        self.node = rclpy.create_node("demo_publisher")
        rel = ReliabilityPolicy.RELIABLE
        self.pub_tgt = self.node.create_publisher(
            PointCloud2, "target_cloud", QoSProfile(depth=1, reliability=rel,
                                                    durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.pub_src = self.node.create_publisher(PointCloud2, "source_cloud", QoSProfile(depth=5, reliability=rel))
        self.pub_gt = self.node.create_publisher(TransformStamped, "~/ground_truth", 10)
        self.lock = threading.Lock()
        self.transforms, self.confidences, self.failures, self.formed = {}, [], [], None
        q = QoSProfile(depth=20, reliability=rel)
        self.subs = [
            self.node.create_subscription(TransformStamped, f"/{node_name}/transform", self._on_tf, q),
            self.node.create_subscription(Float32, f"/{node_name}/confidence", self._on_conf, q),
            self.node.create_subscription(Bool, f"/{node_name}/failure", self._on_fail, q),
        ]
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()

    def _on_tf(self, m):
        with self.lock:
            self.transforms[(m.header.stamp.sec, m.header.stamp.nanosec)] = m

    def _on_conf(self, m):
        with self.lock:
            self.confidences.append(m.data)

    def _on_fail(self, m):
        with self.lock:
            self.failures.append(m.data)

    def _on_diag(self, m):
        for st in m.status:
            for kv in st.values:
                if kv.key == "pairs_formed":
                    with self.lock:
                        self.formed = int(kv.value)

    def connected(self, scoring: bool) -> bool:
        ok = self.pub_src.get_subscription_count() > 0 and self.pub_tgt.get_subscription_count() > 0
        return ok and (not scoring or all(s.get_publisher_count() > 0 for s in self.subs))

    def close(self):
        self.executor.shutdown(timeout_sec=2.0)
        self._spin.join(timeout=2.0)    # a thread still in rcl at exit aborts the interpreter
        self.node.destroy_node()


def _tf_msg(T, stamp, parent, child):
    from geometry_msgs.msg import TransformStamped

    m = TransformStamped()
    m.header.stamp, m.header.frame_id, m.child_frame_id = stamp, parent, child
    m.transform.translation.x, m.transform.translation.y, m.transform.translation.z = (float(v) for v in T[:3, 3])
    q = G.matrix_to_quaternion(T[:3, :3])
    m.transform.rotation.x, m.transform.rotation.y, m.transform.rotation.z, m.transform.rotation.w = (
        float(v) for v in q)
    return m


def _matrix(m) -> np.ndarray:
    r, t = m.transform.rotation, m.transform.translation
    return G.make_T(G.quaternion_to_matrix(np.array([r.x, r.y, r.z, r.w])), np.array([t.x, t.y, t.z]))


def _wait(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def run(args) -> int:
    from builtin_interfaces.msg import Time

    from deep_pe_ros.ros.pointcloud2 import to_pointcloud2

    src, tgt, T, origin = base_pair(args.data, args.synthetic)
    pairs = make_pairs(src, tgt, T, args.pairs, args.seed)
    if args.with_failure and pairs:
        pairs[-1] = zero_overlap_pair(tgt)
    demo = Demo(args.node)
    log = demo.node.get_logger()
    scoring = not args.no_wait
    print(f"demo_publisher: {args.pairs} pairs from {origin}; waiting for /{args.node} ...", flush=True)
    if not _wait(lambda: demo.connected(scoring), args.connect_timeout):
        print(f"demo_publisher: /{args.node} did not connect within {args.connect_timeout:g} s", file=sys.stderr)
        demo.close()
        return 1
    time.sleep(1.0)   # let the node's best-effort readers match our writers too (discovery is asymmetric)
    t0 = time.time_ns()
    rows: List[tuple] = []
    for i, (s, t, gt) in enumerate(pairs):
        ns = t0 + i * 1_000_000_000
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        tgt_msg = to_pointcloud2(t, args.target_frame, stamp)
        src_msg = to_pointcloud2(s, args.source_frame, stamp)
        n_before = len(demo.failures)

        def send():
            demo.pub_tgt.publish(tgt_msg)
            time.sleep(0.01)
            demo.pub_src.publish(src_msg)
            if gt is not None:
                demo.pub_gt.publish(_tf_msg(gt, stamp, args.target_frame, args.source_frame))

        sent = time.monotonic()
        send()
        if not scoring:
            time.sleep(args.period)
            continue
        formed0 = demo.formed
        answered = _wait(lambda: len(demo.failures) > n_before, 3.0)
        if not answered and formed0 is not None and demo.formed == formed0:
            send()    # the node never saw the pair (best-effort loss): resend it once
        answered = answered or _wait(lambda: len(demo.failures) > n_before, args.timeout)
        if not answered:
            print(f"pair {i + 1:2d}/{len(pairs)}  no answer within {args.timeout:g} s", flush=True)
            rows.append((None, None, None, None))
            continue
        latency = time.monotonic() - sent
        _wait(lambda: (stamp.sec, stamp.nanosec) in demo.transforms, 0.5)
        with demo.lock:
            failed = demo.failures[n_before]
            conf = demo.confidences[n_before] if len(demo.confidences) > n_before else float("nan")
            tf = demo.transforms.get((stamp.sec, stamp.nanosec))
        if gt is None:
            rre = rte = None
            err = "no overlap: expected failure " + ("(flagged)" if failed else "(NOT flagged)")
        elif tf is not None:
            E = _matrix(tf)
            rre, rte = float(G.rre_deg(E[:3, :3], gt[:3, :3])), float(G.rte_m(E[:3, 3], gt[:3, 3]))
            err = f"RRE {rre:6.2f} deg  RTE {rte:6.3f} m"
        else:
            rre = rte = None
            err = "no transform (flagged failure)"
        rows.append((conf, failed, rre, rte))
        print(f"pair {i + 1:2d}/{len(pairs)}  points {len(s):6d}  confidence {conf:.3f}  failure {str(failed):5s}  "
              f"{err}  ({latency:.1f} s)", flush=True)
    demo.close()
    if not scoring:
        log.info(f"sent {len(pairs)} pairs")
        return 0
    answered = [r for r in rows if r[1] is not None]
    good = [r for r in answered if r[2] is not None and r[2] < 15.0 and r[3] < 0.3]
    flagged = [r for r in answered if r[1]]
    print(f"demo_publisher: {len(answered)}/{len(rows)} answered, {len(good)} within RRE < 15 deg and "
          f"RTE < 0.3 m, {len(flagged)} flagged as failures", flush=True)
    return 0 if len(answered) == len(rows) else 1


def main(args: Optional[List[str]] = None) -> int:
    """Console script ``demo_publisher`` (ROS arguments after --ros-args are passed to rclpy)."""
    argv = list(sys.argv if args is None else args)
    user = argv[1:]
    if "--ros-args" in user:
        user = user[:user.index("--ros-args")]
    opts = _parser().parse_args(user)    # --help prints usage and exits 0 here, before rclpy starts
    import rclpy

    rclpy.init(args=argv)
    try:
        return run(opts)
    except KeyboardInterrupt:
        return 130
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
