"""Seeded procedural houses: floor plan, room types, walls with doors, semantic objects.

A house is a pure function of (``GENERATOR_VERSION``, seed): :func:`generate_house` draws
everything from ``numpy.random.default_rng(seed)`` and rounds every coordinate, so the same seed
gives the same :class:`House` (and byte-identical MJCF, see :mod:`tsgm.sim.mjcf`).

Floor plan: a rectangle between 6x6 m and 14x12 m, optionally with a corridor band through it,
cut by recursive splits into 4-9 rooms; a random spanning tree over the room adjacency (plus a
few extra doors) puts door openings in shared walls, so every room is reachable. Each room wall
is a half-thickness box on the room's own side, coloured with that room's wall material: an
interior wall shows each room its own paint.

Objects: each room type draws categories from its own distribution (:mod:`tsgm.sim.catalog`),
placed against walls, in corners, freely (chairs around tables) or on supports (counters, desks,
tables, nightstands). Placements that would block a doorway, overlap another object or cut a
room off are rejected; a final reachability check on the navigation grid guarantees that every
door can be reached from every other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from tsgm.sim import GENERATOR_VERSION
from tsgm.sim.catalog import (
    BUILDERS,
    CATEGORIES,
    ROOM_TYPES,
    Part,
    RoomType,
    instance_color,
)

WALL_HEIGHT = 2.5
WALL_HALF_THICKNESS = 0.05  # per room side: interior walls are 0.1 m thick in total
DOOR_HEIGHT = 2.1
MIN_ROOM_SIZE = 2.2
MARGIN = 0.3  # navigation grid margin around the house (occupied)


def _r(x: float, nd: int = 3) -> float:
    """Round coordinates so the generated house is exactly reproducible in text form."""
    return float(round(float(x), nd))


@dataclass(frozen=True)
class Room:
    index: int
    type: str
    x0: float
    y0: float
    x1: float
    y1: float
    floor: str
    wall: str

    @property
    def center(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1


@dataclass(frozen=True)
class Door:
    rooms: tuple[int, int]
    center: tuple[float, float]
    horizontal: bool  # True: the wall runs along x (the door is crossed moving in y)
    width: float


@dataclass(frozen=True)
class WallBox:
    """An axis-aligned wall piece: centre, half sizes, and the room whose paint it shows."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    room: int
    obstacle: bool = True  # lintels above doors are not


@dataclass(frozen=True)
class ObjectInstance:
    instance_id: int  # unique within the house, >= 1 (0 = no object in segmentation)
    category: str
    coco_id: int  # 0 for structural furniture (never detected)
    room: int
    position: tuple[float, float, float]  # world position of the local origin (floor/support)
    yaw: float
    half_extent: tuple[float, float]  # footprint half sizes along local x, y
    height: float
    parts: tuple[Part, ...]
    support: int = 0  # instance id of the object it stands on (0: floor or wall)

    @property
    def is_obstacle(self) -> bool:
        """Floor-standing objects block motion; objects on supports or on walls do not."""
        return self.support == 0 and CATEGORIES[self.category].placement != "wall_high"

    @property
    def detectable(self) -> bool:
        return self.coco_id > 0

    def footprint(self) -> np.ndarray:
        """(cx, cy, half_x, half_y, yaw), the row format of navgrid.rasterize_obstacles."""
        return np.array([self.position[0], self.position[1], *self.half_extent, self.yaw])


