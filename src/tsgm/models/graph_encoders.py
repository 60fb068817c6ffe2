"""The graph builder's frozen encoders outside an agent: the panorama descriptor's fit, in one
place, from each stage's source of panoramas, and the pretrained encoders as two callables.

:class:`~tsgm.models.descriptors.PanoramaDescriptor` (the training-free image encoder) centres
its spectrum on a mean fitted on training panoramas, never on the evaluated houses. Where the
panoramas come from depends on what a stage has at hand:

- :func:`fit_on_shards` — tsgm-train: ``frames`` panoramas drawn (seeded) from the training
  shards, none from the validation houses;
- :func:`fit_on_env_walks` — tsgm-finetune from scratch: random-action panoramas of the
  training envs;
- :func:`fit_on_training_poses` — tsgm-draw-graph and the localisation experiment (no data, no
  envs): random navigable poses of the first training houses, rendered.

:func:`graph_encoders` builds the (image, object) encoder pair of those two stages' configs;
:func:`graph_encoders_from_checkpoints` gives the pretrained encoders as two callables.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from tsgm.models.agent import GraphEncoders
from tsgm.models.descriptors import ObjectDescriptor, PanoramaDescriptor

__all__ = ["fit_on_env_walks", "fit_on_shards", "fit_on_training_poses", "graph_encoders",
           "graph_encoders_from_checkpoints"]


def fit_on_shards(agent: Any, root: Path, frames: int, seed: int,
                  held_out: Sequence[int] = ()) -> int:
    """Fit ``agent``'s descriptor on ``frames`` panoramas drawn (seeded) from the training
    shards under ``root``, none from the validation houses ``held_out``; returns the number
    used (0 when the encoders need no fit)."""
    from tsgm.data.dataset import TrajectoryDataset

    ge = agent.graph_encoders
    if ge is None or not ge.needs_fit or bool(ge.fitted):
        return 0
    held = set(held_out)
    ds = TrajectoryDataset(root, seq_len=1, keys=("rgb", "depth"), goal_keys=(), verify="none",
                           episode_filter=lambda m: m["house_seed"] not in held)
    idx = np.random.default_rng(seed).permutation(len(ds))[:frames]
    items = [ds[int(i)] for i in np.sort(idx)]  # sorted: shard-sequential reads
    ge.fit(torch.cat([it["rgb"] for it in items]), torch.cat([it["depth"] for it in items]))
    return len(items)


def fit_on_env_walks(agent: Any, groups: Sequence[Any], frames: int, seed: int) -> int:
    """Fit ``agent``'s descriptor on random-action panoramas of the training envs (PPO from
    scratch; BC fits it on its shards instead): ``groups`` are the vector envs of the env
    groups, in lane order (the same frames for any grouping). Returns the frames used."""
    rng = np.random.default_rng(seed)
    sizes = [envs.num_envs for envs in groups]
    starts = np.cumsum([0, *sizes])
    obs = [envs.reset(seed=seed + int(s))[0] for envs, s in zip(groups, starts[:-1], strict=True)]
    rgbs, depths = [], []
    while sum(len(r) for r in rgbs) < frames:
        rgbs.append(np.concatenate([np.asarray(o["rgb"]) for o in obs]))
        depths.append(np.concatenate([np.asarray(o["depth"]) for o in obs]))
        actions = rng.integers(1, 4, size=sum(sizes))  # never STOP
        obs = [envs.step(actions[a:a + n])[0]
               for envs, a, n in zip(groups, starts[:-1], sizes, strict=True)]
    rgb = torch.as_tensor(np.concatenate(rgbs)[:frames])
    depth = torch.as_tensor(np.concatenate(depths)[:frames])
    agent.graph_encoders.fit(rgb, depth)
    return len(rgb)


def fit_on_training_poses(fit_poses: int, seed: int, houses: int = 4) -> PanoramaDescriptor:
    """A descriptor fitted on ``fit_poses`` panoramas rendered at random navigable poses of the
    first ``houses`` training houses (seeded)."""
    from tsgm.sim.simulator import Simulator
    from tsgm.sim.splits import split_seeds

    sim, rng, rgbs, depths = Simulator(), np.random.default_rng(seed), [], []
    seeds = split_seeds("train")[:houses]
    try:
        for house_seed in seeds:
            house = sim.load_house(house_seed)
            for x, y in house.navgrid.sample_navigable(rng, house.free_space,
                                                       size=max(1, fit_poses // len(seeds))):
                pano = sim.render_at(x, y, rng.uniform(-np.pi, np.pi))
                rgbs.append(pano.rgb)
                depths.append(pano.depth)
    finally:
        sim.close()
    return PanoramaDescriptor().fit(torch.as_tensor(np.stack(rgbs)),
                                    torch.as_tensor(np.stack(depths)))


def graph_encoders(encoder: str, image_checkpoint: str | None = None,
                   object_checkpoint: str | None = None, fit_poses: int = 120,
                   seed: int = 0) -> tuple[Any, Any]:
    """(image_encoder, object_encoder) callables for the graph builder: ``descriptor`` (the
    training-free pair, fitted on training poses) or ``checkpoint`` (the pretrained encoders)."""
    if encoder == "descriptor":
        return fit_on_training_poses(fit_poses, seed), ObjectDescriptor()
    if encoder == "checkpoint":
        return graph_encoders_from_checkpoints(image_checkpoint, object_checkpoint)
    raise ValueError(f"encoder={encoder!r}: choose 'descriptor' or 'checkpoint'")


def graph_encoders_from_checkpoints(
    image_checkpoint: str | Path,
    object_checkpoint: str | Path | None,
    map_location: torch.device | str = "cpu",
) -> tuple[Any, Any]:
    """Frozen encoders as the graph builder's two callables, straight from observations:

    ``image_fn(rgb uint8 (B, H, W, 3), depth float (B, H, W) m) -> (B, Di)`` and
    ``object_fn(rgb, boxes (B, K, 4) px, mask (B, K), depth=None) -> (B, K, Do)``,
    L2-normalised (zero where masked), computed without gradients in float32 on the encoders'
    device (:class:`tsgm.models.agent.GraphEncoders`: a shared-backbone checkpoint serves
    both, ``object_checkpoint`` then null or the same file; the object function needs
    ``depth`` when that encoder reads RGB-D).
    """
    ge = GraphEncoders.from_paths(str(image_checkpoint),
                                  None if object_checkpoint is None else str(object_checkpoint))
    ge.to(map_location)

    def image_fn(rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        dev = ge.device
        r = torch.as_tensor(rgb, device=dev)
        d = None if depth is None else torch.as_tensor(depth, device=dev)
        return ge.encode_images(r, d)

    def object_fn(rgb: Tensor, boxes: Tensor, mask: Tensor | None = None,
                  depth: Tensor | None = None) -> Tensor:
        dev = ge.device
        b = torch.as_tensor(boxes, device=dev).float()
        m = (torch.ones(b.shape[:2], dtype=torch.bool, device=dev) if mask is None
             else torch.as_tensor(mask, device=dev).bool())
        d = None if depth is None else torch.as_tensor(depth, device=dev)
        return ge.encode_objects(torch.as_tensor(rgb, device=dev), b, m, d)

    return image_fn, object_fn
