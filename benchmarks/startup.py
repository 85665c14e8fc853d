"""Every start-up figure of the README's "Start-up" section, from one run.

    .venv/bin/python benchmarks/startup.py [--pair ../shared/data/real/3dmatch_demo.npz] [--repeats 3]
                                           [--pairs 4] [--node-runs 2] [--no-node] [--json-out FILE]

1. ``deep-pe --help`` and a bad-argument error (``deep-pe register A B --lambda x``): wall time, exit
   status, lines on stderr; median of ``--repeats`` runs.
2. One-shot ``deep-pe register PAIR:src PAIR:tgt --json --profile-startup`` on the real pair: wall time
   against the registration's own ``timings_ms.total``, and the per-phase table of the median run. For
   reference, the same registration warm (in this process, after a warm-up).
3. ``--pairs`` pairs in one process (``deep-pe register --list``) against one call per pair.
4. The node (``python -m deep_pe_ros.ros.node``, ``launch_configs/indoor.yaml``), ``--node-runs`` times:
   process start -> ``ready`` (the ROS timestamp of that log line), -> the first answered pair of a
   stream that was already running when the node started, that pair's latency against the node's
   normal latency (the next pairs, sent one at a time), and the node's own start-up breakdown.

Times are wall clock on whatever machine runs it (the README quotes the 2-core CPU it was written on);
the load average before and after is printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DEFAULT_PAIR = REPO.parent / "shared" / "data" / "real" / "3dmatch_demo.npz"


def deep_pe() -> List[str]:
    exe = Path(sys.executable).with_name("deep-pe")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "deep_pe_ros.cli"]


def timed(cmd: List[str]):
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    return time.perf_counter() - t0, proc


def lines(text: str) -> List[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


# --------------------------------------------------------------------------------------------- CLI
def cli_figures(a) -> dict:
    exe = deep_pe()
    out: dict = {}
    for name, argv in (("help", ["--help"]), ("bad_argument", ["register", "a.npy", "b.npy", "--lambda", "x"])):
        runs = [timed(exe + argv) for _ in range(a.repeats)]
        walls = [w for w, _ in runs]
        proc = runs[-1][1]
        out[name] = {"argv": argv, "wall_s": walls, "median_s": float(np.median(walls)), "rc": proc.returncode,
                     "stderr_lines": len(lines(proc.stderr)), "stderr": proc.stderr.strip()[:300]}
    pair = str(a.pair)
    one = []
    for _ in range(a.repeats):
        wall, proc = timed(exe + ["register", pair + ":src", pair + ":tgt", "--json", "--profile-startup"])
        if proc.returncode != 0:
            raise SystemExit(f"startup: deep-pe register failed: {proc.stderr.strip()[-500:]}")
        res = json.loads(proc.stdout)
        one.append({"wall_s": wall, "register_s": res["timings_ms"]["total"] / 1e3, "table": proc.stderr.strip(),
                    "timings_ms": res["timings_ms"]})
    med = sorted(one, key=lambda r: r["wall_s"])[len(one) // 2]
    inside = float(re.search(r"exit not included\): ([\d.]+) s", med["table"]).group(1))
    out["one_shot"] = {"runs": [{k: r[k] for k in ("wall_s", "register_s")} for r in one],
                       "median": {k: med[k] for k in ("wall_s", "register_s", "timings_ms")}, "table": med["table"],
                       "exit_s": med["wall_s"] - inside, "warm_register_s": warm_register_s(a.pair)}
    # Several pairs in one process against one call each: both directions in turn, so no pair's target
    # is the previous pair's (nothing reused that one-at-a-time calls would not also have).
    specs = [(pair + ":src", pair + ":tgt"), (pair + ":tgt", pair + ":src")] * ((a.pairs + 1) // 2)
    specs = specs[:a.pairs]
    with tempfile.TemporaryDirectory() as tmp:
        lst = Path(tmp) / "pairs.txt"
        lst.write_text("".join(f"{s} {t}\n" for s, t in specs))
        wall_many, proc = timed(exe + ["register", "--list", str(lst), "--json"])
    if proc.returncode != 0:
        raise SystemExit(f"startup: deep-pe register --list failed: {proc.stderr.strip()[-500:]}")
    many = [json.loads(x) for x in proc.stdout.splitlines()]
    singles = [timed(exe + ["register", s, t, "--json"]) for s, t in specs]
    def key(out: dict) -> dict:
        return {k: v for k, v in out.items() if k not in ("timings_ms", "source", "target")}

    same = all(key(m) == key(json.loads(proc.stdout)) for m, (_, proc) in zip(many, singles))
    out["many"] = {"pairs": len(specs), "one_process_s": wall_many, "one_call_each_s": sum(w for w, _ in singles),
                   "register_s": [m["timings_ms"]["total"] / 1e3 for m in many], "identical": same}
    return out


def warm_register_s(pair: Path) -> float:
    """The real pair registered in this process after a warm-up: median of 3, no reuse of the target."""
    from deep_pe_ros.config import preset
    from deep_pe_ros.pipeline import Pipeline, prepare, select

    z = np.load(pair)
    cfg = preset("indoor")
    pipe = Pipeline(cfg)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        select(prepare(z["src"], z["tgt"], cfg), pipe.evaluator, cfg)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


# -------------------------------------------------------------------------------------------- node
def node_figures(a) -> List[dict]:
    import rclpy

    from deep_pe_ros.ros.demo_publisher import base_pair
    from deep_pe_ros.ros.pointcloud2 import to_pointcloud2
    from deep_pe_ros.ros.soak import SoakClient, SpawnedNode, isolate_env

    isolate_env()
    src, tgt, T, _ = base_pair(a.pair, False)
    rclpy.init(args=["startup_bench"])
    client = SoakClient("register_node", "camera", "map")
    src_msg, tgt_msg = to_pointcloud2(src, "camera"), to_pointcloud2(tgt, "map")
    runs = []
    try:
        for _ in range(a.node_runs):
            runs.append(one_node_run(a, client, src_msg, tgt_msg, T, SpawnedNode))
    finally:
        client.close()
        rclpy.try_shutdown()
    return runs


def _settle(client, quiet: float = 2.0, timeout: float = 60.0) -> None:
    """Until no answer came for ``quiet`` seconds (the stream's queued pairs are done)."""
    end, last, n = time.monotonic() + timeout, time.monotonic(), client.answers()
    while time.monotonic() < end and time.monotonic() - last < quiet:
        time.sleep(0.1)
        if client.answers() != n:
            n, last = client.answers(), time.monotonic()


def one_node_run(a, client, src_msg, tgt_msg, T, SpawnedNode) -> dict:
    client.reset(time.monotonic())
    params_file = str(REPO / "launch_configs" / "indoor.yaml")
    t_wall, t_mono = time.time(), time.monotonic()
    node = SpawnedNode([sys.executable, "-m", "deep_pe_ros.ros.node"], [], params_file, None)
    run: dict = {}
    try:
        period, end = 1.0 / a.rate, t_mono + a.timeout
        while time.monotonic() < end and node.alive() and client.answers() == 0:   # a stream already running
            client.send(src_msg, tgt_msg, T)
            time.sleep(period)
        log = node.log()
        m = re.search(r"\[(\d+\.\d+)\] \[register_node\]: ready:", log)
        run["ready_s"] = float(m.group(1)) - t_wall if m else None
        m = re.search(r"\[register_node\]: start-up (.*)", log)
        run["node_breakdown"] = m.group(1).strip() if m else None
        with client.lock:
            e2e = list(client.rec.e2e)
        if not e2e:
            run["error"] = "no transform answered" + ("" if node.alive() else f" (node died: {log[-500:]})")
            return run
        sent_rel, latency = e2e[0]
        run["first_answer_s"] = client.t0 + sent_rel + latency - t_mono
        run["first_latency_s"] = latency
        _settle(client)
        normal = []
        for _ in range(a.normal_pairs):
            n0 = len(client.rec.e2e)
            client.send(src_msg, tgt_msg, T)
            t_end = time.monotonic() + 60.0
            while time.monotonic() < t_end and len(client.rec.e2e) == n0 and node.alive():
                time.sleep(0.01)
            with client.lock:
                if len(client.rec.e2e) > n0:
                    normal.append(client.rec.e2e[-1][1])
            time.sleep(a.gap)
        run["normal_latency_s"] = normal
        run["normal_p50_s"] = float(np.median(normal)) if normal else None
    finally:
        node.stop()
    return run


# ----------------------------------------------------------------------------------------- report
def report(f: dict) -> str:
    c = f["cli"]
    h, b, o, m = c["help"], c["bad_argument"], c["one_shot"], c["many"]
    ok = lambda cond: "yes" if cond else "NO"   # noqa: E731
    med = o["median"]
    margin = med["wall_s"] - med["register_s"]
    out = [f"machine: {f['machine']}; load average before {f['load_before']}, after {f['load_after']}",
           f"deep-pe --help                  {h['median_s']:.2f} s (median of {len(h['wall_s'])}; max "
           f"{max(h['wall_s']):.2f}), exit {h['rc']}                      [<= 0.5 s: {ok(h['median_s'] <= 0.5)}]",
           f"bad argument ({' '.join(b['argv'][-2:])})       {b['median_s']:.2f} s "
           f"(median; max {max(b['wall_s']):.2f}), "
           f"exit {b['rc']}, {b['stderr_lines']} line on stderr  "
           f"[<= 0.5 s, exit 2, one line: {ok(b['median_s'] <= 0.5 and b['rc'] == 2 and b['stderr_lines'] == 1)}]",
           f"    {b['stderr']}",
           f"one-shot register (real pair)   wall {med['wall_s']:.2f} s = registration {med['register_s']:.2f} s + "
           f"{margin:.2f} s (median of {len(o['runs'])}: " + ", ".join(f"{r['wall_s']:.2f}/{r['register_s']:.2f}"
                                                                 for r in o["runs"]) + ")"
           f"  [<= registration + 2.0 s: {ok(margin <= 2.0)}]",
           f"    the same registration warm, in one process: {o['warm_register_s']:.2f} s; exit after the output "
           f"{o['exit_s']:.2f} s",
           "    " + o["table"].replace("\n", "\n    "),
           f"{m['pairs']} pairs, one process (--list)  {m['one_process_s']:.2f} s  vs  one call each "
           f"{m['one_call_each_s']:.2f} s; registrations " + ", ".join(f"{x:.2f}" for x in m["register_s"])
           + f" s; results identical: {ok(m['identical'])}"]
    for i, r in enumerate(f.get("node", []), 1):
        if "error" in r:
            out.append(f"node run {i}: {r['error']}")
            continue
        p50 = r["normal_p50_s"]
        out += [f"node run {i}: ready {r['ready_s']:.2f} s after start  [<= 5 s: {ok(r['ready_s'] <= 5.0)}]; "
                f"first pair answered {r['first_answer_s']:.2f} s after start, "
                f"its latency {r['first_latency_s']:.2f} s "
                f"vs normal p50 {p50:.2f} s ({', '.join(f'{x:.2f}' for x in r['normal_latency_s'])})  "
                f"[<= 1.2 x normal: {ok(r['first_latency_s'] <= 1.2 * p50)}]",
                f"    node's own breakdown: start-up {r['node_breakdown']}"]
    return "\n".join(out)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/startup.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--pair", type=Path, default=DEFAULT_PAIR, help="npz with src, tgt, T (default the real pair)")
    p.add_argument("--repeats", type=int, default=3, help="runs of each CLI figure (median)")
    p.add_argument("--pairs", type=int, default=4, help="pairs of the many-pairs run")
    p.add_argument("--node-runs", type=int, default=2, help="node starts")
    p.add_argument("--normal-pairs", type=int, default=4, help="pairs after the first, one at a time")
    p.add_argument("--rate", type=float, default=4.0, help="Hz of the stream running when the node starts")
    p.add_argument("--gap", type=float, default=1.0, help="idle seconds between the normal pairs")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the node's first answer")
    p.add_argument("--no-node", action="store_true", help="CLI figures only")
    p.add_argument("--json-out", type=Path, help="also write the figures as JSON")
    a = p.parse_args(argv)
    if not a.pair.exists():
        print(f"startup: {a.pair} not found (give --pair)", file=sys.stderr)
        return 2
    f = {"machine": machine(), "load_before": load()}
    f["cli"] = cli_figures(a)
    if not a.no_node:
        f["node"] = node_figures(a)
    f["load_after"] = load()
    print(report(f))
    if a.json_out:
        a.json_out.write_text(json.dumps(f, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
