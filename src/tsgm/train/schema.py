"""Typed schema of ``conf/train.yaml`` (``tsgm-train``), stored in Hydra's ConfigStore as
``train_schema``: a misspelt key, a wrong type or an unknown choice (``model.mixer.update=crosss``)
fails at composition, before anything runs, naming the key.

Choices are ``str`` enums, so they compare equal to their names (``Update.cross == "cross"``) and
the model code takes plain strings; :func:`tsgm.models.checkpoint.model_kwargs` turns the
``model`` node into plain constructor arguments for :class:`tsgm.models.agent.TSGMAgent`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from hydra.core.config_store import ConfigStore

from tsgm.memory.graph import GraphBackend, GraphConfig
from tsgm.train.common import OptimConfig

__all__ = [
    "AttentionConfig",
    "CheckpointConfig",
    "DataConfig",
    "EncoderConfig",
    "LossConfig",
    "MemoryConfig",
    "MixerConfig",
    "ModelConfig",
    "OptimConfig",
    "PolicyConfig",
    "TrainConfig",
]


class Arch(str, Enum):
    small = "small"
    resnet18 = "resnet18"


class Norm(str, Enum):
    group = "group"
    batch = "batch"


class MemoryType(str, Enum):
    graph = "graph"
    none = "none"


class Update(str, Enum):
    none = "none"
    visual = "visual"
    object = "object"
    cross = "cross"


class Rnn(str, Enum):
    gru = "gru"
    lstm = "lstm"


class Fusion(str, Enum):
    late = "late"
    early = "early"


class AuxFrom(str, Enum):
    observation = "observation"
    context = "context"
    recurrent = "recurrent"


@dataclass
class EncoderConfig:
    """The learned panorama encoder (``tsgm.models.panorama.PanoramaEncoder``)."""

    arch: Arch = Arch.small
    out_dim: int = 128
    width: int = 16
    norm: Norm = Norm.group
    use_depth: bool = True
    max_depth: float = 10.0
    spatial_channels: int = 16
    image_height: int = 64
    image_width: int = 252


@dataclass
class MemoryConfig(GraphConfig):
    """Graph memory: variant, frozen encoders, and the GraphBuilder rules (its fields, with
    their defaults, come from :class:`tsgm.memory.graph.GraphConfig`; docs/memory.md)."""

    type: MemoryType = MemoryType.graph
    objects: bool = True
    image_checkpoint: str | None = None  # tsgm-pretrain-image output; null: PanoramaDescriptor
    object_checkpoint: str | None = None  # tsgm-pretrain-object output; null: box statistics
    fit_frames: int = 256  # panoramas of the training shards the descriptor is fitted on
    # how the step runs, not a rule: the C step on CPU where it applies (GraphBuilder Backends)
    backend: GraphBackend = GraphBackend.auto


@dataclass
class MixerConfig:
    """Cross graph mixer: update type (Table 3), depth L (2 in the paper), edge-network rank."""

    update_type: Update = Update.cross
    L: int = 2
    rank: int = 4
    hidden_dim: int | None = None


@dataclass
class AttentionConfig:
    heads: int = 4
    ff_mult: int = 2
    dropout: float = 0.0


@dataclass
class PolicyConfig:
    """The recurrent policy and its auxiliary heads (tsgm.models.policy)."""

    rnn: Rnn = Rnn.gru
    hidden_dim: int = 256
    num_layers: int = 1
    action_embed_dim: int = 32
    #: what the aux heads read: observation ([x_t, x_g], the paper), context (every memory
    #: context too, the reference implementation), recurrent (the RNN's output)
    aux_from: AuxFrom = AuxFrom.observation
    direction_bins: int = 0  # goal-relative heads (goal / path direction, distance); 0 = off
    feed_aux: bool = False  # the heads' estimates are an input of the policy


@dataclass
class ModelConfig:
    _target_: str = "tsgm.models.agent.TSGMAgent"
    dim: int = 128
    category_dim: int = 32
    node_age: bool = False  # an embedding of each image node's age (current node: its own)
    goal_objects: bool = False  # the goal image's objects query the object memory (TSGM only)
    goal_similarity: bool = False  # cos(frozen obs, frozen goal) into the policy (graph only)
    fusion: Fusion = Fusion.late  # late (the paper) | early (goal channels stacked, FGPrompt)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    mixer: MixerConfig = field(default_factory=MixerConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)


@dataclass
class AugmentConfig:
    """Training-time augmentation (tsgm.data.dataset.Augment); needs live frozen features."""

    mirror: float = 0.0  # probability an episode is mirrored left-right in an epoch
    goal_roll: bool = False  # a random horizontal roll of the goal panorama


@dataclass
class DataConfig:
    """BC windows (tsgm.data.dataset): T = ``seq_len``, B = ``batch_size`` lanes."""

    seq_len: int = 32
    batch_size: int = 8
    num_workers: int = 0
    encode_in_workers: bool = False  # frozen graph encoders in the loader's collate (workers)
    cache_features: bool = False  # frozen features cached beside the shards (features/<hash>/)
    cache_threads: int | None = None  # torch threads of the one-off caching (None: every core)
    val_fraction: float = 0.05  # of the houses, held out whole
    train_fraction: float = 1.0  # of the other houses, trained on (nested sets: a data-size curve)
    verify: str = "size"  # none | size | sha256 (the shards' check when opening)
    successful_only: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class LossConfig:
    """``L_bc = L_act + aux_weight * (L_progress + L_goal_sensor)`` (Section 3.6); ``L_act``
    the weighted mean NLL: ``inflection_weight`` at steps where the label changes (Wijmans et
    al. 2019: ~1 / p(inflection); 1 = off), ``stop_weight`` on STOP labels (1 = off);
    ``prev_action_dropout``: the probability a training step's previous-action input is
    hidden (0 = off); ``direction_weight``: the goal-relative heads' loss (cross-entropy of the
    goal and path directions, smooth L1 of log(1 + distance)), needed exactly when
    ``model.policy.direction_bins > 0``; ``attention_weight`` / ``goal_attention_weight``: the
    memory attention supervised by the stored poses (a graph agent only; 0 = off): the current
    observation's query onto the image node created closest to the agent, the goal's onto the
    node closest to the goal within ``goal_attention_radius`` metres, else its null slot."""

    aux_weight: float = 1.0
    inflection_weight: float = 1.0
    stop_weight: float = 1.0
    prev_action_dropout: float = 0.0
    direction_weight: float = 0.0
    attention_weight: float = 0.0
    goal_attention_weight: float = 0.0
    goal_attention_radius: float = 2.0


@dataclass
class SelectionConfig:
    """best.ckpt by navigation (tsgm.train.selection): ``episodes`` null = off (val loss)."""

    episodes: str | None = None
    every_n_steps: int = 500
    max_episodes: int | None = None
    num_envs: int = 2
    vector: str = "sync"
    seed: int = 0
    deterministic: bool = False
    stop_threshold: float | None = None
    max_steps: int = 200
    #: stop rules the best agent is played with after training (null: sampled STOP); the
    #: best is stored in best.ckpt for tsgm-evaluate
    stop_thresholds: list[Any] = field(default_factory=list)


@dataclass
class CheckpointConfig:
    every_n_steps: int = 500  # a periodic checkpoint (the resume point after a kill)
    save_top_k: int = 1  # periodic ones kept: 1 the newest, -1 all
    dirname: str = "checkpoints"  # inside the run directory; the final one is last.ckpt


@dataclass
class TrainConfig:
    """Typed schema of conf/train.yaml."""

    seed: int = 0
    num_threads: int | None = None  # torch intra-op threads; null = torch's default
    data_dir: str | None = "data/trajectories/paper"  # a tsgm-collect output; null: tiny data
    #: more tsgm-collect outputs trained on together with data_dir (the aggregate of DART data
    #: and DAgger rounds); they must share the env version and options
    extra_data_dirs: list[str] = field(default_factory=list)
    ckpt_path: str | None = None  # resume: a .ckpt file, or a directory (its newest .ckpt)
    debug_nan_at_step: int | None = None  # test hook: the loss at this global step is NaN
    final_fraction: float = 0.1  # metrics.json's train figures: over the last 10 % of steps
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    trainer: Any = None
    logger: Any = None


ConfigStore.instance().store(name="train_schema", node=TrainConfig)
