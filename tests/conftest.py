"""Shared fixtures. Rendering runs on the CPU through EGL + llvmpipe (see docs/rendering.md)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")
os.environ.setdefault("WANDB_MODE", "offline")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def test_house():
    from tsgm.sim.house import generate_house

    return generate_house(3000)


@pytest.fixture(scope="session")
def simulator():
    from tsgm.sim.simulator import Simulator

    sim = Simulator()
    yield sim
    sim.close()
