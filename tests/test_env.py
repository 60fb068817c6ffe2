"""The gymnasium env: API, checker, episodes, metrics, collisions, errors, and the oracle on
the fixed test set."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tsgm.env  # noqa: F401
from tsgm.env.episodes import EPISODES_DIR, Episode, EpisodeSet, load_episode_set
from tsgm.sim.actions import Action
from tsgm.sim.house import generate_house
from tsgm.sim.oracle import rollout_oracle


@pytest.fixture(scope="module")
def env():
    e = gym.make("tsgm/ImageGoalNav-v0", split="test_mini")
    yield e
    e.close()


def test_check_env_passes():
    e = gym.make("tsgm/ImageGoalNav-v0", split="test_mini", max_steps=20)
    check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_observation_layout_and_no_pose_by_default(env):
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["rgb"].shape == (64, 252, 3) and obs["goal_depth"].shape == (64, 252)
    assert "pose" not in obs
    ep = env.unwrapped.episode  # nothing has happened yet: the episode's own figures
    assert info["agent_position"] == pytest.approx(ep.start_position)
    assert info["agent_heading"] == pytest.approx(ep.start_heading)
    assert info["geodesic_distance"] == ep.geodesic_distance
    assert info["success"] is False and info["stopped"] is False
    assert info["spl"] == 0.0 and info["soft_spl"] == 0.0 and info["progress"] == 0.0
    assert info["collisions"] == 0 and info["steps"] == 0 and info["path_length"] == 0.0
    assert info["distance_to_goal"] == pytest.approx(info["geodesic_distance"], abs=0.01)
    assert obs["det_mask"].sum() > 0 or obs["goal_det_mask"].sum() > 0


def test_fixed_episodes_play_in_order(env):
    eps = load_episode_set(EPISODES_DIR / "test_mini.json")
    env.reset(seed=0)
    assert env.unwrapped.episode == eps[0]
    env.reset()
    assert env.unwrapped.episode == eps[1]
    env.reset(options={"episode_index": 7})
    assert env.unwrapped.episode == eps[7]
    env.reset(seed=123)
    assert env.unwrapped.episode == eps[0]


def test_same_seed_same_observations():
    a = gym.make("tsgm/ImageGoalNav-v0", house_seed=3005, difficulty="easy")
    b = gym.make("tsgm/ImageGoalNav-v0", house_seed=3005, difficulty="easy")
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    for _ in range(3):
        oa, *_ = a.step(Action.TURN_LEFT)
        ob, *_ = b.step(Action.TURN_LEFT)
    for k in oa:
        np.testing.assert_array_equal(oa[k], ob[k], err_msg=k)
    a.close()
    b.close()


def test_any_house_seed_with_difficulty():
    e = gym.make("tsgm/ImageGoalNav-v0", house_seed=987654, difficulty="hard", include_pose=True)
    obs, info = e.reset(seed=0)
    assert 5.0 <= info["geodesic_distance"] <= 10.0
    assert obs["pose"][:2] == pytest.approx(info["agent_position"], abs=1e-4)
    e.close()


def test_oracle_episode_through_the_env_succeeds_with_metrics(env):
    for index in (0, 12, 25):
        _, info = env.reset(options={"episode_index": index})
        rewards, done = [], False
        while not done:
            _, r, term, trunc, info = env.step(env.unwrapped.oracle_action())
            rewards.append(r)
            done = term or trunc
        assert term and info["success"], info
        assert info["spl"] == pytest.approx(
            info["geodesic_distance"] / max(info["path_length"], info["geodesic_distance"])
        )
        assert 0.95 <= info["spl"] <= 1.0
        assert rewards[-1] > 9.0  # success bonus on the stop
        # progress rewards telescope: sum = d0 - dT + slack*T + 10
        total = info["geodesic_distance"] - info["distance_to_goal"] - 0.01 * info["steps"] + 10
        assert sum(rewards) == pytest.approx(total, abs=0.01)


def test_paper_reward_by_hand():
    """reward="paper" (the authors'): 0.2 * max(d_{t-1} - d_t, 0) + slack per step, and
    10 * SPL on a successful STOP; a turn (no progress) earns the slack alone, a step away from
    the goal never costs more than the slack."""
    e = gym.make("tsgm/ImageGoalNav-v0", split="test_mini", reward="paper", slack_reward=-0.001)
    _, info = e.reset(options={"episode_index": 0})
    u = e.unwrapped
    rewards, dists, done = [], [info["distance_to_goal"]], False
    _, r, *_ = e.step(Action.TURN_LEFT)
    assert r == pytest.approx(-0.001)
    _, r, *_ = e.step(Action.TURN_RIGHT)
    first = True
    while not done:
        # a detour first (about turn, 6 forward steps: a path longer than the geodesic),
        # then the oracle to the goal
        a = [Action.TURN_LEFT] * 18 + [Action.MOVE_FORWARD] * 6 if first else [u.oracle_action()]
        first = False
        for act in a:
            _, r, term, trunc, info = e.step(act)
            rewards.append(r)
            dists.append(info["distance_to_goal"])
            done = term or trunc
    assert term and info["success"]
    for k, r in enumerate(rewards[:-1]):  # the moves and turns
        assert r == pytest.approx(0.2 * max(dists[k] - dists[k + 1], 0.0) - 0.001, abs=1e-9)
    assert rewards[-1] == pytest.approx(10 * info["spl"] - 0.001, abs=1e-9)  # STOP: no move
    assert 0 < info["spl"] < 0.99  # the detour: a bonus below the full 10
    with pytest.raises(ValueError, match="reward must be one of"):
        gym.make("tsgm/ImageGoalNav-v0", split="test_mini", reward="dense")
    e.close()


def test_collision_reward_on_blocked_moves_only():
    """collision_reward is added on exactly the steps whose move was blocked: walking straight
    ahead until the wall, a free step earns the paper's reward alone and a blocked one (a
    slide included) that plus the penalty, by hand from the measured distances."""
    e = gym.make("tsgm/ImageGoalNav-v0", split="test_mini", reward="paper",
                 slack_reward=-0.001, collision_reward=-0.05, max_steps=200)
    _, info = e.reset(options={"episode_index": 0})
    d, free, blocked = info["distance_to_goal"], 0, 0
    for _ in range(60):
        obs, r, term, trunc, info = e.step(Action.MOVE_FORWARD)
        paper = 0.2 * max(d - info["distance_to_goal"], 0.0) - 0.001
        d = info["distance_to_goal"]
        if obs["collided"]:
            blocked += 1
            assert r == pytest.approx(paper - 0.05, abs=1e-9)
        else:
            free += 1
            assert r == pytest.approx(paper, abs=1e-9)
    assert free >= 1 and blocked >= 10  # 60 steps of 0.25 m: the wall comes within 15 m
    e.close()


def test_stop_far_from_goal_fails():
    e = gym.make("tsgm/ImageGoalNav-v0", split="test_mini")
    e.reset(options={"episode_index": 25})  # a hard episode: start is >= 5 m away
    _, _, term, _, info = e.step(Action.STOP)
    assert term and not info["success"] and info["spl"] == 0.0
    with pytest.raises(RuntimeError, match="after the episode ended"):
        e.step(Action.TURN_LEFT)
    e.close()


def test_truncation_after_max_steps():
    e = gym.make("tsgm/ImageGoalNav-v0", split="test_mini", max_steps=500)
    e.reset(seed=0)
    for t in range(500):
        _, _, term, trunc, info = e.step(Action.TURN_LEFT)
        assert not term
        assert trunc == (t == 499)
    assert info["steps"] == 500 and not info["success"]
    e.close()


def _wall_approach(house):
    """A point 0.6 m from a room's left wall face with a free run to 0.35 m from it."""
    grid = house.navgrid
    for room in house.rooms:
        face = room.x0 + 0.05
        for y in np.linspace(room.y0 + 0.5, room.y1 - 0.5, 15):
            start, mid = np.array([face + 0.6, y]), np.array([face + 0.35, y])
            if (
                grid.is_navigable(start)
                and grid.segment_is_free(start, mid)
                and not grid.is_navigable(np.array([face + 0.1, y]))
            ):
                return face, (float(start[0]), float(y))
    raise AssertionError("no free wall approach found")


