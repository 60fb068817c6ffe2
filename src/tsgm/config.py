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

from hydra.core.hydra_config import HydraConfig

CONF_DIR = str(Path(__file__).resolve().parents[2] / "conf")


def run_dir() -> Path:
    """The current Hydra run's output directory."""
    return Path(HydraConfig.get().runtime.output_dir)
