"""tsgm-evaluate: bounds, tables, resume, a trained checkpoint through the same path;
vectorised evaluation equals the sequential one; figures; mean ± std over seeds."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from omegaconf import OmegaConf
from PIL import Image

from stages import run_stage


@pytest.fixture
def trained_ckpt(smoke_checkpoint):
    """A tiny TSGM checkpoint: the session's shared ``tsgm-train preset=smoke`` run."""
    return smoke_checkpoint


def _cfg(**overrides):
    from tsgm.eval.evaluate import EvaluateConfig

    cfg = OmegaConf.structured(EvaluateConfig)
    cfg.progress = False
    for k, v in overrides.items():
        OmegaConf.update(cfg, k, v)
    return cfg


def _rows(out):
    with (out / "results.csv").open() as f:
        return list(csv.DictReader(f))


def test_oracle_smoke_writes_tables_and_resumes(tmp_path):
    out = tmp_path / "ev"
    res = run_stage("evaluate", ["preset=smoke", f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 3 and m["overall"]["success"] == 1.0 and m["overall"]["spl"] > 0.95
    assert m["easy"]["episodes"] == 3  # test_mini starts with its easy episodes
    # the oracle stops inside the radius it reached: reached = success, closest <= final
    assert m["overall"]["reached"] == 1.0
    assert m["overall"]["closest_distance_to_goal"] <= m["overall"]["distance_to_goal"] <= 1.0
    md = (out / "results.md").read_text()
    assert "Table 1" in md and "| oracle | 100.0 | 100.0 |" in md
    assert "| reached the 1 m radius (%) | 100.0 | - | - | 100.0 |" in md
    assert "| straight | oracle |" in md and "| curved | oracle |" in md
    assert len((out / "results.csv").read_text().splitlines()) == 4  # header + 3 episodes
    # resume: 2 more episodes, the first 3 are not run again
    lines = (out / "episodes.jsonl").read_text().splitlines()
    res = run_stage("evaluate", ["preset=smoke", "max_episodes=5", f"hydra.run.dir={out}"],
                    tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 5 and m["resumed"] == 3 and m["evaluated"] == 2
    assert (out / "episodes.jsonl").read_text().splitlines()[:3] == lines


def test_random_is_the_lower_bound(tmp_path):
    """Uniform random actions on 6 easy episodes (1.5-3 m): a STOP comes within about four
    steps, long before the agent reaches 1 m of the goal, so nearly every episode fails."""
    from tsgm.eval.evaluate import evaluate

    m = evaluate(_cfg(agent="random", max_episodes=6), tmp_path)
    assert m["episodes"] == 6
    assert m["overall"]["success"] <= 0.5 and m["overall"]["spl"] < 0.5
    assert m["overall"]["steps"] < 20


def test_checkpoint_agent_needs_a_checkpoint(tmp_path):
    from tsgm.eval.evaluate import evaluate

    with pytest.raises(ValueError, match="needs ckpt_path"):
        evaluate(_cfg(agent="checkpoint"), tmp_path)
    with pytest.raises(FileNotFoundError, match="no checkpoint at /nope/last.ckpt"):
        evaluate(_cfg(agent="checkpoint", ckpt_path="/nope/last.ckpt"), tmp_path)


def test_trained_checkpoint_runs_through_the_evaluator(tmp_path, trained_ckpt):
    """The argmax smoke agent on one episode, cut at max_steps=20: it never calls STOP (its
    two training episodes have one STOP step each), so the episode is truncated at exactly 20
    steps, unsuccessful, and every act after the first node is scored for localisation."""
    from tsgm.eval.evaluate import evaluate

    out = tmp_path / "ev"
    out.mkdir()
    m = evaluate(_cfg(agent="checkpoint", ckpt_path=str(trained_ckpt), max_episodes=1,
                      max_steps=20, deterministic=True), out)
    assert m["episodes"] == 1
    (row,) = _rows(out)
    assert row["stopped"] == "False" and int(row["steps"]) == 20, row
    assert m["overall"]["steps"] == 20 and m["overall"]["success"] == 0.0
    assert m["overall"]["spl"] == 0.0
    assert "| last.ckpt |" in (out / "results.md").read_text()
    # the paper's localisation measure: every act after the first node is scored
    assert int(row["loc_steps"]) == 20
    loc = m["localization"]
    assert loc["steps"] == 20
    assert loc["attention"]["overall"] == int(row["loc_attention_correct"]) / 20
    assert loc["current_node"]["overall"] == int(row["loc_current_node_correct"]) / 20
    assert "## Localisation" in (out / "results.md").read_text()
    # p(STOP) and s^ by distance: one entry per act, all 20 of them; argmax never stopped, so
    # no step had p(STOP) >= 0.5 (STOP would have been the argmax)
    prof = m["stop_profile"]
    assert sum(r["steps"] for r in prof) == 20
    assert all(r["p_stop_at_least_half"] in (None, 0.0) for r in prof)
    assert (out / "stop_profile.png").is_file()


def test_agent_localization_scores_attention_and_current_node():
    """Hand-made steps of two lanes: the top-attention node and the current node are each
    right only when they are the node created closest to the agent; idle lanes and an
    all-null attention (no node chosen) are handled."""
    import torch

    from tsgm.eval.localization import AgentLocalization, summarize_agent_localization
    from tsgm.memory import GraphEvent

    NEW, STAY = int(GraphEvent.NEW_NODE), int(GraphEvent.STAY)
    loc = AgentLocalization(num_lanes=2, max_image_nodes=4)
    loc.start([0, 1])
    nan = [np.nan, np.nan]
    steps = [  # events, current node, attention (B, 4), positions, what lane 0 gets right
        ([NEW, NEW], [0, 0], [[1, 0, 0, 0], [0, 0, 0, 0]], [[0, 0], [5, 5]]),  # both right
        ([NEW, STAY], [1, 0], [[.7, .3, 0, 0], [1, 0, 0, 0]], [[1, 0], nan]),  # attention wrong
        ([STAY, STAY], [1, 0], [[.9, .1, 0, 0], [1, 0, 0, 0]], [[.2, 0], nan]),  # node wrong
    ]
    for events, node, att, pos in steps:
        pos = np.asarray(pos, dtype=float)
        loc.record(torch.tensor(events), torch.tensor(node), torch.tensor(att), np.nan_to_num(pos),
                   ~np.isnan(pos).any(1))
    keys = ("loc_attention_correct", "loc_current_node_correct", "loc_steps")
    assert [loc.row(0)[k] for k in keys] == [2, 2, 3]
    # lane 1: one scored step, its attention all on the null token: no node chosen
    assert [loc.row(1)[k] for k in keys] == [0, 1, 1]
    assert loc.row(0)["loc_revisit_steps"] == 0  # three steps: none 20 steps back
    rows = [{"difficulty": "easy", **loc.row(0)}, {"difficulty": "hard", **loc.row(1)}]
    summary = summarize_agent_localization(rows)
    assert summary["attention"]["overall"] == pytest.approx(2 / 4)
    assert summary["current_node"]["overall"] == pytest.approx(3 / 4)
    assert summary["attention"]["hard"] == 0 and np.isnan(summary["attention"]["medium"])
    loc.start([0])  # a new episode on lane 0: its nodes and counts are gone, lane 1's stay
    assert loc.row(0)["loc_steps"] == 0 and loc.row(1)["loc_steps"] == 1
    assert not loc.recorder.mask[0].any() and loc.recorder.mask[1, 0]
    assert summarize_agent_localization([{"difficulty": "easy"}]) is None


def test_agent_localization_scores_revisit_steps_beside_the_chance_choices():
    """One lane, revisits within 0.3 m of a place stood on 2+ steps earlier. Nodes 0 at x = 0
    (step 0) and 1 at x = 2 (step 1); step 2 at x = 1 is no revisit (x = 0 is 1 m away); step 3
    back at x = 0.1 is one: the builder's node (0) and the attention (node 0) are right, a
    random valid node is right half the time, the newest (node 1) is wrong."""
    import torch

    from tsgm.eval.localization import AgentLocalization, summarize_agent_localization
    from tsgm.memory import GraphEvent

    NEW, STAY, LOC = (int(GraphEvent.NEW_NODE), int(GraphEvent.STAY),
                      int(GraphEvent.LOCALIZED))
    loc = AgentLocalization(1, 4, revisit_radius=0.3, revisit_min_age=2)
    loc.start([0])
    for event, node, att, x in ((NEW, 0, [1, 0, 0, 0], 0.0), (NEW, 1, [0, 1, 0, 0], 2.0),
                                (STAY, 1, [0, 1, 0, 0], 1.0), (LOC, 0, [.8, .2, 0, 0], 0.1)):
        loc.record(torch.tensor([event]), torch.tensor([node]), torch.tensor([att]),
                   np.array([[x, 0.0]]), np.array([True]))
    row = loc.row(0)
    assert row["loc_revisit_steps"] == 1 and row["loc_revisit_attention_correct"] == 1
    assert row["loc_revisit_current_node_correct"] == 1
    assert row["loc_revisit_random_node"] == pytest.approx(0.5)
    assert row["loc_revisit_newest_node"] == 0
    rev = summarize_agent_localization([{"difficulty": "easy", **row}])["revisit"]
    assert rev == {"attention_correct": 1.0, "current_node_correct": 1.0, "random_node": 0.5,
                   "newest_node": 0.0, "steps": 1}


@pytest.mark.parametrize("rule", ["stop_threshold", "goal_sensor_threshold"])
def test_stop_rule_through_the_evaluator(tmp_path, trained_ckpt, rule):
    """stop_threshold / goal_sensor_threshold: STOP as soon as p(STOP) / the goal sensor's
    estimate (both > 0) reaches it. A threshold no estimate misses (1e-9) stops at the first
    step, and the run records the rule; the same agent without a rule never stops in 20 steps
    (the test above)."""
    from tsgm.eval.evaluate import evaluate

    out = tmp_path / "ev"
    out.mkdir()
    m = evaluate(_cfg(agent="checkpoint", ckpt_path=str(trained_ckpt), max_episodes=1,
                      max_steps=20, deterministic=True, **{rule: 1e-9}), out)
    (row,) = _rows(out)
    assert row["stopped"] == "True" and int(row["steps"]) == 1, row
    assert m["overall"]["steps"] == 1
    assert m[rule] == 1e-9


def test_graph_rules_change_how_a_trained_agent_builds_its_memory(trained_ckpt):
    """graph_rules over the checkpoint's own: with tau_i = tau_o = -1 and an empty CO passing,
    every view passes Algorithm 1's localisation test against the current node (any cosine is
    >= -1; every detection matches, so CO = 1, or there are none), so the graph never grows
    past its first node in 12 steps. Bad rules are refused by name before any step."""
    import gymnasium as gym

    import tsgm.env  # noqa: F401
    from tsgm.eval.evaluate import CheckpointAgent, run_episode

    rules = {"image_threshold": -1.0, "object_threshold": -1.0, "co_threshold": 0.0,
             "empty_co_passes": True}
    env = gym.make("tsgm/ImageGoalNav-v0", episodes="test_mini", max_steps=12)
    try:
        agent = CheckpointAgent(str(trained_ckpt), True, 0, 1, graph_rules=rules)
        row = run_episode(env, agent, 0, 0)
        assert int(row["steps"]) == 12  # the smoke agent never stops (the test above)
        assert agent.state.graph.image_mask[0].sum().item() == 1
        plain = CheckpointAgent(str(trained_ckpt), True, 0, 1)
        run_episode(env, plain, 0, 0)
        assert plain.state.graph.image_mask[0].sum().item() > 1  # its own tau_i: it adds nodes
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"unknown rule\(s\) \['co_thresold'\]"):
        CheckpointAgent(str(trained_ckpt), True, 0, 1, graph_rules={"co_thresold": 0.5})
    with pytest.raises(ValueError, match="co_threshold must be a number, got 'high'"):
        CheckpointAgent(str(trained_ckpt), True, 0, 1, graph_rules={"co_threshold": "high"})
    from tsgm.models.checkpoint import with_graph_rules

    blind = {"hyper_parameters": {"model": {"memory": {"type": "none"}}}, "state_dict": {}}
    with pytest.raises(ValueError, match="the agent of rgbd.ckpt has no graph memory"):
        with_graph_rules(blind, {"co_threshold": 0.5}, "rgbd.ckpt")
    assert with_graph_rules(blind, {}, "rgbd.ckpt") == blind


def test_graph_rules_on_the_command_line(tmp_path, trained_ckpt):
    """+graph_rules.<rule>=v reaches the agent and the run's record; a misspelt rule fails
    naming it, before an episode is written."""
    out = tmp_path / "a"
    res = run_stage("evaluate", ["agent=checkpoint", f"ckpt_path={trained_ckpt}",
                                 "max_episodes=1", "max_steps=5", "+graph_rules.co_threshold=0.5",
                                 f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["graph_rules"] == {"co_threshold": 0.5}
    assert "{'co_threshold': 0.5}" in (out / "results.md").read_text()
    bad = tmp_path / "b"
    res = run_stage("evaluate", ["agent=checkpoint", f"ckpt_path={trained_ckpt}",
                                 "+graph_rules.co_thresold=0.5", f"hydra.run.dir={bad}"], tmp_path)
    assert res.returncode != 0 and "co_thresold" in res.stderr
    assert not (bad / "episodes.jsonl").exists()


def test_a_goal_similarity_rule_needs_an_agent_with_the_cue(tmp_path, trained_ckpt):
    from tsgm.eval.evaluate import evaluate

    with pytest.raises(ValueError, match="goal_similarity_gate=0.5: the agent of .* has no "
                                         "goal similarity"):
        evaluate(_cfg(agent="checkpoint", ckpt_path=str(trained_ckpt), max_episodes=1,
                      goal_similarity_gate=0.5), tmp_path)
    assert not (tmp_path / "episodes.jsonl").exists()


def test_bad_settings_name_the_field(tmp_path):
    res = run_stage("evaluate", ["num_env=2", f"hydra.run.dir={tmp_path / 'a'}"], tmp_path)
    assert res.returncode != 0 and "num_env" in res.stderr  # the typed schema rejects it
    res = run_stage("evaluate", ["preset=smoke", "num_envs=2", "vector=fork",
                                 f"hydra.run.dir={tmp_path / 'b'}"], tmp_path)
    assert res.returncode != 0 and "vector='fork'" in res.stderr
    res = run_stage("evaluate", ["preset=smoke", "stop_threshold=0",
                                 f"hydra.run.dir={tmp_path / 'c'}"], tmp_path)
    assert res.returncode != 0 and "stop_threshold=0" in res.stderr
    res = run_stage("evaluate", ["preset=smoke", "goal_sensor_threshold=2",
                                 f"hydra.run.dir={tmp_path / 'd'}"], tmp_path)
    assert res.returncode != 0 and "goal_sensor_threshold=2" in res.stderr
    res = run_stage("evaluate", ["preset=smoke", "goal_similarity_gate=-2",
                                 f"hydra.run.dir={tmp_path / 'e'}"], tmp_path)
    assert res.returncode != 0 and "goal_similarity_gate=-2" in res.stderr


@pytest.mark.parametrize("agent", ["oracle", "random", "checkpoint"])
def test_vector_evaluation_equals_sequential(tmp_path, trained_ckpt, agent):
    """2 sync envs give the same row per episode as one env, and resume from episodes.jsonl."""
    from tsgm.eval.evaluate import evaluate

    common = {"agent": agent, "max_episodes": 4, "max_steps": 12}
    if agent == "checkpoint":
        common |= {"ckpt_path": str(trained_ckpt), "deterministic": True}
    seq, vec = tmp_path / "seq", tmp_path / "vec"
    seq.mkdir()
    vec.mkdir()
    evaluate(_cfg(**common), seq)
    m = evaluate(_cfg(**common | {"max_episodes": 1}, num_envs=2, vector="sync"), vec)
    assert m["num_envs"] == 1  # never more lanes than episodes to play
    # resume: episodes 1-3 over 2 lanes (the first lane to finish takes the third)
    m = evaluate(_cfg(**common, num_envs=2, vector="sync"), vec)
    assert m["resumed"] == 1 and m["evaluated"] == 3 and m["num_envs"] == 2
    assert _rows(seq) == _rows(vec)
    assert [r["index"] for r in _rows(seq)] == ["0", "1", "2", "3"]


def test_vector_figures_draw_the_graph(tmp_path, trained_ckpt):
    """figures=2 over 2 lanes: the checkpoint agent's graph drawn (blue image nodes, pink
    object nodes) on the top-down map, a GIF with video=true."""
    from tsgm.eval.evaluate import evaluate

    out = tmp_path / "fig"
    out.mkdir()
    m = evaluate(_cfg(agent="checkpoint", ckpt_path=str(trained_ckpt), max_episodes=3,
                      max_steps=12, num_envs=2, vector="sync", figures=2, video=True,
                      video_every=3), out)
    pngs = sorted((out / "figures").glob("*.png"))
    assert [p.name[:6] for p in pngs] == ["ep0000", "ep0001"]
    assert len(list((out / "figures").glob("*.gif"))) == 2 and len(m["figures"]) == 4
    png = np.asarray(Image.open(pngs[0]).convert("RGB")).astype(int)
    blue = (abs(png - [0x2A, 0x6F, 0xDB]) < 12).all(-1)
    pink = (abs(png - [0xF0, 0x6E, 0xAA]) < 12).all(-1)
    assert blue.sum() > 30 and pink.sum() > 10
    assert Image.open(sorted((out / "figures").glob("*.gif"))[0]).n_frames >= 3


def test_aggregate_mean_std_over_seeds(tmp_path):
    """Two real runs (random agent, seeds 0 and 1) laid out as a Hydra multirun -> one row of
    mean ± std per table cell."""
    from tsgm.eval.aggregate import aggregate, main
    from tsgm.eval.evaluate import evaluate
    from tsgm.utils import write_metrics

    root = tmp_path / "multirun"
    runs = []
    for seed in (0, 1):
        out = root / str(seed)
        out.mkdir(parents=True)
        m = evaluate(_cfg(agent="random", max_episodes=2, max_steps=30, seed=seed), out)
        write_metrics(out, m)
        runs.append(m)
    result = aggregate([root])
    (g,) = result["groups"]
    assert g["seeds"] == [0, 1] and g["episodes"] == 2
    soft = [r["overall"]["soft_spl"] for r in runs]
    assert g["overall"]["soft_spl"]["mean"] == pytest.approx(np.mean(soft))
    assert g["overall"]["soft_spl"]["std"] == pytest.approx(np.std(soft, ddof=1))
    md = (root / "results.md").read_text()
    assert "| random (2 seeds) |" in md and "±" in md and "Table 2" in md
    assert (root / "aggregate.json").exists()
    with pytest.raises(ValueError, match="is a run directory"):
        main([str(root / "0")])


def test_resume_drops_a_torn_line_and_refuses_another_set(tmp_path):
    from tsgm.eval.evaluate import evaluate

    out = tmp_path / "ev"
    out.mkdir()
    evaluate(_cfg(max_episodes=2), out)
    with (out / "episodes.jsonl").open("a") as f:
        f.write('{"episode_id": "test-0')  # killed mid-write
    m = evaluate(_cfg(max_episodes=3, num_envs=2, vector="sync"), out)
    assert m["resumed"] == 2 and m["evaluated"] == 1
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(line)["index"] for line in lines] == [0, 1, 2]
    other = tmp_path / "other"
    other.mkdir()
    (other / "episodes.jsonl").write_text(json.dumps({"index": 0, "episode_id": "val-1"}) + "\n")
    with pytest.raises(ValueError, match="resume into a fresh hydra.run.dir"):
        evaluate(_cfg(max_episodes=1), other)


def test_resume_refuses_rows_played_with_other_settings(tmp_path, trained_ckpt):
    """A run directory's finished episodes count only for the settings they were played with:
    another seed, stop rule or a retrained checkpoint at the same path is refused by name, and
    the finished rows are kept; settings that do not change an episode (num_envs, max_episodes,
    an oracle's deterministic flag) resume."""
    import torch

    from tsgm.eval.evaluate import PLAYED_WITH_FILE, evaluate

    out = tmp_path / "random"
    out.mkdir()
    evaluate(_cfg(agent="random", max_episodes=2, max_steps=10), out)
    log = (out / "episodes.jsonl").read_text()
    with pytest.raises(ValueError, match=r"seed: 0 there, 1 now.*fresh hydra.run.dir"):
        evaluate(_cfg(agent="random", max_episodes=3, max_steps=10, seed=1), out)
    with pytest.raises(ValueError, match="max_steps: 10 there, 11 now"):
        evaluate(_cfg(agent="random", max_episodes=3, max_steps=11), out)
    assert (out / "episodes.jsonl").read_text() == log  # nothing lost, nothing added
    m = evaluate(_cfg(agent="random", max_episodes=3, max_steps=10, num_envs=2, vector="sync",
                      deterministic=False), out)  # the random agent has no argmax
    assert m["resumed"] == 2 and m["evaluated"] == 1

    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(trained_ckpt.read_bytes())
    out = tmp_path / "ckpt"
    out.mkdir()
    common = {"agent": "checkpoint", "ckpt_path": str(ckpt), "max_steps": 8}
    evaluate(_cfg(**common, max_episodes=1), out)
    assert json.loads((out / PLAYED_WITH_FILE).read_text())["deterministic"] is True
    with pytest.raises(ValueError, match="deterministic: True there, False now"):
        evaluate(_cfg(**common, max_episodes=2, deterministic=False), out)
    with pytest.raises(ValueError, match=r"graph_rules: \{\} there, \{'co_threshold': 0.5\} now"):
        evaluate(_cfg(**common, max_episodes=2, graph_rules={"co_threshold": 0.5}), out)
    state = torch.load(ckpt, weights_only=True)  # "retrained": one weight changed, same path
    name = next(k for k, v in state["state_dict"].items() if v.is_floating_point())
    state["state_dict"][name] = state["state_dict"][name] + 1.0
    torch.save(state, ckpt)
    with pytest.raises(ValueError, match="ckpt_sha256: '[0-9a-f]{64}' there"):
        evaluate(_cfg(**common, max_episodes=2), out)
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 1


def test_stop_profile_bins_by_hand():
    import math
    from types import SimpleNamespace

    import torch

    from tsgm.eval.evaluate import StopProfile

    prof = StopProfile()
    ln3 = math.log(3)
    # lane 0: logits (ln 3, 0, 0, 0) -> p(STOP) = 3 / 6 = 0.5; lane 1: uniform -> 0.25; lane 2
    # idle (NaN distance): not counted
    logits = torch.tensor([[[ln3, 0, 0, 0]], [[0.0, 0, 0, 0]], [[9.0, 0, 0, 0]]])
    out = SimpleNamespace(logits=logits,
                          goal_sensor=torch.tensor([[0.9], [0.2], [0.5]]))
    prof.add(SimpleNamespace(out=out), np.array([0.3, 1.5, np.nan]))
    prof.add(SimpleNamespace(out=out), np.array([0.7, 9.0, 2.0]))
    rows = {r["distance"]: r for r in prof.summary()}
    assert rows["0-0.5 m"]["steps"] == 1 and rows["0-0.5 m"]["p_stop"] == pytest.approx(0.5)
    assert rows["0-0.5 m"]["p_stop_at_least_half"] == 1.0
    assert rows["0.5-1 m"]["goal_sensor"] == pytest.approx(0.9)
    assert rows["1-2 m"]["p_stop"] == pytest.approx(0.25)
    assert rows["2-4 m"]["p_stop"] > 0.99  # lane 2 at 2.0 m: the 2-4 m bin (edges left-closed)
    assert rows["4-inf m"]["steps"] == 1 and rows["4-inf m"]["p_stop_at_least_half"] == 0.0
    assert rows["1-2 m"]["goal_similarity"] is None  # an agent without the cue
    assert StopProfile().summary() is None
    prof.add(SimpleNamespace(out=None), np.array([1.0]))  # agents without outputs: nothing
    cue = StopProfile()  # with the cue: the mean cosine per bin (0.3 m: (0.9 + 0.7) / 2)
    out = SimpleNamespace(logits=logits[:2], goal_sensor=torch.tensor([[0.9], [0.2]]),
                          goal_similarity=torch.tensor([[0.9], [0.1]]))
    cue.add(SimpleNamespace(out=out), np.array([0.3, 5.0]))
    out = SimpleNamespace(**{**vars(out), "goal_similarity": torch.tensor([[0.7], [-0.3]])})
    cue.add(SimpleNamespace(out=out), np.array([0.4, 6.0]))
    rows = {r["distance"]: r for r in cue.summary()}
    assert rows["0-0.5 m"]["goal_similarity"] == pytest.approx(0.8)
    assert rows["4-inf m"]["goal_similarity"] == pytest.approx(-0.1)
    assert rows["1-2 m"]["goal_similarity"] is None  # no step there


def test_a_bad_thread_count_is_refused_before_anything_is_played(tmp_path):
    from tsgm.eval.evaluate import evaluate

    with pytest.raises(ValueError, match=r"num_threads=0: must be >= 1"):
        evaluate(_cfg(agent="random", max_episodes=1, num_threads=0), tmp_path)
    assert not (tmp_path / "episodes.jsonl").exists()
