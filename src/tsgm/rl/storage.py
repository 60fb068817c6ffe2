"""Rollout storage for recurrent PPO over the graph-memory agent.

What is kept per (step t, env b): the observation the agent acted on (the keys the agent reads,
goal included, so a lane may cross episodes, and the frozen graph features it was encoded to,
so the update's replay does not encode again), the previous action, whether an episode started
at this step, the action, its log-probability, the value, the reward, whether the episode ended
after it, and the aux targets (progress, goal sensor) of the observation. The recurrent state
and the graph memories at the rollout's start are kept by the loop (``AgentState.clone()``);
replaying the stored steps through ``TSGMAgent.build_memory`` from that state rebuilds exactly
the graphs the agent saw (the builder is deterministic), so the update reads the padded graph
tensors of every step without storing one copy per step.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from tsgm.models.agent import GOAL_OBS_KEYS, STEP_OBS_KEYS, batch_observations

__all__ = ["RolloutStorage", "compute_gae"]

OBS_KEYS = (*STEP_OBS_KEYS, *GOAL_OBS_KEYS)


class RolloutStorage:
    """(T, B) buffers on the CPU; :meth:`batch` hands them to the agent as (B, T, ...).

    ``pin_memory`` (a CUDA learner): the observation buffers, the bulk of a rollout, are
    allocated in page-locked memory, so :meth:`batch` copies them to the GPU asynchronously."""

    def __init__(self, num_steps: int, num_envs: int, pin_memory: bool = False) -> None:
        self.T, self.B = num_steps, num_envs
        self.pin_memory = pin_memory
        self.obs: dict[str, Tensor] = {}
        shape = (num_steps, num_envs)
        self.prev_action = torch.full(shape, -1, dtype=torch.long)
        self.starts = torch.zeros(shape, dtype=torch.bool)
        self.actions = torch.zeros(shape, dtype=torch.long)
        self.logprobs = torch.zeros(shape)
        self.values = torch.zeros(shape)
        self.rewards = torch.zeros(shape)
        self.dones = torch.zeros(shape, dtype=torch.bool)  # the episode ended after step t
        self.progress = torch.zeros(shape)
        self.goal_sensor = torch.zeros(shape)

    _STEP_FIELDS = ("prev_action", "starts", "actions", "logprobs", "values", "rewards",
                    "dones", "progress", "goal_sensor")

    def _view(self, index: tuple[slice | Tensor, ...], steps: int, envs: int) -> RolloutStorage:
        out = copy.copy(self)
        out.T, out.B = steps, envs
        out.obs = {k: v[index] for k, v in self.obs.items()}
        for name in self._STEP_FIELDS:
            setattr(out, name, getattr(self, name)[index])
        return out

    def truncated(self, steps: int) -> RolloutStorage:
        """The first ``steps`` steps (a DD-PPO worker preempted before ``T``), as views."""
        if not 1 <= steps <= self.T:
            raise ValueError(f"steps={steps} outside 1..{self.T}")
        return self if steps == self.T else self._view((slice(0, steps),), steps, self.B)

    def select(self, lanes: slice) -> RolloutStorage:
        """The envs ``lanes`` only (views): one worker's share of a rollout."""
        return self._view((slice(None), lanes), self.T, len(range(self.B)[lanes]))

    def insert_observation(self, t: int, obs: Mapping[str, Any], prev_action: Tensor,
                           starts: Tensor, progress: np.ndarray, goal_sensor: np.ndarray,
                           lanes: slice = slice(None)) -> None:
        """Step ``t`` of the envs ``lanes`` (all by default; an env group's slice)."""
        o = batch_observations(obs)
        for key in o:  # OBS_KEYS, and the frozen graph features when the loop computed them
            if key not in self.obs:  # allocated on first use: shapes come from the env
                shape = (self.T, self.B, *o[key].shape[1:])
                self.obs[key] = torch.zeros(shape, dtype=o[key].dtype,
                                            pin_memory=self.pin_memory)
            self.obs[key][t, lanes] = o[key]
        self.prev_action[t, lanes] = prev_action.cpu()
        self.starts[t, lanes] = starts.cpu()
        self.progress[t, lanes] = torch.as_tensor(np.asarray(progress, dtype=np.float32))
        self.goal_sensor[t, lanes] = torch.as_tensor(np.asarray(goal_sensor, dtype=np.float32))

    def insert_step(self, t: int, action: Tensor, logprob: Tensor, value: Tensor,
                    reward: np.ndarray, done: np.ndarray, lanes: slice = slice(None)) -> None:
        self.actions[t, lanes] = action.cpu()
        self.logprobs[t, lanes] = logprob.cpu()
        self.values[t, lanes] = value.cpu()
        self.rewards[t, lanes] = torch.as_tensor(np.asarray(reward, dtype=np.float32))
        self.dones[t, lanes] = torch.as_tensor(np.asarray(done, dtype=bool))

    def batch(self, device: torch.device | str = "cpu") -> dict[str, Tensor]:
        """The rollout as the agent's (B, T, ...) batch: every step valid, lanes continue the
        state the rollout started from, ``episode_start`` where an env had just reset."""
        # pinned buffers: asynchronous copies (the transpose is a view: it stays pinned)
        out = {k: v.transpose(0, 1).to(device, non_blocking=self.pin_memory)
               for k, v in self.obs.items()}
        ones = torch.ones(self.B, self.T, dtype=torch.bool, device=device)
        out.update(mask=ones, episode_start=self.starts.T.to(device), continues=ones[:, 0],
                   prev_action=self.prev_action.T.to(device))
        return out


def compute_gae(rewards: Tensor, values: Tensor, dones: Tensor, next_value: Tensor,
                gamma: float, lam: float) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation over (T, B) buffers; ``dones[t]``: the episode ended
    after step t (no bootstrap across it; time-limit truncations are treated as terminal, as
    CleanRL does). Returns ``(advantages, returns)``."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        nonterminal = (~dones[t]).float()
        nxt = next_value if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * nxt * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values
