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


def test_blocked_forward_stays_put_and_reports_collision() -> None:
    grid = room_with_wall()
    # 0.2 m from the inflated wall face (x = 2.5 - 0.18 - ...): one step would cross it.
    start = np.array([2.15, 1.5])
    assert grid.is_navigable(start)
    res = apply_action(grid, start, 0.0, actions.MOVE_FORWARD)
    assert res.collided
    assert np.array_equal(res.position, start)  # no sliding
    assert res.heading == 0.0
    # Grazing the wall at a shallow angle is blocked as a whole too (no sliding along it).
    res = apply_action(grid, start, math.radians(20), actions.MOVE_FORWARD)
    assert res.collided and np.array_equal(res.position, start)
    # Facing away is fine; and the outer walls (space beyond the grid) block as well.
    assert not apply_action(grid, start, math.pi, actions.MOVE_FORWARD).collided
    assert apply_action(grid, (0.3, 1.5), math.pi, actions.MOVE_FORWARD).collided
    # A turn next to a wall never collides.
    assert not apply_action(grid, start, 0.0, actions.TURN_LEFT).collided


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
