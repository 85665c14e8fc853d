"""Ctrl-C a ``deep-pe`` process at a known point: once its CSV has a first data row."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path
from typing import List, Tuple


def interrupt_after_first_row(cmd: List[str], env: dict, csv_path: Path, wait_s: float = 300) -> Tuple[int, str, str]:
    """Run ``cmd``, send SIGINT once ``csv_path`` holds a header and one row; (status, stdout, stderr).

    SIGINT goes back to its default in the child: a test run started in the background by a
    non-interactive shell inherits SIGINT *ignored*, and Python then never raises KeyboardInterrupt (a
    Ctrl-C at a terminal always arrives with the default disposition). The command should hold after
    its first row (the replay's hold hook), so the signal lands mid-run however fast the pairs are.
    """
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        end = time.monotonic() + wait_s
        while time.monotonic() < end and proc.poll() is None:
            if csv_path.exists() and len(csv_path.read_text().splitlines()) >= 2:
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, stdout, stderr
