"""Feature caching rate: ``tsgm.data.features.cache_features`` on a real collection, and what
it projects for a 6,000-episode one (the issue-15 target: <= 10 min on 2 cores).

    .venv/bin/python benchmarks/feature_cache.py --data outputs/issue15/data \
        [--image-checkpoint image_encoder.pt [--object-checkpoint object_encoder.pt]] \
        [--width 16 32] [--separate] [--max-shards 12] [--chunk 32]

Encoders: the checkpoints given (as ``tsgm-train`` would load them), or untrained ones of the
same architecture (their weights do not change the cost): a shared backbone per ``--width``,
and with ``--separate`` the two width-64 ResNet18 encoders the presets used before. Each is
cached into a fresh temporary directory from the first ``--max-shards`` shards of the
collection (whole shards; the cost is linear in frames). Reported per encoder: frames/s of
the whole call (shard reads and checks, encoding, HDF5 writes, the goal features), the share of
time in the encoders alone (timed separately on the same frames), and the projected wall time
for 6,000 episodes of this collection's mean length.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def encoders_for(args: argparse.Namespace):
    from tsgm.models.agent import GraphEncoders
    from tsgm.models.encoders import ImageEncoder, ObjectEncoder, SharedEncoder

    out = []
    if args.image_checkpoint:
        out.append((f"checkpoint {Path(args.image_checkpoint).name}",
                    GraphEncoders.from_paths(args.image_checkpoint, args.object_checkpoint)))
        return out
    for w in args.width:
        torch.manual_seed(0)
        out.append((f"shared w{w} (untrained)",
                    GraphEncoders(None, None, {"shared": {"config": {"width": w}}, "objects": True},
                                  shared=SharedEncoder(width=w))))
    if args.separate:
        out.append(("separate ResNet18 x 2 (untrained)",
                    GraphEncoders(ImageEncoder(width=64, use_depth=True), ObjectEncoder(width=64),
                                  {"image": {"w": 64}, "object": {"w": 64}})))
    return out


def main() -> None:
    from tsgm.data.features import cache_features
    from tsgm.data.shards import open_shards

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--image-checkpoint", default=None)
    p.add_argument("--object-checkpoint", default=None)
    p.add_argument("--width", type=int, nargs="+", default=[16])
    p.add_argument("--separate", action="store_true")
    p.add_argument("--max-shards", type=int, default=12)
    p.add_argument("--chunk", type=int, default=32)
    args = p.parse_args()

    _, shards, _ = open_shards(args.data, verify="none")
    steps = sum(s.num_steps for s in shards)
    episodes = sum(s.num_episodes for s in shards)
    mean_len = steps / episodes
    for s in shards:
        s.close()
    tmp = Path(tempfile.mkdtemp(prefix="feature_cache_"))
    try:
        sub = tmp / "data"
        sub.mkdir()
        # a collection of the first shards: the manifest and the shard files, copied as is
        from tsgm.data.shards import read_manifest, write_manifest

        manifest = read_manifest(args.data)
        names = sorted(manifest.shards)[: args.max_shards]
        for n in names:
            shutil.copy2(args.data / n, sub / n)
        write_manifest(sub, replace(manifest, plan=names,
                                    shards={n: manifest.shards[n] for n in names}))
        _, sel, _ = open_shards(sub, verify="none")
        frames = sum(s.num_steps for s in sel)
        sample = {k: torch.from_numpy(np.asarray(sel[0].read("steps", k, slice(0, args.chunk))))
                  for k in ("rgb", "depth", "det_boxes", "det_mask")}
        for s in sel:
            s.close()
        print(f"{args.data}: {episodes} episodes, {steps} steps (mean {mean_len:.1f} steps an "
              f"episode); timing on {len(names)} shards = {frames} frames; torch "
              f"{torch.get_num_threads()} threads, chunk {args.chunk}")
        print("| encoders | frames/s | encoder share | ms per frame | projected, 6,000 "
              "episodes |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for name, ge in encoders_for(args):
            if not bool(ge.fitted):
                raise SystemExit("descriptor encoders are not the subject here")
            t0 = time.perf_counter()
            cache_features(sub, ge, chunk=args.chunk, progress=False, verify="none")
            dt = time.perf_counter() - t0
            shutil.rmtree(sub / "features")
            reps = max(1, frames // args.chunk)
            t1 = time.perf_counter()
            for _ in range(reps):
                ge.encode_frames(sample["rgb"], sample["depth"].float(),
                                 sample["det_boxes"].float(), sample["det_mask"].bool())
            enc = (time.perf_counter() - t1) / (reps * args.chunk) * frames
            rate = frames / dt
            proj = 6000 * mean_len / rate
            print(f"| {name} | {rate:.0f} | {enc / dt:.0%} | {1000 / rate:.2f} | "
                  f"{proj / 60:.1f} min |", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
