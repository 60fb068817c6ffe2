"""Checkpoint selection by navigation, and a learning-rate schedule sized to the time cap.

Validation loss and action accuracy are diagnostics: the previous-action shortcut dominates
them, and the checkpoint with the lowest loss is not the one that navigates best. With
``selection.episodes`` set (e.g. ``val_mini``), :class:`SuccessSelection` plays that episode
set with the module's own agent every ``selection.every_n_steps`` training steps and once more
after the last step, through the evaluator's loop (:func:`tsgm.eval.evaluate.
evaluate_in_memory`: same seeds, same env, sampled actions or the configured stop rule), logs
``val/success`` and ``val/spl``, and keeps the best agent as ``checkpoints/best.ckpt``:
the highest success, ties to the higher SPL, then the lower mean final distance to the goal,
then the earlier step. Its history and the best
so far travel in the checkpoints, so a resumed run keeps selecting among all its evaluations.
The evaluation time counts against ``trainer.max_time``.

:class:`TimeFittedSchedule`: a cosine schedule cut by a time cap never decays (the reproduce
preset's 15 min ended it at 43 %). With ``optim.fit_to_time`` and ``trainer.max_time``, the
schedule's length is re-estimated from the measured step rate (evaluations included) after
``optim.warmup_steps`` steps and after every selection evaluation, so the decay ends inside
the cap; never beyond ``trainer.max_steps``.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as L
import numpy as np

__all__ = ["SuccessSelection", "TimeFittedSchedule", "better"]


def better(a: dict[str, Any], b: dict[str, Any] | None) -> bool:
    """Whether evaluation ``a`` beats ``b`` (None: nothing yet): higher success, then higher
    SPL, then a lower mean final distance to the goal; an exact tie keeps ``b`` (the earlier
    step)."""
    if b is None:
        return True
    return ((a["success"], a["spl"], -a["distance_to_goal"])
            > (b["success"], b["spl"], -b["distance_to_goal"]))


class SuccessSelection(L.Callback):
    """See the module docstring. ``evaluate`` keyword arguments go to
    :func:`tsgm.eval.evaluate.evaluate_in_memory` (``episodes``, ``num_envs``, ``vector``,
    ``seed``, ``deterministic``, ``stop_threshold``, ``max_steps``); ``max_episodes`` plays the
    first n of the set."""

    def __init__(self, dirpath: str | Path, every_n_steps: int, max_episodes: int | None = None,
                 **evaluate: Any) -> None:
        if every_n_steps < 1:
            raise ValueError(f"selection.every_n_steps must be >= 1, got {every_n_steps}")
        if max_episodes is not None and max_episodes < 1:
            raise ValueError(f"selection.max_episodes must be >= 1 (or null), got "
                             f"{max_episodes}")
        self.dirpath = Path(dirpath)
        self.every_n_steps = int(every_n_steps)
        self.indices = None if max_episodes is None else list(range(int(max_episodes)))
        self.evaluate = evaluate
        self.history: list[dict[str, Any]] = []
        self.best: dict[str, Any] | None = None
        self.seconds = 0.0

    @property
    def best_path(self) -> Path:
        return self.dirpath / "best.ckpt"

    # -- evaluation ----------------------------------------------------------------------------

    def _play(self, trainer: L.Trainer, module: L.LightningModule) -> dict[str, Any]:
        """Evaluate the module's agent (rank 0 plays; every rank gets the figures)."""
        from tsgm.eval.evaluate import evaluate_in_memory

        t0 = time.perf_counter()
        result: dict[str, Any] | None = None
        if trainer.is_global_zero:
            rows = evaluate_in_memory(module.agent, indices=self.indices, **self.evaluate)
            result = {"step": int(trainer.global_step), "episodes": len(rows),
                      "success": float(np.mean([r["success"] for r in rows])),
                      "spl": float(np.mean([r["spl"] for r in rows])),
                      "distance_to_goal": float(np.mean([r["distance_to_goal"] for r in rows])),
                      "collisions": float(np.mean([r["collisions"] for r in rows])),
                      "steps": float(np.mean([r["steps"] for r in rows]))}
        result = trainer.strategy.broadcast(result, src=0)
        result["seconds"] = time.perf_counter() - t0
        self.seconds += result["seconds"]
        self.history.append(result)
        if trainer.logger is not None:
            trainer.logger.log_metrics({"val/success": result["success"],
                                        "val/spl": result["spl"]}, step=result["step"])
        return result

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any,
                           batch: Any, batch_idx: int) -> None:
        step = int(trainer.global_step)
        if step % self.every_n_steps or any(h["step"] == step for h in self.history):
            return
        result = self._play(trainer, pl_module)
        if better(result, self.best):
            self.best = result
            trainer.save_checkpoint(self.best_path, weights_only=False)
        schedule = getattr(pl_module, "time_schedule", None)
        if schedule is not None:
            schedule.refit(trainer)

    def finish(self, trainer: L.Trainer, module: L.LightningModule, last_checkpoint: str
               ) -> dict[str, Any]:
        """After training: the final weights are evaluated too (unless that step was) and, if
        they win, ``last_checkpoint`` becomes ``best.ckpt``. Returns metrics.json's figures."""
        step = int(trainer.global_step)
        if not any(h["step"] == step for h in self.history):
            result = self._play(trainer, module)
            if better(result, self.best):
                self.best = result
                if trainer.is_global_zero:
                    shutil.copyfile(last_checkpoint, self.best_path)
        return {"best_checkpoint": str(self.best_path) if self.best else None,
                "best_success": None if self.best is None else self.best["success"],
                "best_spl": None if self.best is None else self.best["spl"],
                "best_step": None if self.best is None else self.best["step"],
                "selection": {"episodes": self.evaluate.get("episodes"),
                              "history": self.history, "seconds": self.seconds}}

    # -- resumable -----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {"history": self.history, "best": self.best, "seconds": self.seconds}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.history = list(state_dict["history"])
        self.best = state_dict["best"]
        self.seconds = float(state_dict.get("seconds", 0.0))


class TimeFittedSchedule:
    """The number of steps the learning-rate schedule spans (``total``, at most ``max_steps``),
    re-estimated from the step rate since :meth:`start` so that it ends inside the time cap
    (the trainer's ``Timer``, i.e. ``trainer.max_time``; without one nothing changes)."""

    def __init__(self, max_steps: int, margin: float = 0.97) -> None:
        self.total = max(1, int(max_steps))
        self.max_steps = self.total
        self.margin = margin
        self.started: float | None = None
        self.start_step = 0

    def start(self, step: int) -> None:
        self.started, self.start_step = time.perf_counter(), int(step)

    def refit(self, trainer: L.Trainer) -> None:
        timer = next((c for c in trainer.callbacks if isinstance(c, L.callbacks.Timer)), None)
        if timer is None or self.started is None:
            return
        done = int(trainer.global_step) - self.start_step
        elapsed = time.perf_counter() - self.started
        remaining = timer.time_remaining("train")
        if done < 1 or elapsed <= 0 or remaining is None:
            return
        projected = int(trainer.global_step) + round(self.margin * remaining * done / elapsed)
        self.total = max(int(trainer.global_step) + 1, min(self.max_steps, projected))

    def state_dict(self) -> dict[str, Any]:
        return {"total": self.total}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.total = int(state["total"])
