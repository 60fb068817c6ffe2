"""Behaviour-cloning data: fixed-length windows of oracle-labelled episodes for truncated BPTT.

The data may span several collection directories (an aggregate: oracle data, DART data, DAgger
rounds), if :func:`tsgm.data.shards.check_mixable` accepts them together.

An episode of L steps is cut into ``ceil(L / T)`` consecutive, non-overlapping windows of
``T = seq_len`` steps; the last one is padded. Item contract (``docs/data.md`` is the reference
the BC trainer relies on; K = max detections, H x W the panorama):

========================  ===============  =======  =============================================
key                       shape            dtype    meaning
========================  ===============  =======  =============================================
rgb                       (T, H, W, 3)     uint8    panorama at step t (the observation acted on)
depth                     (T, H, W)        float32  metres (stored float16: <= 0.05 % error)
det_boxes                 (T, K, 4)        float32  x0, y0, x1, y1 panorama pixels
det_categories            (T, K)           int64    COCO id, 0 = none
det_scores                (T, K)           float32
det_instance_ids          (T, K)           int64    -1 = none
det_mask                  (T, K)           bool     a real detection
action                    (T,)             int64    oracle action a*_t (the label); -100 in
                                                    padding
prev_action               (T,)             int64    the action executed at t-1 (a*_{t-1} for
                                                    oracle data; the driver's under DART or
                                                    DAgger, as the agent sees its own when it
                                                    acts); -1 at the episode's first step and in
                                                    padding (shift by 1 for an embedding)
executed / off_path       (T,)             int64 /  the action executed from step t / its pose
                                           bool     is off the oracle's own path
inflection                (T,)             bool     the label differs from the previous step's
                                                    label (True at an episode's first step and
                                                    after a chained goal's STOP; False in
                                                    padding): Wijmans et al. 2019's weighting
progress                  (T,)             float32  p*_t
goal_sensor               (T,)             float32  s*_t in {0, 1}
distance_to_goal          (T,)             float32  geodesic metres
goal_direction            (T,)             int64    goal-relative labels (:func:`direction_bins`,
path_direction                                      12 bins of 30 degrees, bin 0 ahead, counter-
                                                    clockwise): the bearing to the goal, and to
                                                    the path 1 m ahead (the episode's first later
                                                    position >= 1 m away, else the goal); -100
                                                    in padding or within 0.1 m of the target
collided                  (T,)             bool
position / heading        (T, 2) / (T,)    float32  pose (evaluation, visualisation only)
step                      (T,)             int64    t within the episode; -1 in padding
mask                      (T,)             bool     True for real steps, False for padding
episode_start             (T,)             bool     True at the episode's step 0 (reset the RNN)
continues                 ()               bool     this window continues the previous window of
                                                    the same episode (carry the RNN state)
goal_rgb, goal_depth,     (H, W, 3), ...   as above the goal panorama and its detections
goal_det_*                                          (one per item, not per step)
length                    ()               int64    real steps in the window
window_index, num_windows ()               int64    position of the window in its episode
episode_key               ()               int64    the episode's index in this dataset
house_seed, episode_index ()               int64    where the episode comes from
difficulty, path_type     ()               int64    codes into DIFFICULTY_LABELS / PATH_TYPES
geodesic_distance         ()               float32
goal_position             (2,)             float32  the goal's position (a label: the goal
                                                    attention loss's target, never an input)
graph_image_features      (T, Di)          float32  only with ``features_dir``: cached frozen
graph_object_features     (T, K, Do)       float32  features (:mod:`tsgm.data.features`), zeros
graph_goal_features       (Di,)            float32  in padding; batched: ``FEATURE_KEYS`` shapes
========================  ===============  =======  =============================================

Augmentation (:class:`Augment`, the training loader's sampler draws it per episode and epoch, so
every window of an episode gets the same one): ``goal_roll`` rolls the goal panorama (and its
boxes) horizontally by a random whole number of views, the goal seen from another of the 12
headings 30 degrees apart (a roll by part of a view would cut the pinhole views and their
z-depth where the renderer never does), labels unchanged; ``mirror`` (a probability) mirrors
the episode left-right: every panorama, depth map and box of its observations and its goal,
with TURN_LEFT and TURN_RIGHT swapped in ``action``, ``prev_action`` and ``executed`` and the
direction bins mirrored (bin j -> -j mod 12). View k
of a panorama looks at heading + pi - (k + 1/2) 2 pi / V, so the mirror (angle -> -angle) sends
view k to view V - 1 - k, each pinhole view is symmetric about its axis, and a horizontal flip
of the whole panorama is exactly the mirror image of the world about the agent's forward axis.
The pose fields stay those of the real episode (they are for evaluation only). The code travels
in the dataset index (``window | code << 32``, :func:`augmented_index`).

Carrying the RNN state across windows needs batches in which lane i of batch b+1 holds the next
window of lane i's episode in batch b: :class:`EpisodeLaneBatchSampler` builds exactly those
(and pads idle lanes with :data:`PAD_INDEX`, an all-masked item). With a plain shuffled loader
the windows are independent and the model starts every window from a zero state.
"""

