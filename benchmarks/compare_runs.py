"""Compare two runs' metrics.json files field by field, ignoring wall-clock figures and paths.

    python benchmarks/compare_runs.py RUN_A RUN_B

RUN_A / RUN_B are run directories (a pipeline root compares every step's metrics.json, matched
by its path under the root). Prints one row per differing figure and a summary; exits 1 when a
figure other than a timing or a path differs. The configs the runs echo (``config.*``) are
listed apart and do not fail the check (a refactor may add keys with their defaults). Used for
"the same seeds give the same metrics" across a refactor (docs/testing.md, "Behaviour checks").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

# keys whose values are measured wall-clock or name where the run lives, not what it computed
IGNORED = ("second", "elapsed", "per_minute", "fps", "sps", "env_fraction", "time", "date",
           "dir", "path", "ckpt", "checkpoint", "report", "runs", "figures", "run.group",
           "run.name", "resumed_from", "source")


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        return {k: v for key, item in value.items()
                for k, v in flatten(item, f"{prefix}{key}.").items()}
    if isinstance(value, list):
        return {k: v for i, item in enumerate(value)
                for k, v in flatten(item, f"{prefix}{i}.").items()}
    return {prefix[:-1]: value}


def ignored(key: str) -> bool:
    return any(word in key for word in IGNORED)


def compare(a: Path, b: Path) -> tuple[list[tuple[str, str, Any, Any]], int]:
    """(differences that count, number of figures compared) over every metrics.json."""
    files = sorted({p.relative_to(a) for p in a.rglob("metrics.json")}
                   | {p.relative_to(b) for p in b.rglob("metrics.json")})
    out, compared = [], 0
    for rel in files:
        fa = flatten(json.loads((a / rel).read_text())) if (a / rel).exists() else {}
        fb = flatten(json.loads((b / rel).read_text())) if (b / rel).exists() else {}
        for key in sorted(set(fa) | set(fb)):
            if ignored(key):
                continue
            compared += not key.startswith("config.")
            if fa.get(key, "<missing>") != fb.get(key, "<missing>"):
                out.append((str(rel), key, fa.get(key, "<missing>"), fb.get(key, "<missing>")))
    return out, compared


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    args = parser.parse_args()
    diffs, compared = compare(args.a, args.b)
    print("| file | figure | A | B |\n|---|---|---|---|")
    figures = [d for d in diffs if not d[1].startswith("config.")]
    for rel, key, va, vb in figures:
        print(f"| {rel} | {key} | {va} | {vb} |")
    configs = sorted({key for _, key, _, _ in diffs if key.startswith("config.")})
    print(f"\n{compared} figures compared, {len(figures)} differ (timings and paths ignored: "
          f"{', '.join(IGNORED)}); config keys that differ: {', '.join(configs) or 'none'}")
    return 1 if figures else 0


if __name__ == "__main__":
    sys.exit(main())
