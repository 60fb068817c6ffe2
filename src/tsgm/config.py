"""Shared Hydra plumbing for the stages: where the configs live, the entry-point decorator,
the run directory.

Every stage follows one pattern (see conf/explore.yaml):

- a root config ``conf/<stage>.yaml`` whose defaults are
  ``[<stage>_schema, _self_, {preset: none}, {preset/<stage>@_global_: ${preset}}]``, plus
  ``{debug: none}`` for the Lightning stages (train and both pretraining stages);
- a typed schema (dataclass) stored in Hydra's ConfigStore as ``<stage>_schema``, so a misspelt
  key or a wrong type fails before anything runs, naming the key;
- ``preset=<scale>`` (smoke | cpu | demo | reproduce | gpu | scaling) selects
  ``conf/preset/<stage>/<scale>.yaml``; ``debug=<mode>`` (fdr | overfit | profile) is a
  Lightning debug mode on top of it (``conf/debug/<mode>.yaml``);
- the run directory is ``outputs/<stage>/<date>`` (multirun: ``multirun/<stage>/<date>/<n>``),
  and the stage writes its final figures there as ``metrics.json`` (tsgm.utils.write_metrics).

The configs are package data: ``conf/`` at the top of the checkout is installed as the package
``tsgm.conf`` (pyproject.toml maps it), read through importlib.resources, so a wheel installed
anywhere finds them. Users add their own config directory with ``hydra.searchpath``.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence
from importlib.resources import files
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

CONF_PACKAGE = "tsgm.conf"
#: the configs on disk (the checkout's conf/ under an editable install, site-packages otherwise)
CONF_DIR = str(files(CONF_PACKAGE))

#: the scale presets (conf/preset/<name>.yaml); before issue 18 they were spelt debug=<name>
SCALE_PRESETS = ("none", "smoke", "cpu", "demo", "reproduce", "gpu", "scaling")
#: the debug modes (conf/debug/<name>.yaml), Lightning stages only
DEBUG_MODES = ("none", "fdr", "overfit", "profile")


def check_renamed_overrides(overrides: Sequence[str]) -> None:
    """Fail on the old spelling of a scale preset (``debug=cpu``), naming the new one
    (``preset=cpu``), instead of Hydra's "could not find debug/cpu"."""
    for arg in overrides:
        key, sep, value = arg.lstrip("+~").partition("=")
        if not sep or key != "debug":
            continue
        scales = [v for v in value.split(",") if v in SCALE_PRESETS and v != "none"]
        if scales:
            new = ",".join(scales)
            raise SystemExit(
                f"error: 'debug={value}' is a scale preset, spelt preset={new} since issue 18 "
                f"(debug= now selects a debug mode: {', '.join(DEBUG_MODES[1:])})")


def stage_main(config_name: str) -> Callable[[Callable[[DictConfig], Any]], Callable[..., Any]]:
    """``hydra.main`` over ``conf/<config_name>.yaml`` of the installed package, checking the
    command line for renamed overrides first. Called with a config (tests), it runs on it."""

    def decorate(task: Callable[[DictConfig], Any]) -> Callable[..., Any]:
        app = hydra.main(version_base="1.3", config_path=f"pkg://{CONF_PACKAGE}",
                         config_name=config_name)(task)

        @functools.wraps(task)
        def main(cfg: DictConfig | None = None) -> Any:
            if cfg is not None:
                return task(cfg)
            check_renamed_overrides(sys.argv[1:])
            return app()

        return main

    return decorate


def run_dir() -> Path:
    """The current Hydra run's output directory."""
    return Path(HydraConfig.get().runtime.output_dir)


def plain_config(cfg: DictConfig) -> dict[str, Any]:
    """The config as plain values (enums as names) for metrics.json and loggers, without
    Hydra's own node (present when a config is composed in tests)."""
    if "hydra" in cfg:
        cfg = cfg.copy()
        with open_dict(cfg):
            del cfg["hydra"]
    return OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
