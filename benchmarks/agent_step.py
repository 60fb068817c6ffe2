"""Cost of one TSGM agent step, split into its parts, against the env's own step.

    .venv/bin/python benchmarks/agent_step.py [--encoders shared|separate|descriptor]
        [--width 16] [--envs 1 2 16] [--steps 20] [--vector async|sync]

For each env count B, a vector env of ``tsgm/ImageGoalNav-v0`` (sampled episodes in the
training houses, as PPO rollouts) is stepped by the agent for ``--steps`` steps after two
warm-up steps; every step is timed in four parts:

- ``encoders``: the frozen graph encoders on the B panoramas and their detections
  (``TSGMAgent.frozen_features``: one batched call; one trunk pass with a shared backbone),
  and the reset of finished lanes;
- ``graph``: the graph memory update from those features (``build_memory`` given them),
  with the frozen goal features of the lanes that started an episode (only those);
- ``learned``: the learned part (embeddings, mixer, attention, policy: ``forward_memory``) and
  the action sample;
- ``env``: ``envs.step`` (wall time: with ``async`` the B envs step in parallel processes),
  resets included (an episode that ends resets at the next step; houses are not recompiled).

It prints ms per vector step and per env step, and the ratio the target is written in: the
agent's own time (encoders + graph + learned) over the env's. The frozen encoders are
untrained (their weights do not change the cost): ``shared`` (default), the cpu presets'
one-backbone SharedEncoder of ``--width`` 16; ``separate``, the two width-64 ResNet18s (an
RGB-D ImageEncoder and the ObjectEncoder) the presets used before; or the training-free
descriptors. Timings on a shared 2-core machine are noisy: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def make_agent(encoders: str, width: int, obs: dict):
    from hydra import compose, initialize_config_dir

    from tsgm.config import CONF_DIR
    from tsgm.models.checkpoint import build_agent, model_kwargs

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["preset=cpu"])
    arch = None
    if encoders == "separate":
        arch = {"image": {"kind": "checkpoint", "config": {"width": 64, "use_depth": True}},
                "object": {"kind": "checkpoint", "config": {}}}
    elif encoders == "shared":
        arch = {"shared": {"kind": "shared", "config": {"width": width}}, "objects": True}
    agent = build_agent(model_kwargs(cfg.model), arch).eval()
    ge = agent.graph_encoders
    if ge is not None and ge.needs_fit and not bool(ge.fitted):
        ge.fit(torch.as_tensor(obs["rgb"]), torch.as_tensor(obs["depth"]))
    return agent


def run(num_envs: int, steps: int, encoders: str, width: int, vector: str
        ) -> dict[str, float]:
    from functools import partial

    import gymnasium as gym

    from tsgm.models.agent import FEATURE_KEYS, GOAL_OBS_KEYS, STEP_OBS_KEYS, batch_observations
    from tsgm.rl.envs import make_env  # registers the env in spawned processes too
    from tsgm.sim.splits import split_seeds

    # many episodes per house: a reset then renders the goal and the start, but compiles no
    # new house (the untrained agent's STOPs end episodes every few steps)
    fns = [partial(make_env, house_seed=split_seeds("train"), episodes_per_house=10_000,
                   difficulty=["easy", "medium", "hard"]) for _ in range(num_envs)]
    envs = (gym.vector.AsyncVectorEnv(fns, context="spawn") if vector == "async"
            else gym.vector.SyncVectorEnv(fns))
    obs, _ = envs.reset(seed=0)
    agent = make_agent(encoders, width, obs)
    gen = torch.Generator().manual_seed(0)
    state = agent.initial_state(num_envs)
    parts = {"encoders": 0.0, "graph": 0.0, "learned": 0.0, "env": 0.0}
    done = np.zeros(num_envs, dtype=bool)
    with torch.inference_mode():
        for t in range(steps + 2):
            t0 = time.perf_counter()
            if done.any():  # the new goals are encoded at the next step (graph part)
                state = agent.reset_state(state, torch.as_tensor(done))
            feats = agent.frozen_features(obs)
            t1 = time.perf_counter()
            o = batch_observations({**obs, **feats}, agent.device)
            batch = {k: o[k][:, None] for k in (*STEP_OBS_KEYS, *FEATURE_KEYS) if k in o}
            batch.update({k: o[k] for k in GOAL_OBS_KEYS})
            ones = torch.ones(num_envs, 1, dtype=torch.bool)
            batch.update(prev_action=state.prev_action[:, None], mask=ones,
                         episode_start=~ones, continues=ones[:, 0])
            stale = state.stale_goal_lanes()  # as act: only the lanes with a new goal
            mem = agent.build_memory(batch, state, goal=stale is None or bool(stale.numel()),
                                     goal_lanes=stale)
            t2 = time.perf_counter()
            out, state = agent.forward_memory(batch, mem, state, use_goal_cache=True)
            action = torch.multinomial(out.logits[:, 0].float().softmax(-1), 1,
                                       generator=gen).squeeze(1)
            state.prev_action = action
            t3 = time.perf_counter()
            obs, _, term, trunc, _ = envs.step(action.numpy())
            t4 = time.perf_counter()
            done = np.asarray(term) | np.asarray(trunc)
            if t >= 2:  # warm-up: first graphs, first goal encodings, allocator
                for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                    parts[k] += dt
        # env alone, the same envs and number of steps: uniform random actions, STOP included
        # (as often as the untrained agent's), so resets come about as often
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        for _ in range(steps):
            envs.step(rng.integers(0, 4, num_envs))
        env_only = time.perf_counter() - t0
    envs.close()
    ms = {k: 1000 * v / steps for k, v in parts.items()}
    ms["env_only"] = 1000 * env_only / steps
    return ms


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--encoders", choices=("shared", "separate", "descriptor"), default="shared")
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--envs", type=int, nargs="+", default=[1, 2, 16])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--vector", choices=("async", "sync"), default="async")
    args = p.parse_args()
    print(f"encoders={args.encoders} (width {args.width} if shared), vector={args.vector}, "
          f"{args.steps} timed steps, "
          f"torch threads {torch.get_num_threads()}")
    print("| envs | encoders | graph | learned | agent | env | env only | agent / env "
          "| agent ms per env step |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for n in args.envs:
        ms = run(n, args.steps, args.encoders, args.width, args.vector)
        agent = ms["encoders"] + ms["graph"] + ms["learned"]
        print(f"| {n} | {ms['encoders']:.1f} | {ms['graph']:.1f} | {ms['learned']:.1f} | "
              f"{agent:.1f} | {ms['env']:.1f} | {ms['env_only']:.1f} | "
              f"{agent / ms['env']:.2f} | {agent / n:.1f} |", flush=True)
    print("(ms per vector step; 'agent / env' is the issue's target ratio, <= 1 at 2 envs)")


if __name__ == "__main__":
    main()
