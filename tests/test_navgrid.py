"""Navigation grid: rasterisation, inflation, connectivity, segment checks, geodesic fields."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from tsgm.sim.navgrid import (
    GOAL_PARENT,
    NavGrid,
    rasterize_obstacles,
    stencil_offsets,
)

RES = 0.05


def cell_centres(grid: NavGrid) -> np.ndarray:
    rows, cols = grid.shape
    rr, cc = np.mgrid[:rows, :cols]
    return grid.cell_to_world(np.stack([rr, cc], axis=-1))


def bfs_steps(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Independent 4-connected breadth-first search; -1 where unreachable."""
    steps = np.full(free.shape, -1, dtype=np.int64)
    steps[start] = 0
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nr, nc = r + dr, c + dc
            if (
                0 <= nr < free.shape[0]
                and 0 <= nc < free.shape[1]
                and free[nr, nc]
                and steps[nr, nc] < 0
            ):
                steps[nr, nc] = steps[r, c] + 1
                queue.append((nr, nc))
    return steps


# -- rasterisation -------------------------------------------------------------------------------


def test_rasterize_axis_aligned_box_counts_cells() -> None:
    # x in [0.75, 1.25] -> 10 columns (centres 0.775..1.225); y in [0.9, 1.1] -> 4 rows.
    occ = rasterize_obstacles([[1.0, 1.0, 0.25, 0.1, 0.0]], (0.0, 0.0), (40, 40), RES)
    assert occ.dtype == bool and occ.shape == (40, 40)
    assert occ.sum() == 40
    rows, cols = np.nonzero(occ)
    assert (rows.min(), rows.max()) == (18, 21)
    assert (cols.min(), cols.max()) == (15, 24)


def test_rasterize_respects_origin_yaw_and_clipping() -> None:
    origin = (-2.0, 3.0)
    # Rotated by 90 degrees: the long side now runs along y.
    occ = rasterize_obstacles([[-1.0, 4.0, 0.25, 0.1, math.pi / 2]], origin, (40, 40), RES)
    rows, cols = np.nonzero(occ)
    assert occ.sum() == 40
    assert rows.max() - rows.min() + 1 == 10 and cols.max() - cols.min() + 1 == 4
    # A 45-degree box: area is preserved up to discretisation.
    occ = rasterize_obstacles([[1.0, 1.0, 0.5, 0.2, math.pi / 4]], (0, 0), (40, 40), RES)
    assert occ.sum() * RES**2 == pytest.approx(4 * 0.5 * 0.2, rel=0.08)
    # Boxes partly or fully outside the grid are clipped, not errors.
    occ = rasterize_obstacles(
        [[0.0, 0.0, 0.1, 0.1, 0.0], [9.0, 9.0, 1.0, 1.0, 0.0]], (0, 0), (10, 10)
    )
    assert occ.sum() == 4
    # No boxes: an empty grid.
    assert not rasterize_obstacles(np.zeros((0, 5)), (0, 0), (5, 6)).any()
    with pytest.raises(ValueError):
        rasterize_obstacles(np.zeros((3, 4)), (0, 0), (5, 5))


def test_rasterize_many_boxes_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    n = 60
    boxes = np.c_[
        rng.uniform(0, 5, n),
        rng.uniform(0, 4, n),
        rng.uniform(0.02, 0.6, n),
        rng.uniform(0.02, 0.3, n),
        rng.uniform(-math.pi, math.pi, n),
    ]
    grid = rasterize_obstacles(boxes, (0.0, 0.0), (80, 100), RES)
    rr, cc = np.mgrid[:80, :100]
    px, py = (cc + 0.5) * RES, (rr + 0.5) * RES
    brute = np.zeros((80, 100), dtype=bool)
    for cx, cy, hx, hy, yaw in boxes:
        lx = math.cos(yaw) * (px - cx) + math.sin(yaw) * (py - cy)
        ly = -math.sin(yaw) * (px - cx) + math.cos(yaw) * (py - cy)
        brute |= (np.abs(lx) <= hx) & (np.abs(ly) <= hy)
    assert np.array_equal(grid, brute)


# -- grid geometry and inflation ------------------------------------------------------------------


