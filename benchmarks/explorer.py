"""The exploring expert against the shortest-path oracle, on a committed episode set.

    .venv/bin/python benchmarks/explorer.py [--episodes val] [--max-steps 500] [--view-radius 3]
        [--goal-view-radius 3] [--budget 200]

Both experts drive the simulator's geometry (:func:`tsgm.sim.oracle.rollout_oracle`, no
rendering) from each episode's start; the table gives success (STOP within 1 m), SPL, steps,
the share of episodes the explorer ended by falling back to the oracle before the goal was in
sight (nothing left to search, or no way to a frontier), and milliseconds a step. The
explorer's success and SPL bound what imitating it can reach, as the oracle's (100 %, ~1.0)
bound the paper's data. Random and blind agents: ``tsgm-evaluate agent=random|blind``.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from tsgm.env.episodes import load_episode_set, resolve_episode_file
from tsgm.sim.explorer import GOAL_VIEW_RADIUS, VIEW_RADIUS, ExplorerExpert
from tsgm.sim.house import generate_house
from tsgm.sim.oracle import ShortestPathFollower, rollout_oracle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", default="val")
    ap.add_argument("--max-episodes", type=int, default=None)
    ap.add_argument("--max-steps", type=int, default=500)
    ap.add_argument("--view-radius", type=float, default=VIEW_RADIUS)
    ap.add_argument("--goal-view-radius", type=float, default=GOAL_VIEW_RADIUS)
    ap.add_argument("--budget", type=int, default=200,
                    help="also report success within this many steps (the CPU evaluations')")
    a = ap.parse_args()
    eps = list(load_episode_set(resolve_episode_file(a.episodes)))[:a.max_episodes]
    houses: dict[int, object] = {}
    rows: dict[tuple[str, str], list[tuple[float, float, int]]] = defaultdict(list)
    fallbacks = 0
    seconds = {"oracle": 0.0, "explorer": 0.0}
    steps = {"oracle": 0, "explorer": 0}
    for ep in eps:
        if ep.house_seed not in houses:
            houses[ep.house_seed] = generate_house(ep.house_seed).navgrid
        grid = houses[ep.house_seed]
        field = grid.geodesic_field(ep.goal_position)
        for name in ("oracle", "explorer"):
            expert = None
            if name == "explorer":
                expert = ExplorerExpert(grid, ShortestPathFollower(grid, field),
                                        view_radius=a.view_radius,
                                        goal_view_radius=a.goal_view_radius)
            t0 = time.perf_counter()
            r = rollout_oracle(grid, field, ep.start_position, ep.start_heading, a.max_steps,
                               expert=expert)
            seconds[name] += time.perf_counter() - t0
            steps[name] += r.num_steps
            if expert is not None and expert.fallbacks:
                fallbacks += 1
            for key in (ep.difficulty, "overall"):
                rows[(name, key)].append((float(r.success), r.spl, r.num_steps,
                                          float(r.success and r.num_steps <= a.budget)))
    print(f"{len(eps)} episodes of {a.episodes}, max_steps {a.max_steps}, view radius "
          f"{a.view_radius} m, goal in sight within {a.goal_view_radius} m\n")
    print("| expert | " + " | ".join(f"{k} S / SPL / steps" for k in
                                     ("easy", "medium", "hard", "overall"))
          + f" | S within {a.budget} steps | ms / step |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in ("oracle", "explorer"):
        cells = []
        for key in ("easy", "medium", "hard", "overall"):
            v = np.array(rows[(name, key)]) if rows[(name, key)] else np.zeros((0, 4))
            cells.append("-" if not len(v) else
                         f"{100 * v[:, 0].mean():.1f} / {100 * v[:, 1].mean():.1f} / "
                         f"{v[:, 2].mean():.0f}")
        ms = 1000 * seconds[name] / max(steps[name], 1)
        within = 100 * np.array(rows[(name, "overall")])[:, 3].mean()
        print(f"| {name} | " + " | ".join(cells) + f" | {within:.1f} | {ms:.2f} |")
    print(f"\nexplorer episodes that fell back to the oracle before the goal was in sight: "
          f"{fallbacks} of {len(eps)}")


if __name__ == "__main__":
    main()
