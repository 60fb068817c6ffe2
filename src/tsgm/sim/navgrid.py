"""Navigation grid: obstacle rasterisation, agent-radius inflation, geodesic distance fields.

Grid convention (shared with the rest of ``tsgm``): a grid has ``origin`` = world ``(x, y)`` of
the lower-left corner of cell ``(row 0, col 0)``, ``resolution`` metres per cell and
``shape = (rows, cols)``; the row index grows with ``y`` and the column index with ``x``, so the
centre of cell ``(r, c)`` is ``origin + ((c + 0.5) * res, (r + 0.5) * res)``.

Navigable space
    A cell is *navigable* iff it is free and the Euclidean distance from its centre to the
    centre of the nearest occupied cell is strictly greater than ``agent_radius``. Space beyond
    the grid counts as occupied (the grid is padded with one occupied ring before the distance
    transform), consistent with :meth:`NavGrid.is_navigable` being ``False`` outside the grid.
    Continuous points are navigable iff the cell containing them is.

Geodesic distance: method and measured accuracy
    Distances are exact shortest paths in a *multi-stencil* graph over the navigable cells,
    solved with :func:`scipy.sparse.csgraph.dijkstra` (compiled code). Each cell links to the
    cells at offsets ``(dr, dc)`` with ``gcd(|dr|, |dc|) = 1`` and ``max(|dr|, |dc|) <=
    stencil_radius``; an edge exists only if every cell its centre-to-centre segment touches
    (closed cells, so a segment through a corner needs all cells at that corner) is navigable,
    so no edge cuts a corner and every graph path is a collision-free polyline. Edge weights are
    the true Euclidean lengths, hence geodesic >= Euclidean always, and in open space the only
    error is the angular quantisation of the stencil: ``1 / cos(gap / 2) - 1`` for the largest
    angular gap between stencil directions.

    ==============  ==========  ============  ==============  ===========  =========
    stencil_radius  neighbours  theory worst  measured, > 2m  graph build  per field
    ==============  ==========  ============  ==============  ===========  =========
    1               8           8.2 %         7.2 %           ~15 ms       ~17 ms
    2               16          2.7 %         2.4 %           ~25 ms       ~26 ms
    3 (default)     32          1.3 %         1.14 %          30-75 ms     ~43 ms
    4               48          0.76 %        0.66 %          45-105 ms    ~56 ms
    ==============  ==========  ============  ==============  ===========  =========

    "measured" is the largest ``geodesic / Euclidean`` over all cells more than 2 m from an
    off-centre goal in an *empty* 300x280 grid (84k navigable cells, the worst case for time),
    with the default ``exact_radius`` of 1 m; cells within 1 m are exact, the ratio is never
    below 1, and its mean beyond 2 m is 1.003 at radius 3. Timings are on this project's 2-core
    CPU box; a 300x280 grid with 300 random boxes (47k navigable cells) takes ~22 ms per field,
    and real generated houses (11k-27k cells) ~11 ms. The graph is built once per grid and
    cached on the :class:`NavGrid`; each field is one Dijkstra plus a few ms of bookkeeping.
    Plain 8-connected Dijkstra (radius 1) overestimates by up to 8 %, too much for SPL; fast
    marching was not chosen because a first-order scheme has its own direction-dependent error
    and needs a per-cell Python heap loop, while this graph search runs entirely inside scipy's
    compiled code.

    The goal is a continuous point. It is joined to a virtual source node by edges to every
    navigable cell within ``exact_radius`` (default 1 m, at least the stencil's reach) whose
    centre it sees (free segment), weighted by the exact distance: near the goal, where STOP and
    success are decided, distances are exact instead of carrying stencil error.
    A goal outside navigable space is snapped to the centre of the nearest navigable cell (as
    habitat snaps goals to the navmesh) and distances are measured to the snapped point
    (:attr:`GeodesicField.goal_point`). Unreachable cells are ``inf``.

    Continuous queries (:meth:`GeodesicField.distance`) take the minimum of: bilinear
    interpolation of the four surrounding cell centres (where all four are reachable); one more
    relaxation step of the same graph, ``min`` over the 3x3 cells around the point of
    ``D[cell] + |point - centre(cell)|`` (also defined next to walls); and the direct distance
    to the goal when it is within ``exact_radius`` and visible. Each is >= the Euclidean
    distance, and at cell centres the result is the cell value (except next to a blocked
    corner, where the relaxation's diagonal shortcut is at most (2 - sqrt 2) * res shorter).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

__all__ = [
    "DEFAULT_AGENT_RADIUS",
    "DEFAULT_RESOLUTION",
    "GEODESIC_VERSION",
    "GOAL_PARENT",
    "NO_PARENT",
    "GeodesicField",
    "NavGrid",
    "rasterize_obstacles",
    "stencil_offsets",
]

DEFAULT_RESOLUTION = 0.05
DEFAULT_AGENT_RADIUS = 0.18

GEODESIC_VERSION = 2
"""Version of the geodesic distance computation. Bump it whenever distances change (stored
episode sets record geodesic lengths). 2: exact distances within ``exact_radius`` of the goal,
bilinear continuous queries, exact segment traversal."""

NO_PARENT = -1
"""Parent value of cells that are not navigable or cannot reach the goal."""
GOAL_PARENT = -2
"""Parent value of cells whose next point on the shortest path is the goal point itself."""


def _take(
    a: NDArray, r: NDArray[np.int64], c: NDArray[np.int64], fill: object
) -> tuple[NDArray, NDArray[np.bool_]]:
    """``a[r, c]`` where in bounds, ``fill`` elsewhere; also returns the in-bounds mask."""
    rows, cols = a.shape
    inb = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    vals = a.ravel()[np.where(inb, r * cols + c, 0)]
    return np.where(inb, vals, fill), inb


# The 3x3 neighbourhood used by continuous distance queries.
_NB_DR = np.repeat(np.arange(-1, 2), 3)
_NB_DC = np.tile(np.arange(-1, 2), 3)


# ----------------------------------------------------------------------------------------------
# Rasterisation
# ----------------------------------------------------------------------------------------------


def rasterize_obstacles(
    boxes: ArrayLike,
    origin: Sequence[float] | NDArray[np.floating],
    shape: tuple[int, int],
    resolution: float = DEFAULT_RESOLUTION,
) -> NDArray[np.bool_]:
    """Rasterise oriented rectangles into a boolean occupancy grid.

    Args:
        boxes: ``(K, 5)`` array of ``(cx, cy, half_x, half_y, yaw)``: centre, half extents along
            the box's own axes and its rotation (radians, counter-clockwise) in the world frame.
            ``K = 0`` is allowed.
        origin: world ``(x, y)`` of the lower-left corner of cell ``(0, 0)``.
        shape: ``(rows, cols)``.
        resolution: metres per cell.

    Returns:
        ``(rows, cols)`` bool array; a cell is occupied iff its centre lies inside (or on the
        boundary of) at least one box.

    Each box only touches the cells of its own axis-aligned bounding window, so the cost is
    proportional to the boxes' area, not ``K x rows x cols`` (~300 boxes on 300x300: ~5 ms).
    """
    rows, cols = _check_shape(shape)
    res = _check_resolution(resolution)
    ox, oy = _check_origin(origin)
    b = np.asarray(boxes, dtype=np.float64)
    if b.size == 0:
        return np.zeros((rows, cols), dtype=bool)
    if b.ndim != 2 or b.shape[1] != 5:
        raise ValueError(f"boxes must have shape (K, 5), got {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError("boxes contain non-finite values")
    if (b[:, 2:4] < 0).any():
        raise ValueError("box half extents must be >= 0")

    grid = np.zeros((rows, cols), dtype=bool)
    cos, sin = np.cos(b[:, 4]), np.sin(b[:, 4])
    # Half extents of each box's axis-aligned bounding box.
    ex = np.abs(cos) * b[:, 2] + np.abs(sin) * b[:, 3]
    ey = np.abs(sin) * b[:, 2] + np.abs(cos) * b[:, 3]
    # Cell index windows whose centres can fall inside the AABB (centre index i <-> (i+0.5)res).
    c_lo = np.clip(np.ceil((b[:, 0] - ex - ox) / res - 0.5), 0, cols).astype(np.int64)
    c_hi = np.clip(np.floor((b[:, 0] + ex - ox) / res - 0.5) + 1, 0, cols).astype(np.int64)
    r_lo = np.clip(np.ceil((b[:, 1] - ey - oy) / res - 0.5), 0, rows).astype(np.int64)
    r_hi = np.clip(np.floor((b[:, 1] + ey - oy) / res - 0.5) + 1, 0, rows).astype(np.int64)
    eps = 1e-9 * max(res, 1.0)  # absorbs rounding for centres exactly on a box edge
    for k in range(b.shape[0]):
        if c_lo[k] >= c_hi[k] or r_lo[k] >= r_hi[k]:
            continue
        xs = ox + (np.arange(c_lo[k], c_hi[k]) + 0.5) * res - b[k, 0]
        ys = oy + (np.arange(r_lo[k], r_hi[k]) + 0.5) * res - b[k, 1]
        # Box-frame coordinates of the window's cell centres (rotate by -yaw).
        lx = cos[k] * xs[None, :] + sin[k] * ys[:, None]
        ly = -sin[k] * xs[None, :] + cos[k] * ys[:, None]
        inside = (np.abs(lx) <= b[k, 2] + eps) & (np.abs(ly) <= b[k, 3] + eps)
        grid[r_lo[k] : r_hi[k], c_lo[k] : c_hi[k]] |= inside
    return grid


# ----------------------------------------------------------------------------------------------
# Stencil
# ----------------------------------------------------------------------------------------------


def stencil_offsets(radius: int) -> list[tuple[int, int]]:
    """Half of the neighbour stencil: offsets ``(dr, dc)`` with ``gcd = 1``, ``max <= radius``.

    Only one of each ``+-`` pair is returned (``dr > 0``, or ``dr == 0 and dc > 0``); the graph
    adds both directions. ``radius`` 1, 2, 3, 4 give 8, 16, 32, 48 neighbours.
    """
    if radius < 1:
        raise ValueError(f"stencil radius must be >= 1, got {radius}")
    out = []
    for dr in range(0, radius + 1):
        for dc in range(-radius, radius + 1):
            if (dr == 0 and dc <= 0) or math.gcd(dr, abs(dc)) != 1:
                continue
            out.append((dr, dc))
    return out


def _touched_cells(dr: int, dc: int) -> list[tuple[int, int]]:
    """Cells (relative offsets) touched by the segment between the centres of (0,0) and (dr,dc).

    Uses closed cells, so a segment passing exactly through a cell corner touches all four cells
    around it (a diagonal step needs both orthogonal neighbours free: no corner cutting). The two
    end cells are excluded.
    """
    cells = []
    for r in range(min(0, dr), max(0, dr) + 1):
        for c in range(min(0, dc), max(0, dc) + 1):
            if (r, c) in ((0, 0), (dr, dc)):
                continue
            if _segment_hits_box(float(dc), float(dr), float(c), float(r)):
                cells.append((r, c))
    return cells


def _segment_hits_box(dx: float, dy: float, cx: float, cy: float) -> bool:
    """Liang-Barsky: does segment (0,0)->(dx,dy) meet the closed unit box centred at (cx,cy)?"""
    t0, t1 = 0.0, 1.0
    tol = 1e-12
    for d, lo, hi in ((dx, cx - 0.5, cx + 0.5), (dy, cy - 0.5, cy + 0.5)):
        if abs(d) < tol:
            if not (lo - tol <= 0.0 <= hi + tol):
                return False
            continue
        ta, tb = (lo - tol) / d, (hi + tol) / d
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


@dataclass
class _Graph:
    """Cached CSR adjacency over navigable cells, with a spare row for the virtual source."""

    node_cells: NDArray[np.int64]  # node id -> flat cell index
    cell_nodes: NDArray[np.int64]  # flat cell index -> node id (-1 if not navigable)
    indptr: NDArray[np.int64]  # length n_nodes + 1
    indices: NDArray[np.int32]
    data: NDArray[np.float64]


# ----------------------------------------------------------------------------------------------
# NavGrid
# ----------------------------------------------------------------------------------------------


class NavGrid:
    """Occupancy grid inflated by the agent radius, with geodesic distance fields.

    Args:
        occupied: ``(rows, cols)`` bool array of raw obstacles (see :func:`rasterize_obstacles`).
            The caller marks everything outside the house (outside the room polygons) occupied.
        origin: world ``(x, y)`` of the lower-left corner of cell ``(0, 0)``.
        resolution: metres per cell.
        agent_radius: metres; see the module docstring for the exact navigability rule.
        stencil_radius: neighbour stencil of the geodesic graph (3 = 32 neighbours, <= 1.3 %
            error in open space); see the module docstring.
    """

    def __init__(
        self,
        occupied: ArrayLike,
        origin: Sequence[float] | NDArray[np.floating],
        resolution: float = DEFAULT_RESOLUTION,
        agent_radius: float = DEFAULT_AGENT_RADIUS,
        stencil_radius: int = 3,
    ) -> None:
        occ = np.asarray(occupied)
        if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
            raise ValueError(f"occupied must be a non-empty 2-D array, got shape {occ.shape}")
        if agent_radius < 0 or not math.isfinite(agent_radius):
            raise ValueError(f"agent_radius must be finite and >= 0, got {agent_radius}")
        self.occupied: NDArray[np.bool_] = occ.astype(bool, copy=True)
        self.occupied.setflags(write=False)
        self.origin: NDArray[np.float64] = np.array(_check_origin(origin), dtype=np.float64)
        self.resolution: float = _check_resolution(resolution)
        self.agent_radius: float = float(agent_radius)
        self.stencil_radius: int = int(stencil_radius)
        stencil_offsets(self.stencil_radius)  # validates

        # Distance (m) from each cell centre to the nearest occupied cell centre; the grid is
        # padded with an occupied ring so space beyond the map counts as an obstacle.
        padded = np.pad(~self.occupied, 1, constant_values=False)
        edt = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * self.resolution
        self.clearance: NDArray[np.float64] = edt
        self.clearance.setflags(write=False)
        self.navigable: NDArray[np.bool_] = edt > self.agent_radius
        self.navigable.setflags(write=False)

        self._graph: _Graph | None = None
        self._components: dict[int, tuple[NDArray[np.int32], int]] = {}
        self._nearest_nav: NDArray[np.int64] | None = None

    @classmethod
    def from_boxes(
        cls,
        boxes: ArrayLike,
        origin: Sequence[float] | NDArray[np.floating],
        shape: tuple[int, int],
        resolution: float = DEFAULT_RESOLUTION,
        agent_radius: float = DEFAULT_AGENT_RADIUS,
        stencil_radius: int = 3,
    ) -> NavGrid:
        """Rasterise ``boxes`` (see :func:`rasterize_obstacles`) and build the grid."""
        occ = rasterize_obstacles(boxes, origin, shape, resolution)
        return cls(occ, origin, resolution, agent_radius, stencil_radius)

    # -- geometry -----------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return self.occupied.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """World bounds ``(x_min, x_max, y_min, y_max)`` of the grid."""
        rows, cols = self.shape
        ox, oy = self.origin
        return (ox, ox + cols * self.resolution, oy, oy + rows * self.resolution)

    def world_to_cell(self, xy: ArrayLike) -> NDArray[np.int64]:
        """``(..., 2)`` world points -> ``(..., 2)`` integer ``(row, col)`` (may be out of grid)."""
        p = np.asarray(xy, dtype=np.float64)
        rel = (p - self.origin) / self.resolution
        with np.errstate(invalid="ignore"):  # NaN -> arbitrary index; callers mask non-finite
            return np.floor(rel[..., ::-1]).astype(np.int64)

    def cell_to_world(self, rc: ArrayLike) -> NDArray[np.float64]:
        """``(..., 2)`` ``(row, col)`` -> ``(..., 2)`` world ``(x, y)`` of the cell centres."""
        c = np.asarray(rc, dtype=np.float64)
        return self.origin + (c[..., ::-1] + 0.5) * self.resolution

    def in_bounds(self, rc: ArrayLike) -> NDArray[np.bool_]:
        """Whether ``(..., 2)`` ``(row, col)`` indices lie inside the grid."""
        c = np.asarray(rc)
        rows, cols = self.shape
        return (c[..., 0] >= 0) & (c[..., 0] < rows) & (c[..., 1] >= 0) & (c[..., 1] < cols)

    def is_navigable(self, xy: ArrayLike) -> bool | NDArray[np.bool_]:
        """Navigability of world point(s) ``(2,)`` or ``(..., 2)``; outside the grid is ``False``.

        Returns a Python ``bool`` for a single point, a bool array otherwise.
        """
        p = np.asarray(xy, dtype=np.float64)
        out = self._navigable_at(p)
        return bool(out) if p.ndim == 1 else out

    def _navigable_at(self, p: NDArray[np.float64]) -> NDArray[np.bool_]:
        rc = self.world_to_cell(p)
        nav, _ = _take(self.navigable, rc[..., 0], rc[..., 1], False)
        return nav & np.isfinite(p).all(axis=-1)

    def segment_is_free(self, p0: ArrayLike, p1: ArrayLike) -> bool:
        """Whether the straight segment ``p0 -> p1`` stays in navigable space.

        Exact grid traversal: every cell the segment overlaps with positive length, the cells
        containing both endpoints, and all four cells around any cell corner the segment passes
        through (as in the geodesic graph: no diagonal squeeze between two blocked cells) must
        be navigable. This is deliberately not
        point sampling: sampling can miss a corner clip, and its answer would depend on the
        sample count (so a batched check could disagree with a single one, and the oracle with
        the simulator). The answer depends only on the two endpoints.
        """
        return bool(self.segments_are_free(p0, p1))

    def segments_are_free(self, p0: ArrayLike, p1: ArrayLike) -> NDArray[np.bool_]:
        """Vectorised :meth:`segment_is_free`: ``p0`` and ``p1`` broadcast to ``(..., 2)``."""
        a = np.asarray(p0, dtype=np.float64)
        b = np.asarray(p1, dtype=np.float64)
        a, b = np.broadcast_arrays(a, b)
        out_shape = a.shape[:-1]
        a = a.reshape(-1, 2)
        b = b.reshape(-1, 2)
        n = a.shape[0]
        if n == 0:
            return np.zeros(out_shape, dtype=bool)
        finite = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
        a = np.where(finite[:, None], a, 0.0)
        b = np.where(finite[:, None], b, 0.0)
        u0 = (a - self.origin) / self.resolution  # grid units, (x, y)
        u1 = (b - self.origin) / self.resolution
        d = u1 - u0
        # Segment parameters t of every crossing with a grid line, padded with t = 1.
        ts = [np.zeros((n, 1)), np.ones((n, 1))]
        for axis in (0, 1):
            lo = np.minimum(u0[:, axis], u1[:, axis])
            hi = np.maximum(u0[:, axis], u1[:, axis])
            first = np.ceil(lo)
            count = np.maximum(np.floor(hi) - first + 1, 0).astype(np.int64)
            count[d[:, axis] == 0] = 0
            m = int(count.max())
            if m == 0:
                continue
            j = np.arange(m)
            safe = np.where(d[:, axis] == 0, 1.0, d[:, axis])
            t = (first[:, None] + j[None, :] - u0[:, axis, None]) / safe[:, None]
            ts.append(
                np.where(j[None, :] < count[:, None], np.minimum(np.maximum(t, 0.0), 1.0), 1.0)
            )
        t = np.sort(np.concatenate(ts, axis=1), axis=1)
        # One probe inside each piece between consecutive crossings (empty pieces -> start
        # point, already probed), plus both endpoints.
        mid = np.where(t[:, 1:] > t[:, :-1], 0.5 * (t[:, 1:] + t[:, :-1]), 0.0)
        probes = np.concatenate([np.zeros((n, 1)), mid, np.ones((n, 1))], axis=1)
        pts = u0[:, None, :] + d[:, None, :] * probes[:, :, None]
        pts[:, 0] = u0  # endpoints exactly as is_navigable sees them
        pts[:, -1] = u1

        def navigable_cells(cx: NDArray[np.int64], cy: NDArray[np.int64]) -> NDArray[np.bool_]:
            return _take(self.navigable, cy, cx, False)[0]

        cells = np.floor(pts).astype(np.int64)
        free = navigable_cells(cells[..., 0], cells[..., 1]).all(axis=1) & finite
        # A segment through a cell corner (to within 1e-9 cell) touches all four cells there, as
        # in the geodesic graph: no squeezing diagonally between two blocked cells.
        crossings = u0[:, None, :] + d[:, None, :] * t[:, :, None]
        nearest = np.round(crossings)
        at_corner = (np.abs(crossings - nearest) < 1e-9).all(axis=-1)
        if at_corner.any():
            seg = np.nonzero(at_corner)[0]
            corner = nearest[at_corner].astype(np.int64)
            for ox, oy in ((-1, -1), (-1, 0), (0, -1), (0, 0)):
                ok = navigable_cells(corner[:, 0] + ox, corner[:, 1] + oy)
                free[seg[~ok]] = False
        return free.reshape(out_shape)

    def navigable_area(self) -> float:
        """Navigable area in square metres (navigable cells x cell area)."""
        return float(np.count_nonzero(self.navigable)) * self.resolution**2

    # -- connectivity -------------------------------------------------------------------------

    def components(self, connectivity: int = 4) -> tuple[NDArray[np.int32], int]:
        """Label connected components of navigable cells.

        Returns ``(labels, count)``: ``labels`` is ``(rows, cols)`` int32 with 0 for
        non-navigable cells and ``1..count`` for components.

        ``connectivity=4`` (default) is exactly reachability in the geodesic graph: graph edges
        never cut corners, so two cells touching only diagonally are *not* connected and their
        geodesic distance is ``inf``. ``connectivity=8`` is available but can report regions as
        connected that the geodesic (and the oracle) cannot traverse.
        """
        if connectivity not in (4, 8):
            raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")
        if connectivity not in self._components:
            structure = ndimage.generate_binary_structure(2, 1 if connectivity == 4 else 2)
            labels, count = ndimage.label(self.navigable, structure=structure)
            labels = labels.astype(np.int32)
            labels.setflags(write=False)
            self._components[connectivity] = (labels, int(count))
        return self._components[connectivity]

    def largest_component(self, connectivity: int = 4) -> NDArray[np.bool_]:
        """Bool mask of the largest connected navigable component (all False if none)."""
        labels, count = self.components(connectivity)
        if count == 0:
            return np.zeros(self.shape, dtype=bool)
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        sizes[0] = 0
        return labels == int(np.argmax(sizes))

    def component_at(self, xy: ArrayLike, connectivity: int = 4) -> int | NDArray[np.int32]:
        """Component label of world point(s); 0 where not navigable or outside the grid."""
        labels, _ = self.components(connectivity)
        p = np.asarray(xy, dtype=np.float64)
        rc = self.world_to_cell(p)
        lab, _ = _take(labels, rc[..., 0], rc[..., 1], 0)
        out = np.where(self._navigable_at(p), lab, 0).astype(np.int32)
        return int(out) if p.ndim == 1 else out

    def sample_navigable(
        self,
        rng: np.random.Generator,
        component: int | NDArray[np.bool_] | None = None,
        size: int | None = None,
        connectivity: int = 4,
    ) -> NDArray[np.float64]:
        """Uniformly sample navigable world point(s).

        Args:
            rng: numpy Generator (the only source of randomness).
            component: ``None`` for all navigable space, an int label from
                :meth:`components` (with ``connectivity``), or a ``(rows, cols)`` bool mask
                (e.g. :meth:`largest_component`), intersected with navigable space.
            size: ``None`` for one ``(2,)`` point, else ``(size, 2)`` points.

        Points are uniform over the area: a uniformly chosen cell, then a uniform offset inside
        it (so every sample lies strictly within a navigable cell).
        """
        if component is None:
            mask = self.navigable
        elif isinstance(component, np.ndarray) and component.dtype == bool:
            if component.shape != self.shape:
                raise ValueError(f"component mask shape {component.shape} != grid {self.shape}")
            mask = component & self.navigable
        else:
            labels, count = self.components(connectivity)
            label = int(component)
            if not 1 <= label <= count:
                raise ValueError(f"component label must be in 1..{count}, got {component!r}")
            mask = labels == label
        flat = np.flatnonzero(mask)
        if flat.size == 0:
            raise ValueError("no navigable cell to sample from")
        n = 1 if size is None else int(size)
        idx = flat[rng.integers(0, flat.size, size=n)]
        rows, cols = self.shape
        rc = np.stack([idx // cols, idx % cols], axis=-1).astype(np.float64)
        # Offsets in [0.001, 0.999) of a cell keep samples off cell boundaries (floor is exact).
        jitter = rng.uniform(0.001, 0.999, size=(n, 2))
        xy = self.origin + (rc[:, ::-1] + jitter) * self.resolution
        return xy[0] if size is None else xy

    # -- geodesics ----------------------------------------------------------------------------

    def _build_graph(self) -> _Graph:
        rows, cols = self.shape
        nav = self.navigable
        node_cells = np.flatnonzero(nav).astype(np.int64)
        cell_nodes = np.full(rows * cols, -1, dtype=np.int64)
        cell_nodes[node_cells] = np.arange(node_cells.size)
        pad = self.stencil_radius
        # Navigable mask / node ids padded so shifted views never index out of the grid.
        navp = np.pad(nav, pad, constant_values=False)
        nodep = np.pad(cell_nodes.reshape(rows, cols).astype(np.int32), pad, constant_values=-1)
        offsets = stencil_offsets(self.stencil_radius)
        offsets = offsets + [(-dr, -dc) for dr, dc in offsets]

        def view(a: NDArray, dr: int, dc: int) -> NDArray:
            return a[pad + dr : pad + dr + rows, pad + dc : pad + dc + cols]

        # One column per stencil direction, one row per node: masking the (node, direction)
        # table in row-major order yields the CSR arrays directly, with no sort.
        nbr = np.empty((node_cells.size, len(offsets)), dtype=np.int32)
        weights = np.empty(len(offsets), dtype=np.float64)
        for k, (dr, dc) in enumerate(offsets):
            ok = view(navp, dr, dc).copy()
            for tr, tc in _touched_cells(dr, dc):
                ok &= view(navp, tr, tc)
            nbr[:, k] = np.where(ok, view(nodep, dr, dc), -1).ravel()[node_cells]
            weights[k] = math.hypot(dr, dc) * self.resolution
        valid = nbr >= 0
        indptr = np.zeros(node_cells.size + 1, dtype=np.int64)
        np.cumsum(valid.sum(axis=1), out=indptr[1:])
        indices = nbr[valid]
        data = np.broadcast_to(weights, nbr.shape)[valid]
        return _Graph(node_cells, cell_nodes, indptr, indices, data)

    @property
    def graph(self) -> _Graph:
        """The cached geodesic graph (built on first use)."""
        if self._graph is None:
            self._graph = self._build_graph()
        return self._graph

    def snap(self, xy: ArrayLike) -> NDArray[np.float64]:
        """``xy`` if navigable, else the centre of the nearest navigable cell (Euclidean)."""
        p = np.asarray(xy, dtype=np.float64).reshape(2)
        if self._navigable_at(p):
            return p.copy()
        rc = self.world_to_cell(p)
        if not self.in_bounds(rc):
            raise ValueError(f"point {tuple(p)} is outside the grid extent {self.extent}")
        if not self.navigable.any():
            raise ValueError("the grid has no navigable cell")
        if self._nearest_nav is None:
            _, ind = ndimage.distance_transform_edt(
                ~self.navigable, return_distances=True, return_indices=True
            )
            self._nearest_nav = ind
        r, c = self._nearest_nav[:, rc[0], rc[1]]
        return self.cell_to_world((r, c))

    def geodesic_field(self, goal_xy: ArrayLike, exact_radius: float = 1.0) -> GeodesicField:
        """Geodesic distance (m) from every cell to ``goal_xy``; see the module docstring.

        Cells within ``exact_radius`` metres of the goal that see it get the exact straight
        distance (as seeds of the search), so the region where stopping and success are decided
        carries no stencil error.
        """
        goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
        if not np.isfinite(goal).all():
            raise ValueError(f"goal must be finite, got {goal}")
        if not (exact_radius >= 0 and math.isfinite(exact_radius)):
            raise ValueError(f"exact_radius must be finite and >= 0, got {exact_radius}")
        g = self.graph
        goal_point = self.snap(goal)
        rows, cols = self.shape
        n = g.node_cells.size

        # Seeds: navigable cells near the goal (at least the stencil's reach) that see it.
        reach = max(float(exact_radius), self.stencil_radius * self.resolution)
        gr, gc = self.world_to_cell(goal_point)
        k = int(math.ceil(reach / self.resolution))
        rr, cc = np.mgrid[gr - k : gr + k + 1, gc - k : gc + k + 1]
        rc = np.stack([rr.ravel(), cc.ravel()], axis=-1)
        rc = rc[self.in_bounds(rc)]
        rc = rc[self.navigable[rc[:, 0], rc[:, 1]]]
        centres = self.cell_to_world(rc)
        keep = np.linalg.norm(centres - goal_point, axis=1) <= reach
        keep[keep] = self.segments_are_free(goal_point, centres[keep])
        rc, centres = rc[keep], centres[keep]
        seed_nodes = g.cell_nodes[rc[:, 0] * cols + rc[:, 1]]
        seed_w = np.linalg.norm(centres - goal_point, axis=1)
        # The snapped point's own cell is always a seed (its centre sees itself).

        # Append the virtual source as node n (explicit zero weights are edges in csgraph).
        indptr = np.append(g.indptr, g.indptr[-1] + seed_nodes.size)
        indices = np.concatenate([g.indices, seed_nodes.astype(np.int32)])
        data = np.concatenate([g.data, seed_w])
        mat = csr_matrix((data, indices, indptr), shape=(n + 1, n + 1))
        dist, pred = dijkstra(mat, directed=True, indices=n, return_predecessors=True)

        distances = np.full(rows * cols, np.inf)
        distances[g.node_cells] = dist[:n]
        parents = np.full(rows * cols, NO_PARENT, dtype=np.int64)
        p = pred[:n].astype(np.int64)
        cell_parent = np.where(p == n, GOAL_PARENT, NO_PARENT)
        inner = (p >= 0) & (p < n)
        cell_parent[inner] = g.node_cells[p[inner]]
        parents[g.node_cells] = cell_parent
        return GeodesicField(
            navgrid=self,
            goal=goal,
            goal_point=goal_point,
            exact_radius=reach,
            distances=distances.reshape(rows, cols),
            parents=parents.reshape(rows, cols),
        )

    def __repr__(self) -> str:
        return (
            f"NavGrid(shape={self.shape}, origin=({self.origin[0]:.3f}, {self.origin[1]:.3f}), "
            f"resolution={self.resolution}, agent_radius={self.agent_radius}, "
            f"navigable_area={self.navigable_area():.2f} m^2)"
        )


# ----------------------------------------------------------------------------------------------
# GeodesicField
# ----------------------------------------------------------------------------------------------


@dataclass(eq=False)
class GeodesicField:
    """Geodesic distances to one goal over a :class:`NavGrid`.

    Attributes:
        navgrid: the grid the field was computed on.
        goal: the requested goal ``(x, y)``.
        goal_point: the goal distances are measured to (``goal`` snapped to navigable space).
        exact_radius: within this distance of ``goal_point`` visible points get the exact
            straight-line distance.
        distances: ``(rows, cols)`` metres from each cell centre, ``inf`` if not navigable or
            unreachable.
        parents: ``(rows, cols)`` flat index of the next cell on the shortest path,
            :data:`GOAL_PARENT` where the next point is ``goal_point``, :data:`NO_PARENT` where
            there is none.
    """

    navgrid: NavGrid
    goal: NDArray[np.float64]
    goal_point: NDArray[np.float64]
    exact_radius: float
    distances: NDArray[np.float64]
    parents: NDArray[np.int64]

    def __post_init__(self) -> None:
        self.distances.setflags(write=False)
        self.parents.setflags(write=False)

    def _best_cells(
        self, q: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
        """For ``(n, 2)`` points: 3x3-neighbourhood distance and the argmin cell (r, c)."""
        grid = self.navgrid
        rc = grid.world_to_cell(q)
        r = rc[:, 0, None] + _NB_DR[None, :]  # (n, 9)
        c = rc[:, 1, None] + _NB_DC[None, :]
        d, _ = _take(self.distances, r, c, np.inf)
        cx = grid.origin[0] + (c + 0.5) * grid.resolution
        cy = grid.origin[1] + (r + 0.5) * grid.resolution
        cand = d + np.hypot(q[:, 0, None] - cx, q[:, 1, None] - cy)
        j = np.argmin(cand, axis=1)
        idx = np.arange(q.shape[0])
        return cand[idx, j], r[idx, j], c[idx, j]

    def _bilinear(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Bilinear interpolation of the cell-centre values; ``inf`` unless all 4 are finite."""
        grid = self.navgrid
        u = (q - grid.origin) / grid.resolution - 0.5  # continuous (x, y) in cell-centre units
        with np.errstate(invalid="ignore"):
            base = np.floor(u).astype(np.int64)
        fx, fy = (u - base).T
        r = base[:, 1, None] + np.array([0, 0, 1, 1])[None, :]
        c = base[:, 0, None] + np.array([0, 1, 0, 1])[None, :]
        d, _ = _take(self.distances, r, c, np.inf)
        w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
        finite = np.isfinite(d).all(axis=1) & np.isfinite(q).all(axis=1)
        out = (np.where(np.isfinite(d), d, 0.0) * w).sum(axis=1)
        return np.where(finite, out, np.inf)

    def distance(self, xy: ArrayLike) -> float | NDArray[np.float64]:
        """Geodesic distance (m) from continuous point(s) ``(2,)`` / ``(..., 2)`` to the goal.

        The minimum of three estimates: bilinear interpolation of the four surrounding cell
        centres (where all four are finite: accurate to well under a millimetre in open space),
        one more graph relaxation, ``min`` over the 3x3 cells around the point of
        ``D[cell] + |xy - centre|`` (a real path: defined next to walls, at most ~half a cell
        diagonal too long), and the straight distance to the goal when it is within
        :attr:`exact_radius` and visible. All three are >= the Euclidean distance (the
        Euclidean distance is convex, so interpolating values that bound it from above still
        does). ``inf`` when no neighbouring cell reaches the goal (e.g. outside the grid).
        """
        p = np.asarray(xy, dtype=np.float64)
        q = p.reshape(-1, 2)
        best, _, _ = self._best_cells(q)
        best = np.minimum(best, self._bilinear(q))
        direct = np.linalg.norm(q - self.goal_point, axis=-1)
        near = direct <= self.exact_radius
        if near.any():
            idx = np.flatnonzero(near)
            seen = self.navgrid.segments_are_free(q[idx], self.goal_point)
            idx = idx[seen]
            best[idx] = np.minimum(best[idx], direct[idx])
        if p.ndim == 1:
            return float(best[0])
        return best.reshape(p.shape[:-1])

    def path(self, xy: ArrayLike, max_length: float | None = None) -> NDArray[np.float64]:
        """Shortest-path polyline from ``xy``: ``(K, 2)`` points ``[xy, cell centres..., goal]``.

        Follows :attr:`parents` from the best of the 3x3 cells around ``xy`` (the relaxation
        term of :meth:`distance`), so its length is at most about half a cell diagonal more than
        :meth:`distance`. With ``max_length`` the polyline stops at the first point whose
        cumulative length reaches it. Returns just ``[xy]`` if the goal is unreachable.
        """
        q = np.asarray(xy, dtype=np.float64).reshape(1, 2)
        grid = self.navgrid
        cols = grid.shape[1]
        limit = math.inf if max_length is None else float(max_length)
        pts = [q[0]]
        direct = float(np.linalg.norm(q[0] - self.goal_point))
        best, br, bc = self._best_cells(q)
        if not math.isfinite(best[0]):
            return np.array(pts)
        if (
            direct <= self.exact_radius
            and direct <= best[0]
            and grid.segment_is_free(q[0], self.goal_point)
        ):
            pts.append(self.goal_point.copy())
            return np.array(pts)
        flat = int(br[0]) * cols + int(bc[0])
        length = 0.0
        parents = self.parents.ravel()
        ox, oy = float(grid.origin[0]), float(grid.origin[1])
        res = grid.resolution
        gx, gy = float(self.goal_point[0]), float(self.goal_point[1])
        x, y = float(q[0, 0]), float(q[0, 1])
        for _ in range(parents.size + 1):
            if flat == GOAL_PARENT:
                nx, ny = gx, gy
            elif flat == NO_PARENT:  # cannot happen for finite distances; defensive
                break
            else:
                nx = ox + (flat % cols + 0.5) * res
                ny = oy + (flat // cols + 0.5) * res
            length += math.hypot(nx - x, ny - y)
            x, y = nx, ny
            pts.append(np.array([nx, ny]))
            if flat == GOAL_PARENT or length >= limit:
                break
            flat = int(parents[flat])
        return np.array(pts)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    if len(shape) != 2 or int(shape[0]) < 1 or int(shape[1]) < 1:
        raise ValueError(f"shape must be (rows, cols) with both >= 1, got {shape}")
    return int(shape[0]), int(shape[1])


def _check_resolution(resolution: float) -> float:
    res = float(resolution)
    if not (res > 0 and math.isfinite(res)):
        raise ValueError(f"resolution must be a positive finite number, got {resolution}")
    return res


def _check_origin(origin: Sequence[float] | NDArray[np.floating]) -> tuple[float, float]:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (2,) or not np.isfinite(o).all():
        raise ValueError(f"origin must be a finite (x, y), got {origin}")
    return float(o[0]), float(o[1])
