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

``selection.stop_thresholds`` (a list; ``null`` in it: STOP sampled like any action): after
training, the best agent is played again with each stop rule (:func:`tsgm.models.agent.
choose_actions`) and the best rule is stored in ``best.ckpt`` (``STOP_RULE_KEY``), with the
table it was chosen from; ``tsgm-evaluate`` uses it when its own ``stop_threshold`` is null
(``tuned_stop=false`` ignores it).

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

from tsgm.models.checkpoint import STOP_RULE_KEY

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
                 stop_thresholds: list[float | None] | None = None, **evaluate: Any) -> None:
        if every_n_steps < 1:
            raise ValueError(f"selection.every_n_steps must be >= 1, got {every_n_steps}")
        if max_episodes is not None and max_episodes < 1:
            raise ValueError(f"selection.max_episodes must be >= 1 (or null), got "
                             f"{max_episodes}")
        self.dirpath = Path(dirpath)
        self.every_n_steps = int(every_n_steps)
        self.indices = None if max_episodes is None else list(range(int(max_episodes)))
        self.evaluate = evaluate
        self.stop_thresholds = list(stop_thresholds or [])
        for tau in self.stop_thresholds:
            if tau is not None and not 0.0 < float(tau) <= 1.0:
                raise ValueError(f"selection.stop_thresholds: {tau} is not in (0, 1] (or null)")
        self.history: list[dict[str, Any]] = []
        self.best: dict[str, Any] | None = None
        self.seconds = 0.0

    @property
    def best_path(self) -> Path:
        return self.dirpath / "best.ckpt"

    # -- evaluation ----------------------------------------------------------------------------

    def _score(self, agent: Any, **override: Any) -> dict[str, Any]:
        from tsgm.eval.evaluate import evaluate_in_memory

        rows = evaluate_in_memory(agent, indices=self.indices, **{**self.evaluate, **override})
        return {"episodes": len(rows),
                **{k: float(np.mean([r[k] for r in rows]))
                   for k in ("success", "spl", "distance_to_goal", "collisions", "steps")}}

    def _play(self, trainer: L.Trainer, module: L.LightningModule) -> dict[str, Any]:
        """Evaluate the module's agent (rank 0 plays; every rank gets the figures)."""
        t0 = time.perf_counter()
        result: dict[str, Any] | None = None
        if trainer.is_global_zero:
            result = {"step": int(trainer.global_step), **self._score(module.agent)}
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
        stop_rule = None
        if self.stop_thresholds and self.best is not None and trainer.is_global_zero:
            stop_rule = self.tune_stop_rule()
        return {"best_checkpoint": str(self.best_path) if self.best else None,
                "stop_rule": stop_rule,
                "best_success": None if self.best is None else self.best["success"],
                "best_spl": None if self.best is None else self.best["spl"],
                "best_step": None if self.best is None else self.best["step"],
                "selection": {"episodes": self.evaluate.get("episodes"),
                              "history": self.history, "seconds": self.seconds}}

    def tune_stop_rule(self) -> dict[str, Any]:
        """Play best.ckpt's agent with every rule of ``stop_thresholds`` (the selection's own
        rule is already scored), store the best in best.ckpt; returns what was stored."""
        import torch

        from tsgm.models.checkpoint import agent_from_checkpoint, read_agent_checkpoint

        t0 = time.perf_counter()
        own = self.evaluate.get("stop_threshold")
        table = [{"stop_threshold": own, **{k: self.best[k] for k in
                                            ("episodes", "success", "spl", "distance_to_goal",
                                             "collisions", "steps")}}]
        ckpt = read_agent_checkpoint(self.best_path)
        agent = agent_from_checkpoint(ckpt, self.best_path)
        for tau in self.stop_thresholds:
            if tau == own or any(r["stop_threshold"] == tau for r in table):
                continue
            table.append({"stop_threshold": tau, **self._score(agent, stop_threshold=tau)})
        chosen = table[0]
        for row in table[1:]:
            if better(row, chosen):
                chosen = row
        rule = {"stop_threshold": chosen["stop_threshold"],
                "episodes": self.evaluate.get("episodes"), "table": table,
                "seconds": time.perf_counter() - t0}
        ckpt[STOP_RULE_KEY] = rule
        tmp = self.best_path.with_suffix(".tmp")
        torch.save(ckpt, tmp)
        tmp.replace(self.best_path)  # a kill mid-write leaves the old best.ckpt whole
        self.seconds += rule["seconds"]
        return rule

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
