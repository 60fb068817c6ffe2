"""The env's episode measures in a hand-built house, with scripted actions, against values
worked out by hand: success at 0.9 m and failure at 1.1 m, failure 0.6 m from the goal through
a wall (Euclidean != geodesic), no STOP, truncation at ``max_steps``, a STOP on the last step,
and a blocked move.

The house: two 4 x 4 m rooms side by side (x 0-4 and 4-8 m), the shared wall (x 3.95-4.05 m)
open only at a door at y 2.9-3.9 m; no objects. Room 0's centre area is open floor, so the
geodesic distance between two points there is their straight distance (the field is exact
within 1 m of the goal and sub-millimetre in open space beyond). Forward moves 0.25 m, turns
10 degrees, the agent's radius is 0.18 m, the reward is progress - 0.01 a step, +10 on a
successful STOP.
"""

from __future__ import annotations

import math

import gymnasium as gym
import pytest

import tsgm.env  # noqa: F401  (registers the env)
from tsgm.env.episodes import Episode, EpisodeSet
from tsgm.env.measures import efficiency, soft_spl, spl, stop_succeeds
from tsgm.sim.actions import Action
from tsgm.sim.house import Door, Room, build_house

SEED = 990_001  # the hand-built house's name; no generated house is involved
F, L, R, S = Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT, Action.STOP
GOAL = (3.0, 1.5)


def two_rooms():
    rooms = [Room(0, "living_room", 0.0, 0.0, 4.0, 4.0, "wood_light", "paint_cream"),
             Room(1, "bedroom", 4.0, 0.0, 8.0, 4.0, "carpet_grey", "paint_white")]
    return build_house(SEED, rooms, [Door((0, 1), (4.0, 3.4), False, 1.0)])


def episode(start, heading, goal, shortest, name="ep"):
    euclid = math.dist(start, goal)
    return Episode(name, SEED, start, heading, goal, 0.0, shortest, euclid, "easy", "straight")


def make_env(*episodes: Episode, max_steps: int = 500, **kwargs):
    return gym.make("tsgm/ImageGoalNav-v0", houses=[two_rooms()], max_steps=max_steps,
                    episodes=EpisodeSet("hand", "test", tuple(episodes)), **kwargs)


def play(env, actions):
    """Scripted actions from a fresh reset: (rewards, terminated, truncated) per step, and
    the infos (reset's first)."""
    _, info = env.reset(seed=0)
    infos, rewards, ends = [info], [], []
    for a in actions:
        _, r, term, trunc, info = env.step(a)
        infos.append(info)
        rewards.append(r)
        ends.append((term, trunc))
    return rewards, ends, infos


def test_the_measure_functions_by_hand():
    assert stop_succeeds(1.0, 1.0) and not stop_succeeds(1.0001, 1.0)
    assert efficiency(1.4, 1.5) == pytest.approx(1.4 / 1.5)
    assert efficiency(1.4, 0.5) == 1.0 and efficiency(0.0, 0.0) == 1.0
    assert spl(True, 1.4, 2.8) == pytest.approx(0.5) and spl(False, 1.4, 1.4) == 0.0
    assert soft_spl(0.7, 1.4, 1.4, 2.8) == pytest.approx(0.5 * 0.5)
    assert soft_spl(2.0, 1.4, 1.4, 0.5) == 0.0  # further than at the start: no progress


def test_stop_at_0_9_m_after_a_detour_succeeds():
    """Start 1.4 m from the goal facing it. Left 90 deg, 0.5 m out, about turn, 0.5 m back,
    face the goal, 0.5 m on, STOP: p = 1.5 m, d_T = 0.9 m, 43 steps.
    SPL = 1.4 / 1.5; soft SPL = (1 - 0.9 / 1.4) * 1.4 / 1.5 = 1 / 3."""
    script = [L] * 9 + [F] * 2 + [R] * 18 + [F] * 2 + [L] * 9 + [F] * 2 + [S]
    env = make_env(episode((1.6, 1.5), 0.0, GOAL, 1.4))
    rewards, ends, infos = play(env, script)
    first, last = infos[0], infos[-1]
    assert first["distance_to_goal"] == pytest.approx(1.4, abs=1e-3)
    assert ends[-1] == (True, False) and all(e == (False, False) for e in ends[:-1])
    assert last["agent_position"] == pytest.approx((2.1, 1.5), abs=1e-9)
    assert last["distance_to_goal"] == pytest.approx(0.9, abs=1e-3)
    assert last["path_length"] == pytest.approx(1.5, abs=1e-9)
    assert last["steps"] == 43 and last["collisions"] == 0
    assert last["success"] is True
    assert last["spl"] == pytest.approx(1.4 / 1.5, abs=1e-6)
    assert last["soft_spl"] == pytest.approx(1 / 3, abs=1e-3)
    assert all(i["spl"] == 0.0 and i["soft_spl"] == 0.0 for i in infos[:-1])  # until it ends
    assert rewards[-1] == pytest.approx(10 - 0.01, abs=1e-6)  # STOP: no progress, the bonus
    # the progress rewards telescope: d_0 - d_T - 0.01 * 43 + 10
    assert sum(rewards) == pytest.approx(1.4 - 0.9 - 0.43 + 10, abs=1e-3)
    env.close()


