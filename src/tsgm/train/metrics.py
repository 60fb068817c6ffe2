"""Evaluation figures of the pretraining stages: clustering (NMI, purity), similarity
distributions, the threshold between two distributions, same-place retrieval.

Definitions (docs/pretraining.md has the reasoning):

* **NMI**: scikit-learn's ``normalized_mutual_info_score`` (arithmetic-mean normalisation,
  ``I(Y; C) / ((H(Y) + H(C)) / 2)``).
* **purity**: ``sum_c max_y n(c, y) / N`` over the contingency matrix (each cluster counts its
  majority label).
* **threshold of largest margin** (:func:`select_threshold`): the threshold ``t`` that maximises
  balanced accuracy ``(TPR + TNR) / 2`` of the rule "same iff similarity >= t"; the maximum is
  attained on an interval between two neighbouring observed similarities (or a run of them), and
  we return the centre of the widest such interval - for separable distributions, exactly the
  centre of the gap between them, i.e. the largest-margin boundary.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sklearn.metrics import normalized_mutual_info_score, roc_auc_score
from sklearn.metrics.cluster import contingency_matrix

__all__ = [
    "ThresholdChoice",
    "cluster_embeddings",
    "group_pairs",
    "nmi",
    "precision_at_1",
    "purity",
    "quantile_gap",
    "rates_at",
    "roc_auc",
    "select_threshold",
    "summarize",
]


def purity(labels: ArrayLike, clusters: ArrayLike) -> float:
    """Fraction of samples that carry their cluster's majority label (1.0 = every cluster pure)."""
    labels, clusters = np.asarray(labels), np.asarray(clusters)
    if labels.shape != clusters.shape or labels.ndim != 1 or labels.size == 0:
        raise ValueError(f"labels and clusters must be equal non-empty 1-d arrays, got "
                         f"{labels.shape} and {clusters.shape}")
    cm = contingency_matrix(labels, clusters)  # (labels, clusters)
    return float(cm.max(axis=0).sum() / labels.size)


def nmi(labels: ArrayLike, clusters: ArrayLike) -> float:
    """Normalised mutual information (scikit-learn, arithmetic normalisation)."""
    return float(normalized_mutual_info_score(np.asarray(labels), np.asarray(clusters)))


def cluster_embeddings(
    features: ArrayLike, k: int, method: str = "agglomerative", seed: int = 0
) -> NDArray[np.int64]:
    """Cluster L2-normalised embeddings into ``k`` clusters.

    ``"agglomerative"``: average linkage on cosine distance (deterministic; merging by mean
    similarity is what a similarity threshold does). ``"kmeans"``: scikit-learn k-means on the
    normalised vectors (Euclidean on the sphere = cosine), ``n_init=4``, seeded.
    """
    x = np.asarray(features, dtype=np.float64)
    if not 1 <= k <= len(x):
        raise ValueError(f"k must be in [1, {len(x)}], got {k}")
    if method == "agglomerative":
        from sklearn.cluster import AgglomerativeClustering

        model = AgglomerativeClustering(n_clusters=k, metric="cosine", linkage="average")
        return model.fit_predict(x).astype(np.int64)
    if method == "kmeans":
        from sklearn.cluster import KMeans

        model = KMeans(n_clusters=k, n_init=4, random_state=seed)
        return model.fit_predict(x).astype(np.int64)
    raise ValueError(f"cluster method must be 'agglomerative' or 'kmeans', got {method!r}")


