"""How well "this looks like the goal" tells where the goal is: the cosine between the frozen
image features of the observation and of the goal (``model.goal_similarity``'s input) along
oracle walks, by geodesic distance to the goal, and its AUC for "within 1 m" (the success
radius: where a STOP should come).

    .venv/bin/python benchmarks/goal_similarity.py --ckpt data/checkpoints/tsgm.ckpt \\
        --episodes val_mini

The frozen encoders are the checkpoint's (an agent checkpoint: its graph encoders). Prints a
table by distance band and the AUC, with the trivial baseline beside it (0.5: a constant).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

BANDS = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, float("inf")))


def main() -> None:
    from sklearn.metrics import roc_auc_score

    import tsgm.env  # noqa: F401  (registers the env)
    from tsgm.models.agent import batch_observations
    from tsgm.models.checkpoint import load_agent

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", default="data/checkpoints/tsgm.ckpt")
    ap.add_argument("--episodes", default="val_mini")
    ap.add_argument("--max-episodes", type=int, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    encoders = load_agent(args.ckpt).graph_encoders
    if encoders is None:
        raise SystemExit(f"{args.ckpt}: an agent without graph encoders (RGBD+RL)")
    env = gym.make("tsgm/ImageGoalNav-v0", split=args.episodes)
    n = len(env.unwrapped.episode_set)
    distance, cosine = [], []
    with torch.no_grad():
        for i in range(n if args.max_episodes is None else min(n, args.max_episodes)):
            obs, info = env.reset(options={"episode_index": i})
            o = batch_observations(obs)
            goal = F.normalize(encoders.encode_images(o["goal_rgb"], o["goal_depth"]).float(),
                               dim=-1)
            done = False
            while not done:
                o = batch_observations(obs)
                f = F.normalize(encoders.encode_images(o["rgb"], o["depth"]).float(), dim=-1)
                distance.append(info["distance_to_goal"])
                cosine.append(float((f * goal).sum()))
                obs, _, term, trunc, info = env.step(env.unwrapped.oracle_action())
                done = term or trunc
    env.close()
    d, c = np.array(distance), np.array(cosine)
    print(f"{args.episodes}: {len(d)} oracle steps, frozen encoders of {args.ckpt}\n")
    print("| distance to goal (m) | steps | mean cosine | 10th pct | 90th pct |")
    print("|---|---:|---:|---:|---:|")
    for lo, hi in BANDS:
        m = (d >= lo) & (d < hi)
        if m.any():
            print(f"| {lo:g}-{hi:g} | {m.sum()} | {c[m].mean():.3f} | "
                  f"{np.percentile(c[m], 10):.3f} | {np.percentile(c[m], 90):.3f} |")
    print(f"\nAUC of the cosine for 'within 1 m': {roc_auc_score(d < 1.0, c):.3f} "
          "(a constant: 0.500)")


if __name__ == "__main__":
    main()
