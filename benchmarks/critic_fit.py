"""How well, and how fast, can PPO's value head fit the returns of an agent's own rollouts?

PPO from the released agent logs a critic explained variance below 0 for hundreds of updates
(`docs/imitation.md`, PPO-2 and PPO-3): its advantages are then mostly noise. This separates
the critic's *capacity* from its *speed*. It plays ``--rollouts`` PPO rollouts of the
checkpoint's policy exactly as ``tsgm-finetune`` does (the same envs, reward and groups; no
update, so the policy stays fixed), records the recurrent features the value head reads at
every step, and takes each step's discounted return to the end of its episode (gamma of the
config; a time-limit end is terminal, as in the PPO loop; each lane's unfinished last episode
is dropped). Episodes alternate between a fitting half and a held-out half. Then it fits
value heads on the fitting half with PPO's optimiser (Adam, eps 1e-5, 0.5 MSE, minibatches of
``--batch`` steps) and prints the held-out explained variance after each number of steps,
pooled and per rollout as PPO's log averages it, beside the fitting half's mean (0 pooled)
and the least-squares linear fit (the best linear head on these features, in-sample).

PPO-3's recipe (``ppo.critic_lr=2.5e-4``, 2 epochs x 2 minibatches) takes 4 critic steps an
update, so 80 steps are its 20 critic-only updates and 1,280 its first 320 updates. In PPO
the value loss also trains the agent's trunk (at the actor's rate); here the features are
fixed, so this measures the head alone.

    .venv/bin/python benchmarks/critic_fit.py --save outputs/critic_fit.pt   # R9, PPO-3's env
    .venv/bin/python benchmarks/critic_fit.py --load outputs/critic_fit.pt --heads 64@1e-3
    .venv/bin/python benchmarks/critic_fit.py --rollouts 4 --steps 20,80 \\
        --overrides preset=smoke --checkpoint <a tsgm-train .ckpt>
"""

from __future__ import annotations

import argparse
import time

import torch
from hydra import compose, initialize_config_dir
from torch import nn

from tsgm.config import CONF_DIR
from tsgm.rl.ppo import (
    EnvGroup,
    explained_variance,
    group_seed,
    make_learner,
    rollout,
    value_head,
)
from tsgm.rl.storage import RolloutStorage
from tsgm.train.common import set_threads

PPO3_ENV = ["preset=cpu", "env.max_steps=200", "env.collision_reward=-0.02"]


class FeatureRecorder(nn.Module):
    """Stands in for the value head while acting: keeps what it is given, answers 0."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[torch.Tensor] = []

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        self.calls.append(features.detach().clone())
        return features.new_zeros(features.shape[0], 1)


def collect(cfg, rollouts: int) -> dict[str, torch.Tensor]:
    """``features [T, B, h]``, ``rewards``, ``dones``, and the env's own ``progress`` and
    ``goal_sensor`` of each step's observation (``[T, B]``), over ``rollouts`` rollouts."""
    p = cfg.ppo
    set_threads(cfg.num_threads)
    learner = make_learner(cfg)
    recorder = FeatureRecorder()
    learner.ac.critic = recorder
    B, T, G = int(p.num_envs), int(p.num_steps), int(p.env_groups)
    groups: list[EnvGroup] = []
    keys = ("rewards", "dones", "progress", "goal_sensor")
    feats: list[torch.Tensor] = []
    kept: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    try:
        for gi in range(G):
            groups.append(EnvGroup.make(cfg.env, learner.agent, B, G, gi))
            groups[-1].reset(group_seed(cfg.seed, 0, groups[-1].lanes.start))
        storage = RolloutStorage(T, B)
        for _ in range(rollouts):
            recorder.calls.clear()
            ro = rollout(learner, groups, storage, T, p)
            assert ro.steps == T and len(recorder.calls) == T * G
            # act_group's value calls come step by step, group by group, in lane order
            feats.append(torch.stack([torch.cat(recorder.calls[t * G:(t + 1) * G])
                                      for t in range(T)]))
            for k in keys:
                kept[k].append(getattr(storage, k).clone())
    finally:
        for g in groups:
            g.envs.close()
    return {"features": torch.cat(feats), **{k: torch.cat(v) for k, v in kept.items()}}