@dataclass(frozen=True)
class House:
    seed: int
    generator_version: int
    width: float
    height: float
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    walls: tuple[WallBox, ...]
    objects: tuple[ObjectInstance, ...]
    nav_resolution: float = 0.05
    agent_radius: float = 0.18
    aliasing: str = "none"  # the generator's setting (ALIASING); "none" for hand-built houses
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    # --- geometry for the navigation grid -------------------------------------------------
    def obstacle_boxes(self) -> np.ndarray:
        """All obstacles as oriented rectangles (K, 5): walls, then floor-standing objects."""
        rows = [
            [w.center[0], w.center[1], w.half[0], w.half[1], 0.0] for w in self.walls if w.obstacle
        ]
        rows += [o.footprint().tolist() for o in self.objects if o.is_obstacle]
        return np.asarray(rows, dtype=np.float64).reshape(-1, 5)

    @property
    def grid_origin(self) -> tuple[float, float]:
        return (-MARGIN, -MARGIN)

    @property
    def grid_shape(self) -> tuple[int, int]:
        res = self.nav_resolution
        return (
            int(math.ceil((self.height + 2 * MARGIN) / res)),
            int(math.ceil((self.width + 2 * MARGIN) / res)),
        )

    def occupancy(self) -> np.ndarray:
        """Raw (un-inflated) obstacle grid; everything outside the house counts as occupied."""
        from tsgm.sim.navgrid import rasterize_obstacles

        occ = rasterize_obstacles(
            self.obstacle_boxes(), self.grid_origin, self.grid_shape, self.nav_resolution
        )
        rows, cols = self.grid_shape
        ys = self.grid_origin[1] + (np.arange(rows) + 0.5) * self.nav_resolution
        xs = self.grid_origin[0] + (np.arange(cols) + 0.5) * self.nav_resolution
        outside = (
            (ys[:, None] < 0)
            | (ys[:, None] > self.height)
            | (xs[None] < 0)
            | (xs[None] > self.width)
        )
        return occ | outside

    @cached_property
    def navgrid(self):  # -> NavGrid (import kept local: navgrid imports scipy)
        from tsgm.sim.navgrid import NavGrid

        return NavGrid(
            self.occupancy(),
            origin=self.grid_origin,
            resolution=self.nav_resolution,
            agent_radius=self.agent_radius,
        )

    @cached_property
    def free_space(self) -> np.ndarray:
        """Navigable cells reachable from the doors: where episodes start and end."""
        grid = self.navgrid
        labels, _ = grid.components()
        return labels == grid.component_at(np.asarray(self.door_anchors()[0]))

    def room_at(self, x: float, y: float) -> Room | None:
        for room in self.rooms:
            if room.contains(x, y):
                return room
        return None

    @property
    def detectable_objects(self) -> tuple[ObjectInstance, ...]:
        return tuple(o for o in self.objects if o.detectable)

    def door_anchors(self, offset: float = 0.45) -> list[tuple[float, float]]:
        """Points just either side of each door: if all are mutually reachable, so is every room."""
        pts = []
        for d in self.doors:
            cx, cy = d.center
            if d.horizontal:
                pts += [(cx, cy - offset), (cx, cy + offset)]
            else:
                pts += [(cx - offset, cy), (cx + offset, cy)]
        return pts


# ------------------------------------------------------------------------------------------
# Floor plan
# ------------------------------------------------------------------------------------------
Rect = tuple[float, float, float, float]


def _split_plan(
    rng: np.random.Generator, width: float, height: float, n_rooms: int
) -> tuple[list[Rect], int | None]:
    """Recursive splits of the house rectangle; returns rooms and the corridor's index."""
    rects: list[Rect] = [(0.0, 0.0, width, height)]
    corridor = None
    if n_rooms >= 5 and max(width, height) >= 9.0 and rng.random() < 0.6:
        cw = _r(rng.uniform(1.2, 1.6), 2)
        span = height if width >= height else width
        lo = _r(rng.uniform(0.38, 0.62) * span - cw / 2, 2)
        if lo >= MIN_ROOM_SIZE and span - lo - cw >= MIN_ROOM_SIZE:
            if width >= height:
                rects = [(0.0, 0.0, width, lo), (0.0, lo + cw, width, height)]
                rects.append((0.0, lo, width, lo + cw))
            else:
                rects = [(0.0, 0.0, lo, height), (lo + cw, 0.0, width, height)]
                rects.append((lo, 0.0, lo + cw, height))
            corridor = 2
    while len(rects) < n_rooms:
        order = sorted(
            (i for i in range(len(rects)) if i != corridor),
            key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]),
        )
        for i in order:
            x0, y0, x1, y1 = rects[i]
            w, h = x1 - x0, y1 - y0
            along_x = w >= h if abs(w - h) > 0.5 else rng.random() < 0.5
            size = w if along_x else h
            if size < 2 * MIN_ROOM_SIZE:
                along_x = not along_x
                size = w if along_x else h
                if size < 2 * MIN_ROOM_SIZE:
                    continue
            lo = max(MIN_ROOM_SIZE, 0.35 * size)
            hi = min(size - MIN_ROOM_SIZE, 0.65 * size)
            cut = _r(rng.uniform(lo, hi), 2)
            if along_x:
                a, b = (x0, y0, x0 + cut, y1), (x0 + cut, y0, x1, y1)
            else:
                a, b = (x0, y0, x1, y0 + cut), (x0, y0 + cut, x1, y1)
            rects[i] = a
            rects.append(b)
            break
        else:
            break  # nothing left to split
    return rects, corridor