def test_stop_at_1_1_m_fails():
    """Start 1.6 m away, 0.5 m on, STOP at 1.1 m: no success, SPL 0,
    soft SPL = (1 - 1.1 / 1.6) * 1.6 / max(0.5, 1.6) = 0.3125."""
    env = make_env(episode((1.4, 1.5), 0.0, GOAL, 1.6))
    rewards, ends, infos = play(env, [F, F, S])
    last = infos[-1]
    assert ends[-1] == (True, False)
    assert last["distance_to_goal"] == pytest.approx(1.1, abs=1e-3)
    assert last["success"] is False and last["spl"] == 0.0
    assert last["soft_spl"] == pytest.approx(0.3125, abs=1e-3)
    assert sum(rewards) == pytest.approx(0.5 - 0.03, abs=1e-3)  # no bonus
    env.close()


def test_stop_next_to_the_goal_through_a_wall_fails():
    """0.6 m from the goal in straight line, the wall between: the path crosses the wall's
    line x = 4 at y >= 3.08 (the door's lower jamb at 2.9 + the 0.18 m radius), so it is at
    least 2 * sqrt(0.3^2 + 2.08^2) = 4.20 m (less the field's <= 1.3 % error)."""
    env = make_env(episode((3.7, 1.0), 0.0, (4.3, 1.0), 4.2))
    _, ends, infos = play(env, [S])
    first, last = infos
    assert math.dist(first["agent_position"], (4.3, 1.0)) == pytest.approx(0.6)
    assert 4.20 * (1 - 0.013) <= first["distance_to_goal"] <= 4.6
    assert ends == [(True, False)]
    assert last["success"] is False and last["spl"] == 0.0 and last["soft_spl"] == 0.0
    env.close()


def test_reaching_the_goal_without_stop_is_no_success_and_truncates():
    """max_steps 8: 6 moves (1.5 m) take the agent past the goal to 0.1 m beyond it, 2 turns.
    Never terminated; truncated at step 8 with success False, SPL 0, soft SPL =
    (1 - 0.1 / 1.4) * 1.4 / 1.5 = 1.3 / 1.5; a ninth step is refused."""
    env = make_env(episode((1.6, 1.5), 0.0, GOAL, 1.4), max_steps=8)
    _, ends, infos = play(env, [F] * 6 + [L, L])
    assert ends == [(False, False)] * 7 + [(False, True)]
    assert infos[5]["distance_to_goal"] == pytest.approx(0.15, abs=1e-3)  # at 0.15 m: no STOP
    assert infos[5]["goal_sensor"] is True and infos[5]["success"] is False
    last = infos[-1]
    assert last["distance_to_goal"] == pytest.approx(0.1, abs=1e-3)
    assert last["steps"] == 8 and last["success"] is False and last["spl"] == 0.0
    assert last["soft_spl"] == pytest.approx(1.3 / 1.5, abs=1e-3)
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(S)
    env.close()


def test_stop_on_the_last_allowed_step_is_a_stop():
    """max_steps 3: F, F, STOP at step 3 ends the episode as a STOP (terminated, not
    truncated) and succeeds at 0.9 m; SPL 1 (p = 0.5 < l = 1.4), soft SPL 0.5 / 1.4."""
    env = make_env(episode((1.6, 1.5), 0.0, GOAL, 1.4), max_steps=3)
    _, ends, infos = play(env, [F, F, S])
    assert ends == [(False, False), (False, False), (True, False)]
    assert infos[-1]["success"] is True and infos[-1]["spl"] == pytest.approx(1.0)
    assert infos[-1]["soft_spl"] == pytest.approx(0.5 / 1.4, abs=1e-3)
    env.close()


