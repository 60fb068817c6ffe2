"""``tsgm-episodes``: generate and inspect fixed episode sets.

tsgm-episodes generate --split test --per-difficulty 1007 --out data/episodes/test.json
tsgm-episodes subset data/episodes/test.json --per-difficulty 10 --name test_mini
tsgm-episodes inspect test_mini
tsgm-episodes generate-all      # the committed sets in data/episodes/ (--only NAME ...)
tsgm-episodes generate --split val --per-difficulty 30 --aliasing high --out my_alias.json
tsgm-episodes generate --split val --per-difficulty 30 --aliasing high --difficulties hard \
    --twin-rooms --out my_loop.json   # from a room to its look-alike twin
tsgm-episodes check test        # geodesics re-derived, and the oracle run on every episode
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from tsgm.env.episodes import (
    EPISODES_DIR,
    generate_episode_set,
    load_episode_set,
    resolve_episode_file,
)
from tsgm.sim.house import ALIASING, generate_house
from tsgm.sim.splits import split_seeds

# The committed sets: (name, split, episodes per difficulty, sampling seed, house aliasing,
# difficulties, twin rooms); minis are subsets. The *_alias sets are the same splits' houses
# built with aliasing=high (look-alike room shells, objects the only cue: issue 17,
# docs/environment.md); the *_alias_loop sets run from a room to its look-alike twin (hard:
# twins are seldom nearer than 5 m), played there and back by the localisation protocol.
ALL = ("easy", "medium", "hard")
COMMITTED_SETS = [("test", "test", 1007, 0, "none", ALL, False),
                  ("val", "val", 100, 1, "none", ALL, False),
                  ("test_alias", "test", 100, 2, "high", ALL, False),
                  ("val_alias", "val", 30, 3, "high", ALL, False),
                  ("test_alias_loop", "test", 100, 4, "high", ("hard",), True),
                  ("val_alias_loop", "val", 30, 5, "high", ("hard",), True)]
# test_300: a balanced 300-episode test subset, the size of val, for evaluations between the
# 30-episode mini and the full 3,021-episode test set.
COMMITTED_MINIS = [("test_mini", "test", 10), ("val_mini", "val", 10), ("test_300", "test", 100)]


def _generate(split: str, per_difficulty: int, seed: int, name: str, out: Path,
              aliasing: str = "none", difficulties: tuple[str, ...] = ALL,
              twin_rooms: bool = False) -> None:
    t0 = time.perf_counter()
    houses = [generate_house(s, aliasing=aliasing) for s in split_seeds(split)]
    eps = generate_episode_set(houses, per_difficulty, seed=seed, name=name, split=split,
                               difficulties=difficulties, twin_rooms=twin_rooms)
    eps.save(out)
    print(f"{out}: {len(eps)} episodes in {time.perf_counter() - t0:.1f} s")
    print(json.dumps(eps.summary(), indent=2))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tsgm-episodes",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="sample a new episode set over a split's houses")
    g.add_argument("--split", required=True)
    g.add_argument("--per-difficulty", type=int, required=True)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--name", default=None)
    g.add_argument("--out", type=Path, required=True)
    g.add_argument("--aliasing", choices=ALIASING, default="none",
                   help="the houses' perceptual aliasing (tsgm.sim.house.generate_house)")
    g.add_argument("--difficulties", nargs="+", choices=ALL, default=list(ALL))
    g.add_argument("--twin-rooms", action="store_true",
                   help="start in a room, goal in another room of its type (loop sets)")
    s = sub.add_parser("subset", help="first N per difficulty, round-robin over houses")
    s.add_argument("source")
    s.add_argument("--per-difficulty", type=int, required=True)
    s.add_argument("--name", required=True)
    s.add_argument("--out", type=Path, default=None)
    i = sub.add_parser("inspect", help="counts per difficulty / path type / house")
    i.add_argument("source")
    ga = sub.add_parser("generate-all", help="regenerate the committed sets in data/episodes/")
    ga.add_argument("--only", nargs="*", help="just these sets (names)")
    c = sub.add_parser("check", help="re-derive every geodesic and run the oracle on every "
                       "episode (no rendering)")
    c.add_argument("source")
    c.add_argument("--no-sliding", action="store_true", help="blocked moves stay put")
    c.add_argument("--max-steps", type=int, default=500)
    args = p.parse_args(argv)

    if args.cmd == "generate":
        _generate(args.split, args.per_difficulty, args.seed, args.name or args.split, args.out,
                  args.aliasing, tuple(args.difficulties), args.twin_rooms)
    elif args.cmd == "subset":
        src = load_episode_set(resolve_episode_file(args.source))
        sub_set = src.subset(args.per_difficulty, args.name)
        out = args.out or EPISODES_DIR / f"{args.name}.json"
        sub_set.save(out)
        print(f"{out}: {len(sub_set)} episodes")
    elif args.cmd == "inspect":
        eps = load_episode_set(resolve_episode_file(args.source))
        print(json.dumps(eps.summary(), indent=2))
    elif args.cmd == "generate-all":
        only = set(args.only or [])
        for name, split, n, seed, aliasing, difficulties, twins in COMMITTED_SETS:
            if not only or name in only:
                _generate(split, n, seed, name, EPISODES_DIR / f"{name}.json", aliasing,
                          difficulties, twins)
        for name, source, n in COMMITTED_MINIS:
            if only and name not in only:
                continue
            sub_set = load_episode_set(EPISODES_DIR / f"{source}.json").subset(n, name)
            sub_set.save(EPISODES_DIR / f"{name}.json")
            print(f"{name}: {len(sub_set)} episodes")
    elif args.cmd == "check":
        report = check_episode_set(args.source, sliding=not args.no_sliding,
                                   max_steps=args.max_steps)
        print(json.dumps(report, indent=2))
        ok = report["geodesic_mismatches"] == 0 and report["oracle_success"] == 1.0
        return 0 if ok else 1
    return 0


def check_episode_set(source: str, sliding: bool = True, max_steps: int = 500,
                      tolerance: float = 1e-3) -> dict:
    """Every episode of a set against the code as it is now: start and goal navigable, the
    stored geodesic distance equal to a fresh field's (to ``tolerance`` m), and the oracle's
    rollout under the chosen motion (success, SPL, collisions; no rendering)."""
    from tsgm.env.episodes import check_episode_in_house
    from tsgm.sim.oracle import rollout_oracle

    eps = load_episode_set(resolve_episode_file(source))
    t0 = time.perf_counter()
    houses: dict = {}
    mismatches: list[str] = []
    success, spl, collisions, steps = [], [], [], []
    by_difficulty: dict[str, list[float]] = {}
    for e in eps:
        if e.house_seed not in houses:
            houses[e.house_seed] = eps.house(e.house_seed)
        house = houses[e.house_seed]
        check_episode_in_house(e, house)
        field = house.navgrid.geodesic_field(np.asarray(e.goal_position))
        d = float(field.distance(np.asarray(e.start_position)))
        if abs(d - e.geodesic_distance) > tolerance:
            mismatches.append(f"{e.episode_id}: stored {e.geodesic_distance:.4f}, now {d:.4f}")
        res = rollout_oracle(house.navgrid, field, e.start_position, e.start_heading,
                             max_steps=max_steps, sliding=sliding)
        success.append(res.success)
        spl.append(res.spl)
        collisions.append(int(res.collided.sum()))
        steps.append(res.num_steps)
        by_difficulty.setdefault(e.difficulty, []).append(res.spl)
    return {
        "set": eps.name,
        "episodes": len(eps),
        "sliding": sliding,
        "geodesic_mismatches": len(mismatches),
        "first_mismatches": mismatches[:5],
        "oracle_success": float(np.mean(success)),
        "oracle_spl": float(np.mean(spl)),
        "oracle_spl_by_difficulty": {k: float(np.mean(v)) for k, v in by_difficulty.items()},
        "oracle_collisions": int(np.sum(collisions)),
        "mean_steps": float(np.mean(steps)),
        "seconds": round(time.perf_counter() - t0, 1),
    }


if __name__ == "__main__":
    sys.exit(main())
