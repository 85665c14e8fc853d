"""Where start-up time goes: the process's age and named phases.

A one-shot ``deep-pe register`` or a freshly started node spends most of its first seconds importing
torch and Open3D and building the evaluator, not registering. ``Phases`` times each step so the CLI
(``--profile-startup``), the node's start-up log line and ``benchmarks/startup.py`` can say so in
figures. Plain standard library: importing it costs nothing.
"""

from __future__ import annotations

import time
from typing import Callable, List, Optional, Tuple


def process_age_s() -> Optional[float]:
    """Seconds since the kernel created this process (Linux ``/proc``, ~10 ms resolution); else None.

    Covers what no timer inside Python can: interpreter start-up and the imports before ``main``.
    """
    try:
        import os

        with open("/proc/self/stat") as f:
            stat = f.read()
        start_ticks = int(stat.rsplit(")", 1)[1].split()[19])     # field 22, after "pid (comm)"
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class Phases:
    """Consecutive named phases of a start-up, in seconds; the first row is the process's age."""

    def __init__(self, first: Optional[str] = "python + CLI import", on_mark: Optional[Callable[[], None]] = None):
        """``first``: name of the row for the process's age so far (None: no such row, e.g. in a test).
        ``on_mark``: called after every mark and add (the node's checkpoint for a stop signal that arrived
        while the phase ran).
        """
        age = process_age_s() if first is not None else None
        self.rows: List[Tuple[str, float]] = [(first, age)] if age is not None else []
        self._t = time.perf_counter()
        self._on_mark = on_mark

    def mark(self, name: str) -> float:
        """Close a phase that ran since the previous mark; returns its seconds."""
        now = time.perf_counter()
        dt, self._t = now - self._t, now
        self.rows.append((name, dt))
        if self._on_mark is not None:
            self._on_mark()
        return dt

    def add(self, name: str, seconds: float) -> None:
        """A phase timed elsewhere (e.g. a registration's own timings)."""
        self.rows.append((name, float(seconds)))
        self._t = time.perf_counter()
        if self._on_mark is not None:
            self._on_mark()

    def total(self) -> float:
        return sum(s for _, s in self.rows)

    def summary(self) -> str:
        """One line: ``total s (phase s, phase s, ...)``."""
        return f"{self.total():.2f} s (" + ", ".join(f"{n} {s:.2f}" for n, s in self.rows) + ")"

    def table(self, title: str = "start-up") -> str:
        """A small aligned table, longest phases visible at a glance."""
        w = max([len(n) for n, _ in self.rows] + [5])
        total = self.total() or 1.0
        lines = [f"{title}: {self.total():.3f} s"]
        lines += [f"  {n:<{w}}  {s:7.3f} s  {100 * s / total:5.1f} %" for n, s in self.rows]
        return "\n".join(lines)
