"""The exploring expert (tsgm.sim.explorer) on hand-built maps, and tsgm-collect with it.

Two rooms, 4 m x 2 m in all, split by a wall at x = 2 m with a door at its bottom end:
from the start in the left room the goal in the right room is 2 m away but behind the wall,
so an expert that does not know where the goal is must first find the door."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tsgm.sim.actions import Action
from tsgm.sim.explorer import ExplorerExpert
from tsgm.sim.motion import apply_action
from tsgm.sim.navgrid import NavGrid
from tsgm.sim.oracle import ShortestPathFollower, rollout_oracle

RES = 0.05
START = (1.0, 1.5)


def _grid(walls: tuple[float, ...] = (2.0,)) -> NavGrid:
    """2 m deep floor, 2 m per room, inside a one-cell wall ring; a 0.1 m wall at each x of
    ``walls``, with a door for y in [0.1, 0.9] m."""
    rows, cols = int(2.0 / RES) + 2, int(2.0 * (len(walls) + 1) / RES) + 2
    occ = np.zeros((rows, cols), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    x = (np.arange(cols) - 1 + 0.5) * RES  # cell centres, origin at (-RES, -RES)
    y = (np.arange(rows) - 1 + 0.5) * RES
    door = ((y >= 0.1) & (y <= 0.9))[:, None]
    for w in walls:
        occ |= (np.abs(x - w) <= 0.05)[None, :] & ~door
    return NavGrid(occ, (-RES, -RES), RES)


def _walk(grid: NavGrid, goal: tuple[float, float], max_steps: int = 400, **kw):
    """The explorer from START facing +y: (positions, actions, found flags) a step."""
    field = grid.geodesic_field(goal)
    ex = ExplorerExpert(grid, ShortestPathFollower(grid, field), **kw)
    pos, heading = np.array(START), math.pi / 2
    positions, actions, found = [], [], []
    for _ in range(max_steps):
        act = ex.next_action(pos, heading)
        positions.append(pos)
        actions.append(act)
        found.append(ex.found)
        if act == Action.STOP:
            break
        res = apply_action(grid, pos, heading, act)
        pos, heading = res.position, res.heading
    return np.array(positions), actions, found, ex, field


def test_what_a_pose_sees_by_hand():
    """One pose in the middle of the left room, view radius 1 m: every navigable cell within
    0.9 m is seen (open floor), none beyond 1 m and a cell; behind the wall nothing is, and
    the frontier is the rim of the seen disc."""
    grid = _grid()
    field = grid.geodesic_field((3.0, 1.0))
    ex = ExplorerExpert(grid, ShortestPathFollower(grid, field), view_radius=1.0,
                        goal_view_radius=1.0)
    ex.observe(START)
    rc = np.stack(np.indices(grid.shape), -1)
    d = np.linalg.norm(grid.cell_to_world(rc) - START, axis=-1)
    assert ex.seen[grid.navigable & (d <= 0.9)].all()
    assert not ex.seen[d > 1.0 + RES * math.sqrt(2)].any()
    assert not ex.seen[grid.world_to_cell((2.4, 1.5))[0], grid.world_to_cell((2.4, 1.5))[1]]
    front = ex.frontier()
    assert front.any() and (d[front] > 0.85).all() and (d[front] <= 1.0 + RES * 2).all()
    assert not ex.found  # the goal is 2 m away behind the wall


def test_the_explorer_does_not_know_where_the_goal_is_until_it_sees_it():
    """Two goals in the right room, both out of sight from the left one: the explorer's
    actions are the same for both until one of them comes into sight, and that happens at the
    first pose within the goal view radius with a clear line to it."""
    grid = _grid()
    goals = [(3.0, 1.5), (3.5, 1.7)]
    walks = [_walk(grid, g, goal_view_radius=1.5, view_radius=3.0) for g in goals]
    first = [w[2].index(True) for w in walks]
    k = min(first)
    assert k > 10  # it had to look for the door
    assert walks[0][1][:k] == walks[1][1][:k]
    for (positions, _, found, _, field), t in zip(walks, first, strict=True):
        # by hand: the straight line to the goal cell's centre, sampled every 1 cm on the
        # obstacle map, and its length (a cell's diagonal of slack at both ends)
        centre = grid.cell_to_world(grid.world_to_cell(field.goal_point))

        def clear(p, centre=centre):
            pts = p + np.linspace(0, 1, 400)[:, None] * (centre - p)
            rc = grid.world_to_cell(pts)
            return not grid.occupied[rc[:, 0], rc[:, 1]].any()

        slack = RES * math.sqrt(2)
        d = np.linalg.norm(positions - centre, axis=1)
        assert d[t] <= 1.5 + slack and clear(positions[t])
        assert all(d[j] > 1.5 - slack or not clear(positions[j]) for j in range(t))
        assert all(found[t:])  # once in sight, it stays found


def test_the_explorer_searches_the_nearer_door_first():
    """Three rooms in a row, doors at the bottom of both walls; the start in the middle room
    near its left door and facing it, the goal in the right room. The oracle walks right; the
    explorer sees the middle room whole, takes the nearer frontier (the left door), looks into
    the left room, then goes right: both STOP within the oracle's 0.5 m stop radius, the
    explorer after at least the 2 x 0.6 m there and back to the left door."""
    grid = _grid((2.0, 4.0))
    start, goal = (2.3, 1.5), (5.0, 1.5)
    field = grid.geodesic_field(goal)
    oracle = rollout_oracle(grid, field, start, math.pi)
    ex = ExplorerExpert(grid, ShortestPathFollower(grid, field), goal_view_radius=1.5)
    explorer = rollout_oracle(grid, field, start, math.pi, expert=ex)
    assert oracle.success and explorer.success and explorer.final_distance <= 0.5
    geodesic = float(field.distance(start))
    # the oracle stops once within 0.5 m: its path is the geodesic less up to 0.5 m and a step
    assert geodesic - 0.75 <= oracle.path_length <= geodesic
    assert oracle.positions[:, 0].min() >= start[0] - 0.3  # it never heads left
    assert explorer.positions[:, 0].min() < 2.0  # the explorer went through the left door
    assert explorer.path_length > oracle.path_length + 1.2
    assert ex.found and ex.fallbacks == 0


def test_a_goal_in_sight_from_the_start_is_the_oracles_episode():
    """Goal 1.5 m away in the same room: found at the first pose, so every action is the
    shortest-path oracle's."""
    grid = _grid()
    goal = (1.0, 0.3)
    field = grid.geodesic_field(goal)
    oracle = rollout_oracle(grid, field, START, math.pi / 2)
    ex = ExplorerExpert(grid, ShortestPathFollower(grid, field))
    explorer = rollout_oracle(grid, field, START, math.pi / 2, expert=ex)
    assert explorer.actions.tolist() == oracle.actions.tolist()


