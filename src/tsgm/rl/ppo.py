"""``tsgm-finetune``: recurrent PPO fine-tuning of a BC agent (paper Section 3.6, Appendix A).

Readable top to bottom in the manner of CleanRL's ``ppo_atari_lstm.py``: :func:`finetune` sets
up a :class:`Learner` and the env groups, then loops ``rollout`` -> ``advantages`` ->
``ppo_update`` -> ``log_row`` -> ``save_progress``, functions of this file that take the loop's
state explicitly. One update is

1. **rollout** (no gradient): ``num_steps`` steps of ``num_envs`` vectorised envs through
   ``TSGMAgent.act`` - the same code as evaluation - with the graph builder batched over the
   envs in this process; the state at the rollout's start is cloned first. With
   ``ppo.env_groups = G > 1`` the envs are G vector envs stepped in turn: the learner acts for
   one group while the others' env processes step (:class:`EnvGroup`);
2. **GAE** over the rollout (the bootstrap value from a cloned state, so the next rollout's
   memory is untouched);
3. **replay**: ``TSGMAgent.build_memory`` over the whole stored rollout from the cloned start
   state rebuilds exactly the graphs the agent acted on (padded graph tensors of every step,
   computed once per update); episode boundaries inside a lane reset graph and RNN as in the
   rollout. ``replay_logprob_error`` (logged) checks it: the first minibatch's
   log-probabilities before any gradient step equal the rollout's;
4. **epochs x minibatches** split by env (whole sequences, from the rollout's start RNN
   state): ``L_rl = L_ppo + aux_coef * L_aux`` with ``L_ppo`` the clipped surrogate, the
   (clipped) value loss and the entropy bonus, ``L_aux`` the progress-monitor and goal-sensor
   MSEs against the env's progress and goal-sensor signals (the BC auxiliary losses).

The critic is a linear head on the policy RNN's output (``AgentOutput.features``); it is not
part of BC checkpoints, so fine-tuning from BC starts it at zero-mean. It has its own Adam
group and rate (``ppo.critic_lr``); ``ppo.critic_warmup_updates`` trains it alone first and
``ppo.actor_lr_warmup_updates`` ramps the actor's rate in after (PIRLNav's BC -> RL schedule,
:func:`learning_rates`). Reward: the env's
(geodesic progress, a per-step slack, +10 on success). Time-limit truncations are treated as
terminal (no bootstrap), as in CleanRL.

Checkpoints (``checkpoints/update_<n>.pt`` every ``checkpoint.every_n_updates``, ``last.pt``,
and ``best.pt``: the one whose updates since the previous checkpoint had the highest rollout
episode success, ``metrics.json``'s ``best_checkpoint``) hold the agent in the BC checkpoint's
layout (``hyper_parameters`` + ``state_dict`` with ``agent.`` keys: ``tsgm-evaluate
agent=checkpoint`` and :func:`tsgm.models.checkpoint.load_agent` read them), the critic, the
optimiser, the update count, the RNG states and the env groups mid-episode (every env's
``env_state``, the lanes' graph memories and RNN states, their latest observations);
``ckpt_path=`` resumes after a kill from the newest one and plays on as the run that was
killed would have (another env count or worker count: the envs start new episodes). A
non-finite loss stops the run before the optimiser step, naming the update; the last good
checkpoint stays.
"""

from __future__ import annotations

import math
import os
import signal
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig
from torch import Tensor, nn

from tsgm.config import plain_config, run_dir, stage_main
from tsgm.env.measures import MEASURE_NAMES
from tsgm.models.agent import AgentState, TSGMAgent
from tsgm.models.checkpoint import (
    agent_from_checkpoint,
    build_agent,
    model_kwargs,
    read_agent_checkpoint,
)
from tsgm.models.graph_encoders import fit_on_env_walks
from tsgm.rl import distributed
from tsgm.rl.distributed import Workers
from tsgm.rl.envs import arrays_of, get_env_states, make_vector_env, set_env_states, tensors_of
from tsgm.rl.losses import normalize_advantages, ppo_loss
from tsgm.rl.schema import FinetuneConfig  # noqa: F401  (registers finetune_schema)
from tsgm.rl.storage import RolloutStorage, compute_gae
from tsgm.sim.actions import Action
from tsgm.train.common import (
    NonFiniteLossError,
    finish_logging,
    flatten,
    newest_checkpoint,
    resolve_checkpoint,
    set_threads,
)
from tsgm.utils import resolve_device, write_metrics

__all__ = ["ActorCritic", "NonFiniteLossError", "finetune", "load_actor_critic", "main"]

CHECKPOINT_KIND = "tsgm-finetune"


def value_head(input_dim: int, hidden_dim: int = 0) -> nn.Module:
    """PPO's value head on an ``input_dim`` recurrent output: linear (``hidden_dim`` 0,
    habitat-baselines' head) or one tanh hidden layer of ``hidden_dim`` units (CleanRL's
    critic), which can fit returns the BC-trained features hold non-linearly."""
    if hidden_dim == 0:
        head: nn.Module = nn.Linear(input_dim, 1)
        layers = [(head, 1.0)]
    else:
        head = nn.Sequential(nn.Linear(input_dim, hidden_dim), nn.Tanh(),
                             nn.Linear(hidden_dim, 1))
        layers = [(head[0], math.sqrt(2)), (head[2], 1.0)]
    for layer, gain in layers:
        nn.init.orthogonal_(layer.weight, gain=gain)
        nn.init.zeros_(layer.bias)
    return head


class ActorCritic(nn.Module):
    """The agent (actor, aux heads) plus :func:`value_head` on its recurrent output."""

    def __init__(self, agent: TSGMAgent, critic_hidden_dim: int = 0) -> None:
        super().__init__()
        self.agent = agent
        self.critic_hidden_dim = int(critic_hidden_dim)
        self.critic = value_head(agent.policy.hidden_dim, self.critic_hidden_dim)

    def value(self, features: Tensor) -> Tensor:
        return self.critic(features.float()).squeeze(-1)


