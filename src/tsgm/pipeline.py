"""``tsgm-pipeline``: the whole job in one command - collect -> pretrain the two encoders ->
behaviour cloning of TSGM and the baselines -> a short PPO fine-tuning -> evaluation of every
agent and the three bounds (oracle, random, blind) on a fixed episode set -> the report.

Each step is one stage, run as its console script in a fresh process (as a user would), with
its run directory ``<root>/<step>`` and its output in ``<root>/<step>.log``; a step whose run
directory already holds ``metrics.json`` is skipped, so rerunning the same ``root`` after a
kill resumes where it stopped. ``stage_preset`` is the ``preset=`` scale every training stage
runs with (``demo`` for ``make demo``, ``cpu`` for ``make reproduce``, ``gpu`` for the paper's
scale). With pretrained encoders the graph thresholds tau_i / tau_o are the ones the
pretraining stages measured on their encoders (``thresholds: measured``; ``paper``: 0.75 / 0.8),
read from their ``metrics.json``; PPO starts from, and evaluation plays, the ``checkpoint``
(``last`` or ``best``) each training step's ``metrics.json`` names.

``il_rounds: N`` adds N DAgger rounds after each agent's BC (Ross et al. 2011): round r rolls
out the previous round's checkpoint in the training houses (``collect_<agent>_r<r>``, each
step executing the oracle's action with probability ``il_beta ** r``, the oracle labelling
every state) and trains again on the aggregate of the oracle data and every round so far
(``train_<agent>_r<r>``). PPO and evaluation use the last round's checkpoint.
``budgets: [15, 30, 60, 120]`` (minutes) is the scaling curve: every agent trains once per
budget from scratch (``train_<agent>_<m>min``, ``trainer.max_time`` set to the budget, the
cosine schedule fitted to it), each is evaluated (``eval_<agent>_bc_<m>min``), and
``<root>/scaling.json`` gathers success and SPL by budget for the report's scaling figure; PPO
starts from the largest budget's run (``tsgm-pipeline preset=scaling``, docs/pipeline.md).
``<root>/pipeline.json`` records every step's command, status and wall time.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from tsgm.config import run_dir, stage_main

__all__ = ["PipelineConfig", "Step", "budgets_of", "checkpoint_of", "dagger_steps",
           "data_and_encoder_steps", "eval_steps", "export_checkpoint_encoders",
           "final_train_step", "finetune_steps", "main", "released_checkpoint", "released_name",
           "scaling_table", "train_step", "train_steps"]


#: ``checkpoint=`` -> the training stages' metrics.json key naming that checkpoint
CHECKPOINT_KEYS = {"last": "checkpoint", "best": "best_checkpoint"}
#: the step kinds ``extra.<kind>`` passes overrides to
EXTRA_KINDS = ("collect", "pretrain_object", "pretrain_image", "train", "finetune", "evaluate",
               "report")
#: ``encoders=``: where the agents' frozen graph encoders come from
ENCODER_SOURCES = ("pretrained", "descriptors", "checkpoint")
#: ``encoders=checkpoint``: the run directory (under the root) of the exported encoders
EXPORTED_ENCODERS = "encoders"


@dataclass
class PipelineConfig:
    """Typed schema of conf/pipeline.yaml."""

    stage_preset: str = "demo"  # preset=<this> for collect, pretraining, BC and PPO
    #: pretrained (both pretraining stages) | descriptors (training-free) | checkpoint (the
    #: frozen encoders and tau_i / tau_o of the agent checkpoint ``encoders_checkpoint``)
    encoders: str = "pretrained"
    encoders_checkpoint: str = "data/checkpoints/tsgm.ckpt"
    #: pretrained encoders on one backbone (the image stage trains on the object stage's
    #: frozen trunk: one pass per panorama) | separate (an ObjectEncoder and an ImageEncoder)
    backbone: str = "shared"
    thresholds: str = "measured"  # measured (the pretraining stages' tau) | paper
    agents: list[str] = field(default_factory=lambda: ["tsgm", "vgm", "rgbd_rl"])
    finetune: list[str] = field(default_factory=lambda: ["tsgm"])  # BC agents PPO continues
    #: which checkpoint of a training step PPO starts from and evaluation plays: last | best
    #: (BC: lowest validation loss; PPO: highest rollout success between checkpoints)
    checkpoint: str = "last"
    #: DAgger rounds after BC (0: imitation of the oracle's data only); round r mixes in the
    #: oracle with probability il_beta ** r and its episodes end after il_max_steps
    il_rounds: int = 0
    il_beta: float = 0.5
    il_max_steps: int = 200
    #: BC time caps in minutes, one training per agent and budget (the scaling curve); null:
    #: one training per agent at the stage preset's cap
    budgets: list[float] | None = None
    eval_episodes: str = "test_mini"
    eval_per_difficulty: int | None = 3  # a balanced subset of the set; null: all of it
    eval_num_envs: int = 2
    eval_device: str = "cpu"  # the evaluated agents' device (tsgm-evaluate device=)
    #: sampled actions by default, as habitat-baselines evaluates: an argmax policy trained
    #: by imitation pushes into a wall until the step limit (the oracle data has no collisions)
    eval_deterministic: bool = False
    eval_figures: int = 2  # trajectory figures (map, path, graph nodes) per learned agent
    #: released agents played beside the trained ones on the same episodes, each as
    #: ``eval_released_<name>``: names in data/checkpoints/manifest.json (tsgm, tsgm_ppo, ...)
    #: or checkpoint paths (the demo: its minutes of training give agents that do not navigate)
    released: list[str] = field(default_factory=list)
    bounds: bool = True  # evaluate the oracle (upper), a random and a blind agent (lower) too
    seed: int = 0
    #: where each step's command runs: local (a subprocess here) | submitit_local |
    #: submitit_slurm (one job per step, submitted when the step before it finished: the
    #: pipeline process is the light driver of dependent jobs); launcher_params go to
    #: submitit's update_parameters (timeout_min, slurm_partition, gpus_per_node, ...)
    launcher: str = "local"
    launcher_params: Any = None  # a mapping (untyped: 'launcher_params={...}' replaces it)
    #: extra overrides per step kind (EXTRA_KINDS), each an empty list until given, so
    #: ``'extra.collect=["episodes_per_house=52"]'`` needs no ``+`` and a misspelt kind fails
    extra: dict[str, list[str]] = field(default_factory=lambda: {k: [] for k in EXTRA_KINDS})


ConfigStore.instance().store(name="pipeline_schema", node=PipelineConfig)


@dataclass
class Step:
    name: str  #: its run directory under the root
    stage: str  #: the console script is tsgm-<stage>
    args: list[str]


def data_and_encoder_steps(cfg: DictConfig, root: Path) -> list[Step]:
    """Collection and the two pretraining stages. The later steps' arguments come from what
    these wrote: :func:`train_steps`, :func:`finetune_steps`, :func:`eval_steps` are each
    built once the steps before them ran."""
    if cfg.encoders not in ENCODER_SOURCES:
        raise ValueError(f"encoders={cfg.encoders!r}: choose one of {ENCODER_SOURCES}")
    if cfg.thresholds not in ("measured", "paper"):
        raise ValueError(f"thresholds={cfg.thresholds!r}: choose 'measured' or 'paper'")
    if cfg.backbone not in ("shared", "separate"):
        raise ValueError(f"backbone={cfg.backbone!r}: choose 'shared' or 'separate'")
    if cfg.checkpoint not in CHECKPOINT_KEYS:
        raise ValueError(f"checkpoint={cfg.checkpoint!r}: choose 'last' or 'best'")
    if cfg.il_rounds < 0 or not 0.0 <= cfg.il_beta <= 1.0 or cfg.il_max_steps < 1:
        raise ValueError(f"il_rounds={cfg.il_rounds}, il_beta={cfg.il_beta}, il_max_steps="
                         f"{cfg.il_max_steps}: need il_rounds >= 0, 0 <= il_beta <= 1 and "
                         "il_max_steps >= 1")
    if cfg.budgets is not None:
        if not cfg.budgets or any(float(b) <= 0 for b in cfg.budgets):
            raise ValueError(f"budgets={list(cfg.budgets)}: give positive minutes, e.g. "
                             "[15,30,60,120], or null for one training per agent")
        if cfg.il_rounds:
            raise ValueError(f"budgets={list(cfg.budgets)} with il_rounds={cfg.il_rounds}: the "
                             "scaling curve trains on the oracle data only; set il_rounds=0")
    for name in cfg.released:
        released_checkpoint(name)  # a misspelt name fails before any step runs
    names = [released_name(r) for r in cfg.released]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:  # one step per name: the second entry's would be skipped as done
        raise ValueError(f"released={list(cfg.released)}: {twice} named twice (each entry is "
                         "evaluated as eval_released_<file stem>); rename the checkpoint files "
                         "or drop the repeats")
    unknown = [a for a in cfg.finetune if a not in cfg.agents]
    if unknown:
        raise ValueError(f"finetune={list(cfg.finetune)}: {unknown} not among agents="
                         f"{list(cfg.agents)}")
    p = f"preset={cfg.stage_preset}"
    steps = [Step("collect", "collect", [p, f"out_dir={root / 'data'}", *_extra(cfg, "collect")])]
    if cfg.encoders == "pretrained":
        if cfg.backbone == "shared":
            arch = ["model.arch=shared"]
            image = [f"backbone_checkpoint={root / 'pretrain_object' / 'object_encoder.pt'}"]
        else:
            arch, image = ["model.arch=object", "model.use_depth=false"], []
        steps += [Step("pretrain_object", "pretrain_object",
                       [p, f"seed={cfg.seed}", *arch, *_extra(cfg, "pretrain_object")]),
                  Step("pretrain_image", "pretrain_image",
                       [p, f"seed={cfg.seed}", *image, *_extra(cfg, "pretrain_image")])]
    return steps


def stage_metrics(root: Path, step: str) -> dict[str, Any]:
    """The ``metrics.json`` of the finished step ``step``; errors name the file."""
    path = root / step / "metrics.json"
    if not path.is_file():
        raise FileNotFoundError(f"pipeline: {path} does not exist (step {step} has not run)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"pipeline: {path} is not valid JSON ({e})") from None


def checkpoint_of(root: Path, step: str, which: str) -> str:
    """The ``last`` (``metrics.json``'s ``checkpoint``) or ``best`` (``best_checkpoint``)
    checkpoint the training step ``step`` recorded."""
    key = CHECKPOINT_KEYS[which]
    path = stage_metrics(root, step).get(key)
    if not path:
        hint = (" (BC keeps a best checkpoint only with validation data, data.val_fraction > 0;"
                " PPO once a rollout finished an episode)" if which == "best" else "")
        raise ValueError(f"checkpoint={which}: {root / step / 'metrics.json'} records no "
                         f"{key}{hint}")
    return str(path)


def export_checkpoint_encoders(cfg: DictConfig, root: Path) -> None:
    """``encoders=checkpoint``: write the frozen encoders of the agent checkpoint
    ``encoders_checkpoint`` to ``<root>/encoders/image_encoder.pt``, with its tau_i / tau_o in
    ``<root>/encoders/metrics.json`` (skipped when that exists, as a finished step), so every
    agent trains on the same perception without pretraining again."""
    out = root / EXPORTED_ENCODERS
    if cfg.encoders != "checkpoint" or (out / "metrics.json").is_file():
        return
    from tsgm.release import export_encoders
    from tsgm.utils import write_metrics

    source = Path(cfg.encoders_checkpoint)
    if not source.is_file():
        raise FileNotFoundError(f"encoders=checkpoint: encoders_checkpoint={source} does not "
                                "exist (an agent checkpoint, e.g. data/checkpoints/tsgm.ckpt)")
    meta = _encoder_meta(export_encoders(source, out / "image_encoder.pt"))
    if meta.get("tau_i") is None or meta.get("tau_o") is None:
        raise ValueError(f"encoders=checkpoint: {source} records no image / object threshold "
                         "in its model config; use thresholds=paper")
    write_metrics(out, {"source": str(source), "tau_i": float(meta["tau_i"]),
                        "tau_o": float(meta["tau_o"])})
    print(f"[pipeline] encoders: exported from {source} (tau_i {meta['tau_i']:.4f}, tau_o "
          f"{meta['tau_o']:.4f})", flush=True)


def _encoder_meta(encoder_file: Path) -> dict[str, Any]:
    """The ``meta`` dict of an encoder checkpoint file."""
    from tsgm.models.encoders import read_checkpoint

    return dict(read_checkpoint(encoder_file)["meta"])


def _threshold_args(root: Path, cfg: DictConfig) -> list[str]:
    if cfg.encoders == "descriptors" or cfg.thresholds != "measured":
        return []
    exported = cfg.encoders == "checkpoint"
    out = []
    for stage, key, arg in (("pretrain_image", "tau_i", "image_threshold"),
                            ("pretrain_object", "tau_o", "object_threshold")):
        stage = EXPORTED_ENCODERS if exported else stage
        m = stage_metrics(root, stage)
        if key not in m:
            raise ValueError(f"thresholds=measured: {root / stage / 'metrics.json'} has no "
                             f"{key}")
        out.append(f"model.memory.{arg}={float(m[key]):.4f}")
    return out


def train_steps(cfg: DictConfig, root: Path, il_round: int = 0) -> list[Step]:
    """BC of every agent, on the collection, with the pretrained encoders and the thresholds
    their stages measured (after :func:`data_and_encoder_steps` ran); ``il_round`` r > 0: on the
    aggregate of the collection and the agent's DAgger rounds 1..r (after :func:`dagger_steps`
    of round r ran)."""
    enc: list[str] = []
    if cfg.encoders == "pretrained":
        enc = [f"model.memory.image_checkpoint={root / 'pretrain_image' / 'image_encoder.pt'}",
               f"model.memory.object_checkpoint={root / 'pretrain_object' / 'object_encoder.pt'}",
               *_threshold_args(root, cfg)]
    elif cfg.encoders == "checkpoint":  # one shared-backbone file serves both halves
        enc = [f"model.memory.image_checkpoint={root / EXPORTED_ENCODERS / 'image_encoder.pt'}",
               "model.memory.object_checkpoint=null", *_threshold_args(root, cfg)]
    steps = []
    for a in cfg.agents:
        rounds = [str(root / dagger_data(a, r)) for r in range(1, il_round + 1)]
        aggregate = [f"extra_data_dirs=[{','.join(repr(d) for d in rounds)}]"] if rounds else []
        for budget in budgets_of(cfg):
            cap = [] if budget is None else [f"trainer.max_time={_hms(budget)}"]
            steps.append(Step(train_step(a, il_round, budget), "train", [
                f"preset={cfg.stage_preset}", f"experiment={a}", f"data_dir={root / 'data'}",
                *aggregate, f"seed={cfg.seed}", *enc, *_extra(cfg, "train"), *cap]))
    return steps


def budgets_of(cfg: DictConfig) -> list[float | None]:
    """The BC budgets in minutes, ascending (``[None]``: the stage preset's own cap)."""
    return [None] if cfg.budgets is None else sorted(float(b) for b in cfg.budgets)


def _hms(minutes: float) -> str:
    """``trainer.max_time`` (DD:HH:MM:SS) of ``minutes``."""
    s = round(minutes * 60)
    return f"00:{s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}"


def _budget_tag(budget: float) -> str:
    return f"{budget:g}min".replace(".", "p")


def train_step(agent: str, il_round: int, budget: float | None = None) -> str:
    """The run directory of an agent's BC step of DAgger round ``il_round`` (0: oracle data),
    with ``budget`` minutes for the scaling curve's runs."""
    name = f"train_{agent}" if il_round == 0 else f"train_{agent}_r{il_round}"
    return name if budget is None else f"{name}_{_budget_tag(budget)}"


def final_train_step(cfg: DictConfig, agent: str) -> str:
    """The training step PPO continues and the single-budget evaluation plays: the last DAgger
    round's, or the largest budget's."""
    return train_step(agent, int(cfg.il_rounds), budgets_of(cfg)[-1])


def dagger_data(agent: str, il_round: int) -> str:
    """The collection directory (under the root) of an agent's DAgger round."""
    return f"data_{agent}_r{il_round}"


def dagger_steps(cfg: DictConfig, root: Path, il_round: int) -> list[Step]:
    """DAgger round ``il_round`` >= 1 of every agent: its previous round's ``checkpoint`` drives
    in the training houses, mixed with the oracle at ``il_beta ** il_round``, and the oracle labels
    every state (after that previous round's training ran); then BC on the aggregate."""
    beta = float(cfg.il_beta) ** il_round
    collects = [Step(f"collect_{a}_r{il_round}", "collect", [
        f"preset={cfg.stage_preset}", f"out_dir={root / dagger_data(a, il_round)}",
        f"name={dagger_data(a, il_round)}", "rollout.policy=dagger",
        f"rollout.checkpoint={checkpoint_of(root, train_step(a, il_round - 1), cfg.checkpoint)}",
        f"rollout.beta={beta:.6g}", f"rollout.round={il_round}",
        f"env.max_steps={cfg.il_max_steps}", f"seed={cfg.seed + il_round}",
        *_extra(cfg, "collect")]) for a in cfg.agents]
    return collects + train_steps(cfg, root, il_round)


def finetune_steps(cfg: DictConfig, root: Path) -> list[Step]:
    """PPO of ``finetune``'s agents from their BC step's ``checkpoint`` (after BC ran)."""
    return [Step(f"finetune_{a}", "finetune",
                 [f"preset={cfg.stage_preset}",
                  f"bc_checkpoint={checkpoint_of(root, final_train_step(cfg, a), cfg.checkpoint)}",
                  f"seed={cfg.seed}", *_extra(cfg, "finetune")]) for a in cfg.finetune]


def eval_steps(cfg: DictConfig, root: Path) -> list[Step]:
    """Evaluation of the bounds (oracle, random, and the blind previous-action 3-gram), of
    every trained agent's ``checkpoint`` (after training) and of the ``released`` agents."""
    episodes = str(root / "eval_episodes.json") if cfg.eval_per_difficulty else cfg.eval_episodes
    common = [f"episodes={episodes}", f"num_envs={cfg.eval_num_envs}", "progress=false",
              f"device={cfg.eval_device}",
              f"deterministic={str(cfg.eval_deterministic).lower()}", f"seed={cfg.seed}",
              *_extra(cfg, "evaluate")]
    agents: list[tuple[str, list[str]]] = []
    if cfg.bounds:  # the blind 3-gram is fit on this run's own collection (its expert's labels)
        agents += [("oracle", ["agent=oracle"]), ("random", ["agent=random"]),
                   ("blind", ["agent=blind", f"blind_data={root / 'data'}"])]
    figures = f"figures={cfg.eval_figures}"
    trained = [(f"{a}_bc" + ("" if b is None else f"_{_budget_tag(b)}"),
                train_step(a, int(cfg.il_rounds), b)) for a in cfg.agents for b in budgets_of(cfg)]
    trained += [(f"{a}_ppo", f"finetune_{a}") for a in cfg.finetune]
    agents += [(name, ["agent=checkpoint", figures,
                       f"ckpt_path={checkpoint_of(root, step, cfg.checkpoint)}"])
               for name, step in trained]
    agents += [(f"released_{released_name(r)}", ["agent=checkpoint", figures,
                                                 f"ckpt_path={released_checkpoint(r)}"])
               for r in cfg.released]
    return [Step(f"eval_{name}", "evaluate", [*args, *common]) for name, args in agents]


def scaling_table(cfg: DictConfig, root: Path) -> list[dict[str, Any]]:
    """One row per agent and budget (after the evaluations ran): the budget, the training
    run's steps and seconds, and the evaluation's success and SPL overall and per
    difficulty; ``<root>/scaling.json`` holds them for the report."""
    rows = []
    for a in cfg.agents:
        for b in budgets_of(cfg):
            train = stage_metrics(root, train_step(a, int(cfg.il_rounds), b))
            ev = stage_metrics(root, f"eval_{a}_bc_{_budget_tag(b)}")
            rows.append({"agent": a, "budget_minutes": b, "steps": train.get("steps"),
                         "train_seconds": train.get("train_seconds"),
                         "episodes": ev.get("episodes"),
                         **{f"{k}_{d}": (ev.get(d) or {}).get(k)
                            for d in ("overall", "easy", "medium", "hard")
                            for k in ("success", "spl")}})
    return rows


def released_name(entry: str) -> str:
    """The name a ``released`` entry is evaluated under (``eval_released_<name>``): a manifest
    name, or a checkpoint path's file stem."""
    return Path(entry).stem


def released_checkpoint(name: str) -> Path:
    """The file of a released agent: a name in ``data/checkpoints/manifest.json`` or the path
    of a checkpoint; an unknown one raises naming it and the released names."""
    from tsgm.release import MANIFEST, RELEASE_DIR, read_manifest

    if Path(name).is_file():
        return Path(name)
    manifest = RELEASE_DIR / MANIFEST
    if not manifest.is_file():  # a wheel install: the weights stay in the checkout
        raise FileNotFoundError(f"released=[{name}]: {manifest} does not exist (the released "
                                "weights live in the repository's data/checkpoints/); give "
                                "checkpoint paths, or released=[]")
    entries = read_manifest(RELEASE_DIR)["checkpoints"]
    if name in entries:
        return RELEASE_DIR / entries[name]["file"]
    raise ValueError(f"released=[{name}]: neither a released agent ({', '.join(sorted(entries))}"
                     f" in {manifest}) nor a checkpoint file")


def _extra(cfg: DictConfig, kind: str) -> list[str]:
    return list((cfg.extra or {}).get(kind, []))


def _eval_subset(cfg: DictConfig, root: Path) -> None:
    """A balanced subset (``eval_per_difficulty`` per difficulty) of the evaluation set."""
    if not cfg.eval_per_difficulty:
        return
    from tsgm.env.episodes import load_episode_set, resolve_episode_file

    full = load_episode_set(resolve_episode_file(cfg.eval_episodes))
    sub = full.subset(int(cfg.eval_per_difficulty), f"{full.name}_{cfg.eval_per_difficulty}pd")
    sub.save(root / "eval_episodes.json")


LAUNCHERS = ("local", "submitit_local", "submitit_slurm")


def run_command(cmd: list[str], log: Path) -> int:
    """One step's command with its output in ``log``: the exit status (a module-level
    function, so a submitit job can run it)."""
    with log.open("w") as f:
        return subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def make_launcher(cfg: DictConfig, root: Path) -> Any:
    """None for ``launcher=local``, else a submitit executor (jobs' files in
    ``<root>/submitit``) with ``launcher_params``."""
    if cfg.launcher not in LAUNCHERS:
        raise ValueError(f"launcher={cfg.launcher!r}: choose one of {', '.join(LAUNCHERS)}")
    if cfg.launcher == "local":
        return None
    try:
        import submitit
    except ImportError as e:
        raise RuntimeError(f"launcher={cfg.launcher} needs submitit: pip install "
                           "'tsgm[launchers]'") from e
    cluster = "local" if cfg.launcher == "submitit_local" else "slurm"
    executor = submitit.AutoExecutor(folder=root / "submitit", cluster=cluster)
    executor.update_parameters(name="tsgm-pipeline", **dict(cfg.launcher_params or {}))
    return executor


def run_step(step: Step, root: Path, launcher: Any = None) -> dict[str, Any]:
    """Run one step (skipped when its metrics.json exists), here or as a job of ``launcher``
    (waited for: the next step's arguments come from its outputs); raises naming the step and
    its log."""
    out = root / step.name
    log = root / f"{step.name}.log"
    script = Path(sys.executable).parent / f"tsgm-{step.stage.replace('_', '-')}"
    cmd = [str(script), *step.args, f"hydra.run.dir={out}"]
    record: dict[str, Any] = {"step": step.name, "command": " ".join(cmd)}
    if (out / "metrics.json").is_file():
        return record | {"status": "skipped (done)", "seconds": 0.0}
    print(f"[pipeline] {step.name}: {' '.join(cmd[1:])}", flush=True)
    t0 = time.perf_counter()
    if launcher is None:
        rc = run_command(cmd, log)
    else:
        job = launcher.submit(run_command, cmd, log)
        record["job_id"] = str(job.job_id)
        print(f"[pipeline] {step.name}: job {job.job_id}", flush=True)
        rc = job.result()
    seconds = time.perf_counter() - t0
    if rc != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-15:])
        raise RuntimeError(f"pipeline step {step.name} failed (exit {rc}); log {log}:\n{tail}")
    print(f"[pipeline] {step.name}: done in {seconds:.0f} s", flush=True)
    return record | {"status": "done", "seconds": seconds}


