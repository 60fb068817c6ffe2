"""Run a stage's console entry point (``tsgm.cli.<stage>``) in a fresh interpreter, as a user
would: Hydra parses ``args`` and the stage writes into the run directory they name."""

from __future__ import annotations

import subprocess
import sys


def run_stage(stage: str, args: list[str], cwd, env: dict | None = None,
              timeout: float = 300) -> subprocess.CompletedProcess:
    script = f"tsgm-{stage.replace('_', '-')}"
    code = (f"import sys; from tsgm.cli import {stage}; sys.argv = [{script!r}] + {args!r}; "
            f"{stage}()")
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, env=env)
