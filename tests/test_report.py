"""``tsgm-report``: real stage runs (a random-agent evaluation, a smoke PPO run) gathered on one
page with the paper's tables and learning curves; bad inputs named."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from stages import run_stage
from tsgm.viz.report import CURVES, build_report, find_runs, load_run, read_csv_log


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("report") / "pipeline"
    res = run_stage("evaluate", ["agent=random", "episodes=test_mini", "max_episodes=2",
                                 "progress=false", f"hydra.run.dir={root / 'eval_random'}"],
                    root.parent)
    assert res.returncode == 0, res.stderr[-2000:]
    res = run_stage("finetune", ["preset=smoke", f"hydra.run.dir={root / 'ppo'}"], root.parent)
    assert res.returncode == 0, res.stderr[-2000:]
    return root


def test_report_gathers_tables_and_curves(runs, tmp_path):
    found = find_runs(runs)
    assert sorted((r.name, r.stage) for r in found) == [("eval_random", "evaluate"),
                                                         ("ppo", "finetune")]
    report = build_report(found, tmp_path / "out", "demo")
    text = report.read_text()
    assert "### Table 1" in text and "### Table 2" in text
    row = next(line for line in text.splitlines() if line.startswith("| eval_random |"))
    assert row.split("|")[2].strip() == "2"  # episodes
    assert "## PPO fine-tuning: `ppo`" in text and "frames/s" in text
    png = tmp_path / "out" / "figures" / "finetune_ppo_curves.png"
    # one 3.6 x 2.8 in panel at 110 dpi per finetune curve that the CSV log has values for
    with open(runs / "ppo" / "csv" / "metrics.csv", newline="") as f:
        logged = {k for row in csv.DictReader(f) for k, v in row.items() if v}
    panels = [k for k in CURVES["finetune"] if k in logged]
    assert panels
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert img.shape == (round(2.8 * 110), round(3.6 * 110) * len(panels), 3)
    assert img.std() > 10  # a real picture, not a blank
    ink = (img < 200).any(-1)  # axes, text and curves on a white figure
    assert 0.01 < ink.mean() < 0.5
    # every panel has its curve drawn (matplotlib's first colour, C0 = #1f77b4)
    curve = (np.abs(img - [31, 119, 180]).max(-1) < 40)
    width = img.shape[1] // len(panels)
    assert all(curve[:, i * width:(i + 1) * width].sum() > 50 for i in range(len(panels)))
    assert "figures/finetune_ppo_curves.png" in text
    series = read_csv_log(runs / "ppo" / "csv" / "metrics.csv")
    assert len(series["ppo/sps"][0]) == 2  # one point per update


def test_report_shows_the_localisation_of_agents_that_have_it(runs, tmp_path):
    """An evaluation whose metrics carry the agent localisation measure gets rows in a
    Localisation table; the random agent (no graph) has none."""
    import shutil

    tsgm = tmp_path / "eval_tsgm"
    shutil.copytree(runs / "eval_random", tsgm)
    m = json.loads((tsgm / "metrics.json").read_text())
    m["localization"] = {
        "attention": {"easy": 0.5, "medium": 0.25, "hard": 0.125, "overall": 0.3},
        "current_node": {"easy": 1.0, "medium": 0.9, "hard": 0.8, "overall": 0.9}, "steps": 40}
    (tsgm / "metrics.json").write_text(json.dumps(m))
    page = build_report([load_run(runs / "eval_random"), load_run(tsgm)], tmp_path / "o")
    text = page.read_text()
    assert "### Localisation" in text
    assert "| Method | chosen node | steps | Easy | Medium | Hard | Overall |" in text
    rows = [line for line in text.splitlines() if line.startswith("| eval_tsgm | ")
            and ("attention" in line or "current node" in line)]
    assert [r.split("|")[4:8] for r in rows] == [[" 50.0 ", " 25.0 ", " 12.5 ", " 30.0 "],
                                                 [" 100.0 ", " 90.0 ", " 80.0 ", " 90.0 "]]
    assert not any(line.startswith("| eval_random | highest") for line in text.splitlines())
    alone = build_report([load_run(runs / "eval_random")], tmp_path / "p").read_text()
    assert "### Localisation" not in alone


def test_report_stage_standalone_and_bad_inputs(runs, tmp_path):
    out = tmp_path / "rep"
    res = run_stage("report", [f"root={runs}", f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((out / "metrics.json").read_text())["stages"] == ["evaluate", "finetune"]
    with pytest.raises(FileNotFoundError, match="no metrics.json"):
        load_run(tmp_path / "nowhere")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad/metrics.json: not valid JSON"):
        load_run(bad)


def test_a_single_validation_point_is_a_marker_at_its_step(tmp_path):
    """A BC log with training points at steps 0..99 and one validation point at step 51: the
    val panel spans the training steps and draws the point as a marker near 51 % of the axis,
    not a line over the whole panel (what a lone point plotted as a line looked like)."""
    from tsgm.viz.report import Run, learning_curves

    run_dir = tmp_path / "train_x"
    (run_dir / "csv").mkdir(parents=True)
    with (run_dir / "csv" / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["step", "train/loss", "val/loss"])
        w.writeheader()
        for step in range(100):
            w.writerow({"step": step, "train/loss": 2.0 - step / 100})
        w.writerow({"step": 51, "val/loss": 1.2})
    png = learning_curves(Run(run_dir, "train", {}), tmp_path / "c.png")
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    panel = img[:, img.shape[1] // 2:]  # the second panel: val/loss
    blue = np.abs(panel - [31, 119, 180]).max(-1) < 40
    cols = np.nonzero(blue.any(0))[0]
    assert 0 < len(cols) < 15  # a marker a few pixels wide
    train = np.abs(img[:, : img.shape[1] // 2] - [31, 119, 180]).max(-1) < 40
    t_cols = np.nonzero(train.any(0))[0]  # the training curve spans the axis: its extent
    frac = (cols.mean() - t_cols.min()) / (t_cols.max() - t_cols.min())
    assert 0.4 < frac < 0.62


def test_a_scaling_table_becomes_a_section_with_a_success_by_budget_figure(tmp_path):
    rows = [{"agent": "tsgm", "budget_minutes": b, "steps": s, "success_overall": o,
             "spl_overall": o * 0.9, "success_easy": e, "success_medium": 0.0,
             "success_hard": 0.0} for b, s, o, e in ((15.0, 600, 0.1, 0.3),
                                                      (30.0, 1200, 0.2, 0.6))]
    text = build_report([], tmp_path / "out", "scaling", scaling=rows).read_text()
    assert "## Scaling: success against the BC budget" in text
    assert "| tsgm | 30 | 1200 | 60.0 | 0.0 | 0.0 | 20.0 / 18.0 |" in text
    img = np.asarray(Image.open(tmp_path / "out" / "figures" / "scaling.png").convert("RGB"))
    line = (np.abs(img.astype(int) - [31, 119, 180]).max(-1) < 40)  # tsgm in C0
    assert line.sum() > 100  # the curves are drawn, not only the axes


def test_two_pipeline_roots_scaling_curves_share_one_figure_labelled(tmp_path):
    """``scaling={today: root, cue: root}``: each root's rows appear with the agent labelled,
    both curves are drawn (C0 and C1), and a root without scaling.json is named."""
    for label, success in (("today", (0.1, 0.2)), ("cue", (0.3, 0.5))):
        (tmp_path / label).mkdir()
        rows = [{"agent": "tsgm", "budget_minutes": b, "steps": int(40 * b),
                 "success_overall": o, "spl_overall": o / 2, "success_easy": o,
                 "success_medium": o, "success_hard": o}
                for b, o in zip((15.0, 30.0), success, strict=True)]
        (tmp_path / label / "scaling.json").write_text(json.dumps(rows))
    out = tmp_path / "rep"
    res = run_stage("report", [f"scaling={{today:{tmp_path / 'today'},cue:{tmp_path / 'cue'}}}",
                               f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    text = (out / "report.md").read_text()
    assert "| tsgm (today) | 30 | 1200 | 20.0 | 20.0 | 20.0 | 20.0 / 10.0 |" in text
    assert "| tsgm (cue) | 15 | 600 | 30.0 | 30.0 | 30.0 | 30.0 / 15.0 |" in text
    img = np.asarray(Image.open(out / "figures" / "scaling.png").convert("RGB")).astype(int)
    for rgb in ([31, 119, 180], [255, 127, 14]):  # matplotlib's C0 (today) and C1 (cue)
        assert (np.abs(img - rgb).max(-1) < 40).sum() > 100
    res = run_stage("report", [f"scaling={{gone:{tmp_path / 'nowhere'}}}",
                               f"hydra.run.dir={tmp_path / 'rep2'}"], tmp_path)
    assert res.returncode != 0 and "scaling.gone=" in res.stderr
    res = run_stage("report", [f"scaling=[{tmp_path / 'cue'}]", f"hydra.run.dir={tmp_path / 'r3'}"],
                    tmp_path)
    assert res.returncode != 0 and "give a mapping of label to pipeline root" in res.stderr