def test_a_blocked_move_without_sliding_adds_no_path_and_counts_a_collision():
    """Facing the wall (x = 3.95) from x = 3.4: 3.65 is free (3.65 + 0.18 < 3.95), 3.90 is
    not. With ``sliding=False`` the blocked move leaves the pose, adds 0 m, counts 1 collision
    and earns only the slack; turning afterwards is no collision."""
    env = make_env(episode((3.4, 1.5), 0.0, (1.0, 1.0), math.dist((3.4, 1.5), (1.0, 1.0))),
                   sliding=False)
    rewards, ends, infos = play(env, [F, F, L, S])
    moved, blocked, turned, stopped = infos[1:]
    assert not moved["collided"] and moved["agent_position"] == pytest.approx((3.65, 1.5))
    assert blocked["collided"] and blocked["collisions"] == 1
    assert blocked["agent_position"] == moved["agent_position"]
    assert blocked["path_length"] == pytest.approx(0.25)
    assert rewards[1] == pytest.approx(-0.01)
    assert not turned["collided"] and turned["collisions"] == 1
    assert stopped["path_length"] == pytest.approx(0.25) and stopped["steps"] == 4
    env.close()


# With the 0.18 m radius, free space ends between x = 3.95 - 0.18 = 3.77 and 3.80 (the grid's
# cell face; the exact one depends on how the wall is rasterised).
FACE = (3.77, 3.80)


def test_a_blocked_move_straight_at_the_wall_stops_at_it():
    """The same walk with sliding: the blocked step goes up to the wall face and no further,
    keeps y, and its path and reward are those of the distance it did move; the observation
after it carries the collision bit."""
    env = make_env(episode((3.4, 1.5), 0.0, (1.0, 1.0), math.dist((3.4, 1.5), (1.0, 1.0))))
    rewards, _, infos = play(env, [F, F])
    obs_seen = env.unwrapped._observe()["collided"]
    moved, blocked = infos[1:]
    x, y = blocked["agent_position"]
    assert blocked["collided"] and blocked["collisions"] == 1 and obs_seen == 1
    assert FACE[0] - 0.03 <= x <= FACE[1] and y == pytest.approx(1.5, abs=1e-9)
    assert blocked["path_length"] == pytest.approx(0.25 + (x - 3.65), abs=1e-9)
    # the reward is the geodesic progress of the distance moved (away from the goal: >= 9 cm)
    progress = moved["distance_to_goal"] - blocked["distance_to_goal"]
    assert rewards[1] == pytest.approx(progress - 0.01) and progress < -0.09
    env.close()


def test_a_step_at_30_degrees_into_the_wall_slides_along_it():
    """From (3.70, 1.5) at 30 degrees the step would end at x = 3.92, inside the wall: x stops
    at the face, and y gains the step's full tangential part, 0.25 sin 30 = 0.125 m."""
    env = make_env(episode((3.70, 1.5), math.radians(30), (1.0, 1.0), 2.8))
    obs, _ = env.reset(seed=0)
    assert obs["collided"] == 0
    obs, _, _, _, info = env.step(F)
    x, y = info["agent_position"]
    assert info["collided"] and obs["collided"] == 1
    assert FACE[0] - 0.03 <= x <= FACE[1] and y == pytest.approx(1.625, abs=1e-9)
    # the path travelled: up the 30 degree line to the wall, then along it to y = 1.625
    to_wall = (x - 3.70) / math.cos(math.radians(30))
    along = 1.625 - (1.5 + (x - 3.70) * math.tan(math.radians(30)))
    assert info["path_length"] == pytest.approx(to_wall + along, abs=1e-3)
    assert info["path_length"] > math.hypot(x - 3.70, 0.125)
    obs, _, _, _, info = env.step(L)  # a turn after it: no collision, the bit clears
    assert not info["collided"] and obs["collided"] == 0
    env.close()


def test_an_episode_ends_after_max_stuck_steps_blocked_steps_in_a_row():
    """max_stuck_steps 3, facing the wall from 3.70 m: the first blocked step still moves up to
    the wall (not stuck); then stuck, turn, turn back, stuck, stuck ends it (the turns neither
    count nor reset), truncated and unsuccessful; a step that moves resets the run; without
    the setting the same walk goes on."""
    ep = episode((3.70, 1.5), 0.0, (1.0, 1.0), 2.75)
    env = make_env(ep, max_stuck_steps=3)
    _, ends, infos = play(env, [F, F, L, R, F, F])
    assert ends == [(False, False)] * 5 + [(False, True)]
    assert infos[-1]["stuck"] and not infos[-1]["success"] and infos[-1]["collisions"] == 4
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(F)
    _, ends, infos = play(env, [F, F, R, R, R, R, R, R, R, R, R, F, F, L, L, L, L, L, L, L, L,
                                L, F, F])
    assert not any(t for _, t in ends) and not infos[-1]["stuck"]  # the free step reset it
    env.close()
    env = make_env(ep)
    _, ends, infos = play(env, [F] * 6)
    assert not any(t for _, t in ends) and infos[-1]["collisions"] == 6
    env.close()
    with pytest.raises(ValueError, match="max_stuck_steps"):
        make_env(ep, max_stuck_steps=0)


