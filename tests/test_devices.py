"""Device names in configs: ``auto`` picks CUDA only where one is visible, a misspelt or
unavailable device fails naming the field (tsgm.utils.resolve_device, used by tsgm-evaluate
and tsgm-finetune)."""

from __future__ import annotations

import pytest
import torch

from tsgm.utils import resolve_device


def test_auto_is_cuda_only_where_one_is_visible(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)


def test_bad_devices_name_the_field(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"device='gpu': not a device \(auto \| cpu"):
        resolve_device("gpu")
    with pytest.raises(ValueError, match=r"eval_device='mps': not a device"):
        resolve_device("mps", "eval_device")
    with pytest.raises(ValueError, match=r"device='cuda': no CUDA device is visible here"):
        resolve_device("cuda")


def test_evaluate_accepts_device_auto_for_a_checkpoint(smoke_checkpoint):
    from omegaconf import OmegaConf

    from tsgm.eval.evaluate import EvaluateConfig, make_agent

    cfg = OmegaConf.structured(EvaluateConfig(agent="checkpoint", ckpt_path=str(smoke_checkpoint),
                                              device="auto"))
    agent = make_agent(cfg, num_lanes=2)
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert agent.agent.device.type == expected
    cfg.device = "tpu"
    with pytest.raises(ValueError, match="device='tpu'"):
        make_agent(cfg, num_lanes=2)


def test_env_processes_start_single_threaded_unless_the_user_chose(monkeypatch):
    """Spawned env processes read the thread-pool variables at their start: one thread each
    (16 env processes beside a learner on 16 cores, not 16 x 16), a user's value kept, and
    the parent's environment restored after."""
    from tsgm.rl.envs import THREAD_VARS, single_threaded_children

    for k in THREAD_VARS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    import os

    with single_threaded_children():
        assert os.environ["OMP_NUM_THREADS"] == "1" == os.environ["OPENBLAS_NUM_THREADS"]
        assert os.environ["MKL_NUM_THREADS"] == "3"
    assert "OMP_NUM_THREADS" not in os.environ and os.environ["MKL_NUM_THREADS"] == "3"


def test_encoder_chunks_are_sized_by_device(smoke_checkpoint):
    from tsgm.models.checkpoint import load_agent

    agent = load_agent(smoke_checkpoint)
    assert agent.device.type == "cpu" and agent.encode_chunk == 32
    agent.encode_chunk_size = 8
    assert agent.encode_chunk == 8


def test_the_gpu_presets_cache_features_and_cap_the_learners_threads(tmp_path):
    import tsgm.rl.schema  # noqa: F401  (registers finetune_schema)
    import tsgm.train.schema  # noqa: F401  (registers train_schema)
    from stages import compose_stage

    train = compose_stage("train", tmp_path, "preset=gpu")
    assert train.data.cache_features is True and train.trainer.precision == "bf16-mixed"
    finetune = compose_stage("finetune", tmp_path, "preset=gpu")
    assert finetune.num_threads == 4 and finetune.ppo.num_envs == 16
