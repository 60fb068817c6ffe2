"""Cost of the frozen graph encoders per panorama: backbone options side by side, and the
pretraining figures of the runs that trained them.

    .venv/bin/python benchmarks/backbones.py [--batch 2 16] [--repeats 10]
        [--runs multirun/backbones]   # add NMI / purity / tau_o / P@1 / tau_i of trained runs
        [--variants]                  # also channels_last and bf16 autocast for each option

Each option is a :class:`tsgm.models.encoders.SharedEncoder` (one trunk pass gives the image
feature and the ROI-aligned object features) by width, input scale and image stage, beside
``separate``: today's two encoders (a width-64 RGB-D ImageEncoder and the width-64 ObjectEncoder)
as the graph builder ran them. A call is ``GraphEncoders.encode_frames`` on ``B`` panoramas
with 5 detections each (the env's typical count), under ``inference_mode``, float32, after
two warm-up calls; the figure is the median of ``--repeats`` calls over ``B``: ms per panorama.

``--runs DIR`` reads the ``metrics.json`` files under DIR (a ``tsgm-pretrain-object`` /
``tsgm-pretrain-image`` multirun, e.g. the sweep in docs/pretraining.md) and prints each
trained option's NMI, purity, tau_o (object stage) and precision@1 within 1 m, tau_i (image
stage) next to its cost, matched by width and input scale. The machine is noisy: compare the
ratios of one run (the last column is the cost over ``separate``'s).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from contextlib import nullcontext
from pathlib import Path

import torch

OPTIONS = [  # (name, SharedEncoder arguments or None for the separate pair)
    ("separate (ResNet18 x 2)", None),
    ("shared w64", dict(width=64)),
    ("shared w32", dict(width=32)),
    ("shared w24", dict(width=24)),
    ("shared w16", dict(width=16)),
    ("shared w32, no image stage", dict(width=32, image_stage=False)),
    ("shared w32, input 0.5", dict(width=32, input_scale=0.5)),
    ("shared w16, input 0.5", dict(width=16, input_scale=0.5)),
]


def make_encoders(kwargs: dict | None):
    from tsgm.models.agent import GraphEncoders
    from tsgm.models.encoders import ImageEncoder, ObjectEncoder, SharedEncoder

    if kwargs is None:
        return GraphEncoders(ImageEncoder(width=64, use_depth=True), ObjectEncoder(width=64),
                             {"image": {}, "object": {}})
    return GraphEncoders(None, None, {"shared": {}, "objects": True},
                         shared=SharedEncoder(**kwargs))


def frames(batch: int):
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (batch, 64, 252, 3), dtype=torch.uint8, generator=g)
    depth = torch.rand(batch, 64, 252, generator=g) * 8
    x0 = torch.randint(0, 200, (batch, 5, 1), generator=g).float()
    y0 = torch.randint(0, 40, (batch, 5, 1), generator=g).float()
    boxes = torch.cat([x0, y0, x0 + 6 + 30 * torch.rand(batch, 5, 1, generator=g),
                       y0 + 4 + 20 * torch.rand(batch, 5, 1, generator=g)], -1)
    mask = torch.ones(batch, 5, dtype=torch.bool)
    return rgb, depth, boxes, mask


def time_call(ge, batch: int, repeats: int, variant: str) -> float:
    rgb, depth, boxes, mask = frames(batch)
    if variant == "channels_last":
        ge = ge.to(memory_format=torch.channels_last)
    ctx = (torch.autocast("cpu", dtype=torch.bfloat16) if variant == "bf16" else nullcontext())
    times = []
    with torch.inference_mode():
        for i in range(repeats + 2):
            t0 = time.perf_counter()
            with ctx:
                if variant == "bf16":  # encode_frames disables autocast: call the parts here
                    enc = ge.shared
                    if enc is None:
                        x = ge.image.prepare(rgb, depth)
                        ge.image(x)
                        ge.obj(ge.obj.prepare(rgb), boxes, mask)
                    else:
                        enc.encode(enc.prepare(rgb, depth), boxes, mask)
                else:
                    ge.encode_frames(rgb, depth, boxes, mask)
            if i >= 2:
                times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times) / batch


def trained_figures(root: Path) -> dict[tuple[int, float], dict[str, float]]:
    """(width, input_scale) -> figures of the pretraining runs under ``root``."""
    out: dict[tuple[int, float], dict[str, float]] = {}
    for f in sorted(root.rglob("metrics.json")):
        m = json.loads(f.read_text())
        model = m.get("config", {}).get("model", {})
        key = (int(model.get("width", 0)), float(model.get("input_scale", 1.0)))
        row = out.setdefault(key, {})
        if "nmi" in m:
            row.update(nmi=m["nmi"], purity=m["purity"], tau_o=m.get("tau_o", float("nan")))
        if "precision_at_1" in m:
            row.update(p1=m["precision_at_1"], tau_i=m.get("tau_i", float("nan")))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, nargs="+", default=[2, 16])
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--runs", type=Path, default=None)
    p.add_argument("--variants", action="store_true")
    args = p.parse_args()
    trained = trained_figures(args.runs) if args.runs else {}
    variants = ["fp32", "channels_last", "bf16"] if args.variants else ["fp32"]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; ms per panorama "
          f"(median of {args.repeats} calls of encode_frames, 5 detections a panorama)")
    cols = [f"B={b} {v}" for b in args.batch for v in variants]
    head = ["option", "params (M)", *cols, "x separate", "NMI", "purity", "tau_o", "P@1",
            "tau_i"]
    print("| " + " | ".join(head) + " |")
    print("| --- |" + " ---: |" * (len(head) - 1))
    base = None
    for name, kwargs in OPTIONS:
        torch.manual_seed(0)
        ge = make_encoders(kwargs)
        n = sum(t.numel() for t in ge.parameters()) / 1e6
        ms = [time_call(ge, b, args.repeats, v) for b in args.batch for v in variants]
        base = ms[0] if base is None else base
        # trained figures exist for shared options with the (default) image stage only
        trained_option = kwargs is not None and kwargs.get("image_stage", True)
        fig = trained.get((kwargs["width"], kwargs.get("input_scale", 1.0)), {}) \
            if trained_option else {}
        cells = [f"{fig[k]:.3f}" if k in fig else "" for k in ("nmi", "purity", "tau_o", "p1",
                                                               "tau_i")]
        print(f"| {name} | {n:.2f} | " + " | ".join(f"{v:.2f}" for v in ms)
              + f" | {ms[0] / base:.2f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
