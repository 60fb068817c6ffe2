"""Mutation check, run by hand: ``.venv/bin/python tests/mutations.py [name ...]``.

Each mutation is a wrong objective or a wrong metric written into a copy of the checkout
(``git ls-files``: the working tree, uncommitted changes included); the fast tests named for it
run against the copy (``PYTHONPATH`` puts the copy's ``src`` first) and must fail. Prints one
row per mutation (caught or not, the first failing test, seconds) and exits 1 if any survived.
docs/testing.md lists the mutations with the tests that catch them.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str  #: file, relative to the checkout
    old: str  #: text replaced (must occur exactly once)
    new: str
    tests: tuple[str, ...]  #: what must fail


MUTATIONS = (
    Mutation("ppo-policy-sign", "src/tsgm/rl/losses.py",
             "    return -torch.min(unclipped, clipped).mean()",
             "    return torch.min(unclipped, clipped).mean()",
             ("tests/test_objectives.py",)),
    Mutation("ppo-no-clip", "src/tsgm/rl/losses.py",
             "    clipped = ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef) * advantages",
             "    clipped = ratio * advantages",
             ("tests/test_objectives.py",)),
    Mutation("ppo-entropy-sign", "src/tsgm/rl/losses.py",
             "    loss = policy + vf_coef * value - ent_coef * entropy + aux_coef * aux",
             "    loss = policy + vf_coef * value + ent_coef * entropy + aux_coef * aux",
             ("tests/test_objectives.py",)),
    Mutation("ppo-value-clip-min", "src/tsgm/rl/losses.py",
             "    return 0.5 * torch.max(error, (clipped - returns) ** 2).mean()",
             "    return 0.5 * torch.min(error, (clipped - returns) ** 2).mean()",
             ("tests/test_objectives.py",)),
    Mutation("gae-bootstrap-across-ends", "src/tsgm/rl/storage.py",
             "        delta = rewards[t] + gamma * nxt * nonterminal - values[t]",
             "        delta = rewards[t] + gamma * nxt - values[t]",
             ("tests/test_objectives.py", "tests/test_finetune.py")),
    Mutation("bc-progress-unmasked", "src/tsgm/train/bc.py",
             '    progress = (torch.where(real, out.progress.float() - batch["progress"], 0.0) '
             '** 2).sum() / n',
             '    progress = ((out.progress.float() - batch["progress"]) ** 2).mean()',
             ("tests/test_objectives.py", "tests/test_bc.py")),
    Mutation("bc-action-unmasked", "src/tsgm/train/bc.py",
             '    target = batch["action"].masked_fill(~real, IGNORE_ACTION)',
             '    target = batch["action"]',
             ("tests/test_objectives.py",)),
    Mutation("soft-spl-no-efficiency", "src/tsgm/env/measures.py",
             "    return progress * efficiency(shortest, path_length)",
             "    return progress",
             ("tests/test_env_measures.py", "tests/test_env.py")),
    Mutation("spl-no-max", "src/tsgm/env/measures.py",
             "    longest = max(path_length, shortest)",
             "    longest = path_length",
             ("tests/test_env_measures.py",)),
    Mutation("success-euclidean-plus-0.5", "src/tsgm/env/nav_env.py",
             "            self._success = stop_succeeds(self._distance, self.success_distance)",
             "            self._success = bool(np.hypot(*(self.position - np.asarray("
             "self.episode.goal_position))) <= self.success_distance + 0.5)",
             ("tests/test_env_measures.py", "tests/test_env.py")),
    Mutation("success-euclidean", "src/tsgm/env/nav_env.py",
             "            self._success = stop_succeeds(self._distance, self.success_distance)",
             "            self._success = bool(np.hypot(*(self.position - np.asarray("
             "self.episode.goal_position))) <= self.success_distance)",
             ("tests/test_env_measures.py",)),
    Mutation("table2-ignores-path-type", "src/tsgm/eval/evaluate.py",
             '    out["path_type"] = {t: {d: block(r for r in rows if r["difficulty"] == d\n'
             '                                     and r["path_type"] == t)',
             '    out["path_type"] = {t: {d: block(r for r in rows if r["difficulty"] == d)',
             ("tests/test_tables.py", "tests/test_evaluate.py", "tests/test_report.py")),
    Mutation("aggregate-population-std", "src/tsgm/eval/aggregate.py",
             "float(v.std(ddof=1))", "float(v.std(ddof=0))",
             ("tests/test_tables.py",)),
    # the data that teaches recovery (issue 14)
    Mutation("slide-only-along-x", "src/tsgm/sim/motion.py",
             "    for component in (np.array([rest[0], 0.0]), np.array([0.0, rest[1]])):",
             "    for component in (np.array([rest[0], 0.0]),):",
             ("tests/test_motion.py", "tests/test_env_measures.py")),
    Mutation("prev-action-is-the-label", "src/tsgm/data/dataset.py",
             '        executed = data["executed"].astype(np.int64)',
             '        executed = data["action"].astype(np.int64)',
             ("tests/test_shards.py", "tests/test_collect_drivers.py")),
    Mutation("mirror-keeps-turns", "src/tsgm/data/dataset.py",
             "_TURN_SWAP = np.array([0, 1, 3, 2])",
             "_TURN_SWAP = np.array([0, 1, 2, 3])",
             ("tests/test_shards.py",)),
    Mutation("dart-labels-are-executed", "src/tsgm/data/collect.py",
             '        rows["action"].append(label)',
             '        rows["action"].append(executed)',
             ("tests/test_collect_drivers.py",)),
    Mutation("validation-inside-training-houses", "src/tsgm/data/dataset.py",
             '            episode_filter=lambda m: m["house_seed"] not in held,',
             '            episode_filter=lambda m: True,',
             ("tests/test_shards.py", "tests/test_bc.py")),
    Mutation("chain-forgets-memory", "src/tsgm/data/dataset.py",
             '        out["continues"] = torch.tensor(start > 0 or chained)',
             '        out["continues"] = torch.tensor(start > 0)',
             ("tests/test_multigoal.py",)),
    Mutation("stale-goal-kept", "src/tsgm/models/agent.py",
             "            elif stale is not None and stale.numel():  # only the lanes that got a",
             "            elif False:  # only the lanes that got a",
             ("tests/test_shared_backbone.py",)),
    Mutation("any-object-checkpoint-accepted", "src/tsgm/models/encoders.py",
             "    if recorded and sha256_file(obj) == recorded:",
             "    if True:",
             ("tests/test_shared_backbone.py",)),
    # issue 16: goal-relative labels, the node-age cue, selection by success, the paper reward
    Mutation("direction-bins-clockwise", "src/tsgm/data/dataset.py",
             "    rel = np.arctan2(d[:, 1], d[:, 0]) - np.asarray(heading, np.float64)",
             "    rel = np.asarray(heading, np.float64) - np.arctan2(d[:, 1], d[:, 0])",
             ("tests/test_goal_relative.py", "tests/test_shards.py")),
    Mutation("mirror-keeps-direction-bins", "src/tsgm/data/dataset.py",
             "    return np.where(b >= 0, np.mod(-b, bins), b)",
             "    return b",
             ("tests/test_goal_relative.py", "tests/test_shards.py")),
    Mutation("current-node-aged", "src/tsgm/models/agent.py",
             "    return torch.where(current, torch.zeros_like(bucket), bucket)",
             "    return bucket",
             ("tests/test_goal_relative.py",)),
    Mutation("selection-keeps-the-latest", "src/tsgm/train/selection.py",
             "    if b is None:\n        return True\n    return ((a",
             "    if b is None or True:\n        return True\n    return ((a",
             ("tests/test_goal_relative.py", "tests/test_bc.py::"
              "test_selection_by_success_keeps_the_best_evaluated_checkpoint")),
    Mutation("paper-reward-unclipped", "src/tsgm/env/nav_env.py",
             "            progress = PAPER_PROGRESS_SCALE * max(progress, 0.0)",
             "            progress = PAPER_PROGRESS_SCALE * progress",
             ("tests/test_env.py",)),
)


def copy_checkout(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def run(m: Mutation, copy: Path) -> tuple[bool, str, float]:
    path = copy / m.path
    original = path.read_text()
    if original.count(m.old) != 1:
        raise SystemExit(f"{m.name}: the text to mutate occurs {original.count(m.old)} times "
                         f"in {m.path} (expected once): update tests/mutations.py")
    path.write_text(original.replace(m.old, m.new))
    env = dict(os.environ, PYTHONPATH=str(copy / "src"))
    t0 = time.perf_counter()
    try:
        res = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-m", "not slow",
                              "-p", "no:cacheprovider", *m.tests], cwd=copy, env=env,
                             capture_output=True, text=True)
    finally:
        path.write_text(original)
    failed = re.findall(r"^FAILED (\S+)", res.stdout, flags=re.M)
    return res.returncode != 0, failed[0] if failed else res.stdout.strip()[-200:], \
        time.perf_counter() - t0


def main(names: list[str]) -> int:
    chosen = [m for m in MUTATIONS if not names or m.name in names]
    rows, survived = [], 0
    with tempfile.TemporaryDirectory(prefix="tsgm-mutations-") as tmp:
        copy = Path(tmp)
        copy_checkout(copy)
        for m in chosen:
            caught, test, seconds = run(m, copy)
            survived += not caught
            rows.append((m.name, "caught" if caught else "SURVIVED", test, seconds))
            print(f"{m.name}: {rows[-1][1]} ({test}, {seconds:.0f} s)", flush=True)
    print("\n| mutation | result | first failing test | s |\n| --- | --- | --- | ---: |")
    for name, result, test, seconds in rows:
        print(f"| {name} | {result} | `{test}` | {seconds:.0f} |")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
