"""Houses where objects matter (issue 17): the ``aliasing`` setting of the house generator.

``rooms`` / ``high`` build a corridor with identical room shells on both sides; without their
objects two same-type rooms render the same panorama at the same pose relative to the room, and
with them they differ. ``none`` is the committed sets' generator, unchanged (its episode files'
hashes are pinned in test_episodes.py)."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
import pytest
import torch

from tsgm.env.episodes import sample_episodes
from tsgm.sim.house import ALIASING, generate_house
from tsgm.sim.mjcf import house_to_mjcf
from tsgm.sim.oracle import rollout_oracle

SEEDS = range(1000, 1012)


def _shell(house, room):
    """The room's shell as seen from inside: size, materials and its door's offset along the
    wall measured from the room's left end when facing the door."""
    (door,) = [d for d in house.doors if room.index in d.rooms]
    facing_up = door.center[1] >= room.y1 - 1e-6
    along = door.center[0] - room.x0 if facing_up else room.x1 - door.center[0]
    return (round(room.x1 - room.x0, 3), round(room.y1 - room.y0, 3), room.floor, room.wall,
            round(along, 3), door.width)


@pytest.mark.parametrize("aliasing", ["rooms", "high"])
def test_repeated_plans_are_seeded_and_repeat_every_room_shell(aliasing):
    a, b = generate_house(1003, aliasing=aliasing), generate_house(1003, aliasing=aliasing)
    assert a == b and house_to_mjcf(a) == house_to_mjcf(b) and a.aliasing == aliasing
    assert house_to_mjcf(a) != house_to_mjcf(generate_house(1003))
    assert house_to_mjcf(a) != house_to_mjcf(generate_house(1004, aliasing=aliasing))
    for seed in SEEDS:
        h = generate_house(seed, aliasing=aliasing)
        rooms = [r for r in h.rooms if r.type != "corridor"]
        assert len(rooms) in (4, 6) and sum(r.type == "corridor" for r in h.rooms) == 1
        assert all(n >= 2 for n in Counter(r.type for r in rooms).values()), seed
        shells = {_shell(h, r)[:2] + _shell(h, r)[4:] for r in rooms}  # size and door
        assert len(shells) == 1, (seed, shells)
        looks = {(r.floor, r.wall) for r in rooms}
        if aliasing == "high":
            assert len(looks) == 1, seed  # indistinguishable shells
        else:  # one look per type
            by_type = {t: {(r.floor, r.wall) for r in rooms if r.type == t}
                       for t in {r.type for r in rooms}}
            assert all(len(v) == 1 for v in by_type.values()), seed
        # every door reachable, every room holds detectable objects: they are the cue
        labels = h.navgrid.component_at(np.asarray(h.door_anchors()))
        assert (labels > 0).all() and len(set(labels.tolist())) == 1, seed
        assert all(any(o.room == r.index and o.detectable for o in h.objects) for r in rooms)


def test_episodes_can_be_sampled_and_the_oracle_solves_them_in_an_aliased_house():
    h = generate_house(1001, aliasing="high")
    eps = sample_episodes(h, 3, "hard", np.random.default_rng(0))
    for e in eps:
        field = h.navgrid.geodesic_field(np.asarray(e.goal_position[:2]))
        r = rollout_oracle(h.navgrid, field, e.start_position[:2], e.start_heading)
        assert r.success, e


def test_unknown_aliasing_is_refused_naming_the_choices():
    assert ALIASING == ("none", "rooms", "high")
    with pytest.raises(ValueError, match="aliasing='hgih': choose one of none, rooms, high"):
        generate_house(1000, aliasing="hgih")
    assert generate_house(1000, aliasing="none") == generate_house(1000)


def _same_pose_in(room, house):
    """The centre of ``room``, facing along the corridor in the room's own frame (rooms above
    the corridor are the ones below turned by 180 degrees)."""
    above = room.y0 > 0.0
    return (*room.center, math.pi if above else 0.0)


def test_look_alike_rooms_render_alike_without_objects_and_apart_with_them():
    """House 1000 at aliasing=high: rooms 0 and 1 are both bathrooms, side by side below the
    corridor. At the same pose in each, the bare shells' panoramas are the same picture (the
    heading-invariant descriptor's cosine >= 0.99, mean pixel difference < 1 of 255); with
    their objects the descriptors fall below 0.95."""
    from tsgm.models.descriptors import PanoramaDescriptor
    from tsgm.sim.simulator import Simulator

    h = generate_house(1000, aliasing="high")
    a, b = h.rooms[0], h.rooms[1]
    assert a.type == b.type and a.y0 == b.y0 == 0.0
    sim = Simulator()
    rng = np.random.default_rng(0)
    free = np.argwhere(h.free_space)
    try:
        got = {}
        for name, house in (("bare", dataclasses.replace(h, objects=(), _cache={})),
                            ("objects", h)):
            sim.add_house(house)
            sim.load_house(house.seed)
            fit = []
            for r, c in free[rng.integers(len(free), size=16)]:
                x = h.grid_origin[0] + (c + 0.5) * h.nav_resolution
                y = h.grid_origin[1] + (r + 0.5) * h.nav_resolution
                fit.append(sim.render_at(x, y, float(rng.uniform(-math.pi, math.pi))))
            desc = PanoramaDescriptor().fit(torch.as_tensor(np.stack([p.rgb for p in fit])),
                                            torch.as_tensor(np.stack([p.depth for p in fit])))
            pa = sim.render_at(*_same_pose_in(a, h))
            pb = sim.render_at(*_same_pose_in(b, h))
            f = desc(torch.as_tensor(np.stack([pa.rgb, pb.rgb])),
                     torch.as_tensor(np.stack([pa.depth, pb.depth])))
            pixels = np.abs(pa.rgb.astype(float) - pb.rgb.astype(float)).mean()
            got[name] = (float(f[0] @ f[1]), pixels)
    finally:
        sim.close()
    assert got["bare"][0] >= 0.99 and got["bare"][1] < 1.0, got
    assert got["objects"][0] < 0.95 and got["objects"][1] > 3.0, got


def test_the_env_plays_an_aliased_house_passed_by_hand():
    from tsgm.env.nav_env import ImageGoalNavEnv

    h = generate_house(1002, aliasing="rooms")
    env = ImageGoalNavEnv(houses=[h], house_seed=h.seed, difficulty="easy")
    try:
        obs, info = env.reset(seed=0)
        assert info["house_seed"] == 1002 and obs["rgb"].ndim == 3
        assert env.unwrapped.sim.house is h  # the hand-passed house, not the free plan's 1002
        obs, *_ = env.step(1)
    finally:
        env.close()


def test_the_env_builds_an_alias_sets_houses_with_its_setting():
    from tsgm.env.nav_env import ImageGoalNavEnv

    env = ImageGoalNavEnv(split="val_alias", episode_indices=[0])
    try:
        _, info = env.reset(seed=0)
        assert env.sim.house.aliasing == "high" and env.sim.house.seed == info["house_seed"]
    finally:
        env.close()
    with pytest.raises(ValueError, match="aliasing='none', but episode set 'val_alias'"):
        ImageGoalNavEnv(split="val_alias", aliasing="none")
    with pytest.raises(ValueError, match="aliasing='hi': choose one of"):
        ImageGoalNavEnv(house_seed=1000, aliasing="hi")
