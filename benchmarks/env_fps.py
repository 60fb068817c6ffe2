"""Env throughput: steps/s of tsgm/ImageGoalNav-v0 (panorama RGB-D + detections, oracle
actions) in one and two processes, against the raw panorama render of the same poses (the
limit) and MuJoCo's stock ``mujoco.Renderer`` doing the same 12 views.

    .venv/bin/python benchmarks/env_fps.py [--steps 1500] [--split test]

Targets on the 2-core CPU machine: >= 150 env steps/s per process, ~2x with two processes,
env overhead <= 20 % over the raw render. Timings are noisy: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import time

import numpy as np


def _env_worker(args: tuple[str, int, int, list | None]) -> tuple[int, float, list, list]:
    """Run oracle episodes from ``offset`` (actions chosen live), or replay recorded ones."""
    split, steps, offset, replay = args
    import gymnasium as gym

    import tsgm.env  # noqa: F401

    env = gym.make("tsgm/ImageGoalNav-v0", split=split)
    u = env.unwrapped
    poses: list = []
    episodes: list = []
    n = 0
    t0 = time.perf_counter()
    queue = list(replay) if replay is not None else None
    index = offset
    while n < steps and (queue is None or queue):
        if queue is not None:
            index, actions = queue.pop(0)
        env.reset(options={"episode_index": index % len(u.episode_set)})
        ep = u.episode
        # reset renders the goal and the start panoramas: part of the raw render's work too
        poses.append((ep.house_seed, *ep.goal_position, ep.goal_heading, False))
        poses.append((ep.house_seed, *ep.start_position, ep.start_heading, False))
        taken, done = [], False
        while not done and n < steps and (queue is None or len(taken) < len(actions)):
            a = actions[len(taken)] if queue is not None else u.oracle_action()
            _, _, term, trunc, info = env.step(a)
            taken.append(a)
            poses.append((info["house_seed"], *info["agent_position"], info["agent_heading"],
                          True))
            done = term or trunc
            n += 1
        episodes.append((index, taken))
        index += 1
    dt = time.perf_counter() - t0
    env.close()
    return n, dt, poses, episodes


def _raw_worker(args: tuple[list, bool]) -> tuple[int, float]:
    poses, stock = args
    from tsgm.sim.simulator import Simulator

    sim = Simulator()
    if stock:
        return _stock_render(sim, poses)
    sim.load_house(poses[0][0])
    sim.render()
    t0 = time.perf_counter()
    for seed, x, y, heading, _ in poses:
        sim.load_house(seed)  # no-op unless the house changes (as in the env)
        sim.render_at(x, y, heading)
    # rate per env step: goal renders are overhead of the steps' episodes
    return sum(is_step for *_, is_step in poses), time.perf_counter() - t0


def _stock_render(sim, poses) -> tuple[int, float]:
    """The same 12 views through mujoco.Renderer: RGB, depth and segmentation per view."""
    import mujoco

    renderer = None
    t0 = time.perf_counter()
    current = None
    for seed, x, y, heading, _ in poses:
        if seed != current:
            sim.load_house(seed)
            if renderer is not None:
                renderer.close()
            renderer = mujoco.Renderer(sim.model, sim.rig.height, sim.rig.width)
            current = seed
        sim.set_pose(x, y, heading)
        for k in range(sim.rig.num_views):
            renderer.update_scene(sim.data, camera=k)
            renderer.render()
            renderer.enable_depth_rendering()
            renderer.render()
            renderer.disable_depth_rendering()
            renderer.enable_segmentation_rendering()
            renderer.render()
            renderer.disable_segmentation_rendering()
    renderer.close()
    return sum(is_step for *_, is_step in poses), time.perf_counter() - t0


def _interleaved_worker(args: tuple[str, list]) -> tuple[float, float]:
    """Env replay and the raw render of the same poses, alternating episode by episode in one
    process: machine noise hits both alike, so their ratio is the env's overhead."""
    split, episodes = args
    import gymnasium as gym

    import tsgm.env  # noqa: F401
    from tsgm.sim.simulator import Simulator

    env = gym.make("tsgm/ImageGoalNav-v0", split=split)
    u = env.unwrapped
    sim = Simulator()
    t_env = t_raw = 0.0
    steps = 0
    for index, actions in episodes:
        t0 = time.perf_counter()
        env.reset(options={"episode_index": index % len(u.episode_set)})
        ep = u.episode
        # reset renders the goal and the start: both are the raw render's work too
        poses = [(ep.goal_position, ep.goal_heading), (ep.start_position, ep.start_heading)]
        for a in actions:
            _, _, term, trunc, info = env.step(a)
            poses.append((info["agent_position"], info["agent_heading"]))
            if term or trunc:
                break
        t_env += time.perf_counter() - t0
        sim.load_house(ep.house_seed)
        t0 = time.perf_counter()
        for (x, y), heading in poses:
            sim.render_at(x, y, heading)
        t_raw += time.perf_counter() - t0
        steps += len(poses) - 2
    env.close()
    sim.close()
    return steps / t_env, steps / t_raw


