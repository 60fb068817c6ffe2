"""The composed image-goal navigation agent: TSGM and its baselines from the same parts.

Parts (paper Sections 3.2-3.5): frozen graph encoders -> :class:`tsgm.memory.GraphBuilder`
(Algorithm 1) -> node projections -> :class:`~tsgm.models.mixer.CrossGraphMixer` ->
:class:`~tsgm.models.attention.MemoryAttention` (goal and current observation as queries) ->
:class:`~tsgm.models.policy.RecurrentPolicy`. The current and goal panoramas are also encoded
by the learned :class:`~tsgm.models.panorama.PanoramaEncoder`.

Variants by config (``memory``):

* TSGM: ``type="graph"``, ``objects=True``, mixer ``update="cross"``;
* VGM: ``type="graph"``, ``objects=False``: image nodes only, no detections reach the graph
  builder (so, as in VGM, localisation is by image similarity alone: ``empty_co_passes`` is
  forced on) and no object memory exists;
* RGBD + RL: ``type="none"``: no graph memory; the policy sees the panorama embeddings only.
* SMT: ``type="graph"``, ``objects=False``, ``image_threshold`` above 1 (every step adds an
  image node: a memory of every past observation) and a mixer with ``L=0`` (no message
  passing): the attention reads the raw memory (``conf/experiment/smt.yaml``).

**One code path.** :meth:`TSGMAgent.act` (one env step, PPO rollouts and evaluation) and
:meth:`TSGMAgent.forward_sequence` (BC windows of T steps) both run :meth:`build_memory` (no
gradient: frozen encoders, then one ``GraphBuilder.update`` per step) and
:meth:`forward_memory` (the learned part); ``act`` is ``forward_sequence`` with T = 1.

Embeddings (d = ``dim``): the observation embedding is
``x = LayerNorm(W [pano(x) || LayerNorm(W_i F^i(x))])`` for graph variants (the learned
panorama embedding and the frozen image feature projected like an image node, so the queries
live in the memory's space), ``x = LayerNorm(W pano(x))`` without a graph. The goal feature
``g = x_g`` is both the mixer's conditioning and a query. Image nodes: ``LayerNorm(W_i F^i)``;
object nodes ``z = <F^o, c, r>`` (Appendix B): ``LayerNorm(W_o [F^o || cat(c) || r])`` with a
two-layer category network. Policy input: ``[Ci_g, Ci_t, Co_g, Co_t, x_t, x_g]`` (the object
pair only with objects) and the previous action; aux heads on ``[x_t, x_g]``.

**Frozen graph encoders** (:class:`GraphEncoders`): from checkpoints of ``tsgm-pretrain-image``
/ ``tsgm-pretrain-object`` when configured; otherwise the training-free descriptors of
:mod:`tsgm.models.descriptors` (the panorama one must be :meth:`GraphEncoders.fit` on panoramas
of training houses before use; the BC stage does it on frames of its training shards; the fitted
mean is a buffer, saved in every checkpoint). The object descriptor is computed here by
:class:`BoxStatsDescriptor`, a vectorised (integral-image) equivalent of
``ObjectDescriptor`` (same numbers to float precision; tested) that also runs on a GPU.

**Work saved without changing results.** (1) Frozen encoders run once over all valid frames of
a window, not per step, and skip padding. (2) The mixer's output depends only on the graph and
the goal, so it is computed only for the (lane, step)s whose graph changed (``NEW_NODE``,
``LOCALIZED``, the window's first step, an episode start) and shared by the following steps:
``STAY`` steps - most of them, turning in place - reuse it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tsgm.memory import GraphBuilder, GraphConfig, GraphEvent, GraphState
from tsgm.models.attention import MemoryAttention
from tsgm.models.descriptors import PanoramaDescriptor
from tsgm.models.mixer import CrossGraphMixer
from tsgm.models.panorama import PanoramaEncoder
from tsgm.models.policy import RecurrentPolicy, RNNState, mask_state
from tsgm.models.precision import exact_float32
from tsgm.sim.actions import Action
from tsgm.sim.catalog import NUM_COCO_CLASSES

__all__ = [
    "MEMORY_TYPES",
    "AgentOutput",
    "NODE_AGE_BUCKETS",
    "node_age_buckets",
    "AgentState",
    "FEATURE_KEYS",
    "GOAL_OBJECT_KEYS",
    "BoxStatsDescriptor",
    "GraphEncoders",
    "MemoryBatch",
    "MemoryView",
    "TSGMAgent",
    "batch_observations",
    "choose_actions",
    "goal_segments",
]

MEMORY_TYPES = ("graph", "none")
FUSIONS = ("late", "early")  # how the panorama encoder meets the goal (TSGMAgent fusion)
# GraphBuilder options a memory config may set: the rules and the backend (everything else in
# it is the agent's)
BUILDER_KEYS = (*(f.name for f in fields(GraphConfig)), "backend")
STEP_OBS_KEYS = ("rgb", "depth", "det_boxes", "det_categories", "det_scores", "det_mask",
                 "collided")
#: frozen features a batch may carry precomputed (GraphEncoders.encode_batch, e.g. in workers)
FEATURE_KEYS = ("graph_image_features", "graph_object_features", "graph_goal_features")
GOAL_OBS_KEYS = ("goal_rgb", "goal_depth")
#: the goal image's detections: read (when present) by an agent with goal-object queries
GOAL_OBJECT_KEYS = ("goal_det_boxes", "goal_det_categories", "goal_det_scores", "goal_det_mask")
_UNCHANGED = (int(GraphEvent.INACTIVE), int(GraphEvent.STAY), int(GraphEvent.DROPPED))


# ----------------------------------------------------------------------------- frozen encoders


class BoxStatsDescriptor(nn.Module):
    """:class:`tsgm.models.descriptors.ObjectDescriptor`, vectorised: per box the mean and
    standard deviation of its RGB pixels, ``0.2 log(h / w)`` and ``h / H - 0.5``; L2-normalised,
    zero where masked. Same box rounding and crop rule as the reference loop.

    Box sums come from integral images of the uint8 values and their squares in int32 (exact:
    255^2 x 64 x 252 < 2^31), so the variance has no cancellation error; frames are processed
    ``chunk`` at a time (small buffers: large fresh allocations cost page faults on a CPU)."""

    dim = 8

    def __init__(self, chunk: int = 8) -> None:
        super().__init__()
        self.chunk = chunk

    def _box_sums(self, rgb: Tensor, r0: Tensor, r1: Tensor, c0: Tensor, c1: Tensor) -> Tensor:
        """(F, 2, K, 3) int64 sums of x and x^2 over the boxes [r0, r1) x [c0, c1)."""
        Fr, H, W, _ = rgb.shape
        x = rgb.to(torch.int32)
        sat = torch.stack([x, x * x], 1).cumsum(2, dtype=torch.int32).cumsum(3, dtype=torch.int32)
        sat = F.pad(sat, (0, 0, 1, 0, 1, 0)).flatten(2, 3)  # (F, 2, (H + 1)(W + 1), 3)
        K = r0.shape[1]

        def corner(r: Tensor, c: Tensor) -> Tensor:
            idx = (r * (W + 1) + c)[:, None, :, None].expand(Fr, 2, K, 3)
            return sat.gather(2, idx).long()

        return corner(r1, c1) - corner(r0, c1) - corner(r1, c0) + corner(r0, c0)

    def forward(self, rgb: Tensor, boxes: Tensor, mask: Tensor) -> Tensor:
        """rgb (B, H, W, 3) uint8, boxes (B, K, 4) px, mask (B, K) -> (B, K, 8)."""
        B, H, W, _ = rgb.shape
        x0, y0, x1, y1 = boxes.round().long().unbind(-1)
        r0, c0 = y0.clamp(0, H), x0.clamp(0, W)
        r1 = torch.maximum(y1, y0 + 1).clamp(0, H)
        c1 = torch.maximum(x1, x0 + 1).clamp(0, W)
        sums = torch.zeros(B, 2, boxes.shape[1], 3, dtype=torch.long, device=rgb.device)
        frames = mask.any(1).nonzero().squeeze(1)  # frames without detections stay zero
        for f in frames.split(self.chunk):
            sums[f] = self._box_sums(rgb[f], r0[f], r1[f], c0[f], c1[f])
        count = ((r1 - r0) * (c1 - c0)).clamp(min=1).to(torch.float64)[..., None]
        mean = sums[:, 0] / count / 255.0
        var = (sums[:, 1] / count / 255.0**2 - mean * mean).clamp(min=0)
        bw = (x1 - x0).clamp(min=1).to(torch.float32)
        bh = (y1 - y0).clamp(min=1).to(torch.float32)
        shape = torch.stack([0.2 * torch.log(bh / bw), bh / H - 0.5], -1)
        out = torch.cat([(mean - 0.5).float(), var.sqrt().float(), shape], -1)
        return F.normalize(out, dim=-1) * mask[..., None].to(out.dtype)


class GraphEncoders(nn.Module):
    """The two frozen encoders of the graph builder, behind one calling convention:
    ``encode_frames(rgb uint8 (F, H, W, 3), depth (F, H, W), boxes (F, K, 4), mask (F, K))
    -> (image features (F, Di), object features (F, K, Do))``, L2-normalised; and each half
    alone, ``encode_images(rgb, depth)`` and ``encode_objects(rgb, boxes, mask, depth)``.

    Two layouts: *separate* encoders (``image``: an ImageEncoder or the panorama descriptor;
    ``obj``: an ObjectEncoder, the box-statistics descriptor or None), or one *shared*
    backbone (``shared``: a :class:`~tsgm.models.encoders.SharedEncoder` with both heads, one
    trunk pass for both features; ``objects`` says whether the object half is used).

    Build with :meth:`from_paths` (checkpoints, or the descriptors for a ``None`` path) or
    :meth:`from_arch` (the same architecture, untrained: for loading a saved agent, whose
    state_dict holds the weights). Always in eval mode, never trained, run in exact float32
    (no autocast, no TF32: their similarities are compared against fixed thresholds)."""

    def __init__(self, image: nn.Module | None, obj: nn.Module | None, arch: dict[str, Any],
                 shared: nn.Module | None = None, objects: bool = True) -> None:
        super().__init__()
        if (shared is None) == (image is None):
            raise ValueError("GraphEncoders: give either image (+ obj) or shared")
        self.image = image
        self.obj = obj
        self.shared = shared
        self.arch = arch
        if shared is not None:
            if not shared.has_image_branch:
                raise ValueError("GraphEncoders: the shared encoder has no image branch")
            self.image_dim = int(shared.image_dim)
            self.object_dim = int(shared.object_dim) if objects else 0
            self.has_objects = bool(objects)
        else:
            self.image_dim = int(image.dim if isinstance(image, PanoramaDescriptor)
                                 else image.embed_dim)
            self.object_dim = 0 if obj is None else int(getattr(obj, "embed_dim", 0) or obj.dim)
            self.has_objects = obj is not None
        self.needs_fit = isinstance(image, PanoramaDescriptor)
        self.register_buffer("fitted", torch.tensor(not self.needs_fit))
        self.requires_grad_(False)
        self.eval()

    @property
    def device(self) -> torch.device:
        return self.fitted.device

    @classmethod
    def from_paths(cls, image_checkpoint: str | None, object_checkpoint: str | None,
                   objects: bool = True) -> GraphEncoders:
        """Checkpoint encoders where a path is given, descriptors otherwise. A shared-backbone
        ``image_checkpoint`` serves both halves (``object_checkpoint``: null, the same file or
        the object-stage checkpoint it was built on; :func:`check_backbone_pair`)."""
        from tsgm.models.encoders import CheckpointError, check_backbone_pair, load_encoder

        loaded = load_encoder(image_checkpoint) if image_checkpoint else None
        if loaded is not None and loaded.kind == "shared":  # one read of the file
            if objects:
                check_backbone_pair(image_checkpoint, object_checkpoint, loaded.checkpoint_meta)
            if not loaded.has_image_branch:
                raise CheckpointError(
                    f"{image_checkpoint}: a shared backbone without an image branch (the object "
                    "stage's output): train the image branch with tsgm-pretrain-image "
                    f"backbone_checkpoint={image_checkpoint} and pass its image_encoder.pt")
            arch = {"shared": {"kind": "shared", "config": dict(loaded.config),
                               "path": str(image_checkpoint)}, "objects": bool(objects)}
            return cls(None, None, arch, shared=loaded, objects=objects)
        if loaded is not None:
            if loaded.kind != "image":
                raise CheckpointError(f"{image_checkpoint}: holds an {loaded.kind!r} encoder, "
                                      "expected an 'image' or 'shared' encoder")
            image: nn.Module = loaded
            arch_i = {"kind": "checkpoint", "config": dict(loaded.config),
                      "path": str(image_checkpoint)}
        else:
            image, arch_i = PanoramaDescriptor(), {"kind": "descriptor"}
        obj: nn.Module | None = None
        arch_o: dict[str, Any] | None = None
        if objects:
            if object_checkpoint:
                obj = load_encoder(object_checkpoint)
                if obj.kind == "shared":
                    raise CheckpointError(
                        f"object_checkpoint {object_checkpoint} holds a shared backbone but "
                        f"image_checkpoint {image_checkpoint or 'null'} is not one: pass the "
                        "image stage's shared image_encoder.pt as image_checkpoint")
                if obj.kind != "object":
                    raise CheckpointError(f"{object_checkpoint}: holds an {obj.kind!r} encoder, "
                                          "expected an 'object' encoder")
                arch_o = {"kind": "checkpoint", "config": dict(obj.config),
                          "path": str(object_checkpoint)}
            else:
                obj, arch_o = BoxStatsDescriptor(), {"kind": "descriptor"}
        return cls(image, obj, {"image": arch_i, "object": arch_o})

    @classmethod
    def from_arch(cls, arch: Mapping[str, Any]) -> GraphEncoders:
        """Untrained encoders of a recorded architecture (``GraphEncoders.arch``)."""
        from tsgm.models.encoders import ImageEncoder, ObjectEncoder, SharedEncoder

        if "shared" in arch:
            a = arch["shared"]
            return cls(None, None, {"shared": dict(a), "objects": bool(arch["objects"])},
                       shared=SharedEncoder(**a["config"]), objects=bool(arch["objects"]))
        a_i, a_o = arch["image"], arch.get("object")
        image = (ImageEncoder(**a_i["config"]) if a_i["kind"] == "checkpoint"
                 else PanoramaDescriptor())
        obj = None
        if a_o is not None:
            obj = (ObjectEncoder(**a_o["config"]) if a_o["kind"] == "checkpoint"
                   else BoxStatsDescriptor())
        return cls(image, obj, {"image": dict(a_i), "object": None if a_o is None else dict(a_o)})

    def train(self, mode: bool = True) -> GraphEncoders:
        return super().train(False)  # frozen: GroupNorm/BatchNorm stay in inference mode

    @torch.no_grad()
    def fit(self, rgb: Tensor, depth: Tensor) -> GraphEncoders:
        """Fit the panorama descriptor's mean spectrum (a no-op for checkpoint encoders)."""
        if self.needs_fit:
            dev = self.fitted.device
            self.image.fit(rgb.to(dev), depth.to(dev))
            self.fitted.fill_(True)
        return self

    def _check_fitted(self) -> None:
        if not bool(self.fitted):
            raise RuntimeError(
                "the panorama descriptor is not fitted: call GraphEncoders.fit(rgb, depth) on "
                "panoramas of training houses first (the BC stage does this)"
            )

    @torch.no_grad()
    def encode_frames(self, rgb: Tensor, depth: Tensor | None, boxes: Tensor, mask: Tensor,
                      images: bool = True) -> tuple[Tensor | None, Tensor | None]:
        """Both features of F frames: ``(F, Di)`` (None when ``images`` is False) and
        ``(F, K, Do)`` (None without an object encoder); a shared backbone runs once.
        ``depth`` may be None where nothing reads it (object features of an RGB encoder)."""
        self._check_fitted()
        with exact_float32(rgb.device.type):
            if self.shared is not None:
                x = self.shared.prepare(rgb, None if depth is None else depth.float())
                if not self.has_objects:
                    return self.shared(x) if images else None, None
                return self.shared.encode(x, boxes.float(), mask.bool(), images=images)
            img = self.encode_images(rgb, depth) if images else None
            if self.obj is None:
                return img, None
            if isinstance(self.obj, BoxStatsDescriptor):
                return img, self.obj(rgb, boxes.float(), mask.bool())
            return img, self.obj(self.obj.prepare(rgb), boxes.float(), mask.bool())

    @torch.no_grad()
    def encode_images(self, rgb: Tensor, depth: Tensor) -> Tensor:
        self._check_fitted()
        with exact_float32(rgb.device.type):
            if self.shared is not None:
                return self.shared(self.shared.prepare(rgb, depth.float()))
            if isinstance(self.image, PanoramaDescriptor):
                return self.image(rgb, depth.float())
            return self.image(self.image.prepare(rgb, depth.float()))

    @torch.no_grad()
    def encode_objects(self, rgb: Tensor, boxes: Tensor, mask: Tensor,
                       depth: Tensor | None = None) -> Tensor:
        """Object features alone (``depth`` is needed by a shared RGB-D backbone only)."""
        if not self.has_objects:
            raise RuntimeError("this agent has no object encoder (objects=False)")
        if self.shared is not None and self.shared.use_depth and depth is None:
            raise ValueError("encode_objects: this shared backbone reads RGB-D, pass depth")
        return self.encode_frames(rgb, depth, boxes, mask, images=False)[1]

    @torch.no_grad()
    def encode_batch(self, batch: Mapping[str, Tensor], goal: bool = True, chunk: int = 32
                     ) -> dict[str, Tensor]:
        """Frozen features of a (B, T, ...) batch, on this module's device:
        ``graph_image_features`` (B, T, Di) and ``graph_object_features`` (B, T, K, Do) of the
        valid frames (``mask``; zeros elsewhere), ``graph_goal_features`` (B, Di) of the goals.
        Frames go ``chunk`` at a time (on a CPU, large fresh buffers cost page faults: 256
        panoramas at once are ~3x slower than chunks of 32, measured)."""
        dev = self.fitted.device
        mask = batch["mask"].bool()
        B, T = mask.shape
        K = batch["det_mask"].shape[-1]
        img = torch.zeros(B * T, self.image_dim, device=dev)
        obj = torch.zeros(B * T, K, max(self.object_dim, 1), device=dev)
        idx = mask.flatten().nonzero().squeeze(1).to(dev)
        rgb, depth = batch["rgb"].flatten(0, 1), batch["depth"].flatten(0, 1)
        boxes, dmask = batch["det_boxes"].flatten(0, 1), batch["det_mask"].flatten(0, 1)
        for c in idx.split(chunk) if idx.numel() else ():  # a batch of idle lanes: no frame
            ci = c.to(rgb.device)
            fi, fo = self.encode_frames(rgb[ci].to(dev), depth[ci].to(dev), boxes[ci].to(dev),
                                        dmask[ci].to(dev))
            img[c] = fi.float()
            if fo is not None:
                obj[c] = fo.float()
        out = {"graph_image_features": img.view(B, T, -1),
               "graph_object_features": obj.view(B, T, K, -1)}
        if goal:
            out["graph_goal_features"] = self.encode_goals(batch)
        return out

    def encode_goals(self, batch: Mapping[str, Tensor], lanes: Tensor | None = None) -> Tensor:
        """(B, Di) features of a batch's per-lane goals (``goal_rgb`` / ``goal_depth``);
        ``lanes``: encode only those (the other rows are zero)."""
        dev = self.fitted.device
        rgb, depth = batch["goal_rgb"], batch["goal_depth"]
        if lanes is None:
            return self.encode_images(rgb.to(dev), depth.to(dev)).float()
        out = torch.zeros(rgb.shape[0], self.image_dim, device=dev)
        if lanes.numel():
            li = lanes.to(rgb.device)
            out[lanes.to(dev)] = self.encode_images(rgb[li].to(dev), depth[li].to(dev)).float()
        return out


