"""The terms of the PPO objective (Schulman et al. 2017), as CleanRL's ``ppo.py`` computes them.

Every function is a mean over the (lane, step) elements it is given; the loop in
:mod:`tsgm.rl.ppo` calls :func:`ppo_loss` once per minibatch. They are separate functions so
that each term is tested against hand-computed numbers (``tests/test_objectives.py``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "PPOLoss",
    "categorical_entropy",
    "clipped_surrogate_loss",
    "normalize_advantages",
    "ppo_loss",
    "value_loss",
]


def normalize_advantages(advantages: Tensor, mean: Tensor | None = None,
                         std: Tensor | None = None) -> Tensor:
    """Zero mean, unit (sample) std over the minibatch; ``mean`` / ``std``: statistics taken
    elsewhere (DD-PPO: over every worker's minibatch)."""
    mean = advantages.mean() if mean is None else mean
    std = advantages.std() if std is None else std
    return (advantages - mean) / (std + 1e-8)


def clipped_surrogate_loss(ratio: Tensor, advantages: Tensor, clip_coef: float) -> Tensor:
    """``-mean(min(r A, clip(r, 1 - eps, 1 + eps) A))``: the clipped surrogate, as a loss.

    With ``A > 0`` the gain stops growing once ``r > 1 + eps``; with ``A < 0`` once
    ``r < 1 - eps`` (the pessimistic bound of the two)."""
    unclipped = ratio * advantages
    clipped = ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef) * advantages
    return -torch.min(unclipped, clipped).mean()


def value_loss(values: Tensor, old_values: Tensor, returns: Tensor,
               clip_coef: float | None) -> Tensor:
    """``0.5 * mean((V - R)^2)``; with ``clip_coef`` the pessimistic max of that and the error
    of ``V_old + clip(V - V_old, -eps, eps)`` (PPO2's value clipping)."""
    error = (values - returns) ** 2
    if clip_coef is None:
        return 0.5 * error.mean()
    clipped = old_values + (values - old_values).clamp(-clip_coef, clip_coef)
    return 0.5 * torch.max(error, (clipped - returns) ** 2).mean()


def categorical_entropy(log_probs: Tensor) -> Tensor:
    """Mean entropy ``-sum_a p(a) log p(a)`` of the distributions of ``log_probs`` (..., A)."""
    return -(log_probs.exp() * log_probs).sum(-1).mean()


class PPOLoss(NamedTuple):
    loss: Tensor  #: what is minimised
    policy: Tensor
    value: Tensor
    entropy: Tensor
    aux: Tensor


def ppo_loss(*, ratio: Tensor, advantages: Tensor, log_probs: Tensor, values: Tensor,
             old_values: Tensor, returns: Tensor, aux: Tensor, clip_coef: float,
             clip_vloss: bool, vf_coef: float, ent_coef: float, aux_coef: float) -> PPOLoss:
    """``L = L_clip + vf_coef * L_V - ent_coef * H + aux_coef * L_aux``: the entropy is a
    bonus (it is subtracted), every other term is minimised. ``log_probs`` are the policy's
    (..., A) log-probabilities over all actions, ``aux`` the auxiliary loss already reduced."""
    policy = clipped_surrogate_loss(ratio, advantages, clip_coef)
    value = value_loss(values, old_values, returns, clip_coef if clip_vloss else None)
    entropy = categorical_entropy(log_probs)
    loss = policy + vf_coef * value - ent_coef * entropy + aux_coef * aux
    return PPOLoss(loss, policy, value, entropy, aux)
