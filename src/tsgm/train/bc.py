"""``tsgm-train``: behaviour cloning of the TSGM agent (or a baseline) on oracle trajectories.

Paper Section 3.6 / Appendix A: the agent imitates the oracle with
``L_bc = L_act + lambda * L_aux``; ``L_act`` is the NLL of the oracle action (``ignore_index``
-100 on padding), ``L_aux`` the L2 losses of the progress monitor and the goal sensor (masked
means over real steps). Data: windows of T steps from ``tsgm-collect`` shards
(:mod:`tsgm.data.dataset`), served in *lanes* (:class:`EpisodeLaneBatchSampler`): each batch
slot plays whole episodes, so the recurrent state **and the graph memory** are carried from one
window to the next (``continues``) and the gradient is truncated at window boundaries
(stateful truncated BPTT). The graph is built step by step inside ``training_step`` with the
frozen encoders (no gradient) by the agent's own :meth:`~tsgm.models.agent.TSGMAgent.
build_memory` - the code path PPO and evaluation use.

Checkpoints (``<run dir>/checkpoints``): ``step<N>.ckpt`` every ``checkpoint.every_n_steps``,
``last.ckpt`` at the end and, with validation data, ``best.ckpt`` at the lowest validation
loss (``metrics.json``: ``checkpoint``, ``best_checkpoint``). Each holds, besides weights,
optimizer and loop state, the lanes'
recurrent and graph states and the position in the epoch's batch order, so ``ckpt_path=...``
continues a killed run *exactly* where the checkpoint was taken: same next batch, same carried
state, same global step (tested: a resumed run reproduces the uninterrupted run's losses).

A non-finite loss (or gradient norm) raises :class:`NonFiniteLossError` before any weight is
touched: the run stops with a message naming the step and the loss terms, ``metrics.json``
records ``status: non_finite_loss`` and the last good checkpoint, and no later checkpoint is
written. ``debug_nan_at_step=k`` injects a NaN loss at global step k (a test hook).

``metrics.json``: train figures over the last ``final_fraction`` of steps (loss, action
accuracy, per-action accuracy, progress MAE, goal-sensor accuracy, graph sizes), the loss at
the start, validation figures when ``data.val_fraction > 0`` (a full validation pass after
training; ``trainer.val_check_interval`` adds periodic ones), throughput, checkpoint path.

``data.cache_features``: after the descriptor fit, the frozen graph features of every shard are
written once into ``<data_dir>/features/<encoder hash>/`` (:func:`tsgm.data.features.
cache_features`; a later run, or a resume, with the same encoders reuses them) and the loaders
join them into the batches, so ``build_memory`` reads them instead of running the encoders.

With no ``data_dir`` (``preset=smoke``) the stage first collects the tiny collection of
``conf/preset/collect/smoke.yaml`` (2 easy episodes) into ``<run dir>/data``.
"""

from __future__ import annotations

import copy
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning.pytorch as L
import numpy as np
import torch
import torch.nn.functional as F
from hydra.core.hydra_config import HydraConfig
from lightning_utilities.core.apply_func import apply_to_collection
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torch.utils.data import DataLoader

from tsgm.config import CONF_DIR, plain_config, run_dir, stage_main
from tsgm.data.dataset import (
    IGNORE_ACTION,
    Augment,
    EpisodeLaneBatchSampler,
    TrajectoryDataModule,
    collate_windows,
    house_split,
)
from tsgm.data.features import cache_features
from tsgm.models.agent import AgentOutput, AgentState, GraphEncoders, TSGMAgent
from tsgm.models.checkpoint import build_agent, model_kwargs
from tsgm.models.graph_encoders import fit_on_shards
from tsgm.sim.actions import ACTION_NAMES, NUM_ACTIONS, Action
from tsgm.train.blind import episode_actions, previous_action_ngram
from tsgm.train.common import (
    NonFiniteLossError,
    all_cores,
    build_trainer,
    close_logger,
    configure_adamw,
    flatten,
    newest_checkpoint,
    quiet_lightning,
    resolve_checkpoint,
)
from tsgm.train.schema import TrainConfig
from tsgm.train.selection import SuccessSelection, TimeFittedSchedule

__all__ = [
    "BCDataModule",
    "BCModule",
    "NonFiniteLossError",
    "bc_losses",
    "main",
    "run",
]

CKPT_KEY = "tsgm_bc"
ACTION_KEYS = tuple(n.lower() for n in ACTION_NAMES)  # stop, move_forward, turn_left, turn_right


# ------------------------------------------------------------------------------- losses, metrics


def action_weights(batch: dict[str, Tensor], inflection_weight: float = 1.0,
                   stop_weight: float = 1.0) -> Tensor:
    """Per-step weights of the action loss (B, T): ``inflection_weight`` at inflection steps
    (the label changes, ``batch["inflection"]``; Wijmans et al. 2019 use 1 / p(inflection)),
    times ``stop_weight`` where the label is STOP; 1 elsewhere (both 1: the plain mean)."""
    w = torch.ones_like(batch["action"], dtype=torch.float32)
    if inflection_weight != 1.0:
        w = torch.where(batch["inflection"].bool(), w * float(inflection_weight), w)
    if stop_weight != 1.0:
        w = torch.where(batch["action"] == int(Action.STOP), w * float(stop_weight), w)
    return w


