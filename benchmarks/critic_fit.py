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
beside the bounds: the fitting half's mean (about 0) and the least-squares linear fit (the
best a linear head can do on these features).

PPO-3's recipe (``ppo.critic_lr=2.5e-4``, 2 epochs x 2 minibatches) takes 4 critic steps an
update, so 80 steps are its 20 critic-only updates and 1,280 its first 320 updates. In PPO
the value loss also trains the agent's trunk (at the actor's rate); here the features are
fixed, so this measures the head alone.

    .venv/bin/python benchmarks/critic_fit.py                 # R9, PPO-3's env, 40 rollouts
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
from tsgm.rl.envs import make_vector_env
from tsgm.rl.ppo import EnvGroup, make_learner, rollout, value_head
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


def collect(cfg, rollouts: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(features [T, B, h], rewards [T, B], dones [T, B])`` over ``rollouts`` rollouts."""
    p = cfg.ppo
    set_threads(cfg.num_threads)
    learner = make_learner(cfg)
    recorder = FeatureRecorder()
    learner.ac.critic = recorder
    B, T, G = int(p.num_envs), int(p.num_steps), int(p.env_groups)
    groups = [EnvGroup(make_vector_env(cfg.env, B // G), slice(gi * B // G, (gi + 1) * B // G),
                       learner.agent.initial_state(B // G)) for gi in range(G)]
    feats, rewards, dones = [], [], []
    try:
        for gi, g in enumerate(groups):
            g.reset(cfg.seed + 7919 + gi * B // G)
        storage = RolloutStorage(T, B)
        for _ in range(rollouts):
            recorder.calls.clear()
            ro = rollout(learner, groups, storage, T, p)
            assert ro.steps == T and len(recorder.calls) == T * G
            # act_group's value calls come step by step, group by group, in lane order
            feats.append(torch.stack([torch.cat(recorder.calls[t * G:(t + 1) * G])
                                      for t in range(T)]))
            rewards.append(storage.rewards.clone())
            dones.append(storage.dones.clone())
    finally:
        for g in groups:
            g.envs.close()
    return torch.cat(feats), torch.cat(rewards), torch.cat(dones)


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


def explained_variance(pred: torch.Tensor, y: torch.Tensor) -> float:
    return 1.0 - float((y - pred).var() / y.var())


def fit_head(head: nn.Module, x: torch.Tensor, y: torch.Tensor, x_test: torch.Tensor,
             y_test: torch.Tensor, lr: float, steps: list[int], batch: int,
             seed: int) -> list[float]:
    """Held-out explained variance after each of ``steps`` Adam steps (0 included)."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(head.parameters(), lr=lr, eps=1e-5)
    out, done = [], 0
    for target in steps:
        for _ in range(target - done):
            idx = torch.randint(0, len(x), (batch,), generator=gen)
            loss = 0.5 * (head(x[idx]).squeeze(-1) - y[idx]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        done = target
        with torch.no_grad():
            out.append(explained_variance(head(x_test).squeeze(-1), y_test))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="data/checkpoints/tsgm.ckpt")
    ap.add_argument("--rollouts", type=int, default=40)
    ap.add_argument("--steps", default="80,320,1280,5120")
    ap.add_argument("--batch", type=int, default=128)  # PPO-3: 2 lanes x 64 steps
    ap.add_argument("--heads", default="0@2.5e-4,0@2.5e-3,256@2.5e-4,256@2.5e-3",
                    help="critic_hidden_dim@lr, comma-separated")
    ap.add_argument("--overrides", nargs="*", default=PPO3_ENV)
    a = ap.parse_args()
    steps = [0, *(int(s) for s in a.steps.split(","))]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("finetune", overrides=[*a.overrides, f"bc_checkpoint={a.checkpoint}"])
    t0 = time.perf_counter()
    feats, rewards, dones = collect(cfg, a.rollouts)
    seconds = time.perf_counter() - t0
    returns, episode = episode_returns(rewards, dones, float(cfg.ppo.gamma))
    keep = episode >= 0
    x, y, ep = feats[keep].float(), returns[keep], episode[keep]
    lane = torch.arange(feats.shape[1]).expand(feats.shape[:2])[keep]
    test = (ep + lane) % 2 == 1  # alternate episodes, staggered across lanes
    xf, yf, xt, yt = x[~test], y[~test], x[test], y[test]
    n_eps = int(sum(int(dones[:, b].sum()) for b in range(dones.shape[1])))
    print(f"{a.checkpoint}: {a.rollouts} rollouts, {feats.shape[0] * feats.shape[1]} frames in "
          f"{seconds:.0f} s; {n_eps} finished episodes, {len(yf)} fitting / {len(yt)} held-out "
          f"steps; returns mean {float(y.mean()):.3f}, std {float(y.std()):.3f}, "
          f"max {float(y.max()):.2f}")
    mean_ev = explained_variance(torch.full_like(yt, float(yf.mean())), yt)
    design = torch.cat([xf, torch.ones(len(xf), 1)], 1)
    coef = torch.linalg.lstsq(design, yf[:, None]).solution
    lstsq_ev = explained_variance((torch.cat([xt, torch.ones(len(xt), 1)], 1) @ coef)
                                  .squeeze(-1), yt)
    print(f"bounds (held-out EV): the fitting half's mean {mean_ev:.3f}; least-squares linear "
          f"{lstsq_ev:.3f}\n")
    h = feats.shape[-1]
    print("| head | lr | " + " | ".join(f"EV after {s}" for s in steps) + " |")
    print("|---|---|" + "---:|" * len(steps))
    for spec in a.heads.split(","):
        width, lr = spec.split("@")
        torch.manual_seed(0)
        head = value_head(h, int(width))
        evs = fit_head(head, xf, yf, xt, yt, float(lr), steps, a.batch, seed=0)
        name = "linear" if int(width) == 0 else f"tanh {width} + linear"
        print(f"| {name} | {lr} | " + " | ".join(f"{v:.3f}" for v in evs) + " |")


if __name__ == "__main__":
    main()