def elapsed_steps(dones: torch.Tensor) -> torch.Tensor:
    """Per step, the steps its episode had taken before it (the lanes start fresh at 0)."""
    out = torch.zeros(dones.shape)
    for t in range(1, len(dones)):
        out[t] = torch.where(dones[t - 1], 0.0, out[t - 1] + 1)
    return out


def critic_inputs(data: dict[str, torch.Tensor], max_steps: int) -> dict[str, torch.Tensor]:
    """The inputs a head can read: ``feat``, the agent's recurrent features (what PPO's
    critic reads); ``priv``, privileged state the env knows and the agent does not (progress
    1 - d/d0, the goal sensor d < 1 m, and the episode's elapsed fraction of its time limit:
    an asymmetric critic, Pinto et al. 2018; the time input as Pardo et al. 2018); ``both``."""
    priv = torch.stack([data["progress"], data["goal_sensor"].float(),
                        elapsed_steps(data["dones"]) / max_steps], -1)
    feat = data["features"].float()
    return {"feat": feat, "priv": priv, "both": torch.cat([feat, priv], -1)}


def episode_returns(rewards: torch.Tensor, dones: torch.Tensor, gamma: float
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per step, the discounted return to its episode's end and the episode's number in its
    lane (-1: the lane's unfinished last episode, which has no return)."""
    T, B = rewards.shape
    returns = torch.zeros(T, B)
    episode = torch.full((T, B), -1, dtype=torch.long)
    for b in range(B):
        g, finished = 0.0, False
        count = int(dones[:, b].sum())
        for t in range(T - 1, -1, -1):
            if dones[t, b]:
                g, finished = 0.0, True
                count -= 1
            g = float(rewards[t, b]) + gamma * g
            if finished:
                returns[t, b] = g
                episode[t, b] = count
    return returns, episode


class HeldOut:
    """The held-out steps, scored two ways: pooled (one explained variance over all of them)
    and as PPO logs it (the explained variance of each update's rollout, averaged over the
    rollouts; the rollouts whose held-out returns do not vary are skipped)."""

    def __init__(self, y: torch.Tensor, mask: torch.Tensor, rollout_steps: int) -> None:
        self.y, self.mask = y, mask  # [T, B] each
        self.chunks = [(t, t + rollout_steps) for t in range(0, len(y), rollout_steps)]

    def score(self, v: torch.Tensor) -> tuple[float, float]:
        """``v``: a value for every step, ``[T, B]``."""
        pooled = explained_variance(v[self.mask], self.y[self.mask])
        per = []
        for t0, t1 in self.chunks:
            m = self.mask[t0:t1]
            yc = self.y[t0:t1][m]
            if len(yc) > 1 and float(yc.var()) > 0:
                per.append(explained_variance(v[t0:t1][m], yc))
        return pooled, sum(per) / max(len(per), 1)


def fit_head(head: nn.Module, x: torch.Tensor, fit: torch.Tensor, y: torch.Tensor,
             held_out: HeldOut, lr: float, steps: list[int], batch: int,
             seed: int) -> list[tuple[float, float]]:
    """On the ``fit`` steps of inputs ``x`` ``[T, B, d]`` and returns ``y``, the held-out
    scores after each of ``steps`` Adam steps (0 included)."""
    xf, yf = x[fit], y[fit]
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(head.parameters(), lr=lr, eps=1e-5)
    out, done = [], 0
    for target in steps:
        for _ in range(target - done):
            idx = torch.randint(0, len(xf), (batch,), generator=gen)
            loss = 0.5 * (head(xf[idx]).squeeze(-1) - yf[idx]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        done = target
        with torch.no_grad():
            out.append(held_out.score(head(x).squeeze(-1)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="data/checkpoints/tsgm.ckpt")
    ap.add_argument("--rollouts", type=int, default=40)
    ap.add_argument("--steps", default="80,320,1280,5120")
    ap.add_argument("--batch", type=int, default=128)  # PPO-3: 2 lanes x 64 steps
    ap.add_argument("--heads", default="0@2.5e-4,0@2.5e-3,256@2.5e-4,priv:0@2.5e-3,"
                    "priv:64@2.5e-3,both:0@2.5e-3,both:256@2.5e-4",
                    help="[feat|priv|both:]critic_hidden_dim@lr, comma-separated")
    ap.add_argument("--overrides", nargs="*", default=PPO3_ENV)
    ap.add_argument("--save", help="write what was collected here (features, rewards, ...)")
    ap.add_argument("--load", help="fit on a --save file instead of collecting")
    a = ap.parse_args()
    steps = [0, *(int(s) for s in a.steps.split(","))]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("finetune", overrides=[*a.overrides, f"bc_checkpoint={a.checkpoint}"])
    if a.load:
        data = torch.load(a.load, weights_only=True)
    else:
        t0 = time.perf_counter()
        data = collect(cfg, a.rollouts)
        data["seconds"] = torch.tensor(time.perf_counter() - t0)
        if a.save:
            torch.save(data, a.save)
    rewards, dones, seconds = data["rewards"], data["dones"], float(data["seconds"])
    inputs = critic_inputs(data, int(cfg.env.max_steps))
    returns, episode = episode_returns(rewards, dones, float(cfg.ppo.gamma))
    T, B = returns.shape
    lane = torch.arange(B).expand(T, B)
    keep = episode >= 0
    test = keep & ((episode + lane) % 2 == 1)  # alternate episodes, staggered across lanes
    fit = keep & ~test
    if not bool(test.any()) or not bool(fit.any()):
        raise SystemExit(f"{int(dones.sum())} finished episode(s) in {T * B} frames: too few to "
                         "fit and hold out; collect more --rollouts")
    yf = returns[fit]
    y = returns[keep]
    print(f"{a.checkpoint}: {T // int(cfg.ppo.num_steps)} rollouts, {T * B} frames in "
          f"{seconds:.0f} s; {int(dones.sum())} finished episodes, {len(yf)} fitting / "
          f"{int(test.sum())} held-out steps; returns mean {float(y.mean()):.3f}, std "
          f"{float(y.std()):.3f}, max {float(y.max()):.2f}")
    print("held-out explained variance, pooled / per rollout (as PPO logs it)\n")
    print("| head | lr | " + " | ".join(f"after {s} steps" for s in steps) + " |")
    print("|---|---|" + "---:|" * len(steps))
    held_out = HeldOut(returns, test, int(cfg.ppo.num_steps))
    pooled, per = held_out.score(torch.full((T, B), float(yf.mean())))
    print(f"| the fitting half's mean | | {pooled:.3f} / {per:.3f} |")
    for name, x in inputs.items():
        xf = x[fit]
        design = torch.cat([xf, torch.ones(len(xf), 1)], 1)
        coef = torch.linalg.lstsq(design, yf[:, None]).solution
        pooled, per = held_out.score((x @ coef[:-1] + coef[-1]).squeeze(-1))
        print(f"| {name}: least-squares linear (closed form) | | {pooled:.3f} / {per:.3f} |")
    for spec in a.heads.split(","):
        source, _, head_spec = spec.rpartition(":")
        source = source or "feat"
        width, lr = head_spec.split("@")
        x = inputs[source]
        torch.manual_seed(0)
        head = value_head(x.shape[-1], int(width))
        scores = fit_head(head, x, fit, returns, held_out, float(lr), steps, a.batch, seed=0)
        name = "linear" if int(width) == 0 else f"tanh {width} + linear"
        print(f"| {source}: {name} | {lr} | " + " | ".join(f"{p:.3f} / {q:.3f}" for p, q in scores)
              + " |")


if __name__ == "__main__":
    main()