def summarize(values: ArrayLike) -> dict[str, float]:
    """Count, mean, std and the 0/5/25/50/75/95/100 % quantiles of ``values``."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return {"n": 0}
    q = np.quantile(v, [0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0])
    keys = ("min", "p05", "p25", "p50", "p75", "p95", "max")
    return {"n": int(v.size), "mean": float(v.mean()), "std": float(v.std()),
            **{k: float(x) for k, x in zip(keys, q, strict=True)}}


@dataclass(frozen=True)
class ThresholdChoice:
    """The chosen threshold and how the rule ``similarity >= threshold`` does at it.

    ``interval``: the thresholds ``(lo, hi]`` that all attain ``balanced_accuracy`` (the
    threshold is its centre; a range end beyond the data is clipped to [-1, 1])."""

    threshold: float
    balanced_accuracy: float
    tpr: float
    tnr: float
    interval: tuple[float, float]

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["interval"] = list(self.interval)
        return d


def rates_at(pos: ArrayLike, neg: ArrayLike, threshold: float) -> dict[str, float]:
    """TPR (positives >= t), TNR (negatives < t) and their mean at ``threshold``."""
    p, n = np.asarray(pos, np.float64), np.asarray(neg, np.float64)
    if p.size == 0 or n.size == 0:
        raise ValueError("rates_at needs at least one positive and one negative")
    tpr = float((p >= threshold).mean())
    tnr = float((n < threshold).mean())
    return {"threshold": float(threshold), "tpr": tpr, "tnr": tnr,
            "balanced_accuracy": (tpr + tnr) / 2}


def select_threshold(pos: ArrayLike, neg: ArrayLike, bounds: tuple[float, float] = (-1.0, 1.0)
                     ) -> ThresholdChoice:
    """The largest-margin threshold between ``pos`` (should be >= t) and ``neg`` (< t).

    Every threshold in ``(u[j-1], u[j]]`` between neighbouring unique observed values gives the
    same decisions; we evaluate balanced accuracy on each of these intervals, take the maximum
    and return the centre of the widest contiguous run of intervals attaining it (``bounds``
    clip the two unbounded end intervals; cosine similarities live in [-1, 1]).
    """
    p = np.sort(np.asarray(pos, np.float64).ravel())
    n = np.sort(np.asarray(neg, np.float64).ravel())
    if p.size == 0 or n.size == 0:
        raise ValueError("select_threshold needs at least one positive and one negative")
    u = np.unique(np.concatenate([p, n]))
    # interval j = (lo[j], hi[j]] with hi = u (and +inf), lo = (-inf and) u
    hi = np.concatenate([u, [np.inf]])
    lo = np.concatenate([[-np.inf], u])
    tpr = (p.size - np.searchsorted(p, hi, side="left")) / p.size
    tnr = np.searchsorted(n, hi, side="left") / n.size
    ba = (tpr + tnr) / 2
    best = ba.max()
    at_best = np.isclose(ba, best, rtol=0, atol=1e-12)
    lo_c = np.clip(lo, *bounds)
    hi_c = np.clip(hi, *bounds)
    # contiguous runs of maximising intervals: pick the widest
    idx = np.flatnonzero(at_best)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    widths = [hi_c[r[-1]] - lo_c[r[0]] for r in runs]
    run = runs[int(np.argmax(widths))]
    a, b = float(lo_c[run[0]]), float(hi_c[run[-1]])
    j = run[0]
    return ThresholdChoice(
        threshold=(a + b) / 2,
        balanced_accuracy=float(best),
        tpr=float(tpr[j]),
        tnr=float(tnr[j]),
        interval=(a, b),
    )


def quantile_gap(pos: ArrayLike, neg: ArrayLike, q: float = 0.05) -> dict[str, float]:
    """The gap between the ``q`` quantile of ``pos`` and the ``1 - q`` quantile of ``neg``:
    ``width > 0`` means the two distributions (trimmed by ``q`` each) do not overlap, and
    ``centre`` is then a robust largest-margin threshold; ``width < 0`` is their overlap."""
    low_pos = float(np.quantile(np.asarray(pos, np.float64), q))
    high_neg = float(np.quantile(np.asarray(neg, np.float64), 1 - q))
    return {"q": q, "pos_low": low_pos, "neg_high": high_neg,
            "centre": (low_pos + high_neg) / 2, "width": low_pos - high_neg}


def roc_auc(pos: ArrayLike, neg: ArrayLike) -> float:
    """Area under the ROC curve of similarity as a score for pos vs neg."""
    p, n = np.asarray(pos).ravel(), np.asarray(neg).ravel()
    y = np.concatenate([np.ones(p.size), np.zeros(n.size)])
    return float(roc_auc_score(y, np.concatenate([p, n])))


def group_pairs(
    features: ArrayLike, labels: ArrayLike, groups: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.int64], NDArray[np.int64]]:
    """Cosine similarity of every unordered pair ``i < j`` within the same group.

    Returns ``(similarity, same_label, i, j)`` over those pairs (``features`` L2-normalised).
    Objects are only ever compared within one house in the graph, hence the groups.
    """
    x = np.asarray(features, np.float64)
    labels, groups = np.asarray(labels), np.asarray(groups)
    sims, same, ii, jj = [], [], [], []
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        if idx.size < 2:
            continue
        a, b = np.triu_indices(idx.size, k=1)
        i, j = idx[a], idx[b]
        s = x[idx] @ x[idx].T
        sims.append(s[a, b])
        same.append(labels[i] == labels[j])
        ii.append(i)
        jj.append(j)
    if not sims:
        empty = np.zeros(0)
        return empty, empty.astype(bool), empty.astype(np.int64), empty.astype(np.int64)
    return (np.concatenate(sims), np.concatenate(same), np.concatenate(ii).astype(np.int64),
            np.concatenate(jj).astype(np.int64))


def precision_at_1(
    similarity: ArrayLike, distance: ArrayLike, radius: float
) -> tuple[float, float]:
    """Same-place retrieval in one gallery: for each item, is its most similar *other* item
    within ``radius``? Returns ``(precision@1, chance)``, chance being the expected value for
    a random neighbour (the mean fraction of other items within ``radius``)."""
    s = np.array(similarity, np.float64, copy=True)
    d = np.asarray(distance, np.float64)
    n = s.shape[0]
    if n < 2 or s.shape != (n, n) or d.shape != (n, n):
        raise ValueError(f"need square (N, N) similarity and distance with N >= 2, got "
                         f"{s.shape} and {d.shape}")
    np.fill_diagonal(s, -np.inf)
    nn_idx = s.argmax(1)
    hit = d[np.arange(n), nn_idx] < radius
    near = d < radius
    np.fill_diagonal(near, False)
    return float(hit.mean()), float((near.sum(1) / (n - 1)).mean())
