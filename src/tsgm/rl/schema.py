"""Typed schema of ``conf/finetune.yaml`` (``tsgm-finetune``), stored in Hydra's ConfigStore as
``finetune_schema``: a misspelt key or a wrong type fails at composition, naming the key.

PPO defaults are habitat-baselines' PPO settings (the setup VGM and TSGM build on; the paper
gives no PPO hyper-parameters beyond the 10M frames): 128-step rollouts, 4 epochs, 2
minibatches, clip 0.2, value coefficient 0.5, entropy 0.01, Adam 2.5e-4 (eps 1e-5) with linear
decay, gradient norm 0.5, gamma 0.99, GAE lambda 0.95.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore

from tsgm.train.schema import ModelConfig

__all__ = ["FinetuneConfig", "FinetuneEnvConfig", "PPOConfig"]


@dataclass
class FinetuneEnvConfig:
    """The training envs: ``tsgm/ImageGoalNav-v0`` over houses of ``split``, episodes sampled
    at every reset (``docs/rl.md``)."""

    split: str = "train"  # the houses (tsgm.sim.splits); ignored when house_seeds is set
    #: a fixed episode set instead (a committed set's name or an episode file, played in
    #: order by every env), optionally restricted to ``episode_indices``
    episodes: str | None = None
    episode_indices: list[int] | None = None
    house_seeds: list[int] | None = None  # explicit houses (e.g. one tiny house for tests)
    difficulty: list[str] = field(default_factory=lambda: ["easy", "medium", "hard"])
    episodes_per_house: int = 10  # resets before an env draws another house
    max_steps: int = 500
    success_distance: float = 1.0
    success_reward: float = 10.0  # the paper's +10
    slack_reward: float = -0.001  # per step (the reference's)
    #: progress: d_{t-1} - d_t + slack + success_reward; paper: the authors' 0.2 max(progress,
    #: 0) + slack + success_reward * SPL (with slack_reward -0.001 as theirs)
    reward: str = "paper"
    #: added on every blocked move (slides included); 0: the paper's reward, negative: a penalty
    collision_reward: float = 0.0
    detector: str = "gt"  # gt | noisy
    sliding: bool = True  # blocked forward steps slide along the obstacle (habitat-sim)
    max_stuck_steps: int | None = None  # truncate after this many blocked steps in a row
    vector: str = "async"  # async: one spawned process per env; sync: all in this process


@dataclass
class PPOConfig:
    num_envs: int = 4
    #: env groups stepped in turn: while one group's envs step (async processes), the learner
    #: acts for the others, so the agent's step overlaps the envs'; divides num_envs
    env_groups: int = 1
    num_steps: int = 128  # rollout length per env (T)
    total_frames: int = 10_000_000  # the paper's 10M
    lr: float = 2.5e-4  # from scratch
    #: from a bc_checkpoint: the paper's fine-tuning rate (the reference's 3e-6; a BC policy
    #: unlearns its imitation at from-scratch rates); null: lr
    lr_from_bc: float | None = 3.0e-6
    #: the critic's own rate (a fresh linear head: at the actor's 3e-6 from a BC start it
    #: learns next to nothing in a CPU run's few hundred updates); null: lr
    critic_lr: float | None = None
    #: the value head: 0, linear on the recurrent output (habitat-baselines'); N, one tanh
    #: hidden layer of N units (CleanRL's). A resumed run must keep its checkpoint's
    critic_hidden_dim: int = 0
    #: PIRLNav's (Ramrakhya et al. 2023) BC -> RL schedule: the first N updates train the critic
    #: alone (the actor's gradients are dropped), so the advantages mean something before the
    #: policy moves; then the actor's rate ramps linearly from 0 over actor_lr_warmup_updates
    critic_warmup_updates: int = 0
    actor_lr_warmup_updates: int = 0
    anneal_lr: bool = True  # linear decay to 0 over total_frames (both rates)
    adam_eps: float = 1.0e-5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    num_minibatches: int = 2  # split by env, so sequences stay whole; divides num_envs
    update_epochs: int = 4
    norm_adv: bool = True
    clip_coef: float = 0.2
    clip_vloss: bool = True
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    aux_coef: float = 1.0  # lambda of L_rl = L_ppo + lambda L_aux
    max_grad_norm: float = 0.5
    target_kl: float | None = None  # stop an update's epochs early above this KL
    #: from scratch only: the STOP logit's initial bias. 0 leaves STOP at 1/4 per step, so
    #: random episodes end after ~4 steps, almost never near the goal, and PPO's first lesson
    #: is to stop at once; -3 (STOP ~1.6 %) lets random episodes wander and find the goal
    stop_logit_bias: float = 0.0
    #: DD-PPO (torchrun): once this fraction of the workers finished their rollout, the others
    #: stop theirs early (stragglers preempted; 1.0: never). num_envs is per worker
    preempt_fraction: float = 0.6
    #: ... but only after this fraction of num_steps (DD-PPO's 0.25)
    preempt_min_steps: float = 0.25


@dataclass
class FinetuneCheckpointConfig:
    every_n_updates: int = 10
    keep: int = 2  # periodic checkpoints kept besides last.pt
    dirname: str = "checkpoints"


@dataclass
class FinetuneConfig:
    """Typed schema of conf/finetune.yaml."""

    seed: int = 0
    num_threads: int | None = None  # learner's torch threads while the envs step (rollout)
    #: learner's torch threads in the PPO update, when the envs wait (null: num_threads)
    update_threads: int | None = None
    device: str = "auto"  # the learner's: auto (cuda when available) | cpu | cuda | cuda:1 ...
    bc_checkpoint: str | None = None  # a tsgm-train .ckpt to start from; null: from scratch
    ckpt_path: str | None = None  # resume: a tsgm-finetune .pt, or a directory (its newest)
    fit_frames: int = 64  # from scratch: random-action panoramas the descriptor is fitted on
    max_minutes: float | None = None  # a time cap: stop (and checkpoint) after this long
    log_every_n_updates: int = 1
    progress: bool = True
    debug_nan_at_update: int | None = None  # test hook: NaN loss at this update
    #: test hook: SIGKILL worker ``debug_kill_rank`` after update N's checkpoint (a killed job)
    debug_kill_at_update: int | None = None
    debug_kill_rank: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)  # used from scratch only
    env: FinetuneEnvConfig = field(default_factory=FinetuneEnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    checkpoint: FinetuneCheckpointConfig = field(default_factory=FinetuneCheckpointConfig)
    logger: Any = None


ConfigStore.instance().store(name="finetune_schema", node=FinetuneConfig)