class UpdateForward(nn.Module):
    """What the PPO loss reads of a minibatch, in one ``forward``: the module DD-PPO wraps in
    DistributedDataParallel, whose backward all-reduces (averages) the gradients."""

    def __init__(self, ac: ActorCritic) -> None:
        super().__init__()
        self.ac = ac

    def forward(self, batch: dict[str, Tensor], mem: Any, state: AgentState
                ) -> tuple[Any, Tensor]:
        o, _ = self.ac.agent.forward_memory(batch, mem, state)
        return o, self.ac.value(o.features)


# ----------------------------------------------------------------------------- checkpoints


def load_actor_critic(path: str | Path) -> tuple[ActorCritic, dict[str, Any], dict[str, Any]]:
    """``(actor_critic, model_config, checkpoint)`` of a ``tsgm-finetune`` checkpoint."""
    ckpt = read_agent_checkpoint(path, f"ckpt_path={path}")
    if ckpt.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"ckpt_path={path}: a {ckpt.get('kind', 'tsgm-train')} checkpoint, not "
                         "a tsgm-finetune one (start from it with bc_checkpoint=...)")
    ac = ActorCritic(agent_from_checkpoint(ckpt, f"ckpt_path={path}"),
                     critic_hidden_dim(ckpt))
    ac.critic.load_state_dict(ckpt["critic"])
    return ac, ckpt["hyper_parameters"]["model"], ckpt


def critic_hidden_dim(ckpt: dict[str, Any]) -> int:
    """The value head's hidden width a ``tsgm-finetune`` checkpoint was written with (0, linear,
    for checkpoints from before the option)."""
    return int(ckpt["hyper_parameters"].get("critic_hidden_dim", 0))


def save_checkpoint(path: Path, ac: ActorCritic, model_cfg: dict[str, Any],
                    optimizer: torch.optim.Optimizer, progress: dict[str, Any]) -> Path:
    """Write atomically (a temp name, then rename: a kill never leaves a torn file)."""
    payload = {
        "kind": CHECKPOINT_KIND,
        "hyper_parameters": {"model": model_cfg,
                             "graph_encoder_arch": ac.agent.graph_encoder_arch,
                             "critic_hidden_dim": ac.critic_hidden_dim},
        "state_dict": {f"agent.{k}": v for k, v in ac.agent.state_dict().items()},
        "critic": ac.critic.state_dict(),
        "optimizer": optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
        **progress,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def _prune(directory: Path, keep: int) -> None:
    periodic = sorted(directory.glob("update_*.pt"), key=lambda c: c.stat().st_mtime)
    for old in periodic[: max(0, len(periodic) - keep)]:
        old.unlink()


# ----------------------------------------------------------------------------- set-up


def build_actor_critic(cfg: DictConfig) -> tuple[ActorCritic, dict[str, Any], str]:
    """From ``bc_checkpoint`` (its model config wins) or from scratch (``cfg.model``)."""
    if cfg.bc_checkpoint:
        path = Path(cfg.bc_checkpoint).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"bc_checkpoint={cfg.bc_checkpoint} does not exist")
        ckpt = read_agent_checkpoint(path, f"bc_checkpoint={path}")
        model_cfg = ckpt["hyper_parameters"]["model"]
        return (ActorCritic(agent_from_checkpoint(ckpt, f"bc_checkpoint={path}"),
                            cfg.ppo.critic_hidden_dim), model_cfg, str(path))
    model_cfg = model_kwargs(cfg.model)
    ac = ActorCritic(build_agent(model_cfg), cfg.ppo.critic_hidden_dim)
    with torch.no_grad():
        ac.agent.policy.actor.bias[int(Action.STOP)] = float(cfg.ppo.stop_logit_bias)
    return ac, model_cfg, "scratch"


def _finished_episodes(info: dict[str, Any], done: np.ndarray) -> list[dict[str, float]]:
    """The finished episodes' figures (SAME_STEP autoreset keeps them in ``final_info``)."""
    final = info.get("final_info", {})
    out = []
    for i in np.flatnonzero(done):
        out.append({k: float(final[k][i]) for k in (*MEASURE_NAMES, "steps") if k in final})
    return out


# ----------------------------------------------------------------------------- env groups


class EnvGroup:
    """A slice ``lanes`` of the rollout's envs: its own vector env, the agent state of its
    lanes, their latest observations and the step in flight. An async vector env steps in its
    processes between :meth:`send` and :meth:`receive` (the learner meanwhile acts for the
    other groups); a sync one steps inside :meth:`send`."""

    def __init__(self, envs: Any, lanes: slice, state: Any) -> None:
        self.envs, self.lanes, self.state = envs, lanes, state
        self.obs: Any = None
        self.starts = torch.ones(envs.num_envs, dtype=torch.bool)
        self.aux: tuple[Any, Any] = (None, None)  # progress, goal sensor of self.obs
        self.acted: tuple[Tensor, Tensor, Tensor] | None = None  # action, logprob, value
        self._result: Any = None

    @classmethod
    def make(cls, env_cfg: Any, agent: TSGMAgent, num_envs: int, env_groups: int,
             index: int) -> EnvGroup:
        """Group ``index`` of ``env_groups``: its share of the ``num_envs`` envs and lanes."""
        n = num_envs // env_groups
        return cls(make_vector_env(env_cfg, n), slice(index * n, (index + 1) * n),
                   agent.initial_state(n))

    def reset(self, seed: int) -> None:
        self.obs, info = self.envs.reset(seed=seed)
        self.aux = (info["progress"], info["goal_sensor"])

    def send(self, actions: np.ndarray) -> None:
        if hasattr(self.envs, "step_async"):
            self.envs.step_async(actions)
        else:
            self._result = self.envs.step(actions)

    def receive(self) -> tuple[Any, ...]:
        result, self._result = self._result, None
        return result if result is not None else self.envs.step_wait()

    def state_dict(self) -> dict[str, Any]:
        """The group between two rollouts, for a checkpoint: every env's episode state, the
        lanes' agent state (graph memory, RNN, previous action), their latest observations
        with the aux labels, and the episode-start flags."""
        return {"envs": get_env_states(self.envs), "agent": self.state.state_dict(),
                "obs": tensors_of(self.obs), "aux": tensors_of(list(self.aux)),
                "starts": self.starts.clone()}

    def load_state_dict(self, d: dict[str, Any], device: torch.device) -> None:
        """Continue mid-episode from :meth:`state_dict` (the envs reset once before)."""
        set_env_states(self.envs, d["envs"])
        self.state = AgentState.from_state_dict(d["agent"], device)
        self.obs = arrays_of(d["obs"])
        self.aux = tuple(arrays_of(d["aux"]))
        self.starts = d["starts"].clone()


