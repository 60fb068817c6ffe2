"""Top-down maps of a house: rooms, walls, objects coloured by category, an episode's start and
goal, a path coloured by time, and (optionally) a graph memory drawn as in the paper's figures:
image nodes as blue circles, object nodes as pink triangles, edges between them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from tsgm.sim.catalog import CATEGORIES  # noqa: E402
from tsgm.sim.house import House, _rect_corners  # noqa: E402

ROOM_COLORS = {
    "kitchen": "#f6e7c8",
    "bathroom": "#d6ecf3",
    "bedroom": "#e8dcf0",
    "living room": "#e4f0d8",
    "dining room": "#f3dcd4",
    "office": "#e6e6e6",
    "corridor": "#f4f1ea",
}


def category_color(name: str) -> tuple[float, float, float, float]:
    """A fixed colour per category (by COCO id; structural furniture is grey)."""
    cat = CATEGORIES[name]
    if cat.coco_id == 0:
        return (0.55, 0.55, 0.55, 1.0)
    cmap = plt.get_cmap("tab20")
    return cmap((cat.coco_id * 7) % 20)


def draw_house(ax: plt.Axes, house: House, labels: bool = False, legend: bool = True) -> None:
    for room in house.rooms:
        ax.add_patch(
            Rectangle(
                (room.x0, room.y0),
                room.x1 - room.x0,
                room.y1 - room.y0,
                facecolor=ROOM_COLORS.get(room.type, "white"),
                edgecolor="none",
            )
        )
        ax.text(*room.center, room.type, ha="center", va="center", fontsize=7, alpha=0.45)
    for wall in house.walls:
        if not wall.obstacle:
            continue
        (cx, cy, _), (hx, hy, _) = wall.center, wall.half
        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="#333333", lw=0))
    seen = {}
    for obj in sorted(house.objects, key=lambda o: o.support != 0):
        corners = _rect_corners(obj.position[0], obj.position[1], *obj.half_extent, obj.yaw)
        color = category_color(obj.category)
        patch = Polygon(
            corners,
            closed=True,
            facecolor=color,
            edgecolor="black",
            lw=0.3,
            label=obj.category if obj.category not in seen and obj.coco_id else None,
        )
        ax.add_patch(patch)
        seen[obj.category] = True
        if labels and obj.coco_id:
            ax.text(obj.position[0], obj.position[1], obj.category, fontsize=4, ha="center")
    ax.set_xlim(-0.3, house.width + 0.3)
    ax.set_ylim(-0.3, house.height + 0.3)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if legend:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=6, frameon=False)


def draw_path(ax: plt.Axes, positions: np.ndarray, cmap: str = "viridis", lw: float = 2.0) -> None:
    """The agent path, coloured from dark (start) to bright (end)."""
    pts = np.asarray(positions, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return
    segs = np.stack([pts[:-1], pts[1:]], axis=1)
    lc = LineCollection(segs, cmap=cmap, linewidths=lw, zorder=5)
    lc.set_array(np.linspace(0.0, 1.0, len(segs)))
    ax.add_collection(lc)


def draw_start_goal(
    ax: plt.Axes, start: Sequence[float], start_heading: float, goal: Sequence[float]
) -> None:
    ax.annotate(
        "",
        xy=(start[0] + 0.45 * math.cos(start_heading), start[1] + 0.45 * math.sin(start_heading)),
        xytext=(start[0], start[1]),
        arrowprops=dict(arrowstyle="-|>", color="#1f4fd8", lw=2.0),
        zorder=7,
    )
    # a flag: pole + pennant
    gx, gy = goal
    ax.plot([gx, gx], [gy, gy + 0.5], color="black", lw=1.2, zorder=7)
    ax.add_patch(
        Polygon(
            [(gx, gy + 0.5), (gx + 0.35, gy + 0.4), (gx, gy + 0.3)],
            closed=True,
            color="#e0201b",
            zorder=7,
        )
    )


def draw_graph(
    ax: plt.Axes,
    image_positions: np.ndarray,
    object_positions: np.ndarray,
    image_edges: Sequence[tuple[int, int]] = (),
    image_object_edges: Sequence[tuple[int, int]] = (),
    current: int | None = None,
) -> None:
    """Image nodes as blue circles, object nodes as pink triangles (the paper's figures)."""
    ip = np.asarray(image_positions, dtype=float).reshape(-1, 2)
    op = np.asarray(object_positions, dtype=float).reshape(-1, 2)
    for a, b in image_edges:
        ax.plot(*zip(ip[a], ip[b], strict=True), color="#2a6fdb", lw=1.0, zorder=8)
    for i, k in image_object_edges:
        ax.plot(*zip(ip[i], op[k], strict=True), color="#e58fb5", lw=0.6, alpha=0.7, zorder=8)
    if len(op):
        ax.scatter(
            op[:, 0],
            op[:, 1],
            marker="^",
            s=28,
            color="#f06eaa",
            edgecolor="black",
            lw=0.4,
            zorder=9,
        )
    if len(ip):
        ax.scatter(
            ip[:, 0],
            ip[:, 1],
            marker="o",
            s=34,
            color="#2a6fdb",
            edgecolor="white",
            lw=0.6,
            zorder=10,
        )
        if current is not None:
            ax.scatter(
                *ip[current],
                marker="o",
                s=80,
                facecolor="none",
                edgecolor="#19c37d",
                lw=2.0,
                zorder=11,
            )


def save_topdown(
    path: str | Path,
    house: House,
    positions: np.ndarray | None = None,
    start: Sequence[float] | None = None,
    start_heading: float = 0.0,
    goal: Sequence[float] | None = None,
    title: str | None = None,
    dpi: int = 150,
) -> Path:
    """One PNG: the house, and optionally an episode's start/goal and a path."""
    fig, ax = plt.subplots(figsize=(6.5, 6.5 * house.height / max(house.width, 1) * 0.85 + 0.5))
    draw_house(ax, house)
    if positions is not None:
        draw_path(ax, positions)
    if start is not None and goal is not None:
        draw_start_goal(ax, start, start_heading, goal)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def save_panorama_strip(
    path: str | Path, rgb: np.ndarray, depth: np.ndarray, max_depth: float = 10.0, scale: int = 3
) -> Path:
    """RGB over depth (metres, colour-mapped up to ``max_depth``) as one PNG."""
    import cv2

    d = np.clip(np.asarray(depth, dtype=np.float32) / max_depth, 0.0, 1.0)
    d = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
    img = np.concatenate([np.asarray(rgb, dtype=np.uint8), d], axis=0)
    img = cv2.resize(
        img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img[..., ::-1])
    return path
