"""The PPO training envs: ``tsgm/ImageGoalNav-v0`` over a list of houses, vectorised.

``async`` runs one env per process, started with ``spawn`` (a forked child inherits the
parent's GL/EGL state and can hang; docs/rendering.md), so the learner process never opens a GL
context. Autoreset is gymnasium's ``SAME_STEP`` mode: the observation returned with
``terminated | truncated`` is already the next episode's first one (the finished episode's
last info is in ``info["final_info"]``).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from tsgm.sim.splits import split_seeds

__all__ = ["arrays_of", "env_kwargs", "get_env_states", "make_env", "make_vector_env",
           "set_env_states", "tensors_of"]


def make_env(**kwargs: Any) -> gym.Env:
    """One env (a module-level function, so a spawned worker can unpickle it)."""
    import tsgm.env  # noqa: F401  (registers tsgm/ImageGoalNav-v0 in this process)

    return gym.make("tsgm/ImageGoalNav-v0", **kwargs)


def env_kwargs(env_cfg: Any) -> dict[str, Any]:
    """``ImageGoalNavEnv`` arguments of a ``FinetuneEnvConfig``: sampled episodes in the
    configured houses, or a fixed episode set (``env.episodes``)."""
    if env_cfg.get("episodes"):
        source: dict[str, Any] = {"episodes": env_cfg.episodes}
        if env_cfg.get("episode_indices"):
            source["episode_indices"] = list(env_cfg.episode_indices)
    else:
        houses = (list(env_cfg.house_seeds) if env_cfg.house_seeds
                  else list(split_seeds(env_cfg.split)))
        source = {"house_seed": houses, "difficulty": list(env_cfg.difficulty),
                  "episodes_per_house": int(env_cfg.episodes_per_house)}
    return {
        **source,
        "max_steps": int(env_cfg.max_steps),
        "success_distance": float(env_cfg.success_distance),
        "success_reward": float(env_cfg.success_reward),
        "slack_reward": float(env_cfg.slack_reward),
        "reward": str(env_cfg.reward),
        "collision_reward": float(env_cfg.collision_reward),
        "detector": env_cfg.detector,
        "sliding": bool(env_cfg.sliding),
        "max_stuck_steps": env_cfg.max_stuck_steps,
    }


def make_vector_env(env_cfg: Any, num_envs: int) -> gym.vector.VectorEnv:
    """``num_envs`` envs, ``async`` (processes) or ``sync`` (in this process)."""
    if env_cfg.vector not in ("async", "sync"):
        raise ValueError(f"env.vector={env_cfg.vector!r}: choose 'async' or 'sync'")
    fns = [partial(make_env, **env_kwargs(env_cfg)) for _ in range(num_envs)]
    if env_cfg.vector == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    with single_threaded_children():
        return gym.vector.AsyncVectorEnv(fns, context="spawn",
                                         autoreset_mode=AutoresetMode.SAME_STEP)


#: the thread-pool variables of the libraries an env process loads (OpenMP: torch and
#: llvmpipe's helpers; OpenBLAS / MKL: numpy)
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Processes spawned inside start with one thread per pool (unless the user set the
    variable): N env processes would otherwise each start a pool of one thread per core
    beside the learner's (16 x 16 threads on a 16-core node). Read once at their start."""
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    for k in THREAD_VARS:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)


# ----------------------------------------------------------------------------- resume state
# A checkpoint is read with torch.load(weights_only=True), which takes tensors and plain
# containers but no numpy objects: the envs' states travel as tensors and Python scalars.


def tensors_of(x: Any) -> Any:
    """``x`` with every numpy array a tensor and every numpy scalar a Python one."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x.copy())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: tensors_of(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [tensors_of(v) for v in x]
    return x


def arrays_of(x: Any) -> Any:
    """The inverse of :func:`tensors_of` (tensors back to numpy arrays)."""
    if isinstance(x, torch.Tensor):
        return x.numpy()
    if isinstance(x, dict):
        return {k: arrays_of(v) for k, v in x.items()}
    if isinstance(x, list):
        return [arrays_of(v) for v in x]
    return x


def get_env_states(envs: gym.vector.VectorEnv) -> list[dict[str, Any]]:
    """Each env's ``ImageGoalNavEnv.env_state``, as tensors (between two steps)."""
    return [tensors_of(s) for s in envs.get_attr("env_state")]


def set_env_states(envs: gym.vector.VectorEnv, states: list[dict[str, Any]]) -> None:
    """Continue each env's episode from ``states`` (of :func:`get_env_states`); the envs
    must have been reset once (their RNG exists)."""
    if len(states) != envs.num_envs:
        raise ValueError(f"{len(states)} env states for {envs.num_envs} envs")
    envs.set_attr("env_state", [arrays_of(s) for s in states])
