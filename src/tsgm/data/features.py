"""Cached frozen-encoder features: sidecar HDF5 files beside a collection's trajectory shards.

The graph encoders of the BC stage are frozen (:class:`tsgm.models.agent.GraphEncoders`): their
features of a frame never change during training, so behaviour cloning can read them instead of
recomputing them every epoch. :func:`cache_features` writes, for every shard of a collection,
``features/<encoder_hash>/<shard name>`` (:func:`tsgm.data.shards.feature_shard_path`)::

    /steps/graph_image_features     (N, Di)     float32   aligned row for row with /steps
    /steps/graph_object_features    (N, K, Do)  float32   zeros where det_mask is 0
    /episodes/graph_goal_features   (E, Di)     float32   aligned with /episodes
    /padding/graph_goal_features    (Di,)       float32   of the all-zero goal of a padding item

The features are computed by the live path's own functions,
:meth:`GraphEncoders.encode_frames` (one backbone pass for a shared encoder), on the same inputs
(uint8 RGB, float32 depth and boxes, bool masks), so a graph built from cached features equals the
graph built live (tested). ``Do`` is 1, all zeros, for encoders without an object encoder (as
:meth:`GraphEncoders.encode_batch`); the padding goal feature is what the live path computes
for an idle lane's all-zero goal panorama, so padded lanes match too. Shards are never modified.

``<encoder_hash>`` (:func:`encoder_hash`) is a sha256 over the encoders' recorded architecture,
their module structure and every tensor of their ``state_dict`` (the fitted descriptor mean
included): other weights or another fit give another directory, so several encoders coexist.
Each file is written under ``<name>.tmp``, fsynced and renamed (a kill leaves no file under a
final name that is not whole); ``manifest.json`` of the directory lists the encoder's arch, its
hash and every finished file with its row counts, byte size and sha256. Reruns skip the files
that are complete; a bad one is recomputed (with a warning naming it). Writers of one directory
are serialised by a file lock (DDP ranks of one run, several runs on one collection).

Readers (:class:`FeatureReader`, ``TrajectoryDataset(features_dir=...)``) check every file
against its shard and the manifest when opening: present, byte size, readable HDF5, row counts,
detection slots and shard checksum; any mismatch raises :class:`FeatureError` naming the file.
Datasets carry HDF5's fletcher32 checksum, so a corrupt chunk fails when it is read.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import hashlib
import json
import os
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np
import torch

from tsgm.data.shards import (
    LazyHDF5Reader,
    ShardError,
    ShardReader,
    feature_shard_path,
    open_shards,
    sha256_file,
    tmp_path,
    utc_now,
)

if TYPE_CHECKING:  # the models import nothing from here; avoid a hard import cycle
    from tsgm.models.agent import GraphEncoders

__all__ = [
    "EPISODE_FEATURES",
    "FEATURES_FORMAT",
    "FEATURES_VERSION",
    "STEP_FEATURES",
    "FeatureError",
    "FeatureReader",
    "cache_features",
    "encoder_hash",
    "features_dir",
    "open_features",
    "read_feature_manifest",
]

FEATURES_FORMAT = "tsgm-features"
FEATURES_VERSION = 1
MANIFEST_NAME = "manifest.json"
LOCK_NAME = "features.lock"
STEP_FEATURES = ("graph_image_features", "graph_object_features")
EPISODE_FEATURES = ("graph_goal_features",)
CHUNK_ROWS = 256  # rows per HDF5 chunk of the feature datasets


class FeatureError(ShardError):
    """A cached-feature file that is missing, truncated, corrupt or does not match its shard
    (``path`` names the file, ``reason`` says what is wrong)."""

    def __init__(self, path: str | Path, reason: str, message: str | None = None) -> None:
        super().__init__(path, reason, message or f"bad cached-feature file {path}: {reason}")


# ------------------------------------------------------------------------------------ identity


def _arch_for_hash(arch: Any) -> Any:
    """The recorded arch without file paths: the weights are hashed, not where they came from."""
    if isinstance(arch, Mapping):
        return {k: _arch_for_hash(v) for k, v in sorted(arch.items()) if k != "path"}
    if isinstance(arch, (list, tuple)):
        return [_arch_for_hash(v) for v in arch]
    return arch


def encoder_hash(encoders: GraphEncoders, length: int = 16) -> str:
    """Short hex sha256 identifying what the frozen encoders compute: the feature format
    version, their recorded arch (paths left out), their module structure (``repr``) and the
    name, dtype, shape and bytes of every ``state_dict`` tensor, the fitted descriptor mean
    and the ``fitted`` flag included."""
    h = hashlib.sha256()
    h.update(f"{FEATURES_FORMAT} {FEATURES_VERSION}\n".encode())
    h.update(json.dumps(_arch_for_hash(encoders.arch), sort_keys=True, default=str).encode())
    h.update(repr(encoders).encode())
    for name, t in sorted(encoders.state_dict().items()):
        t = t.detach().to("cpu").contiguous().reshape(-1)
        h.update(f"\n{name} {t.dtype} {tuple(t.shape)}\n".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:length]


def features_dir(root: str | Path, encoders_or_hash: GraphEncoders | str) -> Path:
    """``<root>/features/<encoder hash>``: where :func:`cache_features` writes for these
    encoders (or this hash)."""
    h = encoders_or_hash if isinstance(encoders_or_hash, str) else encoder_hash(encoders_or_hash)
    return feature_shard_path(root, h, "x").parent


# ------------------------------------------------------------------------------------ manifest


def _manifest_path(directory: Path) -> Path:
    return Path(directory) / MANIFEST_NAME


def read_feature_manifest(directory: str | Path) -> dict[str, Any]:
    """The ``manifest.json`` of a features directory; missing or malformed: FeatureError."""
    path = _manifest_path(Path(directory))
    if not path.is_file():
        raise FeatureError(path, "no features manifest (run tsgm.data.features.cache_features)")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FeatureError(path, f"unreadable manifest ({e})") from None
    if data.get("format") != FEATURES_FORMAT or data.get("format_version") != FEATURES_VERSION:
        raise FeatureError(path, f"not a {FEATURES_FORMAT} v{FEATURES_VERSION} manifest "
                                 f"(format={data.get('format')!r}, "
                                 f"version={data.get('format_version')!r})")
    if not isinstance(data.get("files"), dict):
        raise FeatureError(path, "malformed manifest (no 'files' table)")
    return data


def _write_manifest(directory: Path, data: dict[str, Any]) -> None:
    path = _manifest_path(directory)
    tmp = tmp_path(path)
    data = {**data, "updated": utc_now()}
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / LOCK_NAME, "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


# ------------------------------------------------------------------------------------ reading


def _shard_sha(reader: ShardReader) -> str:
    return reader.info.sha256 if reader.info is not None else ""


class FeatureReader(LazyHDF5Reader):
    """Read access to the cached features of one shard, validated against it on opening:
    present, byte size as the manifest entry ``info`` says, readable HDF5 of this format, the
    encoder hash of its directory, computed from this shard (its sha256), row counts equal to
    the shard's ``/steps`` and ``/episodes``, K detection slots. Any mismatch: FeatureError
    naming the file. Like :class:`ShardReader`, the h5py handle opens lazily per process."""

    error = FeatureError

    def __init__(self, path: str | Path, shard: ShardReader,
                 info: Mapping[str, Any] | None = None) -> None:
        self.path = Path(path)
        bad = lambda reason: FeatureError(self.path, reason)
        if not self.path.is_file():
            raise bad("file is missing (run tsgm.data.features.cache_features for this "
                      "collection and these encoders)")
        if info is not None:
            size = self.path.stat().st_size
            if size != int(info["bytes"]):
                raise bad(f"size {size} bytes, manifest says {info['bytes']} (truncated?)")
        try:
            with h5py.File(self.path, "r") as f:
                attrs = dict(f.attrs)
                shapes = {f"{g}/{k}": (f[g][k].shape, f[g][k].dtype)
                          for g, keys in (("steps", STEP_FEATURES), ("episodes", EPISODE_FEATURES),
                                          ("padding", EPISODE_FEATURES))
                          for k in keys if g in f and k in f[g]}
                self.pad_goal = f["padding/graph_goal_features"][()] if (
                    "padding/graph_goal_features" in shapes) else None
        except OSError as e:
            raise bad(f"unreadable HDF5, truncated or corrupt ({e})") from None
        if attrs.get("format") != FEATURES_FORMAT:
            raise bad(f"not a {FEATURES_FORMAT} file (format attribute {attrs.get('format')!r})")
        if int(attrs.get("format_version", -1)) != FEATURES_VERSION:
            raise bad(f"format_version {attrs.get('format_version')!r} != {FEATURES_VERSION}")
        if "steps" not in attrs:
            raise bad("attribute 'steps' missing (the writer never finished)")
        if str(attrs.get("encoder_hash")) != self.path.parent.name:
            raise bad(f"written for encoders {attrs.get('encoder_hash')!r}, not for "
                      f"{self.path.parent.name!r} (its directory)")
        shard_sha = _shard_sha(shard)
        if shard_sha and str(attrs.get("shard_sha256")) != shard_sha:
            raise bad(f"computed from another version of shard {shard.path.name} (shard sha256 "
                      f"{str(attrs.get('shard_sha256'))[:12]}..., the shard is "
                      f"{shard_sha[:12]}...): rerun cache_features")
        n, m, k = shard.num_steps, shard.num_episodes, shard.dims["K"]
        for key, rows in (("steps/graph_image_features", n),
                          ("steps/graph_object_features", n),
                          ("episodes/graph_goal_features", m)):
            if key not in shapes:
                raise bad(f"dataset /{key} missing")
            shape, dtype = shapes[key]
            if shape[0] != rows:
                raise bad(f"/{key} has {shape[0]} rows, its shard {shard.path.name} has {rows}")
            if dtype != np.float32:
                raise bad(f"/{key} has dtype {dtype}, expected float32")
        obj_shape = shapes["steps/graph_object_features"][0]
        if len(obj_shape) != 3 or obj_shape[1] != k:
            raise bad(f"/steps/graph_object_features has shape {obj_shape}, expected "
                      f"({n}, {k}, Do)")
        self.image_dim = int(shapes["steps/graph_image_features"][0][1])
        self.object_dim = int(obj_shape[2])
        for key in ("episodes/graph_goal_features", "padding/graph_goal_features"):
            if key not in shapes:
                raise bad(f"dataset /{key} missing")
            if shapes[key][0][-1:] != (self.image_dim,):
                raise bad(f"/{key} and /steps/graph_image_features disagree on the image "
                          f"feature size")
        self.num_steps, self.num_episodes, self.K = n, m, k

    def read_steps(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Step features of shard rows ``start:stop`` (absolute rows of ``/steps``)."""
        return {k: self.read("steps", k, slice(start, stop)) for k in STEP_FEATURES}

    def read_goal(self, episode: int) -> dict[str, np.ndarray]:
        """Episode features of shard episode row ``episode``."""
        return {k: self.read("episodes", k, episode) for k in EPISODE_FEATURES}

    def padding_goal(self) -> dict[str, np.ndarray]:
        """Episode features of a padding item (its all-zero goal panorama)."""
        return {"graph_goal_features": np.asarray(self.pad_goal, np.float32)}


