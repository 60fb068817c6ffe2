"""Topological semantic graph memory (Algorithm 1 of Kim et al., CoRL 2022), batched over envs.

One :class:`GraphBuilder` holds the graphs of ``B`` environments as padded tensors and applies
one step of Algorithm 1 to all of them at once (``update``), on whatever device its tensors live.
The same code serves data collection, behaviour cloning, PPO rollouts and evaluation.

Representation (see ``docs/memory.md`` for the reasoning and the measured costs):

* image nodes: ``image_features (B, N, Di)`` (L2-normalised) + ``image_mask`` + creation and
  last-visit steps; ``A_im (B, N, N)`` is a dense bool matrix. A step writes O(1) entries of it
  and reads one row (O(N)); nothing per step touches the N x N block.
* image-object edges ``A_c`` are stored as adjacency lists ``node_objects (B, N, Kn)`` (object
  ids, -1 padded). This is exact: Algorithm 1 only creates image-object edges when an image node
  is created, from that step's (at most ``Kn = max_objects_per_node``) detections, so every row
  of ``A_c`` has at most ``Kn`` ones. Dense ``A_c (B, N, M)`` is materialised on demand.
* ``A_ob = A_c^T (A_im + I) A_c`` (binarised) is computed on demand (``GraphState.A_ob``), never
  inside ``update``; the update rules only need image-object lists.

Per step the work is O(N * Di) for the image similarity search plus a bounded amount of object
work (candidates x objects-per-node x detections), independent of M.

The step has two implementations of the same rules: batched torch ops (``_step``, any device)
and one C call (``tsgm.memory.native``, CPU float32; the default there). See "Backends" below.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal, NamedTuple, get_args

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tsgm.memory import native

__all__ = ["BACKENDS", "CapacityPolicy", "CoMode", "FeatureUpdate", "GraphBackend", "GraphBuilder",
           "GraphConfig", "GraphEvent", "GraphState", "Stat", "store_created_positions"]



# The rules' choices as str Enums: Hydra schemas (which take GraphConfig as their node) check
# them at composition; GraphConfig keeps their plain string values at run time.
class CapacityPolicy(str, enum.Enum):
    drop = "drop"
    replace_lru = "replace_lru"


class FeatureUpdate(str, enum.Enum):
    always = "always"
    other = "other"
    never = "never"


class CoMode(str, enum.Enum):
    detections = "detections"
    memory = "memory"


class GraphBackend(str, enum.Enum):
    auto = "auto"
    torch = "torch"
    native = "native"


Backend = Literal["auto", "torch", "native"]
BACKENDS: tuple[str, ...] = get_args(Backend)


class GraphEvent(enum.IntEnum):
    """What ``GraphBuilder.update`` did for one environment (the returned per-env codes)."""

    INACTIVE = 0  #: env masked out by ``active``: nothing changed, step counter not advanced
    STAY = 1  #: similar to the current node (> tau_i) but no node passed the localisation test
    LOCALIZED = 2  #: an existing node passed sim >= tau_i and CO > co_threshold: feature updated
    NEW_NODE = 3  #: a new image node was added (and this step's detections were processed)
    DROPPED = 4  #: a new node was due but the image memory is full (capacity_policy="drop")


class Stat(enum.IntEnum):
    """Columns of ``GraphState.stats`` (per-env counters since the last reset)."""

    DROPPED_IMAGE_NODES = 0  #: new image nodes not added because N was full ("drop")
    DROPPED_OBJECT_NODES = 1  #: new object nodes not added because M was full
    EVICTED_IMAGE_NODES = 2  #: image nodes replaced by a new node ("replace_lru")
    EVICTED_OBJECT_NODES = 3  #: object nodes replaced by a new object ("replace_lru")
    DROPPED_DETECTIONS = 4  #: valid detections beyond max_objects_per_node (lowest scores)
    TRUNCATED_CANDIDATES = 5  #: steps with > num_candidates nodes at sim >= tau_i, none passing CO
    TRUNCATED_NEIGHBORS = 6  #: new-node steps whose last node had > max_neighbor_nodes neighbours


def store_created_positions(table: Tensor, events: Tensor, current_node: Tensor,
                            positions: Tensor) -> Tensor:
    """Write ``positions`` (B, P) into ``table`` (B, N, P) at the node each env's update just
    created (``events`` NEW_NODE, the new node is ``current_node``); other rows untouched (a
    re-localised node keeps the place it was created at). Returns the envs written (E,)."""
    new = (events.to(table.device) == int(GraphEvent.NEW_NODE)).nonzero().squeeze(1)
    table[new, current_node.to(table.device)[new]] = positions.to(table)[new]
    return new


# Fill value of every state field in an empty graph (used by reset).
_EMPTY: dict[str, float | int | bool] = {
    "image_features": 0.0,
    "image_mask": False,
    "image_created": -1,
    "image_last_visit": -1,
    "image_position": 0.0,
    "A_im": False,
    "node_objects": -1,
    "object_features": 0.0,
    "object_categories": -1,
    "object_scores": 0.0,
    "object_mask": False,
    "object_last_seen": -1,
    "current_node": -1,
    "step": 0,
    "stats": 0,
}


@dataclass
class GraphState:
    """The graphs of B environments as padded tensors (leading dim = env).

    Shapes below are for a batched state; ``state[i]`` / ``GraphState.stack`` add or remove
    leading dims like tensor indexing does, and the derived ``A_c`` / ``A_ob`` follow.
    """

    image_features: Tensor  #: (B, N, Di) float, L2-normalised, zero where empty
    image_mask: Tensor  #: (B, N) bool, valid image nodes: always the first num_image_nodes slots
    image_created: Tensor  #: (B, N) long, step at which the node was created, -1 empty
    #: (B, N) long, last step the node was created, localised to or current; -1 empty
    image_last_visit: Tensor
    #: (B, N, 2) float, where the agent stood when the node was created, if ``update`` was
    #: given positions (training labels and evaluation only: no policy reads it), else 0
    image_position: Tensor
    A_im: Tensor  #: (B, N, N) bool, symmetric image affinity, zero diagonal
    #: (B, N, Kn) long, ids of the objects connected to each node (the ones of A_c's row),
    #: left-packed, -1 padded
    node_objects: Tensor
    object_features: Tensor  #: (B, M, Do) float, L2-normalised
    object_categories: Tensor  #: (B, M) long, -1 where empty (validity is object_mask)
    object_scores: Tensor  #: (B, M) float, detection score of the stored feature
    object_mask: Tensor  #: (B, M) bool, valid object nodes: the first num_object_nodes slots
    object_last_seen: Tensor  #: (B, M) long, last step the object was detected, -1 empty
    current_node: Tensor  #: (B,) long, last localised image node, -1 for an empty graph
    step: Tensor  #: (B,) long, number of updates applied since the last reset
    stats: Tensor  #: (B, len(Stat)) long, capacity / truncation counters, see ``Stat``

    @classmethod
    def empty(
        cls,
        num_envs: int,
        max_image_nodes: int,
        max_object_nodes: int,
        max_objects_per_node: int,
        image_dim: int,
        object_dim: int,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> GraphState:
        B, N, M, Kn = num_envs, max_image_nodes, max_object_nodes, max_objects_per_node
        shapes: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
            "image_features": ((B, N, image_dim), dtype),
            "image_mask": ((B, N), torch.bool),
            "image_created": ((B, N), torch.long),
            "image_last_visit": ((B, N), torch.long),
            "image_position": ((B, N, 2), dtype),
            "A_im": ((B, N, N), torch.bool),
            "node_objects": ((B, N, Kn), torch.long),
            "object_features": ((B, M, object_dim), dtype),
            "object_categories": ((B, M), torch.long),
            "object_scores": ((B, M), dtype),
            "object_mask": ((B, M), torch.bool),
            "object_last_seen": ((B, M), torch.long),
            "current_node": ((B,), torch.long),
            "step": ((B,), torch.long),
            "stats": ((B, len(Stat)), torch.long),
        }
        return cls(
            **{
                name: torch.full(shape, _EMPTY[name], dtype=dt, device=device)
                for name, (shape, dt) in shapes.items()
            }
        )

    # -- container utilities -------------------------------------------------------------------

    def apply(self, fn: Callable[[Tensor], Tensor]) -> GraphState:
        """A new state with ``fn`` applied to every tensor field."""
        return GraphState(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def to(self, *args: Any, **kwargs: Any) -> GraphState:
        """Like ``Tensor.to``; dtype conversions only touch the floating-point fields."""
        device = kwargs.pop("device", None)
        dtype = kwargs.pop("dtype", None)
        for a in args:
            if isinstance(a, torch.dtype):
                dtype = a
            else:
                device = a
        return self.apply(
            lambda t: t.to(
                device=device,
                dtype=dtype if dtype is not None and t.is_floating_point() else None,
                **kwargs,
            )
        )

    def clone(self) -> GraphState:
        return self.apply(torch.clone)

    def __getitem__(self, index: Any) -> GraphState:
        """Index the env dimension (int, slice, bool mask or index tensor), like a tensor."""
        return self.apply(lambda t: t[index])

    @staticmethod
    def cat(states: Sequence[GraphState], dim: int = 0) -> GraphState:
        """Concatenate states along the env dimension (e.g. merge two vector envs' graphs)."""
        return GraphState(
            **{
                f.name: torch.cat([getattr(s, f.name) for s in states], dim)
                for f in fields(GraphState)
            }
        )

    @staticmethod
    def stack(states: Sequence[GraphState], dim: int = 0) -> GraphState:
        """Stack states along a new leading dimension (e.g. a rollout's per-step snapshots)."""
        return GraphState(
            **{
                f.name: torch.stack([getattr(s, f.name) for s in states], dim)
                for f in fields(GraphState)
            }
        )

    @property
    def device(self) -> torch.device:
        return self.image_features.device

    @property
    def num_image_nodes(self) -> Tensor:
        """(B,) long number of image nodes."""
        return self.image_mask.sum(-1)

    @property
    def num_object_nodes(self) -> Tensor:
        """(B,) long number of object nodes."""
        return self.object_mask.sum(-1)

    # -- derived affinities (computed on demand; compute once per step and reuse) ----------------

    @property
    def A_c(self) -> Tensor:
        """(B, N, M) bool image-object affinity, materialised from ``node_objects``."""
        no = self.node_objects
        M = self.object_mask.shape[-1]
        dense = torch.zeros(*no.shape[:-1], M + 1, dtype=torch.bool, device=no.device)
        dense.scatter_(-1, torch.where(no >= 0, no, M), True)  # column M collects the padding
        return dense[..., :M]

    @property
    def A_ob(self) -> Tensor:
        """(B, M, M) bool object affinity ``A_c^T (A_im + I) A_c > 0`` (appendix B), in float32;
        see ``object_affinity``. Never computed by ``update``: compute it once per step."""
        return self.object_affinity()

    def object_affinity(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """``A_c^T (A_im + I) A_c > 0`` with the two matmuls in ``dtype``.

        Every term is >= 0 and the products accumulate in float32, so the binarised result is
        exact in any float dtype: ``torch.bfloat16`` is ~4x faster on CPUs with AMX / AVX512-BF16
        (and on GPUs), slower on CPUs without. Costs O(N^2 M + N M^2) per env (~15 ms at N=100,
        M=500, B=16 in float32 on one core of the benchmark machine).
        """
        # bool -> uint8 view -> float is much cheaper than a direct bool -> float conversion
        ac = self.A_c.view(torch.uint8).to(dtype)
        a_im = self.A_im | torch.eye(self.A_im.shape[-1], dtype=torch.bool, device=ac.device)
        paths = ac.transpose(-1, -2) @ (a_im.view(torch.uint8).to(dtype) @ ac)
        return paths.bool()  # counts of paths are >= 0: nonzero means connected

    def stat(self, which: Stat) -> Tensor:
        """One counter column of ``stats``."""
        return self.stats[..., int(which)]


@dataclass
class GraphConfig:
    """Rules of Algorithm 1 and the choices where the paper is ambiguous (see GraphBuilder).

    The one source of the graph's defaults: the stages' Hydra schemas derive their graph nodes
    from it (``model.memory`` of tsgm-train and tsgm-finetune, ``graph`` of tsgm-evaluate,
    ``memory`` of tsgm-draw-graph), and YAML holds overrides only."""

    max_image_nodes: int = 100  # N
    max_object_nodes: int = 500  # M
    image_threshold: float = 0.75  # tau_i
    object_threshold: float = 0.8  # tau_o
    max_objects_per_node: int = 32
    co_threshold: float = 0.1
    co_mode: CoMode = CoMode.detections
    empty_co_passes: bool = False
    num_candidates: int = 8
    neighbor_hops: int = 1
    max_neighbor_nodes: int = 8
    connect_matched_objects: bool = True
    relocalize_updates_current: bool = True
    capacity_policy: CapacityPolicy = CapacityPolicy.drop
    relocalize_feature_update: FeatureUpdate = FeatureUpdate.other

    @classmethod
    def unknown_rules(cls, names: Any) -> list[str]:
        """The names among ``names`` that are no graph rule (no field of this class), sorted."""
        return sorted(set(names) - {f.name for f in fields(cls)})

    @classmethod
    def from_node(cls, node: Any, **overrides: Any) -> GraphConfig:
        """The rules out of any mapping or schema node that holds them (a config node such as
        ``model.memory`` has more keys; they are ignored), with ``overrides`` on top."""
        get = node.get if hasattr(node, "get") else (lambda k, d: getattr(node, k, d))
        values = {f.name: get(f.name, f.default) for f in fields(cls)}
        return cls(**{**values, **overrides})

    def __post_init__(self) -> None:
        # plain strings at run time (an Enum member from a schema compares equal, but prints
        # and hashes as its name in messages and lookups)
        for name in ("co_mode", "capacity_policy", "relocalize_feature_update"):
            setattr(self, name, getattr(getattr(self, name), "value", getattr(self, name)))
        if self.relocalize_feature_update not in ("always", "other", "never"):
            raise ValueError("relocalize_feature_update must be 'always', 'other' or 'never', "
                             f"got {self.relocalize_feature_update!r}")
        if self.max_image_nodes < 1 or self.max_object_nodes < 1 or self.max_objects_per_node < 1:
            raise ValueError("max_image_nodes, max_object_nodes, max_objects_per_node must be >= 1")
        if self.co_mode not in ("detections", "memory"):
            raise ValueError(f"co_mode must be 'detections' or 'memory', got {self.co_mode!r}")
        if self.capacity_policy not in ("drop", "replace_lru"):
            raise ValueError(f"capacity_policy must be 'drop' or 'replace_lru', got "
                             f"{self.capacity_policy!r}")
        if self.neighbor_hops not in (0, 1):
            raise ValueError(f"neighbor_hops must be 0 or 1, got {self.neighbor_hops}")
        if self.num_candidates < 1 or self.max_neighbor_nodes < 0:
            raise ValueError("num_candidates must be >= 1 and max_neighbor_nodes >= 0")
        # a threshold past its measure's range is a rule too (SMT's tau_i = 1.01: no view is
        # ever "the same place"); a NaN or a string would fail every comparison silently
        for name in ("image_threshold", "object_threshold", "co_threshold"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
                raise ValueError(f"{name} must be a number, got {value!r}")


@functools.cache
def _warn_native_unavailable(why: str) -> None:
    warnings.warn(f"GraphBuilder: the native graph step is unavailable, using the torch path "
                  f"({why})", RuntimeWarning, stacklevel=4)


def _check_finite(image_features: Tensor, object_features: Tensor, object_scores: Tensor,
                  object_mask: Tensor, active: Tensor | None) -> None:
    """NaN / inf in an input would silently corrupt the graph (a NaN similarity passes no test,
    so every step adds a node): refuse them, naming the input and the env, before anything is
    written. Padded detections (mask False) and inactive envs may hold anything. (The torch
    step's check; the C step makes the same one in C, at no cost.)"""
    dev = image_features.device
    valid = object_mask.to(dev, torch.bool)
    feats, scores = object_features.to(dev), object_scores.to(dev)
    # one sum is not finite when any term is not (or, rarely, overflows): the cheap first test
    total = (image_features.sum() + torch.where(valid, scores, 0).sum()
             + torch.where(valid[..., None], feats, 0).sum())
    if torch.isfinite(total):
        return
    bad = torch.stack([
        ~image_features.isfinite().all(-1),
        (valid & ~feats.isfinite().all(-1)).any(-1),
        (valid & ~scores.isfinite()).any(-1),
    ], dim=0)
    if active is not None:
        bad &= active.to(dev, torch.bool)
    if bool(bad.any()):
        which, env = (int(x) for x in bad.nonzero()[0])
        raise ValueError(native.non_finite_message(which, env))


# Category sentinels: an invalid detection / a missing object then equals no real category, so
# one equality test also checks validity.
_NO_DETECTION = torch.iinfo(torch.long).min
_NO_OBJECT = _NO_DETECTION + 1

# Order of the mutually exclusive event masks stacked in update (for the event codes).
_EVENT_ORDER = (GraphEvent.STAY, GraphEvent.LOCALIZED, GraphEvent.NEW_NODE, GraphEvent.DROPPED)


def _rows(table: Tensor, ids: Tensor, off: Tensor) -> Tensor:
    """``table[e, ids[e, ...]]`` for a (B, R, ...) ``table`` and (E, ...) ``ids``, ``off`` (E,)
    being ``R *`` the env of each row (``_env_offsets``): one flat row gather (much cheaper on
    CPU than advanced indexing)."""
    flat = (ids + off.view(-1, *(1,) * (ids.ndim - 1))).reshape(-1)
    rows = table.reshape(-1, *table.shape[2:]).index_select(0, flat)
    return rows.view(*ids.shape, *table.shape[2:])


def _pack(ids: Tensor) -> Tensor:
    """Move the valid ids (>= 0) of each row (last dim) to the front, keeping their order."""
    valid = (ids >= 0).view(torch.uint8)  # valid first: descending, stable
    return ids.gather(-1, valid.argsort(dim=-1, descending=True, stable=True))


def _trim(ids: Tensor) -> tuple[Tensor, Tensor]:
    """Left-packed id lists (..., W) cut to the longest list (at least 1), and their lengths."""
    counts = (ids >= 0).sum(-1)
    return ids[..., : max(1, int(counts.max()))], counts


def _pick(x: Tensor, envs: Tensor, num_envs: int) -> Tensor:
    """The rows ``envs`` of ``x``; ``x`` itself when ``envs`` are all ``num_envs`` envs."""
    return x if envs.shape[0] == num_envs else x.index_select(0, envs)


class _Detections(NamedTuple):
    """This step's detections, sorted by score (highest first), padding columns removed."""

    f: Tensor  # (B, K, Do) L2-normalised features
    c: Tensor  # (B, K) categories; _NO_DETECTION where invalid, so equal to no category
    s: Tensor  # (B, K) scores
    m: Tensor  # (B, K) valid

    def pick(self, envs: Tensor, num_envs: int) -> _Detections:
        """The detections of the envs ``envs`` (see ``_pick``)."""
        return _Detections(*(_pick(x, envs, num_envs) for x in self))


class GraphBuilder(nn.Module):
    """Builds the topological semantic graph of Algorithm 1 for ``num_envs`` envs at once.

    Encoders are not part of it: ``update`` takes already-encoded features. Cosines are computed
    on L2-normalised features, and features are stored normalised. Everything runs under
    ``torch.no_grad`` (the memory is built from frozen pretrained encoders; the step itself in
    ``torch.inference_mode``).

    One step, per env (``t`` = ``state.step``, ``l`` = ``state.current_node`` before the step):

    1. **Localise.** Among the ``num_candidates`` image nodes most similar to the current image
       feature, take the most similar one with cosine >= ``image_threshold`` *and*
       ``CO(x_m, x_t) > co_threshold``. Its feature is replaced by the current feature
       (``relocalize_feature_update``, below), it is connected to ``l`` (no self loop when it
       *is* ``l``) and -- with
       ``relocalize_updates_current`` (default) -- it becomes the current node. Algorithm 1 does
       not reassign ``I_l`` in this branch; ``relocalize_updates_current=False`` is that literal
       reading. Objects are not touched (Algorithm 1 processes detections only for new nodes).
    2. **New node.** Otherwise, if the graph is empty or cos(F_l, F_t) <= ``image_threshold``:
       add an image node connected to ``l``, make it current, and process the detections (sorted
       by score, highest first, at most ``max_objects_per_node``):

       * a detection *matches* the object node of ``O_l`` with the highest cosine among those
         with cosine >= ``object_threshold`` and the same category. ``O_l`` ("neighbouring
         objects") = objects connected to ``l`` and, with ``neighbor_hops=1`` (default), to
         ``l``'s image neighbours (at most ``max_neighbor_nodes``, most recently visited first).
         Objects elsewhere in the graph are never matched.
       * a matched object's feature and score are replaced only when the detection's score is
         strictly higher; with ``connect_matched_objects`` (default) it is connected to the new
         node either way (the object is seen from here). ``connect_matched_objects=False`` is the
         literal Algorithm 1: only newly added objects get an edge.
       * an unmatched detection becomes a new object node connected to the new image node.
       * Matching is against the memory as it was at the start of the step ("snapshot"): when
         several detections match the same object, the highest-scoring one is the only candidate
         for replacement and one edge is made. (Algorithm 1 loops over detections; with sorted
         scores this gives the same graph except when a replacement would change whether a later,
         lower-scoring detection matches -- the snapshot makes the step order-free and batched.)
         ``O_l`` does not include objects added in the same step, as in Algorithm 1.
    3. **Stay.** Otherwise nothing changes except ``image_last_visit`` of ``l``.

    ``CO(x_m, x_t) = |O(x_m) & O(x_t)| / |O(x_m) | O(x_t)|``; ``O(x_m)`` are the objects connected
    to node ``m``. ``O(x_t)`` (the current view is not a node yet) depends on ``co_mode``:

    * ``"detections"`` (default): the current detections, a detection being identified with an
      object of ``m`` it matches (cosine >= ``object_threshold``, same category). Intersection =
      objects of ``m`` matched by at least one detection; union = |O(x_m)| + detections matching
      no object of ``m``. Local to the candidate node, O(candidates) work.
    * ``"memory"``: the memory objects (anywhere in the graph) matched by at least one detection;
      unmatched detections do not count. Costs an O(K * M) similarity per step.

    With nothing on either side (union 0) the gate fails -- "two image nodes represent different
    locations when there are no similar items between them" -- unless ``empty_co_passes``.

    **Capacity.** ``capacity_policy="drop"`` (default): when N is full a new node is not added
    (event ``DROPPED``, the agent stays localised at ``l``, detections are ignored); when M is
    full new objects are not added (not connected either). Both are counted in ``state.stats``.
    ``relocalize_feature_update``: Algorithm 1 replaces the localised node's feature by the
    current one ("always", the literal reading). With panoramic views the same objects stay in
    view across a whole room, so CO stays above 10 % and the agent keeps re-localising to the
    node it is at; replacing that node's feature every step makes it follow the agent, and no
    new node is ever added while the view changes smoothly (measured: one node over a 5 m
    episode). The default "other" replaces the feature only when the agent localises to a node
    other than ``l`` (VGM's behaviour: staying at ``l`` leaves it as it was); "never" keeps
    every node's creation feature.

    ``"replace_lru"``: the image node with the oldest ``image_last_visit`` (never ``l``) is
    replaced -- its edges are removed; its objects stay in memory -- and new objects replace the
    object nodes seen longest ago (never one matched this step), removing them from every node's
    list. Lowest-scoring detections lose first in both policies.

    ``num_candidates`` bounds the CO test to the most similar nodes: exact unless more than that
    many nodes pass the similarity threshold and none of them passes CO (counted in
    ``Stat.TRUNCATED_CANDIDATES``). ``max_neighbor_nodes`` bounds ``O_l`` likewise
    (``Stat.TRUNCATED_NEIGHBORS``). Detections beyond ``max_objects_per_node`` (lowest scores)
    are ignored (``Stat.DROPPED_DETECTIONS``).

    Devices: the state lives on ``device`` (or, when the dims are inferred, on the device of the
    first inputs); ``.to(device)`` moves it; inputs are moved to it. ``update`` reads back a few
    scalars (sizes of this step's candidate, neighbour and detection sets) to trim its work to
    what the batch needs -- a handful of host syncs per step on a GPU.

    **Backends.** ``backend="torch"`` runs the step as batched torch ops (any device and dtype).
    ``"native"`` runs it as one C call (``tsgm/memory/native``: compiled on first use with the
    system C compiler; CPU, float32, contiguous state tensors): the same rules, tested to give
    the same graphs, without the fixed cost of ~250 small torch ops per step. The image
    similarities are the torch path's own ``bmm`` in both; the object cosines are summed in
    another order, so a cosine within float rounding of ``object_threshold`` may decide
    differently. ``"auto"`` (default) uses the native step where it applies and the torch path
    elsewhere (a GPU state, float64, no C compiler -- the last with one warning).
    """

    def __init__(
        self,
        num_envs: int,
        config: GraphConfig | None = None,
        *,
        image_dim: int | None = None,
        object_dim: int | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        backend: Backend | GraphBackend = "auto",
        **rules: Any,
    ) -> None:
        """``config``: the rules (GraphConfig's defaults when None); ``rules``: GraphConfig
        fields on top of it (``GraphBuilder(2, max_image_nodes=10, image_threshold=0.6)``)."""
        super().__init__()
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if config is not None and not isinstance(config, GraphConfig):
            raise TypeError(f"GraphBuilder(num_envs, config): config must be a GraphConfig (or "
                            f"None), got {config!r}; give single rules by name, e.g. "
                            "max_image_nodes=100")
        unknown = GraphConfig.unknown_rules(rules)
        if unknown:
            raise TypeError(f"GraphBuilder: unknown graph rule(s) {unknown}; the rules are "
                            f"GraphConfig's fields: {[f.name for f in fields(GraphConfig)]}")
        backend = getattr(backend, "value", backend)  # a schema's Enum member
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.num_envs = num_envs
        self.backend = backend
        self.config = dataclasses.replace(config or GraphConfig(), **rules)
        self.image_dim = image_dim
        self.object_dim = object_dim
        self.dtype = dtype
        self._device = torch.device(device) if device is not None else None
        self._state: GraphState | None = None
        self._consts: dict[str, Tensor] = {}
        if image_dim is not None and object_dim is not None:
            self._allocate(self._device or torch.device("cpu"))

    # -- state handling ------------------------------------------------------------------------

    def _allocate(self, device: torch.device) -> None:
        assert self.image_dim is not None and self.object_dim is not None
        c = self.config
        self._state = GraphState.empty(
            self.num_envs,
            c.max_image_nodes,
            c.max_object_nodes,
            c.max_objects_per_node,
            self.image_dim,
            self.object_dim,
            device=device,
            dtype=self.dtype,
        )
        self._make_consts(device)

    def _make_consts(self, device: torch.device) -> None:
        c = self.config
        B, N, K = self.num_envs, c.max_image_nodes, c.max_objects_per_node
        bix = torch.arange(B, device=device)

        def scalar(value: float, dtype: torch.dtype) -> Tensor:
            return torch.tensor(value, dtype=dtype, device=device)

        self._consts = {
            "bix": bix,
            "img_off": bix * N,  # env b's first row in a (B * N, ...) view (see _rows)
            "obj_off": bix * c.max_object_nodes,
            "false": torch.zeros(B, dtype=torch.bool, device=device),
            "zero": torch.zeros(B, dtype=torch.long, device=device),
            "codes": torch.tensor([int(e) for e in _EVENT_ORDER], device=device),
            "slots": torch.arange(c.max_object_nodes, device=device),
            # [k, k'] is True when k' < k: "an earlier (higher-scoring) detection"
            "earlier": torch.ones(K, K, dtype=torch.bool, device=device).tril(-1),
            # 0-dim operands instead of Python scalars, which cost a conversion in every eager
            # op; in the dtype of the tensors they meet (the value a Python scalar casts to)
            "tau_i": scalar(c.image_threshold, self.dtype),
            # every cosine is > -2: the same test, and the -inf of "no object" never passes it
            "tau_o": scalar(max(c.object_threshold, -2.0), self.dtype),
            "tau_co": scalar(c.co_threshold, torch.get_default_dtype()),  # CO: long / long
            "-inf": scalar(float("-inf"), self.dtype),
            "-1": scalar(-1, torch.long),
            "0": scalar(0, torch.long),
            "True": scalar(True, torch.bool),
            "no_detection": scalar(_NO_DETECTION, torch.long),
            "no_object": scalar(_NO_OBJECT, torch.long),
        }
        # built on the first native step (it needs the dims)
        self._native_config: native.Config | None = None

    def _env_offsets(self, envs: Tensor, table: str) -> Tensor:
        """``_rows`` offsets of the envs ``envs`` (all of them: the precomputed ones) in the
        image (``table="img"``) or object (``"obj"``) tables."""
        off = self._consts[f"{table}_off"]
        return off if envs.shape[0] == self.num_envs else off.index_select(0, envs)

    @property
    def state(self) -> GraphState:
        """The live state, updated in place by ``update`` (``clone()`` it for a snapshot).

        Assigning a state (same B, N, M, Kn) makes the builder continue from it; its tensors are
        then updated in place."""
        if self._state is None:
            raise RuntimeError(
                "graph not allocated yet: pass image_dim and object_dim or call update() first"
            )
        return self._state

    @state.setter
    def state(self, value: GraphState) -> None:
        c = self.config
        B, N, M, Kn = self.num_envs, c.max_image_nodes, c.max_object_nodes, c.max_objects_per_node
        expected = {
            "image_mask": (B, N),
            "A_im": (B, N, N),
            "node_objects": (B, N, Kn),
            "object_mask": (B, M),
            "current_node": (B,),
        }
        for name, shape in expected.items():
            if tuple(getattr(value, name).shape) != shape:
                raise ValueError(f"state.{name} has shape {tuple(getattr(value, name).shape)}, "
                                 f"this builder needs {shape}")
        # the ids the step indexes with (the C step trusts them: check once, here)
        for name, bound in (("node_objects", M), ("current_node", N)):
            ids = getattr(value, name)
            lo, hi = int(ids.min()), int(ids.max())
            if lo < -1 or hi >= bound:
                raise ValueError(f"state.{name} holds ids in [{lo}, {hi}], outside [-1, {bound})")
        self.image_dim = value.image_features.shape[-1]
        self.object_dim = value.object_features.shape[-1]
        self.dtype = value.image_features.dtype
        self._state = value
        self._make_consts(value.device)

    @property
    def device(self) -> torch.device:
        if self._state is not None:
            return self._state.device
        return self._device or torch.device("cpu")

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True) -> GraphBuilder:
        # Makes .to(device) / .cuda() / .cpu() move the graph like module buffers.
        super()._apply(fn, recurse)
        if self._state is not None:
            self._state = self._state.apply(fn)
            self._device = self._state.device
            self.dtype = self._state.image_features.dtype
            self._make_consts(self._state.device)
        return self

    @torch.no_grad()
    def reset(self, env_mask: Tensor | None = None) -> None:
        """Clear the graphs of the envs where ``env_mask`` (bool (B,)) is True; all if None."""
        if self._state is None:
            return
        s = self._state
        if env_mask is None:
            idx: Tensor | slice = slice(None)
        else:
            env_mask = torch.as_tensor(env_mask, device=s.device, dtype=torch.bool)
            if env_mask.shape != (self.num_envs,):
                raise ValueError(f"env_mask must have shape ({self.num_envs},)")
            idx = env_mask.nonzero().squeeze(1)
        for f in fields(s):
            getattr(s, f.name)[idx] = _EMPTY[f.name]

    # -- the update ----------------------------------------------------------------------------

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        return self.update(*args, **kwargs)

    @torch.no_grad()
    def update(
        self,
        image_features: Tensor,
        object_features: Tensor,
        object_categories: Tensor,
        object_scores: Tensor,
        object_mask: Tensor,
        active: Tensor | None = None,
        positions: Tensor | None = None,
    ) -> Tensor:
        """Apply one step of Algorithm 1 to every env.

        Args:
            image_features: (B, Di) current image embeddings (any scale; normalised here).
            object_features: (B, K, Do) detection embeddings (K may be 0).
            object_categories: (B, K) long detector categories (compared for equality only).
            object_scores: (B, K) detection scores.
            object_mask: (B, K) bool, valid detections.
            active: optional (B,) bool; envs where it is False are left untouched.
            positions: optional (B, 2) agent positions, stored as ``image_position`` of the
                nodes this step creates (a label: nothing in the update reads it).

        Returns:
            (B,) long ``GraphEvent`` codes.
        """
        B = self.num_envs
        if image_features.ndim != 2 or image_features.shape[0] != B:
            raise ValueError(f"image_features must be (B={B}, Di), got "
                             f"{tuple(image_features.shape)}")
        if object_features.ndim != 3 or object_features.shape[0] != B:
            raise ValueError(f"object_features must be (B={B}, K, Do), got "
                             f"{tuple(object_features.shape)}")
        K = object_features.shape[1]
        for name, x in (("object_categories", object_categories), ("object_scores", object_scores),
                        ("object_mask", object_mask)):
            if tuple(x.shape) != (B, K):
                raise ValueError(f"{name} must be (B={B}, K={K}), got {tuple(x.shape)}")
        if positions is not None and tuple(positions.shape) != (B, 2):
            raise ValueError(f"positions must be (B={B}, 2), got {tuple(positions.shape)}")
        if self._state is None:
            self.image_dim = self.image_dim or image_features.shape[1]
            self.object_dim = self.object_dim or object_features.shape[2]
            self._allocate(self._device or image_features.device)
        s = self.state
        if image_features.shape[1] != s.image_features.shape[-1]:
            raise ValueError(f"image_features dim {image_features.shape[1]} != {self.image_dim}")
        if object_features.shape[2] != s.object_features.shape[-1]:
            raise ValueError(f"object_features dim {object_features.shape[2]} != {self.object_dim}")
        # Inference mode skips the autograd bookkeeping of every op (~10 % of the step). The
        # state's tensors stay normal tensors (updated in place); the returned codes are cloned
        # out of inference mode so that callers may use them in any way.
        # Autocast off: under a bf16 autocast (Lightning's bf16-mixed, where BC builds its
        # graphs) the similarity bmm would give bf16 cosines (~0.004 apart near 0.75) compared
        # with tau_i / tau_o, so BC would train on other graphs than PPO and evaluation build,
        # and the C step would read bf16 similarities as float32.
        step = self._native_step if self.uses_native() else self._step
        with torch.inference_mode(), torch.autocast(s.device.type, enabled=False):
            events = step(s, image_features, object_features, object_categories, object_scores,
                          object_mask, active)
            if positions is not None:
                store_created_positions(s.image_position, events, s.current_node, positions)
        return events.clone()

    def uses_native(self) -> bool:
        """Whether ``update`` runs the native (C) step for the current state (see Backends)."""
        if self.backend == "torch" or self._state is None:
            return False
        s = self._state
        why = None
        if s.device.type != "cpu":
            why = f"the graph is on {s.device}"
        else:
            for name, dtype in native.STATE_FIELDS:
                x = getattr(s, name)
                if x.dtype != dtype or not x.is_contiguous():
                    what = x.dtype if x.dtype != dtype else "not contiguous"
                    why = f"state.{name} is {what} (the C step needs contiguous {dtype})"
                    break
        if why is None:
            ok, reason = native.available()
            if not ok:
                if self.backend == "auto":
                    _warn_native_unavailable(reason)
                    return False
                why = reason
        if why is not None and self.backend == "native":
            raise RuntimeError(f"GraphBuilder(backend='native'): {why}")
        return why is None

    def _image_similarities(self, s: GraphState, image_features: Tensor) -> tuple[Tensor, Tensor]:
        """The current image features L2-normalised (B, Di) and their cosines to every image
        slot (B, N). Both backends take them from here: their image decisions are identical."""
        f = F.normalize(image_features.to(s.device, self.dtype), dim=-1)
        return f, torch.bmm(f[:, None, :], s.image_features.transpose(1, 2)).squeeze(1)

    def _native_step(
        self,
        s: GraphState,
        image_features: Tensor,
        object_features: Tensor,
        object_categories: Tensor,
        object_scores: Tensor,
        object_mask: Tensor,
        active: Tensor | None,
    ) -> Tensor:
        """``_step`` as one C call on the CPU state (``tsgm.memory.native``)."""
        if self._native_config is None:
            self._native_config = native.make_config(
                self.config, self.num_envs, s.image_features.shape[-1],
                s.object_features.shape[-1], float(self._consts["tau_o"]))
        cpu = torch.device("cpu")
        f, sims = self._image_similarities(s, image_features)
        return native.step(
            self._native_config, s, f.contiguous(), sims.contiguous(),
            object_features.to(cpu, torch.float32).contiguous(),
            object_categories.to(cpu, torch.long).contiguous(),
            object_scores.to(cpu, torch.float32).contiguous(),
            object_mask.to(cpu, torch.bool).contiguous(),
            None if active is None else active.to(cpu, torch.bool).contiguous(),
        )

    def _step(
        self,
        s: GraphState,
        image_features: Tensor,
        object_features: Tensor,
        object_categories: Tensor,
        object_scores: Tensor,
        object_mask: Tensor,
        active: Tensor | None,
    ) -> Tensor:
        """The body of ``update`` (inputs checked, state allocated)."""
        _check_finite(image_features, object_features, object_scores, object_mask, active)
        c = self.config
        k = self._consts
        B = self.num_envs
        dev = s.device
        N = c.max_image_nodes
        bix = k["bix"]
        t, last = s.step, s.current_node  # last = l, the last localised node before this step
        last0 = last.clamp(min=0)
        # the usual call has every env active: then no `act &` masks are computed at all
        act = None if active is None else active.to(dev, torch.bool)
        f, sims = self._image_similarities(s, image_features)
        det, n_dropped_det = self._prepare_detections(object_features, object_categories,
                                                      object_scores, object_mask)

        # ---- 1. localisation: sim >= tau_i and CO > co_threshold, the most similar such node
        n_img = s.image_mask.sum(1)
        empty = n_img == 0
        if c.image_threshold <= 0:  # else the zero features of empty slots never pass anyway
            sims = sims.masked_fill(~s.image_mask, float("-inf"))
        # Only nodes at sim >= tau_i can pass: CO is tested on the top num_candidates of them
        # (one more is looked at to detect truncation), trimmed to what this batch needs (exact;
        # usually 0 or 1 node, and 0 skips the CO work).
        top_sim, top = sims.topk(min(c.num_candidates + 1, N), dim=1)  # most similar first
        similar = top_sim[:, : c.num_candidates] >= k["tau_i"]
        C = int(similar.sum(1).max())
        has_loc, loc_node = k["false"], last0
        if C > 0:
            cand = top[:, :C]
            loc_ok = similar[:, :C] & self._passes_co(self._common_objects(s, cand, det))
            has_loc = loc_ok.any(1) if act is None else act & loc_ok.any(1)
            first = loc_ok.view(torch.uint8).argmax(1, keepdim=True)  # first True: most similar
            loc_node = torch.where(has_loc, cand.gather(1, first).squeeze(1), last0)
        rest = ~has_loc if act is None else act & ~has_loc
        if c.num_candidates >= N:
            truncated_cand = k["false"]
        else:
            truncated_cand = rest & (top_sim[:, -1] >= k["tau_i"])

        # ---- 2. a new node when the view is not similar to l (or the graph is empty)
        new_place = empty | (sims.gather(1, last0[:, None]).squeeze(1) <= k["tau_i"])
        is_new = rest & new_place
        stay = rest & ~new_place
        full = n_img >= N
        slot = n_img.clamp(max=N - 1)
        dropped = is_new & full
        evicted = k["false"]
        if c.capacity_policy == "replace_lru" and bool(dropped.any()):
            big = torch.iinfo(torch.long).max
            key = s.image_last_visit.masked_fill(~s.image_mask, big)
            key[bix, last0] = big  # never evict the node the agent is at
            vkey, victim = key.min(1)
            evicted = dropped & (vkey < big)
            slot = torch.where(full, victim, slot)
            vb = evicted.nonzero().squeeze(1)
            s.A_im[vb, slot[vb], :] = False  # the evicted node's edges go with it
            s.A_im[vb, :, slot[vb]] = False
            dropped = dropped & ~evicted
        added = is_new ^ dropped  # (dropped is a subset of is_new)

        ab = added.nonzero().squeeze(1)  # envs that add a node: the object work is theirs only
        E = ab.shape[0]
        n_dropped_obj = n_evicted_obj = k["zero"]
        truncated_nb = k["false"]
        if E:
            a_slot, a_t = _pick(slot, ab, B), _pick(t, ab, B)
            row, dropped_ab, evicted_ab, truncated_ab = self._process_objects(
                s, ab, _pick(last0, ab, B), a_t, det.pick(ab, B)
            )
            n_dropped_obj = k["zero"].index_copy(0, ab, dropped_ab)
            if c.capacity_policy == "replace_lru":
                n_evicted_obj = k["zero"].index_copy(0, ab, evicted_ab)
            if c.neighbor_hops == 1 and c.max_neighbor_nodes > 0:
                truncated_nb = k["false"].index_copy(0, ab, truncated_ab)
            s.image_mask.index_put_((ab, a_slot), k["True"])
            s.image_created.index_put_((ab, a_slot), a_t)
            s.node_objects.index_put_((ab, a_slot), row)

        # ---- image-node writes
        write = has_loc | added
        target = torch.where(added, slot, loc_node)  # l for STAY / DROPPED / inactive envs
        moved = target != last0  # a node other than l was written (l >= 0 then)
        if c.relocalize_feature_update == "always":
            write_feature = write
        elif c.relocalize_feature_update == "other":
            write_feature = added | (has_loc & moved)
        else:
            write_feature = added
        old = s.image_features[bix, target]
        s.image_features.index_put_((bix, target), torch.where(write_feature[:, None], f, old))
        # the node the agent is at after this step is stamped as visited
        if act is None:
            s.image_last_visit.index_put_((bix, target), t)
        else:
            stamp = torch.where(act, t, s.image_last_visit[bix, target])
            s.image_last_visit.index_put_((bix, target), stamp)
        # The edge l -- target where a node other than l was written. Everywhere else (STAY,
        # DROPPED, inactive, localised at l, empty graph) target == l0: (target, l0) is on the
        # zero diagonal, and writing `moved` (False) keeps it zero, so one unmasked write does.
        s.A_im.index_put_((bix, torch.stack([target, last0]), torch.stack([last0, target])),
                          moved)
        s.current_node.copy_(
            torch.where(write if c.relocalize_updates_current else added, target, last)
        )

        if act is not None:
            n_dropped_det = n_dropped_det * act
        s.stats += torch.stack(  # bool columns are promoted to long
            [dropped, n_dropped_obj, evicted, n_evicted_obj, n_dropped_det, truncated_cand,
             truncated_nb],
            dim=1,
        )
        s.step += 1 if act is None else act
        # the masks are mutually exclusive; INACTIVE (0) where none is set
        masks = torch.stack([stay, has_loc, added, dropped], dim=1)
        return (masks * k["codes"]).sum(1)

    # -- helpers -------------------------------------------------------------------------------

    def _prepare_detections(
        self, feats: Tensor, cats: Tensor, scores: Tensor, mask: Tensor
    ) -> tuple[_Detections, Tensor]:
        """Sort detections by score (highest first) and keep at most max_objects_per_node; and
        the numbers (B,) of valid detections beyond that."""
        k = self._consts
        dev = self.device
        Kn = self.config.max_objects_per_node
        B, K, Do = feats.shape
        if K == 0:  # one always-invalid detection keeps every shape non-empty
            feats = torch.zeros(B, 1, Do)
            cats = torch.zeros(B, 1, dtype=torch.long)
            scores = torch.zeros(B, 1)
            mask = torch.zeros(B, 1, dtype=torch.bool)
            K = 1
        mask = mask.to(dev, torch.bool)
        key = torch.where(mask, scores.to(dev, self.dtype), k["-inf"])
        det_s, order = key.sort(dim=1, descending=True, stable=True)
        n_valid = mask.sum(1)
        width = max(1, min(Kn, int(n_valid.max())))  # valid ones come first: cut the padding
        det_s, order = det_s[:, :width], order[:, :width]
        det_m = mask.gather(1, order)
        det_c = torch.where(det_m, cats.to(dev, torch.long).gather(1, order), k["no_detection"])
        if f"det_off{K}" not in k:  # _rows offsets of a (B, K, Do) input, cached per K
            k[f"det_off{K}"] = k["bix"] * K
        det_f = F.normalize(_rows(feats.to(dev, self.dtype), order, k[f"det_off{K}"]), dim=-1)
        n_dropped = (n_valid - Kn).clamp(min=0) if Kn < K else k["zero"]
        return _Detections(det_f, det_c, det_s, det_m), n_dropped

    def _object_matches(
        self, s: GraphState, off: Tensor, ids: Tensor, det: _Detections
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Cosines (E, K, P) between the detections of E envs (their ``_rows`` offsets ``off``)
        and their objects ``ids`` (E, ...) (-1 = none; P = the size of the trailing dims), and
        whether they have the same category (a valid detection and a valid object, see
        ``_Detections.c``; a match also needs cosine >= object_threshold). Also ``ids``
        clamped to >= 0, flattened to (E, P)."""
        k = self._consts
        E = ids.shape[0]
        ids0 = ids.clamp(min=0).reshape(E, -1)
        flat = (ids0 + off[:, None]).view(-1)
        objs = s.object_features.reshape(-1, s.object_features.shape[-1]).index_select(0, flat)
        cos = torch.bmm(det.f, objs.view(E, ids0.shape[1], -1).transpose(1, 2))
        cats = s.object_categories.reshape(-1).index_select(0, flat).view_as(ids0)
        cats = torch.where((ids >= 0).reshape_as(ids0), cats, k["no_object"])
        return cos, det.c[:, :, None] == cats[:, None, :], ids0

    def _passes_co(self, co: Tensor) -> Tensor:
        tau = self._consts["tau_co"]  # the default dtype may have changed since it was made
        return co > (tau if tau.dtype == co.dtype else self.config.co_threshold)

    def _common_objects(self, s: GraphState, cand: Tensor, det: _Detections) -> Tensor:
        """(B, C) CO(x_m, x_t) for the candidate image nodes ``cand`` (see class docstring)."""
        c = self.config
        k = self._consts
        B, C = cand.shape
        ids, n_m = _trim(_rows(s.node_objects, cand, k["img_off"]))  # (B, C, W), |O(x_m)|
        W = ids.shape[2]
        if c.co_mode == "detections":
            cos, same, _ = self._object_matches(s, k["obj_off"], ids, det)
            match = ((cos >= k["tau_o"]) & same).view(B, -1, C, W)
            inter = match.any(1).sum(2)  # objects of m seen again
            unmatched = (det.m[:, :, None] & ~match.any(3)).sum(1)  # detections new to m
            union = n_m + unmatched
        else:
            cos = torch.bmm(det.f, s.object_features.transpose(1, 2))  # (B, K, M)
            same = det.c[:, :, None] == s.object_categories[:, None, :]
            seen = ((cos >= k["tau_o"]) & same & s.object_mask[:, None, :]).any(1)  # O(x_t)
            inter = (seen.gather(1, ids.reshape(B, -1).clamp(min=0)).view(B, C, W) & (ids >= 0))
            inter = inter.sum(2)
            union = n_m + seen.sum(1, keepdim=True) - inter
        if c.empty_co_passes:
            return torch.where(union > 0, inter / union.clamp(min=1), 1.0)
        return inter / union.clamp(min=1)  # union 0 means inter 0: 0 / 1, failing the gate

    def _neighbouring_objects(
        self, s: GraphState, envs: Tensor, last0: Tensor
    ) -> tuple[Tensor, Tensor]:
        """O_l of the envs ``envs`` (E,) whose last nodes are ``last0`` (E,): object ids
        (E, 1 + H, W) (-1 pad, duplicates possible) connected to ``l`` and, with
        ``neighbor_hops=1``, to up to ``max_neighbor_nodes`` image neighbours of ``l`` (most
        recently visited first); and whether that bound cut some off (E,). An empty graph's node
        0 has no objects."""
        c = self.config
        k = self._consts
        E = envs.shape[0]
        off = self._env_offsets(envs, "img")
        pool_nodes = last0[:, None]
        truncated = k["false"][:E]
        if c.neighbor_hops == 1 and c.max_neighbor_nodes > 0:
            nb = _rows(s.A_im, last0, off)  # (E, N) image neighbours of l
            degree = nb.sum(1)
            truncated = degree > c.max_neighbor_nodes
            H = min(c.max_neighbor_nodes, int(degree.max()))  # trimmed to what the batch needs
            if H > 0:
                visits = s.image_last_visit
                visits = visits if self.num_envs == E else visits.index_select(0, envs)
                nb_visit, nb_idx = torch.where(nb, visits, k["-1"]).topk(H, dim=1)
                # topk fills up with non-neighbours: those repeat l (duplicates are harmless)
                nb_idx = torch.where(nb_visit >= k["0"], nb_idx, pool_nodes)
                pool_nodes = torch.cat([pool_nodes, nb_idx], 1)
        return _trim(_rows(s.node_objects, pool_nodes, off))[0], truncated

    @torch.no_grad()
    def neighbouring_objects(self) -> list[list[int]]:
        """O_l of every env: the sorted ids of the objects a new node made now would be
        matched against (empty for an empty graph). For inspection and visualisation."""
        s = self.state
        pool, _ = self._neighbouring_objects(s, self._consts["bix"], s.current_node.clamp(min=0))
        return [sorted({i for i in ids if i >= 0}) for ids in pool.flatten(1).tolist()]

    def _process_objects(
        self, s: GraphState, envs: Tensor, last0: Tensor, t: Tensor, det: _Detections
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Match / add the detections of the envs ``envs`` (E,) that add a node (their last
        nodes ``last0``, steps ``t``, detections ``det``: all (E, ...)); write the object tensors.

        Only those envs are computed on. Returns their new nodes' ``node_objects`` rows (E, Kn),
        the numbers of dropped and evicted object nodes (E,) and whether ``O_l`` was truncated.
        """
        c = self.config
        k = self._consts
        E, K = det.m.shape
        M = c.max_object_nodes
        all_envs = self.num_envs == E  # then envs is 0..B-1: index with it or not, the same
        off = self._env_offsets(envs, "obj")
        pool, truncated_nb = self._neighbouring_objects(s, envs, last0)

        # each detection's most similar matching object of O_l: the most similar one of its
        # category, if that one is similar enough
        cos, same, pool0 = self._object_matches(s, off, pool, det)  # (E, K, P)
        best_cos, best = torch.where(same, cos, k["-inf"]).max(2)
        matched = best_cos >= k["tau_o"]
        obj0 = pool0.gather(1, best)
        obj_id = torch.where(matched, obj0, k["-1"])
        # several detections on one object: the first (highest score) is its only candidate
        dup = ((obj_id[:, :, None] == obj_id[:, None, :]) & k["earlier"][:K, :K]).any(2)
        winner = matched & ~dup
        replace = winner & (det.s > _rows(s.object_scores, obj0, off))

        # new objects take the next free slots, highest score first
        new = det.m & ~matched
        n_obj = s.object_mask.sum(1, keepdim=True)
        oslot = (n_obj if all_envs else n_obj.index_select(0, envs)) + new.cumsum(1) - 1
        fits = oslot < M
        n_evicted = k["zero"][:E]
        if c.capacity_policy == "replace_lru" and bool((new & ~fits).any()):
            oslot, fits, n_evicted = self._evict_objects(s, envs, new & ~fits, oslot, fits,
                                                         matched, obj_id)
        new_ok = new & fits
        target = torch.where(matched, obj_id, oslot)

        wb, wk = (replace | new_ok).nonzero(as_tuple=True)
        we, wt = (wb if all_envs else envs[wb]), target[wb, wk]
        s.object_features.index_put_((we, wt), det.f[wb, wk])
        s.object_scores.index_put_((we, wt), det.s[wb, wk])
        s.object_categories.index_put_((we, wt), det.c[wb, wk])
        s.object_mask.index_put_((we, wt), k["True"])
        vb, vk = (matched | new_ok).nonzero(as_tuple=True)  # duplicates write the same step
        s.object_last_seen.index_put_(((vb if all_envs else envs[vb]), target[vb, vk]), t[vb])

        connect = (winner | new_ok) if c.connect_matched_objects else new_ok
        # the new node's list: the connected targets left-packed in score order (column j + 1
        # of `row` gets the j-th; column 0 takes the scattered rest)
        row = torch.full((E, c.max_objects_per_node + 1), -1, dtype=torch.long, device=s.device)
        row.scatter_(1, torch.where(connect, connect.cumsum(1), k["0"]), target)
        return row[:, 1:], (new & ~fits).sum(1), n_evicted, truncated_nb

    def _evict_objects(
        self, s: GraphState, envs: Tensor, overflow: Tensor, oslot: Tensor, fits: Tensor,
        matched: Tensor, obj_id: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """replace_lru: give overflowing new objects the slots of the objects seen longest ago
        (never one matched this step) and remove those from every image node's list."""
        E, K = overflow.shape
        M = self.config.max_object_nodes
        big = torch.iinfo(torch.long).max
        # unique keys (last seen, then slot) so that ties break the same way in any batch
        key = s.object_last_seen.index_select(0, envs) * M + self._consts["slots"]
        key.masked_fill_(~s.object_mask.index_select(0, envs), big)
        mb, mk = matched.nonzero(as_tuple=True)
        key[mb, obj_id[mb, mk]] = big
        kk = min(K, M)
        vkey, victims = key.topk(kk, dim=1, largest=False)
        r = (oslot - M).clamp(0, kk - 1)  # rank among this step's overflowing objects
        evict = overflow & (vkey.gather(1, r) < big)
        oslot = torch.where(evict, victims.gather(1, r), oslot)
        B = self.num_envs
        gone = torch.zeros(B, M + 1, dtype=torch.bool, device=oslot.device)
        eb, ek = evict.nonzero(as_tuple=True)
        gone[envs[eb], oslot[eb, ek]] = True
        no = s.node_objects
        hit = gone.gather(1, torch.where(no >= 0, no, M).view(B, -1)).view_as(no)
        no.copy_(_pack(no.masked_fill(hit, -1)))
        return oslot, fits | evict, evict.sum(1)