@stage_main("pipeline")
def main(cfg: DictConfig) -> dict[str, Any]:
    from tsgm.utils import write_metrics

    root = run_dir()
    launcher = make_launcher(cfg, root)  # a misspelt launcher fails before any step
    t0 = time.perf_counter()
    records: list[dict[str, Any]] = []

    def save(status: str) -> None:
        (root / "pipeline.json").write_text(json.dumps(
            {"status": status, "seconds": time.perf_counter() - t0, "steps": records},
            indent=2) + "\n")

    try:
        for step in data_and_encoder_steps(cfg, root):
            records.append(run_step(step, root, launcher))
            save("running")
        export_checkpoint_encoders(cfg, root)
        _eval_subset(cfg, root)
        builds = [train_steps]
        builds += [lambda c, r, k=k: dagger_steps(c, r, k) for k in range(1, cfg.il_rounds + 1)]
        for build in (*builds, finetune_steps, eval_steps):
            for step in build(cfg, root):  # built once the steps before it ran
                records.append(run_step(step, root, launcher))
                save("running")
        if cfg.budgets is not None:
            (root / "scaling.json").write_text(
                json.dumps(scaling_table(cfg, root), indent=2) + "\n")
        records.append(run_step(Step("report", "report", [
            f"root={root}", f"title='tsgm pipeline, {cfg.stage_preset} preset'",
            *_extra(cfg, "report")]), root, launcher))
    except Exception:
        save("failed")
        raise
    save("completed")
    metrics = {"root": str(root), "seconds": time.perf_counter() - t0,
               "steps": {r["step"]: r["seconds"] for r in records},
               "report": str(root / "report" / "report.md")}
    write_metrics(root, metrics, name="pipeline_metrics.json")
    print(f"tsgm-pipeline: {len(records)} steps in {metrics['seconds'] / 60:.1f} min; report "
          f"{metrics['report']}")
    return metrics
