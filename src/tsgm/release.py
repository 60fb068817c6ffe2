"""Released agent weights: ``data/checkpoints/<name>.ckpt`` and ``manifest.json``.

``tsgm-release <ckpt> --name tsgm --command "<how it was trained>"`` writes a *weights-only*
copy of a ``tsgm-train`` (or ``tsgm-finetune``) checkpoint: the agent's ``state_dict`` (the
frozen encoders and the fitted descriptor included), its model config and frozen-encoder
architecture, and the stop rule its selection tuned, without optimizer, loop or lane state.
It loads with ``torch.load(weights_only=True)``, and ``tsgm-evaluate agent=checkpoint
ckpt_path=data/checkpoints/<name>.ckpt`` plays it without training anything.

The manifest records per file: its sha256 and size, the command and the git commit it came
from, the source checkpoint, the training run's figures, and a **replay record**: success and
SPL on the first ``replay_episodes`` (6) of ``test_mini``, sampled actions, seed 0, 200 steps
at most (the rule the checkpoint carries). ``tests/test_release.py`` checks the hashes (fast)
and replays the record (slow); the figures on the full sets are in ``docs/imitation.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tsgm.data.shards import sha256_file
from tsgm.utils import read_json

__all__ = ["MANIFEST", "RELEASE_DIR", "REPLAY", "export_checkpoint", "export_encoders", "main",
           "parse_stop_rules", "read_manifest", "replay", "stored_rules"]

RELEASE_DIR = Path(__file__).resolve().parents[2] / "data" / "checkpoints"
MANIFEST = "manifest.json"
#: how the replay record is played (tsgm-evaluate's keys)
REPLAY: dict[str, Any] = {"episodes": "test_mini", "indices": list(range(6)), "seed": 0,
                          "deterministic": False, "max_steps": 200, "num_envs": 2}
MAX_TOTAL_BYTES = 50 * 2**20  # every released file together


def read_manifest(root: str | Path = RELEASE_DIR) -> dict[str, Any]:
    """The manifest (``{"format_version": 1, "checkpoints": {name: entry}}``); errors name the
    file."""
    path = Path(root) / MANIFEST
    return read_json(path, f"{path}: no release manifest")


def stored_rules(ckpt: dict[str, Any]) -> dict[str, float | None]:
    """The stop rules a checkpoint carries (``stop_threshold`` and :data:`STOP_RULES`; None:
    off), as ``tsgm-evaluate`` plays them by default (``tuned_stop``)."""
    from tsgm.eval.evaluate import STOP_RULES
    from tsgm.models.checkpoint import STOP_RULE_KEY

    stored = ckpt.get(STOP_RULE_KEY) or {}
    return {k: stored.get(k) for k in ("stop_threshold", *STOP_RULES)}


def replay(path: str | Path, stop_threshold: float | None = None) -> dict[str, Any]:
    """Success and SPL of the checkpoint at ``path`` on the replay episodes (:data:`REPLAY`),
    with the stop rules it carries (``stop_threshold`` given: that one instead of its own)."""
    from tsgm.eval.evaluate import evaluate_in_memory
    from tsgm.models.checkpoint import agent_from_checkpoint, read_agent_checkpoint

    ckpt = read_agent_checkpoint(path)
    rules = stored_rules(ckpt)
    if stop_threshold is not None:
        rules["stop_threshold"] = stop_threshold
    agent = agent_from_checkpoint(ckpt, path).eval()
    rows = evaluate_in_memory(agent, **rules, **REPLAY)
    return {"episodes": len(rows), "success": float(np.mean([r["success"] for r in rows])),
            "spl": float(np.mean([r["spl"] for r in rows])),
            "distance_to_goal": float(np.mean([r["distance_to_goal"] for r in rows])),
            **{k: v for k, v in rules.items() if v is not None or k == "stop_threshold"}}


def _commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def parse_stop_rules(items: Sequence[str]) -> dict[str, float]:
    """``["goal_similarity_gate=0.5", ...]`` -> ``{name: value}``; a name outside
    ``stop_threshold`` and :data:`~tsgm.eval.evaluate.STOP_RULES`, or a value out of its range,
    is refused by name."""
    from tsgm.eval.evaluate import RULE_RANGES, rule_out_of_range

    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in RULE_RANGES:
            raise ValueError(f"--stop-rule {item!r}: give NAME=VALUE with NAME one of "
                             f"{', '.join(RULE_RANGES)}")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"--stop-rule {item!r}: {value!r} is not a number") from None
        bounds = rule_out_of_range(name, v)
        if bounds:
            raise ValueError(f"--stop-rule {item!r}: {name} must lie in {bounds}")
        out[name] = v
    return out


def export_checkpoint(source: str | Path, name: str, command: str, root: str | Path = RELEASE_DIR,
                      notes: str | None = None,
                      stop_rules: dict[str, float] | None = None) -> dict[str, Any]:
    """Write ``<root>/<name>.ckpt`` (weights only) from ``source`` and its manifest entry;
    returns the entry. The run's ``metrics.json`` beside ``source``'s ``checkpoints/`` folder
    contributes its figures (``val``/``best_*``) when present. ``stop_rules`` (e.g.
    ``{"goal_similarity_gate": 0.5}``, chosen on validation) are stored over the rule the
    checkpoint carries, so ``tsgm-evaluate`` and the replay play them by default."""
    from tsgm.models.checkpoint import STOP_RULE_KEY, read_agent_checkpoint

    source = Path(source)
    ckpt = read_agent_checkpoint(source)
    agent_weights = {k: v for k, v in ckpt["state_dict"].items() if k.startswith("agent.")}
    if not agent_weights:
        raise ValueError(f"{source}: no agent.* weights in state_dict")
    out = {"hyper_parameters": ckpt["hyper_parameters"], "state_dict": agent_weights}
    if ckpt.get(STOP_RULE_KEY):
        out[STOP_RULE_KEY] = ckpt[STOP_RULE_KEY]
    if stop_rules:
        from tsgm.eval.evaluate import check_rules_fit
        from tsgm.models.checkpoint import agent_from_checkpoint

        check_rules_fit(agent_from_checkpoint(ckpt, source), stop_rules, source)
        out[STOP_RULE_KEY] = {"stop_threshold": None, **out.get(STOP_RULE_KEY, {}),
                              **stop_rules, "set_by": "tsgm-release --stop-rule"}
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    dst = root / f"{name}.ckpt"
    tmp = dst.with_suffix(".tmp")
    torch.save(out, tmp)
    tmp.replace(dst)
    run_metrics: dict[str, Any] = {}
    metrics_file = source.parent.parent / "metrics.json"
    if metrics_file.is_file():
        m = json.loads(metrics_file.read_text())
        run_metrics = {k: m.get(k) for k in ("steps", "train_episodes", "best_success",
                                             "best_spl", "best_step")}
        val = m.get("val") or {}
        run_metrics["val_action_accuracy"] = val.get("action_accuracy")
        run_metrics["val_inflection_accuracy"] = val.get("inflection_accuracy")
    entry = {"file": dst.name, "sha256": sha256_file(dst), "bytes": dst.stat().st_size,
             "command": command, "commit": _commit(), "source": str(source),
             "training": run_metrics, "replay": {**{k: v for k, v in REPLAY.items()
                                                     if k != "indices"},
                                                 "indices": REPLAY["indices"],
                                                 **replay(dst)},
             "notes": notes}
    try:
        manifest = read_manifest(root)
    except FileNotFoundError:
        manifest = {"format_version": 1, "checkpoints": {}}
    manifest["checkpoints"][name] = entry
    total = sum(e["bytes"] for e in manifest["checkpoints"].values())
    if total > MAX_TOTAL_BYTES:
        raise ValueError(f"released checkpoints would total {total / 2**20:.1f} MB, over the "
                         f"{MAX_TOTAL_BYTES / 2**20:.0f} MB budget")
    (root / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return entry


def export_encoders(source: str | Path, out: str | Path) -> Path:
    """Write the frozen graph encoders inside the agent checkpoint ``source`` (a training or a
    released one) as an encoder checkpoint at ``out``, the format ``tsgm-pretrain-image``
    writes: a new agent trains on them with ``model.memory.image_checkpoint=<out>`` and the
    thresholds recorded in its meta, without pretraining again. Only the shared backbone and
    trained separate encoders can be exported (descriptors are fitted per run)."""
    from tsgm.models.checkpoint import agent_from_checkpoint, read_agent_checkpoint
    from tsgm.models.encoders import save_encoder

    ckpt = read_agent_checkpoint(source)
    encoders = agent_from_checkpoint(ckpt, source).graph_encoders
    shared = None if encoders is None else encoders.shared
    if shared is None:
        raise ValueError(f"{source}: the agent's graph encoders are not one shared backbone "
                         f"(architecture {None if encoders is None else encoders.arch}); only a "
                         "shared-backbone agent's encoders export to one file")
    memory = ckpt["hyper_parameters"]["model"].get("memory", {})
    meta = {"exported_from": str(source), "tau_i": memory.get("image_threshold"),
            "tau_o": memory.get("object_threshold"),
            "original_path": encoders.arch["shared"].get("path")}
    return save_encoder(shared, out, meta)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="tsgm-release", description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", help="a tsgm-train / tsgm-finetune checkpoint")
    ap.add_argument("--name", help="released as data/checkpoints/<name>.ckpt")
    ap.add_argument("--command", help="the command that trained it")
    ap.add_argument("--notes", default=None)
    ap.add_argument("--stop-rule", action="append", default=[], metavar="NAME=VALUE",
                    help="a stop rule stored with the weights and played by default, e.g. "
                         "goal_similarity_gate=0.5 (repeatable; tsgm-evaluate's names)")
    ap.add_argument("--root", default=str(RELEASE_DIR))
    ap.add_argument("--encoders-out", default=None, metavar="PATH",
                    help="only write the checkpoint's frozen graph encoders to PATH (an encoder "
                         "checkpoint for model.memory.image_checkpoint)")
    a = ap.parse_args(argv)
    if a.encoders_out:
        print(f"wrote the graph encoders to {export_encoders(a.checkpoint, a.encoders_out)}")
        return
    if not (a.name and a.command):
        ap.error("--name and --command are required to release an agent checkpoint")
    try:
        rules = parse_stop_rules(a.stop_rule)
    except ValueError as e:
        ap.error(str(e))
    entry = export_checkpoint(a.checkpoint, a.name, a.command, a.root, a.notes, rules)
    r = entry["replay"]
    print(f"released {a.name}: {entry['bytes'] / 2**20:.1f} MB, sha256 {entry['sha256'][:12]}, "
          f"replay on {r['episodes']} test_mini episodes: success {100 * r['success']:.1f} %, "
          f"SPL {100 * r['spl']:.1f} %")


if __name__ == "__main__":
    main()
