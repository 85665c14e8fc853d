"""register_node stops cleanly on SIGINT and SIGTERM at any moment: exit status 0, no traceback, promptly.

Each run starts the real node (``python -m deep_pe_ros.ros.node``, cc evaluator) in a ROS domain of its
own and sends it one signal at a moment drawn from a seeded generator (the same moments every run):

- start-up runs: an offset after the node's signal handlers are armed (its SIGTERM shows as caught in
  /proc/<pid>/status), spread over 6.5 s: the imports, rclpy.init, torch, Open3D, the pipeline warm-up
  (on a fast or idle machine the last may land after ``ready``, on an idle node);
- running runs: the node registers pairs back to back (a feeder publishes the real pair, 8000 points a
  cloud, every 0.3 s), a parameter loop sets ``lambda`` over the node's set_parameters service every
  0.1 s and the 1 Hz diagnostics timer ticks; an offset after the first answered pair, spread over 3 s,
  so the signal lands during registrations, diagnostics ticks and parameter updates.

Some SIGINT runs start the node with SIGINT *ignored*, as ``make demo``'s ``node &`` in a non-interactive
shell does (the ``kill -INT`` must still stop it); the others with the default disposition (a terminal).
What a run asserts does not depend on where the signal happened to land: exit status 0 within EXIT_S of
the signal, no traceback / RCLError / Exception in stdout or stderr, and stderr holds log lines only.
Runs go in parallel, a few at a time, to keep the module well under 90 s. A last, in-process test checks
the node's publishing guard itself: after close(), and after its context was shut down under it.
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np
import pytest
import ros_helpers as rh

SEED = 20240611
EXIT_S = 10.0          # the node must be gone this long after the signal
LAMBDA = 0.065         # as in test_node.py: the cc proxy's scale
LOG_LINE = re.compile(r"^\[(DEBUG|INFO|WARN)\] \[\d+\.\d+\] \[register_node\]: ")
FORBIDDEN = re.compile(r"Traceback|RCLError|Exception|Segmentation fault|core dumped|Fatal Python error")


@dataclass(frozen=True)
class Run:
    name: str
    signum: int
    offset: float               # seconds after the reference moment of its phase
    sigint_ignored: bool = False  # start the node with SIGINT ignored (a background job of a script)


def _plan(phase: str, strata, rng: random.Random) -> List[Run]:
    """One run per stratum [lo, hi) of offsets; SIGINT and SIGTERM alternate."""
    runs = []
    for i, (lo, hi) in enumerate(strata):
        sig = (signal.SIGINT, signal.SIGTERM)[i % 2] if phase == "startup" else (signal.SIGTERM, signal.SIGINT)[i % 2]
        runs.append(Run(f"{phase}{i}-{sig.name}", sig, round(rng.uniform(lo, hi), 3),
                        sigint_ignored=sig == signal.SIGINT and i % 4 >= 2))
    return runs


# Start-up on the 2-core development machine (several at once): module imports ~0.5-1 s, torch ~2-4 s,
# Open3D ~1-2 s, warm-up ~0.3 s.
STARTUP_STRATA = ((0.0, 0.3), (0.3, 1.5), (1.5, 3.0), (3.0, 4.5), (4.5, 6.5))
RUNNING_STRATA = ((0.0, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 2.5), (2.5, 3.0))


def _plans(seed: int):
    rng = random.Random(seed)
    return _plan("startup", STARTUP_STRATA, rng), _plan("running", RUNNING_STRATA, rng)


STARTUP_RUNS, RUNNING_RUNS = _plans(SEED)


def _domains(n: int) -> List[int]:
    """Distinct ROS domains for this module's nodes: outside [1, 200] that ros_helpers.domain_id draws from."""
    return random.Random(os.getpid() ^ time.time_ns()).sample(range(201, 233), n)


