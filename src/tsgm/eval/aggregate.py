"""Mean ± std over evaluation runs (seeds): ``tsgm-evaluate-aggregate <dir> [<dir> ...]``.

A Hydra multirun ``tsgm-evaluate -m seed=0,1,2`` leaves one run directory per seed
(``multirun/evaluate/<date>/<n>/metrics.json``). :func:`aggregate` reads every ``metrics.json``
under the given directories, groups the runs by what was evaluated (agent, checkpoint, episode
set, episodes, detector, deterministic: everything but the seed and how it was run) and writes
``<first dir>/results.md``: the paper's Table 1 / Table 2 with ``mean ± std`` (sample standard
deviation over the runs, in %) per cell, one row per group, and ``aggregate.json``. Runs of the
localisation experiment (``localization=true``) are skipped.

``--across-checkpoints`` leaves the checkpoint out of the grouping: the runs of agents trained
with different seeds (one directory per checkpoint, the same episodes, rules and sampling seed)
give one row, mean ± std over the trainings. Pass one agent's runs per call.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tsgm.eval.evaluate import block_of, tables

__all__ = ["GROUP_KEYS", "aggregate", "load_runs", "main", "mean_std"]

#: config keys that must agree for runs to be aggregated together
GROUP_KEYS = ("agent", "ckpt_path", "episodes", "detector", "deterministic", "max_steps")


def load_runs(dirs: Sequence[str | Path]) -> list[dict[str, Any]]:
    """Every evaluation ``metrics.json`` under ``dirs`` (recursively), sorted by path."""
    runs = []
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise FileNotFoundError(f"aggregate: {d} is not a directory")
        for path in sorted(d.rglob("metrics.json")):
            m = json.loads(path.read_text())
            if "overall" in m and "config" in m:  # an evaluation, not the localisation mode
                runs.append(m | {"path": str(path.parent)})
    return runs


def _num(x: Any) -> float:
    return float(x)  # metrics.json writes NaN as the string "nan"


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean and sample std (ddof 1; 0 for one value) of the finite values, and their count."""
    v = np.asarray([x for x in map(_num, values) if math.isfinite(x)])
    if not len(v):
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, len(v)


def _group_key(run: dict[str, Any], across_checkpoints: bool = False) -> tuple:
    cfg = run["config"]
    keys = [k for k in GROUP_KEYS if not (across_checkpoints and k == "ckpt_path")]
    return (*(cfg.get(k) for k in keys), run["episodes"])


def aggregate(dirs: Sequence[str | Path], out: str | Path | None = None,
              across_checkpoints: bool = False) -> dict[str, Any]:
    """Group the runs under ``dirs``, write ``results.md`` and ``aggregate.json`` into ``out``
    (default: the first directory); returns what aggregate.json holds. ``across_checkpoints``:
    runs of different checkpoints group together (training seeds)."""
    runs = load_runs(dirs)
    if not runs:
        raise FileNotFoundError(f"aggregate: no evaluation metrics.json under "
                                f"{', '.join(map(str, dirs))}")
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault(_group_key(r, across_checkpoints), []).append(r)
    out = Path(out if out is not None else dirs[0])
    if (out / "metrics.json").exists():  # a single run's directory: keep its own results.md
        raise ValueError(f"aggregate: {out} is a run directory; pass its parent, or --out")
    methods, summary = [], []
    for group in groups.values():
        name = group[0].get("name") or group[0]["agent"]
        seeds = [r["config"].get("seed") for r in group]
        checkpoints = [r["config"].get("ckpt_path") for r in group]
        label = (f"{name} ({len(set(checkpoints))} checkpoints, {len(group)} runs)"
                 if across_checkpoints else f"{name} ({len(group)} seeds)")

        def cell(path: tuple[str, ...], metric: str, group: list = group) -> str:
            mean, std, k = mean_std([block_of(r, path)[metric] for r in group])
            return "-" if not k else f"{100 * mean:.1f} ± {100 * std:.1f}"

        methods.append((label, cell))
        blocks = {b: {m: dict(zip(("mean", "std", "runs"),
                                  mean_std([r[b][m] for r in group]), strict=True))
                      for m in ("success", "spl", "soft_spl", "distance_to_goal", "steps")}
                  for b in ("easy", "medium", "hard", "overall")}
        summary.append({"name": name, "seeds": seeds, "checkpoints": checkpoints,
                        "episodes": group[0]["episodes"],
                        "config": {k: group[0]["config"].get(k) for k in GROUP_KEYS},
                        "runs": [r["path"] for r in group], **blocks})
    sets = sorted({str(g[0]["config"].get("episodes")) for g in groups.values()})
    header = (f"# Mean ± std over seeds ({len(runs)} runs; episode set "
              f"{', '.join(sets)})\n\nSuccess / SPL in %, mean ± sample std over the runs of "
              "each row.\n\n")
    out.mkdir(parents=True, exist_ok=True)  # --out may name a new directory
    (out / "results.md").write_text(header + tables(methods))
    result = {"runs": len(runs), "groups": summary}
    from tsgm.utils import write_metrics

    write_metrics(out, result, name="aggregate.json")
    return result


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="tsgm-evaluate-aggregate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dirs", nargs="+", help="run directories (searched recursively)")
    p.add_argument("--out", default=None, help="where results.md goes (default: first dir)")
    p.add_argument("--across-checkpoints", action="store_true",
                   help="group runs of different checkpoints together (training seeds)")
    args = p.parse_args(argv)
    result = aggregate(args.dirs, args.out, args.across_checkpoints)
    out = Path(args.out or args.dirs[0])
    for g in result["groups"]:
        o = g["overall"]
        runs = (f"{len(set(g['checkpoints']))} checkpoints" if args.across_checkpoints
                else f"{len(g['seeds'])} seeds")
        print(f"{g['name']} ({runs}): success "
              f"{100 * o['success']['mean']:.1f} ± {100 * o['success']['std']:.1f} %, SPL "
              f"{100 * o['spl']['mean']:.1f} ± {100 * o['spl']['std']:.1f} %")
    print(f"wrote {out}/results.md")


if __name__ == "__main__":
    main()