# ----------------------------------------------------------------------------- memory snapshots


def _pad_dim(t: Tensor, dim: int, size: int, value: float | int | bool) -> Tensor:
    missing = size - t.shape[dim]
    if missing <= 0:
        return t
    shape = list(t.shape)
    shape[dim] = missing
    return torch.cat([t, t.new_full(shape, value)], dim)


@dataclass
class MemoryView:
    """Copies of the graph memories of G (lane, step) pairs, trimmed to the used node slots
    (valid nodes are always a prefix in ``GraphState``) and padded to a common size: what the
    learned part reads. Object fields are None for an agent without objects."""

    image_features: Tensor  #: (G, n, Di)
    image_mask: Tensor  #: (G, n) bool
    A_im: Tensor  #: (G, n, n) bool, no self loops
    image_last_visit: Tensor | None = None  #: (G, n) long graph step of the last visit, -1 pad
    image_position: Tensor | None = None  #: (G, n, 2) where each node was created (labels only)
    current_node: Tensor | None = None  #: (G,) long the current node, -1 for an empty graph
    node_objects: Tensor | None = None  #: (G, n, Kn) long object ids < m, -1 padded
    object_features: Tensor | None = None  #: (G, m, Do)
    object_categories: Tensor | None = None  #: (G, m) long, -1 empty
    object_scores: Tensor | None = None  #: (G, m)
    object_mask: Tensor | None = None  #: (G, m) bool

    @classmethod
    def from_state(cls, s: GraphState, lanes: Tensor, objects: bool) -> MemoryView:
        """Snapshot of ``s`` for the env indices ``lanes`` (a copy: later updates don't leak)."""
        n = max(1, int(s.image_mask[lanes].sum(1).max())) if lanes.numel() else 1
        view = cls(
            image_features=s.image_features[lanes, :n],
            image_mask=s.image_mask[lanes, :n],
            A_im=s.A_im[lanes, :n, :n],
            image_last_visit=s.image_last_visit[lanes, :n],
            image_position=s.image_position[lanes, :n],
            current_node=s.current_node[lanes],
        )
        if objects:
            m = max(1, int(s.object_mask[lanes].sum(1).max())) if lanes.numel() else 1
            view = replace(
                view,
                node_objects=s.node_objects[lanes, :n],
                object_features=s.object_features[lanes, :m],
                object_categories=s.object_categories[lanes, :m],
                object_scores=s.object_scores[lanes, :m],
                object_mask=s.object_mask[lanes, :m],
            )
        return view

    @staticmethod
    def cat(views: Sequence[MemoryView]) -> MemoryView:
        """Concatenate along G, padding to the largest n and m."""
        n = max(v.image_mask.shape[1] for v in views)
        out: dict[str, Tensor | None] = {
            "image_features": torch.cat([_pad_dim(v.image_features, 1, n, 0.0) for v in views]),
            "image_mask": torch.cat([_pad_dim(v.image_mask, 1, n, False) for v in views]),
            "A_im": torch.cat([_pad_dim(_pad_dim(v.A_im, 1, n, False), 2, n, False)
                               for v in views]),
            "image_last_visit": torch.cat([_pad_dim(v.image_last_visit, 1, n, -1)
                                           for v in views]),
            "image_position": torch.cat([_pad_dim(v.image_position, 1, n, 0.0) for v in views]),
            "current_node": torch.cat([v.current_node for v in views]),
        }
        if views[0].object_mask is not None:
            m = max(v.object_mask.shape[1] for v in views)
            out["node_objects"] = torch.cat([_pad_dim(v.node_objects, 1, n, -1) for v in views])
            for key, fill in (("object_features", 0.0), ("object_categories", -1),
                              ("object_scores", 0.0), ("object_mask", False)):
                out[key] = torch.cat([_pad_dim(getattr(v, key), 1, m, fill) for v in views])
        return MemoryView(**out)

    def index(self, idx: Tensor) -> MemoryView:
        """The views at ``idx`` (G' indices)."""
        return MemoryView(**{f.name: None if getattr(self, f.name) is None
                             else getattr(self, f.name)[idx] for f in fields(self)})

    @property
    def num_graphs(self) -> int:
        return self.image_mask.shape[0]

    @property
    def A_c(self) -> Tensor:
        """(G, n, m) bool image-object affinity from ``node_objects``."""
        no, m = self.node_objects, self.object_mask.shape[1]
        dense = torch.zeros(*no.shape[:-1], m + 1, dtype=torch.bool, device=no.device)
        dense.scatter_(-1, torch.where(no >= 0, no, m), True)
        return dense[..., :m]

    def affinities(self) -> tuple[Tensor, Tensor]:
        """``(A_c, A_ob)`` with ``A_ob = A_c^T (A_im + I) A_c > 0`` (Appendix B)."""
        a_c = self.A_c
        eye = torch.eye(self.A_im.shape[-1], dtype=torch.bool, device=a_c.device)
        ac = a_c.to(torch.float32)
        paths = ac.transpose(1, 2) @ ((self.A_im | eye).to(torch.float32) @ ac)
        return a_c, paths > 0