def test_cell_world_conventions() -> None:
    grid = NavGrid(np.zeros((30, 40), dtype=bool), (1.0, -2.0), RES, agent_radius=0.0)
    assert grid.shape == (30, 40)
    # Cell (r, c) centre = origin + ((c + 0.5) res, (r + 0.5) res).
    assert np.allclose(grid.cell_to_world((2, 3)), (1.0 + 3.5 * RES, -2.0 + 2.5 * RES))
    assert tuple(grid.world_to_cell((1.0 + 3.5 * RES, -2.0 + 2.5 * RES))) == (2, 3)
    pts = np.random.default_rng(1).uniform((1.0, -2.0), (3.0, -0.5), size=(50, 2))
    rc = grid.world_to_cell(pts)
    assert np.all(np.abs(grid.cell_to_world(rc) - pts) <= RES / 2 + 1e-12)
    assert grid.extent == pytest.approx((1.0, 3.0, -2.0, -0.5))
    assert grid.is_navigable((1.5, -1.0)) is True
    assert grid.is_navigable((0.99, -1.0)) is False  # outside the grid
    assert grid.is_navigable((1.5, -0.49)) is False
    assert grid.is_navigable((np.nan, -1.0)) is False
    assert grid.is_navigable(pts).shape == (50,)


def test_inflation_is_exact_disk_around_obstacle_centres() -> None:
    occ = np.zeros((41, 41), dtype=bool)
    occ[20, 20] = True
    radius = 0.18
    grid = NavGrid(occ, (0.0, 0.0), RES, agent_radius=radius)
    centres = cell_centres(grid)
    obstacle = grid.cell_to_world((20, 20))
    to_obstacle = np.linalg.norm(centres - obstacle, axis=-1)
    # Space beyond the grid is occupied: distance to the nearest centre of the outer ring.
    r, c = np.mgrid[:41, :41]
    to_border = RES * np.minimum.reduce([r + 1, c + 1, 41 - r, 41 - c])
    expected = np.minimum(to_obstacle, to_border) > radius
    assert np.array_equal(grid.navigable, expected)
    assert np.allclose(grid.clearance, np.minimum(to_obstacle, to_border))
    # Around the obstacle: a 0.18 m disk = all cells within 3.6 cells are blocked.
    assert not grid.navigable[20, 17] and grid.navigable[20, 16]
    assert not grid.navigable[22, 22] and grid.navigable[23, 23]


def test_navigable_area_in_square_metres() -> None:
    free = np.zeros((60, 80), dtype=bool)  # a 4 m x 3 m room, nothing inside
    assert NavGrid(free, (0, 0), RES, agent_radius=0.0).navigable_area() == pytest.approx(12.0)
    # radius 0.18: cells within 0.18 m of the outer ring's centres are lost, 3 per side.
    grid = NavGrid(free, (0, 0), RES, agent_radius=0.18)
    assert grid.navigable_area() == pytest.approx((80 - 6) * (60 - 6) * RES**2)
    occ = free.copy()
    occ[:, 40] = True  # a full-height wall splits the room
    assert NavGrid(occ, (0, 0), RES, 0.0).navigable_area() == pytest.approx(12.0 - 3.0 * RES)


# -- segments -------------------------------------------------------------------------------------


def test_segment_is_free_walls_and_corners() -> None:
    occ = np.zeros((40, 40), dtype=bool)
    occ[10:30, 20] = True  # wall x in [1.0, 1.05], y in [0.5, 1.5]
    grid = NavGrid(occ, (0, 0), RES, agent_radius=0.0)
    assert grid.segment_is_free((0.3, 1.0), (0.9, 1.0))
    assert not grid.segment_is_free((0.3, 1.0), (1.5, 1.0))  # through the wall
    assert grid.segment_is_free((0.3, 0.3), (1.5, 0.3))  # below it
    # Clipping the wall's lower-left corner (1.0, 0.5) by ~1 mm is detected (exact traversal,
    # no sampling); the same segment 2 mm lower is free.
    assert not grid.segment_is_free((0.8, 0.701), (1.2, 0.301))
    assert grid.segment_is_free((0.8, 0.699), (1.2, 0.299))
    assert not grid.segment_is_free((0.3, 1.8), (0.3, 2.5))  # leaves the grid
    assert grid.segment_is_free((0.3, 1.0), (0.3, 1.0))  # a point
    assert not grid.segment_is_free((1.02, 1.0), (1.02, 1.0))


def test_batched_segments_agree_with_single_checks() -> None:
    # The oracle checks candidate moves in a batch and the simulator one at a time: the answer
    # must not depend on batching (it did with point sampling, which caused collisions).
    rng = np.random.default_rng(2)
    occ = rasterize_obstacles(
        np.c_[
            rng.uniform(0, 3, 25),
            rng.uniform(0, 3, 25),
            rng.uniform(0.03, 0.3, 25),
            rng.uniform(0.03, 0.3, 25),
            rng.uniform(-3, 3, 25),
        ],
        (0, 0),
        (60, 60),
        RES,
    )
    grid = NavGrid(occ, (0, 0), RES, agent_radius=0.1)
    p0 = rng.uniform(0, 3, size=(400, 2))
    p1 = p0 + rng.normal(0, 0.3, size=(400, 2))
    batched = grid.segments_are_free(p0, p1)
    single = np.array([grid.segment_is_free(a, b) for a, b in zip(p0, p1, strict=True)])
    assert np.array_equal(batched, single)
    assert 0.1 < batched.mean() < 0.9
    # Reversing a segment does not change the answer.
    assert np.array_equal(batched, grid.segments_are_free(p1, p0))
    # A dense sampling never finds a non-navigable point on a segment judged free.
    t = np.linspace(0, 1, 400)[:, None]
    for a, b in zip(p0[batched][:50], p1[batched][:50], strict=True):
        assert grid.is_navigable(a + (b - a) * t).all()


