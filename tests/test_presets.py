"""Every stage root composes at every scale preset it has, and every debug mode on the
Lightning stages, without running anything: a typo in conf/preset/train/gpu.yaml fails here on
a CPU, not on the GPU machine. The old spelling (debug=<scale>) stops with the new one named."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException
from omegaconf import DictConfig, OmegaConf

from stages import run_stage
from tsgm.config import CONF_DIR, DEBUG_MODES, SCALE_PRESETS, check_renamed_overrides

CONF = Path(CONF_DIR)
STAGES = sorted(p.stem for p in CONF.glob("*.yaml"))
LIGHTNING_STAGES = ("pretrain_image", "pretrain_object", "train")
#: where each root's typed schema is stored in Hydra's ConfigStore (on import)
SCHEMA_MODULES = ("tsgm.data.collect", "tsgm.eval.evaluate", "tsgm.pipeline",
                  "tsgm.rl.schema", "tsgm.train.pretrain_image", "tsgm.train.pretrain_object",
                  "tsgm.train.schema", "tsgm.viz.draw_graph", "tsgm.viz.explore",
                  "tsgm.viz.report")


@pytest.fixture(scope="module", autouse=True)
def _schemas():
    for module in SCHEMA_MODULES:
        importlib.import_module(module)


def _compose(stage: str, *overrides: str) -> DictConfig:
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(stage, overrides=list(overrides))


def _leaves(node: dict, prefix: str = ""):
    for key, value in node.items():
        if isinstance(value, dict) and value:
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def test_the_stage_roots_and_groups_are_the_expected_ones():
    assert STAGES == ["collect", "draw_graph", "evaluate", "explore", "finetune", "pipeline",
                      "pretrain_image", "pretrain_object", "report", "train"]
    assert sorted(p.stem for p in (CONF / "preset").glob("*.yaml")) == sorted(SCALE_PRESETS)
    assert sorted(p.stem for p in (CONF / "debug").glob("*.yaml")) == sorted(DEBUG_MODES)


@pytest.mark.parametrize("preset", SCALE_PRESETS)
@pytest.mark.parametrize("stage", STAGES)
def test_every_stage_composes_at_every_preset_it_has(stage, preset):
    path = CONF / "preset" / stage / f"{preset}.yaml"
    if not path.exists():  # Hydra's own error, naming the group and the options it has
        with pytest.raises(MissingConfigException, match=f"preset/{stage}/{preset}"):
            _compose(stage, f"preset={preset}")
        return
    cfg = _compose(stage, f"preset={preset}")
    # the preset's values win over the root and its groups (command-line values win over both)
    own = yaml.safe_load(path.read_text()) or {}
    own.pop("defaults", None)
    composed = OmegaConf.to_container(cfg, resolve=False, enum_to_str=True)
    for key, value in _leaves(own):
        node = composed
        for part in key.split("."):
            node = node[part]
        assert node == value, f"{path}: {key} = {value!r}, composed {node!r}"


def test_the_scales_that_every_stage_has():
    # smoke is what CI and the tests run: every stage has it (but report, which has no scale:
    # it reads what the others wrote), and every stage has `none`, the default
    for stage in STAGES:
        assert (CONF / "preset" / stage / "none.yaml").exists(), stage
        assert (CONF / "preset" / stage / "smoke.yaml").exists() == (stage != "report"), stage
    # the training stages have every scale the pipeline passes them (stage_preset)
    for stage in ("collect", "finetune", "pretrain_image", "pretrain_object", "train"):
        for preset in ("smoke", "cpu", "demo", "gpu"):
            assert (CONF / "preset" / stage / f"{preset}.yaml").exists(), (stage, preset)


@pytest.mark.parametrize("stage", LIGHTNING_STAGES)
def test_debug_modes_compose_on_the_lightning_stages(stage):
    assert "fast_dev_run" not in _compose(stage, "preset=smoke").trainer
    assert _compose(stage, "preset=smoke", "debug=fdr").trainer.fast_dev_run is True
    assert _compose(stage, "preset=smoke", "debug=overfit").trainer.overfit_batches == 2
    profiler = _compose(stage, "preset=cpu" if stage != "train" else "preset=smoke",
                        "debug=profile").trainer.profiler
    assert profiler._target_ == "lightning.pytorch.profilers.SimpleProfiler"
    # the scale is untouched by the debug mode
    assert (_compose(stage, "preset=smoke", "debug=fdr").trainer.max_steps
            == _compose(stage, "preset=smoke").trainer.max_steps)


def test_a_misspelt_preset_names_the_options():
    with pytest.raises(MissingConfigException, match="preset/smok"):
        _compose("train", "preset=smok")


@pytest.mark.parametrize("arg,new", [("debug=cpu", "preset=cpu"), ("debug=smoke", "preset=smoke"),
                                     ("+debug=gpu", "preset=gpu"),
                                     ("debug=cpu,demo", "preset=cpu,demo")])
def test_the_old_spelling_stops_naming_the_new_one(arg, new):
    with pytest.raises(SystemExit, match=new):
        check_renamed_overrides(["seed=1", arg])


def test_debug_modes_and_other_keys_pass_the_rename_check():
    check_renamed_overrides(["debug=fdr", "debug=none", "debug_nan_at_step=3", "preset=cpu"])


def test_the_old_spelling_stops_a_real_entry_point(tmp_path):
    res = run_stage("train", ["debug=smoke", f"hydra.run.dir={tmp_path / 'run'}"], tmp_path,
                    timeout=120)
    assert res.returncode != 0
    assert "preset=smoke" in res.stderr + res.stdout
    assert not (tmp_path / "run").exists()  # stopped before Hydra made a run directory


def test_a_users_own_config_dir_joins_through_hydra_searchpath(tmp_path):
    (tmp_path / "experiment").mkdir()
    (tmp_path / "experiment" / "my_agent.yaml").write_text(
        "# @package _global_\nseed: 123\nmodel:\n  dim: 48\n")
    cfg = _compose("train", f"hydra.searchpath=[file://{tmp_path}]", "experiment=my_agent")
    assert (cfg.seed, cfg.model.dim) == (123, 48)
