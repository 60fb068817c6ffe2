"""Shortest-path oracle: success, path efficiency, no collisions, no oscillation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tsgm.sim.actions import Action
from tsgm.sim.motion import ActuationNoise, apply_action
from tsgm.sim.navgrid import NavGrid
from tsgm.sim.oracle import RolloutResult, ShortestPathFollower, rollout_oracle

RES = 0.05


def walls(w: float, h: float, t: float = 0.1) -> list[tuple[float, ...]]:
    return [
        (w / 2, t / 2, w / 2, t / 2, 0.0),
        (w / 2, h - t / 2, w / 2, t / 2, 0.0),
        (t / 2, h / 2, t / 2, h / 2, 0.0),
        (w - t / 2, h / 2, t / 2, h / 2, 0.0),
    ]


def make_grid(w: float, h: float, boxes: list[tuple[float, ...]]) -> NavGrid:
    shape = (round(h / RES), round(w / RES))
    return NavGrid.from_boxes(np.array(boxes, dtype=float), (0.0, 0.0), shape, RES)


def empty_room() -> NavGrid:
    return make_grid(6, 5, walls(6, 5))


def wall_with_door() -> NavGrid:
    # Wall at x = 4 with a 0.9 m door at y in [2.0, 2.9].
    b = walls(8, 5) + [(4.0, 1.025, 0.05, 0.975, 0.0), (4.0, 3.925, 0.05, 1.025, 0.0)]
    return make_grid(8, 5, b)


def u_corridor() -> NavGrid:
    # 6 m x 6 m, a block leaves a 1 m wide U: left leg, bottom, right leg.
    return make_grid(6, 6, walls(6, 6) + [(3.0, 3.75, 2.0, 2.25, 0.0)])


def obstacles_near_path() -> NavGrid:
    # Pillars and slanted walls across the room's main diagonals.
    b = walls(7, 6) + [
        (2.0, 2.0, 0.25, 0.25, 0.3),
        (3.5, 3.0, 0.05, 1.2, 0.6),
        (5.0, 4.2, 0.4, 0.15, -0.4),
        (5.2, 1.5, 0.6, 0.05, -0.3),
        (1.6, 4.5, 0.05, 0.8, 1.2),
    ]
    return make_grid(7, 6, b)


def clutter(seed: int) -> NavGrid:
    rng = np.random.default_rng(seed)
    b = walls(8, 7)
    for _ in range(25):
        b.append(
            (
                rng.uniform(0.5, 7.5),
                rng.uniform(0.5, 6.5),
                rng.uniform(0.05, 0.5),
                rng.uniform(0.05, 0.5),
                rng.uniform(-3, 3),
            )
        )
    return make_grid(8, 7, b)


def episodes(grid: NavGrid, n: int, seed: int, min_dist: float = 1.0) -> list[RolloutResult]:
    rng = np.random.default_rng(seed)
    comp = grid.largest_component()
    out = []
    while len(out) < n:
        start = grid.sample_navigable(rng, comp)
        field = grid.geodesic_field(grid.sample_navigable(rng, comp))
        if field.distance(start) < min_dist:
            continue
        out.append(rollout_oracle(grid, field, start, rng.uniform(-math.pi, math.pi)))
    return out


def reversals(result: RolloutResult) -> int:
    """Turns that immediately undo the previous turn at the same position."""
    a = result.actions
    turn_pair = {(Action.TURN_LEFT, Action.TURN_RIGHT), (Action.TURN_RIGHT, Action.TURN_LEFT)}
    return sum((int(a[i - 1]), int(a[i])) in turn_pair for i in range(1, a.size))


LAYOUTS = {
    "empty_room": (empty_room, 0),
    "wall_with_door": (wall_with_door, 1),
    "u_corridor": (u_corridor, 2),
    "obstacles_near_path": (obstacles_near_path, 3),
}


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_follower_reaches_goal_efficiently(name: str) -> None:
    build, seed = LAYOUTS[name]
    grid = build()
    results = episodes(grid, 40, seed=seed)
    success = np.mean([r.success and r.final_distance <= 0.5 for r in results])
    assert success >= 0.99
    spl = np.mean([r.spl for r in results])
    assert spl >= 0.99
    for r in results:
        assert r.stopped and r.num_steps <= 500
        assert r.actions[-1] == Action.STOP and (r.actions[:-1] != Action.STOP).all()
        # Travelled path <= geodesic + small slack (it stops up to 0.5 m early).
        assert r.path_length <= r.start_distance + 0.25
        assert not r.collided.any()
        assert reversals(r) == 0
        assert grid.is_navigable(r.positions).all()
        assert r.positions.shape == (r.num_steps + 1, 2)
        assert r.headings.shape == (r.num_steps + 1,)


def test_follower_in_clutter_with_narrow_gaps() -> None:
    # Random furniture makes squeezes the 0.25 m / 10 degree lattice cannot take head-on;
    # the escape search handles them.
    results = []
    for seed in range(3):
        results += episodes(clutter(100 + seed), 25, seed=seed)
    success = np.mean([r.success and r.final_distance <= 0.5 for r in results])
    assert success >= 0.99
    assert np.mean([r.spl for r in results]) >= 0.97
    for r in results:
        assert r.stopped and r.final_distance <= 0.5  # stopped by the stop rule, in time
        assert not r.collided.any() and reversals(r) == 0
        # every step that moved was a full 0.25 m forward step (noise-free, nothing blocked)
        n_forward = int((r.actions == Action.MOVE_FORWARD).sum())
        assert r.path_length == pytest.approx(0.25 * n_forward, abs=1e-9)
        # squeezes cost the escape search a little, never a detour: geodesic + 0.5 m at most
        assert r.path_length <= r.start_distance + 0.5


def test_stop_within_radius_and_straight_line_in_open_room() -> None:
    grid = empty_room()
    field = grid.geodesic_field((4.5, 2.5))
    follower = ShortestPathFollower(grid, field)
    assert follower.next_action((4.2, 2.5), 0.0) == Action.STOP
    assert follower.next_action((3.9, 2.5), 0.0) == Action.MOVE_FORWARD
    assert follower.next_action((3.9, 2.5), math.pi / 2) == Action.TURN_RIGHT
    # Same position, opposite side: without reset() this would look like a flip-flop and the
    # guard would keep turning right; a new episode starts with reset().
    assert follower.next_action((3.9, 2.5), -math.pi / 2) == Action.TURN_RIGHT
    follower.reset()
    assert follower.next_action((3.9, 2.5), -math.pi / 2) == Action.TURN_LEFT
    # Facing straight at a goal 2.9 m away: 10 forward steps (to 0.4 m), then STOP.
    r = rollout_oracle(grid, field, (1.6, 2.5), 0.0)
    assert list(r.actions) == [Action.MOVE_FORWARD] * 10 + [Action.STOP]
    assert r.spl == 1.0 and r.final_distance == pytest.approx(0.4)
    assert r.path_length == pytest.approx(2.5) and r.start_distance == pytest.approx(2.9, abs=1e-3)
    # Facing away: turns one way only (18 turns), then straight.
    r = rollout_oracle(grid, field, (1.6, 2.5), math.pi)
    turns = r.actions[r.actions != Action.MOVE_FORWARD][:-1]
    assert len(turns) == 18 and len(set(turns.tolist())) == 1


def test_unreachable_goal_and_boxed_in_agent_stop() -> None:
    # Two sealed rooms: the goal is in the other one.
    b = walls(6, 3) + [(3.0, 1.5, 0.05, 1.5, 0.0)]
    grid = make_grid(6, 3, b)
    field = grid.geodesic_field((1.0, 1.5))
    r = rollout_oracle(grid, field, (5.0, 1.5), 0.0)
    assert math.isinf(r.start_distance)
    assert r.stopped and not r.success and r.num_steps == 1
    # A pocket too small for any 0.25 m step: nothing to do but STOP.
    pocket = np.ones((40, 40), dtype=bool)
    pocket[10:13, 10:13] = False
    tiny = NavGrid(pocket, (0, 0), RES, agent_radius=0.0)
    field = tiny.geodesic_field(tiny.cell_to_world((10, 10)))
    follower = ShortestPathFollower(tiny, field, stop_radius=0.01)
    assert follower.target_offset(tiny.cell_to_world((12, 12)), 0.3) is None
    assert follower.plan_escape(tiny.cell_to_world((12, 12)), 0.3) is None
    assert follower.next_action(tiny.cell_to_world((12, 12)), 0.3) == Action.STOP


def test_escape_plan_is_executable_and_makes_progress() -> None:
    grid = clutter(101)
    rng = np.random.default_rng(0)
    for _ in range(5):
        start = grid.sample_navigable(rng, grid.largest_component())
        field = grid.geodesic_field(grid.sample_navigable(rng, grid.largest_component()))
        d0 = field.distance(start)
        if d0 < 1.0:
            continue
        follower = ShortestPathFollower(grid, field)
        heading = rng.uniform(-math.pi, math.pi)
        plan = follower.plan_escape(start, heading)
        assert plan is not None
        pos, h = np.array(start), heading
        for expected_pos, expected_h, action in plan:
            assert np.array_equal(expected_pos, pos) and expected_h == h
            res = apply_action(grid, pos, h, action)
            assert not res.collided
            pos, h = res.position, res.heading
        assert field.distance(pos) <= d0 - 0.125 + 1e-12


def test_noisy_rollouts_are_reproducible_and_still_succeed() -> None:
    grid = wall_with_door()
    noise = ActuationNoise(forward_std=0.02, turn_std=math.radians(1.0))
    rng = np.random.default_rng(11)
    pairs = []
    while len(pairs) < 15:
        s, g = grid.sample_navigable(rng, size=2)
        field = grid.geodesic_field(g)
        if field.distance(s) >= 1.5:
            pairs.append((s, field, rng.uniform(-math.pi, math.pi)))
    results = []
    for i, (s, field, h) in enumerate(pairs):
        a = rollout_oracle(grid, field, s, h, noise=noise, rng=np.random.default_rng(i))
        b = rollout_oracle(grid, field, s, h, noise=noise, rng=np.random.default_rng(i))
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.positions, b.positions)
        results.append(a)
    assert np.mean([r.success for r in results]) >= 0.9
    for r in results:
        # noise of 2 cm / 1 degree a step stays within the noise-free slack (see above)
        assert r.stopped and r.path_length <= r.start_distance + 0.25


def test_max_steps_and_field_grid_mismatch() -> None:
    grid = empty_room()
    field = grid.geodesic_field((5.0, 4.0))
    r = rollout_oracle(grid, field, (1.0, 1.0), 0.0, max_steps=5)
    assert r.num_steps == 5 and not r.stopped and not r.success and r.spl == 0.0
    with pytest.raises(ValueError):
        ShortestPathFollower(empty_room(), field)
