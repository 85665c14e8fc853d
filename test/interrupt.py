"""Ctrl-C a ``deep-pe`` process at a known point: once its CSV has a first data row."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path
from typing import List, Sequence, Tuple, Union


def _has_row(path: Path) -> bool:
    return path.exists() and len(path.read_text().splitlines()) >= 2


def interrupt_after_first_row(cmd: List[str], env: dict, csv_path: Union[Path, Sequence[Path]],
                              wait_s: float = 300) -> Tuple[int, str, str]:
    """Run ``cmd``, send SIGINT once ``csv_path`` (or any of several) holds a header and one row;
    (status, stdout, stderr).

    SIGINT goes back to its default in the child: a test run started in the background by a
    non-interactive shell inherits SIGINT *ignored*, and Python then never raises KeyboardInterrupt (a
    Ctrl-C at a terminal always arrives with the default disposition). The command should hold after
    its first row (the replay's hold hook), so the signal lands mid-run however fast the pairs are.
    """
    paths = [Path(csv_path)] if isinstance(csv_path, (str, Path)) else [Path(p) for p in csv_path]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        end = time.monotonic() + wait_s
        while time.monotonic() < end and proc.poll() is None:
            if any(_has_row(p) for p in paths):
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        assert any(_has_row(p) for p in paths), f"no row in {wait_s:.0f} s in any of {[str(p) for p in paths]}"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, stdout, stderr
