"""Procedural houses: determinism, plan constraints, semantics, reachability, splits."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from tsgm.sim.catalog import CATEGORIES, DETECTABLE_CATEGORIES
from tsgm.sim.house import generate_house
from tsgm.sim.mjcf import CameraRig, house_to_mjcf
from tsgm.sim.splits import SPLITS, split_of, split_seeds

SEEDS = list(range(1000, 1030))


@pytest.fixture(scope="module")
def houses():
    return [generate_house(s) for s in SEEDS]


def test_same_seed_gives_byte_identical_mjcf():
    a, b = generate_house(1234), generate_house(1234)
    assert a == b
    assert house_to_mjcf(a) == house_to_mjcf(b)
    assert house_to_mjcf(a) != house_to_mjcf(generate_house(1235))


def test_floor_plan_rooms_tile_the_house_and_doors_sit_in_shared_walls(houses):
    eps = 1e-9
    for h in houses:
        rooms = h.rooms
        assert [r.index for r in rooms] == list(range(len(rooms)))
        for r in rooms:  # inside the house rectangle, non-degenerate
            assert -eps <= r.x0 < r.x1 <= h.width + eps and -eps <= r.y0 < r.y1 <= h.height + eps
        for i, a in enumerate(rooms):  # no two rooms overlap (touching edges is fine)
            for b in rooms[i + 1:]:
                dx = min(a.x1, b.x1) - max(a.x0, b.x0)
                dy = min(a.y1, b.y1) - max(a.y0, b.y0)
                assert dx <= eps or dy <= eps, (h.seed, a, b)
        # inside + disjoint + equal total area: the rooms tile the rectangle exactly
        area = sum(r.area for r in rooms)
        assert area == pytest.approx(h.width * h.height)
        assert h.doors
        for d in h.doors:
            a, b = (rooms[k] for k in d.rooms)
            assert a.index != b.index
            cx, cy = d.center
            if d.horizontal:  # a wall along x: one room's top is the other's bottom
                assert cy == pytest.approx(a.y1) and cy == pytest.approx(b.y0) or (
                    cy == pytest.approx(a.y0) and cy == pytest.approx(b.y1)), (h.seed, d)
                lo, hi, c = max(a.x0, b.x0), min(a.x1, b.x1), cx
            else:
                assert cx == pytest.approx(a.x1) and cx == pytest.approx(b.x0) or (
                    cx == pytest.approx(a.x0) and cx == pytest.approx(b.x1)), (h.seed, d)
                lo, hi, c = max(a.y0, b.y0), min(a.y1, b.y1), cy
            # the opening lies within the shared stretch of wall (generator: 0.2 m from its
            # ends, the centre rounded to 1 cm)
            assert lo + 0.2 - 0.006 <= c - d.width / 2 and c + d.width / 2 <= hi - 0.2 + 0.006, (
                h.seed, d, lo, hi)
    # the seeds actually spread over the generator's size range
    widths, heights = [h.width for h in houses], [h.height for h in houses]
    assert min(widths) < 8.0 and max(widths) > 12.0
    assert min(heights) < 7.5 and max(heights) > 10.5
    assert min(len(h.rooms) for h in houses) < max(len(h.rooms) for h in houses)
    assert max(len(h.rooms) for h in houses) >= 7


def test_room_types_and_their_objects(houses):
    types = Counter(r.type for h in houses for r in h.rooms)
    for t in ("kitchen", "bathroom", "bedroom", "living room", "dining room", "office", "corridor"):
        assert types[t] > 0, t
    # characteristic objects: a kitchen has a refrigerator, a bathroom a toilet ...
    for room_type, category in (
        ("kitchen", "refrigerator"),
        ("bathroom", "toilet"),
        ("bedroom", "bed"),
        ("living room", "couch"),
    ):
        rooms = [(h, r) for h in houses for r in h.rooms if r.type == room_type]
        with_it = sum(
            any(o.room == r.index and o.category == category for o in h.objects) for h, r in rooms
        )
        assert with_it / len(rooms) >= 0.9, (room_type, category, with_it, len(rooms))
    # and no toilet outside a bathroom, no bed outside a bedroom
    for h in houses:
        for o in h.objects:
            if o.category == "toilet":
                assert h.rooms[o.room].type == "bathroom"
            if o.category == "bed":
                assert h.rooms[o.room].type == "bedroom"


def test_at_least_20_coco_categories_with_instance_variation(houses):
    seen = {o.category for h in houses for o in h.objects if o.coco_id > 0}
    assert len(seen) >= 20, sorted(seen)
    assert len(DETECTABLE_CATEGORIES) >= 20
    assert all(0 < CATEGORIES[c].coco_id <= 90 for c in DETECTABLE_CATEGORIES)
    chairs = [o for h in houses for o in h.objects if o.category == "chair"]
    assert len({o.parts[0].rgba for o in chairs}) > len(chairs) // 2  # own colours
    assert len({(o.half_extent, o.height) for o in chairs}) > len(chairs) // 2  # own sizes


def test_every_room_reachable(houses):
    for h in houses:
        labels = h.navgrid.component_at(np.asarray(h.door_anchors()))
        assert (labels > 0).all() and len(set(labels.tolist())) == 1, h.seed
        # every room has free space in the reachable component
        free = h.free_space
        rows, cols = free.shape
        ys = h.grid_origin[1] + (np.arange(rows) + 0.5) * h.nav_resolution
        xs = h.grid_origin[0] + (np.arange(cols) + 0.5) * h.nav_resolution
        for r in h.rooms:
            inside = (
                (ys[:, None] > r.y0) & (ys[:, None] < r.y1) & (xs[None] > r.x0) & (xs[None] < r.x1)
            )
            assert (free & inside).sum() * h.nav_resolution**2 > 0.5, (h.seed, r)


def test_same_type_rooms_repeat_materials(houses):
    repeats = 0
    for h in houses:
        by_type: dict[str, set] = {}
        for r in h.rooms:
            by_type.setdefault(r.type, set()).add((r.floor, r.wall))
        repeats += sum(
            1
            for t, looks in by_type.items()
            if sum(rr.type == t for rr in h.rooms) > 1 and len(looks) == 1
        )
    assert repeats > 0  # images alone are ambiguous: objects must tell such rooms apart


def test_splits_are_disjoint_and_sized_like_gibson():
    assert [len(SPLITS[s]) for s in ("train", "val", "test")] == [72, 14, 14]
    sets = [set(v) for v in SPLITS.values()]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert split_of(3000) == "test" and split_of(7) is None
    with pytest.raises(ValueError, match="unknown split 'tset'"):
        split_seeds("tset")


def test_bad_seed_and_rig_are_rejected():
    with pytest.raises(TypeError, match="house seed"):
        generate_house("3000")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="camera_height"):
        CameraRig(camera_height=5.0)
