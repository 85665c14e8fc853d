"""The colcon-installed register_node starts and answers the real pair once, running from the install space.

test_colcon checks that the installed executables start (``--help``); this runs the installed node for
real — what ``ros2 run deep_pe_ros register_node`` starts — with PYTHONPATH on the install's
site-packages and not on the source tree, and registers the shared 3DMatch pair through it.
"""

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import ros_helpers as rh
from test_colcon import _env, install  # noqa: F401  (install: the colcon workspace fixture)

from deep_pe_ros.geometry import invert, random_rotation, rre_deg, rte_m, transform_points

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.colcon]

LAMBDA = 0.065   # cc's inlier-fraction proxy: a good real pair scores 0.08-0.10 (see test_node)


def _installed_env(prefix: Path):
    env = rh.setup_ros_env(_env(prefix))
    env.update(PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")
    return env


def test_installed_node_registers_real_pair(real_pair, install, ros_context, tmp_path):  # noqa: F811
    exe = install / "lib" / "deep_pe_ros" / "register_node"
    assert exe.exists(), f"{exe} missing: ros2 run would not find it"
    env = _installed_env(install)
    # The same environment imports the installed copy, not the source tree (cwd is not the repo either).
    probe = subprocess.run([sys.executable, "-c", "import deep_pe_ros; print(deep_pe_ros.__file__)"], cwd=tmp_path,
                           env=env, capture_output=True, text=True, timeout=60)
    assert str(install) in probe.stdout, probe.stdout + probe.stderr

    log_path = tmp_path / "register_node.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([str(exe), "--ros-args", "-p", "evaluator:=cc", "-p", f"lambda:={LAMBDA}"],
                                cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)

    def text():
        return log_path.read_text(errors="replace")
    client = None
    try:
        assert rh.wait_until(lambda: "ready:" in text() or proc.poll() is not None, 90.0), text()
        assert proc.poll() is None, f"installed node exited with {proc.returncode}:\n{text()}"
        assert "evaluator=cc" in text()

        src, tgt, T = (real_pair[k].astype(np.float64) for k in ("src", "tgt", "T"))
        client = rh.Client("installed_client", context=ros_context)
        client.wait_connected()
        client.warm_up(rh.cloud_msg(tgt[:500], "map", rh.stamp(1)))

        rng = np.random.default_rng(7)
        A = np.eye(4)
        A[:3, :3] = random_rotation(rng, max_deg=60.0)
        A[:3, 3] = rng.uniform(-1.0, 1.0, 3)
        T_gt = T @ invert(A)
        st = rh.stamp(100, 250)
        client.publish_pair(rh.cloud_msg(transform_points(A, src), "camera", st), rh.cloud_msg(tgt, "map", st))
        client.wait_results(1, timeout=120)
        assert client.failures == [False], text()
        assert LAMBDA <= client.confidences[0] <= 1.0
        msg = client.transforms[-1]
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (st.sec, st.nanosec)
        assert (msg.header.frame_id, msg.child_frame_id) == ("map", "camera")
        E = rh.transform_to_matrix(msg)
        assert rre_deg(E[:3, :3], T_gt[:3, :3]) < 15.0 and rte_m(E[:3, 3], T_gt[:3, 3]) < 0.3, E
        assert proc.poll() is None, text()
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, f"installed node exit status {proc.returncode} on SIGINT:\n{text()}"