def _shared_edge(a: Rect, b: Rect) -> tuple[bool, float, float, float] | None:
    """If rooms a and b share a wall, return (horizontal, fixed coord, lo, hi) of the overlap."""
    eps = 1e-6
    for fixed_a, fixed_b, horizontal in (
        (a[3], b[1], True),
        (a[1], b[3], True),
        (a[2], b[0], False),
        (a[0], b[2], False),
    ):
        if abs(fixed_a - fixed_b) < eps:
            lo = max(a[0], b[0]) if horizontal else max(a[1], b[1])
            hi = min(a[2], b[2]) if horizontal else min(a[3], b[3])
            if hi - lo >= 1.2:
                return horizontal, fixed_a, lo, hi
    return None


def _assign_types(rng: np.random.Generator, rects: list[Rect], corridor: int | None) -> list[str]:
    types = [""] * len(rects)
    if corridor is not None:
        types[corridor] = "corridor"
    others = [i for i in range(len(rects)) if i != corridor]
    by_area = sorted(
        others, key=lambda i: (rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1])
    )
    types[by_area[0]] = "bathroom"
    types[by_area[-1]] = "living room"
    rest = by_area[1:-1]
    rng.shuffle(rest)
    pool = [
        "kitchen",
        "bedroom",
        "dining room",
        "office",
        "bedroom",
        "bathroom",
        "office",
        "bedroom",
    ]
    for k, i in enumerate(rest):
        types[i] = pool[k] if k < len(pool) else "bedroom"
    return types


def _doors(rng: np.random.Generator, rects: list[Rect], corridor: int | None) -> list[Door]:
    n = len(rects)
    edges = {}
    for i in range(n):
        for j in range(i + 1, n):
            e = _shared_edge(rects[i], rects[j])
            if e is not None:
                edges[(i, j)] = e
    # Randomised Prim's spanning tree, grown from the corridor when there is one.
    start = corridor if corridor is not None else int(rng.integers(n))
    connected, chosen = {start}, []
    while len(connected) < n:
        frontier = sorted(k for k in edges if (k[0] in connected) != (k[1] in connected))
        if not frontier:
            raise RuntimeError("floor plan is not connected (generator bug)")
        weights = np.array([3.0 if corridor in k else 1.0 for k in frontier])
        k = frontier[int(rng.choice(len(frontier), p=weights / weights.sum()))]
        chosen.append(k)
        connected |= set(k)
    for k in sorted(edges):
        if k not in chosen and rng.random() < 0.25:
            chosen.append(k)
    doors = []
    for k in chosen:
        horizontal, fixed, lo, hi = edges[k]
        width = math.floor(min(rng.uniform(0.9, 1.1), hi - lo - 0.4) * 100) / 100
        a, b = lo + 0.2 + width / 2, hi - 0.2 - width / 2
        c = _r(rng.uniform(a, max(a, b)), 2)
        center = (c, fixed) if horizontal else (fixed, c)
        doors.append(Door(rooms=k, center=center, horizontal=horizontal, width=width))
    return doors


