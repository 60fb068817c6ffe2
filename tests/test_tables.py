"""The paper's tables from six hand-made episode rows: every cell of Table 1 and Table 2 (an
empty cell is "-"), the per-house block, the report's copy of the tables, and the mean ± std
aggregation over two runs - all against values worked out by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tsgm.eval.aggregate import aggregate
from tsgm.eval.evaluate import markdown_tables, summarize
from tsgm.utils import write_metrics
from tsgm.viz.report import Run, navigation_tables

#: (house, difficulty, path type, success, SPL, soft SPL, steps)
EPISODES = [
    (1, "easy", "straight", 1, 0.8, 0.9, 20),
    (1, "easy", "curved", 0, 0.0, 0.3, 500),
    (2, "medium", "curved", 1, 0.5, 0.6, 60),
    (2, "easy", "straight", 1, 1.0, 1.0, 10),
    (3, "hard", "curved", 0, 0.0, 0.1, 500),
    (3, "hard", "curved", 1, 0.4, 0.5, 90),
]


def rows(episodes=EPISODES) -> list[dict]:
    return [{"episode_id": f"ep{i}", "house_seed": h, "difficulty": d, "path_type": t,
             "geodesic_distance": 3.0, "success": s, "spl": spl, "soft_spl": soft,
             "distance_to_goal": 0.5 if s else 2.5, "steps": steps, "collisions": i}
            for i, (h, d, t, s, spl, soft, steps) in enumerate(episodes)]


def table_rows(md: str, name: str) -> list[list[str]]:
    """The cells after the leading label cells of every row that names ``name``."""
    out = []
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if name in cells[:2]:
            out.append(cells)
    return out


# Table 1: easy = episodes 0, 1, 3: success 2/3, SPL (.8 + 0 + 1) / 3; medium = 2;
# hard = 4, 5: success 1/2, SPL .4 / 2; overall: 4/6, 2.7 / 6
TABLE1 = ["66.7", "60.0", "100.0", "50.0", "50.0", "20.0", "66.7", "45.0"]
# Table 2: straight = 0, 3 (both easy); curved: easy 1, medium 2, hard 4, 5, overall 2/4, .9/4
STRAIGHT = ["100.0", "90.0", "-", "-", "-", "-", "100.0", "90.0"]
CURVED = ["0.0", "0.0", "100.0", "50.0", "50.0", "20.0", "50.0", "22.5"]


def test_summary_blocks_by_hand():
    s = summarize(rows())
    assert s["easy"]["episodes"] == 3 and s["medium"]["episodes"] == 1
    assert s["overall"]["soft_spl"] == pytest.approx((0.9 + 0.3 + 0.6 + 1.0 + 0.1 + 0.5) / 6)
    assert s["overall"]["steps"] == pytest.approx(1180 / 6)
    assert s["hard"]["distance_to_goal"] == pytest.approx((2.5 + 0.5) / 2)
    assert s["easy"]["collisions"] == pytest.approx((0 + 1 + 3) / 3)
    assert s["path_type"]["curved"]["hard"]["episodes"] == 2
    assert s["path_type"]["straight"]["medium"]["episodes"] == 0
    assert math.isnan(s["path_type"]["straight"]["medium"]["success"])
    assert {h: (b["episodes"], b["success"]) for h, b in s["house"].items()} == {
        "1": (2, 0.5), "2": (2, 1.0), "3": (2, 0.5)}


def test_every_cell_of_table_1_and_table_2():
    md = markdown_tables(summarize(rows()), "agent")
    t1, t2 = md.split("## Table 2")
    assert table_rows(t1, "agent") == [["agent", *TABLE1]]
    assert table_rows(t2, "agent") == [["straight", "agent", *STRAIGHT],
                                       ["curved", "agent", *CURVED]]


def test_the_report_shows_the_same_cells_with_the_episode_count(tmp_path):
    run = Run(Path(tmp_path / "eval_agent"), "evaluate",
              {**summarize(rows()), "episodes": 6, "config": {"episodes": "test_mini"}})
    md = navigation_tables([run])
    t1, t2 = md.split("### Table 2")
    assert table_rows(t1, "eval_agent") == [["eval_agent", "6", *TABLE1]]
    assert table_rows(t2, "eval_agent") == [["straight", "eval_agent", "6", *STRAIGHT],
                                            ["curved", "eval_agent", "6", *CURVED]]


def test_mean_and_sample_std_over_two_runs(tmp_path):
    """Run B is run A with episode 0 failed (success 0, SPL 0). Per cell, mean ± sample std
    (ddof 1: |a - b| / sqrt 2) of the two runs' percentages."""
    b_episodes = [(1, "easy", "straight", 0, 0.0, 0.9, 20), *EPISODES[1:]]
    for seed, eps in ((0, EPISODES), (1, b_episodes)):
        config = {"agent": "checkpoint", "ckpt_path": "last.ckpt", "episodes": "test_mini",
                  "detector": "gt", "deterministic": False, "max_steps": 500, "seed": seed}
        write_metrics(tmp_path / "multirun" / str(seed),
                      {**summarize(rows(eps)), "episodes": 6, "agent": "checkpoint",
                       "config": config})
    result = aggregate([tmp_path / "multirun"])
    md = (tmp_path / "multirun" / "results.md").read_text()
    t1, t2 = md.split("## Table 2")
    # overall success 4/6 and 3/6; SPL 2.7/6 and 1.9/6; easy success 2/3 and 1/3, SPL .6, 1/3
    assert table_rows(t1, "checkpoint (2 seeds)") == [[
        "checkpoint (2 seeds)", "50.0 ± 23.6", "46.7 ± 18.9", "100.0 ± 0.0", "50.0 ± 0.0",
        "50.0 ± 0.0", "20.0 ± 0.0", "58.3 ± 11.8", "38.3 ± 9.4"]]
    # straight: easy success 1 and .5, SPL .9 and .5; no medium / hard straight episode: "-"
    straight, curved = table_rows(t2, "checkpoint (2 seeds)")
    assert straight[2:] == ["75.0 ± 35.4", "70.0 ± 28.3", "-", "-", "-", "-", "75.0 ± 35.4",
                            "70.0 ± 28.3"]
    assert curved[2:] == [c + " ± 0.0" for c in CURVED]
    (group,) = result["groups"]
    assert group["seeds"] == [0, 1]
    overall = group["overall"]["success"]
    assert overall["mean"] == pytest.approx(7 / 12) and overall["runs"] == 2
    assert overall["std"] == pytest.approx((1 / 6) / math.sqrt(2))
    saved = json.loads((tmp_path / "multirun" / "aggregate.json").read_text())
    assert saved["runs"] == 2