def open_features(directory: str | Path, shards: list[ShardReader]) -> list[FeatureReader]:
    """A :class:`FeatureReader` per shard (same order), checked against the directory's
    manifest; a missing manifest, entry or file raises FeatureError naming it."""
    directory = Path(directory)
    manifest = read_feature_manifest(directory)
    readers = []
    for shard in shards:
        path = directory / shard.path.name
        info = manifest["files"].get(shard.path.name)
        if info is None:
            raise FeatureError(path, f"shard {shard.path.name} has no cached features in "
                                     f"{directory} (rerun cache_features)")
        readers.append(FeatureReader(path, shard, info))
    dims = {(r.image_dim, r.object_dim) for r in readers}
    if len(dims) > 1:
        raise FeatureError(directory, f"feature files disagree on (Di, Do): {sorted(dims)}")
    return readers


# ------------------------------------------------------------------------------------ writing


def _frames(reader: ShardReader, start: int, stop: int) -> dict[str, torch.Tensor]:
    """Shard rows ``start:stop`` as the Dataset serves them (uint8 rgb, float32 depth/boxes,
    bool masks): the same inputs the live path gives the encoders."""
    sel = slice(start, stop)
    d = {k: reader.read("steps", k, sel) for k in ("rgb", "depth", "det_boxes", "det_mask")}
    return {"rgb": torch.from_numpy(d["rgb"]),
            "depth": torch.from_numpy(d["depth"].astype(np.float32)),
            "det_boxes": torch.from_numpy(d["det_boxes"].astype(np.float32)),
            "det_mask": torch.from_numpy(d["det_mask"].astype(np.bool_))}


