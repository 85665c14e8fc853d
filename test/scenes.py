"""Small synthetic scenes shared by the unit tests (no generator, no files)."""

from __future__ import annotations

import numpy as np


def room(seed: int = 0, n: int = 3200) -> np.ndarray:
    """A floor, two walls and eight boxes (their visible faces): structure for FPFH and KISS-Matcher."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(0, 4, (n // 4, 2)), np.zeros(n // 4)],
             np.c_[np.zeros(n // 8), rng.uniform(0, 4, n // 8), rng.uniform(0, 2, n // 8)],
             np.c_[rng.uniform(0, 4, n // 8), np.zeros(n // 8), rng.uniform(0, 2, n // 8)]]
    for _ in range(8):
        lo, size = np.r_[rng.uniform(0.3, 3.3, 2), 0.0], rng.uniform(0.2, 0.7, 3)
        for ax, side in ((0, 0), (0, 1), (1, 0), (1, 1), (2, 1)):
            face = rng.uniform(0, 1, (n // 80, 3))
            face[:, ax] = side
            parts.append(lo + face * size)
    return np.concatenate(parts)


def room_pair(shuffle: bool = True):
    """(source, target, T): the room seen again 0.6 rad turned and 0.5 m moved, with 5 mm noise; the target's
    points in a seeded random order unless ``shuffle`` is False (then row i of both is the same point).
    """
    from deep_pe_ros.geometry import make_T, rotation_about

    src = room()
    T = make_T(rotation_about(np.array([0.2, 0.1, 1.0]), 0.6), np.array([0.4, -0.3, 0.1]))
    rng = np.random.default_rng(1)
    tgt = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.005, src.shape)
    if shuffle:
        tgt = tgt[rng.permutation(len(tgt))]
    return src.astype(np.float32), tgt.astype(np.float32), T