def test_where_the_episodes_ended_by_hand():
    """Success beside 'reached' (the path came within 1 m): episode 1 reached the goal without
    stopping there, so easy reaches 3 of 3 while succeeding 2 of 3; rows from a run older than
    the measure give '-'."""
    from tsgm.eval.evaluate import outcome_table

    new = [{**r, "reached": bool(r["success"]) or i == 1,
            "closest_distance_to_goal": 0.5 if r["success"] or i == 1 else 2.0}
           for i, r in enumerate(rows())]
    table = {cells[0]: cells[1:] for cells in
             ([c.strip() for c in line.strip("|").split("|")]
              for line in outcome_table(summarize(new)).splitlines() if line.startswith("| "))}
    # columns: easy (episodes 0, 1, 3), medium (2), hard (4, 5), overall
    assert table["success (%)"] == ["66.7", "100.0", "50.0", "66.7"]
    assert table["reached the 1 m radius (%)"] == ["100.0", "100.0", "50.0", "83.3"]
    assert table["closest distance (m)"] == ["0.50", "0.50", "1.25", "0.75"]
    assert table["final distance (m)"] == ["1.17", "0.50", "1.50", "1.17"]
    assert table["steps"] == ["176.7", "60.0", "295.0", "196.7"]
    old = outcome_table(summarize(rows()))
    assert "| reached the 1 m radius (%) | - | - | - | - |" in old


def test_across_checkpoints_groups_training_seeds_into_one_row(tmp_path):
    """Two trainings (two checkpoints) played with the same settings: by default two rows of
    one run each; with across_checkpoints one row, the mean of success 4/6 and 3/6 and the
    sample std |a - b| / sqrt 2."""
    b_episodes = [(1, "easy", "straight", 0, 0.0, 0.9, 20), *EPISODES[1:]]
    for k, eps in ((0, EPISODES), (1, b_episodes)):
        config = {"agent": "checkpoint", "ckpt_path": f"s{k}/last.ckpt", "episodes": "test_mini",
                  "detector": "gt", "deterministic": False, "max_steps": 500, "seed": 0}
        write_metrics(tmp_path / "runs" / f"s{k}",
                      {**summarize(rows(eps)), "episodes": 6, "agent": "checkpoint",
                       "config": config})
    assert len(aggregate([tmp_path / "runs"])["groups"]) == 2
    (group,) = aggregate([tmp_path / "runs"], across_checkpoints=True)["groups"]
    assert group["checkpoints"] == ["s0/last.ckpt", "s1/last.ckpt"]
    assert group["overall"]["success"]["mean"] == pytest.approx(7 / 12)
    assert group["overall"]["success"]["std"] == pytest.approx((1 / 6) / math.sqrt(2))
    t1 = (tmp_path / "runs" / "results.md").read_text().split("## Table 2")[0]
    label = "checkpoint (2 checkpoints, 2 runs)"
    assert table_rows(t1, label)[0][:2] == [label, "50.0 ± 23.6"]
    fresh = tmp_path / "new" / "agg"  # --out naming a directory not made yet
    aggregate([tmp_path / "runs"], out=fresh, across_checkpoints=True)
    assert (fresh / "results.md").read_text() == (tmp_path / "runs" / "results.md").read_text()
    assert json.loads((fresh / "aggregate.json").read_text())["runs"] == 2