def test_collision_with_a_wall_is_reported_and_blocks():
    house = generate_house(3000)
    face, start = _wall_approach(house)
    ep = Episode("wall", house.seed, start, math.pi, start, 0.0, 1.0, 1.0, "easy", "straight")
    e = gym.make("tsgm/ImageGoalNav-v0", episodes=EpisodeSet("wall", "test", (ep,)))
    e.reset(seed=0)
    _, _, _, _, info = e.step(Action.MOVE_FORWARD)  # 0.6 -> 0.35 m from the wall: free
    assert not info["collided"] and info["agent_position"][0] == pytest.approx(start[0] - 0.25)
    _, _, _, _, blocked = e.step(Action.MOVE_FORWARD)  # 0.35 -> 0.10 m: the disk would touch
    assert blocked["collided"] and blocked["collisions"] == 1
    # straight at the wall, the blocked move goes up to it (sliding keeps no component) ...
    assert blocked["agent_position"][0] < info["agent_position"][0]
    assert blocked["agent_position"][1] == pytest.approx(start[1], abs=1e-9)
    # ... to within a 5 cm grid cell of the radius (navigable: cell centres > 0.18 m from
    # every occupied cell centre)
    assert 0.18 - 0.05 < blocked["agent_position"][0] - face < 0.18 + 0.05
    again = e.step(Action.MOVE_FORWARD)[4]
    assert again["collided"] and again["collisions"] == 2
    assert again["agent_position"][0] == pytest.approx(blocked["agent_position"][0], abs=2e-4)
    _, _, _, _, turned = e.step(Action.TURN_LEFT)
    assert not turned["collided"] and turned["collisions"] == 2
    e.close()