@dataclass
class MemoryBatch:
    """What :meth:`TSGMAgent.build_memory` hands to :meth:`TSGMAgent.forward_memory` for B lanes
    x T steps: the distinct graphs (``view``, G of them), which lane each belongs to and, per
    (lane, step), which graph is current (``source``); the frozen features of the frames and the
    goal; the builder's events."""

    B: int
    T: int
    starts: Tensor  #: (B, T) bool: recurrent state and graph were reset before this step
    view: MemoryView | None = None  #: G distinct graphs
    lane: Tensor | None = None  #: (G,) lane of each graph
    step: Tensor | None = None  #: (G,) step at which each graph was snapshot
    source: Tensor | None = None  #: (B, T) long index into the G graphs
    image_features: Tensor | None = None  #: (B, T, Di) frozen features of the frames
    #: frozen feature of the goal: (B, Di) one goal per lane, (B, T, Di) per-step goals (PPO
    #: rollouts, whose lanes cross episodes), None: ``act``'s cache
    goal_features: Tensor | None = None
    events: Tensor | None = None  #: (B, T) GraphEvent codes
    num_image_nodes: Tensor | None = None  #: (B, T)
    num_object_nodes: Tensor | None = None  #: (B, T)
    graph_step: Tensor | None = None  #: (B, T) the graph's step counter after this step
    #: frozen features of the goal image's objects (goal-object queries): ``features`` (B, K,
    #: Do), ``categories``, ``scores``, ``mask`` (B, K) per lane (rows of lanes whose goal was
    #: not encoded are masked), or (B, T, K, ...) for per-step goals
    goal_objects: dict[str, Tensor] | None = None

    def select(self, lanes: Tensor) -> MemoryBatch:
        """The memory of the lanes ``lanes`` (B',) only, graphs and indices renumbered: PPO's
        recurrent minibatches (whole lanes) read one ``build_memory`` of the whole rollout."""
        lanes = lanes.to(self.starts.device)
        out = MemoryBatch(B=lanes.numel(), T=self.T, starts=self.starts[lanes])
        for key in ("image_features", "goal_features", "events", "num_image_nodes",
                    "num_object_nodes", "graph_step"):
            value = getattr(self, key)
            setattr(out, key, None if value is None else value[lanes])
        if self.goal_objects is not None:
            out.goal_objects = {k: v[lanes] for k, v in self.goal_objects.items()}
        if self.view is None:
            return out
        new_lane = torch.full((self.B,), -1, dtype=torch.long, device=lanes.device)
        new_lane[lanes] = torch.arange(lanes.numel(), device=lanes.device)
        keep = (new_lane[self.lane] >= 0).nonzero().squeeze(1)
        new_graph = torch.full((self.lane.numel(),), -1, dtype=torch.long, device=lanes.device)
        new_graph[keep] = torch.arange(keep.numel(), device=lanes.device)
        out.view = self.view.index(keep)
        out.lane = new_lane[self.lane[keep]]
        out.step = self.step[keep]
        out.source = new_graph[self.source[lanes]]
        return out


