"""Where mixed precision must not reach: code whose float32 results are compared against
fixed thresholds or accumulated (the frozen encoders whose cosines meet tau_i / tau_o, the
contrastive logits at small temperatures, ROI coordinates).

``exact_float32(device_type)`` turns autocast off for that device and, for CUDA, TF32 in
cuDNN convolutions and cuBLAS matmuls (TF32 keeps 10 mantissa bits: features ~1e-3 off the
CPU's, where tau is measured). It uses the legacy flags (``torch.backends.cudnn.allow_tf32``,
``torch.backends.cuda.matmul.allow_tf32``): torch refuses a mix of those and the newer
``fp32_precision`` API, and Lightning reads the legacy ones. Restored on exit.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def exact_float32(device_type: str) -> Iterator[None]:
    """Autocast off on ``device_type``; no TF32 in convolutions or matmuls meanwhile."""
    cudnn, matmul = torch.backends.cudnn, torch.backends.cuda.matmul
    tf32_matmul = matmul.allow_tf32
    matmul.allow_tf32 = False
    try:
        with cudnn.flags(enabled=cudnn.enabled, benchmark=cudnn.benchmark,
                         deterministic=cudnn.deterministic, allow_tf32=False), \
                torch.autocast(device_type, enabled=False):
            yield
    finally:
        matmul.allow_tf32 = tf32_matmul
