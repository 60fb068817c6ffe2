"""Graph visualisation along an oracle episode (issue 3): PNG + GIF + metrics."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from stages import run_stage


def test_draw_graph_writes_png_gif_and_metrics(tmp_path):
    out = tmp_path / "g"
    res = run_stage(
        "draw_graph",
        ["preset=smoke", "gif=true", "gif_every=4", "episode_index=12", f"hydra.run.dir={out}"],
        tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["oracle_success"] and m["steps"] > 5
    assert m["image_nodes"] >= 2 and m["object_nodes"] >= 1
    assert m["image_edges"] >= m["image_nodes"] - 1  # every new node links to the last one
    # along an oracle walk the current node is nearly always the closest one (measured 1.0
    # here; docs/evaluation.md: 98.7-99.5 % on test_mini); a current node that lags or never
    # moves scores far less with 8 nodes over 25 steps
    assert m["localization_accuracy"] >= 0.9
    png = np.asarray(Image.open(out / "graph.png").convert("RGB")).astype(int)
    # blue image-node circles and pink object-node triangles are on the map
    blue = (
        (abs(png[..., 0] - 0x2A) < 12)
        & (abs(png[..., 1] - 0x6F) < 12)
        & (abs(png[..., 2] - 0xDB) < 12)
    )
    pink = (
        (abs(png[..., 0] - 0xF0) < 12)
        & (abs(png[..., 1] - 0x6E) < 12)
        & (abs(png[..., 2] - 0xAA) < 12)
    )
    assert blue.sum() > 50 and pink.sum() > 20
    gif = Image.open(out / "graph.gif")
    assert gif.n_frames >= 3  # the graph grows frame by frame


def test_draw_graph_of_the_image_only_graph_has_no_object_nodes(tmp_path):
    out = tmp_path / "vgm"
    res = run_stage("draw_graph", ["preset=smoke", "gif=false", "episode_index=12",
                                   "memory.objects=false", f"hydra.run.dir={out}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["object_nodes"] == 0 and m["image_nodes"] >= 2 and m["oracle_success"]
