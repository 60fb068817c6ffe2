"""Small shared helpers: metrics files, run directories."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


def _clean(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy / torch scalars
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def read_json(path: str | Path, missing: str) -> Any:
    """A JSON file's content: FileNotFoundError ``missing`` when there is no file, ValueError
    ``<path>: not valid JSON (...)`` when it does not parse."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(missing)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def write_metrics(run_dir: str | Path, metrics: dict[str, Any], name: str = "metrics.json") -> Path:
    """Write a stage's final figures as JSON (atomically: temp file, then rename)."""
    path = Path(run_dir) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_clean(metrics), indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path
