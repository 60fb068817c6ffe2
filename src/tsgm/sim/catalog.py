"""What houses are made of: object categories (COCO ids), room types and their object
distributions, wall/floor materials, and the primitive builders that give each category its shape.

Category ids are COCO's (the paper's detector is COCO-trained): a real detector can be dropped in.
A handful of *structural* pieces (counters, desks, nightstands, TV stands) are furniture that
objects stand on; they are obstacles and visible, but no detector reports them (category id 0).

Object local frame: origin on the floor at the footprint centre, +x along the width, +y along the
depth pointing to the object's back (towards the wall for wall-placed objects), +z up.
"""

from __future__ import annotations

import colorsys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class Part:
    """One MuJoCo primitive of an object, in the object's local frame.

    ``size`` follows MJCF: box half-sizes (3), cylinder/capsule (radius, half-length),
    sphere (radius,), ellipsoid radii (3). ``euler`` is an extra local rotation (radians, xyz).
    """

    shape: str
    pos: tuple[float, float, float]
    size: tuple[float, ...]
    rgba: RGBA
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Category:
    name: str
    coco_id: int  # 0 = structural, never detected
    size: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]  # (w, d, h) ranges
    placement: str  # "wall" | "free" | "corner" | "surface" | "wall_high"
    hue: tuple[float, float]  # base hue range (0..1)
    saturation: tuple[float, float]
    value: tuple[float, float]
    support_height: float = 0.0  # >0: other objects can stand on top at this fraction of h