def test_invalid_action_and_bad_arguments_raise_clear_errors(env):
    env.reset(seed=0)
    for bad in (4, -1, 1.5, "forward", None):
        with pytest.raises(ValueError, match="invalid action"):
            env.step(bad)
    with pytest.raises(ValueError, match="unknown split 'tests'"):
        gym.make("tsgm/ImageGoalNav-v0", split="tests")
    with pytest.raises(ValueError, match="unknown difficulty"):
        gym.make("tsgm/ImageGoalNav-v0", house_seed=1, difficulty="extreme")
    with pytest.raises(FileNotFoundError, match="no episode set named 'nope'"):
        gym.make("tsgm/ImageGoalNav-v0", episodes="nope")
    with pytest.raises(ValueError, match="episode_indices"):
        gym.make("tsgm/ImageGoalNav-v0", split="test_mini", episode_indices=[30])


def test_malformed_episode_is_rejected_at_reset():
    house = generate_house(3000)
    inside_wall = house.walls[0].center[:2]
    ep = Episode(
        "bad-ep", 3000, inside_wall, 0.0, house.door_anchors()[0], 0.0, 2.0, 2.0, "easy", "curved"
    )
    e = gym.make("tsgm/ImageGoalNav-v0", episodes=EpisodeSet("bad", "test", (ep,)))
    with pytest.raises(ValueError, match="episode bad-ep: start_position .* not navigable"):
        e.reset(seed=0)
    e.close()


def test_oracle_on_100_test_set_episodes():
    """>= 99 % success and mean SPL >= 0.95 on 100 episodes spread over the test set (the env
    moves the agent with the same motion code; rendering is not needed for this check)."""
    eps = load_episode_set(EPISODES_DIR / "test.json")
    chosen = [eps[i] for i in np.linspace(0, len(eps) - 1, 100).astype(int)]
    houses: dict[int, object] = {}
    success, spl = [], []
    for e in chosen:
        house = houses.setdefault(e.house_seed, generate_house(e.house_seed))
        field = house.navgrid.geodesic_field(np.array(e.goal_position))
        res = rollout_oracle(house.navgrid, field, e.start_position, e.start_heading, max_steps=500)
        success.append(res.success)
        spl.append(res.spl)
    assert np.mean(success) >= 0.99
    assert np.mean(spl) >= 0.95


def test_camera_rig_and_actuation_noise_are_configurable():
    e = gym.make("tsgm/ImageGoalNav-v0", split="test_mini",
                 rig={"height": 32, "width": 12, "camera_height": 0.9},
                 actuation_noise={"forward_std": 0.05, "turn_std": 0.02})
    obs, _ = e.reset(seed=3)
    assert obs["rgb"].shape == (32, 144, 3) and obs["depth"].shape == (32, 144)
    _, _, _, _, a = e.step(Action.MOVE_FORWARD)
    e.reset(seed=3)
    _, _, _, _, b = e.step(Action.MOVE_FORWARD)
    assert a["agent_position"] == b["agent_position"]  # seeded noise
    moved = math.dist(a["agent_position"], e.unwrapped.episode.start_position)
    assert moved == 0.0 or abs(moved - 0.25) > 1e-6  # noisy: not exactly 0.25 m
    e.close()