def _write_file(path: Path, reader: ShardReader, encoders: GraphEncoders, digest: str,
                chunk: int, bar: Any) -> dict[str, Any]:
    """Encode one shard into ``path`` (via its temporary name); returns its manifest entry."""
    dev = encoders.fitted.device
    n, m, k = reader.num_steps, reader.num_episodes, reader.dims["K"]
    di, do = encoders.image_dim, max(encoders.object_dim, 1)
    tmp = tmp_path(path)
    tmp.unlink(missing_ok=True)  # a leftover of a killed run
    filters: dict[str, Any] = {"compression": "lzf", "fletcher32": True}
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FEATURES_FORMAT
            f.attrs["format_version"] = FEATURES_VERSION
            f.attrs["encoder_hash"] = digest
            f.attrs["encoder_arch"] = json.dumps(encoders.arch, sort_keys=True, default=str)
            f.attrs["shard"] = reader.path.name
            f.attrs["shard_sha256"] = _shard_sha(reader)
            f.attrs["K"] = k
            f.attrs["image_dim"] = di
            f.attrs["object_dim"] = do

            def dataset(name: str, shape: tuple[int, ...]) -> h5py.Dataset:
                rows = max(1, min(CHUNK_ROWS, shape[0]))
                return f.create_dataset(name, shape=shape, dtype=np.float32,
                                        chunks=(rows, *shape[1:]), track_times=False, **filters)

            img = dataset("steps/graph_image_features", (n, di))
            obj = dataset("steps/graph_object_features", (n, k, do))
            goal = dataset("episodes/graph_goal_features", (m, di))
            for s in range(0, n, chunk):
                e = min(n, s + chunk)
                fr = {key: v.to(dev) for key, v in _frames(reader, s, e).items()}
                fi, fo = encoders.encode_frames(fr["rgb"], fr["depth"], fr["det_boxes"],
                                                fr["det_mask"])
                img[s:e] = fi.float().cpu().numpy()
                if fo is not None:
                    obj[s:e] = fo.float().cpu().numpy()
                else:  # encode_batch's placeholder: one all-zero slot per detection
                    obj[s:e] = np.zeros((e - s, k, do), np.float32)
                bar.update(e - s)
            h, w = reader.dims["H"], reader.dims["W"]
            zeros = torch.zeros(1, h, w, 3, dtype=torch.uint8, device=dev)
            pad = encoders.encode_images(zeros, torch.zeros(1, h, w, device=dev))
            f.create_dataset("padding/graph_goal_features", data=pad[0].float().cpu().numpy(),
                             track_times=False)
            for s in range(0, m, chunk):
                e = min(m, s + chunk)
                rgb = torch.from_numpy(reader.read("episodes", "goal_rgb", slice(s, e))).to(dev)
                depth = torch.from_numpy(reader.read("episodes", "goal_depth", slice(s, e))
                                         .astype(np.float32)).to(dev)
                goal[s:e] = encoders.encode_images(rgb, depth).float().cpu().numpy()
            f.attrs["steps"] = n  # last: a file with these attributes was written to the end
            f.attrs["episodes"] = m
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        entry = {"steps": n, "episodes": m, "bytes": tmp.stat().st_size,
                 "sha256": sha256_file(tmp), "shard_sha256": _shard_sha(reader),
                 "written": utc_now()}
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # make the rename durable too
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return entry