# Sizes in metres (width, depth, height ranges). Colours as HSV ranges for instance variation.
CATEGORIES: dict[str, Category] = {
    c.name: c
    for c in [
        Category(
            "bench",
            15,
            ((1.0, 1.4), (0.35, 0.45), (0.42, 0.5)),
            "wall",
            (0.05, 0.1),
            (0.3, 0.6),
            (0.3, 0.6),
        ),
        Category(
            "backpack",
            27,
            ((0.28, 0.35), (0.18, 0.25), (0.4, 0.5)),
            "free",
            (0.0, 1.0),
            (0.5, 0.9),
            (0.3, 0.8),
        ),
        Category(
            "umbrella",
            28,
            ((0.12, 0.16), (0.12, 0.16), (0.85, 1.0)),
            "corner",
            (0.0, 1.0),
            (0.6, 0.9),
            (0.2, 0.7),
        ),
        Category(
            "suitcase",
            33,
            ((0.4, 0.5), (0.22, 0.28), (0.6, 0.72)),
            "free",
            (0.0, 1.0),
            (0.3, 0.8),
            (0.2, 0.6),
        ),
        Category(
            "bottle",
            44,
            ((0.07, 0.09), (0.07, 0.09), (0.25, 0.32)),
            "surface",
            (0.25, 0.45),
            (0.5, 0.9),
            (0.3, 0.7),
        ),
        Category(
            "wine glass",
            46,
            ((0.07, 0.08), (0.07, 0.08), (0.18, 0.22)),
            "surface",
            (0.55, 0.6),
            (0.05, 0.15),
            (0.85, 0.95),
        ),
        Category(
            "cup",
            47,
            ((0.08, 0.1), (0.08, 0.1), (0.09, 0.12)),
            "surface",
            (0.0, 1.0),
            (0.2, 0.8),
            (0.6, 0.95),
        ),
        Category(
            "bowl",
            51,
            ((0.18, 0.24), (0.18, 0.24), (0.07, 0.1)),
            "surface",
            (0.0, 1.0),
            (0.2, 0.7),
            (0.6, 0.95),
        ),
        Category(
            "chair",
            62,
            ((0.42, 0.5), (0.42, 0.5), (0.85, 0.95)),
            "free",
            (0.05, 0.12),
            (0.3, 0.8),
            (0.25, 0.7),
        ),
        Category(
            "couch",
            63,
            ((1.7, 2.2), (0.8, 0.95), (0.75, 0.85)),
            "wall",
            (0.0, 1.0),
            (0.2, 0.6),
            (0.25, 0.7),
        ),
        Category(
            "potted plant",
            64,
            ((0.35, 0.55), (0.35, 0.55), (0.7, 1.3)),
            "corner",
            (0.25, 0.38),
            (0.5, 0.9),
            (0.3, 0.6),
        ),
        Category(
            "bed",
            65,
            ((1.3, 1.8), (1.95, 2.1), (0.5, 0.6)),
            "wall",
            (0.0, 1.0),
            (0.1, 0.5),
            (0.5, 0.95),
        ),
        Category(
            "dining table",
            67,
            ((1.1, 1.7), (0.75, 1.0), (0.72, 0.78)),
            "free",
            (0.05, 0.1),
            (0.3, 0.7),
            (0.3, 0.75),
            support_height=1.0,
        ),
        Category(
            "toilet",
            70,
            ((0.38, 0.45), (0.6, 0.7), (0.7, 0.8)),
            "wall",
            (0.0, 1.0),
            (0.0, 0.08),
            (0.88, 0.98),
        ),
        Category(
            "tv",
            72,
            ((0.8, 1.3), (0.08, 0.12), (0.5, 0.8)),
            "surface",
            (0.0, 1.0),
            (0.0, 0.15),
            (0.05, 0.2),
        ),
        Category(
            "laptop",
            73,
            ((0.32, 0.38), (0.22, 0.26), (0.22, 0.26)),
            "surface",
            (0.0, 1.0),
            (0.0, 0.1),
            (0.3, 0.8),
        ),
        Category(
            "keyboard",
            76,
            ((0.42, 0.46), (0.13, 0.16), (0.03, 0.04)),
            "surface",
            (0.0, 1.0),
            (0.0, 0.1),
            (0.1, 0.9),
        ),
        Category(
            "microwave",
            78,
            ((0.45, 0.55), (0.33, 0.4), (0.27, 0.32)),
            "surface",
            (0.0, 1.0),
            (0.0, 0.1),
            (0.2, 0.95),
        ),
        Category(
            "oven",
            79,
            ((0.58, 0.62), (0.58, 0.62), (0.88, 0.92)),
            "wall",
            (0.0, 1.0),
            (0.0, 0.1),
            (0.2, 0.9),
        ),
        Category(
            "toaster",
            80,
            ((0.26, 0.32), (0.16, 0.2), (0.18, 0.22)),
            "surface",
            (0.0, 1.0),
            (0.0, 0.8),
            (0.3, 0.9),
        ),
        Category(
            "sink",
            81,
            ((0.55, 0.9), (0.45, 0.6), (0.82, 0.9)),
            "wall",
            (0.0, 1.0),
            (0.0, 0.3),
            (0.5, 0.95),
        ),
        Category(
            "refrigerator",
            82,
            ((0.6, 0.8), (0.62, 0.72), (1.65, 1.9)),
            "wall",
            (0.0, 1.0),
            (0.0, 0.2),
            (0.55, 0.98),
        ),
        Category(
            "book",
            84,
            ((0.15, 0.22), (0.2, 0.28), (0.08, 0.2)),
            "surface",
            (0.0, 1.0),
            (0.4, 0.9),
            (0.3, 0.9),
        ),
        Category(
            "clock",
            85,
            ((0.25, 0.4), (0.04, 0.06), (0.25, 0.4)),
            "wall_high",
            (0.0, 1.0),
            (0.0, 0.6),
            (0.2, 0.95),
        ),
        Category(
            "vase",
            86,
            ((0.12, 0.2), (0.12, 0.2), (0.22, 0.4)),
            "surface",
            (0.0, 1.0),
            (0.3, 0.9),
            (0.3, 0.9),
        ),
        Category(
            "teddy bear",
            88,
            ((0.25, 0.35), (0.2, 0.28), (0.3, 0.42)),
            "surface",
            (0.05, 0.12),
            (0.4, 0.8),
            (0.4, 0.8),
        ),
        # Structural furniture: obstacles and supports, not detector categories.
        Category(
            "counter",
            0,
            ((1.2, 2.2), (0.58, 0.65), (0.88, 0.92)),
            "wall",
            (0.0, 1.0),
            (0.0, 0.3),
            (0.4, 0.95),
            support_height=1.0,
        ),
        Category(
            "desk",
            0,
            ((1.0, 1.5), (0.55, 0.7), (0.72, 0.76)),
            "wall",
            (0.05, 0.12),
            (0.2, 0.6),
            (0.3, 0.9),
            support_height=1.0,
        ),
        Category(
            "nightstand",
            0,
            ((0.4, 0.5), (0.38, 0.45), (0.5, 0.6)),
            "wall",
            (0.05, 0.12),
            (0.2, 0.6),
            (0.3, 0.9),
            support_height=1.0,
        ),
        Category(
            "tv stand",
            0,
            ((1.1, 1.6), (0.38, 0.45), (0.45, 0.55)),
            "wall",
            (0.0, 1.0),
            (0.0, 0.3),
            (0.1, 0.6),
            support_height=1.0,
        ),
    ]
}

