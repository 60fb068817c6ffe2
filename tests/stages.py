"""Run a stage as a user would: its console entry point (``tsgm.cli.<stage>``) in a fresh
interpreter (:func:`run_stage`), or its config composed in this process (:func:`compose_stage`)
for calling the stage's function directly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, open_dict

from tsgm.config import CONF_DIR


def run_stage(stage: str, args: list[str], cwd, env: dict | None = None,
              timeout: float = 300) -> subprocess.CompletedProcess:
    script = f"tsgm-{stage.replace('_', '-')}"
    code = (f"import sys; from tsgm.cli import {stage}; sys.argv = [{script!r}] + {args!r}; "
            f"{stage}()")
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, env=env)


def compose_stage(stage: str, out: Path, *overrides: str) -> DictConfig:
    """``conf/<stage>.yaml`` composed as the app would, with Hydra's runtime set (run directory
    ``out``) so the configs' interpolations resolve."""
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(stage, overrides=list(overrides), return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = str(out)
    HydraConfig.instance().set_config(cfg)
    return cfg
