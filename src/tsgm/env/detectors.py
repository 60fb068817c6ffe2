"""Object detectors over panoramas: ground truth from instance segmentation, and a seeded noisy
wrapper that models the paper's train-with-GT / test-with-a-real-detector gap.

Detections are fixed-size padded arrays (``max_detections`` rows), sorted by score (then area):

- ``boxes`` (K, 4) float32, ``[x0, y0, x1, y1]`` in panorama pixels, x1/y1 exclusive
- ``categories`` (K,) int64, COCO category id (0 = padding)
- ``scores`` (K,) float32 in [0, 1]
- ``instance_ids`` (K,) int64, the simulator's instance id (ground truth only; -1 otherwise)
- ``mask`` (K,) int8, 1 for a real detection

An object cut by the panorama seam (directly behind the agent) shows up at both ends of the
image; its box covers the larger of the two parts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tsgm.sim.catalog import CATEGORIES, DETECTABLE_CATEGORIES
from tsgm.sim.house import House

DETECTABLE_COCO_IDS = np.array(sorted(CATEGORIES[n].coco_id for n in DETECTABLE_CATEGORIES))


@dataclass
class Detections:
    boxes: np.ndarray
    categories: np.ndarray
    scores: np.ndarray
    instance_ids: np.ndarray
    mask: np.ndarray

    @classmethod
    def empty(cls, k: int) -> Detections:
        return cls(
            np.zeros((k, 4), np.float32),
            np.zeros(k, np.int64),
            np.zeros(k, np.float32),
            np.full(k, -1, np.int64),
            np.zeros(k, np.int8),
        )

    @property
    def count(self) -> int:
        return int(self.mask.sum())

    def as_dict(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {
            f"{prefix}boxes": self.boxes,
            f"{prefix}categories": self.categories,
            f"{prefix}scores": self.scores,
            f"{prefix}instance_ids": self.instance_ids,
            f"{prefix}mask": self.mask,
        }


def _instance_boxes(instance: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Bounding boxes (n, 4) of each id in ``ids`` in the panorama, seam-aware.

    One sort of the object pixels by id, then min/max per id with ``reduceat``."""
    h, w = instance.shape
    flat = instance.ravel()
    keep = np.zeros(int(flat.max()) + 1, bool)
    keep[ids] = True
    pix = np.flatnonzero(keep[flat])
    order = np.argsort(flat[pix], kind="stable")
    pix = pix[order]
    sorted_ids = flat[pix]
    starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
    rows, cols = np.divmod(pix, w)
    found = sorted_ids[starts]
    box = np.stack([np.minimum.reduceat(cols, starts), np.minimum.reduceat(rows, starts),
                    np.maximum.reduceat(cols, starts) + 1, np.maximum.reduceat(rows, starts) + 1],
                   axis=1).astype(np.float32)
    boxes = box[np.searchsorted(found, ids)]
    for i in np.flatnonzero((boxes[:, 0] == 0) & (boxes[:, 2] == w)):
        # Touches both ends: split at the widest empty column gap, keep the bigger part.
        r, c = np.nonzero(instance == ids[i])
        used = np.zeros(w, bool)
        used[c] = True
        if used.all():
            continue
        free = np.flatnonzero(~used)
        left, right = c < free[0], c > free[-1]
        part = left if left.sum() >= right.sum() else right
        boxes[i] = (c[part].min(), r[part].min(), c[part].max() + 1, r[part].max() + 1)
    return boxes


class GroundTruthDetector:
    """A box per visible detectable instance with at least ``min_pixels`` pixels, score 1.0."""

    def __init__(self, max_detections: int = 32, min_pixels: int = 12) -> None:
        if max_detections < 1:
            raise ValueError(f"max_detections must be >= 1, got {max_detections}")
        self.max_detections = max_detections
        self.min_pixels = min_pixels
        self._house: House | None = None
        self._coco: np.ndarray = np.zeros(1, np.int64)

    def set_house(self, house: House) -> None:
        self._house = house
        top = max((o.instance_id for o in house.objects), default=0)
        self._coco = np.zeros(top + 1, np.int64)
        for o in house.objects:
            self._coco[o.instance_id] = o.coco_id

    def __call__(self, instance: np.ndarray, rng: np.random.Generator | None = None) -> Detections:
        if self._house is None:
            raise RuntimeError("detector used before set_house(house)")
        counts = np.bincount(instance.ravel(), minlength=len(self._coco))[: len(self._coco)]
        counts[0] = 0
        counts[self._coco == 0] = 0  # structural furniture is not a detector class
        ids = np.flatnonzero(counts >= self.min_pixels)
        order = np.argsort(-counts[ids], kind="stable")  # all scores 1.0: larger first
        ids = ids[order][: self.max_detections]
        det = Detections.empty(self.max_detections)
        n = len(ids)
        if n:
            det.boxes[:n] = _instance_boxes(instance, ids)
            det.categories[:n] = self._coco[ids]
            det.scores[:n] = 1.0
            det.instance_ids[:n] = ids
            det.mask[:n] = 1
        return det