DETECTABLE_CATEGORIES: tuple[str, ...] = tuple(
    name for name, c in CATEGORIES.items() if c.coco_id > 0
)
COCO_ID_TO_NAME: dict[int, str] = {CATEGORIES[n].coco_id: n for n in DETECTABLE_CATEGORIES}
NUM_COCO_CLASSES = 91  # COCO ids run 1..90 (with gaps); 0 = background / padding


@dataclass(frozen=True)
class ObjectSpec:
    """One entry of a room type's object distribution: with probability ``p`` the room gets
    between ``count[0]`` and ``count[1]`` instances. ``on`` names the support categories a
    surface object may stand on (first present one in the room wins)."""

    category: str
    p: float
    count: tuple[int, int] = (1, 1)
    on: tuple[str, ...] = ()


@dataclass(frozen=True)
class RoomType:
    name: str
    objects: tuple[ObjectSpec, ...]
    floors: tuple[str, ...]  # material names, see MATERIALS
    walls: tuple[str, ...]


ROOM_TYPES: dict[str, RoomType] = {
    r.name: r
    for r in [
        RoomType(
            "kitchen",
            (
                ObjectSpec("refrigerator", 1.0),
                ObjectSpec("oven", 0.95),
                ObjectSpec("sink", 0.95),
                ObjectSpec("counter", 0.9),
                ObjectSpec("microwave", 0.75, on=("counter",)),
                ObjectSpec("toaster", 0.5, on=("counter",)),
                ObjectSpec("bottle", 0.5, (1, 2), on=("counter", "dining table")),
                ObjectSpec("bowl", 0.4, on=("counter", "dining table")),
                ObjectSpec("cup", 0.3, on=("counter", "dining table")),
                ObjectSpec("dining table", 0.35),
                ObjectSpec("chair", 0.35, (1, 2)),
                ObjectSpec("potted plant", 0.15),
            ),
            floors=("tile_white", "tile_grey"),
            walls=("paint_cream", "paint_white"),
        ),
        RoomType(
            "bathroom",
            (
                ObjectSpec("toilet", 1.0),
                ObjectSpec("sink", 1.0),
                ObjectSpec("counter", 0.3),
                ObjectSpec("bottle", 0.5, (1, 2), on=("counter",)),
                ObjectSpec("cup", 0.3, on=("counter",)),
                ObjectSpec("potted plant", 0.2),
            ),
            floors=("tile_blue", "tile_grey"),
            walls=("paint_white", "paint_blue"),
        ),
        RoomType(
            "bedroom",
            (
                ObjectSpec("bed", 1.0),
                ObjectSpec("nightstand", 0.8, (1, 2)),
                ObjectSpec("clock", 0.4, on=("nightstand",)),
                ObjectSpec("book", 0.5, (1, 2), on=("nightstand", "desk")),
                ObjectSpec("vase", 0.2, on=("nightstand",)),
                ObjectSpec("teddy bear", 0.35, on=("nightstand",)),
                ObjectSpec("suitcase", 0.4),
                ObjectSpec("backpack", 0.3),
                ObjectSpec("chair", 0.3),
                ObjectSpec("desk", 0.25),
                ObjectSpec("laptop", 0.25, on=("desk",)),
            ),
            floors=("wood_light", "carpet_beige"),
            walls=("paint_cream", "paint_green"),
        ),
        RoomType(
            "living room",
            (
                ObjectSpec("couch", 1.0),
                ObjectSpec("tv stand", 0.9),
                ObjectSpec("tv", 0.9, on=("tv stand",)),
                ObjectSpec("vase", 0.4, on=("tv stand",)),
                ObjectSpec("book", 0.3, (1, 2), on=("tv stand",)),
                ObjectSpec("potted plant", 0.75, (1, 2)),
                ObjectSpec("chair", 0.5, (1, 2)),
                ObjectSpec("clock", 0.45),
                ObjectSpec("bench", 0.15),
            ),
            floors=("wood_dark", "wood_light"),
            walls=("paint_white", "paint_cream"),
        ),
        RoomType(
            "dining room",
            (
                ObjectSpec("dining table", 1.0),
                ObjectSpec("chair", 1.0, (2, 6)),
                ObjectSpec("vase", 0.5, on=("dining table",)),
                ObjectSpec("bowl", 0.5, on=("dining table",)),
                ObjectSpec("bottle", 0.4, on=("dining table",)),
                ObjectSpec("wine glass", 0.35, (1, 2), on=("dining table",)),
                ObjectSpec("potted plant", 0.4),
                ObjectSpec("clock", 0.3),
            ),
            floors=("wood_dark", "tile_grey"),
            walls=("paint_cream", "paint_red"),
        ),
        RoomType(
            "office",
            (
                ObjectSpec("desk", 1.0),
                ObjectSpec("chair", 1.0),
                ObjectSpec("laptop", 0.8, on=("desk",)),
                ObjectSpec("keyboard", 0.45, on=("desk",)),
                ObjectSpec("tv", 0.3, on=("desk",)),
                ObjectSpec("book", 0.6, (1, 3), on=("desk",)),
                ObjectSpec("cup", 0.3, on=("desk",)),
                ObjectSpec("potted plant", 0.4),
                ObjectSpec("backpack", 0.3),
                ObjectSpec("clock", 0.3),
            ),
            floors=("carpet_grey", "wood_light"),
            walls=("paint_white", "paint_green"),
        ),
        RoomType(
            "corridor",
            (
                ObjectSpec("potted plant", 0.4),
                ObjectSpec("bench", 0.35),
                ObjectSpec("umbrella", 0.3),
                ObjectSpec("suitcase", 0.15),
                ObjectSpec("clock", 0.3),
            ),
            floors=("wood_light", "tile_grey"),
            walls=("paint_white", "paint_cream"),
        ),
    ]
}


