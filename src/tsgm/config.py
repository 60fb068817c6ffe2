"""Shared Hydra plumbing for the stages: where the configs live, the run directory.

Every stage follows one pattern (see conf/explore.yaml):

- a root config ``conf/<stage>.yaml`` whose defaults are
  ``[<stage>_schema, _self_, {debug: none}, {preset/<stage>@_global_: ${debug}}]``;
- a typed schema (dataclass) stored in Hydra's ConfigStore as ``<stage>_schema``, so a misspelt
  key or a wrong type fails before anything runs, naming the key;
- ``debug=smoke`` selects ``conf/preset/<stage>/smoke.yaml`` (tiny, CPU, under two minutes);
- the run directory is ``outputs/<stage>/<date>`` (multirun: ``multirun/<stage>/<date>/<n>``),
  and the stage writes its final figures there as ``metrics.json`` (tsgm.utils.write_metrics).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

CONF_DIR = str(Path(__file__).resolve().parents[2] / "conf")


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
