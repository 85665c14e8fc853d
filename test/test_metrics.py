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


def test_object_success_scales_with_the_voxel():
    gt = np.eye(4)
    off = lambda d: make_T(np.eye(3), np.array([d, 0, 0]))      # noqa: E731
    assert metrics.thresholds_for("object", 0.002).rte_m == pytest.approx(0.012)
    assert metrics.is_success(off(0.010), gt, "object", voxel=0.002)
    assert not metrics.is_success(off(0.015), gt, "object", voxel=0.002)
    assert metrics.is_success(off(0.015), gt, "object", voxel=0.003)             # 1.8 cm
    assert not metrics.is_success(make_T(rotation_about([0, 0, 1], np.deg2rad(15.1)), np.zeros(3)), gt, "object",
                                  voxel=0.002)


def test_expected_calibration_error_hand_computed():
    conf = np.array([0.05, 0.15, 0.18, 0.95, 1.0, np.nan])
    correct = np.array([False, True, False, True, True, True])
    cal = metrics.expected_calibration_error(conf, correct, bins=10)
    # bin 0: {0.05} acc 0; bin 1: {0.15, 0.18} mean 0.165, acc 0.5; bin 9: {0.95, 1.0} mean 0.975, acc 1
    # ECE = 1/5 · 0.05 + 2/5 · 0.335 + 2/5 · 0.025 = 0.154 (the NaN confidence is left out)
    assert cal.ece == pytest.approx(0.154)
    np.testing.assert_array_equal(cal.count, [1, 1 + 1, 0, 0, 0, 0, 0, 0, 0, 2])
    np.testing.assert_allclose(cal.confidence[[0, 1, 9]], [0.05, 0.165, 0.975])
    np.testing.assert_allclose(cal.accuracy[[0, 1, 9]], [0.0, 0.5, 1.0])
    assert np.isnan(cal.accuracy[2]) and len(cal.edges) == 11
    assert metrics.expected_calibration_error([0.3, 0.7], [True, True], bins=10).count[[3, 7]].tolist() == [1, 1]
    assert metrics.expected_calibration_error([0.8, 0.8], [True, False]).ece == pytest.approx(0.3)
    assert np.isnan(metrics.expected_calibration_error([], []).ece)


def test_ece_if_calibrated_is_zero_for_certain_confidences_and_flags_a_miscalibrated_one():
    # confidences of exactly 0 or 1 are deterministic outcomes: a calibrated draw has ECE 0
    null = metrics.ece_if_calibrated([0.0, 1.0, 1.0], 0.0)
    assert null.median == 0.0 and null.p90 == 0.0 and null.p_value == 1.0
    # 200 answers at confidence 0.9, all wrong: ECE 0.9, far outside what calibration would give
    conf, ok = np.full(200, 0.9), np.zeros(200, bool)
    obs = metrics.expected_calibration_error(conf, ok).ece
    null = metrics.ece_if_calibrated(conf, obs)
    assert obs == pytest.approx(0.9) and null.p90 < 0.1 and null.p_value == 0.0


def test_false_alarms_if_calibrated_hand_computed_and_flags_confidently_wrong_flags():
    # certain outcomes: flagged answers at 0 are never correct, so no false alarm can occur
    fa = metrics.false_alarms_if_calibrated([0.0, 1.0, 1.0], [True, False, False], 0.0)
    assert fa.expected == 0.0 and fa.median == 0.0 and fa.p90 == 0.0 and fa.p_value == 1.0
    # expected share = sum of the flagged confidences over the sum of all: (0.3 + 0.4) / (0.3 + 0.4 + 0.9 * 8)
    conf = np.array([0.3, 0.4] + [0.9] * 8)
    flag = conf < 0.5
    fa = metrics.false_alarms_if_calibrated(conf, flag, 0.0, draws=2000, seed=1)
    assert fa.expected == pytest.approx(0.7 / 7.9)
    assert 0.0 <= fa.median <= fa.p90 <= 1.0 and fa.p_value == 1.0
    assert fa == metrics.false_alarms_if_calibrated(conf, flag, 0.0, draws=2000, seed=1)     # seeded
    # the draws' false-alarm shares, computed one by one
    y = np.random.default_rng(1).random((2000, conf.size)) < conf
    direct = np.array([(r & flag).sum() / r.sum() for r in y])
    assert fa.median == pytest.approx(float(np.median(direct)))
    # 40 flagged answers at confidence 0.02 that were all correct: far more false alarms than calibration allows
    conf = np.array([0.02] * 40 + [0.95] * 60)
    observed = 40 / 100
    fa = metrics.false_alarms_if_calibrated(conf, conf < 0.5, observed)
    assert fa.p90 < 0.05 and fa.p_value == 0.0
    assert np.isnan(metrics.false_alarms_if_calibrated([], [], 0.0).expected)


def test_ece_if_calibrated_matches_the_binned_ece_of_each_draw_and_is_seeded():
    rng = np.random.default_rng(3)
    conf = rng.random(25)
    a = metrics.ece_if_calibrated(conf, 0.1, draws=500, seed=7)
    assert a == metrics.ece_if_calibrated(conf, 0.1, draws=500, seed=7)
    # the vectorized draws equal expected_calibration_error on the same Bernoulli outcomes
    y = np.random.default_rng(7).random((500, conf.size)) < conf
    direct = np.array([metrics.expected_calibration_error(conf, row).ece for row in y])
    assert a.median == pytest.approx(float(np.median(direct)), abs=1e-12)
    assert a.p_value == pytest.approx(float(np.mean(direct >= 0.1 - 1e-12)))
    # few pairs: a perfectly calibrated confidence still shows a sizeable ECE
    assert a.median > 0.1