def group_seed(seed: int, update: int, first_env: int) -> int:
    """The reset seed of the env group whose first env is env ``first_env`` of the run, when
    the run starts (or resumes) at ``update``."""
    return seed + 7919 * (update + 1) + first_env


# ----------------------------------------------------------------------------- the loop
#
# finetune() reads top to bottom as CleanRL's loop: set up the learner and the envs, then per
# update rollout() -> advantages() -> ppo_update() -> log_row() -> save_progress(). What the
# loop carries from one update to the next lives in a Learner, passed explicitly.


@dataclass
class Learner:
    """The actor-critic, its optimiser and the loop's counters (CleanRL keeps these as locals)."""

    ac: ActorCritic
    model_cfg: dict[str, Any]
    source: str  # what it started from: a BC checkpoint, a resumed run, or scratch
    optimizer: torch.optim.Optimizer
    params: list[Tensor]  # the trained parameters (the frozen encoders are not)
    base_lr: float  # the actor's (agent's) rate before the schedule
    critic_lr: float  # the critic's, before the schedule
    device: torch.device
    generator: torch.Generator  # actions and minibatches
    update: int = 0  # updates done
    global_step: int = 0  # env frames so far
    history: list[dict[str, Any]] = field(default_factory=list)  # one row per update
    workers: Workers = field(default_factory=Workers)  # this process among DD-PPO's workers
    #: the minibatch forward: UpdateForward, wrapped in DDP when there are several workers
    forward: nn.Module | None = None
    #: best.pt's: the highest rollout episode success of the updates between two checkpoints
    best_success: float | None = None
    saved_rows: int = 0  # history rows already judged for best.pt
    #: a resumed run's env groups (this worker's, from the checkpoint): restored once the envs
    #: exist; None: the envs start fresh episodes, reseeded from the update count
    env_resume: list[dict[str, Any]] | None = None

    @property
    def agent(self) -> TSGMAgent:
        return self.ac.agent

    def progress(self, groups: list[EnvGroup]) -> dict[str, Any]:
        """The loop state a checkpoint holds (with the weights, optimiser and RNG), a
        collective (all workers call it): every worker's RNG states (``worker_rng``, in rank
        order), rank zero's also as ``generator`` / ``torch_rng`` for a one-process resume,
        and every worker's env groups mid-episode (``worker_envs``, rank zero's list only)."""
        return {"update": self.update, "global_step": self.global_step,
                "generator": self.generator.get_state(), "history": self.history,
                "best_success": self.best_success,
                "worker_rng": self.workers.gather({"generator": self.generator.get_state(),
                                                   "torch_rng": torch.get_rng_state()}),
                "worker_envs": self.workers.gather_to_main([g.state_dict() for g in groups])}


@dataclass
class Rollout:
    """One rollout's by-products (its observations and outcomes are in the storage)."""

    start_state: AgentState  # every lane's state at the rollout's start, for the replay
    episodes: list[dict[str, float]] = field(default_factory=list)  # finished in it
    env_seconds: float = 0.0  # waiting for the envs
    steps: int = 0  # steps per env collected: num_steps, fewer if DD-PPO preempted it
    planned: int = 0  # num_steps
    frames: int = 0  # every worker's env steps in it (set once the workers have reported)


def check_ppo_config(p: Any, workers: Workers | None = None) -> None:
    if p.num_envs < 1 or p.num_steps < 1:
        raise ValueError(f"ppo.num_envs={p.num_envs} and ppo.num_steps={p.num_steps} must be "
                         ">= 1")
    if p.num_minibatches < 1 or p.num_envs % p.num_minibatches:
        raise ValueError(f"ppo.num_minibatches={p.num_minibatches} must divide "
                         f"ppo.num_envs={p.num_envs} (minibatches are whole envs)")
    if p.critic_warmup_updates < 0 or p.actor_lr_warmup_updates < 0:
        raise ValueError(f"ppo.critic_warmup_updates={p.critic_warmup_updates} and "
                         f"ppo.actor_lr_warmup_updates={p.actor_lr_warmup_updates} must be >= 0")
    if p.critic_hidden_dim < 0:
        raise ValueError(f"ppo.critic_hidden_dim={p.critic_hidden_dim} must be >= 0 (0: a "
                         "linear value head)")
    if p.critic_lr is not None and p.critic_lr <= 0:
        raise ValueError(f"ppo.critic_lr={p.critic_lr} must be > 0 (null: ppo.lr)")
    if p.env_groups < 1 or p.num_envs % p.env_groups:
        raise ValueError(f"ppo.env_groups={p.env_groups} must divide ppo.num_envs={p.num_envs}")
    if not 0.0 < p.preempt_fraction <= 1.0 or not 0.0 < p.preempt_min_steps <= 1.0:
        raise ValueError(f"ppo.preempt_fraction={p.preempt_fraction} and ppo.preempt_min_steps="
                         f"{p.preempt_min_steps} must be in (0, 1]")
    if (workers is not None and workers.distributed and p.preempt_fraction < 1.0
            and p.env_groups > 1):
        raise ValueError("ppo.env_groups > 1 with straggler preemption (ppo.preempt_fraction < "
                         "1) is not supported: set one of them back (env_groups=1 or "
                         "preempt_fraction=1.0)")


