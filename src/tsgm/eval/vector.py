"""The vector env of ``tsgm-evaluate num_envs>1``: N envs of one episode set, each told which
episode it plays next.

Evaluation plays a fixed list of episodes, each reset with its own seed (``seed + index``), so
every env must be reset onto a chosen episode, and an env whose share is done must wait for
the others. Gymnasium's autoreset would start the env's *next* episode by itself, so the vector
env runs with ``AutoresetMode.DISABLED`` and the evaluator resets the finished envs itself, with
``options={"reset_mask": done, "episode_index": [i_0, ..., i_{N-1}]}`` (one options dict is
sent to every env: each :class:`EvalEnv` picks its own entry by rank; ``-1`` means "no episode
left": the env idles, returning its last observation without rendering, until the run ends).

``async`` runs one env per process started with ``spawn``, as the PPO envs do
(:mod:`tsgm.rl.envs`: a forked child inherits the parent's GL state and can hang).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium as gym
from gymnasium.vector import AutoresetMode

from tsgm.rl.envs import make_env, single_threaded_children

__all__ = ["IDLE", "EvalEnv", "lane_info", "make_eval_vector_env"]

IDLE = -1  #: the episode index that parks an env (its share of the episodes is done)


class EvalEnv(gym.Wrapper):
    """``tsgm/ImageGoalNav-v0`` as lane ``rank`` of the evaluation vector env (see the module
    docstring); a module-level class, so a spawned worker can unpickle it."""

    def __init__(self, rank: int, **env_kwargs: Any) -> None:
        super().__init__(make_env(**env_kwargs))
        self.rank = rank
        self.idle = True
        self._last_obs: dict[str, Any] | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        index = int((options or {})["episode_index"][self.rank])
        if index == IDLE:
            if self._last_obs is None:
                raise RuntimeError(f"lane {self.rank}: idle before playing any episode")
            self.idle = True
            return self._last_obs, {}
        self.idle = False
        obs, info = self.env.reset(seed=seed, options={"episode_index": index})
        self._last_obs = obs
        return obs, info

    def step(self, action: Any):
        if self.idle:  # nothing left to play: no render, never "done" again
            return self._last_obs, 0.0, False, False, {}
        obs, reward, term, trunc, info = self.env.step(action)
        self._last_obs = obs
        return obs, reward, term, trunc, info

    def oracle_action(self) -> int:
        return 0 if self.idle else int(self.env.unwrapped.oracle_action())


def make_eval_vector_env(num_envs: int, vector: str, **env_kwargs: Any) -> gym.vector.VectorEnv:
    """``num_envs`` :class:`EvalEnv` lanes, ``vector="async"`` (processes) or ``"sync"``."""
    if vector not in ("async", "sync"):
        raise ValueError(f"vector={vector!r}: choose 'async' or 'sync'")
    fns = [partial(EvalEnv, rank, **env_kwargs) for rank in range(num_envs)]
    if vector == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.DISABLED)
    with single_threaded_children():  # N env processes beside the agent's threads
        return gym.vector.AsyncVectorEnv(fns, context="spawn",
                                         autoreset_mode=AutoresetMode.DISABLED)


def lane_info(infos: dict[str, Any], lane: int) -> dict[str, Any]:
    """One lane's info dict out of a vector env's batched infos (numpy scalars made native, so
    rows equal the single-env ones and serialise as JSON)."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if key.startswith("_") or not infos.get(f"_{key}", [False] * (lane + 1))[lane]:
            continue
        v = value[lane]
        out[key] = v.item() if hasattr(v, "item") and getattr(v, "ndim", 1) == 0 else v
    return out
