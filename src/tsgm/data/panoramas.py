"""Cached panorama sets for pretraining, rendered with our simulator, and the cache plumbing.

Two sets for ``tsgm-pretrain-image``:

* **trajectory panoramas** (training): in each house, oracle (shortest-path) episodes between
  random navigable start/goal pairs; every ``frame_stride``-th pose along each path is rendered.
  Stored with the trajectory id and step, which the unsupervised loss may use as *temporal*
  adjacency (frames a few actions apart in the same trajectory, as an agent experiences them);
  the poses are stored for inspection only and never reach the loss.
* **place panoramas** (evaluation): ``places_per_house`` random anchors, each with
  ``views_per_place`` poses within ``view_radius`` m in line of sight, random headings, and the
  exact geodesic distance between every two panoramas of a house.

Cache plumbing shared with :mod:`tsgm.data.object_crops`: a cache file lives in
``<cache_dir>/<kind>/<split>-<key>.h5`` where ``key`` hashes everything that determines its
content (kind, format version, house generator version, split, houses, sampling parameters,
seed), so a config change never reuses a stale file and the same config always finds it. A
file is written to a temporary name and renamed when complete, so an interrupted build leaves
nothing behind. A file that cannot be read, is incomplete or describes other parameters raises
:class:`CacheError` naming it; delete it or pass ``data.rebuild=true`` to rebuild it.
Everything is reproducible from the seed: each house draws from ``default_rng([seed, house])``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.utils.data import Dataset

__all__ = [
    "CACHE_FORMAT_VERSION",
    "CacheError",
    "H5Source",
    "append_rows",
    "new_panorama_datasets",
    "make_simulator",
    "PanoramaDataConfig",
    "PlacePanoramas",
    "TrajectoryPanoramas",
    "build_place_panoramas",
    "build_trajectory_panoramas",
    "cache_path",
    "ensure_cache",
    "resolve_houses",
    "sample_places",
]

CACHE_FORMAT_VERSION = 1
DEPTH_SCALE = 1000.0  # depth stored as uint16 millimetres (65.5 m max, houses are < 20 m)


class CacheError(RuntimeError):
    """A cache file that cannot be used; the message names the file and how to fix it."""


# ---------------------------------------------------------------------------- cache plumbing


def resolve_houses(split: str, num_houses: int | None) -> list[int]:
    """The first ``num_houses`` house seeds of ``split`` (all of them for None)."""
    from tsgm.sim.splits import split_seeds

    seeds = split_seeds(split)
    if num_houses is not None:
        if not 1 <= num_houses <= len(seeds):
            raise ValueError(f"num_houses must be in [1, {len(seeds)}] for split {split!r}, "
                             f"got {num_houses}")
        seeds = seeds[:num_houses]
    return seeds


def _resolve_dir(cache_dir: str | Path) -> Path:
    """Relative cache dirs are relative to where the user launched the stage."""
    from hydra.utils import to_absolute_path

    return Path(to_absolute_path(str(cache_dir)))


def cache_path(cache_dir: str | Path, kind: str, split: str, params: dict[str, Any]) -> Path:
    """Where the cache file for ``params`` lives (see the module docstring)."""
    from tsgm.sim import GENERATOR_VERSION

    ident = {"kind": kind, "format": CACHE_FORMAT_VERSION, "generator": GENERATOR_VERSION,
             "split": split, **params}
    key = hashlib.sha1(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:12]
    return _resolve_dir(cache_dir) / kind / f"{split}-{key}.h5"


def _params_json(params: dict[str, Any]) -> str:
    return json.dumps(params, sort_keys=True)


def _validate(path: Path, kind: str, params: dict[str, Any], required: Sequence[str]) -> None:
    hint = "delete it or run with data.rebuild=true to rebuild it"
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("tsgm_cache") != kind or not f.attrs.get("complete", False):
                raise CacheError(f"cache file {path} is not a complete {kind!r} cache; {hint}")
            if int(f.attrs.get("format_version", -1)) != CACHE_FORMAT_VERSION:
                raise CacheError(f"cache file {path} has format version "
                                 f"{f.attrs.get('format_version')}, expected "
                                 f"{CACHE_FORMAT_VERSION}; {hint}")
            if f.attrs.get("params") != _params_json(params):
                raise CacheError(f"cache file {path} was built with other parameters "
                                 f"({f.attrs.get('params')}); {hint}")
            missing = [k for k in required if k not in f]
            if missing:
                raise CacheError(f"cache file {path} lacks datasets {missing}; {hint}")
            n = {f[k].shape[0] for k in required}
            if len(n) != 1:
                raise CacheError(f"cache file {path}: datasets have different lengths {n}; "
                                 f"{hint}")
            for k in required:  # touch the first and last item: truncation shows up here
                ds = f[k]
                if ds.shape[0]:
                    ds[0], ds[ds.shape[0] - 1]  # noqa: B018
    except CacheError:
        raise
    except Exception as err:  # h5py raises OSError / KeyError / RuntimeError on corruption
        raise CacheError(f"cache file {path} is unreadable ({type(err).__name__}: {err}); "
                         f"{hint}") from err


def ensure_cache(
    path: Path,
    kind: str,
    params: dict[str, Any],
    required: Sequence[str],
    build: Callable[[h5py.File], None],
    rebuild: bool = False,
    log: Callable[[str], None] = print,
) -> Path:
    """Return ``path`` after building it with ``build(h5file)`` if absent (or ``rebuild``);
    an existing file is validated (:class:`CacheError` naming it when unusable)."""
    if path.exists() and not rebuild:
        _validate(path, kind, params, required)
        log(f"using cached {kind} data {path}")
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    t0 = time.perf_counter()
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["tsgm_cache"] = kind
            f.attrs["format_version"] = CACHE_FORMAT_VERSION
            f.attrs["params"] = _params_json(params)
            build(f)
            f.attrs["complete"] = True
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
    log(f"built {kind} data {path} in {time.perf_counter() - t0:.1f} s")
    _validate(path, kind, params, required)
    return path


class H5Source:
    """Lazy, fork-safe reader of a cache file: the file is opened on first use in each process
    (h5py handles must not cross a fork), reads take index arrays in any order."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file: h5py.File | None = None
        self._pid = -1

    @property
    def file(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def read(self, name: str, index: NDArray[np.int64] | Sequence[int]) -> NDArray:
        """``dataset[index]`` for arbitrary (unsorted, repeated) indices."""
        idx = np.asarray(index, dtype=np.int64)
        uniq, inverse = np.unique(idx, return_inverse=True)
        return self.file[name][uniq][inverse]  # h5py wants increasing indices

    def array(self, name: str) -> NDArray:
        return self.file[name][()]

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_file": None, "_pid": -1}


# ---------------------------------------------------------------------------- sampling


def sample_places(
    house: Any,
    rng: np.random.Generator,
    num_places: int,
    views_per_place: int,
    radius: float,
) -> NDArray[np.float64]:
    """Poses ``(num_places * views_per_place, 4)`` = (place, x, y, heading): per place a random
    navigable anchor in the house's free space (the anchor is the first view) and further views
    within ``radius`` m of it, navigable and in straight line of sight (so usually in the same
    room), each with a uniformly random heading."""
    grid = house.navgrid
    anchors = grid.sample_navigable(rng, component=house.free_space, size=num_places)
    out = np.zeros((num_places, views_per_place, 4))
    for p, a in enumerate(anchors):
        pts = [a]
        tries = 0
        while len(pts) < views_per_place and tries < 20:
            tries += 1
            m = 4 * (views_per_place - len(pts))
            r = radius * np.sqrt(rng.uniform(0, 1, m))
            t = rng.uniform(-np.pi, np.pi, m)
            cand = a + np.stack([r * np.cos(t), r * np.sin(t)], 1)
            ok = grid.is_navigable(cand) & grid.segments_are_free(a[None], cand)
            pts.extend(cand[ok][: views_per_place - len(pts)])
        while len(pts) < views_per_place:  # a cramped anchor: repeat it (new heading)
            pts.append(a)
        out[p, :, 0] = p
        out[p, :, 1:3] = np.asarray(pts)
        out[p, :, 3] = rng.uniform(-np.pi, np.pi, views_per_place)
    return out.reshape(-1, 4)


def new_panorama_datasets(f: h5py.File, h: int, w: int) -> None:
    f.create_dataset("rgb", (0, h, w, 3), np.uint8, maxshape=(None, h, w, 3),
                     chunks=(1, h, w, 3), compression="lzf")
    f.create_dataset("depth", (0, h, w), np.uint16, maxshape=(None, h, w), chunks=(1, h, w),
                     compression="lzf")


def append_rows(f: h5py.File, name: str, values: NDArray) -> None:
    values = np.asarray(values)
    if name not in f:
        f.create_dataset(name, data=values, maxshape=(None,) + values.shape[1:],
                         chunks=True if values.ndim == 1 else (1,) + values.shape[1:])
        return
    ds = f[name]
    n = ds.shape[0]
    ds.resize(n + len(values), axis=0)
    ds[n:] = values


def append_panoramas(f: h5py.File, panos: list[Any]) -> None:
    append_rows(f, "rgb", np.stack([p.rgb for p in panos]))
    depth = np.clip(np.stack([p.depth for p in panos]) * DEPTH_SCALE, 0, 65535)
    append_rows(f, "depth", np.round(depth).astype(np.uint16))


# ------------------------------------------------------------------- image pretraining data


@dataclass
class PanoramaDataConfig:
    """Data of ``tsgm-pretrain-image`` (``data.*`` in conf/pretrain_image.yaml)."""

    cache_dir: str = "data/cache"
    rebuild: bool = False
    seed: int = 0
    train_split: str = "train"
    train_houses: int | None = None  # first n houses of the split; None = all
    episodes_per_house: int = 3
    frame_stride: int = 1  # keep every n-th pose of an oracle path
    min_geodesic: float = 1.5  # m, shortest start-goal distance of an episode
    max_steps: int = 200
    eval_split: str = "test"
    eval_houses: int | None = None
    eval_places_per_house: int = 12
    eval_views_per_place: int = 4
    eval_view_radius: float = 0.75  # m

    def train_params(self) -> dict[str, Any]:
        return {"houses": resolve_houses(self.train_split, self.train_houses),
                "episodes_per_house": self.episodes_per_house, "frame_stride": self.frame_stride,
                "min_geodesic": self.min_geodesic, "max_steps": self.max_steps,
                "seed": self.seed}

    def eval_params(self) -> dict[str, Any]:
        return {"houses": resolve_houses(self.eval_split, self.eval_houses),
                "places_per_house": self.eval_places_per_house,
                "views_per_place": self.eval_views_per_place,
                "view_radius": self.eval_view_radius, "seed": self.seed}


def make_simulator() -> Any:
    from tsgm.sim.simulator import Simulator  # renderer imports torch first (GL pitfall)

    return Simulator(cache_size=2)


def build_trajectory_panoramas(
    cfg: PanoramaDataConfig, log: Callable[[str], None] = print
) -> Path:
    """Build (or find) the training trajectory panoramas of ``cfg``; returns the cache path."""
    from tsgm.sim.oracle import rollout_oracle

    params = cfg.train_params()
    path = cache_path(cfg.cache_dir, "trajectory_panoramas", cfg.train_split, params)

    def build(f: h5py.File) -> None:
        sim = make_simulator()
        traj = 0
        try:
            for hi, seed in enumerate(params["houses"]):
                house = sim.load_house(seed)
                rng = np.random.default_rng([cfg.seed, seed, 1])
                grid = house.navgrid
                for _ in range(cfg.episodes_per_house):
                    for _try in range(20):
                        start, goal = grid.sample_navigable(rng, house.free_space, size=2)
                        fld = grid.geodesic_field(goal)
                        if math.isfinite(d := float(fld.distance(start))) and (
                            d >= cfg.min_geodesic
                        ):
                            break
                    res = rollout_oracle(grid, fld, start, float(rng.uniform(-np.pi, np.pi)),
                                         max_steps=cfg.max_steps)
                    keep = np.arange(0, len(res.positions), cfg.frame_stride)
                    panos = [sim.render_at(*res.positions[k], float(res.headings[k]))
                             for k in keep]
                    if "rgb" not in f:
                        new_panorama_datasets(f, *panos[0].rgb.shape[:2])
                    append_panoramas(f, panos)
                    append_rows(f, "house", np.full(len(keep), seed, np.int32))
                    append_rows(f, "traj", np.full(len(keep), traj, np.int32))
                    append_rows(f, "step", keep.astype(np.int32))
                    append_rows(f, "pose", np.concatenate(
                        [res.positions[keep], res.headings[keep, None]], 1).astype(np.float32))
                    traj += 1
                if (hi + 1) % 10 == 0:
                    log(f"  trajectory panoramas: {hi + 1}/{len(params['houses'])} houses")
        finally:
            sim.close()

    return ensure_cache(path, "trajectory_panoramas", params,
                        ["rgb", "depth", "house", "traj", "step", "pose"], build, cfg.rebuild,
                        log)


def build_place_panoramas(cfg: PanoramaDataConfig, log: Callable[[str], None] = print) -> Path:
    """Build (or find) the held-out place panoramas (with geodesic distances) of ``cfg``."""
    params = cfg.eval_params()
    path = cache_path(cfg.cache_dir, "place_panoramas", cfg.eval_split, params)

    def build(f: h5py.File) -> None:
        sim = make_simulator()
        try:
            for seed in params["houses"]:
                house = sim.load_house(seed)
                rng = np.random.default_rng([cfg.seed, seed, 2])
                poses = sample_places(house, rng, cfg.eval_places_per_house,
                                      cfg.eval_views_per_place, cfg.eval_view_radius)
                panos = [sim.render_at(x, y, h) for _, x, y, h in poses]
                if "rgb" not in f:
                    new_panorama_datasets(f, *panos[0].rgb.shape[:2])
                append_panoramas(f, panos)
                append_rows(f, "house", np.full(len(poses), seed, np.int32))
                append_rows(f, "place", poses[:, 0].astype(np.int32))
                append_rows(f, "pose", poses[:, 1:].astype(np.float32))
                xy = poses[:, 1:3]
                geo = np.stack([house.navgrid.geodesic_field(p).distance(xy) for p in xy])
                f.create_dataset(f"geodesic/{seed}", data=np.minimum(geo, geo.T)
                                 .astype(np.float32))
        finally:
            sim.close()

    return ensure_cache(path, "place_panoramas", params, ["rgb", "depth", "house", "place",
                                                          "pose"], build, cfg.rebuild, log)


def _to_tensor(rgb: NDArray[np.uint8], depth: NDArray[np.uint16] | None) -> dict[str, Tensor]:
    out = {"rgb": torch.from_numpy(np.ascontiguousarray(rgb))}
    if depth is not None:
        out["depth"] = torch.from_numpy(depth.astype(np.float32) / DEPTH_SCALE)
    return out


class TrajectoryPanoramas(Dataset):
    """Training panoramas; item ``i`` -> ``{"index", "rgb", "rgb2"[, "depth", "depth2"]}``.

    ``rgb2``/``depth2`` is the second view's source: with ``temporal_window = w > 0``, a frame
    of the same trajectory at most ``w`` kept frames away (drawn uniformly, possibly the frame
    itself); with ``w = 0``, the frame itself (two augmentations of one panorama, as PCL).
    rgb uint8 (H, W, 3), depth float32 metres (H, W).
    """

    def __init__(self, path: str | Path, use_depth: bool, temporal_window: int = 0,
                 seed: int = 0) -> None:
        self.src = H5Source(path)
        self.use_depth = use_depth
        self.window = int(temporal_window)
        traj = self.src.array("traj")
        self.house = self.src.array("house")
        self.n = len(traj)
        # position of each frame inside its trajectory and the trajectory's extent
        starts = np.r_[0, np.flatnonzero(np.diff(traj)) + 1]
        lengths = np.diff(np.r_[starts, self.n])
        self.traj_start = np.repeat(starts, lengths)
        self.traj_len = np.repeat(lengths, lengths)
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.n

    def partner(self, index: NDArray[np.int64]) -> NDArray[np.int64]:
        if self.window <= 0:
            return index
        pos = index - self.traj_start[index]
        lo = np.maximum(pos - self.window, 0)
        hi = np.minimum(pos + self.window, self.traj_len[index] - 1)
        return self.traj_start[index] + self.rng.integers(lo, hi + 1)

    def get_batch(self, index: Sequence[int]) -> dict[str, Tensor]:
        idx = np.asarray(index, dtype=np.int64)
        other = self.partner(idx)
        both = np.concatenate([idx, other])
        rgb = self.src.read("rgb", both)
        depth = self.src.read("depth", both) if self.use_depth else None
        a = _to_tensor(rgb[: len(idx)], None if depth is None else depth[: len(idx)])
        b = _to_tensor(rgb[len(idx):], None if depth is None else depth[len(idx):])
        out = {"index": torch.from_numpy(idx), **a}
        out.update({f"{k}2": v for k, v in b.items()})
        return out

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        batch = self.get_batch([i])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, indices: list[int]) -> dict[str, Tensor]:
        # torch's DataLoader hands a whole batch here (one sorted h5 read instead of many)
        return self.get_batch(indices)


def collate_identity(batch: Any) -> Any:
    """Collate for datasets whose ``__getitems__`` already returns a batch."""
    return batch


class PlacePanoramas:
    """The held-out place panoramas and their per-house geodesic distances (evaluation)."""

    def __init__(self, path: str | Path) -> None:
        self.src = H5Source(path)
        self.house = self.src.array("house")
        self.place = self.src.array("place")
        self.pose = self.src.array("pose")
        self.houses = [int(h) for h in np.unique(self.house)]

    def __len__(self) -> int:
        return len(self.house)

    def geodesic(self, house: int) -> NDArray[np.float32]:
        """``(n_h, n_h)`` geodesic distances (m) between this house's panoramas, in the order
        of ``np.flatnonzero(self.house == house)``."""
        return self.src.file[f"geodesic/{house}"][()]

    def batches(self, batch_size: int, use_depth: bool) -> Iterator[dict[str, Tensor]]:
        for s in range(0, len(self), batch_size):
            idx = np.arange(s, min(s + batch_size, len(self)))
            rgb = self.src.read("rgb", idx)
            depth = self.src.read("depth", idx) if use_depth else None
            yield _to_tensor(rgb, depth)