def trained_parameters(ac: ActorCritic) -> tuple[list[Tensor], list[Tensor]]:
    """``(actor, critic)``: the agent's trained parameters (policy, aux heads, graph encoders'
    trained parts; not the frozen encoders) and the value head's: ``ac.parameters()``'s order,
    the agent's first (the one group of older checkpoints)."""
    return ([q for q in ac.agent.parameters() if q.requires_grad],
            [q for q in ac.critic.parameters() if q.requires_grad])


def split_optimizer_groups(state: dict[str, Any], n_actor: int, where: str) -> dict[str, Any]:
    """A checkpoint's optimiser state for the two groups (actor, critic). Checkpoints from
    before the critic had its own rate hold one group over the same parameters in the same
    order (the agent's, then the critic's): split its index list after ``n_actor``."""
    groups = state["param_groups"]
    if len(groups) == 2:
        return state
    if len(groups) != 1 or len(groups[0]["params"]) <= n_actor:
        raise ValueError(f"{where}: its optimiser state has {len(groups)} parameter group(s) of "
                         f"{[len(g['params']) for g in groups]} tensors; this run's optimiser "
                         f"has the actor's {n_actor} and the critic's")
    ids = groups[0]["params"]
    return {"state": state["state"],
            "param_groups": [{**groups[0], "params": ids[:n_actor]},
                             {**groups[0], "params": ids[n_actor:]}]}


def learning_rates(update: int, num_updates: int, p: Any, actor_lr: float,
                   critic_lr: float) -> tuple[float, float]:
    """``(actor, critic)`` rates of update ``update`` (0-based) of ``num_updates``: both decay
    linearly to 0 when ``p.anneal_lr``; the actor's is 0 for the ``p.critic_warmup_updates``
    critic-only updates, then ramps linearly over ``p.actor_lr_warmup_updates`` (update k of
    the ramp, 1-based, at k / ramp of the rate)."""
    decay = 1.0 - update / num_updates if p.anneal_lr else 1.0
    since = update - p.critic_warmup_updates  # updates of actor learning before this one
    if since < 0:
        ramp = 0.0
    elif p.actor_lr_warmup_updates > 0:
        ramp = min(1.0, (since + 1) / p.actor_lr_warmup_updates)
    else:
        ramp = 1.0
    return actor_lr * decay * ramp, critic_lr * decay


def learner_device(cfg: DictConfig) -> torch.device:
    """The learner's device; under torchrun a CUDA learner takes its ``LOCAL_RANK``'s GPU."""
    device = resolve_device(cfg.device)
    if device.type == "cuda" and device.index is None and "LOCAL_RANK" in os.environ:
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device


def make_learner(cfg: DictConfig, workers: Workers | None = None,
                 device: torch.device | None = None) -> Learner:
    """A fresh learner (from ``bc_checkpoint`` or scratch), or the one of ``ckpt_path`` with its
    optimiser, RNG states and counters restored (each DD-PPO worker its own RNG states)."""
    p = cfg.ppo
    workers = workers or Workers()
    torch.manual_seed(cfg.seed)  # the same initial weights on every worker
    resume = resolve_checkpoint(cfg.ckpt_path, ".pt")
    if resume is not None:
        ac, model_cfg, ckpt = load_actor_critic(resume)
        if ac.critic_hidden_dim != cfg.ppo.critic_hidden_dim:
            raise ValueError(f"ckpt_path={resume}: its value head has critic_hidden_dim="
                             f"{ac.critic_hidden_dim}, the config ppo.critic_hidden_dim="
                             f"{cfg.ppo.critic_hidden_dim}; resume with the checkpoint's")
        source = str(resume)
    else:
        ac, model_cfg, source = build_actor_critic(cfg)
        ckpt = None
    device = device or learner_device(cfg)
    ac.to(device)
    actor_params, critic_params = trained_parameters(ac)
    base_lr = p.lr_from_bc if cfg.bc_checkpoint and p.lr_from_bc is not None else p.lr
    critic_lr = p.critic_lr if p.critic_lr is not None else p.lr
    # two groups, so the schedule can hold the actor while the critic learns (PIRLNav)
    optimizer = torch.optim.Adam([{"params": actor_params, "lr": base_lr},
                                  {"params": critic_params, "lr": critic_lr}], eps=p.adam_eps)
    learner = Learner(ac, model_cfg, source, optimizer, actor_params + critic_params, base_lr,
                      critic_lr, device,
                      # each worker samples its own actions (rank 0: the one-process stream)
                      torch.Generator(device=device).manual_seed(cfg.seed + 1_000_003
                                                                 * workers.rank),
                      workers=workers)
    if ckpt is not None:
        learner.optimizer.load_state_dict(
            split_optimizer_groups(ckpt["optimizer"], len(actor_params), f"ckpt_path={resume}"))
        rng = ckpt.get("worker_rng") or []
        if len(rng) == workers.world_size:
            mine = rng[workers.rank]
        elif not workers.distributed:  # a checkpoint from before worker_rng existed
            mine = {"torch_rng": ckpt["torch_rng"], "generator": ckpt["generator"]}
        else:  # another worker count than the checkpoint's: keep the fresh per-worker streams
            mine = None
        if mine is not None:
            torch.set_rng_state(mine["torch_rng"])
            learner.generator.set_state(mine["generator"])
        learner.update, learner.global_step = int(ckpt["update"]), int(ckpt["global_step"])
        learner.history = list(ckpt.get("history", []))
        learner.best_success = ckpt.get("best_success")
        envs = ckpt.get("worker_envs") or []
        if len(envs) == workers.world_size:  # else: another worker count, fresh episodes
            learner.env_resume = envs[workers.rank]
    learner.saved_rows = len(learner.history)
    return learner


