import numpy as np
import pytest

from deep_pe_ros import metrics
from deep_pe_ros.geometry import make_T, rotation_about


def test_pose_errors_hand_computed():
    gt = make_T(np.eye(3), np.array([1.0, 2.0, 3.0]))
    est = make_T(rotation_about([0, 0, 1], np.pi / 2), np.array([1.0, 2.0, 3.5]))
    rre, rte = metrics.pose_errors(est, gt)
    assert rre == pytest.approx(90.0)
    assert rte == pytest.approx(0.5)
    rre, rte = metrics.pose_errors(np.stack([gt, est]), gt)      # batched
    np.testing.assert_allclose(rre, [0.0, 90.0], atol=1e-6)


def test_success_thresholds_are_strict():
    gt = np.eye(4)
    just = make_T(rotation_about([1, 0, 0], np.deg2rad(14.9)), np.array([0.29, 0, 0]))
    edge = make_T(np.eye(3), np.array([0.30, 0, 0]))
    assert metrics.is_success(just, gt, "indoor")
    assert not metrics.is_success(edge, gt, "indoor")
    assert not metrics.is_success(just, gt, "outdoor")               # 5°, 0.6 m
    assert metrics.is_success(make_T(np.eye(3), np.array([0.59, 0, 0])), gt, "outdoor")
    with pytest.raises(ValueError):
        metrics.thresholds_for("underwater")


def test_inlier_ratio_and_fsrr():
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    Q = P.copy()
    Q[3] += 0.5
    assert metrics.inlier_ratio(P, Q, np.eye(4), 0.1) == pytest.approx(0.75)
    assert metrics.inlier_ratio(P[:0], Q[:0], np.eye(4), 0.1) == 0.0
    conf = np.array([0.1, 0.9, 0.4, 0.7])
    fail_scene = np.array([True, True, False, False])
    assert metrics.fsrr(conf, fail_scene, 0.5) == pytest.approx(0.5)
    assert metrics.false_alarm_rate(conf, ~fail_scene, 0.5) == pytest.approx(0.5)
    assert np.isnan(metrics.fsrr(conf, np.zeros(4, bool), 0.5))
