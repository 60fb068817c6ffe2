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


def resolve_device(name: str, field: str = "device") -> Any:
    """A torch.device from a config value: ``auto`` (CUDA when one is visible, else the CPU),
    ``cpu``, ``cuda`` or ``cuda:<index>``. Anything else, or CUDA where there is none, is a
    ValueError naming ``field``."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"{field}={name!r}: not a device (auto | cpu | cuda | cuda:<n>)") from e
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"{field}={name!r}: not a device (auto | cpu | cuda | cuda:<n>)")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{field}={name!r}: no CUDA device is visible here "
                         "(device=auto picks the CPU)")
    return device
