"""Lightning plumbing shared by the training stages: optimiser config with warm-up + cosine
schedule, thread setup, trainer/logger construction from the shared ``trainer``/``logger``
groups, final-metric logging, config flattening."""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as L
import numpy as np
import torch
from omegaconf import DictConfig

from tsgm.config import plain_config


@dataclass
class OptimConfig:
    """``optim`` of every training stage (BC and both pretraining stages; each root's YAML sets
    its own values): AdamW with linear warm-up then cosine decay to ``min_lr_ratio * lr`` (per
    step, :func:`configure_adamw`).

    Two ways to end the decay inside a ``trainer.max_time`` cap, so a run that the cap cuts
    short (a slower or busier machine) still ends with a decayed learning rate:
    ``time_aware``, the cosine follows whichever of the step and time budgets is further spent;
    ``fit_to_time`` (BC only: :class:`tsgm.train.selection.TimeFittedSchedule`), the schedule's
    length is refitted from the measured step rate."""

    lr: float = 5.0e-4
    weight_decay: float = 1.0e-4
    warmup_steps: int = 100
    min_lr_ratio: float = 0.1
    time_aware: bool = False
    fit_to_time: bool = False


def _timer(trainer: L.Trainer) -> Any:
    for cb in trainer.callbacks:
        if isinstance(cb, L.callbacks.Timer) and cb.time_remaining() is not None:
            return cb
    return None


def configure_adamw(module: L.LightningModule, cfg: Any, steps: int | None = None,
                    total_steps: Callable[[], int] | None = None) -> dict[str, Any]:
    """AdamW + warm-up/cosine LambdaLR of an ``optim`` node (:class:`OptimConfig`, or a plain
    dict of it), the one schedule of every training stage. Warm-up over ``warmup_steps`` (at
    most ``steps - 1``); the cosine over ``steps`` (default ``trainer.estimated_stepping_batches``)
    or, when given, ``total_steps()`` read at every step (BC's time-fitted length), and with
    ``time_aware`` over the ``max_time`` budget too."""

    def get(key: str, default: Any = None) -> Any:
        return cfg.get(key, default) if isinstance(cfg, Mapping) else getattr(cfg, key, default)

    if get("fit_to_time", False) and total_steps is None:
        raise ValueError("optim.fit_to_time=true: only tsgm-train fits the schedule to the time "
                         "cap; this stage follows it with optim.time_aware=true")
    params = [p for p in module.parameters() if p.requires_grad]  # frozen parts stay out
    opt = torch.optim.AdamW(params, lr=get("lr"), weight_decay=get("weight_decay"))
    steps = max(1, int(module.trainer.estimated_stepping_batches if steps is None else steps))
    warm = max(0, min(int(get("warmup_steps")), steps - 1))
    floor = float(get("min_lr_ratio"))
    timer = _timer(module.trainer) if get("time_aware", False) else None

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        total = steps if total_steps is None else total_steps()
        t = min(1.0, (step - warm) / max(1, total - warm))
        if timer is not None:
            elapsed = timer.time_elapsed()
            t = max(t, min(1.0, elapsed / max(1e-9, elapsed + timer.time_remaining())))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def set_threads(num_threads: int | None) -> None:
    """Cap torch's intra-op threads (None: torch's default)."""
    if num_threads:
        torch.set_num_threads(int(num_threads))


@contextlib.contextmanager
def all_cores(threads: int | None = None) -> Iterator[None]:
    """Torch intra-op threads = the machine's cores (or ``threads``) for the block, then the
    previous count: for a one-off phase nothing else runs beside (the feature cache before BC's
    loader and trainer start), where a stage capped at fewer threads would leave cores idle.
    Where other jobs share the cores, pass their share: two runs each taking every core of a
    2-core machine cache ~6x slower together than one alone (380 against 2 x 33 frames/s)."""
    before = torch.get_num_threads()
    if threads is not None and int(threads) < 1:
        raise ValueError(f"threads={threads}: must be >= 1 (or None: every core)")
    want = int(threads) if threads is not None else max(before, len(os.sched_getaffinity(0)))
    torch.set_num_threads(want)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def build_trainer(cfg: DictConfig, callbacks: Sequence[L.Callback] = (),
                  logger_overrides: dict[str, Any] | None = None,
                  hyperparams: dict[str, Any] | None = None,
                  **overrides: Any) -> tuple[L.Trainer, Any]:
    """The Lightning Trainer of every training stage: ``cfg.trainer`` (plus ``overrides``) with
    the logger of ``cfg.logger`` (``logger_overrides`` on top; either may be null: a default
    Trainer / no logger), the stage's ``callbacks`` and, with a logger, a learning-rate monitor;
    the logger records ``hyperparams`` (default: the whole config). Returns
    ``(trainer, logger or None)``."""
    logger = (hydra.utils.instantiate(cfg.logger, **(logger_overrides or {}))
              if cfg.get("logger") else None)
    callbacks = list(callbacks)
    if logger is not None:
        callbacks.append(L.callbacks.LearningRateMonitor(logging_interval="step"))
        logger.log_hyperparams(flatten(plain_config(cfg) if hyperparams is None
                                       else hyperparams))
    trainer_cfg = cfg.trainer if cfg.get("trainer") else {"_target_": "lightning.pytorch.Trainer"}
    trainer = hydra.utils.instantiate(trainer_cfg, logger=logger or False, callbacks=callbacks,
                                      **overrides)
    return trainer, logger