@dataclass(frozen=True)
class DetectorNoise:
    """Noise model of a real detector, applied to ground-truth detections.

    miss_rate: probability a true detection is dropped. false_positives: mean number (Poisson)
    of spurious boxes per panorama, random category. box_jitter: std of box edge noise as a
    fraction of box size. score_mean/score_std: scores of kept detections ~ N(mean, std),
    clipped to [0.05, 1]; false positives score lower (mean - 0.25)."""

    miss_rate: float = 0.15
    false_positives: float = 0.3
    box_jitter: float = 0.1
    score_mean: float = 0.85
    score_std: float = 0.1

    def __post_init__(self) -> None:
        for name in ("miss_rate",):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"DetectorNoise.{name} must be in [0, 1], got {v}")
        for name in ("false_positives", "box_jitter", "score_std"):
            if getattr(self, name) < 0:
                raise ValueError(f"DetectorNoise.{name} must be >= 0, got {getattr(self, name)}")


class NoisyDetector:
    """Wraps a ground-truth detector with :class:`DetectorNoise`; instance ids are hidden (-1),
    as a real detector does not know them. Seeded through the ``rng`` the caller passes."""

    def __init__(self, base: GroundTruthDetector, noise: DetectorNoise | None = None) -> None:
        self.base = base
        self.noise = noise or DetectorNoise()
        self.max_detections = base.max_detections

    def set_house(self, house: House) -> None:
        self.base.set_house(house)

    def __call__(self, instance: np.ndarray, rng: np.random.Generator | None = None) -> Detections:
        if rng is None:
            raise ValueError("NoisyDetector needs an explicit rng (for reproducible noise)")
        gt = self.base(instance)
        nz = self.noise
        h, w = instance.shape
        n = gt.count
        keep = rng.random(n) >= nz.miss_rate
        boxes = gt.boxes[:n][keep].copy()
        cats = gt.categories[:n][keep]
        size = np.stack([boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]], 1)
        boxes += rng.normal(0.0, nz.box_jitter, boxes.shape) * np.tile(size, 2)
        scores = np.clip(rng.normal(nz.score_mean, nz.score_std, len(boxes)), 0.05, 1.0)
        n_fp = int(rng.poisson(nz.false_positives))
        if n_fp:
            bw = rng.uniform(3, w / 8, n_fp)
            bh = rng.uniform(3, h / 2, n_fp)
            x0 = rng.uniform(0, w - bw)
            y0 = rng.uniform(0, h - bh)
            boxes = np.concatenate([boxes, np.stack([x0, y0, x0 + bw, y0 + bh], 1)])
            cats = np.concatenate([cats, rng.choice(DETECTABLE_COCO_IDS, n_fp)])
            scores = np.concatenate(
                [scores, np.clip(rng.normal(nz.score_mean - 0.25, nz.score_std, n_fp), 0.05, 1.0)]
            )
        boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, w)
        boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, h)
        # drop boxes that jitter collapsed to nothing
        ok = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        boxes, cats, scores = boxes[ok], cats[ok], scores[ok]
        order = np.argsort(-scores, kind="stable")[: self.max_detections]
        det = Detections.empty(self.max_detections)
        k = len(order)
        det.boxes[:k] = boxes[order]
        det.categories[:k] = cats[order]
        det.scores[:k] = scores[order]
        det.mask[:k] = 1
        return det


def make_detector(
    kind: str = "gt",
    max_detections: int = 32,
    min_pixels: int = 12,
    noise: DetectorNoise | dict | None = None,
):
    """``kind``: "gt" (ground truth) or "noisy" (ground truth + DetectorNoise)."""
    base = GroundTruthDetector(max_detections=max_detections, min_pixels=min_pixels)
    if kind == "gt":
        return base
    if kind == "noisy":
        if isinstance(noise, dict):
            noise = DetectorNoise(**noise)
        return NoisyDetector(base, noise)
    raise ValueError(f"unknown detector {kind!r}; choose 'gt' or 'noisy'")