def test_import_tsgm_registers_the_env_without_torch_or_mujoco(tmp_path):
    """The README's five lines: `import tsgm` is enough for gym.make, and it stays light (the
    env module, torch and MuJoCo load at gym.make, not at import)."""
    import subprocess
    import sys

    code = ("import sys, time\nt = time.perf_counter()\nimport gymnasium as gym, tsgm\n"
            "dt = time.perf_counter() - t\n"
            "assert 'tsgm/ImageGoalNav-v0' in gym.registry\n"
            "heavy = [m for m in ('torch', 'mujoco', 'tsgm.env.nav_env') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "e = gym.make('tsgm/ImageGoalNav-v0', split='test_mini')\n"
            "obs, info = e.reset(seed=0)\nassert obs['rgb'].shape[-1] == 3\ne.close()\n"
            "print(f'{dt:.3f}')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]


def _play(env, actions):
    """(observations, rewards, infos) of ``actions``, resetting (unseeded) after an episode."""
    out = []
    for a in actions:
        obs, reward, term, trunc, info = env.step(a)
        out.append((obs, reward, info))
        if term or trunc:
            obs, info = env.reset()
            out.append((obs, 0.0, info))
    return out


def _same(a, b) -> bool:
    (oa, ra, ia), (ob, rb, ib) = a, b
    return (oa.keys() == ob.keys() and all(np.array_equal(oa[k], ob[k]) for k in oa)
            and ra == rb and ia == ib)


@pytest.mark.parametrize("source", ["sampler", "fixed"])
def test_env_state_continues_an_episode_exactly(source):
    """An env given another's ``env_state`` mid-episode plays on as the original does: the
    same observations (noisy detections and actuation noise draw from the restored RNG),
    rewards and measures, through the episode's end and the next unseeded reset."""
    kw = dict(detector="noisy", actuation_noise={"forward_std": 0.02, "turn_std": 0.02},
              max_steps=14)
    kw.update({"house_seed": [1004, 1005], "difficulty": ["easy", "medium"],
               "episodes_per_house": 2} if source == "sampler" else {"split": "test_mini"})
    a = gym.make("tsgm/ImageGoalNav-v0", **kw)
    b = gym.make("tsgm/ImageGoalNav-v0", **kw)
    a.reset(seed=5)
    moves = [Action.MOVE_FORWARD, Action.TURN_LEFT, Action.MOVE_FORWARD, Action.TURN_RIGHT] * 3
    _play(a, moves[:6])  # 6 of the episode's 14 steps
    b.reset(seed=77)  # another episode, another RNG stream
    b.unwrapped.env_state = a.unwrapped.env_state
    assert b.unwrapped.episode == a.unwrapped.episode and b.unwrapped.steps == 6
    rest = moves * 2  # past the truncation at step 14 into the next episodes
    played_a, played_b = _play(a, rest), _play(b, rest)
    assert len(played_a) == len(played_b) == len(rest) + 2
    assert all(_same(x, y) for x, y in zip(played_a, played_b, strict=True))
    a.close(), b.close()


def test_env_state_refuses_another_source_and_a_foreign_dict():
    sampler = gym.make("tsgm/ImageGoalNav-v0", house_seed=1004, difficulty="easy")
    fixed = gym.make("tsgm/ImageGoalNav-v0", split="test_mini")
    with pytest.raises(RuntimeError, match="env_state before reset"):
        sampler.unwrapped.env_state  # noqa: B018
    sampler.reset(seed=0)
    fixed.reset(seed=0)
    with pytest.raises(ValueError, match="episodes come from the sampler, this env's from a "
                                         "fixed set"):
        fixed.unwrapped.env_state = sampler.unwrapped.env_state
    with pytest.raises(ValueError, match="not an env state of format 1"):
        fixed.unwrapped.env_state = {"position": [0, 0]}
    sampler.close(), fixed.close()