@dataclass(frozen=True)
class Material:
    """A wall/floor look: a flat colour, or a builtin MuJoCo checker texture for tiles/planks."""

    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float] | None = None  # second colour -> checker texture
    texrepeat: float = 2.0  # texture repeats per metre


MATERIALS: dict[str, Material] = {
    "tile_white": Material((0.86, 0.86, 0.84), (0.74, 0.74, 0.72), 2.5),
    "tile_grey": Material((0.55, 0.56, 0.58), (0.45, 0.46, 0.48), 2.0),
    "tile_blue": Material((0.62, 0.72, 0.82), (0.82, 0.86, 0.9), 3.0),
    "wood_light": Material((0.72, 0.56, 0.38), (0.66, 0.5, 0.33), 1.2),
    "wood_dark": Material((0.42, 0.28, 0.17), (0.37, 0.24, 0.14), 1.2),
    "carpet_beige": Material((0.78, 0.72, 0.6)),
    "carpet_grey": Material((0.5, 0.5, 0.52)),
    "paint_white": Material((0.9, 0.9, 0.88)),
    "paint_cream": Material((0.88, 0.83, 0.7)),
    "paint_blue": Material((0.66, 0.76, 0.86)),
    "paint_green": Material((0.7, 0.8, 0.68)),
    "paint_red": Material((0.78, 0.58, 0.52)),
}
CEILING_RGB = (0.95, 0.95, 0.95)