def goal_segments(starts: Tensor) -> tuple[Tensor, Tensor]:
    """Episode segments of (B, T) lanes for per-step goals: ``(first, segment)`` with
    ``first`` (S,) the flat (b-major) index of each segment's first step (every lane's step 0
    and each episode start) and ``segment`` (B T,) the segment of every step."""
    seg = starts.bool().clone()
    seg[:, 0] = True
    flat = seg.flatten()
    return flat.nonzero().squeeze(1), flat.long().cumsum(0) - 1


# ----------------------------------------------------------------------------- state and outputs


@dataclass
class AgentState:
    """Per-lane state carried between steps / windows (B lanes).

    ``rnn``: GRU ``(layers, B, H)`` or LSTM ``(h, c)``; ``graph``: the lanes' graph memories
    (:class:`tsgm.memory.GraphState`, updated **in place** by every step: ``clone()`` for a
    snapshot), None without a graph; ``prev_action`` (B,) long, ``-1`` after a reset (used by
    :meth:`TSGMAgent.act`; BC batches carry their own); ``goal``: ``act``'s cache of the goal
    embedding (B, d) (None: none yet); ``goal_stale`` (B,) bool: the lanes whose cached goal
    is out of date (a reset marks its lanes; ``act`` re-encodes only those goals), None: all
    current; ``goal_objects``: the cache of the embedded goal-image objects ``((B, K, d), mask
    (B, K))`` of an agent with goal-object queries, stale with ``goal``; ``goal_frozen``: the
    cache of the goals' frozen image features (B, Di) of an agent with the goal-similarity
    cue, stale with ``goal``."""

    rnn: RNNState
    graph: GraphState | None
    prev_action: Tensor
    goal: Tensor | None = None
    goal_stale: Tensor | None = None
    goal_objects: tuple[Tensor, Tensor] | None = None
    goal_frozen: Tensor | None = None

    def stale_goal_lanes(self) -> Tensor | None:
        """Indices of the lanes whose goal ``act`` must encode; None: every lane (no cache)."""
        if self.goal is None:
            return None
        if self.goal_stale is None:
            return self.prev_action.new_zeros(0)
        return self.goal_stale.nonzero().squeeze(1)

    def detach(self) -> AgentState:
        rnn = (tuple(h.detach() for h in self.rnn) if isinstance(self.rnn, tuple)
               else self.rnn.detach())
        goal = None if self.goal is None else self.goal.detach()
        objects = (None if self.goal_objects is None
                   else (self.goal_objects[0].detach(), self.goal_objects[1]))
        return replace(self, rnn=rnn, goal=goal, goal_objects=objects)  # goal_frozen: frozen

    def clone(self) -> AgentState:
        rnn = (tuple(h.clone() for h in self.rnn) if isinstance(self.rnn, tuple)
               else self.rnn.clone())
        return AgentState(rnn, None if self.graph is None else self.graph.clone(),
                          self.prev_action.clone(),
                          None if self.goal is None else self.goal.clone(),
                          None if self.goal_stale is None else self.goal_stale.clone(),
                          None if self.goal_objects is None
                          else tuple(t.clone() for t in self.goal_objects),
                          None if self.goal_frozen is None else self.goal_frozen.clone())

    def select(self, lanes: Tensor) -> AgentState:
        """The state of the lanes ``lanes`` (RNN, previous action, goal cache; the graph is
        left out: a subset is read from a :class:`MemoryBatch`, not updated)."""
        rnn = (tuple(h[:, lanes] for h in self.rnn) if isinstance(self.rnn, tuple)
               else self.rnn[:, lanes])
        return AgentState(rnn, None, self.prev_action[lanes],
                          None if self.goal is None else self.goal[lanes],
                          None if self.goal_stale is None else self.goal_stale[lanes],
                          None if self.goal_objects is None
                          else tuple(t[lanes] for t in self.goal_objects),
                          None if self.goal_frozen is None else self.goal_frozen[lanes])

    @staticmethod
    def cat(states: Sequence[AgentState]) -> AgentState:
        """The lanes of ``states`` one after the other (e.g. env groups stepped apart, merged
        for one PPO update); the goal cache is dropped."""
        first = states[0]
        if isinstance(first.rnn, tuple):
            rnn: RNNState = tuple(torch.cat(hs, 1) for hs in zip(*(x.rnn for x in states),
                                                                   strict=True))
        else:
            rnn = torch.cat([x.rnn for x in states], 1)
        graph = (None if first.graph is None
                 else GraphState.cat([x.graph for x in states]))
        return AgentState(rnn, graph, torch.cat([x.prev_action for x in states]))

    def state_dict(self, device: torch.device | str | None = "cpu") -> dict[str, Any]:
        """Plain tensors (for a training checkpoint), moved to ``device`` (None: kept where
        they are); the goal cache is not kept."""
        rnn = list(self.rnn) if isinstance(self.rnn, tuple) else [self.rnn]
        graph = None if self.graph is None else {
            f.name: getattr(self.graph, f.name).to(device) for f in fields(GraphState)}
        return {"rnn": [h.detach().to(device) for h in rnn], "graph": graph,
                "prev_action": self.prev_action.to(device)}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any], device: torch.device | str) -> AgentState:
        rnn = [h.to(device) for h in d["rnn"]]
        graph = None
        if d["graph"] is not None:
            g = {k: v.to(device) for k, v in d["graph"].items()}
            if "image_position" not in g:  # a checkpoint from before node positions were kept
                g["image_position"] = g["image_features"].new_zeros(
                    *g["image_mask"].shape, 2)
            graph = GraphState(**g)
        return cls(tuple(rnn) if len(rnn) == 2 else rnn[0], graph, d["prev_action"].to(device))


class AgentOutput(NamedTuple):
    """Per (lane, step) outputs, shapes ``(B, T, ...)``."""

    logits: Tensor  #: (B, T, 4) action logits
    progress: Tensor  #: (B, T) progress monitor p^
    goal_sensor: Tensor  #: (B, T) goal sensor s^
    features: Tensor  #: (B, T, hidden) recurrent output (PPO's value head reads it)
    image_attention: Tensor | None  #: (B, T, n) current-observation attention over image nodes
    events: Tensor | None  #: (B, T) GraphEvent codes
    num_image_nodes: Tensor | None  #: (B, T)
    num_object_nodes: Tensor | None  #: (B, T)
    goal_direction: Tensor | None = None  #: (B, T, bins) logits (policy.direction_bins > 0)
    path_direction: Tensor | None = None  #: (B, T, bins) logits
    distance: Tensor | None = None  #: (B, T) metres to the goal
    #: (B, T) cos(frozen observation, frozen goal) image features (``model.goal_similarity``)
    goal_similarity: Tensor | None = None
    goal_attention: Tensor | None = None  #: (B, T, n) the goal query's attention over image nodes
    #: (B, T, n, 2) where each image node of the step's graph was created (given the poses, as
    #: BC windows give them; zeros otherwise) and (B, T, n) which nodes exist: attention labels
    node_positions: Tensor | None = None
    node_mask: Tensor | None = None


def batch_observations(obs: Mapping[str, Any], device: torch.device | str | None = None
                       ) -> dict[str, Tensor]:
    """Env observations -> tensors with a leading env dim: one env's dict (``rgb`` (H, W, 3))
    gets one, a vector env's (``rgb`` (B, H, W, 3)) keeps its own. Only the keys the agent
    reads are converted (``det_mask`` to bool, categories to long), and frozen graph features
    where the caller has computed them (:meth:`TSGMAgent.frozen_features`)."""
    single = np.ndim(obs["rgb"]) == 3
    out: dict[str, Tensor] = {}
    given = tuple(k for k in FEATURE_KEYS[:2] if k in obs)
    goal_objects = tuple(k for k in GOAL_OBJECT_KEYS if k in obs)
    for key in (*STEP_OBS_KEYS, *GOAL_OBS_KEYS, *goal_objects, *given):
        t = torch.as_tensor(np.asarray(obs[key]) if not torch.is_tensor(obs[key]) else obs[key])
        if single:
            t = t[None]
        if key in ("det_mask", "goal_det_mask"):
            t = t.bool()
        elif key in ("det_categories", "goal_det_categories"):
            t = t.long()
        elif t.is_floating_point():
            t = t.float()
        out[key] = t.to(device) if device is not None else t
    return out