# -- connectivity and sampling --------------------------------------------------------------------


def two_rooms(door: bool) -> NavGrid:
    occ = np.zeros((60, 100), dtype=bool)  # 5 m x 3 m
    occ[:, 49:51] = True
    if door:
        occ[25:43, 49:51] = False  # 0.9 m door
    return NavGrid(occ, (0, 0), RES, agent_radius=0.18)


def test_components_and_largest() -> None:
    sealed = two_rooms(door=False)
    labels, count = sealed.components()
    assert count == 2
    assert labels.dtype == np.int32 and (labels[~sealed.navigable] == 0).all()
    assert sealed.component_at((1.0, 1.5)) != sealed.component_at((4.0, 1.5))
    assert sealed.component_at((2.5, 1.5)) == 0  # inside the wall
    open_ = two_rooms(door=True)
    assert open_.components()[1] == 1
    assert np.array_equal(open_.largest_component(), open_.navigable)


def test_diagonal_contact_is_not_connected() -> None:
    # Two free cells touching only at a corner: 4-connectivity = geodesic reachability.
    occ = np.ones((6, 6), dtype=bool)
    occ[1:3, 1:3] = False
    occ[3:5, 3:5] = False
    grid = NavGrid(occ, (0, 0), RES, agent_radius=0.0)
    assert grid.components(4)[1] == 2
    assert grid.components(8)[1] == 1
    field = grid.geodesic_field(grid.cell_to_world((1, 1)))
    assert math.isinf(field.distances[4, 4])
    assert math.isfinite(field.distances[2, 2])


def test_sample_navigable_is_uniform_seeded_and_in_component() -> None:
    grid = two_rooms(door=False)
    labels, _ = grid.components()
    left = grid.component_at((1.0, 1.5))
    pts = grid.sample_navigable(np.random.default_rng(3), component=left, size=500)
    assert pts.shape == (500, 2)
    assert grid.is_navigable(pts).all()
    assert (grid.component_at(pts) == left).all()
    again = grid.sample_navigable(np.random.default_rng(3), component=left, size=500)
    assert np.array_equal(pts, again)
    one = grid.sample_navigable(np.random.default_rng(4))
    assert one.shape == (2,) and grid.is_navigable(one)
    mask = grid.largest_component()
    assert grid.is_navigable(grid.sample_navigable(np.random.default_rng(5), mask, 20)).all()
    # Roughly uniform: both halves of the left room get a similar share.
    assert 0.4 < np.mean(pts[:, 0] < 1.225) < 0.6
    with pytest.raises(ValueError):
        grid.sample_navigable(np.random.default_rng(0), component=0)


# -- geodesics ------------------------------------------------------------------------------------


def u_corridor() -> tuple[np.ndarray, np.ndarray]:
    """A one-cell-wide U-shaped corridor (every path is axis-aligned) plus a sealed pocket."""
    occ = np.ones((25, 21), dtype=bool)
    occ[2:22, 2] = False  # left leg
    occ[2, 2:19] = False  # bottom
    occ[2:22, 18] = False  # right leg
    occ[10:13, 8:12] = False  # sealed pocket inside the U
    return occ, ~occ


def test_geodesic_matches_independent_bfs_in_u_corridor() -> None:
    occ, free = u_corridor()
    origin = (0.3, -0.7)
    grid = NavGrid(occ, origin, RES, agent_radius=0.0)
    goal_cell = (21, 2)  # top of the left leg
    field = grid.geodesic_field(grid.cell_to_world(goal_cell))
    steps = bfs_steps(free, goal_cell)
    reach = steps >= 0
    assert np.allclose(field.distances[reach], steps[reach] * RES, atol=1e-9)
    assert np.isinf(field.distances[~reach]).all()
    # The far end of the right leg is 19 + 16 + 19 cells away.
    assert field.distance(grid.cell_to_world((21, 18))) == pytest.approx(54 * RES)
    # The sealed pocket is free space but unreachable.
    assert math.isinf(field.distance(grid.cell_to_world((11, 10))))
    assert math.isfinite(grid.geodesic_field(grid.cell_to_world((11, 10))).distances[10, 8])