def act_group(learner: Learner, storage: RolloutStorage, g: EnvGroup, t: int) -> None:
    """Store group ``g``'s step-``t`` observation, act on it, send the actions."""
    agent = learner.agent
    obs = {**g.obs, **agent.frozen_features(g.obs)}  # encoded once: kept for the replay
    storage.insert_observation(t, obs, g.state.prev_action, g.starts, *g.aux, lanes=g.lanes)
    with torch.no_grad():
        action, g.state, o = agent.act(obs, g.state, generator=learner.generator)
        logp = F.log_softmax(o.logits[:, 0].float(), -1)
        logprob = logp.gather(1, action[:, None]).squeeze(1)
        value = learner.ac.value(o.features[:, 0])
    g.acted = (action, logprob, value)
    g.send(action.cpu().numpy())


def finish_group(learner: Learner, storage: RolloutStorage, ro: Rollout, g: EnvGroup,
                 t: int) -> None:
    """Wait for group ``g``'s step ``t``, store its outcome, reset finished lanes."""
    te = time.perf_counter()
    g.obs, reward, term, trunc, info = g.receive()
    ro.env_seconds += time.perf_counter() - te
    done = np.logical_or(term, trunc)
    storage.insert_step(t, *g.acted, reward, done, lanes=g.lanes)
    g.starts = torch.as_tensor(done)
    if done.any():
        ro.episodes.extend(_finished_episodes(info, done))
        g.state = learner.agent.reset_state(g.state, g.starts)
    g.aux = (info["progress"], info["goal_sensor"])


def rollout(learner: Learner, groups: list[EnvGroup], storage: RolloutStorage,
            num_steps: int, p: Any) -> Rollout:
    """1. ``num_steps`` steps of every env, no gradient, into ``storage``; under DD-PPO fewer
    when this worker is a straggler (``ppo.preempt_fraction`` of the workers finished and it
    did ``ppo.preempt_min_steps`` of its steps: one env group only)."""
    learner.ac.eval()
    for g in groups:  # act's goal-embedding cache holds the previous parameters' values
        g.state.goal = None
    ro = Rollout(AgentState.cat([g.state for g in groups]), planned=num_steps)  # a copy
    # After acting for group gi, wait for the group acted for before it (G > 1: its envs
    # stepped while this one was acted for); G = 1: act, then wait.
    G = len(groups)
    workers, update = learner.workers, learner.update
    for t in range(num_steps):
        for gi, g in enumerate(groups):
            act_group(learner, storage, g, t)
            h = (gi + 1) % G
            if h <= gi:
                finish_group(learner, storage, ro, groups[h], t)
            elif t > 0:
                finish_group(learner, storage, ro, groups[h], t - 1)
        ro.steps = t + 1
        if G == 1 and workers.preempted(update, t, num_steps, p.preempt_fraction,
                                        p.preempt_min_steps):
            break
    for h in range(1, G):
        finish_group(learner, storage, ro, groups[h], num_steps - 1)
    if ro.steps == num_steps:
        workers.finished_rollout(update)
    return ro


def advantages(learner: Learner, groups: list[EnvGroup], storage: RolloutStorage,
               p: Any) -> tuple[Tensor, Tensor]:
    """2. GAE over the rollout, bootstrapped from a cloned state (the next rollout's memory is
    untouched)."""
    agent = learner.agent
    with torch.no_grad():
        next_value = torch.cat([
            learner.ac.value(agent.act(g.obs, g.state.clone(),
                                       generator=torch.Generator(device=learner.device)
                                       )[2].features[:, 0])
            for g in groups])
    return compute_gae(storage.rewards, storage.values, storage.dones, next_value.cpu(),
                       p.gamma, p.gae_lambda)


