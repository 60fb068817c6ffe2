"""The PPO stage ``tsgm-finetune``: two updates on a tiny config (rollout replay exact, PPO
diagnostics logged, checkpoints an evaluator loads), resume, the NaN guard, errors that name
the field, starting from a BC checkpoint, GAE, the per-step-goal and lane-subset paths of the
agent, the multi-house env; and (slow) PPO raising success on a tiny house."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

import tsgm.env  # noqa: F401  (registers the env)
from stages import compose_stage, run_stage
from tsgm.models.checkpoint import build_agent, load_agent
from tsgm.rl.envs import env_kwargs, make_env
from tsgm.rl.ppo import (
    NonFiniteLossError,
    finetune,
    learning_rates,
    pooled_explained_variance,
    split_optimizer_groups,
    window_success,
)
from tsgm.rl.storage import compute_gae

torch.set_num_threads(1)


def ft_cfg(out: Path, *overrides: str):
    return compose_stage("finetune", out, *overrides)


def test_goal_directed_options_replay_exactly_in_ppo(tmp_path):
    """The rollout's act (goal embeddings, goal objects and frozen goal features cached per
    lane) and the update's replay (per-step goals, one per episode segment) agree with the
    goal-object queries, early fusion, the node-age and goal-similarity cues and fed-back aux
    heads on."""
    out = tmp_path / "run"
    m = finetune(ft_cfg(out, "preset=smoke", "seed=1", "model.goal_objects=true",
                        "model.fusion=early", "model.node_age=true", "model.goal_similarity=true",
                        "model.policy.aux_from=context", "model.policy.feed_aux=true"), out)
    assert m["updates"] == 2
    for row in m["history"]:
        assert row["replay_logprob_error"] < 1e-4


def test_two_updates_replay_exact_diagnostics_and_checkpoint(tmp_path):
    out = tmp_path / "run"
    m = finetune(ft_cfg(out, "preset=smoke", "seed=1"), out)
    assert m["updates"] == 2 and m["frames"] == 2 * 2 * 8 and m["sps"] > 0
    assert m["source"] == "scratch" and m["descriptor_fit_frames"] == 16
    p = m["config"]["ppo"]
    for row in m["history"]:
        # the update's replay of the stored rollout rebuilds the graphs the agent acted on
        assert row["replay_logprob_error"] < 1e-4
        # the logged terms are minibatch means of the one loss that was minimised
        assert row["loss"] == pytest.approx(
            row["pg_loss"] + p["vf_coef"] * row["value_loss"] - p["ent_coef"] * row["entropy"]
            + p["aux_coef"] * row["aux_loss"], rel=1e-5, abs=1e-7)
        assert np.isfinite(row["explained_variance"]) and row["approx_kl"] >= 0
        # one rollout pooled is that rollout's own figure (a variance ratio, so the
        # population variances kept for pooling give the same value)
        assert row["value_samples"] == 2 * 8
        assert pooled_explained_variance([row]) == pytest.approx(row["explained_variance"],
                                                                 rel=1e-5, abs=1e-6)
        # a policy from scratch is near uniform over the 4 actions (a STOP bias aside)
        assert 0.8 * np.log(4) < row["entropy"] <= np.log(4)
    assert m["history"][1]["lr"] < m["history"][0]["lr"]  # linear annealing
    # best.pt: a checkpoint every update here, so the first update of the highest success
    success = [window_success([r]) for r in m["history"]]
    assert any(s is not None for s in success), success  # the random policy STOPs early
    for row in m["history"]:  # finished episodes' figures, collisions (the penalty's) among them
        if row["episodes"]:
            assert row["episode_collisions"] <= row["episode_steps"]
            assert row["episode_success"] <= row["episode_reached"] <= 1
    best = max(s for s in success if s is not None)
    assert m["best_success"] == best
    assert m["best_checkpoint"] == str(out / "checkpoints" / "best.pt")
    assert torch.load(m["best_checkpoint"], weights_only=True)["update"] == success.index(best) + 1
    csv = (out / "csv" / "metrics.csv").read_text()
    assert "ppo/approx_kl" in csv and "ppo/sps" in csv and "ppo/explained_variance" in csv
    # the checkpoint is an agent the evaluator loads; one env step with it
    agent = load_agent(out / "checkpoints" / "last.pt")
    saved = torch.load(out / "checkpoints" / "last.pt", weights_only=True)["state_dict"]
    for k, v in agent.state_dict().items():  # the fine-tuned weights, every one
        assert torch.equal(v, saved[f"agent.{k}"]), k
    env = gym.make("tsgm/ImageGoalNav-v0", split="val_mini")
    obs, _ = env.reset(seed=0)
    action, state, _ = agent.act(obs)
    obs, *_ = env.step(int(action[0]))
    action, state, o = agent.act(obs, state, deterministic=True)
    assert action.tolist() == o.logits[:, 0].argmax(-1).tolist()
    assert int(state.graph.step[0]) == 2  # the graph saw both steps
    env.close()


@pytest.mark.parametrize("vector", ["sync", pytest.param("async", marks=pytest.mark.slow)])
def test_env_groups_stepped_in_turn_give_the_same_run(tmp_path, vector):
    """ppo.env_groups=2: two vector envs of one env each, the learner acting for one while the
    other steps (async processes), give the run of one vector env of two: same episodes and
    losses (to float rounding: the agent acts on batches of 1 instead of 2), exact replay."""
    ref = finetune(ft_cfg(tmp_path / "one", "preset=smoke", "seed=1"), tmp_path / "one")
    m = finetune(ft_cfg(tmp_path / "two", "preset=smoke", "seed=1", "ppo.env_groups=2",
                        f"env.vector={vector}"), tmp_path / "two")
    assert m["env_groups"] == 2 and m["frames"] == ref["frames"] == 32
    assert m["descriptor_fit_frames"] == ref["descriptor_fit_frames"]
    for a, b in zip(ref["history"], m["history"], strict=True):
        assert b["replay_logprob_error"] < 1e-4
        assert a["episodes"] == b["episodes"] and a.get("episode_steps") == b.get("episode_steps")
        for key in ("loss", "entropy", "value_loss", "pg_loss", "aux_loss"):
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), key


def test_resume_continues_from_the_newest_checkpoint(tmp_path):
    first = tmp_path / "first"
    m1 = finetune(ft_cfg(first, "preset=smoke"), first)
    second = tmp_path / "second"
    m2 = finetune(ft_cfg(second, "preset=smoke", "ppo.total_frames=64",
                         f"ckpt_path={first / 'checkpoints'}"), second)
    assert m2["updates"] == 4 and m2["frames"] == 64
    assert [r["update"] for r in m2["history"]] == [1, 2, 3, 4]
    assert m2["history"][:2] == m1["history"]  # the first run's updates are kept as they were
    ckpt = torch.load(second / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["update"] == 4 and ckpt["global_step"] == 64


def test_a_hidden_layer_critic_trains_resumes_and_refuses_another_width(tmp_path):
    """ppo.critic_hidden_dim=16: the value head is Linear(h, 16) -> tanh -> Linear(16, 1), its
    four tensors take every minibatch step (updates x epochs x minibatches), the checkpoint
    records the width, a resume at that width plays on, and one at another is refused."""
    first = tmp_path / "first"
    cfg = ft_cfg(first, "preset=smoke", "ppo.critic_hidden_dim=16")
    m = finetune(cfg, first)
    ckpt = torch.load(first / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["hyper_parameters"]["critic_hidden_dim"] == 16
    shapes = {k: tuple(v.shape) for k, v in ckpt["critic"].items()}
    h = cfg.model.policy.hidden_dim
    assert shapes == {"0.weight": (16, h), "0.bias": (16,), "2.weight": (1, 16), "2.bias": (1,)}
    steps = m["updates"] * cfg.ppo.update_epochs * cfg.ppo.num_minibatches
    critic_ids = ckpt["optimizer"]["param_groups"][1]["params"]
    assert [int(ckpt["optimizer"]["state"][i]["step"]) for i in critic_ids] == [steps] * 4
    assert all(np.isfinite(r["value_loss"]) for r in m["history"])
    with pytest.raises(ValueError, match=r"critic_hidden_dim=16, the config "
                                         r"ppo.critic_hidden_dim=0"):
        finetune(ft_cfg(tmp_path / "bad", "preset=smoke", "ppo.total_frames=64",
                        f"ckpt_path={first / 'checkpoints'}"), tmp_path / "bad")
    second = tmp_path / "second"
    m2 = finetune(ft_cfg(second, "preset=smoke", "ppo.total_frames=64",
                         "ppo.critic_hidden_dim=16", f"ckpt_path={first / 'checkpoints'}"),
                  second)
    assert m2["updates"] == 2 * m["updates"]


TIMING = ("sps", "env_fraction", "env_seconds", "act_seconds", "update_seconds")


def test_a_resumed_run_plays_on_as_the_uninterrupted_one(tmp_path):
    """Two updates, then a resume to four, equal four updates in one go: the same rollouts
    (the envs continue their episodes mid-way: the smoke episodes last up to 40 steps, an
    update is 8), the same losses, the same final weights. Without the envs' and lanes' state
    in the checkpoint the resumed run starts new episodes and its rows differ."""
    flat = ("ppo.anneal_lr=false",)  # the learning rate does not depend on the update count
    whole = tmp_path / "whole"
    m = finetune(ft_cfg(whole, "preset=smoke", "ppo.total_frames=64", *flat), whole)
    first = tmp_path / "first"
    finetune(ft_cfg(first, "preset=smoke", "ppo.total_frames=32", *flat), first)
    saved = torch.load(first / "checkpoints" / "last.pt", weights_only=True)
    (groups,) = saved["worker_envs"]  # one worker, one env group of 2 envs
    assert [len(g["envs"]) for g in groups] == [2]
    assert [s["steps"] for s in groups[0]["envs"]] != [0, 0]  # mid-episode at the save
    second = tmp_path / "second"
    r = finetune(ft_cfg(second, "preset=smoke", "ppo.total_frames=64", *flat,
                        f"ckpt_path={first / 'checkpoints'}"), second)

    def figures(rows):
        return [{k: v for k, v in row.items() if k not in TIMING} for row in rows]

    assert figures(r["history"]) == figures(m["history"])
    assert sum(row["episodes"] for row in m["history"]) >= 1  # an episode ended in between
    a = torch.load(whole / "checkpoints" / "last.pt", weights_only=True)
    b = torch.load(second / "checkpoints" / "last.pt", weights_only=True)
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])


@pytest.mark.slow  # four env processes spawned: ~30 s
def test_env_states_cross_the_process_boundary_of_async_envs(tmp_path):
    """``get_env_states`` / ``set_env_states`` over env processes: a second async vector env
    given the first's states mid-episode steps on with the same observations and rewards."""
    from tsgm.rl.envs import get_env_states, make_vector_env, set_env_states

    cfg = ft_cfg(tmp_path / "run", "preset=smoke", "env.vector=async", "env.detector=noisy")
    first, second = make_vector_env(cfg.env, 2), make_vector_env(cfg.env, 2)
    try:
        first.reset(seed=3)
        second.reset(seed=11)
        for _ in range(3):
            first.step(np.array([1, 2]))
        states = get_env_states(first)
        assert all(isinstance(s["position"], torch.Tensor) for s in states)  # weights_only
        set_env_states(second, states)
        for actions in ([1, 1], [3, 1], [1, 2]):
            a, b = first.step(np.array(actions)), second.step(np.array(actions))
            assert all(np.array_equal(a[0][k], b[0][k]) for k in a[0])
            assert np.array_equal(a[1], b[1])
        with pytest.raises(ValueError, match="1 env states for 2 envs"):
            set_env_states(second, states[:1])
    finally:
        first.close(), second.close()


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(NonFiniteLossError, match="update 1 .*update_1.pt"):
        finetune(ft_cfg(out, "preset=smoke", "ppo.total_frames=48", "debug_nan_at_update=1"),
                 out)
    ckpts = sorted(p.name for p in (out / "checkpoints").glob("*.pt"))
    assert ckpts == ["best.pt", "update_1.pt"]  # nothing after update 1 (best: update 1's)
    assert torch.load(out / "checkpoints" / "update_1.pt", weights_only=True)["update"] == 1