def test_geodesic_bounds_in_an_empty_room() -> None:
    grid = NavGrid(np.zeros((120, 140), dtype=bool), (0, 0), RES, agent_radius=0.0)
    goal = np.array([2.013, 1.377])  # off-centre
    field = grid.geodesic_field(goal)
    euclid = np.linalg.norm(cell_centres(grid) - goal, axis=-1)
    assert np.isfinite(field.distances).all()
    assert (field.distances >= euclid - 1e-9).all()
    assert (field.distances <= 1.02 * euclid + RES).all()
    assert float(np.max(field.distances / np.maximum(euclid, 0.5))) < 1.014
    # Within exact_radius (1 m) of the goal, visible cells carry the exact distance.
    close = euclid <= 1.0
    assert np.allclose(field.distances[close], euclid[close], atol=1e-12)
    # Continuous queries obey the same bounds and are exact at the goal.
    pts = grid.sample_navigable(np.random.default_rng(6), size=2000)
    d = field.distance(pts)
    e = np.linalg.norm(pts - goal, axis=-1)
    assert (d >= e - 1e-9).all() and (d <= 1.02 * e + RES).all()
    assert field.distance(goal) == pytest.approx(0.0, abs=1e-12)
    near = goal + np.array([0.04, -0.03])
    assert field.distance(near) == pytest.approx(0.05)
    assert math.isinf(field.distance((-1.0, 1.0)))  # outside the grid


def test_geodesic_goes_around_a_wall_through_the_door() -> None:
    grid = two_rooms(door=True)
    goal = np.array([1.0, 0.5])
    field = grid.geodesic_field(goal)
    start = np.array([4.0, 0.5])
    d = field.distance(start)
    # The door is y in [1.25, 2.15]; after inflation its navigable cells start at y = 1.4, so
    # the path is at least the two-leg detour over the point (2.5, 1.4).
    jamb_x, jamb_y = 2.5, 1.4
    lower = math.hypot(jamb_x - 1.0, jamb_y - 0.5) * 2
    assert lower <= d <= lower * 1.02 + 0.1
    path = field.path(start)
    assert np.array_equal(path[0], start) and np.array_equal(path[-1], field.goal_point)
    assert grid.segments_are_free(path[:-1], path[1:]).all()
    # The polyline is a real path through cell centres: at most ~half a cell diagonal longer
    # than the (interpolated) distance.
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    assert d - 1e-9 <= length <= d + RES
    short = field.path(start, max_length=1.0)
    assert (
        np.linalg.norm(np.diff(short, axis=0), axis=1).sum()
        >= 1.0
        > np.linalg.norm(np.diff(short[:-1], axis=0), axis=1).sum()
    )


def test_goal_in_obstacle_is_snapped_and_graph_is_cached() -> None:
    grid = two_rooms(door=True)
    inside_wall = (2.5, 0.5)
    field = grid.geodesic_field(inside_wall)
    assert np.array_equal(field.goal, inside_wall)
    assert grid.is_navigable(field.goal_point)
    assert np.linalg.norm(field.goal_point - inside_wall) < 0.3
    assert math.isfinite(field.distance((1.0, 1.0)))
    graph = grid.graph
    grid.geodesic_field((4.0, 2.0))
    assert grid.graph is graph  # built once per grid
    parents = field.parents
    gr, gc = grid.world_to_cell(field.goal_point)
    assert parents[gr, gc] == GOAL_PARENT
    with pytest.raises(ValueError):
        grid.geodesic_field((-5.0, 0.0))


@pytest.mark.parametrize(("radius", "bound"), [(1, 1.09), (2, 1.03), (3, 1.014), (4, 1.008)])
def test_stencil_error_bounds(radius: int, bound: float) -> None:
    assert len(stencil_offsets(radius)) * 2 == {1: 8, 2: 16, 3: 32, 4: 48}[radius]
    grid = NavGrid(np.zeros((80, 80), dtype=bool), (0, 0), RES, 0.0, stencil_radius=radius)
    goal = np.array([0.5, 0.5])
    field = grid.geodesic_field(goal, exact_radius=0.0)  # the stencil alone
    euclid = np.linalg.norm(cell_centres(grid) - goal, axis=-1)
    far = euclid > 1.0
    ratio = field.distances[far] / euclid[far]
    assert ratio.min() >= 1.0 - 1e-12
    assert ratio.max() < bound
    if radius == 1:
        assert ratio.max() > 1.07  # why plain 8-connected Dijkstra is not good enough
