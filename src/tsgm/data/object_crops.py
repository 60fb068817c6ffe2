"""Cached object views for ``tsgm-pretrain-object``: each object seen from many viewpoints.

An item is a whole panorama with its ground-truth detections (boxes, COCO categories, instance
ids), not a cut-out: the object encoder crops by ROI-align on the panorama's conv4 map exactly
as it will inside the graph builder, so training sees the same context, padding and box
geometry as inference (and one trunk pass serves every object of the panorama).

Viewpoints come in *places*: per house, ``places_per_house`` random anchors in free space, each
with ``views_per_place`` poses within ``view_radius`` m in line of sight and random headings
(:func:`tsgm.data.panoramas.sample_places`). A training batch takes whole places, so most
objects in it are seen from several viewpoints (the SupCon positives) next to the other objects
of the same room, often of the same category (hard negatives). Panoramas without a detection
are dropped at build time. Labels are house-unique: ``house_seed * 10000 + instance_id``.

Caching, validation and reproducibility as in :mod:`tsgm.data.panoramas`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.utils.data import Dataset, Sampler

from tsgm.data.panoramas import (
    DEPTH_SCALE,
    H5Source,
    append_rows,
    cache_path,
    ensure_cache,
    make_simulator,
    new_panorama_datasets,
    resolve_houses,
    sample_places,
)

__all__ = [
    "LABEL_STRIDE",
    "ObjectDataConfig",
    "ObjectViews",
    "PlaceBatchSampler",
    "build_object_views",
]

LABEL_STRIDE = 10000  # label = house_seed * LABEL_STRIDE + instance_id
_REQUIRED = ("rgb", "depth", "boxes", "categories", "instance_ids", "mask", "house", "place",
             "pose")


@dataclass
class ObjectDataConfig:
    """Data of ``tsgm-pretrain-object`` (``data.*`` in conf/pretrain_object.yaml)."""

    cache_dir: str = "data/cache"
    rebuild: bool = False
    seed: int = 0
    train_split: str = "train"
    train_houses: int | None = None  # first n houses of the split; None = all
    places_per_house: int = 30
    views_per_place: int = 4
    view_radius: float = 2.0  # m
    eval_split: str = "test"
    eval_houses: int | None = None
    eval_places_per_house: int = 12
    eval_views_per_place: int = 4
    max_detections: int = 32
    min_pixels: int = 12

    def params(self, which: str) -> tuple[str, dict[str, Any]]:
        """``(split, parameters that determine the cache content)`` for "train" or "eval"."""
        if which == "train":
            split, houses = self.train_split, self.train_houses
            places, views = self.places_per_house, self.views_per_place
        elif which == "eval":
            split, houses = self.eval_split, self.eval_houses
            places, views = self.eval_places_per_house, self.eval_views_per_place
        else:
            raise ValueError(f"which must be 'train' or 'eval', got {which!r}")
        return split, {
            "houses": resolve_houses(split, houses), "places_per_house": places,
            "views_per_place": views, "view_radius": self.view_radius,
            "max_detections": self.max_detections, "min_pixels": self.min_pixels,
            "seed": self.seed, "stream": which, "depth": True,
        }


def build_object_views(
    cfg: ObjectDataConfig, which: str, log: Callable[[str], None] = print
) -> Path:
    """Build (or find) the ``which`` ("train" / "eval") object views of ``cfg``; the path."""
    from tsgm.env.detectors import GroundTruthDetector

    split, params = cfg.params(which)
    path = cache_path(cfg.cache_dir, "object_views", split, params)
    stream = 3 if which == "train" else 4  # independent random streams per use

    def build(f: h5py.File) -> None:
        sim = make_simulator()
        det = GroundTruthDetector(cfg.max_detections, cfg.min_pixels)
        try:
            for hi, seed in enumerate(params["houses"]):
                house = sim.load_house(seed)
                det.set_house(house)
                rng = np.random.default_rng([cfg.seed, seed, stream])
                poses = sample_places(house, rng, params["places_per_house"],
                                      params["views_per_place"], cfg.view_radius)
                rows: dict[str, list[NDArray]] = {k: [] for k in _REQUIRED}
                for place, x, y, heading in poses:
                    pano = sim.render_at(x, y, heading)
                    d = det(pano.instance)
                    if d.count == 0:
                        continue
                    if int(d.instance_ids.max()) >= LABEL_STRIDE:
                        raise ValueError(f"instance id {d.instance_ids.max()} >= {LABEL_STRIDE}")
                    depth = np.round(np.clip(pano.depth * DEPTH_SCALE, 0, 65535))
                    for k, v in (("rgb", pano.rgb), ("depth", depth.astype(np.uint16)),
                                 ("boxes", d.boxes),
                                 ("categories", d.categories.astype(np.int16)),
                                 ("instance_ids", d.instance_ids.astype(np.int32)),
                                 ("mask", d.mask.astype(np.uint8)),
                                 ("house", np.int32(seed)), ("place", np.int32(place)),
                                 ("pose", np.array([x, y, heading], np.float32))):
                        rows[k].append(v)
                if rows["rgb"]:
                    for k, v in rows.items():
                        if k == "rgb" and "rgb" not in f:
                            new_panorama_datasets(f, *v[0].shape[:2])
                        append_rows(f, k, np.stack(v))
                if (hi + 1) % 10 == 0:
                    log(f"  object views: {hi + 1}/{len(params['houses'])} houses")
        finally:
            sim.close()
        if "rgb" not in f:
            raise ValueError(f"no detections in any {which} view: {params}")

    return ensure_cache(path, "object_views", params, _REQUIRED, build, cfg.rebuild, log)


class ObjectViews(Dataset):
    """Object-view panoramas: ``get_batch(indices)`` ->

    ``rgb`` uint8 (B, H, W, 3), ``depth`` float32 metres (B, H, W), ``boxes`` float32
    (B, K, 4), ``categories`` int64 (B, K),
    ``labels`` int64 (B, K) (house-unique instance labels, -1 where padded), ``mask`` bool
    (B, K), ``house`` int64 (B,). Small arrays live in memory, pixels are read lazily.
    """

    def __init__(self, path: str | Path) -> None:
        self.src = H5Source(path)
        self.boxes = self.src.array("boxes").astype(np.float32)
        self.categories = self.src.array("categories").astype(np.int64)
        self.mask = self.src.array("mask").astype(bool)
        self.house = self.src.array("house").astype(np.int64)
        self.place = self.src.array("place").astype(np.int64)
        inst = self.src.array("instance_ids").astype(np.int64)
        self.labels = np.where(self.mask, self.house[:, None] * LABEL_STRIDE + inst, -1)
        # one group per (house, place): the unit a batch is made of
        key = self.house * 100000 + self.place
        _, self.group = np.unique(key, return_inverse=True)
        self.group = self.group.reshape(-1)

    def __len__(self) -> int:
        return len(self.house)

    @property
    def num_instances(self) -> int:
        return int(np.unique(self.labels[self.mask]).size)

    @property
    def num_detections(self) -> int:
        return int(self.mask.sum())

    def groups(self) -> list[NDArray[np.int64]]:
        """Indices of the panoramas of each place."""
        order = np.argsort(self.group, kind="stable")
        splits = np.flatnonzero(np.diff(self.group[order])) + 1
        return np.split(order, splits)

    def get_batch(self, index: Sequence[int]) -> dict[str, Tensor]:
        idx = np.asarray(index, dtype=np.int64)
        return {
            "rgb": torch.from_numpy(self.src.read("rgb", idx)),
            "depth": torch.from_numpy(self.src.read("depth", idx).astype(np.float32)
                                      / DEPTH_SCALE),
            "boxes": torch.from_numpy(self.boxes[idx]),
            "categories": torch.from_numpy(self.categories[idx]),
            "labels": torch.from_numpy(self.labels[idx]),
            "mask": torch.from_numpy(self.mask[idx]),
            "house": torch.from_numpy(self.house[idx]),
        }

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {k: v[0] for k, v in self.get_batch([i]).items()}

    def __getitems__(self, indices: list[int]) -> dict[str, Tensor]:
        return self.get_batch(indices)

    def batches(self, batch_size: int) -> Iterator[dict[str, Tensor]]:
        """Sequential batches over everything (evaluation)."""
        for s in range(0, len(self), batch_size):
            yield self.get_batch(np.arange(s, min(s + batch_size, len(self))))


class PlaceBatchSampler(Sampler[list[int]]):
    """Batches of ``places_per_batch`` whole places (all their views), reshuffled every epoch
    from one seeded generator (so a run is reproducible).

    Distributed: every rank draws the same permutation (same seed) and takes every
    ``world_size``-th batch from ``rank`` on, so ranks see disjoint places (Lightning cannot
    inject a DistributedSampler into a custom batch sampler: run the Trainer with
    ``use_distributed_sampler=False``, as ``tsgm-pretrain-object`` does)."""

    def __init__(self, groups: list[NDArray[np.int64]], places_per_batch: int, seed: int = 0,
                 drop_last: bool = True, rank: int = 0, world_size: int = 1) -> None:
        if places_per_batch < 1:
            raise ValueError(f"places_per_batch must be >= 1, got {places_per_batch}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
        self.groups = groups
        self.places_per_batch = min(places_per_batch, len(groups))
        self.drop_last = drop_last
        self.rank, self.world_size = rank, world_size
        self.rng = np.random.default_rng(seed)

    def _num_batches(self) -> int:
        n = len(self.groups) // self.places_per_batch
        if not self.drop_last and len(self.groups) % self.places_per_batch:
            n += 1
        return n

    def __len__(self) -> int:
        return self._num_batches() // self.world_size  # equal on every rank (DDP needs it)

    def __iter__(self) -> Iterator[list[int]]:
        order = self.rng.permutation(len(self.groups))
        for i in range(len(self)):
            b = i * self.world_size + self.rank
            chosen = order[b * self.places_per_batch:(b + 1) * self.places_per_batch]
            yield np.concatenate([self.groups[g] for g in chosen]).tolist()