@pytest.mark.parametrize("overrides, message", [
    (["ppo.num_minibatches=3"], "ppo.num_minibatches=3 must divide ppo.num_envs=2"),
    (["ppo.env_groups=3"], "ppo.env_groups=3 must divide ppo.num_envs=2"),
    (["bc_checkpoint=/no/such.ckpt"], "bc_checkpoint=/no/such.ckpt does not exist"),
    (["ckpt_path=/no/such/dir"], "ckpt_path=/no/such/dir does not exist"),
    (["env.vector=threads"], "env.vector='threads'"),
    (["ppo.critic_warmup_updates=-1"], "ppo.critic_warmup_updates=-1"),
    (["ppo.critic_lr=0"], "ppo.critic_lr=0.0 must be > 0"),
    (["ppo.critic_hidden_dim=-1"], "ppo.critic_hidden_dim=-1 must be >= 0"),
])
def test_bad_settings_fail_naming_the_field(tmp_path, overrides, message):
    out = tmp_path / "run"
    with pytest.raises((ValueError, FileNotFoundError), match=message.replace("[", r"\[")):
        finetune(ft_cfg(out, "preset=smoke", *overrides), out)


def test_a_corrupt_checkpoint_and_a_misspelt_key_are_refused(tmp_path):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="bad.ckpt: not a readable checkpoint"):
        finetune(ft_cfg(out, "preset=smoke", f"bc_checkpoint={bad}"), out)
    with pytest.raises(ConfigCompositionException, match="num_env"):
        ft_cfg(out, "preset=smoke", "ppo.num_env=3")


