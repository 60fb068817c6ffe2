"""Trajectory shards: chunked, compressed HDF5 files of oracle-labelled episodes plus a JSON
manifest.

One shard holds a run of consecutive episodes of one house (``shard-h<house>-e<first>.h5``);
an ``/episodes`` row is one goal segment, and an episode of several goals
(``goals_per_episode``) is a run of rows whose later ones are ``chained``.
Steps of all its episodes are concatenated along one axis so that a window of T steps is one
contiguous slice (a few chunks) per dataset. Every step's ``action`` is the oracle's label; what
was executed from it (``executed``) is the oracle's action too for oracle data, and differs where
a DART or DAgger driver (:mod:`tsgm.data.collect`) or a stop example took another one. Layout
(``FORMAT_VERSION`` 2; H, W = panorama
height/width, K = max detections, N = steps in the shard, E = episodes in the shard)::

    /steps/rgb               (N, H, W, 3) uint8      chunks (chunk_steps, H, W, 3)
    /steps/depth             (N, H, W)    float16    metres (or float32, see ``depth_dtype``)
    /steps/det_boxes         (N, K, 4)    float32    [x0, y0, x1, y1] panorama pixels
    /steps/det_categories    (N, K)       int16      COCO ids, 0 = padding
    /steps/det_scores        (N, K)       float32
    /steps/det_instance_ids  (N, K)       int32      -1 = none
    /steps/det_mask          (N, K)       uint8      1 = a real detection
    /steps/action            (N,)         int8       the oracle's action from this observation
    /steps/executed          (N,)         int8       the action executed from it (the next
                                                     step's previous action)
    /steps/off_path          (N,)         uint8      this pose is not on the oracle's own path
                                                     from the goal segment's start
    /steps/distance_to_goal  (N,)         float32    geodesic metres, at this observation
    /steps/progress          (N,)         float32    p* = clip(1 - d / d_start, 0, 1)
    /steps/goal_sensor       (N,)         uint8      s* = d < success distance (1 m)
    /steps/collided          (N,)         uint8      the move that led here was blocked
    /steps/position          (N, 2)       float32    x, y metres (evaluation/visualisation only)
    /steps/heading           (N,)         float32    radians (evaluation/visualisation only)
    /steps/episode           (N,)         int32      row of the step's episode in /episodes
    /steps/t                 (N,)         int32      step index within its episode
    /episodes/offset         (E,)         int64      first row of the episode in /steps
    /episodes/length         (E,)         int32      its number of steps (final STOP included)
    /episodes/goal_rgb, goal_depth, goal_det_*   (E, ...) as the step fields
    /episodes/episode_index  (E,)   int32   index of the episode within its house (0..P-1)
    /episodes/goal_index     (E,)   int32   the goal segment's place in its episode (0, 1, ...)
    /episodes/chained        (E,)   uint8   1: this row continues the previous row's episode
                                            with a new goal, the memory kept (multi-goal)
    /episodes/reset_seed     (E,)   uint64  seed passed to env.reset (replays the episode's
                                            first segment; a chained row carries its episode's
                                            seed and replays with reset(options={"episode":
                                            <the row's spec>}) after the rows before it)
    /episodes/house_seed, start_position (E,2), start_heading, goal_position (E,2),
              goal_heading, geodesic_distance, euclidean_distance   float64 as in the spec
    /episodes/difficulty, path_type      (E,) int8 codes into DIFFICULTY_LABELS / PATH_TYPES
    /episodes/episode_id                 (E,) utf-8 string
    /episodes/success, truncated (uint8), spl, path_length (float32)  of the executed episode
    /episodes/collisions, off_path_steps, stop_examples   (E,) int32

Big per-step arrays are chunked by ``chunk_steps`` whole frames, small ones by
``SMALL_CHUNK_STEPS`` rows; every dataset is compressed with the shard's compression and carries
HDF5's fletcher32 checksum, so a flipped byte inside a chunk fails loudly when it is read.
File attributes record the format version, house, episode range, sizes, generator and geodesic
versions and the collection config.

A shard is written to ``<name>.tmp``, flushed, fsynced and renamed: a file under a shard's final
name is always complete, and readers never look at ``*.tmp``. The manifest (``manifest.json``)
lists every completed shard with its counts, byte size and sha256, the data-defining config and
the plan (all shard names the config asks for); it is updated under an exclusive file lock, so
several collection processes (Hydra multirun over shard ranges) can share one directory.

Cached encoder features (:mod:`tsgm.data.features`) go *beside* the shards, never into them
(shards stay immutable and keep their checksums): ``features/<encoder_hash>/<shard name>`` with
datasets ``/steps/<key>`` and ``/episodes/<key>`` aligned row for row with the shard (see
:func:`feature_shard_path`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMAT_NAME = "tsgm-trajectories"
FORMAT_VERSION = 2  # 2: executed, off_path, collisions, off_path_steps, stop_examples
MANIFEST_NAME = "manifest.json"
TMP_SUFFIX = ".tmp"
SMALL_CHUNK_STEPS = 256
DIFFICULTY_LABELS = ("easy", "medium", "hard")
PATH_TYPES = ("straight", "curved")
VERIFY_MODES = ("none", "size", "sha256")

# name -> (dtype, trailing shape with symbols H, W, K, is a big image-like field)
STEP_FIELDS: dict[str, tuple[str, tuple[Any, ...], bool]] = {
    "rgb": ("uint8", ("H", "W", 3), True),
    "depth": ("depth", ("H", "W"), True),
    "det_boxes": ("float32", ("K", 4), False),
    "det_categories": ("int16", ("K",), False),
    "det_scores": ("float32", ("K",), False),
    "det_instance_ids": ("int32", ("K",), False),
    "det_mask": ("uint8", ("K",), False),
    "action": ("int8", (), False),
    "executed": ("int8", (), False),
    "off_path": ("uint8", (), False),
    "distance_to_goal": ("float32", (), False),
    "progress": ("float32", (), False),
    "goal_sensor": ("uint8", (), False),
    "collided": ("uint8", (), False),
    "position": ("float32", (2,), False),
    "heading": ("float32", (), False),
    "episode": ("int32", (), False),
    "t": ("int32", (), False),
}
GOAL_FIELDS: dict[str, tuple[str, tuple[Any, ...], bool]] = {
    f"goal_{k}": v for k, v in STEP_FIELDS.items() if k in ("rgb", "depth") or k.startswith("det_")
}
EPISODE_FIELDS: dict[str, tuple[str, tuple[Any, ...], bool]] = {
    **GOAL_FIELDS,
    "offset": ("int64", (), False),
    "length": ("int32", (), False),
    "episode_index": ("int32", (), False),
    "goal_index": ("int32", (), False),
    "chained": ("uint8", (), False),
    "reset_seed": ("uint64", (), False),
    "house_seed": ("int64", (), False),
    "start_position": ("float64", (2,), False),
    "start_heading": ("float64", (), False),
    "goal_position": ("float64", (2,), False),
    "goal_heading": ("float64", (), False),
    "geodesic_distance": ("float64", (), False),
    "euclidean_distance": ("float64", (), False),
    "difficulty": ("int8", (), False),
    "path_type": ("int8", (), False),
    "episode_id": ("str", (), False),
    "success": ("uint8", (), False),
    "truncated": ("uint8", (), False),
    "spl": ("float32", (), False),
    "path_length": ("float32", (), False),
    "collisions": ("int32", (), False),
    "off_path_steps": ("int32", (), False),
    "stop_examples": ("int32", (), False),
}


class ShardError(ValueError):
    """A shard that is missing, truncated, corrupt or inconsistent with its manifest.

    ``path`` names the file and ``reason`` says what is wrong."""

    def __init__(self, path: str | Path, reason: str, message: str | None = None) -> None:
        self.path = Path(path)
        self.reason = reason
        self.bad: dict[str, str] = {str(self.path): reason}
        super().__init__(message or f"bad trajectory shard {self.path}: {reason}")


class ManifestError(ValueError):
    """A missing or malformed manifest, or one written by an incompatible config/version."""


@dataclass(frozen=True)
class StorageConfig:
    """How shards are stored (part of the data-defining config: it changes the bytes)."""

    compression: str | None = "gzip"  # gzip | lzf | None
    compression_level: int | None = 1  # gzip only (1-9)
    chunk_steps: int = 8  # frames per chunk of the image-like datasets
    depth_dtype: str = "float16"  # float16 (<= 0.05 % relative error) | float32

    def __post_init__(self) -> None:
        if self.compression not in ("gzip", "lzf", None):
            raise ValueError(f"compression must be gzip, lzf or None, got {self.compression!r}")
        if self.depth_dtype not in ("float16", "float32"):
            raise ValueError(f"depth_dtype must be float16 or float32, got {self.depth_dtype!r}")
        if self.chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, got {self.chunk_steps}")

    def filters(self) -> dict[str, Any]:
        """h5py ``create_dataset`` keyword arguments for the compression filters."""
        if self.compression is None:
            return {"fletcher32": True}
        opts = self.compression_level if self.compression == "gzip" else None
        return {"compression": self.compression, "compression_opts": opts, "fletcher32": True}


@dataclass(frozen=True)
class ShardInfo:
    """A completed shard as the manifest lists it."""

    name: str
    house_seed: int
    episode_start: int
    episodes: int
    steps: int
    successes: int
    bytes: int
    sha256: str
    written: str = ""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, name: str, d: Mapping[str, Any]) -> ShardInfo:
        try:
            return cls(
                name=name,
                house_seed=int(d["house_seed"]),
                episode_start=int(d["episode_start"]),
                episodes=int(d["episodes"]),
                steps=int(d["steps"]),
                successes=int(d["successes"]),
                bytes=int(d["bytes"]),
                sha256=str(d["sha256"]),
                written=str(d.get("written", "")),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ManifestError(f"manifest entry for shard {name!r} is malformed: {e!r}") from None


def shard_name(house_seed: int, episode_start: int) -> str:
    """File name of the shard holding episodes ``episode_start, ...`` of ``house_seed``."""
    return f"shard-h{house_seed}-e{episode_start:04d}.h5"


def tmp_path(path: str | Path) -> Path:
    """The temporary name a shard is written under before its atomic rename."""
    path = Path(path)
    return path.with_name(path.name + TMP_SUFFIX)


def feature_shard_path(root: str | Path, encoder_hash: str, name: str) -> Path:
    """Where cached encoder features for shard ``name`` live (:mod:`tsgm.data.features`).

    Features are sidecar files keyed by the encoder checkpoint's hash, aligned row for row with
    the shard's ``/steps`` and ``/episodes``; shards themselves are never modified."""
    return Path(root) / "features" / encoder_hash / name


