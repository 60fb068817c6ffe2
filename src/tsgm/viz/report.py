"""``tsgm-report``: the result tables and figures of a set of runs on one Markdown page.

A run is a stage's output directory (it has ``metrics.json`` and Hydra's ``.hydra/``); the stage
comes from ``.hydra/hydra.yaml`` (``hydra.job.name``). ``runs=[...]`` names them, or ``root=``
collects every run below a directory (e.g. the demo pipeline's ``outputs/demo/<date>``).
The page (``report.md`` in the report's run directory, figures beside it):

- **Navigation** (``evaluate`` runs): the paper's Table 1 (success / SPL per difficulty and
  overall, %) with one row per run, and Table 2 (straight / curved); runs are named by their
  directory; the oracle, random and blind agents are the bounds. Evaluation figures
  (``figures/*.png``) are linked when present.
- **Training** (``train``, ``finetune``): final figures and a learning-curve PNG per run from
  its CSV log (``csv/metrics.csv``).
- **Encoders** (``pretrain_object``, ``pretrain_image``): NMI, purity, tau_o / precision@1,
  tau_i against the paper's numbers, with their curves.
- **Data** (``collect``): episodes, steps, throughput.
- **Scaling** (a ``root`` holding the pipeline's ``scaling.json``, ``budgets=[...]``): success
  and SPL against the BC budget in minutes, a table and a figure with one line per agent
  (overall, and per difficulty dashed). ``scaling={label: root, ...}`` adds the curves of other
  pipeline roots, their agents labelled, e.g. today's recipe and a new one side by side.
"""

from __future__ import annotations

import csv
import math
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from tsgm.config import run_dir, stage_main
from tsgm.eval.evaluate import block_of, tables
from tsgm.utils import read_json

__all__ = ["Run", "ReportConfig", "build_report", "find_runs", "learning_curves", "main",
           "labelled_scaling_rows", "scaling_figure"]

DIFFICULTIES = ("easy", "medium", "hard", "overall")
#: curves drawn per stage (the keys present in the run's CSV log are used)
CURVES: dict[str, tuple[str, ...]] = {
    "train": ("train/loss", "train/action_accuracy", "val/loss", "val/action_accuracy",
              "val/success", "val/spl"),
    "finetune": ("ppo/episode_success", "ppo/episode_spl", "ppo/value_loss", "ppo/entropy"),
    "pretrain_object": ("train/loss", "train/loss_step", "val/nmi", "val/purity"),
    "pretrain_image": ("train/loss", "train/loss_step", "train/instance_loss", "val/loss"),
}


@dataclass
class ReportConfig:
    """Typed schema of conf/report.yaml."""

    runs: list[str] = field(default_factory=list)  # run directories
    root: str | None = None  # or: every run below this directory
    title: str = "tsgm report"
    #: more scaling curves on one figure, ``{label: pipeline root or its scaling.json}``: each
    #: table's agents are drawn as ``<agent> (<label>)``, e.g. two recipes side by side
    #: (untyped: 'scaling={...}' replaces the None, where a typed empty dict refuses new keys)
    scaling: Any = None


ConfigStore.instance().store(name="report_schema", node=ReportConfig)


@dataclass
class Run:
    path: Path
    stage: str
    metrics: dict[str, Any]

    @property
    def name(self) -> str:
        return self.path.name


def _stage_of(path: Path) -> str:
    hydra_yaml = path / ".hydra" / "hydra.yaml"
    if hydra_yaml.is_file():
        job = (yaml.safe_load(hydra_yaml.read_text()) or {}).get("hydra", {}).get("job", {})
        if job.get("name"):
            return str(job["name"])
    return path.parent.name  # outputs/<stage>/<date>


def load_run(path: str | Path) -> Run:
    """A run directory; its ``metrics.json`` must exist and parse (errors name the file)."""
    p = Path(path)
    m = p / "metrics.json"
    metrics = read_json(m, f"run {p}: no metrics.json (not a finished stage run)")
    return Run(p, _stage_of(p), metrics)


