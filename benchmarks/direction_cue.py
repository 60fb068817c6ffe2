"""Does the goal image say where the goal is? A probe of the frozen shared trunk (issue 16).

    .venv/bin/python benchmarks/direction_cue.py --data outputs/issue15/data \
        --image-checkpoint image_encoder.pt --object-checkpoint object_encoder.pt [--windows 120]

For each step of ``--windows`` random BC windows: the trunk's feature map of the current and
of the goal panorama, averaged over rows into column descriptors (L2-normalised); the current
column most similar to any goal column is taken as "where the goal looks like it is", turned
into a 12-bin direction (the dataset's ``direction_bins`` convention: a panorama column at
pixel x looks at heading + pi - 2 pi x / W) and scored against the ``goal_direction`` and
``path_direction`` labels, beside chance (1/12) and the majority bin. A cue the policy could
pick up by matching appearance alone would score well above chance here.
"""

from __future__ import annotations

import argparse
import collections
import math

import numpy as np
import torch
import torch.nn.functional as F

from tsgm.data.dataset import DIRECTION_BINS, TrajectoryDataset
from tsgm.models.agent import GraphEncoders


def column_descriptors(shared: torch.nn.Module, rgb: torch.Tensor, depth: torch.Tensor
                       ) -> torch.Tensor:
    """(N, C, w) unit column descriptors of the shared trunk's feature map."""
    return F.normalize(shared.feature_map(shared.prepare(rgb, depth)).mean(2), dim=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--image-checkpoint", required=True)
    ap.add_argument("--object-checkpoint", required=True)
    ap.add_argument("--windows", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    ge = GraphEncoders.from_paths(a.image_checkpoint, a.object_checkpoint, True)
    if ge.shared is None:
        raise SystemExit("direction_cue: needs a shared-backbone image checkpoint")
    ds = TrajectoryDataset(a.data, 32, verify="none")
    rng = np.random.default_rng(a.seed)
    stats: collections.Counter = collections.Counter()
    for i in rng.choice(len(ds), min(a.windows, len(ds)), replace=False):
        item = ds[int(i)]
        m = item["mask"].numpy()
        with torch.no_grad():
            cur = column_descriptors(ge.shared, item["rgb"][m], item["depth"][m])
            goal = column_descriptors(ge.shared, item["goal_rgb"][None],
                                      item["goal_depth"][None])[0]
        w = cur.shape[-1]
        best = torch.einsum("ncw,cv->nwv", cur, goal).max(2).values.argmax(1).numpy()
        rel = math.pi - 2 * math.pi * (best + 0.5) / w
        pred = np.mod(np.rint(rel / (2 * math.pi / DIRECTION_BINS)).astype(int), DIRECTION_BINS)
        for key in ("goal_direction", "path_direction"):
            lab = item[key].numpy()[m]
            ok = lab >= 0
            stats[f"{key}/n"] += int(ok.sum())
            stats[f"{key}/hit"] += int((pred[ok] == lab[ok]).sum())
            for b in lab[ok]:
                stats[f"{key}/bin{b}"] += 1
    print("| label | column-match accuracy | chance | majority bin | steps |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for key in ("goal_direction", "path_direction"):
        n = stats[f"{key}/n"]
        majority = max(stats[f"{key}/bin{b}"] for b in range(DIRECTION_BINS)) / n
        print(f"| {key} | {stats[f'{key}/hit'] / n:.3f} | {1 / DIRECTION_BINS:.3f} | "
              f"{majority:.3f} | {n} |")


if __name__ == "__main__":
    main()