def _room_walls(room: Room, doors: list[Door]) -> list[WallBox]:
    """Four half-thickness wall boxes inside the room's edges, cut open at its doors."""
    t = WALL_HALF_THICKNESS
    boxes = []
    # (horizontal?, fixed coordinate of the box centre, span lo, span hi, edge coordinate)
    edges = [
        (True, room.y0 + t / 2, room.x0, room.x1, room.y0),
        (True, room.y1 - t / 2, room.x0, room.x1, room.y1),
        (False, room.x0 + t / 2, room.y0 + t, room.y1 - t, room.x0),
        (False, room.x1 - t / 2, room.y0 + t, room.y1 - t, room.x1),
    ]
    for horizontal, fixed, lo, hi, edge in edges:
        gaps = sorted(
            (d.center[0] if horizontal else d.center[1], d.width)
            for d in doors
            if room.index in d.rooms
            and d.horizontal == horizontal
            and abs((d.center[1] if horizontal else d.center[0]) - edge) < 1e-6
        )
        cursor = lo
        pieces = []
        for c, w in gaps:
            pieces.append((cursor, c - w / 2))
            # lintel above the opening: visible, not an obstacle
            pieces_l = (c - w / 2, c + w / 2)
            boxes.append(
                _wall_box(
                    horizontal,
                    fixed,
                    pieces_l,
                    DOOR_HEIGHT,
                    WALL_HEIGHT,
                    room.index,
                    obstacle=False,
                )
            )
            cursor = c + w / 2
        pieces.append((cursor, hi))
        for a, b in pieces:
            if b - a > 1e-3:
                boxes.append(_wall_box(horizontal, fixed, (a, b), 0.0, WALL_HEIGHT, room.index))
    return boxes


def _wall_box(
    horizontal: bool,
    fixed: float,
    span: tuple[float, float],
    z0: float,
    z1: float,
    room: int,
    obstacle: bool = True,
) -> WallBox:
    t = WALL_HALF_THICKNESS
    mid, half = (span[0] + span[1]) / 2, (span[1] - span[0]) / 2
    cx, cy = (mid, fixed) if horizontal else (fixed, mid)
    hx, hy = (half, t / 2) if horizontal else (t / 2, half)
    return WallBox(
        (_r(cx), _r(cy), _r((z0 + z1) / 2)), (_r(hx), _r(hy), _r((z1 - z0) / 2)), room, obstacle
    )


