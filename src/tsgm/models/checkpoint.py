"""Agents from checkpoints: building an agent from its model config, reading a ``tsgm-train`` /
``tsgm-finetune`` checkpoint file (checked, errors naming the file and the field), and the agent
it holds. Every stage that plays or continues a saved agent (evaluation, PPO, DAgger collection,
selection, release) loads it here; training writes the checkpoints (tsgm.train.bc)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from tsgm.models.agent import TSGMAgent
from tsgm.models.encoders import CheckpointError  # one error type for unusable checkpoints

__all__ = ["STOP_RULE_KEY", "CheckpointError", "agent_from_checkpoint", "build_agent",
           "load_agent", "model_kwargs", "read_agent_checkpoint", "with_graph_rules"]

#: the stop rule tuned on validation (tsgm.train.selection), stored in a checkpoint under this key
STOP_RULE_KEY = "tsgm_stop_rule"


def model_kwargs(model: DictConfig | dict[str, Any]) -> dict[str, Any]:
    """A ``model`` config node as plain Python values (enums as strings), ``_target_`` included."""
    if isinstance(model, DictConfig):
        return OmegaConf.to_container(model, resolve=True, enum_to_str=True)  # type: ignore
    return dict(model)


def build_agent(model: DictConfig | dict[str, Any],
                graph_encoder_arch: dict[str, Any] | None = None) -> TSGMAgent:
    """The agent of a ``model`` config node (``_target_`` + constructor arguments), through
    ``hydra.utils.instantiate``. ``graph_encoder_arch``: rebuild recorded frozen encoders instead
    of loading them from the configured paths (a saved agent)."""
    kw = model_kwargs(model)
    kw.setdefault("_target_", "tsgm.models.agent.TSGMAgent")
    if graph_encoder_arch is not None:
        kw["graph_encoder_arch"] = graph_encoder_arch
    return hydra.utils.instantiate(kw, _convert_="all")


def read_agent_checkpoint(path: str | Path, source: str | Path | None = None,
                          map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The dict of a ``tsgm-train`` / ``tsgm-finetune`` checkpoint file, checked: readable, with
    ``hyper_parameters`` and ``state_dict``. ``source`` names it in errors (default: the path;
    e.g. ``bc_checkpoint=<path>``)."""
    path = Path(path)
    source = path if source is None else source
    if not path.is_file():
        raise FileNotFoundError(f"{source}: no checkpoint there")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises pickle, zip and runtime errors for a bad file
        raise CheckpointError(f"{source}: not a readable checkpoint "
                              f"({type(e).__name__}: {e})") from None
    missing = [k for k in ("hyper_parameters", "state_dict")
               if not isinstance(ckpt, Mapping) or k not in ckpt]
    if missing:
        raise CheckpointError(f"{source}: not a tsgm-train / tsgm-finetune checkpoint "
                              f"(no {' or '.join(missing)} field)")
    return ckpt


def load_agent(path: str | Path, map_location: str | torch.device = "cpu") -> TSGMAgent:
    """The agent of a ``tsgm-train`` checkpoint, in eval mode (no data, no Lightning needed;
    the frozen encoders' weights and the fitted descriptor are inside the checkpoint)."""
    ckpt = read_agent_checkpoint(path, map_location=map_location)
    return agent_from_checkpoint(ckpt, path).to(map_location).eval()


def with_graph_rules(ckpt: Mapping[str, Any], rules: Mapping[str, Any],
                     source: str | Path = "checkpoint") -> dict[str, Any]:
    """``ckpt`` with graph rules (:class:`~tsgm.memory.graph.GraphConfig` fields, e.g.
    ``{"co_threshold": 0.5}``) over the ones its agent was trained with: a test-time change of
    how the memory is built, the weights untouched (none of them depends on a rule). Unknown
    names, bad values and an agent without a graph memory are refused, naming ``source``."""
    from dataclasses import fields

    from tsgm.memory.graph import GraphConfig

    if not rules:
        return dict(ckpt)
    hp = ckpt["hyper_parameters"]
    model = model_kwargs(hp.get("model", {}))
    memory = dict(model.get("memory") or {})
    if memory.get("type", "graph") != "graph":
        raise ValueError(f"graph_rules={dict(rules)}: the agent of {source} has no graph memory "
                         f"(model.memory.type={memory.get('type')!r})")
    unknown = GraphConfig.unknown_rules(rules)
    if unknown:
        raise ValueError(f"graph_rules: unknown rule(s) {unknown}; the rules are "
                         f"{', '.join(sorted(f.name for f in fields(GraphConfig)))}")
    memory.update(rules)
    GraphConfig.from_node(memory)  # the rules' own checks, before any episode runs
    return {**ckpt, "hyper_parameters": {**hp, "model": {**model, "memory": memory}}}


def agent_from_checkpoint(ckpt: Mapping[str, Any], source: str | Path = "checkpoint"
                          ) -> TSGMAgent:
    """The agent of a checkpoint dict (:func:`read_agent_checkpoint`): its recorded model
    config and frozen-encoder architecture, its ``agent.*`` weights. ``source`` names the file
    in errors."""
    hp = ckpt["hyper_parameters"]
    if "model" not in hp:
        raise CheckpointError(f"{source}: hyper_parameters.model missing (no model config)")
    agent = build_agent(hp["model"], hp.get("graph_encoder_arch"))
    try:
        agent.load_state_dict({k[len("agent."):]: v for k, v in ckpt["state_dict"].items()
                               if k.startswith("agent.")})
    except RuntimeError as e:
        detail = str(e).strip().splitlines()
        raise CheckpointError(
            f"{source}: state_dict does not fit the model that hyper_parameters.model describes "
            f"(written by another code version?): {' '.join(d.strip() for d in detail[:3])}"
        ) from None
    return agent
