"""The one learning-rate schedule of every training stage (tsgm.train.common.configure_adamw):
linear warm-up, then a cosine from lr down to min_lr_ratio * lr, values derived by hand."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from tsgm.train.common import OptimConfig, configure_adamw


def _module(estimated_steps: int) -> torch.nn.Module:
    module = torch.nn.Linear(2, 2)
    module.trainer = SimpleNamespace(estimated_stepping_batches=estimated_steps, callbacks=[])
    return module


def _lrs(optim, module, at: list[int], **kw) -> list[float]:
    sched = configure_adamw(module, optim, **kw)["lr_scheduler"]["scheduler"]
    return [sched.lr_lambdas[0](s) for s in at]


def test_warmup_then_cosine_to_the_floor():
    optim = OptimConfig(lr=1.0, warmup_steps=10, min_lr_ratio=0.1)
    # warm-up (s + 1) / 10; cosine over the 100 steps after it: 0.1 + 0.9 * (1 + cos(pi t)) / 2
    assert _lrs(optim, _module(110), [0, 4, 9, 10, 60, 110, 500]) == pytest.approx(
        [0.1, 0.5, 1.0, 1.0, 0.55, 0.1, 0.1])


def test_the_length_can_be_given_and_refitted_while_training():
    optim = {"lr": 1.0, "weight_decay": 0.0, "warmup_steps": 10, "min_lr_ratio": 0.1}  # a dict
    length = [110]
    lrs = _lrs(optim, _module(999), [60], steps=110, total_steps=lambda: length[0])
    length[0] = 210  # the time-fitted length grew: step 110 is now half-way
    sched = configure_adamw(_module(999), optim, steps=110, total_steps=lambda: length[0])
    assert lrs == pytest.approx([0.55])
    assert sched["lr_scheduler"]["scheduler"].lr_lambdas[0](110) == pytest.approx(0.55)


def test_fit_to_time_is_refused_where_the_stage_cannot_fit():
    with pytest.raises(ValueError, match="fit_to_time"):
        configure_adamw(_module(100), OptimConfig(fit_to_time=True))