# ------------------------------------------------------------------------------------------
# Objects
# ------------------------------------------------------------------------------------------
def _rect_corners(cx: float, cy: float, hx: float, hy: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def _obb_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quads given by their corners (4, 2)."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


class _RoomPlacer:
    """Places one room's objects, rejecting overlaps, doorway blocking and out-of-room spills."""

    def __init__(
        self, rng: np.random.Generator, room: Room, doors: list[Door], next_id: int
    ) -> None:
        self.rng, self.room, self.next_id = rng, room, next_id
        self.objects: list[ObjectInstance] = []
        self.footprints: list[np.ndarray] = []  # corners of every floor footprint (+ clearance)
        inner = WALL_HALF_THICKNESS
        self.bounds = (room.x0 + inner, room.y0 + inner, room.x1 - inner, room.y1 - inner)
        # Keep a clear zone in front of every door of this room (both sides are rooms of their own).
        self.keepout = []
        for d in doors:
            if room.index not in d.rooms:
                continue
            cx, cy = d.center
            hx, hy = (d.width / 2 + 0.2, 0.9) if d.horizontal else (0.9, d.width / 2 + 0.2)
            self.keepout.append(_rect_corners(cx, cy, hx, hy, 0.0))

    def _fits(self, corners: np.ndarray) -> bool:
        x0, y0, x1, y1 = self.bounds
        if corners[:, 0].min() < x0 - 1e-6 or corners[:, 0].max() > x1 + 1e-6:
            return False
        if corners[:, 1].min() < y0 - 1e-6 or corners[:, 1].max() > y1 + 1e-6:
            return False
        return not any(_obb_overlap(corners, k) for k in self.keepout + self.footprints)

    def _make(
        self,
        name: str,
        pos: tuple[float, float, float],
        yaw: float,
        dims: tuple[float, float, float],
        support: int = 0,
    ) -> ObjectInstance:
        cat = CATEGORIES[name]
        w, d, h = dims
        color = instance_color(cat, self.rng)
        parts = tuple(
            Part(
                p.shape,
                tuple(_r(v) for v in p.pos),
                tuple(_r(v, 4) for v in p.size),
                p.rgba,
                tuple(_r(v, 4) for v in p.euler),
            )
            for p in BUILDERS[name](w, d, h, color, self.rng)
        )
        obj = ObjectInstance(
            instance_id=self.next_id,
            category=name,
            coco_id=cat.coco_id,
            room=self.room.index,
            position=(_r(pos[0]), _r(pos[1]), _r(pos[2])),
            yaw=_r(yaw, 4),
            half_extent=(_r(w / 2), _r(d / 2)),
            height=_r(h),
            parts=parts,
            support=support,
        )
        self.next_id += 1
        return obj

    def _dims(self, name: str) -> tuple[float, float, float]:
        (w0, w1), (d0, d1), (h0, h1) = CATEGORIES[name].size
        return (
            _r(self.rng.uniform(w0, w1), 2),
            _r(self.rng.uniform(d0, d1), 2),
            _r(self.rng.uniform(h0, h1), 2),
        )

    def _commit(self, obj: ObjectInstance, clearance: float = 0.05) -> ObjectInstance:
        self.objects.append(obj)
        if obj.support == 0:
            hx, hy = obj.half_extent
            self.footprints.append(
                _rect_corners(
                    obj.position[0], obj.position[1], hx + clearance, hy + clearance, obj.yaw
                )
            )
        return obj

    def place_wall(self, name: str, high: bool = False, tries: int = 40) -> ObjectInstance | None:
        x0, y0, x1, y1 = self.bounds
        for _ in range(tries):
            w, d, h = self._dims(name)
            side = int(self.rng.integers(4))
            # yaw turns local +y (the object's back) towards the chosen wall
            if side == 0:  # bottom wall, back faces -y
                yaw, lo, hi = math.pi, x0 + w / 2, x1 - w / 2
                pos = lambda t: (t, y0 + d / 2 + 0.01)  # noqa: B023
            elif side == 1:  # top wall
                yaw, lo, hi = 0.0, x0 + w / 2, x1 - w / 2
                pos = lambda t: (t, y1 - d / 2 - 0.01)  # noqa: B023
            elif side == 2:  # left wall, back faces -x
                yaw, lo, hi = math.pi / 2, y0 + w / 2, y1 - w / 2
                pos = lambda t: (x0 + d / 2 + 0.01, t)  # noqa: B023
            else:
                yaw, lo, hi = -math.pi / 2, y0 + w / 2, y1 - w / 2
                pos = lambda t: (x1 - d / 2 - 0.01, t)  # noqa: B023
            if hi <= lo:
                continue
            px, py = pos(self.rng.uniform(lo, hi))
            corners = _rect_corners(px, py, w / 2, d / 2, yaw)
            if high:
                z = _r(self.rng.uniform(1.55, 1.85) - h / 2, 2)
                # wall-high objects only need to avoid doors; they are not floor footprints
                x_ok = self._fits_keepout_only(corners)
                if x_ok:
                    return self._commit(self._make(name, (px, py, z), yaw, (w, d, h), support=-1))
                continue
            if self._fits(corners):
                return self._commit(self._make(name, (px, py, 0.0), yaw, (w, d, h)))
        return None

    def _fits_keepout_only(self, corners: np.ndarray) -> bool:
        return not any(_obb_overlap(corners, k) for k in self.keepout)

    def place_free(self, name: str, corner: bool = False, tries: int = 40) -> ObjectInstance | None:
        x0, y0, x1, y1 = self.bounds
        for _ in range(tries):
            w, d, h = self._dims(name)
            r = math.hypot(w, d) / 2
            if corner:
                px = x0 + r + 0.02 if self.rng.random() < 0.5 else x1 - r - 0.02
                py = y0 + r + 0.02 if self.rng.random() < 0.5 else y1 - r - 0.02
                yaw = self.rng.uniform(-math.pi, math.pi)
            else:
                if x1 - x0 < 2 * r or y1 - y0 < 2 * r:
                    return None
                px, py = self.rng.uniform(x0 + r, x1 - r), self.rng.uniform(y0 + r, y1 - r)
                yaw = float(self.rng.integers(4)) * math.pi / 2 + self.rng.normal(0, 0.08)
            corners = _rect_corners(px, py, w / 2, d / 2, yaw)
            if self._fits(corners):
                return self._commit(self._make(name, (px, py, 0.0), yaw, (w, d, h)))
        return None

    def place_chairs_around(self, table: ObjectInstance, count: int) -> int:
        """Chairs facing the table from its sides, tried in a random order of seats."""
        hx, hy = table.half_extent
        c, s = math.cos(table.yaw), math.sin(table.yaw)
        seats = []
        for side in (-1, 1):
            for k in range(2 if hx > 0.6 else 1):
                offs = (k - 0.5) * hx if hx > 0.6 else 0.0
                seats.append((offs, side * (hy + 0.3), 0.0 if side > 0 else math.pi))
            seats.append((side * (hx + 0.3), 0.0, -side * math.pi / 2))
        order = self.rng.permutation(len(seats))
        placed = 0
        for i in order:
            if placed >= count:
                break
            lx, ly, lyaw = seats[i]
            w, d, h = self._dims("chair")
            px = table.position[0] + c * lx - s * ly
            py = table.position[1] + s * lx + c * ly
            yaw = table.yaw + lyaw
            corners = _rect_corners(px, py, w / 2, d / 2, yaw)
            if self._fits(corners):
                self._commit(self._make("chair", (px, py, 0.0), yaw, (w, d, h)))
                placed += 1
        return placed

    def place_on(
        self, name: str, supports: tuple[str, ...], tries: int = 25
    ) -> ObjectInstance | None:
        candidates = [o for o in self.objects if o.category in supports and o.support == 0]
        if not candidates:
            return None
        # things already standing on each support, to avoid stacking items into each other
        for _ in range(tries):
            sup = candidates[int(self.rng.integers(len(candidates)))]
            w, d, h = self._dims(name)
            shx, shy = sup.half_extent
            if w / 2 + 0.03 > shx or d / 2 + 0.03 > shy:
                continue
            lx = self.rng.uniform(-shx + w / 2 + 0.03, shx - w / 2 - 0.03)
            ly = self.rng.uniform(-shy + d / 2 + 0.03, shy - d / 2 - 0.03)
            c, s = math.cos(sup.yaw), math.sin(sup.yaw)
            px = sup.position[0] + c * lx - s * ly
            py = sup.position[1] + s * lx + c * ly
            # items face the same way as their support (screens face out of a desk)
            yaw = sup.yaw + (
                0.0 if name in ("tv", "laptop", "microwave") else self.rng.uniform(-0.4, 0.4)
            )
            corners = _rect_corners(px, py, w / 2, d / 2, yaw)
            on_same = [o for o in self.objects if o.support == sup.instance_id]
            if any(
                _obb_overlap(
                    corners,
                    _rect_corners(
                        o.position[0],
                        o.position[1],
                        o.half_extent[0] + 0.02,
                        o.half_extent[1] + 0.02,
                        o.yaw,
                    ),
                )
                for o in on_same
            ):
                continue
            z = sup.height * CATEGORIES[sup.category].support_height
            return self._commit(
                self._make(name, (px, py, z), yaw, (w, d, h), support=sup.instance_id)
            )
        return None


def _furnish(
    rng: np.random.Generator, room: Room, doors: list[Door], next_id: int
) -> list[ObjectInstance]:
    placer = _RoomPlacer(rng, room, doors, next_id)
    specs = ROOM_TYPES[room.type].objects
    draws = [
        (s, int(rng.integers(s.count[0], s.count[1] + 1)) if rng.random() < s.p else 0)
        for s in specs
    ]
    # Large wall pieces first, then free-standing, then things that stand on them.
    rank = {"wall": 0, "corner": 1, "free": 2, "wall_high": 3, "surface": 4}
    draws.sort(key=lambda sd: rank[CATEGORIES[sd[0].category].placement])
    for spec, n in draws:
        placement = CATEGORIES[spec.category].placement
        if spec.category == "chair" and any(o.category == "dining table" for o in placer.objects):
            table = next(o for o in placer.objects if o.category == "dining table")
            n -= placer.place_chairs_around(table, n)
        for _ in range(n):
            if spec.on:
                placer.place_on(spec.category, spec.on)
            elif placement == "wall":
                placer.place_wall(spec.category)
            elif placement == "wall_high":
                placer.place_wall(spec.category, high=True)
            else:
                placer.place_free(spec.category, corner=placement == "corner")
    return placer.objects


def build_house(seed: int, rooms: list[Room], doors: list[Door] | None = None,
                objects: list[ObjectInstance] | None = None, agent_radius: float = 0.18,
                nav_resolution: float = 0.05) -> House:
    """A hand-built house: ``rooms`` (their corners in metres from the origin) walled as the
    generator walls them, cut open at ``doors``. ``seed`` is only its name: play it by passing
    it to the env (``ImageGoalNavEnv(houses=[house], episodes=...)``), whose episodes refer to
    it by that seed."""
    doors = list(doors or [])
    if not rooms:
        raise ValueError("build_house: no rooms")
    return House(
        seed=int(seed),
        generator_version=GENERATOR_VERSION,
        width=max(r.x1 for r in rooms),
        height=max(r.y1 for r in rooms),
        rooms=tuple(rooms),
        doors=tuple(doors),
        walls=tuple(w for room in rooms for w in _room_walls(room, doors)),
        objects=tuple(objects or ()),
        nav_resolution=nav_resolution,
        agent_radius=agent_radius,
    )


def _reachable(house: House) -> bool:
    labels = house.navgrid.component_at(np.asarray(house.door_anchors()))
    return bool(np.all(labels > 0) and len(set(labels.tolist())) == 1)


#: perceptual aliasing settings of :func:`generate_house` (issue 17; docs/environment.md)
ALIASING = ("none", "rooms", "high")
#: room types of the aliased plans, drawn in pairs so that every type occurs at least twice
_ALIAS_TYPES = ("bedroom", "office", "bathroom", "kitchen", "dining room", "living room")


def generate_house(seed: int, agent_radius: float = 0.18, nav_resolution: float = 0.05,
                   aliasing: str = "none") -> House:
    """Build house ``seed``. Pure function of (GENERATOR_VERSION, seed, aliasing, radius,
    resolution).

    ``aliasing`` (:data:`ALIASING`): ``none`` is the free floor plan above (the committed
    episode sets' houses). ``rooms`` and ``high`` are a repeated plan, drawn from their own
    random stream: a corridor of identical segments with a row of identical room shells (size,
    door position) on each side, every room type used at least twice. At ``rooms`` the rooms of
    one type share their floor and wall materials (and the global lighting), so same-type rooms
    look alike and other types differ; at ``high`` every room shell has the same materials, so
    only the objects (category, colour, placement) tell two rooms apart."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
        raise TypeError(f"house seed must be an int, got {seed!r}")
    if aliasing not in ALIASING:
        raise ValueError(f"aliasing={aliasing!r}: choose one of {', '.join(ALIASING)}")
    if aliasing != "none":
        return _generate_repeated(int(seed), aliasing, agent_radius, nav_resolution)
    rng = np.random.default_rng([GENERATOR_VERSION, int(seed) & 0xFFFFFFFF, int(seed) >> 32])
    width = _r(rng.uniform(6.0, 14.0), 1)
    height = _r(rng.uniform(6.0, 12.0), 1)
    n_rooms = int(np.clip(round(width * height / 16.0 + rng.uniform(-1, 1)), 4, 9))
    rects, corridor = _split_plan(rng, width, height, n_rooms)
    types = _assign_types(rng, rects, corridor)
    rooms = []
    # Same-type rooms in a house share their look with high probability: images alone are
    # ambiguous, objects disambiguate (the paper's Figure 1 argument).
    looks: dict[str, tuple[str, str]] = {}
    for i, (rect, rtype) in enumerate(zip(rects, types, strict=True)):
        spec = ROOM_TYPES[rtype]
        if rtype not in looks or rng.random() < 0.25:
            looks[rtype] = (
                spec.floors[int(rng.integers(len(spec.floors)))],
                spec.walls[int(rng.integers(len(spec.walls)))],
            )
        floor, wall = looks[rtype]
        rooms.append(Room(i, rtype, *(_r(v, 2) for v in rect), floor=floor, wall=wall))
    doors = _doors(rng, [(r.x0, r.y0, r.x1, r.y1) for r in rooms], corridor)
    return _furnished_house(rng, int(seed), width, height, rooms, doors, agent_radius,
                            nav_resolution, "none")


def _generate_repeated(seed: int, aliasing: str, agent_radius: float,
                       nav_resolution: float) -> House:
    """The repeated plan of ``aliasing`` ``rooms`` / ``high`` (:func:`generate_house`): k room
    shells of w x d below a corridor of width c and k above it (each the one below turned by
    180 degrees), one door per room into the corridor at the same place in every shell."""
    rng = np.random.default_rng([GENERATOR_VERSION, ALIASING.index(aliasing),
                                 seed & 0xFFFFFFFF, seed >> 32])
    k = int(rng.integers(2, 4))  # rooms per side: 4 or 6 rooms in all
    w = _r(rng.uniform(2.8, 3.6), 2)
    d = _r(rng.uniform(3.0, 4.0), 2)
    c = _r(rng.uniform(1.3, 1.6), 2)
    door_w = _r(rng.uniform(0.9, 1.0), 2)
    offset = _r(rng.uniform(0.3 + door_w / 2, w - 0.3 - door_w / 2), 2)  # door centre from x0
    kinds = [str(t) for t in rng.choice(_ALIAS_TYPES, size=k, replace=False)] * 2
    rng.shuffle(kinds)

    def look(spec: RoomType) -> tuple[str, str]:
        return (spec.floors[int(rng.integers(len(spec.floors)))],
                spec.walls[int(rng.integers(len(spec.walls)))])

    if aliasing == "high":  # one shell look for every room
        looks = dict.fromkeys(kinds, look(ROOM_TYPES[kinds[0]]))
    else:  # one look per room type
        looks = {t: look(ROOM_TYPES[t]) for t in dict.fromkeys(kinds)}
    rooms, doors = [], []
    corridor = 2 * k
    for i, t in enumerate(kinds):
        side, j = divmod(i, k)
        x0 = _r(j * w, 2)
        x1 = _r((j + 1) * w, 2)
        if side == 0:  # below the corridor, the door in its top wall
            rect, door_x, door_y = (x0, 0.0, x1, d), x0 + offset, d
        else:  # above it, turned by 180 degrees: the door in its bottom wall, mirrored in x
            rect, door_x, door_y = (x0, _r(d + c, 2), x1, _r(2 * d + c, 2)), x1 - offset, d + c
        floor, wall = looks[t]
        rooms.append(Room(i, t, *rect, floor=floor, wall=wall))
        doors.append(Door(rooms=(i, corridor), center=(_r(door_x, 2), _r(door_y, 2)),
                          horizontal=True, width=door_w))
    cspec = ROOM_TYPES["corridor"]
    rooms.append(Room(corridor, "corridor", 0.0, d, _r(k * w, 2), _r(d + c, 2),
                      floor=cspec.floors[0], wall=cspec.walls[0]))
    return _furnished_house(rng, seed, _r(k * w, 2), _r(2 * d + c, 2), rooms, doors,
                            agent_radius, nav_resolution, aliasing)


def _furnished_house(rng: np.random.Generator, seed: int, width: float, height: float,
                     rooms: list[Room], doors: list[Door], agent_radius: float,
                     nav_resolution: float, aliasing: str) -> House:
    """Walls, objects (room by room, from ``rng``) and the reachability repair: every door
    reachable from every other, dropping the floor objects that would cut one off."""
    walls = [w for room in rooms for w in _room_walls(room, doors)]
    objects: list[ObjectInstance] = []
    for room in rooms:
        objects += _furnish(rng, room, doors, next_id=len(objects) + 1)

    def build(objs: list[ObjectInstance]) -> House:
        return House(
            seed=int(seed),
            generator_version=GENERATOR_VERSION,
            width=width,
            height=height,
            rooms=tuple(rooms),
            doors=tuple(doors),
            walls=tuple(walls),
            objects=tuple(objs),
            nav_resolution=nav_resolution,
            agent_radius=agent_radius,
            aliasing=aliasing,
        )

    house = build(objects)
    if not _reachable(house):
        # Find the culprits: re-add floor obstacles one by one, dropping any that disconnect.
        kept = [o for o in objects if not o.is_obstacle]
        base = {o.instance_id for o in kept}
        for obj in objects:
            if obj.instance_id in base:
                continue
            trial = build(sorted(kept + [obj], key=lambda o: o.instance_id))
            if _reachable(trial):
                kept.append(obj)
        kept_ids = {o.instance_id for o in kept}
        # drop items whose support was removed
        kept = [o for o in kept if o.support <= 0 or o.support in kept_ids]
        house = build(sorted(kept, key=lambda o: o.instance_id))
        if not _reachable(house):
            raise RuntimeError(f"house {seed}: rooms not reachable even without objects")
    return house