def _catches(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler installed for ``signum`` (SigCgt in /proc/<pid>/status)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("SigCgt:"):
            return bool((int(line.split()[1], 16) >> (signum - 1)) & 1)
    return False


@dataclass
class Outcome:
    run: Run
    rc: Optional[int]
    exit_s: float
    stdout: str
    stderr: str
    note: str = ""

    def problems(self) -> List[str]:
        out = []
        if self.rc != 0:
            out.append(f"exit status {self.rc} (None: still running {EXIT_S:.0f} s after the signal)")
        for name, text in (("stdout", self.stdout), ("stderr", self.stderr)):
            bad = [ln for ln in text.splitlines() if FORBIDDEN.search(ln)]
            if bad:
                out.append(f"{name} has {bad[:3]}")
        stray = [ln for ln in self.stderr.splitlines() if ln.strip() and not LOG_LINE.match(ln)]
        if stray:
            out.append(f"stderr has non-log lines {stray[:3]}")
        if self.note:
            out.append(self.note)
        return out

    def report(self) -> str:
        stderr = "\n".join(ln for ln in self.stderr.splitlines() if "parameters set:" not in ln)
        return (f"--- {self.run} rc={self.rc} exit {self.exit_s:.2f} s after the signal: {self.problems()}\n"
                f"stdout:\n{self.stdout[-3000:]}\nstderr (less 'parameters set' lines):\n{stderr[-6000:]}")


class _Node:
    """The node in its own process and domain, stdout and stderr kept apart."""

    def __init__(self, domain: int, sigint_ignored: bool):
        env = rh.child_env()
        env["ROS_DOMAIN_ID"] = str(domain)
        env["OMP_NUM_THREADS"] = "1"     # several nodes share two cores here
        self.out = tempfile.TemporaryFile("w+")
        self.err = tempfile.TemporaryFile("w+")
        disposition = signal.SIG_IGN if sigint_ignored else signal.SIG_DFL
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "deep_pe_ros.ros.node", "--ros-args", "-p", "evaluator:=cc",
             "-p", f"lambda:={LAMBDA}"],
            cwd=rh.REPO, env=env, stdout=self.out, stderr=self.err, text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, disposition))

    def stderr(self) -> str:
        self.err.seek(0)
        return self.err.read()

    def stdout(self) -> str:
        self.out.seek(0)
        return self.out.read()

    def signal_and_wait(self, run: Run, note: str = "") -> Outcome:
        if self.proc.poll() is not None:
            return Outcome(run, self.proc.returncode, 0.0, self.stdout(), self.stderr(),
                           note or "exited before the signal")
        sent = time.monotonic()
        self.proc.send_signal(run.signum)
        try:
            rc = self.proc.wait(timeout=EXIT_S)
        except subprocess.TimeoutExpired:
            rc = None
        took = time.monotonic() - sent
        self.kill()
        return Outcome(run, rc, took, self.stdout(), self.stderr(), note)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _startup_run(run: Run, domain: int) -> Outcome:
    node = _Node(domain, run.sigint_ignored)
    try:
        if not rh.wait_until(lambda: _catches(node.proc.pid, signal.SIGTERM) or node.proc.poll() is not None,
                             30.0, period=0.002):
            return Outcome(run, None, 0.0, node.stdout(), node.stderr(), "signal handlers never armed")
        time.sleep(run.offset)
        return node.signal_and_wait(run)
    finally:
        node.kill()


def _pair_messages():
    pair = rh.load_real_pair()
    if pair is None:
        from deep_pe_ros.ros.demo_publisher import synthetic_pair

        pair = synthetic_pair(0)
    rng = np.random.default_rng(0)      # ~0.3-1 s a registration on this machine, back to back
    src, tgt = (p[rng.choice(len(p), min(len(p), 8000), replace=False)] for p in pair[:2])
    return rh.cloud_msg(src, "camera", rh.stamp(1)), rh.cloud_msg(tgt, "map", rh.stamp(1))


def _running_run(run: Run, domain: int) -> Outcome:
    import rclpy
    from rclpy.parameter import Parameter

    node = _Node(domain, run.sigint_ignored)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    client = None
    stop = threading.Event()
    threads: List[threading.Thread] = []
    try:
        client = rh.Client(f"signals_client_{domain}", context=ctx)
        if not rh.wait_until(lambda: "ready:" in node.stderr() or node.proc.poll() is not None, 90.0, 0.1):
            return Outcome(run, None, 0.0, node.stdout(), node.stderr(), "node never ready")
        client.wait_connected()
        src_msg, tgt_msg = _pair_messages()

        def feed():
            sec = 10
            while not stop.is_set():
                src_msg.header.stamp = tgt_msg.header.stamp = rh.stamp(sec)
                client.publish_pair(src_msg, tgt_msg)
                sec += 1
                stop.wait(0.3)

        params = client.parameters()
        sets = [0]

        def set_parameters():
            k = 0
            while not stop.is_set():
                fut = params.set_parameters([Parameter("lambda", value=LAMBDA + 0.001 * (k % 2))])
                if rh.wait_until(lambda: fut.done() or stop.is_set(), 5.0, 0.01) and fut.done():
                    sets[0] += 1
                k += 1
                stop.wait(0.1)

        threads = [threading.Thread(target=feed, daemon=True), threading.Thread(target=set_parameters, daemon=True)]
        for t in threads:
            t.start()
        if not rh.wait_until(lambda: client.n_results() >= 1 or node.proc.poll() is not None, 60.0):
            return Outcome(run, None, 0.0, node.stdout(), node.stderr(), "no pair answered in 60 s")
        time.sleep(run.offset)
        note = "" if sets[0] >= 1 else "no parameter update was answered before the signal"
        return node.signal_and_wait(run, note)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=5.0)
        node.kill()
        if client is not None:
            client.close()
        rclpy.shutdown(context=ctx)


def _check(outcomes: List[Outcome]) -> None:
    bad = [o for o in outcomes if o.problems()]
    summary = ", ".join(f"{o.run.name}@{o.run.offset:.2f}s rc={o.rc} {o.exit_s:.1f}s" for o in outcomes)
    print(summary)
    for o in outcomes:     # where each signal landed, from the node's last log lines (-rA shows them)
        lines = [ln for ln in o.stderr.splitlines() if "parameters set:" not in ln]
        print(f"  {o.run.name}: " + " | ".join(ln.split("]: ", 1)[-1][:90] for ln in lines[-3:]))
    assert not bad, f"{len(bad)}/{len(outcomes)} runs did not stop cleanly ({summary})\n" + "\n".join(
        o.report() for o in bad)


