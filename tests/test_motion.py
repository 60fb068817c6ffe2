"""Discrete actions and agent kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tsgm.sim import actions
from tsgm.sim.actions import Action, parse_action
from tsgm.sim.motion import ActuationNoise, apply_action, forward_target, wrap_angle
from tsgm.sim.navgrid import NavGrid

RES = 0.05


def room_with_wall() -> NavGrid:
    """A 4 m x 3 m room with a wall at x in [2.5, 2.6] over the full height."""
    occ = np.zeros((60, 80), dtype=bool)
    occ[:, 50:52] = True
    return NavGrid(occ, (0.0, 0.0), RES, agent_radius=0.18)


def test_action_space_constants() -> None:
    assert (actions.STOP, actions.MOVE_FORWARD, actions.TURN_LEFT, actions.TURN_RIGHT) == (
        0,
        1,
        2,
        3,
    )
    assert actions.NUM_ACTIONS == 4
    assert actions.ACTION_NAMES == ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
    assert [a.name for a in Action] == list(actions.ACTION_NAMES)
    assert actions.DEFAULT_FORWARD_STEP == 0.25
    assert pytest.approx(math.radians(10)) == actions.DEFAULT_TURN_ANGLE


@pytest.mark.parametrize("heading", [0.0, 0.3, math.pi / 2, -2.0, math.pi])
def test_forward_moves_exactly_one_step_along_heading(heading: float) -> None:
    grid = room_with_wall()
    start = np.array([1.2, 1.5])
    res = apply_action(grid, start, heading, actions.MOVE_FORWARD)
    assert not res.collided
    delta = res.position - start
    assert np.linalg.norm(delta) == pytest.approx(0.25, abs=1e-12)
    assert delta == pytest.approx(0.25 * np.array([math.cos(heading), math.sin(heading)]))
    assert res.heading == pytest.approx(wrap_angle(heading))
    assert np.array_equal(res.position, forward_target(start, heading, 0.25))
    assert res.position is not start and np.array_equal(start, [1.2, 1.5])  # input untouched


def test_turns_and_wrapping() -> None:
    grid = room_with_wall()
    pos = (1.0, 1.0)
    left = apply_action(grid, pos, 0.0, actions.TURN_LEFT)
    right = apply_action(grid, pos, 0.0, actions.TURN_RIGHT)
    assert left.heading == pytest.approx(math.radians(10))
    assert right.heading == pytest.approx(-math.radians(10))
    assert not left.collided and not right.collided
    assert np.array_equal(left.position, pos) and np.array_equal(right.position, pos)
    # Crossing +-pi wraps into (-pi, pi].
    near_pi = math.pi - math.radians(5)
    wrapped = apply_action(grid, pos, near_pi, actions.TURN_LEFT).heading
    assert wrapped == pytest.approx(-math.pi + math.radians(5))
    wrapped = apply_action(grid, pos, -near_pi, actions.TURN_RIGHT).heading
    assert wrapped == pytest.approx(math.pi - math.radians(5))
    # 36 left turns come back to the start heading.
    h = 0.3
    for _ in range(36):
        h = apply_action(grid, pos, h, actions.TURN_LEFT).heading
        assert -math.pi < h <= math.pi
    assert h == pytest.approx(0.3, abs=1e-9)
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-7.0) == pytest.approx(-7.0 + 2 * math.pi)
    assert wrap_angle(0.0) == 0.0
    # Custom step sizes.
    res = apply_action(grid, pos, 0.0, actions.TURN_LEFT, turn_angle=math.radians(30))
    assert res.heading == pytest.approx(math.radians(30))
    res = apply_action(grid, pos, 0.0, actions.MOVE_FORWARD, forward_step=0.1)
    assert res.position == pytest.approx((1.1, 1.0))


def test_stop_does_not_move() -> None:
    grid = room_with_wall()
    res = apply_action(grid, (1.0, 1.0), 7.0, actions.STOP)
    assert np.array_equal(res.position, (1.0, 1.0))
    assert res.heading == pytest.approx(wrap_angle(7.0))
    assert not res.collided


def test_blocked_forward_without_sliding_stays_put_and_reports_collision() -> None:
    grid = room_with_wall()
    # 0.2 m from the inflated wall face (x = 2.5 - 0.18 - ...): one step would cross it.
    start = np.array([2.15, 1.5])
    assert grid.is_navigable(start)
    res = apply_action(grid, start, 0.0, actions.MOVE_FORWARD, sliding=False)
    assert res.collided
    assert np.array_equal(res.position, start)  # no sliding
    assert res.heading == 0.0
    # Grazing the wall at a shallow angle is blocked as a whole too (no sliding along it).
    res = apply_action(grid, start, math.radians(20), actions.MOVE_FORWARD, sliding=False)
    assert res.collided and np.array_equal(res.position, start)
    # Facing away is fine; and the outer walls (space beyond the grid) block as well.
    assert not apply_action(grid, start, math.pi, actions.MOVE_FORWARD).collided
    assert apply_action(grid, (0.3, 1.5), math.pi, actions.MOVE_FORWARD).collided
    # A turn next to a wall never collides.
    assert not apply_action(grid, start, 0.0, actions.TURN_LEFT).collided


# Navigable space of room_with_wall, by hand: a cell is navigable when its centre is more than
# the 0.18 m radius from every occupied cell centre. The wall's first cell centre is x = 2.525,
# so the last navigable column is centred at 2.325 and free space ends at x = 2.35; the grid's
# occupied border ring (centres at y = 3.025) ends it at y = 2.85.
FACE_X, TOP_Y = 2.35, 2.85
TOL = 1e-4  # the contact bisection's tolerance


def test_straight_into_a_wall_moves_up_to_it() -> None:
    res = apply_action(grid := room_with_wall(), (2.15, 1.5), 0.0, actions.MOVE_FORWARD)
    assert res.collided and res.distance == pytest.approx(0.2, abs=TOL)
    assert FACE_X - TOL <= res.position[0] < FACE_X  # 0.2 m of the 0.25 m, then the wall
    assert res.position[1] == pytest.approx(1.5, abs=1e-12)
    assert grid.is_navigable(res.position)


@pytest.mark.parametrize("degrees", [20.0, 45.0, -45.0, 70.0])
def test_a_diagonal_step_into_a_wall_slides_along_it(degrees: float) -> None:
    """The normal (x) part of the step stops at the wall; the tangential (y) part is kept in
    full, so y moves by exactly 0.25 sin(angle)."""
    grid = room_with_wall()
    start = (2.30, 1.5)
    h = math.radians(degrees)
    res = apply_action(grid, start, h, actions.MOVE_FORWARD)
    assert res.collided and res.heading == pytest.approx(h)
    assert FACE_X - TOL <= res.position[0] < FACE_X
    assert res.position[1] == pytest.approx(1.5 + 0.25 * math.sin(h), abs=1e-9)
    assert grid.is_navigable(res.position)
    assert grid.segment_is_free(start, res.position)
    # travelled: 0.05 / cos(h) to the wall, then the rest of the step's tangential part
    to_wall = (FACE_X - start[0]) / math.cos(h)
    assert res.distance == pytest.approx(to_wall + (0.25 - to_wall) * abs(math.sin(h)),
                                         abs=2 * TOL)


def test_a_step_into_a_corner_ends_in_the_corner_and_the_next_one_stays() -> None:
    """From (2.25, 2.70) at 45 degrees the wall (0.1 m of x away) is met before the top
    (0.15 m of y away): contact at (2.35, 2.80); the y part of the rest (0.077 m) is cut at the
    top after 0.05 m, so the step ends in the corner (2.35, 2.85)."""
    grid = room_with_wall()
    res = apply_action(grid, (2.25, 2.70), math.radians(45), actions.MOVE_FORWARD)
    assert res.collided
    assert FACE_X - TOL <= res.position[0] < FACE_X
    assert TOP_Y - TOL <= res.position[1] < TOP_Y
    again = apply_action(grid, res.position, math.radians(45), actions.MOVE_FORWARD)
    assert again.collided and np.hypot(*(again.position - res.position)) < 2 * TOL


def test_sliding_never_leaves_free_space_or_moves_farther_than_a_step() -> None:
    grid = room_with_wall()
    rng = np.random.default_rng(0)
    for _ in range(300):
        start = grid.sample_navigable(rng)
        h = float(rng.uniform(-math.pi, math.pi))
        res = apply_action(grid, start, h, actions.MOVE_FORWARD)
        free = grid.segment_is_free(start, forward_target(start, h, 0.25))
        assert res.collided == (not free)
        assert grid.is_navigable(res.position) and grid.segment_is_free(start, res.position)
        assert np.hypot(*(res.position - start)) <= res.distance + 1e-12 <= 0.25 + 2e-12


@pytest.mark.parametrize("bad", [4, -1, 1.5, 1.0, "forward", None, True, [1], np.float32(2)])
def test_invalid_action_raises_with_value(bad: object) -> None:
    grid = room_with_wall()
    with pytest.raises(ValueError, match="invalid action") as info:
        apply_action(grid, (1.0, 1.0), 0.0, bad)
    assert repr(bad) in str(info.value)


def test_integer_like_actions_are_accepted() -> None:
    grid = room_with_wall()
    for value in (np.int64(2), np.array(2), Action.TURN_LEFT, 2):
        assert parse_action(value) is Action.TURN_LEFT
        res = apply_action(grid, (1.0, 1.0), 0.0, value)
        assert res.heading == pytest.approx(math.radians(10))


def test_noise_is_seeded_and_optional() -> None:
    grid = room_with_wall()
    noise = ActuationNoise(forward_std=0.05, turn_std=math.radians(3))
    assert noise.active and not ActuationNoise().active

    def run(seed: int) -> list[tuple[float, float, float]]:
        rng = np.random.default_rng(seed)
        pos, h, out = np.array([1.0, 1.5]), 0.0, []
        for a in [1, 2, 1, 3, 3, 1, 2, 1]:
            r = apply_action(grid, pos, h, a, rng=rng, noise=noise)
            pos, h = r.position, r.heading
            out.append((float(pos[0]), float(pos[1]), h))
        return out

    assert run(7) == run(7)
    assert run(7) != run(8)
    exact = apply_action(grid, (1.0, 1.5), 0.0, actions.MOVE_FORWARD)
    noisy = [
        apply_action(grid, (1.0, 1.5), 0.0, 1, rng=np.random.default_rng(s), noise=noise)
        for s in range(50)
    ]
    steps = np.array([r.position[0] - 1.0 for r in noisy])
    assert np.all(steps >= 0) and 0.01 < steps.std() < 0.1
    assert abs(steps.mean() - 0.25) < 0.03
    assert all(r.position[1] == exact.position[1] for r in noisy)  # along the heading only
    turns = [
        apply_action(grid, (1.0, 1.5), 0.0, 2, rng=np.random.default_rng(s), noise=noise).heading
        for s in range(50)
    ]
    assert 0.01 < np.std(turns) < 0.1
    with pytest.raises(ValueError, match="Generator"):
        apply_action(grid, (1.0, 1.5), 0.0, 1, noise=noise)
    # Zero noise needs no generator and matches the exact model.
    same = apply_action(grid, (1.0, 1.5), 0.0, 1, noise=ActuationNoise())
    assert np.array_equal(same.position, exact.position)
    with pytest.raises(ValueError):
        ActuationNoise(forward_std=-0.1)