def test_bad_radii_are_refused():
    grid = _grid()
    follower = ShortestPathFollower(grid, grid.geodesic_field((3.0, 1.5)))
    with pytest.raises(ValueError, match="goal_view_radius"):
        ExplorerExpert(grid, follower, view_radius=2.0, goal_view_radius=2.5)


def test_collect_with_the_explorer_records_it_and_its_labels_replay(tmp_path):
    """tsgm-collect rollout.expert=explorer: the manifest records the expert; a fresh env and
    a fresh explorer fed the stored poses give the stored labels; the episodes succeed."""
    from test_collect_drivers import collect, episodes
    from tsgm.data.collect import make_env
    from tsgm.data.shards import read_manifest

    out = tmp_path / "explorer"
    metrics = collect(out, "rollout.expert=explorer", "rollout.goal_view_radius=2.0")
    manifest = read_manifest(out)
    assert manifest.config["rollout"] == {
        "policy": "oracle", "round": 0,
        "expert": {"name": "explorer", "view_radius": 3.0, "goal_view_radius": 2.0}}
    assert metrics["stop_labels_per_episode"] == 1.0
    for reader, row, s in episodes(out):
        e = reader.episodes
        env = make_env(manifest.config["env"], int(e["house_seed"][row]))
        try:
            difficulty = ("easy", "medium", "hard")[int(e["difficulty"][row])]
            env.reset(seed=int(e["reset_seed"][row]), options={"difficulty": difficulty})
            u = env.unwrapped
            ex = ExplorerExpert(u.sim.house.navgrid, u.new_oracle(), view_radius=3.0,
                                goal_view_radius=2.0)
            poses = zip(s["position"], s["heading"], strict=True)
            labels = [ex.next_action(p, h) for p, h in poses]
            assert labels == s["action"].tolist()
        finally:
            env.close()
        assert bool(e["success"][row])


def test_collect_refuses_an_unknown_expert_and_bad_radii(tmp_path):
    from test_collect_drivers import collect

    with pytest.raises(ValueError, match="rollout.expert='explorerr'"):
        collect(tmp_path / "a", "rollout.expert=explorerr")
    with pytest.raises(ValueError, match="rollout.goal_view_radius=4.0"):
        collect(tmp_path / "b", "rollout.expert=explorer", "rollout.goal_view_radius=4.0")