def sha256_file(path: str | Path, block: int = 1 << 22) -> str:
    """Hex sha256 of a file, read in 4 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def _dims(shape: tuple[Any, ...], dims: Mapping[str, int]) -> tuple[int, ...]:
    return tuple(dims[s] if isinstance(s, str) else s for s in shape)


def _dtype(kind: str, depth_dtype: str) -> Any:
    if kind == "depth":
        return np.dtype(depth_dtype)
    if kind == "str":
        return h5py.string_dtype("utf-8")
    return np.dtype(kind)


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------------------------
# writer


class ShardWriter:
    """Writes one shard: ``add_episode`` per episode, then ``finish`` (atomic rename).

    Used as a context manager, an exception (or a kill) leaves only the ``.tmp`` file, which
    readers ignore and the next run removes. ``dims`` gives H, W and K."""

    def __init__(
        self,
        path: str | Path,
        *,
        house_seed: int,
        episode_start: int,
        dims: Mapping[str, int],
        storage: StorageConfig,
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        self.tmp = tmp_path(self.path)
        self.house_seed = int(house_seed)
        self.episode_start = int(episode_start)
        self.dims = dict(dims)
        self.storage = storage
        self.tmp.unlink(missing_ok=True)  # a leftover of a killed run
        self._file: h5py.File | None = h5py.File(self.tmp, "w")
        self._steps = 0
        self._episodes = 0
        self._successes = 0
        f = self._file
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["house_seed"] = self.house_seed
        f.attrs["episode_start"] = self.episode_start
        for k in ("H", "W", "K"):
            f.attrs[k] = int(self.dims[k])
        f.attrs["depth_dtype"] = storage.depth_dtype
        f.attrs["difficulty_labels"] = json.dumps(DIFFICULTY_LABELS)
        f.attrs["path_type_labels"] = json.dumps(PATH_TYPES)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v, sort_keys=True)
        filters = storage.filters()
        for group, fields in (("steps", STEP_FIELDS), ("episodes", EPISODE_FIELDS)):
            g = f.create_group(group)
            for name, (kind, shape, big) in fields.items():
                tail = _dims(shape, self.dims)
                rows = storage.chunk_steps if big and group == "steps" else SMALL_CHUNK_STEPS
                if group == "episodes" and big:
                    rows = 1  # one goal panorama is read per item
                g.create_dataset(
                    name,
                    shape=(0, *tail),
                    maxshape=(None, *tail),
                    dtype=_dtype(kind, storage.depth_dtype),
                    chunks=(rows, *tail),
                    track_times=False,  # byte-identical files for identical data
                    **(filters if kind != "str" else {}),  # vlen strings take no filters
                )

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._file is not None:  # not finished: drop the temporary file
            self._file.close()
            self._file = None
            self.tmp.unlink(missing_ok=True)

    @staticmethod
    def _append(ds: h5py.Dataset, values: np.ndarray) -> None:
        n = ds.shape[0]
        ds.resize(n + len(values), axis=0)
        ds[n:] = values

    def add_episode(self, steps: Mapping[str, np.ndarray], episode: Mapping[str, Any]) -> None:
        """Append one episode: ``steps`` maps every STEP_FIELDS key except ``episode``/``t`` to
        an (L, ...) array; ``episode`` maps every EPISODE_FIELDS key except ``offset``/``length``
        to its value."""
        assert self._file is not None, "add_episode after finish"
        length = len(steps["action"])
        if length == 0:
            raise ValueError("an episode needs at least one step")
        g, e = self._file["steps"], self._file["episodes"]
        row = self._episodes
        full = {
            **steps,
            "episode": np.full(length, row, np.int32),
            "t": np.arange(length, dtype=np.int32),
        }
        for name in STEP_FIELDS:
            arr = np.asarray(full[name])
            if len(arr) != length:
                raise ValueError(f"step field {name!r} has {len(arr)} rows, expected {length}")
            self._append(g[name], arr.astype(g[name].dtype, copy=False))
        meta = {**episode, "offset": self._steps, "length": length}
        for name in EPISODE_FIELDS:
            value = meta[name]
            if name in ("difficulty", "path_type") and isinstance(value, str):
                labels = DIFFICULTY_LABELS if name == "difficulty" else PATH_TYPES
                value = labels.index(value)
            dtype = object if name == "episode_id" else e[name].dtype
            self._append(e[name], np.array([value], dtype=dtype))
        self._steps += length
        self._episodes += 1
        self._successes += int(bool(episode["success"]))

    def finish(self) -> ShardInfo:
        """Close, fsync, checksum and atomically rename the shard to its final name."""
        assert self._file is not None, "finish called twice"
        f = self._file
        f.attrs["episodes"] = self._episodes
        f.attrs["steps"] = self._steps
        f.flush()
        f.close()
        self._file = None
        with open(self.tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        digest = sha256_file(self.tmp)
        size = self.tmp.stat().st_size
        os.replace(self.tmp, self.path)
        with contextlib.suppress(OSError):  # make the rename durable too
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        return ShardInfo(
            name=self.path.name,
            house_seed=self.house_seed,
            episode_start=self.episode_start,
            episodes=self._episodes,
            steps=self._steps,
            successes=self._successes,
            bytes=size,
            sha256=digest,
            written=utc_now(),
        )


# ----------------------------------------------------------------------------------------------
# manifest


@dataclass
class Manifest:
    """``manifest.json``: the data-defining config, the plan and every completed shard."""

    name: str
    config: dict[str, Any]
    plan: list[str]
    shards: dict[str, ShardInfo] = field(default_factory=dict)
    versions: dict[str, int] = field(default_factory=dict)
    created: str = ""

    def to_json(self) -> dict[str, Any]:
        shards = [self.shards[n] for n in self.plan if n in self.shards]
        shards += [s for n, s in sorted(self.shards.items()) if n not in set(self.plan)]
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "created": self.created,
            "updated": utc_now(),
            "versions": self.versions,
            "config": self.config,
            "plan": self.plan,
            "complete": all(n in self.shards for n in self.plan),
            "totals": {
                "shards": len(self.shards),
                "planned_shards": len(self.plan),
                "episodes": sum(s.episodes for s in self.shards.values()),
                "steps": sum(s.steps for s in self.shards.values()),
                "successes": sum(s.successes for s in self.shards.values()),
                "bytes": sum(s.bytes for s in self.shards.values()),
            },
            "shards": {
                s.name: {k: v for k, v in s.to_json().items() if k != "name"} for s in shards
            },
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any], path: str | Path = MANIFEST_NAME) -> Manifest:
        if d.get("format") != FORMAT_NAME:
            raise ManifestError(
                f"{path}: not a {FORMAT_NAME} manifest (format={d.get('format')!r})"
            )
        if d.get("format_version") != FORMAT_VERSION:
            raise ManifestError(
                f"{path}: format_version {d.get('format_version')!r}, this code reads "
                f"{FORMAT_VERSION}; recollect into a new directory"
            )
        try:
            shards = {n: ShardInfo.from_json(n, s) for n, s in d["shards"].items()}
            return cls(
                name=str(d["name"]),
                config=dict(d["config"]),
                plan=list(d["plan"]),
                shards=shards,
                versions=dict(d.get("versions", {})),
                created=str(d.get("created", "")),
            )
        except (KeyError, TypeError, AttributeError) as e:
            raise ManifestError(f"{path}: malformed manifest ({e!r})") from None

    @property
    def complete(self) -> bool:
        return all(n in self.shards for n in self.plan)


def manifest_path(root: str | Path) -> Path:
    return Path(root) / MANIFEST_NAME


def read_manifest(root: str | Path) -> Manifest:
    """Load ``<root>/manifest.json``; a missing or unparsable file raises ManifestError."""
    path = manifest_path(root)
    if not path.is_file():
        raise ManifestError(f"no manifest at {path} (was the collection run into this directory?)")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ManifestError(f"{path}: unreadable manifest ({e})") from None
    return Manifest.from_json(data, path)


def write_manifest(root: str | Path, manifest: Manifest) -> Path:
    """Write the manifest atomically (temporary file, fsync, rename)."""
    path = manifest_path(root)
    tmp = tmp_path(path)
    with open(tmp, "w") as f:
        json.dump(manifest.to_json(), f, indent=1)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


@contextlib.contextmanager
def locked_manifest(root: str | Path) -> Iterator[Manifest | None]:
    """Hold the directory's manifest lock; yields the current manifest (None if there is none).

    Callers mutate and :func:`write_manifest` inside the block; the lock serialises concurrent
    collection processes sharing a directory."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "manifest.lock", "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            yield read_manifest(root) if manifest_path(root).exists() else None
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