from __future__ import annotations

import collections
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from tsgm.data.features import FeatureReader, open_features
from tsgm.data.shards import (
    DIFFICULTY_LABELS,
    GOAL_FIELDS,
    PATH_TYPES,
    STEP_FIELDS,
    ShardReader,
    open_collections,
)
from tsgm.sim.mjcf import CameraRig

AUG_SHIFT = 32
"""Dataset indices carry an augmentation code above this bit (see :func:`augmented_index`)."""
PAD_INDEX = -1
"""Dataset index of a padding item (every step masked, ``continues`` False)."""
IGNORE_ACTION = -100
"""``action`` in padded steps: torch's cross-entropy ``ignore_index`` default."""
STEP_KEYS = tuple(k for k in STEP_FIELDS if k not in ("episode", "t"))
GOAL_KEYS = tuple(GOAL_FIELDS)
# the dtype of each field in an item (conversion happens in numpy, straight into the padded
# buffer: cheaper than torch's .to() for float16 -> float32)
_ITEM_DTYPES: dict[str, type] = {
    "rgb": np.uint8,
    "depth": np.float32,
    "det_boxes": np.float32,
    "det_categories": np.int64,
    "det_scores": np.float32,
    "det_instance_ids": np.int64,
    "det_mask": np.bool_,
    "action": np.int64,
    "executed": np.int64,
    "off_path": np.bool_,
    "distance_to_goal": np.float32,
    "progress": np.float32,
    "goal_sensor": np.float32,
    "collided": np.bool_,
    "position": np.float32,
    "heading": np.float32,
}
_PAD_VALUE = {"action": IGNORE_ACTION, "det_instance_ids": -1}