def ppo_update(learner: Learner, storage: RolloutStorage, ro: Rollout, adv: Tensor,
               returns: Tensor, cfg: DictConfig, update: int,
               ckpt_dir: Path) -> tuple[dict[str, list[float]], float | None]:
    """3. replay the rollout's graphs once; 4. epochs x minibatches of whole envs. Returns the
    per-minibatch statistics and the replay's log-probability error (before any step: ~0)."""
    p, agent, ac, device = cfg.ppo, learner.agent, learner.ac, learner.device
    workers, forward = learner.workers, learner.forward or UpdateForward(ac)
    ac.train()
    batch = storage.batch(device)
    with torch.no_grad():
        mem = agent.build_memory(batch, ro.start_state.clone())
    adv_bt, ret_bt = adv.T.to(device), returns.T.to(device)
    old_logp, old_v = storage.logprobs.T.to(device), storage.values.T.to(device)
    actions = storage.actions.T.to(device)
    progress_t = storage.progress.T.to(device)
    goal_t = storage.goal_sensor.T.to(device)
    B = storage.B
    per_mb = B // p.num_minibatches
    stats: dict[str, list[float]] = defaultdict(list)
    replay_error = None
    critic_only = update < p.critic_warmup_updates  # PIRLNav's critic-first phase
    for _epoch in range(p.update_epochs):
        perm = torch.randperm(B, generator=learner.generator, device=device)
        for s in range(0, B, per_mb):
            lanes = perm[s:s + per_mb]
            sub = {k: v[lanes] for k, v in batch.items()}
            o, values = forward(sub, mem.select(lanes), ro.start_state.select(lanes))
            logp_all = F.log_softmax(o.logits.float(), -1)
            newlogp = logp_all.gather(-1, actions[lanes][..., None]).squeeze(-1)
            logratio = newlogp - old_logp[lanes]
            ratio = logratio.exp()
            with torch.no_grad():
                if replay_error is None:  # before any step: must be ~0
                    replay_error = float(logratio.abs().max())
                stats["approx_kl"].append(float(((ratio - 1) - logratio).mean()))
                stats["clipfrac"].append(float(((ratio - 1).abs() > p.clip_coef).float().mean()))
            mb_adv = adv_bt[lanes]
            if p.norm_adv:  # over the workers' minibatches together, as one process would
                mb_adv = normalize_advantages(mb_adv, *workers.mean_and_std(mb_adv))
            aux_loss = (F.mse_loss(o.progress.float(), progress_t[lanes])
                        + F.mse_loss(o.goal_sensor.float(), goal_t[lanes]))
            terms = ppo_loss(ratio=ratio, advantages=mb_adv, log_probs=logp_all,
                             values=values, old_values=old_v[lanes],
                             returns=ret_bt[lanes], aux=aux_loss, clip_coef=p.clip_coef,
                             clip_vloss=p.clip_vloss, vf_coef=p.vf_coef, ent_coef=p.ent_coef,
                             aux_coef=p.aux_coef)
            loss = terms.loss
            if cfg.debug_nan_at_update is not None and update == cfg.debug_nan_at_update:
                loss = loss * float("nan")
            # a collective: every worker stops at the same minibatch, none waits on the others
            if workers.sum(0.0 if bool(torch.isfinite(loss)) else 1.0) > 0:
                last = newest_checkpoint(ckpt_dir, ".pt") if ckpt_dir.is_dir() else None
                where = (f", on one of {workers.world_size} workers"
                         if workers.distributed else "")
                raise NonFiniteLossError(
                    f"non-finite PPO loss at update {update} (frame {learner.global_step}"
                    f"{where}): "
                    f"pg {terms.policy.item():.4g}, value {terms.value.item():.4g}, "
                    f"aux {terms.aux.item():.4g}; stopped before the optimiser step. "
                    f"Last good checkpoint: {last or 'none yet'}")
            learner.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if critic_only:  # the actor's gradients dropped: Adam leaves it (and its moments)
                for q in learner.optimizer.param_groups[0]["params"]:
                    q.grad = None
            grad_norm = nn.utils.clip_grad_norm_(learner.params, p.max_grad_norm)
            learner.optimizer.step()
            for key, val in (("loss", loss), ("pg_loss", terms.policy),
                             ("value_loss", terms.value), ("entropy", terms.entropy),
                             ("aux_loss", terms.aux), ("grad_norm", grad_norm)):
                stats[key].append(float(val.detach()))
        # every worker must stop together (each backward is a collective): the mean KL decides
        if p.target_kl is not None and workers.mean(stats["approx_kl"][-1]) > p.target_kl:
            break
    return stats, replay_error


def log_row(learner: Learner, storage: RolloutStorage, ro: Rollout, returns: Tensor,
            stats: dict[str, list[float]], replay_error: float | None, lr: float,
            seconds: float, rollout_seconds: float) -> dict[str, Any]:
    """The update's row of ``history`` (metrics.json, the logger): speeds, losses, episodes
    (``ro.episodes``: every worker's); every worker computes it (its figures are collectives)."""
    workers = learner.workers
    y, v = returns.flatten(), storage.values.flatten()
    residual = y - v
    row: dict[str, Any] = {
        "update": learner.update + 1, "frames": learner.global_step, "lr": lr,
        "sps": ro.frames / seconds, "env_fraction": ro.env_seconds / seconds,
        "env_seconds": ro.env_seconds, "act_seconds": rollout_seconds - ro.env_seconds,
        "update_seconds": seconds - rollout_seconds,
        "explained_variance": explained_variance(v, y), "replay_logprob_error": replay_error,
        # what pooled_explained_variance needs to score a window of updates as one sample
        "value_samples": int(y.numel()),
        "returns_mean": float(y.mean()), "returns_var": float(y.var(unbiased=False)),
        "residual_mean": float(residual.mean()),
        "residual_var": float(residual.var(unbiased=False)),
        "episodes": len(ro.episodes),
        **{k: float(np.mean(vals)) for k, vals in stats.items()},
    }
    if workers.distributed:
        row.update(workers=workers.world_size,
                   preempted_workers=int(workers.sum(float(ro.steps < ro.planned))),
                   rollout_steps_mean=workers.mean(ro.steps),
                   weight_spread=workers.weight_spread(learner.params))
    if ro.episodes:
        for key in ("success", "spl", "soft_spl", "steps", "collisions", "reached"):
            row[f"episode_{key}"] = float(np.mean([e[key] for e in ro.episodes]))
    return row


def save_progress(learner: Learner, groups: list[EnvGroup], ckpt_dir: Path, cfg: DictConfig,
                  final: bool) -> None:
    """Every ``checkpoint.every_n_updates`` (and at the end): ``update_<n>.pt`` and, when the
    updates since the previous one had the best episode success so far, ``best.pt``."""
    if learner.update % cfg.checkpoint.every_n_updates and not final:
        return
    success = window_success(learner.history[learner.saved_rows:])
    learner.saved_rows = len(learner.history)
    better = success is not None and (learner.best_success is None
                                      or success > learner.best_success)
    if better:
        learner.best_success = success
    progress = learner.progress(groups)  # every worker's RNG and envs: a collective
    if not learner.workers.is_main:  # rank zero writes (the workers hold the same weights)
        return
    save_checkpoint(ckpt_dir / f"update_{learner.update}.pt", learner.ac, learner.model_cfg,
                    learner.optimizer, progress)
    if better:
        save_checkpoint(ckpt_dir / "best.pt", learner.ac, learner.model_cfg, learner.optimizer,
                        progress)
    _prune(ckpt_dir, cfg.checkpoint.keep)


