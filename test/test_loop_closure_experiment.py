"""The SLAM loop-closure experiment (deep_pe_ros/tools/loop_closure): pose graph, candidates, policies, gate fit,
bags and CLI errors, interruption, and the online node giving the offline decisions.

The fast tests use hand-made trajectories; the slow ones a short generated street loop (30 m and back).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deep_pe_ros.tools.loop_closure import experiment as ex
from deep_pe_ros.tools.loop_closure.worlds import Alias

REPO = Path(__file__).resolve().parents[1]


def _pose(x, y, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = [x, y]
    return T


def _square(n=40, side=10.0):
    """Ground-truth keyframe poses round a square, twice (so the second lap revisits the first)."""
    pts = []
    per = n // 4
    for k in range(2 * n):
        e, f = divmod(k % n, per)
        u = f / per * side
        xy = [(u, 0), (side, u), (side - u, side), (0, side - u)][e]
        pts.append(_pose(xy[0], xy[1], e * np.pi / 2))
    return np.stack(pts)


def _drifted(gt, yaw_per_step=0.004):
    """Odometry with a constant yaw bias per step: relative poses of gt, each turned a little."""
    out = [gt[0]]
    bias = _pose(0, 0, yaw_per_step)
    for a, b in zip(gt[:-1], gt[1:]):
        out.append(out[-1] @ np.linalg.inv(a) @ b @ bias)
    return np.stack(out)


def _kfs(gt, odom):
    return [ex.Keyframe(i, i, odom[i], gt[i], np.zeros((0, 3), np.float32)) for i in range(len(gt))]


def _ape(kfs, poses):
    return ex.trajectory_errors(poses, np.stack([k.gt for k in kfs]), np.arange(len(kfs), dtype=float))["ape_rmse_m"]


# ----------------------------------------------------------------------------------------- pose graph
def test_true_loops_remove_drift_and_a_wrong_one_bends_the_map():
    gt = _square()
    kfs = _kfs(gt, _drifted(gt))
    s = ex.Settings.for_kind("outdoor")
    n = len(gt) // 2
    true_loops = [(n + i, i, np.linalg.inv(gt[i]) @ gt[n + i]) for i in range(0, n, 5)]
    wrong = (n + 10, 30, np.linalg.inv(gt[30]) @ gt[n + 10] @ _pose(0.0, 0.0, 0.0) @ _pose(6.0, 0.0))  # 6 m off
    odo = _ape(kfs, ex.optimize(kfs, [], s)[0])
    fixed = _ape(kfs, ex.optimize(kfs, true_loops, s)[0])
    bent = _ape(kfs, ex.optimize(kfs, true_loops + [wrong], s)[0])
    assert fixed < 0.5 * odo, (odo, fixed)
    assert bent > 2 * fixed, (fixed, bent)
    for robust in ("cauchy", "gnc"):
        poses, w = ex.optimize(kfs, true_loops + [wrong], s, robust)
        assert w[-1] < 0.5 and (w[:-1] > 0.5).all(), (robust, w)
        assert _ape(kfs, poses) < 1.5 * fixed, robust


def test_deep_pe_then_a_robust_graph_drops_the_verified_loop_the_graph_contradicts():
    """A look-alike that Deep-PE accepted (confident, 6 m off) bends the plain graph; the Cauchy and GNC
    graphs over the same verified loops drop it and keep every true one.
    """
    gt = _square()
    kfs = _kfs(gt, _drifted(gt))
    s = ex.Settings.for_kind("outdoor")
    n = len(gt) // 2
    cands, checks = [], []
    for i in range(0, n, 5):
        rel = np.linalg.inv(gt[i]) @ gt[n + i]
        cands.append(ex.Candidate(n + i, i, "radius", rel, rel, 0.6, "true"))
        checks.append(_check(reg_T=rel @ _pose(0.3, 0.0), fine_T=rel))       # ICP fixed the 0.3 m
    rel = np.linalg.inv(gt[30]) @ gt[n + 10]
    cands.append(ex.Candidate(n + 10, 30, "alias", rel @ _pose(6.0, 0.0), rel, 0.0, "aliased"))
    checks.append(_check(reg_T=rel @ _pose(6.0, 0.0), fine_T=rel @ _pose(6.0, 0.0)))
    res = ex.evaluate_policies(kfs, cands, checks, s, 0.5, 0.1, 0.3,
                               ("deep_pe_fs", "deep_pe_cauchy", "deep_pe_gnc"))
    assert res["deep_pe_fs"]["wrong"] == 1 and res["deep_pe_fs"]["recall"] == 1.0
    for p in ("deep_pe_cauchy", "deep_pe_gnc"):
        assert res[p]["wrong"] == 0 and res[p]["precision"] == 1.0 and res[p]["recall"] == 1.0, (p, res[p])
        assert res[p]["ape_rmse_m"] < 0.5 * res["deep_pe_fs"]["ape_rmse_m"], p


def test_loop_covariance_is_converted_floored_and_only_for_registration_poses():
    from deep_pe_ros.covariance import to_right_rot_trans, unobservable

    s = ex.Settings.for_kind("outdoor")
    voxel = 0.3
    fine = _pose(2.0, 1.0, 0.7)
    big = np.diag([0.5, 0.4, 0.3, 0.1, 0.2, 0.05]) ** 2          # far above the floor: only converted
    k = _check(fine_T=fine, reg_cov=big)
    got = ex.loop_covariance(k, k.loop_T, s, voxel)
    assert np.allclose(got, to_right_rot_trans(big, fine))
    assert np.allclose(got[:3, :3], fine[:3, :3].T @ big[3:, 3:] @ fine[:3, :3])   # GTSAM: rotation first
    # An over-confident ICP: floored to 0.1 deg and 0.1 voxel in every direction, not below.
    tiny = _check(fine_T=fine, reg_cov=np.eye(6) * 1e-14)
    floored = ex.loop_covariance(tiny, tiny.loop_T, s, voxel)
    d = np.array([np.deg2rad(0.1)] * 3 + [0.1 * voxel] * 3)
    assert np.allclose(floored, np.diag(d ** 2))
    mixed = np.diag([1e-2] * 3 + [1e-12] * 3)          # translation 10 cm: kept; rotation 1e-6 rad: raised
    got = ex.loop_covariance(_check(fine_T=fine, reg_cov=mixed), fine, s, voxel)
    assert np.allclose(got[:3, :3], np.eye(3) * np.deg2rad(0.1) ** 2) and np.allclose(got[3:, 3:], np.eye(3) * 1e-2)
    # Only a registration's pose carries its covariance; ICP-from-the-guess and ground-truth edges keep the
    # fixed noise, as does a registration without one.
    assert ex.loop_covariance(k, k.icp_T, s, voxel) is None and ex.loop_covariance(k, np.eye(4), s, voxel) is None
    assert ex.loop_covariance(_check(fine_T=fine), fine, s, voxel) is None
    assert ex.loop_covariance(_check(fine_T=None, reg_cov=unobservable()), np.eye(4), s, voxel) is None


def test_covariance_scale_is_how_much_the_errors_exceed_the_covariance():
    """Loop errors drawn from 4x the registrations' stated covariance give a scale near 4; errors as stated
    give 1 (never below); wrong or uncovered loops do not count; the scale multiplies loop_covariance.
    """
    from scipy.spatial.transform import Rotation

    from deep_pe_ros.covariance import to_right_rot_trans

    rng = np.random.default_rng(7)
    cov = np.diag([0.02, 0.03, 0.01, 0.002, 0.001, 0.003]) ** 2       # ROS order: x y z, rot x y z

    def items(factor, n=400):
        out = []
        for i in range(n):
            T = _pose(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
            xi = rng.multivariate_normal(np.zeros(6), factor * to_right_rot_trans(cov, T))   # GTSAM: rot, trans
            gt = T.copy()
            gt[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(xi[:3]).as_matrix()
            gt[:3, 3] = T[:3, 3] + T[:3, :3] @ xi[3:]
            out.append((ex.Candidate(i + 10, i, "radius", T, gt, 0.8, "true"), _check(fine_T=T, reg_cov=cov)))
        return out

    four = items(4.0)
    ok = np.ones(len(four), bool)
    assert 3.4 < ex.covariance_scale(four, ok) < 4.6
    assert ex.covariance_scale(items(1.0), ok) < 1.2 and ex.covariance_scale(items(0.25), ok) == 1.0
    assert ex.covariance_scale(four, ~ok) == 1.0                         # no correct loop: unscaled
    s = ex.Settings.for_kind("outdoor", loop_cov_scale=4.0)
    big = np.diag([0.5, 0.4, 0.3, 0.1, 0.2, 0.05]) ** 2
    k = _check(fine_T=four[0][1].fine_T, reg_cov=big)
    assert np.allclose(ex.loop_covariance(k, k.loop_T, s, 0.3), 4.0 * to_right_rot_trans(big, k.fine_T))


def test_covariance_weighted_graph_trusts_tight_loops_and_ignores_unconstrained_ones():
    """Exact loops with a tight covariance pull the map closer to the truth than the fixed loop noise does; the
    same loops with the covariance of a pose nothing constrains leave the odometry's drift in place.
    """
    from deep_pe_ros.covariance import unobservable

    gt = _square()
    kfs = _kfs(gt, _drifted(gt))
    s = ex.Settings.for_kind("outdoor")
    n = len(gt) // 2
    res = {}
    for name, cov in (("tight", np.diag([0.02] * 3 + [np.deg2rad(0.2)] * 3) ** 2), ("none", unobservable())):
        cands, checks = [], []
        for i in range(0, n, 5):
            rel = np.linalg.inv(gt[i]) @ gt[n + i]
            cands.append(ex.Candidate(n + i, i, "radius", rel, rel, 0.6, "true"))
            checks.append(_check(reg_T=rel.copy(), fine_T=rel.copy(), icp_T=rel.copy(), reg_cov=cov))
        res[name] = ex.evaluate_policies(kfs, cands, checks, s, 0.5, 0.1, 0.3, ("odometry", "deep_pe_fs",
                                                                               "accept_all"))
    tight, none = res["tight"], res["none"]
    assert tight["deep_pe_fs"]["cov_edges"] == len(range(0, n, 5)) and tight["accept_all"]["cov_edges"] == 0
    assert tight["accept_all"]["ape_rmse_cov_m"] == tight["accept_all"]["ape_rmse_m"]    # ICP poses: fixed noise
    assert tight["deep_pe_fs"]["ape_rmse_m"] == none["deep_pe_fs"]["ape_rmse_m"]        # the fixed graph: unchanged
    assert tight["deep_pe_fs"]["ape_rmse_cov_m"] < 0.7 * tight["deep_pe_fs"]["ape_rmse_m"], tight["deep_pe_fs"]
    odo = tight["odometry"]["ape_rmse_m"]
    assert none["deep_pe_fs"]["ape_rmse_cov_m"] > 0.9 * odo > 2 * none["deep_pe_fs"]["ape_rmse_m"], (odo, none)
    # The table carries both, side by side.
    from deep_pe_ros.tools.loop_closure.report import markdown, totals

    summ = {"name": "sq", "world": "square", "kind": "outdoor", "scans": 80, "keyframes": 80, "path_length_m": 80,
            "candidates_checked": 8, "labels": {"true": 8, "other": 0, "aliased": 0},
            "policies": {p: {k: v for k, v in r.items() if k not in ("poses", "aligned", "loops")}
                         for p, r in {**tight, "oracle": tight["deep_pe_fs"]}.items()}}
    text = markdown([summ])
    assert "APE RMSE m, cov" in text and f"{tight['deep_pe_fs']['ape_rmse_cov_m']:.3f}" in text
    assert totals([summ])["deep_pe_fs"]["ape_ratio_cov_mean"] < totals([summ])["deep_pe_fs"]["ape_ratio_mean"]


def test_candidate_row_keeps_the_covariance():
    gt = _square(n=8)
    kfs = _kfs(gt, gt)
    c = ex.Candidate(5, 0, "radius", np.eye(4), np.eye(4), 0.6, "true")
    cov = np.random.default_rng(0).normal(size=(6, 6))
    cov = cov @ cov.T * 1e-4
    for k in (_check(reg_cov=cov), _check()):
        row = dict(zip(ex.CANDIDATE_FIELDS, [str(v) for v in ex._cand_row(0, c, k, kfs)]))
        back = ex.check_from_row(row).reg_cov
        assert (back is None) if k.reg_cov is None else np.allclose(back, cov, rtol=1e-8, atol=0)


# ----------------------------------------------------------------------------------------- candidates
def test_candidates_radius_in_odometry_and_aliases():
    gt = _square()
    kfs = _kfs(gt, gt)
    s = ex.Settings.for_kind("outdoor", radius=0.5, min_gap=10, alias_radius=1.0)
    C = _pose(10.0, 10.0, np.pi)       # the bottom edge's look-alike: the top edge, turned about the centre
    world = {"aliases": [Alias(C, (2.0, -1.0, 8.0, 1.0), "test").to_dict()]}
    cands = ex.propose(kfs, world, s, seed=0)
    radius = [c for c in cands if c.origin == "radius"]
    n = len(gt) // 2
    assert radius and all(c.source - c.target >= 10 for c in radius)
    assert {(c.source, c.target) for c in radius} == {(n + i, i) for i in range(n)}
    for c in radius:   # the guess is the odometry's relative pose (here exact), T_gt the truth
        assert np.allclose(c.guess, c.T_gt)
    alias = [c for c in cands if c.origin == "alias"]
    assert alias, "every bottom-edge keyframe in the box has a look-alike on the top edge"
    for c in alias:
        assert c.source > c.target
        assert np.linalg.norm(c.T_gt[:3, 3]) > 5.0           # different places ...
        err = ex.pose_errors(c.guess, c.T_gt)[1]
        assert err > 5.0                                      # ... which the place recogniser aligns as one
    assert len({(c.source, c.target) for c in alias}) == len(alias)


def test_ring_candidates_pair_the_opposite_pass_lo_to_hi_metres_away():
    """A street out and back (2 m lane offset): with ``revisit_m`` the proposals are 10-25 m apart, at the
    opposite heading, never the keyframe across the road; without it, the nearest one within the radius.
    """
    out = [_pose(x, -1.0) for x in np.arange(0.0, 60.0, 3.0)]
    back = [_pose(x, 1.0, np.pi) for x in np.arange(57.0, -1.0, -3.0)]
    gt = np.stack(out + back)
    kfs = _kfs(gt, gt)
    s = ex.Settings.for_kind("outdoor", min_gap=4)
    ring = ex.propose(kfs, {"meta": {"revisit_m": [10.0, 25.0]}}, s, seed=0)
    assert len(ring) >= 10 and all(c.origin == "radius" for c in ring)
    dist = np.array([np.linalg.norm(c.T_gt[:3, 3]) for c in ring])
    yaw = np.array([np.degrees(np.arctan2(c.T_gt[1, 0], c.T_gt[0, 0])) for c in ring])
    assert dist.min() >= 10.0 and dist.max() <= 25.0 and np.ptp(dist) > 5.0     # spread over the ring
    assert np.all(np.abs(np.abs(yaw) - 180.0) < 1e-6)                          # the opposite pass only
    assert all(c.target < len(out) <= c.source for c in ring)
    assert ring[0].T_gt.tolist() == ex.propose(kfs, {"meta": {"revisit_m": [10.0, 25.0]}}, s, seed=0)[0].T_gt.tolist()
    near = ex.propose(kfs, {}, s, seed=0)
    assert max(np.linalg.norm(c.T_gt[:3, 3]) for c in near) < 4.0         # one station along, 2 m across


def test_revisit_ring_is_refused_where_it_cannot_be():
    from deep_pe_ros.tools.loop_closure.worlds import loop_sequence, street_sequence

    with pytest.raises(ValueError, match="revisit_m"):
        street_sequence(seed=0, length=30.0, revisit_m=(10.0, 25.0))     # beyond half the 30 m street
    with pytest.raises(ValueError, match="only the street loop"):
        loop_sequence("rooms", 0, 0.2, revisit_m=(1.0, 2.0))


def _check(**kw):
    base = dict(icp_T=np.eye(4), icp_fitness=0.9, icp_rmse=0.1, reg_T=np.eye(4), confidence=0.9, failed=False,
                reason="", violation=0.0, hypothesis_confidence=0.9, inliers=100, correspondences=500, agrees=True,
                time_ms=1.0, fine_T=np.eye(4))
    if kw.pop("agrees", True) is False:           # a registration far from the guess (beyond agree_m)
        kw.setdefault("reg_T", _pose(20.0, 0.0))
        base["agrees"] = False
    base.update(kw)
    return ex.Check(**base)


def test_policy_decisions():
    s = ex.Settings.for_kind("outdoor", icp_fitness=0.5, icp_rmse=0.2, min_inliers=50)
    c = ex.Candidate(5, 0, "radius", np.eye(4), np.eye(4), 0.6, "true")
    d = lambda p, k: ex.decide(p, c, k, s, 0.5, 0.1)[0]  # noqa: E731
    assert d("accept_all", _check(icp_fitness=0.0)) and not d("odometry", _check())
    assert d("icp_gate", _check()) and not d("icp_gate", _check(icp_fitness=0.4))
    assert not d("icp_gate", _check(icp_rmse=0.3))
    assert d("inlier_gate", _check()) and not d("inlier_gate", _check(inliers=49))
    assert not d("inlier_gate", _check(agrees=False))
    assert d("deep_pe", _check()) and not d("deep_pe", _check(confidence=0.49))
    assert not d("deep_pe", _check(agrees=False))
    assert not d("deep_pe", _check(fine_T=None))          # no registration (too few correspondences)
    # Agreement is judged under the run's bounds (fitted on the calibration bags), not the stored flag.
    wide = ex.Settings.for_kind("outdoor", agree_m=25.0)
    assert ex.decide("deep_pe", c, _check(agrees=False), wide, 0.5, 0.1)[0]
    # deep_pe_fit: deep_pe_fs at the fitted λ, never below the shipped one.
    tight = ex.Settings.for_kind("outdoor", loop_lambda=0.8)
    assert ex.decide("deep_pe_fit", c, _check(confidence=0.85), tight, 0.5, 0.1)[0]
    assert not ex.decide("deep_pe_fit", c, _check(confidence=0.75), tight, 0.5, 0.1)[0]
    assert d("deep_pe_fs", _check(confidence=0.75))
    low = ex.Settings.for_kind("outdoor", loop_lambda=0.2)
    assert not ex.decide("deep_pe_fit", c, _check(confidence=0.3), low, 0.5, 0.1)[0]
    assert not ex.decide("deep_pe_fit", c, _check(confidence=0.9, failed=True, violation=0.3), tight, 0.5, 0.1)[0]
    # The free-space gate: a confident pose that violates free space is rejected by deep_pe_fs only.
    k = _check(failed=True, violation=0.3)
    assert d("deep_pe", k) and not d("deep_pe_fs", k)
    assert d("deep_pe_guess", _check(confidence=0.0)) and not d("deep_pe_guess", _check(hypothesis_confidence=0.4))
    # Deep-PE then a robust graph: the same per-candidate decision as deep_pe_fs; every verified loop's
    # pose is the ICP refinement of the registration (fine_T) when there is one.
    for p in ("deep_pe_cauchy", "deep_pe_gnc"):
        for k in (_check(), k, _check(confidence=0.2), _check(agrees=False)):
            assert ex.decide(p, c, k, s, 0.5, 0.1)[0] == d("deep_pe_fs", k)
    fine = _pose(0.1, 0.0)
    for p in ("deep_pe", "deep_pe_fs", "deep_pe_fit", "deep_pe_cauchy", "inlier_gate"):
        assert ex.decide(p, c, _check(fine_T=fine), s, 0.5, 0.1)[1] is fine
        assert ex.decide(p, c, _check(fine_T=None), s, 0.5, 0.1)[1] is not fine
    alias = ex.Candidate(5, 0, "alias", np.eye(4), np.eye(4), 0, "aliased")
    assert d("oracle", _check()) and not ex.decide("oracle", alias, _check(), s, 0.5, 0.1)[0]
    acc, T = ex.decide("oracle", c, _check(), s, 0.5, 0.1)
    assert T is c.T_gt


def test_gate_fit_takes_the_cleanest_threshold():
    far = _pose(5.0, 0.0)
    items = []
    for i, (fit, ok) in enumerate([(0.9, True), (0.8, True), (0.7, False), (0.6, True), (0.3, False)]):
        c = ex.Candidate(10 + i, i, "radius", np.eye(4), np.eye(4), 0.6, "true" if ok else "aliased")
        items.append((c, _check(icp_fitness=fit, icp_T=np.eye(4) if ok else far, icp_rmse=0.1,
                                inliers=int(fit * 100), reg_T=np.eye(4) if ok else far,
                                fine_T=np.eye(4) if ok else far)))
    g = ex.fit_gates(items, "outdoor", 0.3)
    assert g["icp_fitness"] == pytest.approx(0.8)        # below it the 0.7 wrong loop would pass
    assert g["min_inliers"] == 80
    assert (g["agree_deg"], g["agree_m"]) == (20.0, 8.0)  # no drift here: the kind's defaults


def test_lambda_and_agreement_fits():
    """deep_pe_fit's λ: the lowest confidence that keeps the calibration's accepted loops clean; the agreement
    bounds: the calibration odometry's largest drift between a true loop's ends, with a 25 % margin.
    """
    far = _pose(5.0, 0.0)
    drifted = _pose(0.5, 0.0, np.radians(30.0))                # the odometry 30 deg off at this loop
    items = []
    for i, (conf, ok) in enumerate([(0.95, True), (0.9, True), (0.7, False), (0.6, True), (0.3, True)]):
        c = ex.Candidate(10 + i, i, "radius", drifted if i == 0 else np.eye(4), np.eye(4), 0.6,
                         "true" if ok else "aliased")
        items.append((c, _check(confidence=conf, failed=conf < 0.5, reg_T=np.eye(4) if ok else far,
                                fine_T=np.eye(4) if ok else far)))
    g = ex.fit_gates(items, "outdoor", 0.3, lam=0.5, max_violation=0.1)
    assert g["agree_deg"] == pytest.approx(37.5) and g["agree_m"] == 8.0
    assert g["loop_lambda"] == pytest.approx(0.9)          # 0.7 is the wrong one; 0.6 would let it in
    # Without the margin the drifted loop's correct registration would not agree (30 deg > 20 deg default).
    assert not ex.agrees_with(np.eye(4), drifted, ex.Settings.for_kind("outdoor"))
    # A clean calibration keeps the shipped λ, never lower.
    clean = [(c, k) for c, k in items if c.label == "true"]
    assert ex.fit_gates(clean, "outdoor", 0.3, lam=0.5)["loop_lambda"] == 0.5


# ----------------------------------------------------------------------------------------- imports, CLI errors
def test_u_turn_is_one_a_car_can_drive():
    """Even spacing, a turning radius a car has, inside the road: the old half-ellipse between lanes 2.2 m
    apart turned 35 deg between two scans at its tip, and KISS-ICP lost the car there.
    """
    from deep_pe_ros.tools.loop_closure.worlds import u_turn

    p0, p1 = np.array([105.0, -1.1]), np.array([105.0, 1.1])
    pos, yaw = u_turn(p0, p1, road_half=3.7, step=0.35)
    gaps = np.linalg.norm(np.diff(np.vstack([p0, pos, p1]), axis=0), axis=1)
    assert np.allclose(gaps, gaps.mean(), rtol=0.02) and abs(gaps.mean() - 0.35) < 0.01
    turn = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(yaw)))))
    assert turn.max() < 8.0                                        # 0.35 m on a ≥ 2.5 m radius
    assert 0.35 / np.radians(turn.max()) > 2.5                      # turning radius (m)
    assert np.abs(pos[:, 1]).max() <= 3.7 and pos[:, 0].min() >= 105.0
    heading = np.degrees(np.angle(np.exp(1j * yaw[[0, -1]])))
    assert abs(heading[0]) < 10 and abs(abs(heading[1]) - 180) < 10      # leaves forward, comes back reversed


def _box_room(rng, n=20000):
    """Points on a 6 x 5 x 3 m room's walls, floor and ceiling with a few boxes in it (not degenerate)."""
    pts = []
    for axis, lo, hi in ((0, 0.0, 6.0), (1, 0.0, 5.0), (2, 0.0, 3.0)):
        for v in (lo, hi):
            p = rng.uniform([0, 0, 0], [6, 5, 3], (n // 6, 3))
            p[:, axis] = v
            pts.append(p)
    for c in ([1.5, 1.0, 0.0], [4.0, 3.5, 0.0], [5.0, 1.0, 0.0], [2.0, 4.0, 0.0]):
        p = rng.uniform(0, 1, (1500, 3))                               # on the box's faces
        p[np.arange(1500), rng.integers(0, 3, 1500)] = rng.integers(0, 2, 1500).astype(float)
        pts.append(p * [0.8, 0.6, 1.0] + c)
    return np.concatenate(pts)


def test_submap_icp_straightens_a_submap_the_odometry_bent():
    """Scans placed by an odometry 1 deg off per step bend a submap by 5 deg at its ends; ICP outward
    from the anchor puts every scan back within a fraction of a degree (the keyframes of the rooms loops).
    """
    from deep_pe_ros.geometry import rotation_about
    from deep_pe_ros.metrics import pose_errors

    rng = np.random.default_rng(0)
    world = _box_room(rng)
    n = 11
    gt = np.stack([_pose(2.0 + 0.08 * i, 2.5, np.radians(4.0 * i)) for i in range(n)])
    gt[:, 2, 3] = 1.4
    clouds = []
    for T in gt:
        local = (world - T[:3, 3]) @ T[:3, :3]
        keep = (local[:, 0] > 0.3) & (np.abs(local[:, 1]) < 1.2 * local[:, 0])     # a wide view ahead
        clouds.append(local[keep])
    odom = [gt[0]]
    for i in range(1, n):
        E = np.eye(4)
        E[:3, :3] = rotation_about(np.array([0.2, 0.3, 1.0]), np.radians(1.0))
        E[:3, 3] = [0.01, -0.01, 0.0]
        odom.append(odom[-1] @ (np.linalg.inv(gt[i - 1]) @ gt[i]) @ E)
    odom = np.stack(odom)
    anchor, span = 5, list(range(n))

    def bend(M):
        return max(pose_errors(M[j], np.linalg.inv(gt[anchor]) @ gt[j])[0] for j in span)

    plain = ex.submap_poses(clouds, odom, anchor, span, voxel=0.0)
    refined = ex.submap_poses(clouds, odom, anchor, span, voxel=0.05)
    assert bend(plain) > 4.0
    assert bend(refined) < 0.5, (bend(plain), bend(refined))
    assert np.allclose(refined[anchor], np.eye(4))


def test_resume_digest_covers_the_keyframe_clouds():
    from deep_pe_ros.config import preset

    cfg = preset("indoor")
    kf = ex.Keyframe(0, 0, np.eye(4), np.eye(4), np.zeros((5, 3), np.float32))
    other = ex.Keyframe(0, 0, np.eye(4), np.eye(4), np.ones((5, 3), np.float32))
    assert ex.verifier_identity(cfg, [kf]) == ex.verifier_identity(cfg, [kf])
    assert ex.verifier_identity(cfg, [kf]) != ex.verifier_identity(cfg, [other])


def test_heavy_dependencies_stay_lazy():
    code = ("import sys, deep_pe_ros.tools.loop_closure.experiment, deep_pe_ros.tools.loop_closure.worlds, "
            "deep_pe_ros.ros.node, "
            "deep_pe_ros.tools.cli as c; c.build_parser(); "
            "print(sorted(m for m in ('kiss_icp', 'gtsam', 'evo') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "deep_pe_ros.tools.cli", *args], capture_output=True, text=True,
                          cwd=REPO)


def test_cli_bad_bag_and_missing_topic_exit_2(tmp_path):
    r = _cli("loop-closure", str(tmp_path / "nope"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such file" in r.stderr, r.stderr
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "metadata.yaml").write_text("not: [a bag")
    r = _cli("loop-closure", str(tmp_path / "junk"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "cannot open rosbag2 bag" in r.stderr, r.stderr
    from deep_pe_ros.tools.replay import write_demo_bag

    write_demo_bag(tmp_path / "demo", "sqlite3", "indoor", scans=3, seed=0)
    r = _cli("loop-closure", str(tmp_path / "demo"), "--out", str(tmp_path / "o"), "--topic", "/velodyne")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no cloud topic /velodyne" in r.stderr, r.stderr
    r = _cli("loop-closure", str(tmp_path / "demo"), "--out", str(tmp_path / "o"), "--gt-topic", "/odom")
    assert r.returncode == 2 and "no ground-truth topic /odom" in r.stderr, r.stderr


# ----------------------------------------------------------------------------------------- generated loops
@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """A 30 m street loop as a bag in each storage (the same sequence)."""
    from deep_pe_ros.tools.loop_closure.worlds import street_sequence, write_loop_bag

    seq = street_sequence(seed=3, length=30.0)
    d = tmp_path_factory.mktemp("street")
    info = {st: write_loop_bag(d / st, st, seq=seq) for st in ("mcap", "sqlite3")}
    return seq, info


@pytest.mark.slow
def test_loop_bag_round_trip_in_both_storages(street):
    seq, info = street
    assert seq.aliases and len(seq.clouds) > 60
    for st in ("mcap", "sqlite3"):
        got = ex.read_sequence(info[st]["bag"])
        assert len(got.clouds) == len(seq.clouds)
        assert np.allclose(got.gt, seq.poses, atol=1e-6)
        assert got.world["kind"] == "outdoor" and len(got.world["aliases"]) == 1
        assert np.allclose(got.clouds[5], seq.clouds[5], atol=1e-6)
        A = Alias.from_dict(got.world["aliases"][0])
        assert np.allclose(A.C, seq.aliases[0].C)


class _AfterN:
    """An interrupt that fires once ``n`` candidates were checked (a deterministic Ctrl-C)."""

    def __init__(self, n):
        self.n, self.calls = n, 0

    @property
    def hit(self):
        self.calls += 1
        return self.calls > self.n


@pytest.mark.slow
def test_experiment_on_a_short_street_loop_interrupt_and_resume(street, tmp_path, monkeypatch):
    _, info = street
    res = ex.run_sequence(info["mcap"]["bag"], tmp_path / "full", limit=4, plots=True, progress=False)
    s = res.summary
    assert s["candidates_checked"] == 4 and set(s["policies"]) == set(ex.POLICIES)
    assert (tmp_path / "full" / "trajectories.png").stat().st_size > 10_000
    rows = (tmp_path / "full" / "candidates.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].split(",") == list(ex.CANDIDATE_FIELDS)
    assert s["policies"]["oracle"]["wrong"] == 0
    # Interrupted after two candidates: both rows are on disk and the summary says so.
    part = ex.run_sequence(info["sqlite3"]["bag"], tmp_path / "part", plots=False, progress=False,
                           interrupt=_AfterN(2))
    assert part.summary["interrupted"] and part.summary["candidates_checked"] == 2
    assert len((tmp_path / "part" / "candidates.csv").read_text().splitlines()) == 3
    assert json.loads((tmp_path / "part" / "summary.json").read_text())["interrupted"] is True
    # --resume: the two rows on disk are kept (not verified again), the other two are verified, and the
    # result equals the uninterrupted run's. A row that is not this run's candidate is verified again.
    verified = []
    real = ex.check_clouds

    def counting(pipe, item):
        verified.append(item[2].source)
        return real(pipe, item)

    monkeypatch.setattr(ex, "check_clouds", counting)
    kept_rows = (tmp_path / "part" / "candidates.csv").read_text().splitlines()
    again = ex.run_sequence(info["sqlite3"]["bag"], tmp_path / "part", plots=False, progress=False, limit=4,
                            resume=True)
    assert len(verified) == 2 and again.summary["candidates_checked"] == 4
    rows2 = (tmp_path / "part" / "candidates.csv").read_text().splitlines()
    assert rows2[:3] == kept_rows and len(rows2) == 5
    assert again.summary["policies"] == s["policies"]
    cols = ex.CANDIDATE_FIELDS.index("source_kf")
    torn = rows2[:2] + [",".join(v if k != cols else "999" for k, v in enumerate(rows2[2].split(",")))]
    (tmp_path / "part" / "candidates.csv").write_text("\n".join(torn) + "\n" + rows2[3][:40] + "\n")
    verified.clear()
    ex.run_sequence(info["sqlite3"]["bag"], tmp_path / "part", plots=False, progress=False, limit=4, resume=True)
    assert len(verified) == 3          # the changed row and the torn one and the missing one
    # Another verifier (here: another λ) reuses nothing.
    verified.clear()
    from deep_pe_ros.config import preset

    world = ex._peek_world(info["sqlite3"]["bag"], "/points", "/gt_pose")
    ex.run_sequence(info["sqlite3"]["bag"], tmp_path / "part", plots=False, progress=False, limit=4, resume=True,
                    config=preset("outdoor", lambda_=0.6, **world.get("sensor", {})))
    assert len(verified) == 4


@pytest.mark.slow
def test_loop_candidates_as_pair_files_for_the_sources_report(street, tmp_path):
    """benchmarks/sources/loop_pairs.py: every candidate of a loop bag becomes a pair in its label's folder,
    traceable to its candidate index, with the ground-truth pose under which a true pair overlaps (the
    experiment's own overlap, measured again on the written files) and the bag's sensor.
    """
    from deep_pe_ros.tools.data import load_pair
    from deep_pe_ros.tools.data.pairs import overlap_ratio
    from deep_pe_ros.visibility import sensor_from_dict

    _, info = street
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "sources" / "loop_pairs.py"
    r = subprocess.run([sys.executable, str(script), str(info["mcap"]["bag"]), "--out", str(tmp_path / "lp")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    folders = sorted(p.name for p in (tmp_path / "lp").iterdir())
    assert "loop_true" in folders and set(folders) <= {"loop_true", "loop_other", "loop_aliased"}
    seen = []
    for folder in folders:
        man = json.loads((tmp_path / "lp" / folder / "manifest.json").read_text())
        assert man["num_pairs"] == len(man["pairs"]) > 0 and man["label"] == folder[len("loop_"):]
        for e in man["pairs"]:
            p = load_pair(tmp_path / "lp" / folder / e["file"])
            assert p["kind"] == "outdoor" and p["voxel"] == 0.3 and sensor_from_dict(p["sensor"]) is not None
            ov = overlap_ratio(p["src"], p["tgt"], p["T"], p["voxel"])
            assert abs(ov - e["overlap"]) < 1e-3, (e, ov)
            assert (ov >= ex.TRUE_OVERLAP) == (e["label"] == "true") or e["label"] == "aliased"
            assert (e["origin"] == "alias") == (e["label"] == "aliased")
            seen.append(e["candidate"])
    assert sorted(seen) == list(range(len(seen)))          # each candidate once, in the experiment's order
    assert f"{len(seen)} candidates" in r.stdout


# ----------------------------------------------------------------------------------------- online == offline
@pytest.mark.ros
@pytest.mark.slow
def test_online_node_gives_the_offline_decisions(street):
    """Keyframe clouds + the guess into register_node (~/hypothesis); its ~/failure, ~/confidence,
    ~/transform and ~/hypothesis_confidence give the same Deep-PE decisions as the offline checks.
    """
    import rclpy
    import ros_helpers as rh

    from deep_pe_ros.config import preset
    from deep_pe_ros.pipeline import Pipeline

    seq, _ = street
    sq = ex.from_loop_sequence(seq)
    s = ex.Settings.for_kind("outdoor", min_gap=4)     # a 30 m street: its look-alikes are 4-5 keyframes apart
    kfs = ex.make_keyframes(sq, ex.kiss_odometry(sq.clouds, s, False), s)
    cands = ex.propose(kfs, sq.world, s)
    ex.label_candidates(cands, kfs, 0.3)
    pick = [c for c in cands if c.label == "true"][:2] + [c for c in cands if c.label == "aliased"][:1]
    assert len(pick) == 3, [c.label for c in cands]
    params = {"config": "outdoor", "evaluator": "deep_pe", "lambda": 0.5, "pairing": "synchronized",
              "reliable_qos": True, "device": "cpu", **sq.world["sensor"]}
    cfg = preset("outdoor", lambda_=0.5, device="cpu", **sq.world["sensor"])
    pipe = Pipeline(cfg)
    offline = [ex.check_candidate(pipe, kfs, c, s) for c in pick]

    rh.setup_ros_env()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rh.NodeProcess(params)
    client = None
    try:
        client = rh.Client("slam_backend", context=ctx)
        pub_h, scores, matched = client.open_hypotheses()
        node.wait_ready(120)
        client.wait_connected()
        assert rh.wait_until(matched, 30)
        client.warm_up(rh.cloud_msg(kfs[0].cloud[:500], "kf_target", rh.stamp(1)))
        online = []
        for k, c in enumerate(pick):
            st = rh.stamp(100 + k)
            n_tf = len(client.transforms)
            pub_h.publish(rh.hypothesis_msg(c.guess, st, "kf_target", "kf_source"))
            assert rh.wait_until(lambda: client.last_diag().get("hypotheses_waiting") == "1", 10), client.last_diag()
            client.publish_pair(rh.cloud_msg(kfs[c.source].cloud, "kf_source", st),
                                rh.cloud_msg(kfs[c.target].cloud, "kf_target", st))
            client.wait_results(k + 1, 120)
            assert rh.wait_until(lambda: len(scores) == k + 1, 60), node.log()
            failed = client.failures[k]
            T = rh.transform_to_matrix(client.transforms[-1]) if len(client.transforms) > n_tf else None
            online.append((failed, client.confidences[k], scores[k], T))
    finally:
        if client is not None:
            client.close()
        node.stop()
        rclpy.shutdown(context=ctx)
    for c, k, (failed, conf, hyp, T) in zip(pick, offline, online):
        agrees = T is not None and ex.agrees_with(T, c.guess, s)
        on_fs = (not failed) and agrees                      # deep_pe_fs from the node's outputs
        assert on_fs == ex.decide("deep_pe_fs", c, k, s, 0.5, cfg.max_violation)[0], (c.label, k, failed, conf)
        assert (hyp >= 0.5) == ex.decide("deep_pe_guess", c, k, s, 0.5, cfg.max_violation)[0], (c.label, k, hyp)
        assert conf == pytest.approx(k.confidence, abs=0.02) and hyp == pytest.approx(k.hypothesis_confidence, abs=0.02)
        if T is not None:
            rre, rte = ex.pose_errors(T, k.reg_T)
            assert rre < 1.0 and rte < 0.1


@pytest.mark.slow
def test_experiment_on_two_ray_workers_writes_the_serial_rows(street, tmp_path):
    """``--workers 2``: the candidates are verified on Ray actors and the CSV is the serial one, row by row."""
    pytest.importorskip("ray")
    import csv as _csv

    _, info = street
    runs = {}
    for name, workers in (("serial", None), ("ray", 2)):
        res = ex.run_sequence(info["mcap"]["bag"], tmp_path / name, limit=4, plots=False, progress=False,
                              workers=workers)
        with open(tmp_path / name / "candidates.csv") as fh:
            runs[name] = [{k: v for k, v in r.items() if k != "time_ms"} for r in _csv.DictReader(fh)]
        runs[name + "_engine"] = res.summary["engine"]
    assert len(runs["serial"]) == 4
    assert runs["ray_engine"]["workers"] == 2 and runs["serial_engine"]["workers"] == 1
    for a, b in zip(runs["serial"], runs["ray"]):
        for k in a:     # the same numbers; torch threads may differ between a worker and this process
            try:
                assert float(a[k]) == pytest.approx(float(b[k]), rel=1e-4, abs=1e-5), k
            except ValueError:
                assert a[k] == b[k], k
