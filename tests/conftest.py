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


@pytest.fixture(scope="session")
def smoke_train_run(tmp_path_factory):
    """One ``tsgm-train preset=smoke`` run for the whole session, as a user starts it (its
    console entry point in a fresh interpreter; it collects its own two episodes): the run
    directory. Tests that need a trained checkpoint share it instead of training their own."""
    from stages import run_stage

    tmp = tmp_path_factory.mktemp("smoke_train")
    out = tmp / "train"
    res = run_stage("train", ["preset=smoke", f"hydra.run.dir={out}"], tmp)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def smoke_checkpoint(smoke_train_run):
    """The shared smoke run's ``last.ckpt``."""
    return smoke_train_run / "checkpoints" / "last.ckpt"