@dataclass(frozen=True)
class Augment:
    """Training-time augmentation: ``mirror``, the probability an episode is mirrored in an
    epoch; ``goal_roll``, a random roll of the goal panorama by whole views (``views`` of
    them: the camera rig's)."""

    mirror: float = 0.0
    goal_roll: bool = False
    views: int = CameraRig.num_views

    def __post_init__(self) -> None:
        if not 0.0 <= self.mirror <= 1.0:
            raise ValueError(f"augment.mirror={self.mirror!r} must be a probability in [0, 1]")

    @property
    def active(self) -> bool:
        return self.mirror > 0 or self.goal_roll

    def code(self, seed: int, epoch: int, episode: int, width: int) -> int:
        """The augmentation of one episode in one epoch: bit 0 mirror, bits 1.. the goal roll
        in columns (a multiple of the view width ``width / views``); a pure function of its
        arguments (resumable)."""
        if width % self.views:
            raise ValueError(f"panorama width {width} is not a whole number of {self.views} "
                             "views (Augment.views: the camera rig's num_views)")
        rng = np.random.default_rng([seed, epoch, episode, 0xA06])
        mirror = bool(rng.random() < self.mirror)
        roll = int(rng.integers(self.views)) * (width // self.views) if self.goal_roll else 0
        return int(mirror) | (roll << 1)


def augmented_index(window: int, code: int) -> int:
    """The dataset index of ``window`` under augmentation ``code`` (:meth:`Augment.code`)."""
    return window | (code << AUG_SHIFT) if code else window


_TURN_SWAP = np.array([0, 1, 3, 2])  # action id -> its mirror image


def _mirror_actions(a: np.ndarray) -> np.ndarray:
    """TURN_LEFT <-> TURN_RIGHT; STOP, forward, -1 (none) and the ignore index unchanged."""
    valid = (a >= 0) & (a < len(_TURN_SWAP))
    return np.where(valid, _TURN_SWAP[np.clip(a, 0, len(_TURN_SWAP) - 1)], a)


def mirror_boxes(boxes: np.ndarray, mask: np.ndarray, width: int) -> np.ndarray:
    """Boxes ``[x0, y0, x1, y1]`` of a horizontally flipped panorama of ``width`` columns:
    x -> width - x (so x0 and x1 trade places); padding slots (``mask`` 0) stay as they are."""
    out = boxes.copy()
    m = mask.astype(bool)
    out[..., 0] = np.where(m, width - boxes[..., 2], boxes[..., 0])
    out[..., 2] = np.where(m, width - boxes[..., 0], boxes[..., 2])
    return out


def roll_boxes(boxes: np.ndarray, mask: np.ndarray, shift: int, width: int) -> np.ndarray:
    """Boxes of a panorama rolled right by ``shift`` columns (``np.roll`` along the width): a
    box that the roll splits at the seam keeps its larger part."""
    out = boxes.copy()
    m = mask.astype(bool)
    x0, x1 = boxes[..., 0] + shift, boxes[..., 2] + shift
    wrap = x0 >= width
    x0, x1 = np.where(wrap, x0 - width, x0), np.where(wrap, x1 - width, x1)
    split = x1 > width
    left_bigger = (width - x0) >= (x1 - width)
    nx0 = np.where(split & ~left_bigger, 0.0, x0)
    nx1 = np.where(split, np.where(left_bigger, float(width), x1 - width), x1)
    out[..., 0] = np.where(m, nx0, boxes[..., 0])
    out[..., 2] = np.where(m, nx1, boxes[..., 2])
    return out

DIRECTION_BINS = 12
"""Bins of the goal-relative direction labels (30 degrees each, as the panorama's views)."""
PATH_LOOKAHEAD = 1.0
"""Metres ahead on the episode's path for ``path_direction`` (the oracle's waypoint lookahead)."""
_MIN_TARGET_DISTANCE = 0.1  # nearer than this the bearing is noise: the label is ignored


def direction_bins(position: np.ndarray, heading: np.ndarray, target: np.ndarray,
                   bins: int = DIRECTION_BINS) -> np.ndarray:
    """The bin of each target's bearing relative to the agent's heading: ``round(rel / (2 pi /
    bins)) mod bins`` with ``rel = atan2(target - position) - heading`` (counter-clockwise, the
    simulator's heading convention: TURN_LEFT adds), so bin 0 is straight ahead, bin 1 is 30
    degrees to the left and bin ``bins - 1`` 30 degrees to the right. ``position``/``target``
    (n, 2), ``heading`` (n,); :data:`IGNORE_ACTION` where the target is within 0.1 m."""
    d = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    rel = np.arctan2(d[:, 1], d[:, 0]) - np.asarray(heading, np.float64)
    out = np.mod(np.rint(rel / (2 * np.pi / bins)).astype(np.int64), bins)
    return np.where(np.hypot(d[:, 0], d[:, 1]) < _MIN_TARGET_DISTANCE, IGNORE_ACTION, out)


def path_targets(window: np.ndarray, ahead: np.ndarray, goal: np.ndarray,
                 lookahead: float = PATH_LOOKAHEAD) -> np.ndarray:
    """For each window position (n, 2), step t of ``ahead`` (the positions from the window's
    first step to the episode's end, (m, 2), m >= n): the first later position at least
    ``lookahead`` metres away, or ``goal`` (2,) when the rest of the episode stays nearer."""
    n, m = len(window), len(ahead)
    far = np.hypot(*(ahead[None, :, :] - window[:, None, :]).transpose(2, 0, 1)) >= lookahead
    far &= np.arange(m)[None, :] > np.arange(n)[:, None]  # later steps only
    first = far.argmax(1)
    return np.where(far.any(1)[:, None], ahead[first], np.asarray(goal, np.float64)[None, :])


def _mirror_bins(b: np.ndarray, bins: int = DIRECTION_BINS) -> np.ndarray:
    """Direction bins of the mirror image (angle -> -angle); the ignore index unchanged."""
    return np.where(b >= 0, np.mod(-b, bins), b)



class TrajectoryDataset(Dataset):
    """Windows of ``seq_len`` steps over the shards of one or more collection directories.

    ``keys`` / ``goal_keys`` restrict what is read (e.g. only ``rgb``/``depth`` for a
    descriptor fit); ``verify`` ("none" | "size" | "sha256") and ``on_error`` ("raise" | "skip") are
    passed to :func:`tsgm.data.shards.open_shards`. ``successful_only`` drops the (rare)
    episodes where the oracle drove and did not succeed (under DART or DAgger an episode that
    fails still carries the oracle's labels, which are what is learnt, so it is kept).
    ``episode_filter`` is called once per episode
    with its metadata (``house_seed``, ``episode_index``, ``difficulty``, ``path_type``,
    ``success``, ``length``) and keeps the episode if it returns True. ``features_dir``: a
    ``features/<encoder hash>`` directory of :func:`tsgm.data.features.cache_features`; its
    frozen features are joined into the items (``graph_image_features``,
    ``graph_object_features``, ``graph_goal_features``), every shard's file checked against
    the shard when opening (a mismatch raises FeatureError naming the file). With several
    ``root`` directories, ``features_dir`` is a list with one directory per root."""

    def __init__(
        self,
        root: str | Path | Sequence[str | Path],
        seq_len: int = 32,
        *,
        keys: Sequence[str] | None = None,
        goal_keys: Sequence[str] | None = None,
        verify: str = "sha256",
        on_error: str = "raise",
        successful_only: bool = True,
        episode_filter: Callable[[dict[str, Any]], bool] | None = None,
        features_dir: str | Path | Sequence[str | Path] | None = None,
    ) -> None:
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len}")
        self.roots = _paths(root)
        self.root = self.roots[0]
        self.seq_len = int(seq_len)
        self.keys = tuple(STEP_KEYS if keys is None else keys)
        self.goal_keys = tuple(GOAL_KEYS if goal_keys is None else goal_keys)
        for k in self.keys:
            if k not in STEP_KEYS:
                raise ValueError(f"unknown step key {k!r}; choose among {list(STEP_KEYS)}")
        for k in self.goal_keys:
            if k not in GOAL_KEYS:
                raise ValueError(f"unknown goal key {k!r}; choose among {list(GOAL_KEYS)}")
        self.manifests, per_root, self.bad_shards = open_collections(self.roots, verify,
                                                                     on_error)
        self.manifest = self.manifests[0]
        self.readers = [r for readers in per_root for r in readers]
        driven = [m.config.get("rollout", {}).get("policy", "oracle") for m in self.manifests]
        oracle_driven = [d == "oracle" for d, readers in zip(driven, per_root, strict=True)
                         for _ in readers]
        if not self.readers:
            raise ValueError(f"{', '.join(map(str, self.roots))}: no usable shards")
        dims = {tuple(sorted(r.dims.items())) for r in self.readers}
        if len(dims) != 1:
            raise ValueError(f"{self.root}: shards disagree on panorama/detection sizes {dims}")
        self.dims = dict(self.readers[0].dims)
        self.features_dirs = None if features_dir is None else _paths(features_dir)
        self.features_dir = None if self.features_dirs is None else self.features_dirs[0]
        self.feature_readers: list[FeatureReader] | None = None
        self.feature_dims: dict[str, int] = {}  # Di, Do of the cached features
        if self.features_dirs is not None:
            if len(self.features_dirs) != len(self.roots):
                raise ValueError(f"features_dir: {len(self.features_dirs)} directories for "
                                 f"{len(self.roots)} collections (one per collection)")
            self.feature_readers = [
                f for fd, readers in zip(self.features_dirs, per_root, strict=True)
                for f in open_features(fd, readers)]
            first = self.feature_readers[0]
            self.feature_dims = {"Di": first.image_dim, "Do": first.object_dim}

        # episode table (kept goal segments only), the chains of segments that share one
        # memory (multi-goal episodes; one segment each otherwise) and the window index
        ep_shard, ep_row, ep_len, ep_chained, chains = [], [], [], [], []
        dropped = 0
        for s, r in enumerate(self.readers):
            e = r.episodes
            broken = True  # the chain's previous segment was not kept: the rest is not either
            for row in range(r.num_episodes):
                meta = {
                    "house_seed": int(e["house_seed"][row]),
                    "episode_index": int(e["episode_index"][row]),
                    "goal_index": int(e["goal_index"][row]),
                    "chained": bool(e["chained"][row]),
                    "difficulty": DIFFICULTY_LABELS[int(e["difficulty"][row])],
                    "path_type": PATH_TYPES[int(e["path_type"][row])],
                    "success": bool(e["success"][row]),
                    "length": int(e["length"][row]),
                }
                if meta["chained"] and broken:
                    continue
                broken = True
                if successful_only and oracle_driven[s] and not meta["success"]:
                    dropped += 1
                    continue
                if episode_filter is not None and not episode_filter(meta):
                    continue
                broken = False
                if not meta["chained"]:
                    chains.append([])
                chains[-1].append(len(ep_len))
                ep_shard.append(s)
                ep_row.append(row)
                ep_len.append(meta["length"])
                ep_chained.append(meta["chained"])
        if dropped:
            warnings.warn(
                f"{self.root}: left out {dropped} unsuccessful oracle episodes", stacklevel=2
            )
        self.episode_shard = np.asarray(ep_shard, np.int64)
        self.episode_row = np.asarray(ep_row, np.int64)
        self.episode_length = np.asarray(ep_len, np.int64)
        self.episode_chained = np.asarray(ep_chained, bool)
        #: the goal segments of each episode, in order (one each without multi-goal data)
        self.chains: list[list[int]] = chains
        n_win = -(-self.episode_length // self.seq_len)  # ceil
        self.window_episode = np.repeat(np.arange(len(ep_len)), n_win)
        first = np.cumsum(n_win) - n_win
        self.episode_first_window = first
        self.window_index = np.arange(len(self.window_episode)) - np.repeat(first, n_win)
        self.episode_num_windows = n_win

    # --- sizes ---
    def __len__(self) -> int:
        return len(self.window_episode)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_length)

    @property
    def num_steps(self) -> int:
        return int(self.episode_length.sum())

    def episode_windows(self, episode: int) -> range:
        """Dataset indices of an episode's windows, in order."""
        first = int(self.episode_first_window[episode])
        return range(first, first + int(self.episode_num_windows[episode]))

    # --- items ---
    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if index == PAD_INDEX:
            return self.pad_item()
        code = index >> AUG_SHIFT if index > 0 else 0
        index &= (1 << AUG_SHIFT) - 1
        if not 0 <= index < len(self):
            raise IndexError(f"window {index} out of range ({len(self)} windows)")
        ep = int(self.window_episode[index])
        w = int(self.window_index[index])
        reader: ShardReader = self.readers[int(self.episode_shard[ep])]
        row = int(self.episode_row[ep])
        length = int(self.episode_length[ep])
        start = w * self.seq_len
        n = min(self.seq_len, length - start)
        t_len = self.seq_len
        # one extra leading row gives prev_action without a second read
        lead = 1 if start > 0 else 0
        keys = [*self.keys, *(k for k in ("executed", "action") if k not in self.keys)]
        data = reader.read_steps(row, start - lead, start + n, keys)
        executed = data["executed"].astype(np.int64)
        prev = np.full(t_len, -1, np.int64)
        prev[1:n] = executed[lead : lead + n - 1]
        if lead:
            prev[0] = executed[0]
        labels = data["action"].astype(np.int64)
        prev_label = np.full(n, -1, np.int64)  # -1: none before the episode's first step
        prev_label[1:] = labels[lead : lead + n - 1]
        if lead:
            prev_label[0] = labels[0]
        elif bool(self.episode_chained[ep]):
            prev_label[0] = 0  # a chained goal follows the previous goal's STOP label
        inflection = np.zeros(t_len, np.bool_)
        inflection[:n] = labels[lead:] != prev_label
        directions = self._directions(reader, row, start, n, length, t_len)
        out: dict[str, torch.Tensor] = {}
        for k in self.keys:
            arr = data[k][lead:]
            buf = np.full((t_len, *arr.shape[1:]), _PAD_VALUE.get(k, 0), _ITEM_DTYPES[k])
            buf[:n] = arr
            out[k] = torch.from_numpy(buf)
        out["prev_action"] = torch.from_numpy(prev)
        out["inflection"] = torch.from_numpy(inflection)
        out.update(directions)
        mask = np.arange(t_len) < n
        out["mask"] = torch.from_numpy(mask)
        out["step"] = torch.from_numpy(np.where(mask, start + np.arange(t_len), -1))
        chained = bool(self.episode_chained[ep]) and start == 0
        if chained:  # a new goal after a STOP: the memory goes on, the last action was STOP
            out["prev_action"][0] = 0
        out["episode_start"] = torch.zeros(t_len, dtype=torch.bool)
        out["episode_start"][0] = start == 0 and not chained
        out["continues"] = torch.tensor(start > 0 or chained)
        goal = reader.read_goal(row, list(self.goal_keys))
        for k, v in goal.items():
            out[k] = torch.from_numpy(np.asarray(v, dtype=_ITEM_DTYPES[k[len("goal_") :]]))
        if self.feature_readers is not None:
            feats = self.feature_readers[int(self.episode_shard[ep])]
            off = int(reader.episodes["offset"][row]) + start
            for k, arr in feats.read_steps(off, off + n).items():
                buf = np.zeros((t_len, *arr.shape[1:]), np.float32)  # encode_batch's padding
                buf[:n] = arr
                out[k] = torch.from_numpy(buf)
            for k, arr in feats.read_goal(row).items():
                out[k] = torch.from_numpy(np.asarray(arr, np.float32))
        if code:
            if self.feature_readers is not None:
                raise ValueError("augmentation needs frames encoded live: the cached frozen "
                                 "features are of the frames as stored (features_dir)")
            self._augment(out, code)
        e = reader.episodes
        out["length"] = torch.tensor(n)
        out["window_index"] = torch.tensor(w)
        out["num_windows"] = torch.tensor(int(self.episode_num_windows[ep]))
        out["episode_key"] = torch.tensor(ep)
        out["house_seed"] = torch.tensor(int(e["house_seed"][row]))
        out["episode_index"] = torch.tensor(int(e["episode_index"][row]))
        out["difficulty"] = torch.tensor(int(e["difficulty"][row]))
        out["path_type"] = torch.tensor(int(e["path_type"][row]))
        out["geodesic_distance"] = torch.tensor(float(e["geodesic_distance"][row]))
        out["goal_position"] = torch.from_numpy(np.asarray(e["goal_position"][row], np.float32))
        return out

    def _directions(self, reader: ShardReader, row: int, start: int, n: int, length: int,
                    t_len: int) -> dict[str, torch.Tensor]:
        """``goal_direction`` / ``path_direction`` of a window's n real steps (padded to
        t_len with the ignore index): labels from the stored poses, never an input."""
        pose = reader.read_steps(row, start, length, ["position", "heading"])
        ahead = pose["position"].astype(np.float64)
        goal = np.asarray(reader.episodes["goal_position"][row], np.float64)
        here, heading = ahead[:n], pose["heading"][:n]
        out = {}
        for key, target in (("goal_direction", np.broadcast_to(goal, here.shape)),
                            ("path_direction", path_targets(here, ahead, goal))):
            buf = np.full(t_len, IGNORE_ACTION, np.int64)
            buf[:n] = direction_bins(here, heading, target)
            out[key] = torch.from_numpy(buf)
        return out

    def _augment(self, out: dict[str, torch.Tensor], code: int) -> None:
        """Apply augmentation ``code`` (:meth:`Augment.code`) to an item, in place."""
        width = self.dims["W"]
        roll = code >> 1
        if roll:  # the goal seen from another heading: labels unchanged
            for k in ("goal_rgb", "goal_depth"):
                if k in out:
                    out[k] = torch.from_numpy(np.roll(out[k].numpy(), roll, axis=1))
            if "goal_det_boxes" in out and "goal_det_mask" in out:
                out["goal_det_boxes"] = torch.from_numpy(roll_boxes(
                    out["goal_det_boxes"].numpy(), out["goal_det_mask"].numpy(), roll, width))
        if code & 1:  # the mirror image of the episode
            for prefix, axis in (("", 2), ("goal_", 1)):  # (T, H, W, ...) / (H, W, ...)
                for k in ("rgb", "depth"):
                    if prefix + k in out:
                        out[prefix + k] = torch.from_numpy(
                            np.ascontiguousarray(np.flip(out[prefix + k].numpy(), axis)))
                boxes, mask = prefix + "det_boxes", prefix + "det_mask"
                if boxes in out and mask in out:
                    out[boxes] = torch.from_numpy(mirror_boxes(
                        out[boxes].numpy(), out[mask].numpy(), width))
            for k in ("action", "prev_action", "executed"):
                if k in out:
                    out[k] = torch.from_numpy(_mirror_actions(out[k].numpy()))
            for k in ("goal_direction", "path_direction"):
                out[k] = torch.from_numpy(_mirror_bins(out[k].numpy()))

    def pad_item(self) -> dict[str, torch.Tensor]:
        """An all-padding item (idle lane): zeros, ``mask`` all False, ``continues`` False."""
        h, w, k = self.dims["H"], self.dims["W"], self.dims["K"]
        t = self.seq_len
        shapes = {
            "rgb": (t, h, w, 3),
            "depth": (t, h, w),
            "det_boxes": (t, k, 4),
            "det_categories": (t, k),
            "det_scores": (t, k),
            "det_instance_ids": (t, k),
            "det_mask": (t, k),
            "position": (t, 2),
        }

        def full(shape: tuple[int, ...], key: str) -> torch.Tensor:
            # numpy, not torch.full: zeros come from calloc, ~100x cheaper for the frames
            arr = np.zeros(shape, _ITEM_DTYPES[key])
            if _PAD_VALUE.get(key, 0):
                arr[...] = _PAD_VALUE[key]
            return torch.from_numpy(arr)

        out: dict[str, torch.Tensor] = {}
        for key in self.keys:
            out[key] = full(shapes.get(key, (t,)), key)
        out["prev_action"] = torch.full((t,), -1, dtype=torch.int64)
        out["inflection"] = torch.zeros(t, dtype=torch.bool)
        for key in ("goal_direction", "path_direction"):
            out[key] = torch.full((t,), IGNORE_ACTION, dtype=torch.int64)
        out["mask"] = torch.zeros(t, dtype=torch.bool)
        out["step"] = torch.full((t,), -1, dtype=torch.int64)
        out["episode_start"] = torch.zeros(t, dtype=torch.bool)
        out["continues"] = torch.tensor(False)
        for key in self.goal_keys:
            base = key[len("goal_") :]
            out[key] = full(shapes.get(base, (t,))[1:], base)
        for key in (
            "length",
            "window_index",
            "num_windows",
            "house_seed",
            "episode_index",
            "difficulty",
            "path_type",
        ):
            out[key] = torch.tensor(0)
        out["episode_key"] = torch.tensor(-1)
        out["geodesic_distance"] = torch.tensor(0.0)
        out["goal_position"] = torch.zeros(2)
        if self.feature_readers is not None:  # as the live path: zeros, the zero goal's feature
            di, do = self.feature_dims["Di"], self.feature_dims["Do"]
            out["graph_image_features"] = torch.from_numpy(np.zeros((t, di), np.float32))
            out["graph_object_features"] = torch.from_numpy(np.zeros((t, k, do), np.float32))
            for key, arr in self.feature_readers[0].padding_goal().items():
                out[key] = torch.from_numpy(arr.copy())
        return out


