"""Shared fixtures: the real pair from ../shared (skipped with a reason when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_PAIR = Path(os.environ.get("DEEP_PE_REAL_PAIR", REPO.parent / "shared" / "data" / "real" / "3dmatch_demo.npz"))


@pytest.fixture(scope="session")
def real_pair():
    if not REAL_PAIR.exists():
        pytest.skip(f"real pair not found at {REAL_PAIR} (shared/data/real is absent on this machine)")
    with np.load(REAL_PAIR) as z:
        return {"src": z["src"].astype(np.float32), "tgt": z["tgt"].astype(np.float32), "T": z["T"]}


@pytest.fixture(scope="session")
def real_pair_path():
    if not REAL_PAIR.exists():
        pytest.skip(f"real pair not found at {REAL_PAIR} (shared/data/real is absent on this machine)")
    return REAL_PAIR


@pytest.fixture
def one_torch_thread():
    """Small tensors: a second intra-op thread only adds contention (badly so on a shared 2-core box)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def ros_context():
    """An rclpy context of its own per test module (ROS env from ros_helpers: domain, localhost, SHM)."""
    import rclpy
    import ros_helpers as rh

    rh.setup_ros_env()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)