@contextlib.contextmanager
def rank_zero_writes(trainer: L.Trainer, what: str = "outputs") -> Iterator[bool]:
    """``with rank_zero_writes(trainer) as writer: if writer: <write files>``: every rank
    waits at a barrier, only global rank zero writes, then all wait again, so no rank writes
    the same ``*.tmp`` file as another (their renames would race) and none reads a file before
    it is complete. One process: no barrier, ``writer`` is True."""
    trainer.strategy.barrier(f"before {what}")
    try:
        yield trainer.is_global_zero
    finally:
        trainer.strategy.barrier(f"after {what}")


def write_encoder_stage(trainer: L.Trainer, logger: Any, cfg: DictConfig, out: Path,
                        encoder: Any, meta: Mapping[str, Any], metrics: dict[str, Any]) -> Path:
    """A pretraining stage's outputs: the encoder checkpoint ``out / cfg.checkpoint`` (with
    ``meta``) and ``metrics.json`` (given the checkpoint's path and the config), written by
    rank zero alone between barriers (every rank holds the same weights under DDP), and the
    logger's final figures. Returns the checkpoint's path."""
    from tsgm.models.encoders import save_encoder
    from tsgm.utils import write_metrics

    ckpt = out / cfg.checkpoint
    metrics["checkpoint"] = str(ckpt)
    metrics["config"] = plain_config(cfg)
    with rank_zero_writes(trainer, "the encoder checkpoint") as writer:
        if writer:
            save_encoder(encoder, ckpt, meta)
            write_metrics(out, metrics)
            finish_logging(logger, {k: v for k, v in metrics.items() if k != "config"},
                           trainer.global_step)
    return ckpt


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN/inf loss or gradient; the run stops before any update with it
    (BC and PPO), keeping the last good checkpoint."""


def newest_checkpoint(directory: Path, suffix: str) -> Path | None:
    """The most recently written ``*<suffix>`` file of ``directory`` (None: none there), not
    counting ``best<suffix>``: a copy of an earlier state, not where a killed run was."""
    ckpts = sorted((c for c in directory.glob(f"*{suffix}") if c.name != f"best{suffix}"),
                   key=lambda c: c.stat().st_mtime)
    return ckpts[-1] if ckpts else None


def resolve_checkpoint(path: str | None, suffix: str) -> Path | None:
    """``ckpt_path=``: a checkpoint file, or the newest ``*<suffix>`` of a directory (e.g. a
    killed run's ``checkpoints/``); errors name the path."""
    if not path:
        return None
    p = Path(path).expanduser()
    if p.is_dir():
        newest = newest_checkpoint(p, suffix)
        if newest is None:
            raise FileNotFoundError(f"ckpt_path={path}: no *{suffix} files in this directory")
        return newest
    if not p.is_file():
        raise FileNotFoundError(f"ckpt_path={path} does not exist")
    return p


def close_logger(logger: Any) -> None:
    """Flush a Lightning logger (and finish an offline wandb run's directory now)."""
    logger.save()
    if type(logger).__name__ == "WandbLogger":
        logger.experiment.finish()


def finish_logging(logger: Any, metrics: dict[str, Any], step: int) -> None:
    """Log the final top-level scalar metrics (and ``init/*``) under ``final/`` and flush the
    logger; the full nested figures are in metrics.json."""
    if logger is None:
        return
    flat = {f"final/{k}": float(v) for k, v in flatten(metrics).items()
            if ("/" not in k or k.startswith("init/"))
            and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}
    logger.log_metrics(flat, step=step)
    close_logger(logger)


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix.rstrip("/"): d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(flatten(v, f"{prefix}{k}/") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def loss_trend(history: list[float]) -> dict[str, float]:
    """Mean training loss over the first and the last 10 % of steps (at least one step)."""
    if not history:
        return {"train_loss_first": float("nan"), "train_loss_last": float("nan")}
    n = max(1, len(history) // 10)
    return {"train_loss_first": float(np.mean(history[:n])),
            "train_loss_last": float(np.mean(history[-n:]))}


def quiet_lightning() -> None:
    """Silence advice that does not apply here (few dataloader workers is deliberate: reading
    the cache is cheap and workers would compete with training for the same cores)."""
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    warnings.filterwarnings("ignore", ".*LeafSpec.*")