class EpisodeLaneBatchSampler(Sampler[list[int]]):
    """Batches for truncated BPTT with the recurrent state carried across windows.

    Each of the ``batch_size`` lanes plays episodes one after another, one window per batch (a
    multi-goal episode: all its goal segments, in order, in one lane):
    lane i of batch b+1 is the next window of lane i's episode in batch b (``continues`` True),
    or the first window of its next episode (``continues`` False: reset that lane's state).
    Lanes with nothing left get :data:`PAD_INDEX`. Episode order is shuffled per epoch from
    ``(seed, epoch)``: call :meth:`set_epoch` at each epoch start (Lightning 2.6 does not call
    it on a batch sampler; tsgm-train does). For DDP, rank r of
    ``world_size`` plays episodes r, r + world_size, ... of the epoch's order, and every rank
    gets the same number of batches (the short ones padded), so collectives stay in step.
    ``augment``: each episode's augmentation for the epoch, carried in its windows' indices."""

    def __init__(
        self,
        dataset: TrajectoryDataset,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        augment: Augment | None = None,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} out of range for world_size {world_size}")
        self.dataset = dataset
        self.batch_size = int(batch_size)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.augment = augment if augment is not None and augment.active else None
        self.epoch = 0
        self._cache: tuple[int, list[list[int]]] | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _lanes(self, chains: np.ndarray) -> list[list[int]]:
        todo = collections.deque(int(c) for c in chains)
        lanes: list[collections.deque[int]] = [collections.deque() for _ in range(self.batch_size)]
        batches: list[list[int]] = []
        while True:
            for lane in lanes:
                if not lane and todo:
                    c = todo.popleft()
                    code = self._code(c)
                    lane.extend(augmented_index(w, code) for e in self.dataset.chains[c]
                                for w in self.dataset.episode_windows(e))
            if not any(lanes):
                return batches
            batches.append([lane.popleft() if lane else PAD_INDEX for lane in lanes])

    def _code(self, chain: int) -> int:
        """The augmentation of one episode (chain) this epoch; 0: none."""
        if self.augment is None:
            return 0
        return self.augment.code(self.seed, self.epoch, chain, self.dataset.dims["W"])

    def batches(self) -> list[list[int]]:
        """This rank's batches for the current epoch."""
        if self._cache is not None and self._cache[0] == self.epoch:
            return self._cache[1]
        order = np.arange(len(self.dataset.chains))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(order)
        per_rank = [self._lanes(order[r :: self.world_size]) for r in range(self.world_size)]
        mine = per_rank[self.rank]
        n = max(len(b) for b in per_rank)
        mine = mine + [[PAD_INDEX] * self.batch_size for _ in range(n - len(mine))]
        self._cache = (self.epoch, mine)
        return mine

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.batches()

    def __len__(self) -> int:
        return len(self.batches())


