"""The δ shortlist's pre-scores: CC (the default), MSAC and pose NMS."""

from __future__ import annotations

import numpy as np
import pytest

from deep_pe_ros.config import ConfigError, preset
from deep_pe_ros.geometry import rotation_about
from deep_pe_ros.pipeline import msac_score, nms_order, shortlist
from deep_pe_ros.structures import Candidates


def _cands(angles_deg, shifts):
    R = np.stack([rotation_about(np.array([0.0, 0.0, 1.0]), np.radians(a)) for a in angles_deg])
    t = np.asarray(shifts, np.float64)
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    return Candidates.from_transforms(T)


def test_msac_prefers_tighter_inliers_at_equal_count():
    res = np.array([[0.01, 0.02, 0.5], [0.09, 0.09, 0.5]])        # both: two inliers within tau = 0.1
    s = msac_score(res, 0.1)
    assert s[0] > s[1] > 0
    cfg = preset("indoor", delta=0.5, shortlist_prescore="msac")
    cc = np.array([2.0, 2.0])
    assert list(shortlist(cc, cfg, msac=s[::-1])) == [1]
    with pytest.raises(ValueError, match="msac"):
        shortlist(cc, cfg)


def test_pose_nms_puts_near_duplicates_after_every_distinct_pose():
    c = _cands([0, 1, 40, 2, 90], [[0, 0, 0], [0.01, 0, 0], [0, 0, 0], [0, 0.02, 0], [1, 0, 0]])
    cc = np.array([50.0, 48.0, 30.0, 45.0, 10.0])
    order = nms_order(cc, c.R, c.t, deg=5.0, trans=0.15)
    assert list(order) == [0, 2, 4, 1, 3]                    # distinct by CC, then the duplicates by CC
    cfg = preset("indoor", voxel_size=0.05, delta=0.6, shortlist_prescore="nms")
    assert list(shortlist(cc, cfg, candidates=c)) == [0, 2, 4]
    assert list(shortlist(cc, cfg.replace(shortlist_prescore="cc"))) == [0, 1, 3]
    # the kept hypotheses stay last, whatever the rule
    assert list(shortlist(np.append(cc, 0.0), cfg, num_hypotheses=1, candidates=c.concat(c.subset([0]))))[-1] == 5


def test_prescore_is_validated():
    with pytest.raises(ConfigError, match="shortlist_prescore"):
        preset("indoor", shortlist_prescore="random")