def _parallel(fn, jobs: list) -> float:
    """Aggregate rate of jobs run in separate (spawned) processes at the same time."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(len(jobs)) as pool:
        results = pool.map(fn, jobs)
    return sum(n for n, dt, *_ in results) / max(dt for _, dt, *_ in results)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--split", default="test")
    args = p.parse_args()
    ctx = mp.get_context("spawn")
    # every measurement in a fresh spawned process: same start-up state for all rows
    with ctx.Pool(1) as pool:
        n, dt, poses, episodes = pool.apply(_env_worker, ((args.split, args.steps, 0, None),))
    oracle1 = n / dt
    with ctx.Pool(1) as pool:
        n, dt, *_ = pool.apply(_env_worker, ((args.split, args.steps, 0, episodes),))
    env1 = n / dt
    with ctx.Pool(1) as pool:
        n, dt = pool.apply(_raw_worker, ((poses, False),))
    raw1 = n / dt
    stock_poses = poses[: max(200, len(poses) // 5)]
    with ctx.Pool(1) as pool:
        n, dt = pool.apply(_raw_worker, ((stock_poses, True),))
    stock1 = n / dt
    half_eps = len(episodes) // 2
    env2 = _parallel(_env_worker, [(args.split, args.steps, 0, episodes[:half_eps]),
                                   (args.split, args.steps, 0, episodes[half_eps:])])
    oracle2 = _parallel(_env_worker, [(args.split, args.steps // 2, 0, None),
                                      (args.split, args.steps // 2, 1500, None)])
    half = len(poses) // 2
    raw2 = _parallel(_raw_worker, [(poses[:half], False), (poses[half:], False)])
    with ctx.Pool(1) as pool:
        env_i, raw_i = pool.apply(_interleaved_worker, ((args.split, episodes),))

    rows = [
        ("raw panorama render (tsgm PanoramaRenderer), same poses + resets", raw1, raw2),
        ("stock mujoco.Renderer, same 12 views", stock1, math.nan),
        ("env step (RGB-D + detections), oracle actions replayed", env1, env2),
        ("env step + live oracle action (data collection)", oracle1, oracle2),
    ]
    print(f"\n{args.steps} steps of oracle episodes from the {args.split} set, 12 x 64x21 views\n")
    print("| what | 1 process (steps/s) | 2 processes (steps/s) | 2-process scaling |")
    print("| --- | ---: | ---: | ---: |")
    for name, one, two in rows:
        scale = f"{two / one:.2f}x" if np.isfinite(two) else "-"
        two_s = f"{two:.0f}" if np.isfinite(two) else "-"
        print(f"| {name} | {one:.0f} | {two_s} | {scale} |")
    print()
    print(f"env overhead over the raw render, interleaved in one process: "
          f"{raw_i / env_i - 1:+.1%} (env {env_i:.0f} vs raw {raw_i:.0f} steps/s; "
          f"target <= +20%)")
    print(f"(from the separate rows above: {raw1 / env1 - 1:+.1%}; noisier)")
    print(f"low-level path vs stock Renderer: {raw1 / stock1:.2f}x")
    print(f"env steps/s per process: {env1:.0f} (target >= 150); "
          f"two processes: {env2:.0f} = {env2 / env1:.2f}x")
    print(f"oracle's own cost: {1 / oracle1 - 1 / env1:+.2e} s per step")


if __name__ == "__main__":
    main()