def test_publishing_after_close_or_external_shutdown_is_dropped():
    """In-process: no publish raises once the node is closed, or once its context was shut down under it
    (what rclpy's own signal handler does from another thread); close() destroys the diagnostics timer.
    """
    import rclpy

    from deep_pe_ros.ros.node import Entry, Pair, RegisterNode

    rh.setup_ros_env()
    ctx = rclpy.Context()
    rclpy.init(args=["register_node", "--ros-args", "-p", "evaluator:=cc"], context=ctx, domain_id=_domains(1)[0])
    node = RegisterNode(context=ctx)
    e = Entry(stamp_ns=1, frame="f", header=None)
    try:
        node._publish_diagnostics()                    # open: published
        assert node._publish(node._pub_conf, _float32(0.5))
        rclpy.shutdown(context=ctx)                    # the context goes away under the open node
        assert not node._publish(node._pub_conf, _float32(0.5))
        node._publish_diagnostics()
        node._publish_failure(Pair(e, e), "gone")
        node._publish_hypothesis(0.0)
        assert node.close(join_s=5.0) and node._diag_timer is None
        node._publish_diagnostics()                    # closed: nothing, no error
        assert not node._publish(node._pub_conf, _float32(0.5))
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _float32(v: float):
    from std_msgs.msg import Float32

    return Float32(data=v)


def test_plan_is_seeded_and_spread():
    """The moments are the same on every run and cover the phases they are meant to."""
    assert _plans(SEED) == (STARTUP_RUNS, RUNNING_RUNS)
    offsets = [r.offset for r in RUNNING_RUNS]
    assert offsets == sorted(offsets) and offsets[0] < 0.5 and offsets[-1] > 2.5
    runs = STARTUP_RUNS + RUNNING_RUNS
    assert {r.signum for r in runs} == {signal.SIGINT, signal.SIGTERM}
    assert any(r.sigint_ignored for r in runs) and any(r.signum == signal.SIGINT and not r.sigint_ignored
                                                       for r in runs)


@pytest.mark.ros
@pytest.mark.slow
def test_signal_during_startup_exits_cleanly():
    """A signal while the node imports rclpy, torch and Open3D, or warms its pipeline up."""
    if not Path(f"/proc/{os.getpid()}/status").exists():
        pytest.skip("needs /proc/<pid>/status to see when the node's handlers are armed")
    domains = _domains(len(STARTUP_RUNS))
    with ThreadPoolExecutor(max_workers=len(STARTUP_RUNS)) as pool:
        outcomes = list(pool.map(_startup_run, STARTUP_RUNS, domains))
    _check(outcomes)


@pytest.mark.ros
@pytest.mark.slow
def test_signal_while_registering_exits_cleanly():
    """A signal while pairs are registered, diagnostics tick and parameters are being set."""
    rh.setup_ros_env()
    domains = _domains(len(RUNNING_RUNS))
    with ThreadPoolExecutor(max_workers=3) as pool:
        outcomes = list(pool.map(_running_run, RUNNING_RUNS, domains))
    _check(outcomes)


def test_a_start_up_signal_during_an_import_is_raised_after_it(tmp_path, monkeypatch):
    """Raised inside an import, StopRequested could cross the C++ frame of an extension module that runs
    the interrupted Python code (pybind11 then calls std::terminate: exit -6). So the handler only notes
    it there, and the next start-up checkpoint raises it; outside an import it raises at once.
    """
    from deep_pe_ros.ros import node

    (tmp_path / "frame_probe_module.py").write_text("import sys\n\nFRAME = sys._getframe()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import frame_probe_module  # its module frame runs under importlib's frames

    stopper = node.Stopper()
    stopper.phase = "startup"
    stopper._handle(signal.SIGTERM, frame_probe_module.FRAME)       # noted, not raised
    assert stopper.requested and stopper.name == "SIGTERM"
    with pytest.raises(node.StopRequested, match="SIGTERM"):
        stopper.checkpoint()

    outside = node.Stopper()
    outside.phase = "startup"
    outside.checkpoint()                                             # nothing to raise yet
    with pytest.raises(node.StopRequested, match="SIGINT"):
        outside._handle(signal.SIGINT, sys._getframe())

    running = node.Stopper()
    running.phase = "running"
    running._handle(signal.SIGTERM, sys._getframe())                 # the spin loop sees it
    running.checkpoint()
    assert running.requested


def test_start_up_phases_call_their_checkpoint():
    from deep_pe_ros.startup import Phases

    calls = []
    phases = Phases(first=None, on_mark=lambda: calls.append(len(phases.rows)))
    phases.mark("a")
    phases.add("b", 0.5)
    assert calls == [1, 2] and [n for n, _ in phases.rows] == ["a", "b"]