def collate_windows(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack items into a batch (B, ...) per key, like ``default_collate`` but through numpy:
    torch's CPU ``stack`` copies these uint8/float32 frames ~20x slower here (measured)."""
    return {k: torch.from_numpy(np.stack([it[k].numpy() for it in items])) for k in items[0]}


def _paths(value: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(value, (str, Path)):
        return [Path(value)]
    paths = [Path(v) for v in value]
    if not paths:
        raise ValueError("no collection directories given")
    return paths


def _house_hash(house_seed: int) -> float:
    """A stable number in [0, 1) per house, for a deterministic train/val split."""
    (v,) = np.random.SeedSequence([house_seed, 0x7A1]).generate_state(1)
    return float(v) / 2**32


def collection_houses(roots: Sequence[str | Path]) -> list[int]:
    """Every house the collections ``roots`` hold (from their manifests), sorted."""
    from tsgm.data.shards import read_manifest

    return sorted({int(info.house_seed) for r in roots
                   for info in read_manifest(r).shards.values()})


def held_out_houses(houses: Sequence[int], fraction: float) -> list[int]:
    """The validation houses: ``round(fraction * len(houses))`` of them (at least one when
    ``fraction > 0``), the ones with the lowest stable hash, so the choice does not depend on
    the order or on which other houses are there. Validating on whole held-out houses, as the
    test set is made of unseen houses, measures generalisation to new houses rather than to new
    episodes of seen ones."""
    houses = sorted(set(int(h) for h in houses))
    if fraction <= 0:
        return []
    n = max(1, round(fraction * len(houses)))
    if n >= len(houses):
        raise ValueError(
            f"val_fraction={fraction} holds out {n} of the collection's {len(houses)} "
            f"house(s), leaving none to train on: collect more houses or set val_fraction=0"
        )
    return sorted(sorted(houses, key=_house_hash)[:n])


def kept_training_houses(houses: Sequence[int], held: Sequence[int],
                         fraction: float) -> list[int]:
    """The houses trained on at ``train_fraction=fraction``: of ``houses`` not in ``held``
    (the validation houses), the ``round(fraction * n)`` (at least one) with the lowest stable
    hash, the same order :func:`held_out_houses` uses. So a smaller fraction's houses are a
    subset of a larger one's, and a data-size curve is over nested sets of whole houses, with
    the validation houses the same at every point."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"train_fraction must be in (0, 1], got {fraction}")
    gone = set(int(h) for h in held)
    rest = sorted((h for h in set(int(h) for h in houses) if h not in gone), key=_house_hash)
    return sorted(rest[:max(1, round(fraction * len(rest)))])


def house_split(roots: Sequence[str | Path], val_fraction: float,
                train_fraction: float = 1.0) -> tuple[list[int], list[int], list[int]]:
    """``(houses, validation, trained)`` of the collections ``roots``: every house, the
    :func:`held_out_houses` and the :func:`kept_training_houses`, the manifests read once."""
    houses = collection_houses(roots)
    held = held_out_houses(houses, val_fraction)
    return houses, held, kept_training_houses(houses, held, train_fraction)


try:  # a LightningDataModule when lightning is installed (it is a dependency)
    import lightning as L

    _DataModuleBase: type = L.LightningDataModule
except ImportError:  # pragma: no cover
    _DataModuleBase = object


class TrajectoryDataModule(_DataModuleBase):  # type: ignore[misc,valid-type]
    """Train/val loaders over one or more collection directories (an aggregate).

    ``val_fraction`` of the collections' houses (:func:`held_out_houses`) go to validation,
    whole: no episode of a validation house is trained on. ``train_fraction`` < 1 trains on
    that fraction of the other houses only (:func:`kept_training_houses`, nested sets: a
    data-size curve without a second collection). ``carry_state=True`` uses
    :class:`EpisodeLaneBatchSampler` (stateful truncated BPTT; with DDP pass
    ``use_distributed_sampler=False`` to the Trainer - the sampler shards by rank itself);
    ``False`` shuffles windows independently. ``features_dir``: cached frozen features joined
    into the items of both sets (see :class:`TrajectoryDataset`)."""

    def __init__(
        self,
        root: str | Path | Sequence[str | Path],
        seq_len: int = 32,
        batch_size: int = 8,
        num_workers: int = 0,
        carry_state: bool = True,
        val_fraction: float = 0.0,
        seed: int = 0,
        verify: str = "sha256",
        keys: Sequence[str] | None = None,
        train_fraction: float = 1.0,
        successful_only: bool = True,
        pin_memory: bool = False,
        features_dir: str | Path | Sequence[str | Path] | None = None,
    ) -> None:
        super().__init__()
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.roots = _paths(root)
        self.root = self.roots[0]
        self.seq_len = seq_len
        self.train_fraction = train_fraction
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.carry_state = carry_state
        self.val_fraction = val_fraction
        self.seed = seed
        self.verify = verify
        self.keys = keys
        self.successful_only = successful_only
        self.pin_memory = pin_memory
        self.features_dir = features_dir
        self.train_set: TrajectoryDataset | None = None
        self.val_set: TrajectoryDataset | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        _, self.val_houses, self.train_houses = house_split(self.roots, self.val_fraction,
                                                             self.train_fraction)
        held, kept = set(self.val_houses), set(self.train_houses)
        kw = dict(seq_len=self.seq_len, keys=self.keys, successful_only=self.successful_only,
                  features_dir=self.features_dir)
        self.train_set = TrajectoryDataset(
            self.roots,
            verify=self.verify,
            episode_filter=lambda m: m["house_seed"] in kept,
            **kw,
        )
        if held:
            self.val_set = TrajectoryDataset(
                self.roots,
                verify="none",  # verified a moment ago
                episode_filter=lambda m: m["house_seed"] in held,
                **kw,
            )

    def _rank(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return 0, 1
        return int(trainer.global_rank), int(trainer.world_size)

    def _loader(self, ds: TrajectoryDataset, train: bool) -> DataLoader:
        common = dict(
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.num_workers > 0,
        )
        if self.carry_state:
            rank, world = self._rank()
            sampler = EpisodeLaneBatchSampler(
                ds, self.batch_size, shuffle=train, seed=self.seed, rank=rank, world_size=world
            )
            return DataLoader(ds, batch_sampler=sampler, collate_fn=collate_windows, **common)
        return DataLoader(
            ds, batch_size=self.batch_size, shuffle=train, collate_fn=collate_windows, **common
        )

    def train_dataloader(self) -> DataLoader:
        self.setup()
        return self._loader(self.train_set, train=True)

    def val_dataloader(self) -> DataLoader | list:
        self.setup()
        return self._loader(self.val_set, train=False) if self.val_set is not None else []


__all__ = [
    "AUG_SHIFT",
    "DIRECTION_BINS",
    "GOAL_KEYS",
    "Augment",
    "IGNORE_ACTION",
    "PAD_INDEX",
    "PATH_LOOKAHEAD",
    "STEP_KEYS",
    "EpisodeLaneBatchSampler",
    "TrajectoryDataModule",
    "TrajectoryDataset",
    "path_targets",
    "collate_windows",
    "direction_bins",
    "held_out_houses",
    "house_split",
    "kept_training_houses",
]
