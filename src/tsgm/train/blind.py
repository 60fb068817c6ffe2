"""Blind baselines of behaviour cloning's action accuracy: what the labels alone, or the
previous actions alone, predict, without any observation.

BC's validation accuracy is mostly the previous-action shortcut (an oracle that moved forward
usually moves forward again), so it means little without these beside it:

* **majority**: always the most frequent training label;
* **previous-action n-gram**: the most frequent training label after the same ``n`` previous
  executed actions (``-1`` before an episode's first step), backing off to the majority label
  for a context never seen in training.

Both are fit on the training episodes and scored on the validation episodes, overall and at
the *inflection* steps (the label differs from the previous step's label; an episode's first
step counts), where the previous actions say least. Each goal segment is its own sequence.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["NgramPolicy", "episode_actions", "previous_action_ngram"]

Episode = tuple[np.ndarray, np.ndarray]  #: (labels (T,), executed actions (T,))


def episode_actions(dataset: Any) -> list[Episode]:
    """``(labels, executed)`` of every episode (goal segment) of a ``TrajectoryDataset``."""
    out = []
    for ep in range(dataset.num_episodes):
        reader = dataset.readers[int(dataset.episode_shard[ep])]
        d = reader.read_steps(int(dataset.episode_row[ep]), 0, int(dataset.episode_length[ep]),
                              ["action", "executed"])
        out.append((d["action"].astype(np.int64), d["executed"].astype(np.int64)))
    return out


def _contexts(executed: np.ndarray, n: int) -> list[tuple[int, ...]]:
    padded = np.concatenate([np.full(n, -1, np.int64), executed])
    return [tuple(int(a) for a in padded[t:t + n]) for t in range(len(executed))]


class NgramPolicy:
    """The blind *navigation* baseline: the oracle's next-action distribution given the last
    ``n`` executed actions (counted on training episodes, with add-``alpha`` smoothing; an
    unseen context backs off to the action frequencies). Sampling from it moves like the
    oracle moves on average (runs of forward steps, turns, STOP about once per episode) while
    seeing nothing."""

    def __init__(self, train: Sequence[Episode], n: int = 3, alpha: float = 0.5,
                 num_actions: int = 4) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if not train:
            raise ValueError("NgramPolicy: no training episodes")
        self.n = n
        counts: dict[tuple[int, ...], np.ndarray] = defaultdict(
            lambda: np.zeros(num_actions))
        prior = np.zeros(num_actions)
        for lab, exe in train:
            for ctx, a in zip(_contexts(exe, n), lab.tolist(), strict=True):
                counts[ctx][a] += 1
                prior[a] += 1
        self.prior = prior / prior.sum()
        self.table = {ctx: (c + alpha) / (c.sum() + alpha * num_actions)
                      for ctx, c in counts.items()}

    def probabilities(self, history: Sequence[int]) -> np.ndarray:
        """p(next action | the last n executed actions of ``history``, -1 padded)."""
        ctx = tuple([-1] * max(0, self.n - len(history)) + [int(a) for a in history][-self.n:])
        return self.table.get(ctx, self.prior)


def previous_action_ngram(train: Sequence[Episode], val: Sequence[Episode], n: int = 3
                          ) -> dict[str, Any]:
    """Accuracy of the majority label and of the ``n``-previous-action predictor on ``val``
    (both fit on ``train``), overall and at the inflection steps."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    labels = np.concatenate([lab for lab, _ in train]) if train else np.zeros(0, np.int64)
    if labels.size == 0:
        raise ValueError("previous_action_ngram: no training steps")
    majority = int(np.bincount(labels).argmax())
    table: dict[tuple[int, ...], Counter] = defaultdict(Counter)
    for lab, exe in train:
        for ctx, a in zip(_contexts(exe, n), lab.tolist(), strict=True):
            table[ctx][a] += 1
    best = {ctx: c.most_common(1)[0][0] for ctx, c in table.items()}
    hits = {"majority": [0, 0], "ngram": [0, 0]}  # [all steps, inflection steps]
    total = inflections = 0
    for lab, exe in val:
        infl = np.ones(len(lab), bool)
        infl[1:] = lab[1:] != lab[:-1]
        pred = np.array([best.get(ctx, majority) for ctx in _contexts(exe, n)], np.int64)
        for name, p in (("majority", np.full(len(lab), majority)), ("ngram", pred)):
            hits[name][0] += int((p == lab).sum())
            hits[name][1] += int(((p == lab) & infl).sum())
        total += len(lab)
        inflections += int(infl.sum())
    return {
        "n": n,
        "steps": total,
        "inflection_steps": inflections,
        "majority_action": majority,
        "majority_accuracy": hits["majority"][0] / total if total else None,
        "majority_inflection_accuracy": (hits["majority"][1] / inflections
                                         if inflections else None),
        "ngram_accuracy": hits["ngram"][0] / total if total else None,
        "ngram_inflection_accuracy": hits["ngram"][1] / inflections if inflections else None,
    }