# ----------------------------------------------------------------------------- the agent


def choose_actions(logits: Tensor, deterministic: bool = False,
                   generator: torch.Generator | None = None,
                   stop_threshold: float | None = None, goal_sensor: Tensor | None = None,
                   goal_sensor_threshold: float | None = None,
                   similarity: Tensor | None = None,
                   goal_similarity_threshold: float | None = None,
                   goal_similarity_gate: float | None = None) -> Tensor:
    """Actions (B,) from policy logits (B, A): sampled from the softmax, or its argmax
    (``deterministic``). With a stop rule, STOP is a decision rather than a per-step draw:
    STOP where p(STOP) >= ``stop_threshold``, the goal sensor ``goal_sensor`` (B,) >=
    ``goal_sensor_threshold`` or the goal similarity ``similarity`` (B,) (the cosine between
    the frozen features of observation and goal) >= ``goal_similarity_threshold`` (any rule
    given), otherwise a move sampled (or argmax-ed) from the moves' renormalised
    probabilities, so an agent far from the goal never stops by chance.
    ``goal_similarity_gate`` vetoes STOP where the similarity is below it, whichever way STOP
    came (with no rule: the policy's own draw; a vetoed STOP becomes a move drawn from the
    renormalised moves, so the moves keep the policy's odds)."""
    probs = logits.float().softmax(-1)
    stop = int(Action.STOP)
    rules = (stop_threshold, goal_sensor_threshold, goal_similarity_threshold)
    if all(tau is None for tau in rules) and goal_similarity_gate is None:
        if deterministic:
            return probs.argmax(-1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(1)
    for name, tau in zip(("stop_threshold", "goal_sensor_threshold",
                          "goal_similarity_threshold"), rules, strict=True):
        if tau is not None and not 0.0 < tau <= 1.0:
            raise ValueError(f"{name} must be in (0, 1], got {tau}")
    if goal_similarity_gate is not None and not -1.0 <= goal_similarity_gate <= 1.0:
        raise ValueError(f"goal_similarity_gate must be in [-1, 1] (a cosine), "
                         f"got {goal_similarity_gate}")
    if similarity is None and (goal_similarity_threshold is not None
                               or goal_similarity_gate is not None):
        raise ValueError("goal_similarity_threshold / goal_similarity_gate need the goal "
                         "similarity (an agent trained with model.goal_similarity=true)")
    drawn = None  # no rule: the policy's own draw decides STOP, and keeps its moves
    if all(tau is None for tau in rules):
        drawn = (probs.argmax(-1) if deterministic
                 else torch.multinomial(probs, 1, generator=generator).squeeze(1))
        decide = drawn == stop
    else:
        decide = torch.zeros(probs.shape[0], dtype=torch.bool, device=probs.device)
    if stop_threshold is not None:
        decide |= probs[:, stop] >= stop_threshold
    if goal_sensor_threshold is not None:
        if goal_sensor is None:
            raise ValueError("goal_sensor_threshold needs the goal sensor's estimates")
        decide |= goal_sensor.float() >= goal_sensor_threshold
    if goal_similarity_threshold is not None:
        decide |= similarity.float() >= goal_similarity_threshold
    if goal_similarity_gate is not None:
        decide &= similarity.float() >= goal_similarity_gate
    moves = probs.clone()
    moves[:, stop] = 0.0
    if deterministic:
        move = moves.argmax(-1)
    else:
        move = torch.multinomial(moves, 1, generator=generator).squeeze(1)
    if drawn is not None:
        move = torch.where(drawn == stop, move, drawn)
    return torch.where(decide, torch.full_like(move, stop), move)


NODE_AGE_BUCKETS = 10  #: the current node, then ages 1, 2-3, 4-7, ..., >= 256 steps


def node_age_buckets(view: MemoryView, src: Tensor, graph_step: Tensor) -> Tensor:
    """(F, n) long node-age bucket of every image node of the graph each of F (lane, step)
    pairs sees (``src`` (F,) into the view's graphs; ``graph_step`` (F,) the graph's step
    counter after that step): 0 for the current node, else ``1 + min(floor(log2(age)), 8)``
    with ``age = graph_step - 1 - last visit`` (>= 1). The view is a snapshot from the last step
    that changed the graph; the steps after it (the agent STAYs at its current node, the only
    node whose last visit moves) are exactly what ``graph_step`` adds."""
    last = view.image_last_visit[src]
    age = (graph_step[:, None] - 1 - last).clamp(min=1)
    bucket = 1 + torch.floor(torch.log2(age.float())).long().clamp(max=NODE_AGE_BUCKETS - 2)
    slot = torch.arange(last.shape[1], device=last.device)[None, :]
    current = slot == view.current_node[src][:, None]
    return torch.where(current, torch.zeros_like(bucket), bucket)


class SimilarityEncoding(nn.Module):
    """A cosine in [-1, 1] as ``centers`` Gaussian bumps (width ``width``) over [-0.2, 1]: a
    scalar the policy can threshold anywhere without learning the scale (the bumps are
    dense where the goal-similarity separates "at the goal", 0.8-1)."""

    centers = 16
    width = 0.08

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mu", torch.linspace(-0.2, 1.0, self.centers), persistent=False)

    def forward(self, s: Tensor) -> Tensor:
        return torch.exp(-(((s[..., None] - self.mu) / self.width) ** 2))


class TSGMAgent(nn.Module):
    """TSGM (or a baseline) for image-goal navigation; see the module docstring.

    Args (the ``model`` config's groups, as plain mappings):
        dim: d, size of node states, queries and embeddings.
        encoder: :class:`~tsgm.models.panorama.PanoramaEncoder` arguments.
        memory: ``type`` ("graph" | "none"), ``objects`` (bool), ``image_checkpoint`` /
            ``object_checkpoint`` (frozen encoders; None: descriptors), any
            :class:`tsgm.memory.GraphBuilder` option (thresholds tau_i = 0.75, tau_o = 0.8,
            capacities ...); other keys are ignored here (the stage's).
        mixer: :class:`~tsgm.models.mixer.CrossGraphMixer` arguments (``update``, ``L``,
            ``rank``, ``hidden_dim``).
        attention: :class:`~tsgm.models.attention.MemoryAttention` arguments.
        policy: :class:`~tsgm.models.policy.RecurrentPolicy` arguments (``rnn``,
            ``hidden_dim``, ``num_layers``, ``action_embed_dim``).
        category_dim: size of the object category embedding (two-layer network, Appendix B).
        goal_objects: query the object memory with the goal image's detected objects too (the
            reference implementation's goal-object queries; TSGM only, it needs object nodes):
            their attention contexts, averaged over the goal's objects, join the features.
        fusion: ``"late"`` (the paper: observation and goal encoded apart, met in the memory
            attention and the policy) or ``"early"`` (their channels stacked into one panorama
            encoder pass, :class:`~tsgm.models.panorama.PanoramaEncoder` ``paired``).
        node_age: add a learned embedding of each image node's age to its state after the
            mixer (the reference's node-time embedding): the current node gets its own row,
            the others one per log2 bucket of the steps since their last visit (1, 2-3, 4-7,
            ..., >= 256): a "where am I, where have I been" cue.
        goal_similarity: feed the policy (and the aux heads) the cosine between the frozen image
            features of the observation and of the goal, as a radial-basis encoding
            (:class:`SimilarityEncoding`): "does this look like the goal?", the cue a STOP
            needs (on val_mini's oracle steps it separates "within 1 m" from the rest with
            AUC 0.94, docs/imitation.md). Graph variants only (it reads their encoder).
        graph_encoders: ready frozen encoders (default: built from ``memory``'s paths).
        graph_encoder_arch: build the frozen encoders untrained from this recorded
            architecture instead (a saved agent: its state_dict holds their weights).
    """

    def __init__(
        self,
        dim: int = 128,
        encoder: Mapping[str, Any] | None = None,
        memory: Mapping[str, Any] | None = None,
        mixer: Mapping[str, Any] | None = None,
        attention: Mapping[str, Any] | None = None,
        policy: Mapping[str, Any] | None = None,
        category_dim: int = 32,
        node_age: bool = False,
        goal_objects: bool = False,
        goal_similarity: bool = False,
        fusion: str = "late",
        graph_encoders: GraphEncoders | None = None,
        graph_encoder_arch: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        memory = dict(memory or {})
        self.memory_type = memory.get("type", "graph")
        if self.memory_type not in MEMORY_TYPES:
            raise ValueError(f"memory.type must be one of {MEMORY_TYPES}, got "
                             f"{self.memory_type!r}")
        self.dim = dim
        self.has_graph = self.memory_type == "graph"
        self.use_objects = self.has_graph and bool(memory.get("objects", True))
        if fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
        self.fusion = fusion
        self.encoder = PanoramaEncoder(**dict(encoder or {}), paired=fusion == "early")
        e_dim = self.encoder.out_dim
        n_context = 0
        self.graph_encoders: GraphEncoders | None = None
        if self.has_graph:
            if graph_encoders is None:
                graph_encoders = (
                    GraphEncoders.from_arch(graph_encoder_arch) if graph_encoder_arch else
                    GraphEncoders.from_paths(memory.get("image_checkpoint"),
                                             memory.get("object_checkpoint"), self.use_objects))
            if self.use_objects and not graph_encoders.has_objects:
                raise ValueError("memory.objects=True needs graph encoders with an object encoder")
            self.graph_encoders = graph_encoders
            self.image_node = nn.Sequential(nn.Linear(graph_encoders.image_dim, dim),
                                            nn.LayerNorm(dim))
            self.obs_proj = nn.Sequential(nn.Linear(e_dim + dim, dim), nn.LayerNorm(dim))
            if self.use_objects:
                self.category = nn.Sequential(
                    nn.Embedding(NUM_COCO_CLASSES, category_dim), nn.ReLU(inplace=True),
                    nn.Linear(category_dim, category_dim))
                self.object_node = nn.Sequential(
                    nn.Linear(graph_encoders.object_dim + category_dim + 1, dim),
                    nn.LayerNorm(dim))
            self.mixer = CrossGraphMixer(dim, dim, objects=self.use_objects, **dict(mixer or {}))
            self.image_attention = MemoryAttention(dim, **dict(attention or {}))
            self.node_age = nn.Embedding(NODE_AGE_BUCKETS, dim) if node_age else None
            if self.node_age is not None:
                nn.init.zeros_(self.node_age.weight)  # starts as the model without it
            n_context = 2
            if self.use_objects:
                self.object_attention = MemoryAttention(dim, **dict(attention or {}))
                n_context = 4
            self.builder_kwargs = {k: memory[k] for k in BUILDER_KEYS if k in memory}
            if not self.use_objects:  # no objects: CO is undefined, localise on images alone
                self.builder_kwargs.update(empty_co_passes=True, max_object_nodes=1)
        else:
            self.obs_proj = nn.Sequential(nn.Linear(e_dim, dim), nn.LayerNorm(dim))
        self.goal_objects = bool(goal_objects)
        if self.goal_objects:
            if not self.use_objects:
                raise ValueError("goal_objects=True needs object nodes (memory.type=graph, "
                                 "memory.objects=true): VGM and RGBD+RL have none")
            self.goal_object_attention = MemoryAttention(dim, **dict(attention or {}))
            n_context += 1
        self.goal_similarity: nn.Module | None = None
        if goal_similarity:
            if not self.has_graph:
                raise ValueError("goal_similarity=True needs the frozen graph image encoder "
                                 "(memory.type=graph): RGBD+RL has none")
            self.goal_similarity = nn.Sequential(SimilarityEncoding(),
                                                 nn.Linear(SimilarityEncoding.centers, dim),
                                                 nn.ReLU(inplace=True))
            n_context += 1
        policy = dict(policy or {})
        feat_dim = (n_context + 2) * dim
        aux_dim = feat_dim if policy.get("aux_from") == "context" else 2 * dim
        if self.goal_similarity is not None and policy.get("aux_from") != "context":
            aux_dim += dim  # the goal sensor reads the cue too
        self.policy = RecurrentPolicy(feat_dim, aux_dim, **policy)
        #: frames per frozen-encoder call (GraphEncoders.encode_batch); None: by device
        self.encode_chunk_size: int | None = None
        self._builders: dict[tuple[int, str], GraphBuilder] = {}

    # -- state ---------------------------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        return self.policy.actor.weight.device

    @property
    def encode_chunk(self) -> int:
        """Frames per frozen-encoder call: 32 on the CPU (past that a call only waits on
        memory), 256 on CUDA (a ResNet18 call of 32 frames leaves most of a GPU idle; 256
        panoramas of 64 x 252 take well under 1 GiB of activations). ``encode_chunk_size``
        overrides it."""
        if self.encode_chunk_size is not None:
            return self.encode_chunk_size
        return 256 if self.device.type == "cuda" else 32

    @property
    def graph_encoder_arch(self) -> dict[str, Any] | None:
        return None if self.graph_encoders is None else self.graph_encoders.arch

    def _builder(self, batch_size: int) -> GraphBuilder:
        key = (batch_size, str(self.device))
        if key not in self._builders:
            ge = self.graph_encoders
            self._builders[key] = GraphBuilder(
                batch_size, image_dim=ge.image_dim, object_dim=max(ge.object_dim, 1),
                device=self.device, **self.builder_kwargs)
        return self._builders[key]

    def initial_state(self, batch_size: int) -> AgentState:
        """Fresh state for ``batch_size`` lanes (empty graphs, zero RNN, no previous action)."""
        dev = self.device
        graph = None
        if self.has_graph:
            b = self._builder(batch_size)
            graph = GraphState.empty(batch_size, b.config.max_image_nodes,
                                     b.config.max_object_nodes, b.config.max_objects_per_node,
                                     b.image_dim, b.object_dim, device=dev)
        return AgentState(self.policy.initial_state(batch_size, dev), graph,
                          torch.full((batch_size,), -1, dtype=torch.long, device=dev))

    def reset_state(self, state: AgentState, mask: Tensor) -> AgentState:
        """Start new episodes in the lanes where ``mask`` (B,) is True (in place for the graph,
        a new RNN state); their cached goals are marked stale (the next ``act`` encodes the
        new goals of those lanes only)."""
        mask = torch.as_tensor(mask, dtype=torch.bool, device=self.device)
        if state.graph is not None and bool(mask.any()):
            b = self._builder(mask.shape[0])
            b.state = state.graph
            b.reset(mask)
        prev = torch.where(mask, torch.full_like(state.prev_action, -1), state.prev_action)
        stale = None
        if state.goal is not None:
            stale = mask if state.goal_stale is None else state.goal_stale | mask
        # every cache goes along: the goal caches of the lanes not reset stay valid (dropping
        # one would leave those lanes' rows as the zeros a partial goal encode leaves there)
        return AgentState(mask_state(state.rnn, ~mask), state.graph, prev, state.goal, stale,
                          state.goal_objects, state.goal_frozen)

    # -- frozen part ---------------------------------------------------------------------------

    @torch.no_grad()
    def build_memory(self, batch: Mapping[str, Tensor], state: AgentState,
                     goal: bool = True, goal_lanes: Tensor | None = None) -> MemoryBatch:
        """The frozen half of a step: encode the frames, update the lanes' graphs step by step
        (``state.graph``, in place), snapshot each distinct graph. ``batch`` holds (B, T, ...)
        step keys (``rgb``, ``depth``, ``det_*``), ``mask`` (B, T), ``episode_start`` (B, T),
        ``continues`` (B,) and ``goal_rgb``/``goal_depth``: (B, ...) one goal per lane (BC
        windows), or (B, T, ...) per step (PPO rollouts, whose lanes cross episodes: each
        episode segment's goal is encoded once). Lanes start afresh (graph and RNN) at step 0
        where ``continues`` is False and at any ``episode_start``.
        ``goal=False`` skips the goal's frozen feature (``act`` has it cached); ``goal_lanes``
        (one goal per lane only) encodes just those lanes' goals (the other rows stay zero)."""
        mask = batch["mask"].bool()
        B, T = mask.shape
        starts = batch["episode_start"].bool().clone()
        starts[:, 0] |= ~batch["continues"].bool().view(B)
        out = MemoryBatch(B=B, T=T, starts=starts)
        if not self.has_graph:
            return out
        dev = self.device
        per_step_goal = batch["goal_rgb"].dim() == 5
        if FEATURE_KEYS[0] in batch:  # computed by the data loader's workers or by the caller
            feats = {k: batch[k].to(dev) for k in FEATURE_KEYS if k in batch}
        else:
            feats = self.graph_encoders.encode_batch(batch, False, self.encode_chunk)
        if goal and not per_step_goal and FEATURE_KEYS[2] not in feats:
            feats[FEATURE_KEYS[2]] = self.graph_encoders.encode_goals(batch, goal_lanes)
        img, obj = feats["graph_image_features"], feats["graph_object_features"]
        if goal and per_step_goal:  # one goal per episode segment, spread over its steps
            first, segment = goal_segments(starts)
            seg = self.graph_encoders.encode_images(
                batch["goal_rgb"].flatten(0, 1)[first].to(dev),
                batch["goal_depth"].flatten(0, 1)[first].to(dev)).float()
            out.goal_features = seg[segment.to(dev)].view(B, T, -1)
        elif goal:
            out.goal_features = feats["graph_goal_features"]
        if goal and self.goal_objects:
            out.goal_objects = self._goal_object_features(batch, starts, goal_lanes)
        builder = self._builder(B)
        builder.state = state.graph
        cats = batch["det_categories"].long()
        scores = batch["det_scores"].float()
        det_mask = batch["det_mask"].bool()
        if not self.use_objects:  # the builder sees no detections: one always-masked slot
            cats, scores = cats[..., :1], scores[..., :1]
            det_mask, obj = torch.zeros_like(det_mask[..., :1]), obj[:, :, :1]
        # the poses of BC windows give each node's place, for the attention labels only
        positions = batch["position"].to(dev).float() if "position" in batch else None
        views, lanes, steps = [], [], []
        source = torch.empty(B, T, dtype=torch.long, device=dev)
        events = torch.empty(B, T, dtype=torch.long, device=dev)
        n_img = torch.empty(B, T, dtype=torch.long, device=dev)
        n_obj = torch.zeros(B, T, dtype=torch.long, device=dev)
        graph_step = torch.empty(B, T, dtype=torch.long, device=dev)
        unchanged = torch.tensor(_UNCHANGED, device=dev)
        count = 0
        for t in range(T):
            if bool(starts[:, t].any()):
                builder.reset(starts[:, t])
            ev = builder.update(img[:, t], obj[:, t], cats[:, t], scores[:, t], det_mask[:, t],
                                active=mask[:, t],
                                positions=None if positions is None else positions[:, t])
            s = builder.state
            changed = starts[:, t] | ~torch.isin(ev, unchanged)
            if t == 0:
                changed[:] = True  # the window's first graph is always snapshot
            idx = changed.nonzero().squeeze(1)
            if idx.numel():
                views.append(MemoryView.from_state(s, idx, self.use_objects))
                lanes.append(idx)
                steps.append(torch.full_like(idx, t))
                source[:, t] = source[:, t - 1] if t else 0
                source[idx, t] = count + torch.arange(idx.numel(), device=dev)
                count += idx.numel()
            else:
                source[:, t] = source[:, t - 1]
            events[:, t] = ev
            graph_step[:, t] = s.step
            n_img[:, t] = s.num_image_nodes
            if self.use_objects:
                n_obj[:, t] = s.num_object_nodes
        out.view = MemoryView.cat(views)
        out.lane = torch.cat(lanes)
        out.step = torch.cat(steps)
        out.source = source
        out.image_features = img
        out.events, out.num_image_nodes, out.num_object_nodes = events, n_img, n_obj
        out.graph_step = graph_step
        return out

    def _goal_object_features(self, batch: Mapping[str, Tensor], starts: Tensor,
                              lanes: Tensor | None) -> dict[str, Tensor]:
        """Frozen features of the goal images' detections (see ``MemoryBatch.goal_objects``)."""
        missing = [k for k in GOAL_OBJECT_KEYS if k not in batch]
        if missing:
            raise KeyError(f"goal_objects=True: the batch has no {', '.join(missing)} (the "
                           f"goal image's detections)")
        dev = self.device
        keys = ("goal_rgb", "goal_depth", *GOAL_OBJECT_KEYS)
        per_step = batch["goal_rgb"].dim() == 5
        if per_step:  # per-step goals: encoded at each episode segment's first step
            first, segment = goal_segments(starts)
            g = {k: batch[k].flatten(0, 1)[first.to(batch[k].device)].to(dev) for k in keys}
            rows = None
        else:
            g = {k: batch[k].to(dev) for k in keys}
            rows = None if lanes is None else lanes.to(dev)
        n, k = g["goal_det_mask"].shape
        mask = g["goal_det_mask"].bool()
        if rows is not None:  # only these lanes' goals are new: the others stay masked
            keep = torch.zeros(n, dtype=torch.bool, device=dev)
            keep[rows] = True
            mask = mask & keep[:, None]
        feats = torch.zeros(n, k, self.graph_encoders.object_dim, device=dev)
        todo = mask.any(1).nonzero().squeeze(1)
        if todo.numel():
            feats[todo] = self.graph_encoders.encode_objects(
                g["goal_rgb"][todo], g["goal_det_boxes"][todo].float(), mask[todo],
                g["goal_depth"][todo].float()).float()
        out = {"features": feats, "categories": g["goal_det_categories"].long(),
               "scores": g["goal_det_scores"].float(), "mask": mask}
        if per_step:  # spread over the segments' steps: (B, T, K, ...)
            B, T = starts.shape
            seg = segment.to(dev)
            out = {k: v[seg].view(B, T, *v.shape[1:]) for k, v in out.items()}
        return out

    def _embed_goal_objects(self, go: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        cats = self.category(go["categories"].clamp(min=0)).to(go["features"].dtype)
        emb = self.object_node(torch.cat([go["features"], cats, go["scores"][..., None]], -1))
        return emb, go["mask"]

    # -- learned part --------------------------------------------------------------------------

    def _embed_frames(self, rgb: Tensor, depth: Tensor, valid: Tensor,
                      goal_rgb: Tensor | None = None, goal_depth: Tensor | None = None
                      ) -> Tensor:
        """Panorama embeddings of the valid frames (F, ...) -> (F, E), zeros elsewhere (early
        fusion: each frame with its goal, (F, ...) too)."""
        idx = valid.nonzero().squeeze(1)
        out = torch.zeros(rgb.shape[0], self.encoder.out_dim, device=self.device)
        if idx.numel() == 0:
            return out
        if self.fusion == "early":
            emb = self.encoder(rgb[idx], depth[idx], goal_rgb[idx], goal_depth[idx])
        else:
            emb = self.encoder(rgb[idx], depth[idx])
        return out.to(emb.dtype).index_copy(0, idx, emb)

    def _embed_goals(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """Goal panorama embeddings (late: alone; early: paired with itself)."""
        if self.fusion == "early":
            return self.encoder(rgb, depth, rgb, depth)
        return self.encoder(rgb, depth)

    def _frame_goals(self, batch: Mapping[str, Tensor], T: int) -> tuple[Tensor, Tensor] | None:
        """Each frame's goal panorama (B T, ...) for early fusion; None for late fusion."""
        if self.fusion != "early":
            return None
        rgb, depth = batch["goal_rgb"], batch["goal_depth"]
        if rgb.dim() == 5:  # per-step goals
            return rgb.flatten(0, 1), depth.flatten(0, 1)
        return rgb.repeat_interleave(T, 0), depth.repeat_interleave(T, 0)

    def _observation(self, pano: Tensor, frozen: Tensor | None) -> Tensor:
        if not self.has_graph:
            return self.obs_proj(pano)
        return self.obs_proj(torch.cat([pano, self.image_node(frozen).to(pano.dtype)], -1))

    def forward_memory(self, batch: Mapping[str, Tensor], mem: MemoryBatch, state: AgentState,
                       use_goal_cache: bool = False) -> tuple[AgentOutput, AgentState]:
        """The learned half: embeddings, mixer, attention, policy over ``mem``'s B x T steps;
        returns the outputs and the new state (RNN advanced, graph as left by build_memory)."""
        B, T = mem.B, mem.T
        valid = batch["mask"].bool().flatten()
        pano = self._embed_frames(batch["rgb"].flatten(0, 1), batch["depth"].flatten(0, 1), valid,
                                  *(self._frame_goals(batch, T) or ()))
        goal = state.goal if use_goal_cache else None
        stale = state.stale_goal_lanes() if use_goal_cache else None
        if batch["goal_rgb"].dim() == 5:  # per-step goals: embed each episode segment's once
            first, segment = goal_segments(mem.starts)
            goal_pano = self._embed_goals(batch["goal_rgb"].flatten(0, 1)[first],
                                          batch["goal_depth"].flatten(0, 1)[first])
            frozen_goal = (None if mem.goal_features is None
                           else mem.goal_features.flatten(0, 1)[first])
            g = self._observation(goal_pano, frozen_goal)[segment]  # (B T, d)
            goal = g.view(B, T, -1)[:, -1]  # the lanes' current goals (act's cache)
        else:
            if goal is None:
                goal_pano = self._embed_goals(batch["goal_rgb"], batch["goal_depth"])
                goal = self._observation(goal_pano, mem.goal_features)
            elif stale is not None and stale.numel():  # only the lanes that got a new goal
                goal_pano = self._embed_goals(batch["goal_rgb"][stale], batch["goal_depth"][stale])
                frozen_goal = None if mem.goal_features is None else mem.goal_features[stale]
                goal = goal.index_copy(0, stale, self._observation(goal_pano, frozen_goal)
                                       .to(goal.dtype))
            g = goal.repeat_interleave(T, 0)  # (B T, d)
        goal_frozen = None  # (B T, Di) per (lane, step); the lanes' (B, Di) for act's cache
        if self.goal_similarity is not None:
            goal_frozen, lane_goal_frozen = self._frozen_goals(mem, state, use_goal_cache, stale,
                                                               batch["goal_rgb"].dim() == 5)
        goal_objects = None  # (B T, K, d), (B T, K) per (lane, step); cache: (B, K, d), (B, K)
        if self.goal_objects:
            goal_objects, cache = self._goal_object_queries(mem, state, use_goal_cache, stale,
                                                            batch["goal_rgb"].dim() == 5)
        frozen = None if mem.image_features is None else mem.image_features.flatten(0, 1)
        x_t = self._observation(pano, frozen)  # (B T, d), b-major
        parts: list[Tensor] = []
        attention = goal_attention = node_positions = node_mask = None
        if self.has_graph:
            v = mem.view
            hi = self.image_node(v.image_features)
            ho = a_c = a_ob = None
            if self.use_objects:
                feats = v.object_features
                cats = self.category(v.object_categories.clamp(min=0)).to(feats.dtype)
                ho = self.object_node(torch.cat([feats, cats, v.object_scores[..., None]], -1))
                a_c, a_ob = v.affinities()
            graph_goal = g[mem.lane * T + mem.step]  # the goal of each graph's episode
            mi, mo = self.mixer(hi, ho, v.A_im, a_ob, a_c, graph_goal, v.image_mask,
                                v.object_mask)
            src = mem.source.flatten()  # the graph each (lane, step) sees
            queries = torch.stack([g, x_t], 1)  # (B T, 2, d): goal and current observation
            nodes = mi[src]
            if self.node_age is not None:
                nodes = nodes + self.node_age(node_age_buckets(v, src, mem.graph_step.flatten()))
            ci, w_i = self.image_attention(queries, nodes, v.image_mask[src])
            parts += [ci[:, 0], ci[:, 1]]
            attention = w_i[:, 1].view(B, T, -1)
            goal_attention = w_i[:, 0].view(B, T, -1)
            node_mask = v.image_mask[src].view(B, T, -1)
            node_positions = v.image_position[src].view(B, T, -1, 2)
            if self.use_objects:
                co, _ = self.object_attention(queries, mo[src], v.object_mask[src])
                parts += [co[:, 0], co[:, 1]]
            if goal_objects is not None:  # the goal's objects query the object memory
                q, q_mask = goal_objects
                cg, _ = self.goal_object_attention(q, mo[src], v.object_mask[src])
                w = q_mask.to(cg.dtype)[..., None]
                parts.append((cg * w).sum(1) / w.sum(1).clamp(min=1.0))  # zeros: no objects
        cue: list[Tensor] = []
        sim = None
        if goal_frozen is not None:  # cos(F^i(obs), F^i(goal)); 0 on padded steps
            sim = F.cosine_similarity(frozen.float(), goal_frozen.float(), dim=-1)
            cue.append(self.goal_similarity(sim).to(x_t.dtype))
            parts += cue
        feats = torch.cat([*parts, x_t, g], -1).view(B, T, -1)
        aux = (feats if self.policy.aux_from == "context"
               else torch.cat([x_t, g, *cue], -1).view(B, T, -1))
        out, rnn = self.policy(feats, batch["prev_action"], batch["collided"], aux, state.rnn,
                               mem.starts)
        new_state = AgentState(rnn, state.graph, state.prev_action,
                               goal.detach() if use_goal_cache else None,
                               goal_objects=(cache if use_goal_cache and self.goal_objects
                                             else None),
                               goal_frozen=(lane_goal_frozen if use_goal_cache
                                            and goal_frozen is not None else None))
        return (
            AgentOutput(out.logits, out.progress, out.goal_sensor, out.features, attention,
                        mem.events, mem.num_image_nodes, mem.num_object_nodes,
                        out.goal_direction, out.path_direction, out.distance,
                        None if sim is None else sim.view(B, T), goal_attention,
                        node_positions, node_mask),
            new_state,
        )

    def _frozen_goals(self, mem: MemoryBatch, state: AgentState, use_goal_cache: bool,
                      stale: Tensor | None, per_step: bool) -> tuple[Tensor, Tensor]:
        """The goal's frozen image feature of every (lane, step) (B T, Di) and the lanes'
        (B, Di), for :meth:`act`'s cache (kept with ``state.goal``, stale with it)."""
        T = mem.T
        if per_step:  # (B, T, Di): each step's episode's goal
            return mem.goal_features.flatten(0, 1), mem.goal_features[:, -1]
        # the cache is as current as the goal embedding's (None there: every goal again)
        cache = state.goal_frozen if use_goal_cache and state.goal is not None else None
        if cache is None:
            lanes = mem.goal_features
        elif stale is not None and stale.numel():
            lanes = cache.index_copy(0, stale, mem.goal_features[stale].to(cache.dtype))
        else:
            lanes = cache
        return lanes.repeat_interleave(T, 0), lanes

    def _goal_object_queries(self, mem: MemoryBatch, state: AgentState, use_goal_cache: bool,
                             stale: Tensor | None, per_step: bool
                             ) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor] | None]:
        """The embedded goal objects of every (lane, step) and the lanes' cache for ``act``."""
        B, T = mem.B, mem.T
        if per_step:  # each step's goal (B, T, K, ...)
            emb, mask = self._embed_goal_objects({k: v.flatten(0, 1)
                                                  for k, v in mem.goal_objects.items()})
            last = (emb.view(B, T, *emb.shape[1:])[:, -1], mask.view(B, T, -1)[:, -1])
            return (emb, mask), last
        cache = state.goal_objects if use_goal_cache else None
        if cache is None or mem.goal_objects is not None and stale is None:
            cache = self._embed_goal_objects(mem.goal_objects)
        elif stale is not None and stale.numel():  # only the lanes that got a new goal
            emb, mask = self._embed_goal_objects(mem.goal_objects)
            cache = (cache[0].index_copy(0, stale, emb[stale].to(cache[0].dtype)),
                     cache[1].index_copy(0, stale, mask[stale]))
        return (cache[0].repeat_interleave(T, 0), cache[1].repeat_interleave(T, 0)), cache

    def forward_sequence(self, batch: Mapping[str, Tensor], state: AgentState | None = None
                         ) -> tuple[AgentOutput, AgentState]:
        """A BC window: ``batch`` as in ``tsgm.data.dataset`` (B, T, ...), ``state`` the lanes'
        state after the previous window (None: fresh). Returns per-step outputs and the state to
        carry to the next window (detach its RNN part for truncated BPTT)."""
        B = batch["mask"].shape[0]
        state = self.initial_state(B) if state is None else state
        mem = self.build_memory(batch, state)
        return self.forward_memory(batch, mem, state)

    forward = forward_sequence

    @torch.inference_mode()  # outputs are only read or copied (PPO storage), never trained
    def frozen_features(self, obs: Mapping[str, Any]) -> dict[str, Tensor]:
        """The graph encoders' features of one step's observations (``obs`` as :meth:`act`
        takes them): ``graph_image_features`` (B, Di), ``graph_object_features`` (B, K, Do);
        empty without a graph memory. Passed along in ``obs``, ``act`` uses them instead of
        encoding again, and a rollout that keeps them replays without encoding (PPO). All
        lanes of a vector env go through the encoders together (``encode_chunk`` a call)."""
        if not self.has_graph:
            return {}
        o = batch_observations(obs, self.device)
        ones = torch.ones(o["rgb"].shape[0], 1, dtype=torch.bool, device=self.device)
        feats = self.graph_encoders.encode_batch(
            {**{k: o[k][:, None] for k in STEP_OBS_KEYS}, "mask": ones}, goal=False,
            chunk=self.encode_chunk)
        return {k: v[:, 0] for k, v in feats.items()}

    @torch.no_grad()
    def act(self, obs: Mapping[str, Any], state: AgentState | None = None,
            deterministic: bool = False, generator: torch.Generator | None = None,
            stop_threshold: float | None = None, goal_sensor_threshold: float | None = None,
            goal_similarity_threshold: float | None = None,
            goal_similarity_gate: float | None = None
            ) -> tuple[Tensor, AgentState, AgentOutput]:
        """One env step for B envs: ``obs`` as the env returns it (one env, or a vector env's
        batch), ``state`` from the previous call (None: new episodes; after an env reset call
        :meth:`reset_state`). Returns ``(actions (B,), state, outputs (B, 1, ...))``; actions
        are sampled (``deterministic``: argmax), or with ``stop_threshold`` /
        ``goal_sensor_threshold`` / ``goal_similarity_threshold`` /
        ``goal_similarity_gate`` chosen by the stop rule (:func:`choose_actions`)."""
        o = batch_observations(obs, self.device)
        B = o["rgb"].shape[0]
        state = self.initial_state(B) if state is None else state
        batch: dict[str, Tensor] = {k: o[k][:, None] for k in (*STEP_OBS_KEYS, *FEATURE_KEYS)
                                    if k in o}
        batch.update({k: o[k] for k in (*GOAL_OBS_KEYS, *GOAL_OBJECT_KEYS) if k in o})
        ones = torch.ones(B, 1, dtype=torch.bool, device=self.device)
        batch.update(prev_action=state.prev_action[:, None], mask=ones,
                     episode_start=~ones, continues=ones[:, 0])
        stale = state.stale_goal_lanes()  # None: every lane's goal; else just these lanes
        mem = self.build_memory(batch, state, goal=stale is None or bool(stale.numel()),
                                goal_lanes=stale)
        out, state = self.forward_memory(batch, mem, state, use_goal_cache=True)
        similarity = None if out.goal_similarity is None else out.goal_similarity[:, 0]
        action = choose_actions(out.logits[:, 0], deterministic, generator, stop_threshold,
                                out.goal_sensor[:, 0], goal_sensor_threshold, similarity,
                                goal_similarity_threshold, goal_similarity_gate)
        state.prev_action = action
        return action, state, out