def cache_features(root: str | Path, encoders: GraphEncoders, chunk: int = 32,
                   progress: bool = True, device: str | torch.device | None = None,
                   verify: str = "size") -> Path:
    """Write the frozen features of every shard of the collection ``root`` into
    ``<root>/features/<encoder_hash(encoders)>/`` and return that directory.

    Files already complete (listed in its manifest, matching their shard) are skipped, so a
    rerun (or a resumed BC run with the same encoders) costs only the checks; a bad one is
    recomputed with a warning naming it. ``chunk``: frames per encoder call (as
    ``TSGMAgent.encode_chunk``); ``device``: where to run the encoders (default: theirs; a
    copy is moved); ``verify``: the shards' check (:func:`tsgm.data.shards.open_shards`)."""
    from tqdm.auto import tqdm

    if not bool(encoders.fitted):
        raise RuntimeError("cache_features: the panorama descriptor is not fitted "
                           "(GraphEncoders.fit first)")
    root = Path(root)
    digest = encoder_hash(encoders)
    if device is not None and torch.device(device) != encoders.fitted.device:
        encoders = copy.deepcopy(encoders).to(device)
    out = features_dir(root, digest)
    collection, shards, _ = open_shards(root, verify=verify)  # bad shards raise, naming them
    with _locked(out):
        try:
            manifest = read_feature_manifest(out)
        except FeatureError:  # none yet (or unreadable: rebuilt from the files below)
            manifest = {}
        files: dict[str, Any] = dict(manifest.get("files", {}))
        manifest = {
            "format": FEATURES_FORMAT, "format_version": FEATURES_VERSION,
            "encoder_hash": digest, "encoder_arch": encoders.arch,
            "collection": str(root.resolve()), "collection_name": collection.name,
            "image_dim": encoders.image_dim, "object_dim": max(encoders.object_dim, 1),
            "created": manifest.get("created", utc_now()), "files": files,
        }
        todo = []
        for shard in shards:
            name = shard.path.name
            path = out / name
            if path.exists():
                try:
                    FeatureReader(path, shard, files.get(name))
                except FeatureError as e:
                    warnings.warn(f"{e}; recomputing it", stacklevel=2)
                    path.unlink()
                    files.pop(name, None)
                else:
                    if name not in files:  # killed between the rename and the manifest write
                        files[name] = {"steps": shard.num_steps, "episodes": shard.num_episodes,
                                       "bytes": path.stat().st_size, "sha256": sha256_file(path),
                                       "shard_sha256": _shard_sha(shard), "written": utc_now()}
                    continue
            files.pop(name, None)
            todo.append(shard)
        total = sum(s.num_steps for s in todo)
        with tqdm(total=total, unit="frame", desc=f"features {digest}", dynamic_ncols=True,
                  disable=not progress or not todo) as bar:
            for shard in todo:
                files[shard.path.name] = _write_file(out / shard.path.name, shard, encoders,
                                                     digest, chunk, bar)
                _write_manifest(out, {**manifest, "files": files,
                                      "complete": len(files) >= len(shards)})
        manifest["files"] = dict(sorted(files.items()))
        manifest["complete"] = all(s.path.name in files for s in shards)
        manifest["totals"] = {"files": len(files),
                              "steps": sum(int(v["steps"]) for v in files.values()),
                              "bytes": sum(int(v["bytes"]) for v in files.values())}
        _write_manifest(out, manifest)
    for s in shards:
        s.close()
    return out