def instance_color(category: Category, rng: np.random.Generator) -> RGBA:
    """An instance's base colour: a random draw inside the category's HSV ranges."""
    h = rng.uniform(*category.hue) % 1.0
    s = rng.uniform(*category.saturation)
    v = rng.uniform(*category.value)
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return (round(r, 3), round(g, 3), round(b, 3), 1.0)


def _shade(rgba: RGBA, f: float) -> RGBA:
    return (
        round(min(1.0, rgba[0] * f), 3),
        round(min(1.0, rgba[1] * f), 3),
        round(min(1.0, rgba[2] * f), 3),
        rgba[3],
    )


def _box(
    cx: float,
    cy: float,
    cz: float,
    hx: float,
    hy: float,
    hz: float,
    rgba: RGBA,
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Part:
    return Part("box", (cx, cy, cz), (hx, hy, hz), rgba, euler)


def _legs(w: float, d: float, h: float, r: float, rgba: RGBA, inset: float = 0.04) -> list[Part]:
    xs, ys = w / 2 - inset - r, d / 2 - inset - r
    return [
        Part("cylinder", (sx * xs, sy * ys, h / 2), (r, h / 2), rgba)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]


# --- builders: (w, d, h, colour, rng) -> parts ------------------------------------------------
Builder = Callable[[float, float, float, RGBA, np.random.Generator], list[Part]]


def _table(w, d, h, c, rng):
    top = 0.035
    return [_box(0, 0, h - top / 2, w / 2, d / 2, top / 2, c)] + _legs(
        w, d, h - top, 0.03, _shade(c, 0.8)
    )


def _chair(w, d, h, c, rng):
    seat = 0.46
    parts = [_box(0, 0, seat - 0.03, w / 2, d / 2, 0.03, c)]
    parts += _legs(w, d, seat - 0.06, 0.02, _shade(c, 0.7), inset=0.02)
    parts.append(
        _box(0, d / 2 - 0.03, (seat + h) / 2, w / 2, 0.025, (h - seat) / 2, _shade(c, 0.9))
    )
    return parts


def _couch(w, d, h, c, rng):
    seat, arm = 0.42, 0.15
    return [
        _box(0, -0.05, seat / 2, w / 2 - arm, d / 2 - 0.05, seat / 2, c),
        _box(0, d / 2 - 0.1, h / 2, w / 2, 0.1, h / 2, _shade(c, 0.85)),
        _box(-(w / 2 - arm / 2), 0, 0.6 / 2 + 0.02, arm / 2, d / 2, 0.3, _shade(c, 0.9)),
        _box(w / 2 - arm / 2, 0, 0.6 / 2 + 0.02, arm / 2, d / 2, 0.3, _shade(c, 0.9)),
    ]


def _bed(w, d, h, c, rng):
    frame = (0.45, 0.3, 0.2, 1.0)
    return [
        _box(0, 0, 0.15, w / 2, d / 2, 0.15, frame),
        _box(0, -0.02, 0.3 + (h - 0.3) / 2, w / 2 - 0.03, d / 2 - 0.05, (h - 0.3) / 2, c),
        _box(0, d / 2 - 0.25, h + 0.06, w / 2 - 0.15, 0.15, 0.06, (0.95, 0.95, 0.95, 1.0)),
        _box(0, d / 2 - 0.03, 0.5, w / 2, 0.03, 0.5, _shade(frame, 1.2)),
        _box(0, -0.2, h + 0.015, w / 2 - 0.02, d / 2 - 0.3, 0.015, _shade(c, 0.8)),  # blanket
    ]


def _cabinet(w, d, h, c, rng):
    """Counters, nightstands, TV stands, desks-with-drawers: a box with a darker top."""
    return [
        _box(0, 0, (h - 0.03) / 2, w / 2, d / 2, (h - 0.03) / 2, c),
        _box(0, 0, h - 0.015, w / 2 + 0.01, d / 2 + 0.01, 0.015, _shade(c, 0.6)),
        _box(0, -d / 2 - 0.005, h * 0.75, w / 2 - 0.05, 0.005, 0.015, _shade(c, 0.5)),
    ]


def _desk(w, d, h, c, rng):
    return _table(w, d, h, c, rng) + [
        _box(w / 2 - 0.22, 0, (h - 0.05) / 2, 0.2, d / 2 - 0.03, (h - 0.05) / 2, _shade(c, 0.9))
    ]


def _refrigerator(w, d, h, c, rng):
    split = h * 0.62
    return [
        _box(0, 0, h / 2, w / 2, d / 2, h / 2, c),
        _box(0, -d / 2 - 0.005, split, w / 2, 0.006, 0.01, _shade(c, 0.6)),
        Part(
            "capsule", (w / 2 - 0.08, -d / 2 - 0.03, split + 0.3), (0.015, 0.15), (0.3, 0.3, 0.3, 1)
        ),
        Part(
            "capsule", (w / 2 - 0.08, -d / 2 - 0.03, split - 0.3), (0.015, 0.15), (0.3, 0.3, 0.3, 1)
        ),
    ]


def _oven(w, d, h, c, rng):
    return [
        _box(0, 0, h / 2, w / 2, d / 2, h / 2, c),
        _box(0, -d / 2 - 0.005, h * 0.45, w / 2 - 0.07, 0.006, h * 0.22, (0.08, 0.08, 0.08, 1)),
        _box(0, -d / 2 - 0.005, h - 0.07, w / 2 - 0.03, 0.006, 0.04, _shade(c, 0.5)),
        Part(
            "capsule",
            (0, -d / 2 - 0.04, h * 0.72),
            (0.012, w / 2 - 0.1),
            (0.2, 0.2, 0.2, 1),
            (0.0, np.pi / 2, 0.0),
        ),
    ]


def _sink(w, d, h, c, rng):
    return [
        _box(0, 0, (h - 0.05) / 2, w / 2, d / 2, (h - 0.05) / 2, c),
        _box(0, 0, h - 0.04, w / 2 - 0.06, d / 2 - 0.06, 0.04, (0.85, 0.87, 0.9, 1)),
        Part("cylinder", (0, d / 2 - 0.06, h + 0.1), (0.015, 0.1), (0.7, 0.7, 0.72, 1)),
        Part(
            "capsule",
            (0, d / 2 - 0.15, h + 0.2),
            (0.012, 0.09),
            (0.7, 0.7, 0.72, 1),
            (np.pi / 2, 0.0, 0.0),
        ),
    ]


def _toilet(w, d, h, c, rng):
    return [
        Part("cylinder", (0, -0.08, 0.2), (w / 2 - 0.02, 0.2), c),
        Part("ellipsoid", (0, -0.1, 0.42), (w / 2, d / 2 - 0.12, 0.05), _shade(c, 0.95)),
        _box(0, d / 2 - 0.1, 0.4 + (h - 0.4) / 2, w / 2, 0.1, (h - 0.4) / 2, c),
    ]


def _tv(w, d, h, c, rng):
    return [
        _box(0, 0, 0.01, 0.15, 0.08, 0.01, c),
        _box(0, 0, 0.06, 0.03, 0.02, 0.05, c),
        _box(0, 0, 0.1 + (h - 0.1) / 2, w / 2, d / 2, (h - 0.1) / 2, c),
        _box(
            0,
            -d / 2 - 0.002,
            0.1 + (h - 0.1) / 2,
            w / 2 - 0.03,
            0.002,
            (h - 0.1) / 2 - 0.03,
            (0.05, 0.07, 0.12, 1),
        ),
    ]


def _laptop(w, d, h, c, rng):
    tilt = 0.35
    return [
        _box(0, 0, 0.01, w / 2, d / 2, 0.01, c),
        _box(
            0,
            d / 2 - 0.01 + np.sin(tilt) * d / 2,
            0.02 + np.cos(tilt) * d / 2,
            w / 2,
            0.008,
            d / 2,
            _shade(c, 0.8),
            (-tilt, 0.0, 0.0),
        ),
    ]


def _keyboard(w, d, h, c, rng):
    return [
        _box(0, 0, h / 2, w / 2, d / 2, h / 2, c),
        _box(0, 0, h + 0.002, w / 2 - 0.02, d / 2 - 0.02, 0.002, _shade(c, 1.3)),
    ]


def _microwave(w, d, h, c, rng):
    return [
        _box(0, 0, h / 2, w / 2, d / 2, h / 2, c),
        _box(-0.06, -d / 2 - 0.004, h / 2, w / 2 - 0.14, 0.004, h / 2 - 0.04, (0.1, 0.1, 0.1, 1)),
    ]


def _toaster(w, d, h, c, rng):
    return [
        _box(0, 0, h / 2, w / 2, d / 2, h / 2, c),
        _box(-w / 6, 0, h, w / 8, d / 2 - 0.03, 0.003, (0.1, 0.1, 0.1, 1)),
        _box(w / 6, 0, h, w / 8, d / 2 - 0.03, 0.003, (0.1, 0.1, 0.1, 1)),
    ]


def _bottle(w, d, h, c, rng):
    r = w / 2
    return [
        Part("cylinder", (0, 0, h * 0.35), (r, h * 0.35), c),
        Part("cylinder", (0, 0, h * 0.8), (r * 0.4, h * 0.15), _shade(c, 0.8)),
        Part("sphere", (0, 0, h * 0.7), (r * 0.85,), c),
    ]


def _cup(w, d, h, c, rng):
    return [
        Part("cylinder", (0, 0, h / 2), (w / 2, h / 2), c),
        Part("capsule", (w / 2 + 0.01, 0, h / 2), (0.008, h / 4), c),
    ]


def _wine_glass(w, d, h, c, rng):
    return [
        Part("cylinder", (0, 0, 0.005), (w / 2 - 0.005, 0.005), c),
        Part("cylinder", (0, 0, h * 0.3), (0.006, h * 0.3), c),
        Part("ellipsoid", (0, 0, h * 0.75), (w / 2, w / 2, h * 0.25), c),
    ]


def _bowl(w, d, h, c, rng):
    return [
        Part("ellipsoid", (0, 0, h / 2), (w / 2, d / 2, h / 2), c),
        Part("cylinder", (0, 0, h * 0.95), (w / 2 - 0.015, 0.004), _shade(c, 0.7)),
    ]


def _book(w, d, h, c, rng):
    """A small stack of books of varied colours (the instance colour is the top one)."""
    parts, z = [], 0.0
    n = max(1, int(round(h / 0.04)))
    for i in range(n):
        t = h / n
        cc = c if i == n - 1 else _shade(c, 0.6 + 0.15 * (i % 3))
        parts.append(_box(0.01 * (i % 2), 0, z + t / 2, w / 2, d / 2, t / 2 * 0.95, cc))
        z += t
    return parts


def _vase(w, d, h, c, rng):
    return [
        Part("ellipsoid", (0, 0, h * 0.35), (w / 2, d / 2, h * 0.35), c),
        Part("cylinder", (0, 0, h * 0.8), (w / 4, h * 0.2), c),
    ]


def _teddy(w, d, h, c, rng):
    r = w / 2
    return [
        Part("ellipsoid", (0, 0, h * 0.32), (r, d / 2, h * 0.32), c),
        Part("sphere", (0, 0, h * 0.78), (r * 0.62,), c),
        Part("sphere", (-r * 0.45, 0, h * 0.98), (r * 0.22,), _shade(c, 0.8)),
        Part("sphere", (r * 0.45, 0, h * 0.98), (r * 0.22,), _shade(c, 0.8)),
    ]


def _clock(w, d, h, c, rng):
    return [
        Part("cylinder", (0, 0, h / 2), (w / 2, d / 2), c, (np.pi / 2, 0.0, 0.0)),
        Part(
            "cylinder",
            (0, -d / 2 - 0.002, h / 2),
            (w / 2 - 0.02, 0.003),
            (0.95, 0.95, 0.92, 1),
            (np.pi / 2, 0.0, 0.0),
        ),
        _box(0, -d / 2 - 0.008, h / 2 + w / 8, 0.006, 0.003, w / 8, (0.05, 0.05, 0.05, 1)),
    ]


def _plant(w, d, h, c, rng):
    pot_h = 0.25 + 0.1 * rng.random()
    pot = (0.55, 0.3, 0.2, 1.0) if rng.random() < 0.6 else (0.85, 0.85, 0.82, 1.0)
    fol = h - pot_h
    return [
        Part("cylinder", (0, 0, pot_h / 2), (w * 0.3, pot_h / 2), pot),
        Part("ellipsoid", (0, 0, pot_h + fol / 2), (w / 2, d / 2, fol / 2), c),
        Part(
            "ellipsoid",
            (w * 0.12, -d * 0.1, pot_h + fol * 0.75),
            (w * 0.3, d * 0.3, fol * 0.3),
            _shade(c, 1.2),
        ),
    ]


def _bench(w, d, h, c, rng):
    return [_box(0, 0, h - 0.025, w / 2, d / 2, 0.025, c)] + _legs(
        w, d, h - 0.05, 0.025, _shade(c, 0.7)
    )


def _suitcase(w, d, h, c, rng):
    return [
        _box(0, 0, 0.03 + (h - 0.03) / 2, w / 2, d / 2, (h - 0.03) / 2, c),
        Part(
            "capsule",
            (0, 0, h + 0.03),
            (0.012, w / 5),
            (0.15, 0.15, 0.15, 1),
            (0.0, np.pi / 2, 0.0),
        ),
        Part("sphere", (-w / 2 + 0.04, 0, 0.02), (0.02,), (0.1, 0.1, 0.1, 1)),
        Part("sphere", (w / 2 - 0.04, 0, 0.02), (0.02,), (0.1, 0.1, 0.1, 1)),
    ]


def _backpack(w, d, h, c, rng):
    return [
        Part("ellipsoid", (0, 0, h / 2), (w / 2, d / 2, h / 2), c),
        _box(0, -d / 2 + 0.03, h * 0.35, w / 2 - 0.04, 0.04, h * 0.15, _shade(c, 0.8)),
    ]


def _umbrella(w, d, h, c, rng):
    return [
        Part("cylinder", (0, 0, h * 0.45), (0.012, h * 0.45), (0.2, 0.2, 0.2, 1)),
        Part("ellipsoid", (0, 0, h * 0.55), (w / 2, d / 2, h * 0.3), c),
        Part(
            "capsule", (0.03, 0, h * 0.95), (0.012, 0.04), (0.2, 0.2, 0.2, 1), (0.0, np.pi / 2, 0.0)
        ),
    ]


BUILDERS: dict[str, Builder] = {
    "bench": _bench,
    "backpack": _backpack,
    "umbrella": _umbrella,
    "suitcase": _suitcase,
    "bottle": _bottle,
    "wine glass": _wine_glass,
    "cup": _cup,
    "bowl": _bowl,
    "chair": _chair,
    "couch": _couch,
    "potted plant": _plant,
    "bed": _bed,
    "dining table": _table,
    "toilet": _toilet,
    "tv": _tv,
    "laptop": _laptop,
    "keyboard": _keyboard,
    "microwave": _microwave,
    "oven": _oven,
    "toaster": _toaster,
    "sink": _sink,
    "refrigerator": _refrigerator,
    "book": _book,
    "clock": _clock,
    "vase": _vase,
    "teddy bear": _teddy,
    "counter": _cabinet,
    "desk": _desk,
    "nightstand": _cabinet,
    "tv stand": _cabinet,
}
assert set(BUILDERS) == set(CATEGORIES), set(BUILDERS) ^ set(CATEGORIES)