def resume_envs(learner: Learner, groups: list[EnvGroup]) -> None:
    """A resumed run continues its envs' episodes and its lanes' memories where the
    checkpoint left them, when it has as many env groups of as many envs as the run that
    wrote it (else they keep the fresh, reseeded episodes, as a run started over would)."""
    saved, learner.env_resume = learner.env_resume, None
    if saved is None:
        return
    shape = [len(d["envs"]) for d in saved]
    if shape != [g.envs.num_envs for g in groups]:
        print(f"tsgm-finetune: the checkpoint's env groups hold {shape} envs, this run's "
              f"{[g.envs.num_envs for g in groups]}: its episodes start afresh")
        return
    for g, d in zip(groups, saved, strict=True):
        g.load_state_dict(d, learner.device)


def wrap_for_update(learner: Learner) -> nn.Module:
    """The minibatch forward: DDP over :class:`UpdateForward` with several workers (its
    backward averages the gradients; its construction broadcasts rank zero's weights), the
    plain module with one."""
    module = UpdateForward(learner.ac)
    if not learner.workers.distributed:
        return module
    from torch.nn.parallel import DistributedDataParallel

    cuda = learner.device.type == "cuda"
    # static_graph: the same parameters take part in every minibatch (an agent variant that
    # leaves one out of the loss is handled without a graph traversal per step); buffers (the
    # frozen encoders') are synced at construction and never trained
    return DistributedDataParallel(module, device_ids=[learner.device.index] if cuda else None,
                                   static_graph=True, forward_sync_buffers=False)


