"""Figures of perceptual aliasing (issue 17): two look-alike rooms side by side.

:func:`look_alike_pair` finds two rooms of one type on the same side of an aliased house's
corridor (the shells are the same there, so the same pose relative to each room sees the same
shell); :func:`save_look_alike_figure` renders the panorama at that pose in each, once with the
rooms' objects removed and once with them and their detections boxed: without objects the two
are the same picture, with them they are told apart.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from tsgm.sim.catalog import COCO_ID_TO_NAME  # noqa: E402
from tsgm.sim.house import House, Room  # noqa: E402
from tsgm.viz.topdown import category_color  # noqa: E402

__all__ = ["look_alike_pair", "room_pose", "save_look_alike_figure"]


def look_alike_pair(house: House) -> tuple[Room, Room] | None:
    """The first two rooms of one type on the same side of the corridor (same shell, same
    orientation), or None (e.g. a free-plan house)."""
    rooms = [r for r in house.rooms if r.type != "corridor"]
    for i, a in enumerate(rooms):
        for b in rooms[i + 1:]:
            if a.type == b.type and a.y0 == b.y0:
                return a, b
    return None


def room_pose(room: Room) -> tuple[float, float, float]:
    """The room's centre, facing +x (rooms above the corridor: -x, as they are the ones below
    turned by 180 degrees)."""
    return (*room.center, math.pi if room.y0 > 0.0 else 0.0)


def _observe(house: House, pose_a: tuple[float, float, float],
             pose_b: tuple[float, float, float], env_kwargs: dict[str, Any]) -> dict:
    """One env reset whose start is ``pose_a`` and goal ``pose_b``: both panoramas with their
    detections."""
    from tsgm.env.episodes import Episode
    from tsgm.env.nav_env import ImageGoalNavEnv

    ep = Episode("look-alike", house.seed, pose_a[:2], pose_a[2], pose_b[:2], pose_b[2], 0.0,
                 0.0, "easy", "straight")
    env = ImageGoalNavEnv(houses=[house], house_seed=house.seed, **env_kwargs)
    try:
        obs, _ = env.reset(options={"episode": ep})
    finally:
        env.close()
    return obs


def _panel(ax: plt.Axes, obs: dict, prefix: str, boxes: bool, title: str) -> None:
    ax.imshow(obs[f"{prefix}rgb"])
    if boxes:
        for box, cat, ok in zip(obs[f"{prefix}det_boxes"], obs[f"{prefix}det_categories"],
                                obs[f"{prefix}det_mask"], strict=True):
            if not ok:
                continue
            name = COCO_ID_TO_NAME.get(int(cat), str(int(cat)))
            x0, y0, x1, y1 = (float(v) for v in box)
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.0,
                                   edgecolor=category_color(name)))
            ax.text(x0, y0, name, fontsize=5, color="white", va="bottom",
                    bbox={"facecolor": category_color(name), "pad": 0.5, "lw": 0})
    ax.set_title(title, fontsize=8)
    ax.set_axis_off()


def save_look_alike_figure(path: str | Path, house: House,
                           env_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """The 2 x 2 figure of :func:`look_alike_pair`'s rooms (rows: bare shells, with objects and
    detections) at ``path``; returns the rooms, poses and the mean absolute RGB difference
    (of 255) between the two panoramas of each row. ValueError when the house has no pair."""
    pair = look_alike_pair(house)
    if pair is None:
        raise ValueError(f"house {house.seed} (aliasing={house.aliasing!r}) has no two rooms "
                         "of one type on the same side of a corridor: build it with "
                         "generate_house(seed, aliasing='rooms' or 'high')")
    a, b = pair
    pa, pb = room_pose(a), room_pose(b)
    kw = dict(env_kwargs or {})
    bare = _observe(dataclasses.replace(house, objects=(), _cache={}), pa, pb, kw)
    full = _observe(house, pa, pb, kw)
    diff = {name: float(np.abs(o["rgb"].astype(float) - o["goal_rgb"].astype(float)).mean())
            for name, o in (("bare", bare), ("objects", full))}
    fig, axes = plt.subplots(2, 2, figsize=(12, 3.2))
    for row, (obs, boxes, what) in enumerate(((bare, False, "shell only"),
                                              (full, True, "with objects"))):
        for col, (prefix, room) in enumerate((("", a), ("goal_", b))):
            _panel(axes[row, col], obs, prefix, boxes,
                   f"room {room.index} ({room.type}), {what}"
                   + (f": mean |RGB diff| {diff['bare' if not boxes else 'objects']:.1f}"
                      if col == 1 else ""))
    fig.suptitle(f"house {house.seed}, aliasing={house.aliasing}: the same pose in two "
                 "look-alike rooms", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return {"rooms": [a.index, b.index], "type": a.type, "poses": [list(pa), list(pb)],
            "mean_abs_rgb_difference": diff, "figure": str(path)}