def test_the_measure_classes_by_hand():
    from tsgm.env.measures import MEASURE_NAMES, EpisodeMeasures, EpisodeProgress

    m = EpisodeMeasures(success_distance=1.0)
    start = EpisodeProgress(shortest=4.0, start_distance=4.0, distance=4.0, path_length=0.0,
                            collided=False, stopped=False, done=False)
    m.reset(start)
    assert m.values() == {"distance_to_goal": 4.0, "success": False, "spl": 0.0,
                          "soft_spl": 0.0, "collisions": 0, "closest_distance_to_goal": 4.0,
                          "reached": False}
    walking = EpisodeProgress(4.0, 4.0, 2.0, 2.5, collided=True, stopped=False, done=False)
    m.update(walking)
    m.update(walking)
    assert m["collisions"] == 2 and m["spl"] == 0.0  # SPL waits for the end
    # STOP 0.5 m from the goal after 5 m walked on a 4 m shortest path:
    # SPL = 4 / 5 = 0.8; soft SPL = (1 - 0.5 / 4) * 0.8 = 0.7
    m.update(EpisodeProgress(4.0, 4.0, 0.5, 5.0, collided=False, stopped=True, done=True))
    assert m["success"] is True and m["collisions"] == 2
    assert (m["spl"], m["soft_spl"]) == pytest.approx((0.8, 0.7))
    # STOP 1.1 m away: no success, SPL 0; soft SPL = (1 - 1.1 / 4) * 0.8 = 0.58
    m.reset(start)
    m.update(EpisodeProgress(4.0, 4.0, 1.1, 5.0, collided=False, stopped=True, done=True))
    assert (m["success"], m["spl"], m["collisions"]) == (False, 0.0, 0)
    assert m["soft_spl"] == pytest.approx(0.58)
    # truncated 0.5 m away without STOP: not a success (STOP is the agent's call)
    m.reset(start)
    m.update(EpisodeProgress(4.0, 4.0, 0.5, 5.0, collided=False, stopped=False, done=True))
    assert (m["success"], m["spl"]) == (False, 0.0) and m["soft_spl"] == pytest.approx(0.7)
    assert set(m.values()) == set(MEASURE_NAMES)
    with pytest.raises(KeyError, match="no measure named 'spll'"):
        m["spll"]


def test_closest_distance_and_reached_by_hand():
    """Walk 4 -> 0.8 -> 3 m from the goal, truncated without STOP: no success, but the path came
    within the 1 m radius (a perfect stop rule's success); a path that stays at 1.2 m does not."""
    from tsgm.env.measures import EpisodeMeasures, EpisodeProgress

    def at(d: float, done: bool = False) -> EpisodeProgress:
        return EpisodeProgress(4.0, 4.0, d, 1.0, collided=False, stopped=False, done=done)

    m = EpisodeMeasures(success_distance=1.0)
    m.reset(at(4.0))
    for d in (2.0, 0.8, 3.0):
        m.update(at(d))
    m.update(at(3.0, done=True))
    assert (m["success"], m["reached"], m["closest_distance_to_goal"]) == (False, True, 0.8)
    m.reset(at(4.0))
    for d in (1.2, 2.5):
        m.update(at(d))
    assert (m["reached"], m["closest_distance_to_goal"]) == (False, 1.2)
    assert EpisodeMeasures(success_distance=1.5).measures[-1].success_distance == 1.5
    # an env state saved before these measures existed: restored from the saved step's distance
    old = {k: v for k, v in m.values().items() if k not in EpisodeMeasures.ADDED_LATER}
    r = EpisodeMeasures()
    r.set_values(old, at(0.9))
    assert (r["closest_distance_to_goal"], r["reached"], r["collisions"]) == (0.9, True, 0)
    with pytest.raises(ValueError, match="lack"):
        EpisodeMeasures().set_values(old)  # without the step, nothing to restore them from
    with pytest.raises(ValueError, match=r"lack \['collisions'\]"):
        EpisodeMeasures().set_values({k: v for k, v in m.values().items()
                                      if k != "collisions"}, at(0.9))