def find_runs(root: str | Path) -> list[Run]:
    """Every run (a directory with metrics.json) below ``root``, in path order."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"root={root} is not a directory")
    return [load_run(m.parent) for m in sorted(root.rglob("metrics.json"))
            if m.parent != root or (root / ".hydra").is_dir()]


# ----------------------------------------------------------------------------- curves


def read_csv_log(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A Lightning CSV log (sparse rows) -> ``{key: (steps, values)}`` of its finite entries."""
    series: dict[str, list[tuple[float, float]]] = {}
    with path.open() as f:
        for i, row in enumerate(csv.DictReader(f)):
            x = row.get("step") or row.get("epoch") or i
            for key, value in row.items():
                if key in ("step", "epoch") or value in (None, ""):
                    continue
                try:
                    v = float(value)
                except ValueError:
                    continue
                if math.isfinite(v):
                    series.setdefault(key, []).append((float(x), v))
    return {k: (np.array([a for a, _ in s]), np.array([b for _, b in s]))
            for k, s in series.items()}


def is_sparse(key: str) -> bool:
    """Curves logged at a few points (validation, evaluation), drawn as markers."""
    return key.startswith("val/")


def learning_curves(run: Run, out_png: Path) -> Path | None:
    """A PNG of the run's curves (``CURVES[stage]`` present in ``csv/metrics.csv``), or None
    when the run has no CSV log or none of the keys."""
    log = run.path / "csv" / "metrics.csv"
    if not log.is_file():
        return None
    series = read_csv_log(log)
    keys = [k for k in CURVES.get(run.stage, ()) if k in series and len(series[k][0])]
    if not keys:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 2.8), squeeze=False)
    steps = [series[k][0] for k in keys if not is_sparse(k)]
    span = (min(s.min() for s in steps), max(s.max() for s in steps)) if steps else None
    for ax, key in zip(axes[0], keys, strict=True):
        x, y = series[key]
        if is_sparse(key):  # a few evaluations: markers at their steps on the training axis
            ax.plot(x, y, "o-", ms=4, lw=0.8)
            if span is not None and span[1] > span[0]:
                ax.set_xlim(span[0], span[1] + 0.02 * (span[1] - span[0]))
        else:
            ax.plot(x, y, lw=1.2)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("frames" if run.stage == "finetune" else "step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(run.name, fontsize=9)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def scaling_figure(rows: list[dict[str, Any]], out_png: Path) -> Path:
    """Success (%) against the BC budget (minutes) of the pipeline's ``scaling.json`` rows:
    overall solid with markers, easy / medium / hard dashed, one colour per agent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    for i, agent in enumerate(dict.fromkeys(r["agent"] for r in rows)):
        mine = sorted((r for r in rows if r["agent"] == agent), key=lambda r: r["budget_minutes"])
        x = [r["budget_minutes"] for r in mine]
        for d, style in (("overall", "o-"), ("easy", ":"), ("medium", "--"), ("hard", "-.")):
            y = [100 * r[f"success_{d}"] if r.get(f"success_{d}") is not None else np.nan
                 for r in mine]
            ax.plot(x, y, style, color=f"C{i}", lw=1.6 if d == "overall" else 0.9,
                    label=f"{agent} {d}")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("BC budget (minutes)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def labelled_scaling_rows(label: str, where: Path) -> list[dict[str, Any]]:
    """The rows of a pipeline root's ``scaling.json`` (or of that file), each agent renamed
    ``<agent> (<label>)``; a missing file raises naming ``scaling.<label>``."""
    path = where / "scaling.json" if where.is_dir() else where
    rows = read_json(path, f"scaling.{label}={where}: no {path} (the pipeline writes it with "
                           "budgets=[...] once every budget's evaluation ran)")
    return [{**r, "agent": f"{r['agent']} ({label})"} for r in rows]


def scaling_rows(rows: list[dict[str, Any]]) -> str:
    lines = ["| agent | budget (min) | BC steps | easy S | medium S | hard S | overall S / SPL |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in sorted(rows, key=lambda r: (r["agent"], r["budget_minutes"])):
        pct = {k: "-" if r.get(k) is None else f"{100 * r[k]:.1f}"
               for k in ("success_easy", "success_medium", "success_hard", "success_overall",
                         "spl_overall")}
        lines.append(f"| {r['agent']} | {r['budget_minutes']:g} | {r.get('steps', '-')} | "
                     f"{pct['success_easy']} | {pct['success_medium']} | {pct['success_hard']} | "
                     f"{pct['success_overall']} / {pct['spl_overall']} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- tables


def _pct(block: dict[str, Any] | None, key: str) -> str:
    if not block or key not in block:
        return "-"
    v = block[key]
    if isinstance(v, str) or v is None or not math.isfinite(float(v)):
        return "-"
    std = block.get(f"{key}_std")
    return f"{100 * v:.1f}" + (f" ± {100 * std:.1f}" if std is not None else "")


def navigation_tables(runs: list[Run]) -> str:
    """Table 1 / Table 2 (:func:`tsgm.eval.evaluate.tables`) with a row per evaluation run."""
    methods = [(r.name, lambda path, m, r=r: _pct(block_of(r.metrics, path), m)) for r in runs]
    sets = sorted({str(r.metrics.get("config", {}).get("episodes", "?")) for r in runs})
    return (f"Episode set(s): {', '.join(sets)}. Success within 1 m and SPL, %.\n\n"
            + tables(methods, episodes=[r.metrics.get("episodes", "-") for r in runs],
                     heading="###"))


def localization_rows(runs: list[Run]) -> str | None:
    """The paper's localisation measure of the evaluated agents that have a graph memory
    (``tsgm-evaluate``'s ``localization``: the highest-attention node, and the builder's
    current node, being the node created closest to the agent); None when no run has it."""
    runs = [r for r in runs if isinstance(r.metrics.get("localization"), dict)
            and "attention" in r.metrics["localization"]]
    if not runs:
        return None
    cols = DIFFICULTIES  # overall included
    lines = ["| Method | chosen node | steps | " + " | ".join(c.title() for c in cols) + " |",
             "| --- | --- | ---: |" + " ---: |" * len(cols)]
    for r in runs:
        loc = r.metrics["localization"]
        for key, label in (("attention", "highest attention"), ("current_node", "current node")):
            lines.append(f"| {r.name} | {label} | {loc.get('steps', '-')} | "
                         + " | ".join(_pct(loc[key], c) for c in cols) + " |")
    return ("Localisation, % of steps whose chosen image node is the one created closest to "
            "the agent (paper, hard episodes: 68.2 with object nodes, 38.5 without).\n\n"
            + "\n".join(lines) + "\n")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _kv_table(rows: list[tuple[str, Any]]) -> str:
    return "\n".join(["| figure | value |", "| --- | ---: |",
                      *[f"| {k} | {_fmt(v)} |" for k, v in rows if v is not None]]) + "\n"


def _training_rows(run: Run) -> list[tuple[str, Any]]:
    m = run.metrics
    if run.stage == "train":
        tr = m.get("train", {})
        val = m.get("val", {}) or {}
        return [("experiment", m.get("experiment")), ("steps", m.get("steps")),
                ("train episodes", m.get("train_episodes")),
                ("train action accuracy", tr.get("action_accuracy")),
                ("val action accuracy", val.get("action_accuracy")),
                ("val loss", val.get("loss")), ("samples/s", m.get("samples_per_second")),
                ("status", m.get("status"))]
    if run.stage == "finetune":
        return [("source", m.get("source")), ("updates", m.get("updates")),
                ("frames", m.get("frames")), ("success, first quarter", m.get("success_first")),
                ("success, last quarter", m.get("success_last")),
                ("SPL, last quarter", m.get("spl_last")), ("frames/s", m.get("sps")),
                ("approx_kl", m.get("approx_kl")),
                ("explained variance", m.get("explained_variance"))]
    if run.stage == "pretrain_object":
        return [("NMI (paper 0.839)", m.get("nmi")), ("purity (paper 0.878)", m.get("purity")),
                ("purity per house", m.get("purity_per_house")),
                ("tau_o (paper 0.8)", m.get("tau_o")), ("steps", m.get("steps"))]
    if run.stage == "pretrain_image":
        return [("precision@1 within 1 m", m.get("precision_at_1")),
                ("chance", m.get("precision_at_1_chance")), ("ROC AUC", m.get("roc_auc")),
                ("tau_i (paper 0.75)", m.get("tau_i")), ("steps", m.get("steps"))]
    if run.stage == "collect":
        return [(k, m.get(k)) for k in ("episodes", "steps", "shards", "steps_per_second",
                                        "seconds", "bytes") if k in m]
    return [(k, v) for k, v in m.items() if isinstance(v, (int, float, str))][:12]


# ----------------------------------------------------------------------------- the page


def build_report(runs: list[Run], out: Path, title: str = "tsgm report",
                 scaling: list[dict[str, Any]] | None = None) -> Path:
    """Write ``out/report.md`` (and its figures under ``out/figures``) for ``runs``, with the
    scaling section when ``scaling`` (the pipeline's ``scaling.json`` rows) is given."""
    out.mkdir(parents=True, exist_ok=True)
    fig_dir = out / "figures"
    parts = [f"# {title}\n", f"{len(runs)} runs.\n"]
    if scaling:
        png = scaling_figure(scaling, fig_dir / "scaling.png")
        parts.append("## Scaling: success against the BC budget\n\n" + scaling_rows(scaling)
                     + f"\n![scaling](figures/{png.name})\n")
    evals = [r for r in runs if r.stage == "evaluate"]
    if evals:
        parts.append("## Navigation\n\n" + navigation_tables(evals))
        loc = localization_rows(evals)
        if loc is not None:
            parts.append("### Localisation\n\n" + loc)
        for r in evals:
            figs = sorted((r.path / "figures").glob("*.png")) if (r.path / "figures").is_dir() \
                else []
            for f in figs[:4]:
                dst = fig_dir / f"{r.name}_{f.name}"
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(f, dst)
                parts.append(f"![{r.name} {f.stem}](figures/{dst.name})\n")
    order = ("collect", "pretrain_object", "pretrain_image", "train", "finetune")
    others = sorted((r for r in runs if r.stage != "evaluate"),
                    key=lambda r: (order.index(r.stage) if r.stage in order else len(order),
                                   str(r.path)))
    titles = {"collect": "Data", "pretrain_object": "Object encoder",
              "pretrain_image": "Image encoder", "train": "Behaviour cloning",
              "finetune": "PPO fine-tuning"}
    for r in others:
        parts.append(f"## {titles.get(r.stage, r.stage)}: `{r.name}`\n\n`{r.path}`\n\n"
                     + _kv_table(_training_rows(r)))
        png = learning_curves(r, fig_dir / f"{r.stage}_{r.name}_curves.png")
        if png is not None:
            parts.append(f"![{r.name} curves](figures/{png.name})\n")
    report = out / "report.md"
    report.write_text("\n".join(parts))
    return report


@stage_main("report")
def main(cfg: DictConfig) -> dict[str, Any]:
    from tsgm.utils import write_metrics

    out = run_dir()
    runs = [load_run(p) for p in cfg.runs]
    if cfg.root:
        runs += [r for r in find_runs(cfg.root) if r.path.resolve() != out.resolve()]
    extra = cfg.scaling or {}
    if not isinstance(extra, Mapping):
        raise ValueError(f"scaling={extra}: give a mapping of label to pipeline root, "
                         "e.g. 'scaling={today:outputs/scaling/today,cue:outputs/scaling/cue}'")
    if not runs and not extra:
        raise ValueError("no runs: give runs=[<run dir>,...], root=<directory of runs> or "
                         "scaling={label: <pipeline root>}")
    scaling_file = Path(cfg.root) / "scaling.json" if cfg.root else None
    scaling = (read_json(scaling_file, f"{scaling_file}: no scaling table")
               if scaling_file is not None and scaling_file.is_file() else [])
    for label, where in extra.items():
        scaling += labelled_scaling_rows(label, Path(where))
    report = build_report(runs, out, cfg.title, scaling or None)
    metrics = {"report": str(report), "runs": [str(r.path) for r in runs],
               "stages": sorted({r.stage for r in runs})}
    write_metrics(out, metrics)
    print(f"tsgm-report: {len(runs)} runs -> {report}")
    return metrics