def direction_losses(out: AgentOutput, batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """The goal-relative heads' losses over the real steps: cross-entropy of the goal and the
    path direction bins (steps labelled -100, near their target, left out) and smooth L1
    between log(1 + d^) and log(1 + d), d the geodesic distance to the goal."""
    real = batch["mask"].bool()
    n = real.sum().clamp(min=1)
    out_terms = {}
    for key in ("goal_direction", "path_direction"):
        logits = getattr(out, key)
        target = batch[key].masked_fill(~real, IGNORE_ACTION)
        if bool((target != IGNORE_ACTION).any()):
            out_terms[f"loss_{key}"] = F.cross_entropy(
                logits.flatten(0, 1).float(), target.flatten(), ignore_index=IGNORE_ACTION)
        else:
            out_terms[f"loss_{key}"] = logits.sum() * 0.0
    err = F.smooth_l1_loss(torch.log1p(out.distance.float()),
                           torch.log1p(batch["distance_to_goal"].float().clamp(min=0)),
                           reduction="none")
    out_terms["loss_distance"] = torch.where(real, err, 0.0).sum() / n
    return out_terms


def attention_targets(node_positions: Tensor, node_mask: Tensor, targets: Tensor,
                      radius: float | None = None) -> Tensor:
    """Per step, the memory slot an attention should read: an index into ``[null, node 0, ...,
    node n-1]`` (the null slot first, as :class:`~tsgm.models.attention.MemoryAttention`
    prepends it). ``1 + i`` for the existing node ``i`` created closest to ``targets`` (B, T, 2)
    (``node_positions`` (B, T, n, 2), ``node_mask`` (B, T, n)); 0, the null slot, where no node
    exists or, with a ``radius`` (m), where the closest is farther than it."""
    d = torch.linalg.vector_norm(node_positions.float() - targets.float()[..., None, :], dim=-1)
    d = d.masked_fill(~node_mask.bool(), float("inf"))
    closest, idx = d.min(-1)
    near = torch.isfinite(closest)
    if radius is not None:
        near &= closest <= radius
    return torch.where(near, idx + 1, 0)


def with_null_slot(weights: Tensor) -> Tensor:
    """Attention ``weights`` (..., n; the null slot left out) as (..., 1 + n) slot weights with
    the null slot first, holding ``1 - sum``."""
    w = weights.float()
    return torch.cat([(1.0 - w.sum(-1, keepdim=True)).clamp(min=0.0), w], -1)


def attention_nll(weights: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Mean over the ``valid`` (B, T) steps of -log of the attention ``weights`` (B, T, n, the
    null slot left out, so it holds ``1 - sum``) on the ``target`` slot of
    :func:`attention_targets`."""
    p = with_null_slot(weights)
    nll = -torch.log(p.gather(-1, target[..., None]).squeeze(-1).clamp(min=1e-6))
    return torch.where(valid, nll, 0.0).sum() / valid.sum().clamp(min=1)


def attention_labels(out: AgentOutput, batch: dict[str, Tensor], goal_radius: float
                     ) -> dict[str, tuple[Tensor, Tensor]]:
    """``{"attention": (target, valid), "goal_attention": (target, valid)}`` (B, T) each: the
    current observation's query should read the node created closest to the agent (steps with
    a node), the goal's query the node closest to the goal within ``goal_radius``, else its
    null slot (every real step). Labels from the stored poses, which no input carries."""
    real = batch["mask"].bool()
    here = attention_targets(out.node_positions, out.node_mask, batch["position"])
    goal = batch["goal_position"][:, None].expand_as(batch["position"])
    there = attention_targets(out.node_positions, out.node_mask, goal, goal_radius)
    return {"attention": (here, real & out.node_mask.any(-1)), "goal_attention": (there, real)}


def bc_losses(out: AgentOutput, batch: dict[str, Tensor], aux_weight: float,
              inflection_weight: float = 1.0, stop_weight: float = 1.0,
              direction_weight: float = 0.0, attention_weight: float = 0.0,
              goal_attention_weight: float = 0.0,
              labels: dict[str, tuple[Tensor, Tensor]] | None = None) -> dict[str, Tensor]:
    """``loss = L_act + aux_weight * (MSE(p^, p*) + MSE(s^, s*))`` over the real steps
    (``batch["mask"]``): whatever the padded steps hold, outputs or targets, the loss is that
    of the batch without them. ``L_act`` is the weighted mean of the steps' NLL,
    ``sum(w NLL) / sum(w)`` with :func:`action_weights` (the plain mean when both weights
    are 1), as in Habitat-Web's inflection-weighted imitation loss. With goal-relative heads
    ``direction_weight`` times the sum of :func:`direction_losses` is added, and with a graph
    ``attention_weight`` / ``goal_attention_weight`` times the :func:`attention_nll` of the two
    queries' attention against their :func:`attention_labels` (``labels``)."""
    real = batch["mask"].bool()
    mask = real.to(out.progress.dtype)
    n = mask.sum().clamp(min=1.0)
    target = batch["action"].masked_fill(~real, IGNORE_ACTION)
    if bool((target != IGNORE_ACTION).any()):
        nll = F.cross_entropy(out.logits.flatten(0, 1).float(), target.flatten(),
                              ignore_index=IGNORE_ACTION, reduction="none")
        w = (action_weights(batch, inflection_weight, stop_weight).flatten()
             * real.flatten().float())
        action = (w * nll).sum() / w.sum().clamp(min=1e-12)
    else:
        action = out.logits.sum() * 0.0  # an all-padding batch: zero, still a graph node
    # the error selected before squaring, not multiplied by the mask: junk in a padded step
    # may be inf or nan (0 * nan is nan, in the loss and in its gradient)
    progress = (torch.where(real, out.progress.float() - batch["progress"], 0.0) ** 2).sum() / n
    goal = (torch.where(real, out.goal_sensor.float() - batch["goal_sensor"], 0.0) ** 2).sum() / n
    losses = {"loss": action + aux_weight * (progress + goal), "loss_action": action,
              "loss_progress": progress, "loss_goal_sensor": goal}
    if out.goal_direction is not None and direction_weight > 0:
        terms = direction_losses(out, batch)
        losses["loss"] = losses["loss"] + direction_weight * sum(terms.values())
        losses.update(terms)
    if out.node_mask is not None and (attention_weight > 0 or goal_attention_weight > 0):
        if labels is None:
            raise ValueError("the attention losses need the attention_labels of the batch")
        for key, weight, weights in (("attention", attention_weight, out.image_attention),
                                     ("goal_attention", goal_attention_weight,
                                      out.goal_attention)):
            if weight > 0:
                losses[f"loss_{key}"] = attention_nll(weights, *labels[key])
                losses["loss"] = losses["loss"] + weight * losses[f"loss_{key}"]
    return losses


def drop_previous_actions(prev_action: Tensor, p: float, generator: torch.Generator | None
                          = None) -> Tensor:
    """``prev_action`` with each step's entry replaced, with probability ``p``, by -1 (the
    "no previous action" input of an episode's first step): the policy cannot lean on the
    previous action alone (training only)."""
    if p <= 0:
        return prev_action
    drop = torch.rand(prev_action.shape, generator=generator,
                      device=prev_action.device) < p
    return prev_action.masked_fill(drop, -1)


@torch.no_grad()
def step_counts(out: AgentOutput, batch: dict[str, Tensor],
                labels: dict[str, tuple[Tensor, Tensor]] | None = None) -> dict[str, Any]:
    """Counts and sums for the accuracy / error figures of one batch (python numbers); the
    attention figures where the batch's :func:`attention_labels` are given (``labels``)."""
    mask = batch["mask"].bool()
    act = batch["action"]
    pred = out.logits.argmax(-1)
    per_total = [int(((act == a) & mask).sum()) for a in range(NUM_ACTIONS)]
    per_correct = [int(((act == a) & mask & (pred == a)).sum()) for a in range(NUM_ACTIONS)]
    infl = mask & batch["inflection"].bool() if "inflection" in batch else None
    stop = int(Action.STOP)
    counts: dict[str, Any] = {
        "n": int(mask.sum()),
        "correct": int(((pred == act) & mask).sum()),
        "stop_predicted": int(((pred == stop) & mask).sum()),
        "stop_true_positive": int(((pred == stop) & (act == stop) & mask).sum()),
        "per_action_total": per_total,
        "per_action_correct": per_correct,
        "progress_abs_err": float(((out.progress.float() - batch["progress"]).abs()[mask]).sum()),
        "goal_correct": int((((out.goal_sensor > 0.5).float() == batch["goal_sensor"])
                             & mask).sum()),
    }
    if out.goal_direction is not None and "goal_direction" in batch:
        for key in ("goal_direction", "path_direction"):
            target = batch[key]
            labelled = mask & (target >= 0)
            counts[f"{key}_total"] = int(labelled.sum())
            counts[f"{key}_correct"] = int(((getattr(out, key).argmax(-1) == target)
                                            & labelled).sum())
            counts[f"{key}_histogram"] = torch.bincount(
                target[labelled], minlength=getattr(out, key).shape[-1]).tolist()
        counts["distance_abs_err"] = float((out.distance.float()
                                            - batch["distance_to_goal"]).abs()[mask].sum())
    if labels is not None:
        target, valid = labels["attention"]  # the paper's measure: the top node, null aside
        counts["attention_total"] = int(valid.sum())
        counts["attention_correct"] = int(((out.image_attention.argmax(-1) + 1 == target)
                                           & valid).sum())
        newest = out.node_mask.sum(-1)  # slot count = 1 + the last (newest) node's index
        counts["attention_newest"] = int(((newest == target) & valid).sum())
        target, valid = labels["goal_attention"]
        slots = with_null_slot(out.goal_attention)
        counts["goal_attention_total"] = int(valid.sum())
        counts["goal_attention_correct"] = int(((slots.argmax(-1) == target) & valid).sum())
        counts["goal_attention_null"] = int(((target == 0) & valid).sum())
    if infl is not None:
        counts["inflection_total"] = int(infl.sum())
        counts["inflection_correct"] = int(((pred == act) & infl).sum())
    if out.num_image_nodes is not None:
        last = (mask.long().sum(1) - 1).clamp(min=0)[:, None]  # last real step of each lane
        lanes = mask.any(1)
        if bool(lanes.any()):
            counts["image_nodes"] = float(out.num_image_nodes.gather(1, last)[lanes].float()
                                          .mean())
            counts["object_nodes"] = float(out.num_object_nodes.gather(1, last)[lanes].float()
                                           .mean())
    return counts


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Accuracy / error figures over a list of :func:`step_counts` records (with losses)."""
    if not records:
        return {}
    n = sum(r["n"] for r in records)
    tot = np.sum([r["per_action_total"] for r in records], 0)
    cor = np.sum([r["per_action_correct"] for r in records], 0)
    out: dict[str, Any] = {
        "steps": len(records),
        "samples": n,
        "action_accuracy": sum(r["correct"] for r in records) / max(n, 1),
        "per_action_accuracy": {ACTION_KEYS[a]: (float(cor[a] / tot[a]) if tot[a] else None)
                                for a in range(NUM_ACTIONS)},
        "action_frequency": {ACTION_KEYS[a]: float(tot[a] / max(n, 1))
                             for a in range(NUM_ACTIONS)},
        "progress_mae": sum(r["progress_abs_err"] for r in records) / max(n, 1),
        "goal_sensor_accuracy": sum(r["goal_correct"] for r in records) / max(n, 1),
    }
    # STOP as a detection: precision over the steps predicted STOP, recall over the STOP labels
    stop_tp = sum(r.get("stop_true_positive", 0) for r in records)
    stop_pred = sum(r.get("stop_predicted", 0) for r in records)
    stop_true = int(tot[int(Action.STOP)])
    out["stop_precision"] = stop_tp / stop_pred if stop_pred else None
    out["stop_recall"] = stop_tp / stop_true if stop_true else None
    infl = sum(r.get("inflection_total", 0) for r in records)
    if infl:  # where the oracle changes action: the previous action does not predict these
        out["inflection_accuracy"] = sum(r["inflection_correct"] for r in records) / infl
        out["inflection_fraction"] = infl / max(n, 1)
    for key in ("goal_direction", "path_direction"):
        total = sum(r.get(f"{key}_total", 0) for r in records)
        if total:  # beside it, the trivial baseline: always the most frequent bin
            hist = np.sum([r[f"{key}_histogram"] for r in records if f"{key}_histogram" in r], 0)
            out[f"{key}_accuracy"] = sum(r[f"{key}_correct"] for r in records) / total
            out[f"{key}_majority"] = float(hist.max() / total)
    total = sum(r.get("attention_total", 0) for r in records)
    if total:  # the top-attention node is the closest; beside it the newest node
        out["attention_accuracy"] = sum(r["attention_correct"] for r in records) / total
        out["attention_newest_baseline"] = sum(r["attention_newest"] for r in records) / total
    total = sum(r.get("goal_attention_total", 0) for r in records)
    if total:  # the goal query's top slot; beside it the share of null labels (always null)
        out["goal_attention_accuracy"] = (sum(r["goal_attention_correct"] for r in records)
                                          / total)
        out["goal_attention_null_baseline"] = (sum(r["goal_attention_null"] for r in records)
                                               / total)
    if any("distance_abs_err" in r for r in records):
        out["distance_mae"] = sum(r.get("distance_abs_err", 0.0) for r in records) / max(n, 1)
    for key in ("loss", "loss_action", "loss_progress", "loss_goal_sensor", "loss_goal_direction",
                "loss_path_direction", "loss_distance", "loss_attention", "loss_goal_attention"):
        if key in records[0]:
            w = [r["n"] for r in records]
            out[key] = float(np.average([r[key] for r in records], weights=w)) if n else None
    for key in ("image_nodes", "object_nodes"):
        vals = [r[key] for r in records if key in r]
        if vals:
            out[f"mean_{key}"] = float(np.mean(vals))
    return out


# ------------------------------------------------------------------------------- resumable data


@dataclass
class LaneProgress:
    """Batches of the current epoch consumed by ``training_step`` (shared by module and loader:
    the loader's state at a checkpoint is what the module has trained on, not what workers
    prefetched)."""

    epoch: int = 0
    consumed: int = 0


class ResumableLaneSampler(EpisodeLaneBatchSampler):
    """:class:`EpisodeLaneBatchSampler` that can start an epoch after its first ``k`` batches
    (a resumed run). ``len`` stays the whole epoch: Lightning counts the batches it has done."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._skip: tuple[int, int] | None = None

    def resume(self, epoch: int, consumed: int) -> None:
        self.set_epoch(epoch)
        self._skip = (int(epoch), int(consumed))

    def __iter__(self):
        batches = self.batches()
        start = self._skip[1] if self._skip is not None and self._skip[0] == self.epoch else 0
        self._skip = None
        yield from batches[start:]


class ResumableDataLoader(DataLoader):
    """A DataLoader with Lightning's ``state_dict``/``load_state_dict`` (a stateful loader):
    its state is the shared :class:`LaneProgress`; loading it makes the sampler skip the
    consumed batches of that epoch."""

    def __init__(self, *args: Any, progress: LaneProgress, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.progress = progress

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.progress.epoch, "consumed": self.progress.consumed}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.progress.epoch, self.progress.consumed = int(state["epoch"]), int(state["consumed"])
        self.batch_sampler.resume(self.progress.epoch, self.progress.consumed)


class EncodingCollate:
    """``collate_windows`` plus the frozen graph features of the batch
    (:meth:`GraphEncoders.encode_batch`, the function ``build_memory`` would call): run in the
    DataLoader's workers, the frozen encoders overlap with training on another core."""

    def __init__(self, encoders: GraphEncoders) -> None:
        self.encoders = encoders

    def __call__(self, items: list[dict[str, Tensor]]) -> dict[str, Tensor]:
        batch = collate_windows(items)
        batch.update(self.encoders.encode_batch(batch))
        return batch


class BCDataModule(TrajectoryDataModule):
    """:class:`TrajectoryDataModule` whose loaders are lane loaders with an optional encoding
    collate, the training one resumable mid-epoch."""

    def __init__(self, root: str | Path | list[Path], progress: LaneProgress,
                 collate: Any = collate_windows, augment: Augment | None = None,
                 **kwargs: Any) -> None:
        super().__init__(root, carry_state=True, **kwargs)
        self.progress = progress
        self.collate = collate
        self.augment = augment

    def _rank_world(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        return (0, 1) if trainer is None else (trainer.global_rank, trainer.world_size)

    def train_dataloader(self) -> DataLoader:
        self.setup()
        rank, world = self._rank_world()
        sampler = ResumableLaneSampler(self.train_set, self.batch_size, shuffle=True,
                                       seed=self.seed, rank=rank, world_size=world,
                                       augment=self.augment)
        return ResumableDataLoader(
            self.train_set, batch_sampler=sampler, collate_fn=self.collate,
            num_workers=self.num_workers, pin_memory=self.pin_memory,
            persistent_workers=self.num_workers > 0, progress=self.progress)

    def val_dataloader(self) -> DataLoader | list:
        self.setup()
        if self.val_set is None:
            return []
        rank, world = self._rank_world()
        sampler = EpisodeLaneBatchSampler(self.val_set, self.batch_size, shuffle=False,
                                          seed=self.seed, rank=rank, world_size=world)
        return DataLoader(self.val_set, batch_sampler=sampler, collate_fn=self.collate,
                          num_workers=self.num_workers, pin_memory=self.pin_memory,
                          persistent_workers=self.num_workers > 0)


# ------------------------------------------------------------------------------- the module


class BCModule(L.LightningModule):
    """Behaviour cloning with lane-carried state; see the module docstring.

    Args: ``model`` (the model config as plain values), ``loss`` / ``optim`` (dicts of the
    schema's fields), ``graph_encoder_arch`` (recorded so a checkpoint rebuilds the frozen
    encoders without their files), ``debug_nan_at_step``; ``agent``: a ready agent (default:
    built from ``model``)."""

    def __init__(
        self,
        model: dict[str, Any],
        loss: dict[str, Any],
        optim: dict[str, Any],
        graph_encoder_arch: dict[str, Any] | None = None,
        debug_nan_at_step: int | None = None,
        final_fraction: float = 0.1,
        agent: TSGMAgent | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["agent"])
        self.final_fraction = float(final_fraction)
        self.agent = agent if agent is not None else build_agent(model, graph_encoder_arch)
        self.aux_weight = float(loss["aux_weight"])
        self.inflection_weight = float(loss.get("inflection_weight", 1.0))
        self.stop_weight = float(loss.get("stop_weight", 1.0))
        self.prev_action_dropout = float(loss.get("prev_action_dropout", 0.0))
        self.direction_weight = float(loss.get("direction_weight", 0.0))
        self.attention_weight = float(loss.get("attention_weight", 0.0))
        self.goal_attention_weight = float(loss.get("goal_attention_weight", 0.0))
        self.goal_attention_radius = float(loss.get("goal_attention_radius", 2.0))
        for key in ("attention_weight", "goal_attention_weight"):
            if getattr(self, key) < 0:
                raise ValueError(f"loss.{key} must be >= 0 (0 = off), got {getattr(self, key)}")
            if getattr(self, key) > 0 and not self.agent.has_graph:
                raise ValueError(f"loss.{key}={getattr(self, key)} supervises the memory "
                                 f"attention, and this agent has no memory graph "
                                 f"(model.memory.type=none): set it to 0")
        if not self.goal_attention_radius > 0:
            raise ValueError(f"loss.goal_attention_radius must be > 0 (metres), got "
                             f"{self.goal_attention_radius}")
        heads = self.agent.policy.direction_bins > 0
        if heads != (self.direction_weight > 0):  # heads nothing trains, or a weight on nothing
            raise ValueError(
                f"loss.direction_weight={self.direction_weight} with model.policy.direction_bins="
                f"{self.agent.policy.direction_bins}: the goal-relative heads need a weight > 0, "
                f"and a weight > 0 needs the heads (direction_bins >= 2)")
        for key in ("inflection_weight", "stop_weight"):
            if not getattr(self, key) > 0:
                raise ValueError(f"loss.{key} must be > 0 (1 = off), got {getattr(self, key)}")
        if not 0.0 <= self.prev_action_dropout < 1.0:
            raise ValueError(f"loss.prev_action_dropout must be in [0, 1), got "
                             f"{self.prev_action_dropout}")
        self.optim_cfg = dict(optim)
        #: the LR schedule's length, fitted to the time cap (optim.fit_to_time) or None: fixed
        self.time_schedule: TimeFittedSchedule | None = None
        self.debug_nan_at_step = debug_nan_at_step
        self.progress = LaneProgress()
        # per-step records for metrics.json: the first and the last `_keep` steps only (a long
        # run would otherwise carry its whole history in every checkpoint); totals over all
        self.history: list[dict[str, Any]] = []
        self.totals = {"steps": 0, "samples": 0, "seconds": 0.0, "memory_seconds": 0.0}
        self.episodes_seen: set[int] = set()  # this rank's training episodes (this run)
        self._keep = 1000
        self._lanes: AgentState | None = None
        self._pending_lanes: dict[str, Any] | None = None
        self._val_lanes: AgentState | None = None
        self._val_records: list[dict[str, Any]] = []
        self.val_summary: dict[str, Any] = {}
        self._t_start: float | None = None

    # -- training ------------------------------------------------------------------------------

    def on_train_epoch_start(self) -> None:
        if self.progress.epoch != self.current_epoch:  # a new epoch (not a resumed one)
            self.progress.epoch, self.progress.consumed = self.current_epoch, 0
        # Lightning 2.6 calls set_epoch only on loader.sampler and batch_sampler.sampler, never
        # on a batch sampler itself: without this the lane order would repeat every epoch.
        # (Epochs after the first create their loader iterator after this hook.)
        sampler = getattr(self.trainer.train_dataloader, "batch_sampler", None)
        if hasattr(sampler, "set_epoch"):
            sampler.set_epoch(self.current_epoch)

    def on_train_start(self) -> None:
        steps = int(self.trainer.max_steps)
        if steps > 0:
            self._keep = min(5000, max(100, math.ceil(self.final_fraction * steps)))
        if self.time_schedule is not None:
            self.time_schedule.start(self.global_step)

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        self._t_start = time.perf_counter()

    def _lane_state(self, batch_size: int) -> AgentState:
        if self._pending_lanes is not None:  # resumed: the lanes as the checkpoint left them
            self._lanes = AgentState.from_state_dict(self._pending_lanes, self.device)
            self._pending_lanes = None
        if self._lanes is None or self._lanes.prev_action.shape[0] != batch_size:
            self._lanes = self.agent.initial_state(batch_size)
        return self._lanes

    def _losses_and_counts(self, out: AgentOutput, batch: dict[str, Tensor]
                           ) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """The step's losses and its figures, from one computation of the attention labels
        (where the agent has a graph and the batch has poses)."""
        labels = None
        if out.node_mask is not None and "goal_position" in batch and "position" in batch:
            with torch.no_grad():
                labels = attention_labels(out, batch, self.goal_attention_radius)
        losses = bc_losses(out, batch, self.aux_weight, self.inflection_weight,
                           self.stop_weight, self.direction_weight, self.attention_weight,
                           self.goal_attention_weight, labels)
        return losses, step_counts(out, batch, labels=labels)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        self.progress.consumed += 1
        state = self._lane_state(batch["mask"].shape[0])
        t0 = time.perf_counter()
        mem = self.agent.build_memory(batch, state)  # frozen encoders + graph, no gradient
        t1 = time.perf_counter()
        seen = {**batch, "prev_action": drop_previous_actions(batch["prev_action"],
                                                              self.prev_action_dropout)}
        out, state = self.agent.forward_memory(seen, mem, state)
        self._lanes = state.detach()  # truncated BPTT: the state crosses, the gradient doesn't
        losses, counts = self._losses_and_counts(out, batch)
        if self.debug_nan_at_step is not None and self.global_step == self.debug_nan_at_step:
            losses["loss"] = losses["loss"] * float("nan")
        finite = torch.isfinite(losses["loss"].detach()).float()
        if self.trainer.world_size > 1:  # every rank stops together (none waits in a collective)
            finite = self.trainer.strategy.reduce(finite, reduce_op="min")
        if not bool(finite):
            terms = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in losses.items())
            raise NonFiniteLossError(
                f"non-finite loss at global step {self.global_step} ({terms} on rank "
                f"{self.global_rank}); stopping before "
                f"the update. The last good checkpoint is the newest in the checkpoint "
                f"directory (resume from it with ckpt_path=...)"
            )
        n = max(counts["n"], 1)
        keys = batch["episode_key"]
        self.episodes_seen.update(int(k) for k in keys[keys >= 0].tolist())
        record = {**counts, **{k: float(v.detach()) for k, v in losses.items()},
                  "step": int(self.global_step), "epoch": int(self.current_epoch),
                  "episodes": batch["episode_key"].tolist(), "memory_seconds": t1 - t0,
                  "model_seconds": time.perf_counter() - t1}
        if self.trainer.world_size > 1:  # the loss DDP's averaged gradient descends: all ranks'
            record["loss_rank"] = record["loss"]
            record["loss"] = float(self.trainer.strategy.reduce(losses["loss"].detach(),
                                                                reduce_op="mean"))
        self.history.append(record)
        if len(self.history) > 2 * self._keep:
            del self.history[self._keep]  # keep the first and the last `_keep` records
        self.totals["steps"] += 1
        self.totals["samples"] += counts["n"]
        self.log("train/loss", losses["loss"], prog_bar=True, batch_size=n,
                 sync_dist=self.trainer.world_size > 1)
        for k in ("loss_action", "loss_progress", "loss_goal_sensor", "loss_goal_direction",
                  "loss_path_direction", "loss_distance", "loss_attention", "loss_goal_attention"):
            if k in losses:
                self.log(f"train/{k}", losses[k], batch_size=n)
        self.log("train/action_accuracy", counts["correct"] / n, prog_bar=True, batch_size=n)
        for a in range(NUM_ACTIONS):
            if counts["per_action_total"][a]:
                self.log(f"train/accuracy_{ACTION_KEYS[a]}",
                         counts["per_action_correct"][a] / counts["per_action_total"][a],
                         batch_size=counts["per_action_total"][a])
        self.log("train/progress_mae", counts["progress_abs_err"] / n, batch_size=n)
        self.log("train/goal_sensor_accuracy", counts["goal_correct"] / n, batch_size=n)
        if "image_nodes" in counts:
            self.log("graph/image_nodes", counts["image_nodes"])
            self.log("graph/object_nodes", counts["object_nodes"])
        self.log("perf/memory_seconds", t1 - t0)
        return losses["loss"]

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        grads = [p.grad for p in self.parameters() if p.grad is not None]
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        if not bool(torch.isfinite(norm)):
            raise NonFiniteLossError(
                f"non-finite gradient norm at global step {self.global_step}; stopping before "
                f"the update (the last good checkpoint is the newest in the checkpoint directory)"
            )
        self.log("train/grad_norm", norm)

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        step = int(self.global_step)
        warm = max(20, int(self.optim_cfg["warmup_steps"]))
        if self.time_schedule is not None and (step == warm or step > warm and step % 50 == 0):
            self.time_schedule.refit(self.trainer)  # the step rate so far, evaluations included
        if self._t_start is not None and self.history:
            seconds = time.perf_counter() - self._t_start
            self.history[-1]["seconds"] = seconds
            self.totals["seconds"] += seconds
            self.totals["memory_seconds"] += self.history[-1]["memory_seconds"]
            self.log("perf/samples_per_second", self.history[-1]["n"] / max(seconds, 1e-9))

    # -- validation ----------------------------------------------------------------------------

    def on_validation_epoch_start(self) -> None:
        self._val_lanes, self._val_records = None, []

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        out, state = self.agent.forward_sequence(batch, self._val_lanes)
        self._val_lanes = state.detach()
        losses, counts = self._losses_and_counts(out, batch)
        self._val_records.append({**counts, **{k: float(v) for k, v in losses.items()}})
        self.log("val/loss", losses["loss"], batch_size=max(counts["n"], 1), prog_bar=True)

    def on_validation_epoch_end(self) -> None:
        self.val_summary = summarize(self._val_records)
        if self.val_summary:
            self.log("val/action_accuracy", float(self.val_summary["action_accuracy"]))
            self.log("val/progress_mae", float(self.val_summary["progress_mae"]))
            self.log("val/goal_sensor_accuracy", float(self.val_summary["goal_sensor_accuracy"]))
            for key in ("goal_direction_accuracy", "path_direction_accuracy", "distance_mae",
                        "inflection_accuracy", "attention_accuracy", "goal_attention_accuracy"):
                if key in self.val_summary:
                    self.log(f"val/{key}", float(self.val_summary[key]))
            for name, acc in self.val_summary["per_action_accuracy"].items():
                if acc is not None:
                    self.log(f"val/accuracy_{name}", acc)

    # -- checkpoints ---------------------------------------------------------------------------

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Runs on every rank (Lightning dumps everywhere, rank 0 writes): under DDP the lanes
        # of all ranks are gathered (a leading rank dim), each rank plays its own episodes.
        world = self.trainer.world_size
        lanes = None if self._lanes is None else self._lanes.state_dict(device=None)
        if lanes is not None and world > 1:
            lanes = self.all_gather(lanes)
        if lanes is not None:
            lanes = apply_to_collection(lanes, Tensor, lambda t: t.cpu())
        checkpoint[CKPT_KEY] = {"format_version": 1, "world_size": world, "lanes": lanes,
                                "history": self.history, "totals": self.totals,
                                "schedule": None if self.time_schedule is None
                                else self.time_schedule.state_dict()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        saved = checkpoint.get(CKPT_KEY)
        if saved is None:
            return
        self.history = list(saved["history"])
        self.totals = dict(saved.get("totals", self.totals))
        if self.time_schedule is not None and saved.get("schedule"):
            self.time_schedule.load_state_dict(saved["schedule"])
        lanes, saved_world = saved["lanes"], int(saved.get("world_size", 1))
        world = self.trainer.world_size if self._trainer is not None else 1
        if lanes is not None and saved_world > 1:
            if saved_world != world:
                warnings.warn(f"checkpoint taken with {saved_world} processes, resuming with "
                              f"{world}: the lanes start afresh and the batch order differs",
                              stacklevel=2)
                lanes = None
            else:
                rank = self.trainer.global_rank
                lanes = apply_to_collection(lanes, Tensor, lambda t: t[rank])
        self._pending_lanes = lanes

    # -- optimiser -----------------------------------------------------------------------------

    def configure_optimizers(self) -> dict[str, Any]:
        max_steps = int(self.trainer.max_steps)
        fixed = max(1, max_steps if max_steps > 0
                    else int(self.trainer.estimated_stepping_batches))
        # the not-frozen parameters; the time-fitted length (optim.fit_to_time) once measured
        return configure_adamw(self, self.optim_cfg, steps=fixed, total_steps=lambda: (
            fixed if self.time_schedule is None else self.time_schedule.total))


# ------------------------------------------------------------------------------- the stage


def make_tiny_data(out: Path) -> Path:
    """Collect the smoke collection (``conf/preset/collect/smoke.yaml``: 2 easy episodes of a
    training house) into ``out`` with the collect stage's own function; reuse it if complete."""
    from tsgm.data.collect import CollectConfig, run_collection

    preset = OmegaConf.load(Path(CONF_DIR) / "preset" / "collect" / "smoke.yaml")
    cfg = OmegaConf.merge(OmegaConf.structured(CollectConfig), preset,
                          {"out_dir": str(out), "progress": False, "verify": "size"})
    run_collection(cfg)
    return out


def resolve_ckpt_path(path: str | None) -> str | None:
    """A checkpoint file, or the newest ``*.ckpt`` of a directory; errors name the path."""
    p = resolve_checkpoint(path, ".ckpt")
    return None if p is None else str(p)


def run_identity(cfg: DictConfig) -> dict[str, Any]:
    """Group and name of this run for loggers: in a multirun, the group is the override
    dirname (``hydra.job.config.override_dirname.exclude_keys`` leaves the seed out), so the
    seeds of one configuration share a group."""
    try:
        hc = HydraConfig.get()
    except ValueError:  # not under a Hydra app (tests calling run())
        return {"group": None, "name": None, "multirun": False}
    overrides = hc.job.override_dirname or "default"
    return {"group": f"{hc.job.name}/{overrides}", "name": f"{overrides},seed={cfg.seed}",
            "multirun": str(hc.mode) == "RunMode.MULTIRUN", "choices": dict(hc.runtime.choices)}


def bc_trainer(cfg: DictConfig, out: Path, has_val: bool, identity: dict[str, Any]
               ) -> tuple[L.Trainer, Any]:
    """:func:`tsgm.train.common.build_trainer` with BC's callbacks (periodic checkpoints, the
    best checkpoint by navigation or by validation loss), the run's logger group, and the lane
    sampler in charge of DDP sharding (``use_distributed_sampler=False``)."""
    logger_overrides: dict[str, Any] = {}
    if (cfg.get("logger") and identity["group"] and "group" in cfg.logger
            and cfg.logger.group is None):
        logger_overrides = {"group": identity["group"], "name": identity["name"]}
    params = plain_config(cfg)
    params["run"] = {k: v for k, v in identity.items() if k != "choices"}
    callbacks: list[L.Callback] = [L.callbacks.ModelCheckpoint(
        dirpath=str(out / cfg.checkpoint.dirname), filename="step{step:06d}",
        every_n_train_steps=cfg.checkpoint.every_n_steps, save_top_k=cfg.checkpoint.save_top_k,
        auto_insert_metric_name=False, enable_version_counter=False, save_last=False,
    )]
    sel = cfg.get("selection") or {}
    if sel.get("episodes"):  # the best navigation so far: checkpoints/best.ckpt
        callbacks.append(SuccessSelection(
            out / cfg.checkpoint.dirname, sel.every_n_steps, sel.max_episodes,
            episodes=sel.episodes, num_envs=sel.num_envs, vector=sel.vector, seed=sel.seed,
            deterministic=sel.deterministic, stop_threshold=sel.stop_threshold,
            max_steps=sel.max_steps, stop_thresholds=list(sel.stop_thresholds)))
    elif has_val:  # the lowest validation loss so far: checkpoints/best.ckpt
        callbacks.append(L.callbacks.ModelCheckpoint(
            dirpath=str(out / cfg.checkpoint.dirname), filename="best", monitor="val/loss",
            mode="min", save_top_k=1, auto_insert_metric_name=False,
            enable_version_counter=False, save_last=False))
    kwargs: dict[str, Any] = {"use_distributed_sampler": False}
    if not has_val:
        kwargs["limit_val_batches"] = 0
    return build_trainer(cfg, callbacks, logger_overrides, params, **kwargs)


def best_checkpoint(trainer: L.Trainer) -> dict[str, Any]:
    """``best_checkpoint`` (the lowest validation loss seen during training) and its
    ``best_val_loss``; both None without validation data."""
    for cb in trainer.checkpoint_callbacks:
        if cb.monitor == "val/loss" and cb.best_model_path:
            return {"best_checkpoint": cb.best_model_path,
                    "best_val_loss": float(cb.best_model_score)}
    return {"best_checkpoint": None, "best_val_loss": None}


def _quiet() -> None:
    quiet_lightning()
    warnings.filterwarnings("ignore", ".*module\\(s\\) in eval mode.*")  # the frozen encoders
    warnings.filterwarnings("ignore", ".*across ranks is zero.*")  # no validation set
    warnings.filterwarnings("ignore", ".*dirpath has changed.*")  # a resume writes a new run dir
    warnings.filterwarnings("ignore", ".*all_gather is deprecated.*")  # Lightning's DDP gather


def _feature_device(cfg: DictConfig) -> str | None:
    """Where :func:`cache_features` runs the encoders: this process's GPU when training on
    one, else where they are (the CPU)."""
    accelerator = str((cfg.trainer or {}).get("accelerator", "auto"))
    if accelerator in ("gpu", "cuda", "auto") and torch.cuda.is_available():
        return f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    return None


def rank_episodes(trainer: L.Trainer, seen: set[int]) -> dict[str, Any]:
    """How the ranks shared the training episodes (every rank calls it): how many each
    played, and how many more than one rank played (0: the lane sampler's disjoint shards)."""
    per_rank = [sorted(seen)]
    if trainer.world_size > 1:
        import torch.distributed as dist

        per_rank = [None] * trainer.world_size
        dist.all_gather_object(per_rank, sorted(seen))
    counts: dict[int, int] = {}
    for episodes in per_rank:
        for e in episodes:
            counts[e] = counts.get(e, 0) + 1
    return {"world_size": trainer.world_size, "episodes": [len(e) for e in per_rank],
            "shared_episodes": sum(1 for c in counts.values() if c > 1)}


def run(cfg: DictConfig, out: Path) -> dict[str, Any]:
    """The stage: data, agent, training, checkpoints, ``metrics.json`` (returned)."""
    from tsgm.utils import write_metrics

    _quiet()
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    out = Path(out)
    identity = run_identity(cfg)
    threads = cfg.data.cache_threads  # checked here, not after the minutes of descriptor fit
    if threads is not None and int(threads) < 1:
        raise ValueError(f"data.cache_threads={threads}: must be >= 1 (or null: every core)")

    root = (make_tiny_data(out / "data") if cfg.data_dir is None
            else Path(cfg.data_dir).expanduser())
    roots = [root, *(Path(p).expanduser() for p in cfg.extra_data_dirs)]
    for name, r in zip(["data_dir", *(f"extra_data_dirs[{i}]" for i in range(len(roots) - 1))],
                       roots, strict=True):
        if not (r / "manifest.json").is_file():
            raise FileNotFoundError(
                f"{name}={r}: no trajectory collection there (no manifest.json); "
                f"make one with tsgm-collect (e.g. `tsgm-collect preset=cpu` writes "
                f"data/trajectories/small), or run preset=smoke (the tiny smoke data: "
                f"data_dir=null, one house, data.val_fraction=0)"
            )
    ckpt_path = resolve_ckpt_path(cfg.ckpt_path)
    t0 = time.perf_counter()
    agent = build_agent(cfg.model)
    fitted = 0
    if ckpt_path:  # the frozen encoders (a fitted descriptor included) come from the checkpoint
        saved = torch.load(ckpt_path, map_location="cpu", weights_only=True)["state_dict"]
        if agent.graph_encoders is not None:
            prefix = "agent.graph_encoders."
            agent.graph_encoders.load_state_dict(
                {k[len(prefix):]: v for k, v in saved.items() if k.startswith(prefix)})
    else:
        houses, _, trained = house_split(roots, cfg.data.val_fraction, cfg.data.train_fraction)
        fitted = fit_on_shards(agent, root, cfg.model.memory.fit_frames, cfg.seed,  # trained on
                               sorted(set(houses) - set(trained)))
    augment = Augment(**OmegaConf.to_container(cfg.data.augment, resolve=True))
    if augment.active and cfg.data.cache_features and agent.graph_encoders is not None:
        raise ValueError(
            "data.augment is on but data.cache_features=true: the cached frozen features are of "
            "the frames as stored, so augmented frames need them computed live (set "
            "data.cache_features=false, optionally data.encode_in_workers=true)")
    features = None
    feature_s = 0.0
    if cfg.data.cache_features and agent.graph_encoders is not None:
        t1 = time.perf_counter()  # once per encoders: a rerun or a resume only checks the files
        device = _feature_device(cfg)
        chunk = agent.encode_chunk if device is None else 256  # sized for the GPU it runs on
        # nothing else of this run runs yet: num_threads is the training loop's cap
        with all_cores(cfg.data.cache_threads):
            features = [cache_features(r, agent.graph_encoders, chunk=chunk, progress=True,
                                       device=device, verify=cfg.data.verify) for r in roots]
        feature_s = time.perf_counter() - t1
    collate: Any = collate_windows
    if cfg.data.encode_in_workers and agent.graph_encoders is not None and features is None:
        collate = EncodingCollate(copy.deepcopy(agent.graph_encoders).cpu())
    progress = LaneProgress()
    d = cfg.data
    data = BCDataModule(roots, progress, collate=collate, augment=augment, seq_len=d.seq_len,
                        batch_size=d.batch_size, num_workers=d.num_workers,
                        val_fraction=d.val_fraction, train_fraction=d.train_fraction,
                        seed=cfg.seed, verify=d.verify,
                        successful_only=d.successful_only, features_dir=features)
    data.setup()
    module = BCModule(model=model_kwargs(cfg.model),
                      loss=OmegaConf.to_container(cfg.loss, resolve=True),
                      optim=OmegaConf.to_container(cfg.optim, resolve=True),
                      graph_encoder_arch=agent.graph_encoder_arch,
                      debug_nan_at_step=cfg.debug_nan_at_step,
                      final_fraction=cfg.final_fraction, agent=agent)
    module.progress = progress
    setup_s = time.perf_counter() - t0
    trainer, logger = bc_trainer(cfg, out, data.val_set is not None, identity)
    timer = any(isinstance(c, L.callbacks.Timer) for c in trainer.callbacks)
    if cfg.optim.fit_to_time and timer and int(trainer.max_steps) > 0:
        module.time_schedule = TimeFittedSchedule(int(trainer.max_steps))
    selection = next((c for c in trainer.callbacks if isinstance(c, SuccessSelection)), None)
    ckpt_dir = out / cfg.checkpoint.dirname
    base: dict[str, Any] = {
        "experiment": identity.get("choices", {}).get("experiment"),
        "run": {k: v for k, v in identity.items() if k != "choices"},
        "data_dir": str(root), "data_dirs": [str(r) for r in roots],
        "train_episodes": data.train_set.num_episodes,
        "train_steps": data.train_set.num_steps,
        "val_episodes": 0 if data.val_set is None else data.val_set.num_episodes,
        "val_houses": data.val_houses,
        "train_houses": len(data.train_houses),
        "resumed_from": ckpt_path, "descriptor_fit_frames": fitted,
        "features_dir": None if features is None else str(features[0]),
        "features_dirs": None if features is None else [str(f) for f in features],
        "feature_cache_seconds": feature_s,
        "trainable_parameters": sum(p.numel() for p in agent.parameters() if p.requires_grad),
        # what the validation accuracy is worth: the blind baselines on the same episodes
        "val_baselines": None if data.val_set is None else previous_action_ngram(
            episode_actions(data.train_set), episode_actions(data.val_set), n=3),
        "config": plain_config(cfg),
    }
    print(f"tsgm-train: {base['train_episodes']} training episodes ({base['train_steps']} steps), "
          f"{base['val_episodes']} validation episodes, {base['trainable_parameters']:,} "
          f"trainable parameters; checkpoints -> {ckpt_dir}")
    t0 = time.perf_counter()
    try:
        trainer.fit(module, datamodule=data, ckpt_path=ckpt_path)
    except NonFiniteLossError as err:
        last = newest_checkpoint(ckpt_dir, ".ckpt")
        last = None if last is None else str(last)
        if trainer.is_global_zero:
            write_metrics(out, {**base, "status": "non_finite_loss", "message": str(err),
                                "steps": int(trainer.global_step), "last_good_checkpoint": last})
        print(f"tsgm-train stopped: {err}\nlast good checkpoint: {last}")
        raise
    train_s = time.perf_counter() - t0
    final_ckpt = None
    if not trainer.fast_dev_run:
        final_ckpt = str(ckpt_dir / "last.ckpt")
        trainer.save_checkpoint(final_ckpt, weights_only=False)
        if data.val_set is not None:  # the final figures come from a full pass of the final model
            trainer.validate(module, datamodule=data, verbose=False)
    chosen = (best_checkpoint(trainer) if selection is None or final_ckpt is None
              else selection.finish(trainer, module, final_ckpt))
    hist, totals = module.history, module.totals
    k = max(1, min(module._keep, round(totals["steps"] * cfg.final_fraction))) if hist else 0
    seconds = totals["seconds"]
    metrics = {
        **base,
        "status": "completed",
        "steps": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "train": summarize(hist[-k:]) if hist else {},
        "train_first": summarize(hist[:k]) if hist else {},
        "val": module.val_summary,
        "samples_per_second": totals["samples"] / seconds if seconds else None,
        "memory_seconds_fraction": totals["memory_seconds"] / seconds if seconds else None,
        "setup_seconds": setup_s,
        "train_seconds": train_s,
        "checkpoint": final_ckpt,
        "schedule_steps": None if module.time_schedule is None else module.time_schedule.total,
        **chosen,
    }
    metrics["ranks"] = rank_episodes(trainer, module.episodes_seen)  # a collective
    if trainer.is_global_zero:  # one metrics.json (DDP: rank 0's lanes and figures)
        write_metrics(out, metrics)
    if logger is not None:
        flat = {f"final/{k}": float(v) for k, v in flatten(metrics["train"]).items()
                if isinstance(v, (int, float)) and not isinstance(v, bool)}
        logger.log_metrics(flat, step=int(trainer.global_step))
        close_logger(logger)
    tr = metrics["train"]
    if tr and trainer.is_global_zero:
        def fmt(x: float | None) -> str:  # None: the last steps' lanes held no sample
            return "n/a" if x is None else f"{x:.4f}"

        print(f"step {metrics['steps']}: loss {fmt(tr['loss'])} (first "
              f"{fmt(metrics['train_first']['loss'])}), action accuracy "
              f"{tr['action_accuracy']:.3f}, {metrics['samples_per_second'] or 0:.1f} samples/s; "
              f"wrote {out}/metrics.json")
    va, bl = metrics["val"], base["val_baselines"]
    if va and bl and trainer.is_global_zero:
        print(f"validation action accuracy {va['action_accuracy']:.3f} (blind: previous-action "
              f"3-gram {bl['ngram_accuracy']:.3f}, majority {bl['majority_accuracy']:.3f}); at "
              f"inflection steps {va.get('inflection_accuracy', float('nan')):.3f} (3-gram "
              f"{bl['ngram_inflection_accuracy']:.3f})")
        for key in ("goal_direction", "path_direction"):
            if f"{key}_accuracy" in va:
                print(f"validation {key.replace('_', ' ')} accuracy {va[f'{key}_accuracy']:.3f} "
                      f"(majority bin {va[f'{key}_majority']:.3f})")
        if "attention_accuracy" in va:
            print(f"validation top-attention node is the closest {va['attention_accuracy']:.3f} "
                  f"(newest node {va['attention_newest_baseline']:.3f}); goal query's top slot "
                  f"{va['goal_attention_accuracy']:.3f} (always null "
                  f"{va['goal_attention_null_baseline']:.3f})")
    return metrics


@stage_main("train")
def main(cfg: DictConfig) -> dict[str, Any]:
    """tsgm-train: behaviour cloning of the TSGM agent (or a baseline) on collected data."""
    return run(cfg, run_dir())


# the schema must be registered before Hydra composes conf/train.yaml
_ = TrainConfig