def finetune(cfg: DictConfig, out: Path) -> dict[str, Any]:
    p = cfg.ppo
    device = learner_device(cfg)
    workers = distributed.init(device)  # one process without torchrun
    check_ppo_config(p, workers)
    out = Path(workers.gather(str(out))[0])  # rank zero's run directory for every worker
    set_threads(cfg.num_threads)
    # while the envs wait for the update, the learner may use their cores too
    rollout_threads = torch.get_num_threads()
    update_threads = int(cfg.update_threads or rollout_threads)
    learner = make_learner(cfg, workers, device)
    agent = learner.agent
    B, T, G = int(p.num_envs), int(p.num_steps), int(p.env_groups)  # B: per worker
    num_updates = max(1, int(p.total_frames) // (B * T * workers.world_size))
    resumed_rows = len(learner.history)
    ckpt_dir = out / cfg.checkpoint.dirname
    logger = (hydra.utils.instantiate(cfg.logger) if cfg.get("logger") and workers.is_main
              else None)
    if logger is not None:
        logger.log_hyperparams(flatten(plain_config(cfg)))
    groups: list[EnvGroup] = []
    try:
        for gi in range(G):
            groups.append(EnvGroup.make(cfg.env, agent, B, G, gi))
        fitted = 0
        if agent.graph_encoders is not None and not bool(agent.graph_encoders.fitted):
            fitted = fit_on_env_walks(agent, [g.envs for g in groups], cfg.fit_frames, cfg.seed)
        workers.broadcast_module(learner.ac)  # rank zero's fit and weights everywhere
        learner.forward = wrap_for_update(learner)
        first_env = workers.rank * B  # env i of the run (over all workers) gets seed + i
        for g in groups:
            g.reset(group_seed(cfg.seed, learner.update, first_env + g.lanes.start))
        resume_envs(learner, groups)
        storage = RolloutStorage(T, B, pin_memory=learner.device.type == "cuda")
        t_start = time.perf_counter()
        stop_reason = "total_frames"
        from tqdm import tqdm

        bar = tqdm(total=num_updates, initial=learner.update,
                   disable=not (cfg.progress and workers.is_main), unit="update")
        for update in range(learner.update, num_updates):
            t0 = time.perf_counter()
            lr, critic_lr = learning_rates(update, num_updates, p, learner.base_lr,
                                           learner.critic_lr)
            actor_group, critic_group = learner.optimizer.param_groups
            actor_group["lr"], critic_group["lr"] = lr, critic_lr
            ro = rollout(learner, groups, storage, T, p)
            used = storage.truncated(ro.steps)
            ro.episodes = [e for mine in workers.gather(ro.episodes) for e in mine]
            ro.frames = int(workers.sum(B * ro.steps))
            learner.global_step += ro.frames
            rollout_seconds = time.perf_counter() - t0
            adv, returns = advantages(learner, groups, used, p)
            if update_threads != rollout_threads:
                torch.set_num_threads(update_threads)
            stats, replay_error = ppo_update(learner, used, ro, adv, returns, cfg, update,
                                             ckpt_dir)
            if update_threads != rollout_threads:
                torch.set_num_threads(rollout_threads)
            row = log_row(learner, used, ro, returns, stats, replay_error, lr,
                          time.perf_counter() - t0, rollout_seconds)
            row["critic_lr"] = critic_lr
            learner.history.append(row)
            learner.update = update + 1
            if logger is not None and learner.update % cfg.log_every_n_updates == 0:
                logger.log_metrics({f"ppo/{k}": float(val) for k, val in row.items()
                                    if isinstance(val, (int, float)) and val is not None
                                    and math.isfinite(float(val))}, step=learner.global_step)
            bar.update(1)
            bar.set_postfix(sps=f"{row['sps']:.0f}",
                            success=f"{row.get('episode_success', float('nan')):.2f}")
            last_update = learner.update == num_updates
            # rank zero's clock decides, so every worker stops after the same update
            timed_out = bool(workers.gather(cfg.max_minutes is not None and time.perf_counter()
                                            - t_start > 60 * cfg.max_minutes)[0])
            save_progress(learner, groups, ckpt_dir, cfg, final=last_update or timed_out)
            if cfg.debug_kill_at_update == learner.update:  # a killed worker (tests a resume)
                workers.barrier()  # rank zero's checkpoint of this update is on disk
                if workers.rank == cfg.debug_kill_rank:
                    os.kill(os.getpid(), signal.SIGKILL)
            if timed_out and not last_update:
                stop_reason = "max_minutes"
                break
        bar.close()
        progress = learner.progress(groups)
        if workers.is_main:
            save_checkpoint(ckpt_dir / "last.pt", learner.ac, learner.model_cfg,
                            learner.optimizer, progress)
        workers.barrier()
    finally:
        for g in groups:
            g.envs.close()

    elapsed = time.perf_counter() - t_start
    history = learner.history
    new_rows = history[resumed_rows:]  # this run's updates (a resumed run's SPS is its own)
    metrics = summarize_history(history)
    metrics.update({
        "source": learner.source, "updates": len(history), "frames": learner.global_step,
        "num_envs": B, "env_groups": G, "num_steps": T, "stop_reason": stop_reason,
        "workers": workers.world_size, "device": str(learner.device),
        "sps": float(np.mean([r["sps"] for r in new_rows])) if new_rows else float("nan"),
        "seconds": elapsed, "descriptor_fit_frames": fitted, "lr": learner.base_lr,
        "critic_lr": learner.critic_lr,
        "checkpoint": str(ckpt_dir / "last.pt"),
        "best_checkpoint": (str(ckpt_dir / "best.pt") if learner.best_success is not None
                            else None),
        "best_success": learner.best_success,
        "history": history,
        "config": plain_config(cfg),
    })
    finish_logging(logger, {k: v for k, v in metrics.items() if k != "history"},
                   learner.global_step)
    distributed.shutdown(workers)
    return metrics


def episode_mean(rows: list[dict[str, Any]], key: str) -> float | None:
    """The rollouts' episode ``key`` (success, spl, ...) over ``rows`` (updates), weighted by
    the episodes each finished; None when they finished none."""
    done = [r for r in rows if f"episode_{key}" in r and r["episodes"]]
    if not done:
        return None
    return sum(r[f"episode_{key}"] * r["episodes"] for r in done) / sum(r["episodes"] for r in done)


def window_success(rows: list[dict[str, Any]]) -> float | None:
    """Rollout episode success over ``rows`` (what ``best.pt`` is chosen by)."""
    return episode_mean(rows, "success")


def explained_variance(values: Tensor, returns: Tensor) -> float:
    """1 - Var(returns - values) / Var(returns) (nan where the returns do not vary)."""
    var_y = float(returns.var())
    return float("nan") if var_y == 0 else 1.0 - float((returns - values).var()) / var_y


def pooled_explained_variance(rows: list[dict[str, Any]]) -> float | None:
    """The critic's explained variance over all the frames of ``rows`` taken together.

    Each row's own ``explained_variance`` is of one rollout, whose returns often hardly vary
    (no episode ended in success), so a critic whose values vary at all scores far below 0
    there, and their mean with it (``benchmarks/critic_fit.py``: a fit at +0.02 over held-out
    steps averages -6.7 per rollout). Pooled from the rows' sample counts, means and
    population variances (None: no row has them, or the returns never varied)."""
    rows = [r for r in rows if r.get("value_samples")]
    if not rows:
        return None

    def pooled_var(key: str) -> float:
        n = sum(r["value_samples"] for r in rows)
        mean = sum(r["value_samples"] * r[f"{key}_mean"] for r in rows) / n
        return sum(r["value_samples"] * (r[f"{key}_var"] + (r[f"{key}_mean"] - mean) ** 2)
                   for r in rows) / n

    var_y = pooled_var("returns")
    return None if var_y == 0 else 1.0 - pooled_var("residual") / var_y


def summarize_history(history: list[dict[str, Any]], fraction: float = 0.25) -> dict[str, Any]:
    """Episode success / SPL / collisions and the critic's pooled explained variance over the
    first and the last ``fraction`` of the updates (the learning signal in one number each)
    and the last update's PPO diagnostics."""
    if not history:
        return {}
    n = max(1, int(math.ceil(len(history) * fraction)))

    def mean_over(rows: list[dict[str, Any]], key: str) -> float:
        mean = episode_mean(rows, key)
        return float("nan") if mean is None else float(mean)

    last = history[-1]
    return {
        "success_first": mean_over(history[:n], "success"),
        "success_last": mean_over(history[-n:], "success"),
        "spl_first": mean_over(history[:n], "spl"),
        "spl_last": mean_over(history[-n:], "spl"),
        "collisions_first": mean_over(history[:n], "collisions"),
        "collisions_last": mean_over(history[-n:], "collisions"),
        "explained_variance_pooled_first": pooled_explained_variance(history[:n]),
        "explained_variance_pooled_last": pooled_explained_variance(history[-n:]),
        **{k: last[k] for k in ("approx_kl", "clipfrac", "explained_variance", "entropy",
                                "replay_logprob_error") if k in last},
    }


@stage_main("finetune")
def main(cfg: DictConfig) -> dict[str, Any]:
    out = run_dir()
    metrics = finetune(cfg, out)
    if int(os.environ.get("RANK", "0")) != 0:  # DD-PPO: rank zero writes metrics.json
        return metrics
    write_metrics(out, metrics)
    print(f"tsgm-finetune: {metrics['updates']} updates, {metrics['frames']} frames, "
          f"{metrics['sps']:.1f} frames/s; success {metrics.get('success_first', float('nan')):.2f}"
          f" -> {metrics.get('success_last', float('nan')):.2f}; wrote {out}/metrics.json")
    return metrics