# ----------------------------------------------------------------------------------------------
# validation and reading


def check_file(path: str | Path, info: ShardInfo | None, verify: str = "size") -> None:
    """Check a shard file against its manifest entry: present, byte size (``verify`` "size"),
    plus the sha256 (``"sha256"``). Raises ShardError naming the file and the mismatch."""
    if verify not in VERIFY_MODES:
        raise ValueError(f"verify must be one of {VERIFY_MODES}, got {verify!r}")
    path = Path(path)
    if not path.is_file():
        raise ShardError(path, "file is missing")
    if info is None or verify == "none":
        return
    size = path.stat().st_size
    if size != info.bytes:
        raise ShardError(path, f"size {size} bytes, manifest says {info.bytes} (truncated?)")
    if verify == "sha256":
        digest = sha256_file(path)
        if digest != info.sha256:
            raise ShardError(path, f"sha256 {digest[:12]}... != manifest {info.sha256[:12]}...")


class LazyHDF5Reader:
    """A read-only HDF5 file opened on first use in each process, so a reader can be pickled
    into DataLoader workers (h5py handles do not cross processes). Subclasses set ``path`` and
    ``error`` (the :class:`ShardError` subclass that names their file)."""

    error: type[ShardError] = ShardError
    path: Path
    _file: h5py.File | None = None
    _pid: int | None = None

    def _handle(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            try:
                self._file = h5py.File(self.path, "r")
            except OSError as e:
                raise self.error(self.path, f"unreadable HDF5 ({e})") from None
            self._pid = os.getpid()
        return self._file

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_file"] = None
        state["_pid"] = None
        return state

    def read(self, group: str, name: str, sel: slice | int) -> np.ndarray:
        """``/<group>/<name>[sel]``; a chunk that fails to decompress or checksum (fletcher32)
        raises ``error`` naming the file and dataset."""
        try:
            return self._handle()[group][name][sel]
        except (OSError, KeyError, ValueError, RuntimeError) as e:
            raise self.error(self.path, f"reading /{group}/{name}[{sel}] failed: {e}") from None


class ShardReader(LazyHDF5Reader):
    """Read access to one validated shard.

    Opening checks the structure (readable HDF5, format version, every dataset present with the
    right shape and dtype, offsets consistent, counts as the manifest says) and loads the small
    per-episode table into memory; step data are read lazily by slice. The h5py handle is
    opened on first use in each process (so a reader can be pickled into DataLoader workers)."""

    def __init__(self, path: str | Path, info: ShardInfo | None = None) -> None:
        self.path = Path(path)
        self.info = info
        try:
            with h5py.File(self.path, "r") as f:
                self._validate(f)
                e = f["episodes"]
                self.episodes: dict[str, np.ndarray] = {
                    k: e[k][()] for k in EPISODE_FIELDS if k not in GOAL_FIELDS
                }
                self.attrs = {k: _attr(v) for k, v in f.attrs.items()}
        except ShardError:
            raise
        except (OSError, KeyError, ValueError, RuntimeError) as e:
            raise ShardError(self.path, f"unreadable HDF5 ({type(e).__name__}: {e})") from None
        self.episodes["episode_id"] = np.array(
            [x.decode() if isinstance(x, bytes) else str(x) for x in self.episodes["episode_id"]]
        )
        self.num_episodes = len(self.episodes["length"])
        self.num_steps = int(self.attrs["steps"])
        self.dims = {k: int(self.attrs[k]) for k in ("H", "W", "K")}

    def _validate(self, f: h5py.File) -> None:
        bad = lambda reason: ShardError(self.path, reason)
        if f.attrs.get("format") != FORMAT_NAME:
            raise bad(f"not a {FORMAT_NAME} file (format attribute {f.attrs.get('format')!r})")
        if int(f.attrs.get("format_version", -1)) != FORMAT_VERSION:
            raise bad(f"format_version {f.attrs.get('format_version')!r} != {FORMAT_VERSION} "
                      "(written by an older tsgm-collect: collect the data again)")
        for k in ("H", "W", "K", "steps", "episodes", "depth_dtype"):
            if k not in f.attrs:
                raise bad(f"attribute {k!r} missing (the writer never finished)")
        dims = {k: int(f.attrs[k]) for k in ("H", "W", "K")}
        n, m = int(f.attrs["steps"]), int(f.attrs["episodes"])
        depth_dtype = str(_attr(f.attrs["depth_dtype"]))
        for group, fields, rows in (("steps", STEP_FIELDS, n), ("episodes", EPISODE_FIELDS, m)):
            if group not in f:
                raise bad(f"group /{group} missing")
            for name, (kind, shape, _) in fields.items():
                if name not in f[group]:
                    raise bad(f"dataset /{group}/{name} missing")
                ds = f[group][name]
                want = (rows, *_dims(shape, dims))
                if ds.shape != want:
                    raise bad(f"/{group}/{name} has shape {ds.shape}, expected {want}")
                if kind != "str" and ds.dtype != _dtype(kind, depth_dtype):
                    raise bad(f"/{group}/{name} has dtype {ds.dtype}, expected {kind}")
        if self.info is not None and (n, m) != (self.info.steps, self.info.episodes):
            raise bad(
                f"{n} steps / {m} episodes, manifest says {self.info.steps} / {self.info.episodes}"
            )
        offsets = f["episodes/offset"][()]
        lengths = f["episodes/length"][()].astype(np.int64)
        if m and (
            offsets[0] != 0
            or np.any(offsets[1:] != offsets[:-1] + lengths[:-1])
            or offsets[-1] + lengths[-1] != n
            or np.any(lengths < 1)
        ):
            raise bad("episode offsets/lengths do not tile /steps")

    def read_steps(self, episode: int, start: int, stop: int, keys: list[str]) -> dict:
        """Step fields ``keys`` of rows ``start:stop`` (relative to the episode's first step)."""
        off = int(self.episodes["offset"][episode])
        sl = slice(off + start, off + stop)
        return {k: self.read("steps", k, sl) for k in keys}

    def read_goal(self, episode: int, keys: list[str]) -> dict:
        """Goal fields ``keys`` (``goal_rgb``, ``goal_depth``, ``goal_det_*``) of an episode."""
        return {k: self.read("episodes", k, episode) for k in keys}


def _attr(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def open_shards(
    root: str | Path, verify: str = "size", on_error: str = "raise"
) -> tuple[Manifest, list[ShardReader], dict[str, str]]:
    """Open every shard the manifest lists, validating each.

    ``verify``: "none" | "size" (byte size, default: instant) | "sha256" (full checksum).
    Every shard is checked before anything is raised, so the error lists all bad shards; with
    ``on_error="skip"`` bad shards are left out (a warning names them) and the good ones load.
    Returns (manifest, readers of the good shards in plan order, {bad path: reason})."""
    import warnings

    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    root = Path(root)
    manifest = read_manifest(root)
    readers: list[ShardReader] = []
    bad: dict[str, str] = {}
    order = [n for n in manifest.plan if n in manifest.shards]
    order += sorted(set(manifest.shards) - set(order))
    for name in order:
        info = manifest.shards[name]
        path = root / name
        try:
            check_file(path, info, verify)
            readers.append(ShardReader(path, info))
        except ShardError as e:
            bad[str(e.path)] = e.reason
    if bad:
        lines = "\n".join(f"  {p}: {r}" for p, r in bad.items())
        msg = (
            f"{len(bad)} of {len(order)} shards in {root} are bad:\n{lines}\n"
            f"(the other {len(readers)} are fine; rerun the collection into the same directory "
            "to recollect the bad ones, or pass on_error='skip')"
        )
        if on_error == "raise":
            if len(bad) == 1:
                ((p, r),) = bad.items()
                raise ShardError(p, r, f"bad trajectory shard {p}: {r}\n{msg}")
            err = ShardError(root, f"{len(bad)} bad shards", f"bad trajectory shards: {msg}")
            err.bad = bad
            raise err
        warnings.warn(msg, stacklevel=2)
    if not manifest.complete:
        missing = len([n for n in manifest.plan if n not in manifest.shards])
        warnings.warn(
            f"{root}: collection incomplete, {missing} of {len(manifest.plan)} planned shards "
            "not written yet (rerun the collection to finish)",
            stacklevel=2,
        )
    return manifest, readers, bad


MIXABLE_ENV_KEYS = frozenset({"max_steps"})
"""Env options collections may differ in and still be trained on together."""


def check_mixable(roots: Sequence[str | Path], manifests: Sequence[Manifest]) -> None:
    """Raise a ManifestError unless collections can be trained on together: the same code
    versions (generator, geodesics, motion) and the same env options (detector, motion rule,
    detection sizes, oracle stop radius). Who drove the episodes (oracle, DART, a DAgger round),
    the houses, the seeds and the episode step cap (``env.max_steps``: it ends episodes, it
    changes no observation or label) may differ: that is what an aggregate is."""
    first_root, first = Path(roots[0]), manifests[0]
    for root, m in zip(roots[1:], manifests[1:], strict=True):
        fields = [(f"versions.{k}", first.versions.get(k), m.versions.get(k))
                  for k in sorted(set(first.versions) | set(m.versions))]
        env0, env = first.config.get("env", {}), m.config.get("env", {})
        fields += [(f"config.env.{k}", env0.get(k), env.get(k))
                   for k in sorted(set(env0) | set(env)) if k not in MIXABLE_ENV_KEYS]
        for name, want, got in fields:
            if want != got:
                raise ManifestError(
                    f"{manifest_path(root)}: {name} is {got!r}, but "
                    f"{manifest_path(first_root)} has {want!r}: collections made with different "
                    "env versions or options cannot be trained on together (collect them again "
                    "with the same code and env options)"
                )


def open_collections(
    roots: Sequence[str | Path], verify: str = "size", on_error: str = "raise"
) -> tuple[list[Manifest], list[list[ShardReader]], dict[str, str]]:
    """:func:`open_shards` for each collection directory of an aggregate, after
    :func:`check_mixable`; returns the manifests, each one's readers, and every bad shard."""
    if not roots:
        raise ValueError("no collection directories given")
    manifests = [read_manifest(r) for r in roots]
    check_mixable(roots, manifests)
    out_m, out_r, bad = [], [], {}
    for root in roots:
        m, readers, b = open_shards(root, verify, on_error)
        out_m.append(m)
        out_r.append(readers)
        bad.update(b)
    return out_m, out_r, bad


def validate_directory(root: str | Path, verify: str = "sha256") -> dict[str, str]:
    """Check every shard of a directory (default: full checksums); returns {bad path: reason}."""
    _, readers, bad = open_shards(root, verify=verify, on_error="skip")
    for r in readers:
        r.close()
    return bad


def main(argv: list[str] | None = None) -> int:
    """``python -m tsgm.data.shards validate DIR [--verify sha256|size]``."""
    import argparse
    import warnings

    p = argparse.ArgumentParser(prog="python -m tsgm.data.shards")
    sub = p.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("validate", help="check every shard of a collection directory")
    v.add_argument("root")
    v.add_argument("--verify", default="sha256", choices=VERIFY_MODES)
    args = p.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bad = validate_directory(args.root, args.verify)
    m = read_manifest(args.root)
    total = m.to_json()["totals"]
    print(
        f"{args.root}: {total['shards']}/{total['planned_shards']} shards, "
        f"{total['episodes']} episodes, {total['steps']} steps, {total['bytes'] / 1e6:.1f} MB"
    )
    for path, reason in bad.items():
        print(f"BAD {path}: {reason}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
