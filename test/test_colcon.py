"""Build the package with colcon into a temporary workspace and start what ``ros2 run`` would start.

setuptools versions are known to break ament_python entry-point scripts, so the installed
``lib/deep_pe_ros/*`` executables are really executed, not just looked for.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.colcon, pytest.mark.slow]


@pytest.fixture(scope="module")
def install(tmp_path_factory):
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        colcon = shutil.which("colcon")
    assert colcon, "colcon is not installed (make setup installs colcon-common-extensions)"
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / "deep_pe_ros"
    src.parent.mkdir()
    ignore = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "__pycache__", "*.egg-info",
                                    "datasets", "benchmarks", "runs", "out")
    shutil.copytree(REPO, src, ignore=ignore)
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = subprocess.run([str(colcon), "build", "--packages-select", "deep_pe_ros"], cwd=ws, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws / "install" / "deep_pe_ros"


def _env(prefix: Path):
    site = next(prefix.glob("lib/python3*/site-packages"))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                                       if p and Path(p).resolve() != REPO])
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix), env.get("AMENT_PREFIX_PATH", "")]).rstrip(os.pathsep)
    return env


def test_installed_layout(install):
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "deep_pe_ros").exists()
    assert (install / "share" / "deep_pe_ros" / "package.xml").exists()
    for name in ("indoor.yaml", "outdoor.yaml", "object.yaml", "register.launch.py", "deep_pe.rviz"):
        assert (install / "share" / "deep_pe_ros" / "launch_configs" / name).exists(), name
    # The shipped Deep-PE weights travel with the package: nothing is downloaded at run time.
    site = next(install.glob("lib/python3*/site-packages"))
    assert (site / "deep_pe_ros" / "weights" / "deep_pe_indoor.pt").stat().st_size > 100_000
    assert (install / "share" / "deep_pe_ros" / "weights" / "deep_pe_indoor.pt").exists()
    for preset in ("indoor", "outdoor"):         # every preset's weights and the trust head fitted for them
        for suffix in (".pt", ".trust.json"):
            assert (site / "deep_pe_ros" / "weights" / f"deep_pe_{preset}{suffix}").exists(), preset + suffix


@pytest.mark.parametrize("exe", ["register_node", "deep-pe", "demo_publisher"])
def test_installed_executables_start(install, exe, tmp_path):
    path = install / "lib" / "deep_pe_ros" / exe
    assert path.exists(), f"{path} missing: ros2 run would not find it"
    proc = subprocess.run([str(path), "--help"], cwd=tmp_path, env=_env(install), capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "usage" in (proc.stdout + proc.stderr).lower()
    # It ran the installed copy, not the source tree.
    probe = subprocess.run([sys.executable, "-c", "import deep_pe_ros, sys; print(deep_pe_ros.__file__)"],
                           cwd=tmp_path, env=_env(install), capture_output=True, text=True, timeout=60)
    assert str(install) in probe.stdout, probe.stdout + probe.stderr


def test_installed_cli_uses_shipped_weights(install, tmp_path, real_pair):
    """The installed deep-pe registers with the default evaluator (Deep-PE) from the installed weights."""
    import json

    import numpy as np

    np.save(tmp_path / "src.npy", real_pair["src"])
    np.save(tmp_path / "tgt.npy", real_pair["tgt"])
    np.savetxt(tmp_path / "T.txt", real_pair["T"])
    exe = install / "lib" / "deep_pe_ros" / "deep-pe"
    proc = subprocess.run([str(exe), "register", "src.npy", "tgt.npy", "--gt", "T.txt", "--json"], cwd=tmp_path,
                          env=_env(install), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["evaluator"] == "deep_pe" and 0.0 <= out["confidence"] <= 1.0
    assert out["success"] is True and out["failed"] is False