def test_finetune_from_a_bc_checkpoint_standalone(tmp_path, smoke_checkpoint):
    ft = tmp_path / "ft"
    res = run_stage("finetune", ["preset=smoke", f"bc_checkpoint={smoke_checkpoint}",
                                 f"hydra.run.dir={ft}"], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    m = json.loads((ft / "metrics.json").read_text())
    assert m["source"].endswith("last.ckpt") and m["descriptor_fit_frames"] == 0
    assert m["updates"] == 2 and m["sps"] > 0
    assert m["config"]["model"]["dim"] == 32
    assert m["lr"] == pytest.approx(3e-6)  # ppo.lr_from_bc, not the from-scratch ppo.lr
    assert m["config"]["env"]["reward"] == "paper"
    # the BC agent's weights were the starting point: BC's model config, BC's fitted descriptor
    bc_agent, ft_agent = load_agent(smoke_checkpoint), load_agent(ft / "checkpoints" / "last.pt")
    assert torch.equal(bc_agent.graph_encoders.image.mean, ft_agent.graph_encoders.image.mean)


def test_learning_rates_follow_the_critic_first_schedule_by_hand():
    """10 updates, 2 critic-only, a 4-update actor ramp, linear decay: update u decays by
    1 - u/10; the actor is at 0 for updates 0-1, then at 1/4, 2/4, 3/4, 4/4 of its rate."""
    p = OmegaConf.create({"anneal_lr": True, "critic_warmup_updates": 2,
                          "actor_lr_warmup_updates": 4})
    got = [learning_rates(u, 10, p, 1e-5, 1e-3) for u in range(10)]
    actor = [0, 0, 1e-5 * 0.8 / 4, 1e-5 * 0.7 * 2 / 4, 1e-5 * 0.6 * 3 / 4, 1e-5 * 0.5,
             1e-5 * 0.4, 1e-5 * 0.3, 1e-5 * 0.2, 1e-5 * 0.1]
    assert [a for a, _ in got] == pytest.approx(actor, abs=1e-15)
    assert [c for _, c in got] == pytest.approx([1e-3 * (1 - u / 10) for u in range(10)])
    # neither phase: the one linear decay of before, for both rates
    p0 = OmegaConf.create({"anneal_lr": False, "critic_warmup_updates": 0,
                           "actor_lr_warmup_updates": 0})
    assert learning_rates(7, 10, p0, 3e-6, 2.5e-4) == (3e-6, 2.5e-4)


def test_critic_first_updates_leave_the_bc_actor_untouched(tmp_path, smoke_checkpoint):
    """Both smoke updates critic-only: the agent's weights are the BC checkpoint's to the bit,
    Adam holds no state for them, and the critic took every minibatch step (2 x 2 x 2)."""
    out = tmp_path / "run"
    m = finetune(ft_cfg(out, "preset=smoke", f"bc_checkpoint={smoke_checkpoint}",
                        "ppo.critic_warmup_updates=2", "ppo.critic_lr=1e-3"), out)
    assert [r["lr"] for r in m["history"]] == [0.0, 0.0]
    assert m["history"][0]["critic_lr"] == pytest.approx(1e-3)
    assert m["critic_lr"] == pytest.approx(1e-3) and m["lr"] == pytest.approx(3e-6)
    bc = load_agent(smoke_checkpoint).state_dict()
    ft = load_agent(out / "checkpoints" / "last.pt").state_dict()
    assert bc.keys() == ft.keys()
    assert all(torch.equal(bc[k], ft[k]) for k in bc)
    opt = torch.load(out / "checkpoints" / "last.pt", weights_only=True)["optimizer"]
    actor_ids, critic_ids = (g["params"] for g in opt["param_groups"])
    assert len(critic_ids) == 2 and not any(i in opt["state"] for i in actor_ids)
    assert [int(opt["state"][i]["step"]) for i in critic_ids] == [8, 8]


def test_after_the_critic_phase_the_actor_learns_at_its_ramped_rate(tmp_path, smoke_checkpoint):
    out = tmp_path / "run"
    m = finetune(ft_cfg(out, "preset=smoke", f"bc_checkpoint={smoke_checkpoint}",
                        "ppo.critic_warmup_updates=1", "ppo.actor_lr_warmup_updates=2",
                        "ppo.lr_from_bc=1e-3", "ppo.anneal_lr=false"), out)
    assert [r["lr"] for r in m["history"]] == pytest.approx([0.0, 0.5e-3])
    opt = torch.load(out / "checkpoints" / "last.pt", weights_only=True)["optimizer"]
    actor_ids, critic_ids = (g["params"] for g in opt["param_groups"])
    assert {int(opt["state"][i]["step"]) for i in actor_ids if i in opt["state"]} == {4}
    assert {int(opt["state"][i]["step"]) for i in critic_ids} == {8}
    bc = dict(load_agent(smoke_checkpoint).named_parameters())
    ft = dict(load_agent(out / "checkpoints" / "last.pt").named_parameters())
    assert any(not torch.equal(bc[k], ft[k]) for k in bc)


def test_a_one_group_optimiser_state_splits_into_actor_and_critic_groups():
    """A checkpoint from before the critic had its own rate: one Adam group over the agent's
    parameters then the critic's; the split state drives the same steps as the old one."""
    a, b, c = (torch.nn.Parameter(torch.full((2,), v)) for v in (1.0, 2.0, 3.0))
    old = torch.optim.Adam([a, b, c], lr=0.1)
    (a.sum() + 2 * b.sum() + 3 * c.sum()).backward()
    old.step()
    state = split_optimizer_groups(old.state_dict(), 2, "ckpt_path=x.pt")
    new = torch.optim.Adam([{"params": [a, b]}, {"params": [c]}], lr=0.1)
    new.load_state_dict(state)
    assert [len(g["params"]) for g in new.param_groups] == [2, 1]
    assert torch.equal(new.state[c]["exp_avg"], old.state[c]["exp_avg"])
    assert int(new.state[a]["step"]) == 1
    with pytest.raises(ValueError, match=r"ckpt_path=x.pt: its optimiser state has 1 parameter "
                                         r"group\(s\) of \[3\] tensors"):
        split_optimizer_groups(old.state_dict(), 3, "ckpt_path=x.pt")


def test_pooled_explained_variance_is_that_of_the_rollouts_taken_together():
    """Rollout 1: returns 0,0,0,0 (no variance: its own EV is undefined), values 1,-1,1,-1;
    rollout 2: returns 0,4,0,4, values 2,2,2,2 (own EV 1 - 4/4 = 0). Together the returns
    have mean 1 and variance (6 x 1 + 2 x 9)/8 = 3, the residuals -1,1,-1,1,-2,2,-2,2 mean 0
    and variance (4 x 1 + 4 x 4)/8 = 2.5: EV = 1 - 2.5/3 = 1/6."""
    rows = [{"value_samples": 4, "returns_mean": 0.0, "returns_var": 0.0,
             "residual_mean": 0.0, "residual_var": 1.0},
            {"value_samples": 4, "returns_mean": 2.0, "returns_var": 4.0,
             "residual_mean": 0.0, "residual_var": 4.0}]
    assert pooled_explained_variance(rows) == pytest.approx(1 / 6)
    assert pooled_explained_variance(rows[:1]) is None  # returns that never vary
    assert pooled_explained_variance([{"update": 1}]) is None  # rows from before the keys


def test_window_success_weights_updates_by_their_episodes():
    rows = [{"episodes": 3, "episode_success": 1 / 3}, {"episodes": 0},
            {"episodes": 1, "episode_success": 1.0}]
    assert window_success(rows) == pytest.approx((1 + 1) / 4)  # 2 successes in 4 episodes
    assert window_success([{"episodes": 0}]) is None and window_success([]) is None


def test_gae_matches_a_hand_computation():
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    values = torch.tensor([[0.5], [0.2], [0.1]])
    dones = torch.tensor([[False], [True], [False]])
    next_value = torch.tensor([0.3])
    g, lam = 0.9, 0.8
    d2 = 2.0 + g * 0.3 - 0.1
    d1 = 0.0 - 0.2  # the episode ended after step 1: no bootstrap
    d0 = 1.0 + g * 0.2 - 0.5
    a2, a1 = d2, d1
    a0 = d0 + g * lam * a1
    adv, ret = compute_gae(rewards, values, dones, next_value, g, lam)
    assert torch.allclose(adv[:, 0], torch.tensor([a0, a1, a2]))
    assert torch.allclose(ret, adv + values)


def _tiny_agent():
    cfg = ft_cfg(Path("/tmp"), "preset=smoke")
    agent = build_agent(cfg.model).eval()
    agent.graph_encoders.fit(torch.randint(0, 255, (8, 64, 252, 3), dtype=torch.uint8),
                             torch.rand(8, 64, 252) * 5)
    return agent


def _rollout_batch(B: int, T: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    K = 6
    batch = {
        "rgb": torch.randint(0, 255, (B, T, 64, 252, 3), dtype=torch.uint8, generator=g),
        "depth": torch.rand(B, T, 64, 252, generator=g) * 5,
        "det_boxes": torch.rand(B, T, K, 4, generator=g).sort(-1).values * 60,
        "det_categories": torch.randint(0, 20, (B, T, K), generator=g),
        "det_scores": torch.rand(B, T, K, generator=g),
        "det_mask": torch.rand(B, T, K, generator=g) > 0.3,
        "prev_action": torch.randint(-1, 4, (B, T), generator=g),
        "collided": torch.rand(B, T, generator=g) < 0.2,
        "mask": torch.ones(B, T, dtype=torch.bool),
        "episode_start": torch.zeros(B, T, dtype=torch.bool),
        "continues": torch.ones(B, dtype=torch.bool),
    }
    goal_rgb = torch.randint(0, 255, (B, 64, 252, 3), dtype=torch.uint8, generator=g)
    goal_depth = torch.rand(B, 64, 252, generator=g) * 5
    return batch, goal_rgb, goal_depth


@torch.no_grad()
def test_per_step_goals_equal_per_lane_goals_and_lane_subsets_equal_separate_runs():
    agent = _tiny_agent()
    B, T = 3, 5
    batch, goal_rgb, goal_depth = _rollout_batch(B, T)
    lane_goal = dict(batch, goal_rgb=goal_rgb, goal_depth=goal_depth)
    step_goal = dict(batch, goal_rgb=goal_rgb[:, None].expand(B, T, -1, -1, -1),
                     goal_depth=goal_depth[:, None].expand(B, T, -1, -1))
    a, _ = agent.forward_sequence(lane_goal, agent.initial_state(B))
    b, _ = agent.forward_sequence(step_goal, agent.initial_state(B))
    assert torch.allclose(a.logits, b.logits, atol=1e-5)
    # a minibatch of lanes read from the whole batch's memory == a run on those lanes alone
    state = agent.initial_state(B)
    mem = agent.build_memory(step_goal, state.clone())
    lanes = torch.tensor([2, 0])
    sub = {k: v[lanes] for k, v in step_goal.items()}
    c, _ = agent.forward_memory(sub, mem.select(lanes), state.select(lanes))
    d, _ = agent.forward_sequence(sub, agent.initial_state(2))
    assert torch.allclose(c.logits, d.logits, atol=1e-5)
    assert torch.equal(c.num_image_nodes, d.num_image_nodes)


@torch.no_grad()
def test_frozen_features_given_to_act_and_kept_in_a_rollout_change_nothing():
    """PPO encodes each observation once (``frozen_features``) and keeps the features for the
    replay: acting on them, and replaying a batch that carries them, equal the encoding path."""
    agent = _tiny_agent()
    B, T = 2, 4
    batch, goal_rgb, goal_depth = _rollout_batch(B, T, seed=3)
    s1, s2 = agent.initial_state(B), agent.initial_state(B)
    for t in range(T):
        obs = {k: v[:, t] for k, v in batch.items()
               if v.dim() >= 2 and k not in ("mask", "episode_start", "prev_action")}
        obs.update(goal_rgb=goal_rgb, goal_depth=goal_depth)
        feats = agent.frozen_features(obs)
        assert feats["graph_image_features"].shape[0] == B
        g = torch.Generator().manual_seed(t)
        a1, s1, o1 = agent.act(obs, s1, generator=g)
        g = torch.Generator().manual_seed(t)
        a2, s2, o2 = agent.act({**obs, **feats}, s2, generator=g)
        assert torch.equal(a1, a2) and torch.allclose(o1.logits, o2.logits, atol=1e-6)
        assert torch.equal(s1.graph.image_mask, s2.graph.image_mask)
    step_goal = dict(batch, goal_rgb=goal_rgb[:, None].expand(B, T, -1, -1, -1),
                     goal_depth=goal_depth[:, None].expand(B, T, -1, -1))
    ones = torch.ones(B, T, dtype=torch.bool)
    cached = agent.graph_encoders.encode_batch(dict(batch, mask=ones), goal=False)
    x, _ = agent.forward_sequence(step_goal, agent.initial_state(B))
    y, _ = agent.forward_sequence({**step_goal, **cached}, agent.initial_state(B))
    assert torch.allclose(x.logits, y.logits, atol=1e-6)
    assert torch.equal(x.num_image_nodes, y.num_image_nodes)


@torch.no_grad()
def test_a_goal_change_inside_a_lane_starts_a_new_episode_with_its_own_goal():
    agent = _tiny_agent()
    B, T = 2, 6
    batch, goal_rgb, goal_depth = _rollout_batch(B, T, seed=1)
    _, other_rgb, other_depth = _rollout_batch(B, T, seed=2)
    # lane 0: goal A for steps 0-2, a new episode with goal B from step 3
    g_rgb = goal_rgb[:, None].repeat(1, T, 1, 1, 1)
    g_depth = goal_depth[:, None].repeat(1, T, 1, 1)
    g_rgb[0, 3:], g_depth[0, 3:] = other_rgb[0], other_depth[0]
    batch["episode_start"][0, 3] = True
    batch["prev_action"][0, 3] = -1
    whole, _ = agent.forward_sequence(dict(batch, goal_rgb=g_rgb, goal_depth=g_depth),
                                      agent.initial_state(B))
    second = {k: v[:1, 3:] for k, v in batch.items() if v.dim() >= 2}
    second.update(continues=torch.zeros(1, dtype=torch.bool), goal_rgb=other_rgb[:1],
                  goal_depth=other_depth[:1])
    alone, _ = agent.forward_sequence(second, agent.initial_state(1))
    assert torch.allclose(whole.logits[0, 3:], alone.logits[0], atol=1e-5)
    assert whole.num_image_nodes[0, 3] == 1  # the graph was reset at the episode start


def test_env_draws_houses_and_difficulties_from_lists():
    env = gym.make("tsgm/ImageGoalNav-v0", house_seed=[1004, 1021], difficulty=["easy", "hard"],
                   episodes_per_house=2)
    seen_houses, seen_diffs = set(), set()
    env.reset(seed=0)
    for _ in range(12):
        _, info = env.reset()
        seen_houses.add(info["house_seed"])
        seen_diffs.add(info["difficulty"])
    assert seen_houses == {1004, 1021} and seen_diffs == {"easy", "hard"}
    env.close()
    with pytest.raises(ValueError, match="unknown difficulty"):
        gym.make("tsgm/ImageGoalNav-v0", house_seed=[1004], difficulty=["easy", "hardest"])
    with pytest.raises(ValueError, match="house_seed must be an int or a list of ints"):
        gym.make("tsgm/ImageGoalNav-v0", house_seed=["1004"])


def test_the_collision_penalty_reaches_the_training_envs(tmp_path):
    """env.collision_reward on the command line is what the training envs are built with; the
    default is the paper's reward (no collision term)."""
    assert env_kwargs(ft_cfg(tmp_path, "preset=smoke").env)["collision_reward"] == 0.0
    cfg = ft_cfg(tmp_path, "preset=smoke", "env.collision_reward=-0.02")
    env = make_env(**env_kwargs(cfg.env))
    assert env.unwrapped.collision_reward == pytest.approx(-0.02)
    env.close()


@pytest.mark.slow
def test_ppo_raises_success_on_a_tiny_house_from_a_random_policy(tmp_path):
    """PPO from a random (untrained) policy on two fixed easy episodes of the smallest
    training house (1004, 21 m2; 1.91 m and 2.69 m geodesic), success within 2 m: stopping at
    the start succeeds in the first, a few steps toward the goal are needed in the second. The
    random policy stops within 2 m about a quarter of the time; PPO must assign the +10 to the
    STOP that earns it. (At the paper's 1 m, PPO from a random policy only learns to stop at
    once at these budgets: docs/rl.md.) Measured: 0.27 over the first 4 updates, 0.50 over
    the last 16 of 64 (8,192 frames, 4 min on 2 shared cores)."""
    from tsgm.env.episodes import generate_episode_set
    from tsgm.sim.house import generate_house

    every = generate_episode_set([generate_house(1004)], 2, seed=0, name="tiny1004")
    episodes = every.save(tmp_path / "tiny1004.json")
    assert [round(e.geodesic_distance, 2) for e in every.episodes[:2]] == [1.91, 2.69]
    out = tmp_path / "run"
    m = finetune(ft_cfg(out, "preset=smoke", f"env.episodes={episodes}",
                        "env.episode_indices=[0,1]",
                        "env.max_steps=30", "env.success_distance=2.0", "ppo.num_steps=64",
                        "ppo.total_frames=8192", "ppo.lr=1e-3", "checkpoint.every_n_updates=50"),
                 out)
    h = m["history"]

    def success(rows: list[dict]) -> float:  # over the episodes the updates finished
        n = sum(r["episodes"] for r in rows)
        return sum(r.get("episode_success", 0.0) * r["episodes"] for r in rows) / max(n, 1)

    first, last = success(h[:4]), success(h[-16:])
    print(f"success over the first 4 updates {first:.2f}, the last 16 {last:.2f}")
    assert len(h) == 64 and first < 0.35
    assert last >= first + 0.15
