"""Time one GraphBuilder.update step versus graph size (both backends), against the bare matmul.

Run by hand:  .venv/bin/python benchmarks/graph_update.py  [--quick] [--threads T] [--new-rate R]
                                                            [--ops]

For each N (image nodes; M = 5 N object nodes) and B (envs) the graph is pre-filled to 95% of
capacity with synthetic nodes (chain + loop closures, 12 objects per node, shared with the
neighbouring nodes). Then ``update`` runs on a stream where a fraction ``--new-rate`` (0.5) of
the envs sees a new place (a new node with 12 detections, matched against O_l) and the others
revisit a stored place (a noisy copy of a node's feature and objects, so the CO test runs and
they localise). The pre-filled graph is restored (untimed) whenever an env's graph would fill
up, so every timed step does the full work. Both backends (``torch``: batched aten ops;
``native``: one C call, see tsgm/memory/native) step through the same stream, alternating step by
step so that both see the same machine load; their events are compared at every step. Reported:
the median wall time per update step of each, the median of the bare similarity search
``(B, 1, Di) @ (B, Di, N)`` on the same tensors (the limit of any implementation), and the
ratios. Medians, because the machine is noisy; compare ratios within one run. ``--ops`` also
counts the aten ops one update dispatches (views included): the fixed cost of a torch step is
mostly their per-op overhead.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

try:
    from tsgm.memory import GraphBuilder, GraphEvent
except ModuleNotFoundError:  # running from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from tsgm.memory import GraphBuilder, GraphEvent

IMAGE_DIM = 512
OBJECT_DIM = 128
K = 32  # detection slots per step
K_VALID = 12  # valid detections per step
N_CATEGORIES = 80


def prefill(gb: GraphBuilder, fill: float, g: torch.Generator) -> None:
    """Write a synthetic graph covering ``fill`` of N and M straight into the state."""
    s = gb.state
    B, N, Di = s.image_features.shape
    M, Do = s.object_features.shape[1:]
    Kn = s.node_objects.shape[2]
    n = max(2, int(fill * N))
    m = min(int(fill * M), n * K_VALID)
    s.image_features[:, :n] = F.normalize(torch.randn(B, n, Di, generator=g), dim=-1)
    s.image_mask[:, :n] = True
    s.image_created[:, :n] = torch.arange(n)
    s.image_last_visit[:, :n] = torch.arange(n)
    idx = torch.arange(n - 1)
    s.A_im[:, idx, idx + 1] = True  # the path the agent walked
    loops = torch.randint(0, n, (n // 4, 2), generator=g)  # some loop closures
    s.A_im[:, loops[:, 0], loops[:, 1]] = True
    s.A_im |= s.A_im.transpose(1, 2).clone()
    s.A_im[:, torch.arange(N), torch.arange(N)] = False
    # node i sees K_VALID consecutive objects (neighbouring nodes share some)
    obj = (torch.arange(n)[:, None] * (m // n) + torch.arange(K_VALID)) % m
    s.node_objects[:, :n, :K_VALID] = obj
    s.node_objects[:, :n, K_VALID:Kn] = -1
    s.object_features[:, :m] = F.normalize(torch.randn(B, m, Do, generator=g), dim=-1)
    s.object_categories[:, :m] = torch.randint(0, N_CATEGORIES, (B, m), generator=g)
    s.object_scores[:, :m] = torch.rand(B, m, generator=g)
    s.object_mask[:, :m] = True
    s.object_last_seen[:, :m] = torch.randint(0, n, (B, m), generator=g)
    s.current_node[:] = torch.randint(0, n, (B,), generator=g)
    s.step[:] = n


def observation(gb: GraphBuilder, g: torch.Generator, new_rate: float) -> tuple[torch.Tensor, ...]:
    """A ``new_rate`` fraction of the envs sees something new, the others revisit a stored node
    (noisy copy of its feature and objects)."""
    s = gb.state
    B = s.image_features.shape[0]
    bix = torch.arange(B)
    n = s.image_mask.sum(1)
    node = (torch.rand(B, generator=g) * n).long()
    revisit = torch.rand(B, generator=g) >= new_rate
    img = torch.randn(B, IMAGE_DIM, generator=g)
    img = torch.where(revisit[:, None], s.image_features[bix, node] + 0.02 * img, img)
    feats = torch.randn(B, K, OBJECT_DIM, generator=g)
    cats = torch.randint(0, N_CATEGORIES, (B, K), generator=g)
    ids = s.node_objects[bix, node, :K_VALID].clamp(min=0)
    seen = s.object_features[bix[:, None], ids] + 0.01 * feats[:, :K_VALID]
    feats[:, :K_VALID] = torch.where(revisit[:, None, None], seen, feats[:, :K_VALID])
    cats[:, :K_VALID] = torch.where(revisit[:, None], s.object_categories[bix[:, None], ids],
                                    cats[:, :K_VALID])
    scores = torch.rand(B, K, generator=g)
    mask = torch.zeros(B, K, dtype=torch.bool)
    mask[:, :K_VALID] = True
    return img, feats, cats, scores, mask


def median_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


BACKENDS = ("torch", "native")


def builder(n_images: int, num_envs: int, backend: str,
            device: torch.device | str | None = None) -> GraphBuilder:
    return GraphBuilder(num_envs, max_image_nodes=n_images, max_object_nodes=5 * n_images,
                        image_threshold=0.75, object_threshold=0.8, image_dim=IMAGE_DIM,
                        object_dim=OBJECT_DIM, backend=backend, device=device)


def run(
    n_images: int, num_envs: int, reps: int, new_rate: float, seed: int = 0
) -> dict[str, float]:
    g = torch.Generator().manual_seed(seed)
    gbs = {b: builder(n_images, num_envs, b) for b in BACKENDS}
    prefill(gbs["torch"], fill=0.95, g=g)
    snapshot = gbs["torch"].state.clone()
    gbs["native"].state = snapshot.clone()
    N, M = n_images, 5 * n_images
    events: list[torch.Tensor] = []
    times: dict[str, list[float]] = {b: [] for b in BACKENDS}
    mismatches = 0
    for i in range(reps + 3):
        # stay near capacity without filling up (a full graph skips the object work)
        if any((gb.state.num_image_nodes >= N).any() or
               (gb.state.num_object_nodes > M - K_VALID).any() for gb in gbs.values()):
            for gb in gbs.values():
                gb.state = snapshot.clone()
        o = observation(gbs["torch"], g, new_rate)
        step_events = {}
        for b in (BACKENDS if i % 2 else BACKENDS[::-1]):  # alternate who goes first
            t0 = time.perf_counter()
            step_events[b] = gbs[b].update(*o)
            if i >= 3:  # the first steps are warm-up
                times[b].append(time.perf_counter() - t0)
        if i >= 3:
            events.append(step_events["torch"])
            mismatches += int((step_events["torch"] != step_events["native"]).sum())
    feats = gbs["torch"].state.image_features
    f = F.normalize(torch.randn(num_envs, IMAGE_DIM, generator=g), dim=-1)
    t_bare = median_ms(lambda: torch.bmm(f[:, None, :], feats.transpose(1, 2)), reps)
    ev = torch.stack(events)
    return {
        **{f"{b}_ms": 1e3 * statistics.median(times[b]) for b in BACKENDS},
        "bare_ms": t_bare,
        "localized": float((ev == GraphEvent.LOCALIZED).float().mean()),
        "new": float((ev == GraphEvent.NEW_NODE).float().mean()),
        "mismatch": mismatches / ev.numel(),
    }


class _OpCounter(TorchDispatchMode):
    """Counts the aten ops dispatched inside the context."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001
        self.count += 1
        return func(*args, **(kwargs or {}))


def count_ops(n_images: int, num_envs: int, steps: int, new_rate: float, backend: str) -> float:
    """Mean aten ops per update step on the benchmark's stream."""
    g = torch.Generator().manual_seed(0)
    gb = builder(n_images, num_envs, backend)
    prefill(gb, fill=0.95, g=g)
    snapshot = gb.state.clone()
    counts = []
    for _ in range(steps):
        o = observation(gb, g, new_rate)
        s = gb.state
        if ((s.num_image_nodes >= n_images) | (s.num_object_nodes > 5 * n_images - K_VALID)).any():
            gb.state = snapshot.clone()  # as in run()
        with _OpCounter() as c:
            gb.update(*o)
        counts.append(c.count)
    return statistics.mean(counts)


def time_a_ob(n_images: int, num_envs: int, reps: int, dtype: torch.dtype) -> float:
    g = torch.Generator().manual_seed(0)
    gb = builder(n_images, num_envs, "torch")
    prefill(gb, fill=0.95, g=g)
    return median_ms(lambda: gb.state.object_affinity(dtype), reps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # One intra-op thread by default: a step is ~200 small ops that do not parallelise, and the
    # 2 shared cores of the benchmark machine make 2-thread runs erratic. Try --threads 2.
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="N <= 1000 only, fewer repetitions")
    ap.add_argument("--new-rate", type=float, default=0.5,
                    help="fraction of envs seeing a new place each step (default 0.5)")
    ap.add_argument("--ops", action="store_true",
                    help="also count the aten ops per update step (N = 100)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [10, 100, 1000] if args.quick else [10, 100, 1000, 10000]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, Di={IMAGE_DIM}, "
          f"Do={OBJECT_DIM}, K={K} detection slots ({K_VALID} valid), new-place rate "
          f"{args.new_rate}, medians")
    print()
    print("|      N |      M |  B | torch ms | native ms | bare matmul ms | native / bare "
          "| torch / native | localised | new | events differ |")
    print("|-------:|-------:|---:|---------:|----------:|---------------:|--------------:"
          "|---------------:|----------:|----:|--------------:|")
    for n in sizes:
        for b in (1, 16):
            reps = 200 if n <= 100 else (60 if n <= 1000 else 15)
            if args.quick:
                reps = max(10, reps // 4)
            r = run(n, b, reps, args.new_rate)
            print(f"| {n:6d} | {5 * n:6d} | {b:2d} | {r['torch_ms']:8.3f} | "
                  f"{r['native_ms']:9.3f} | {r['bare_ms']:14.3f} | "
                  f"{r['native_ms'] / r['bare_ms']:13.1f} | "
                  f"{r['torch_ms'] / r['native_ms']:14.1f} | {r['localized']:9.2f} | "
                  f"{r['new']:3.2f} | {r['mismatch']:13.4f} |", flush=True)
    if args.ops:
        print()
        print("aten ops per update step (views included), N = 100, M = 500, mean of 40 steps:")
        print()
        for b in (1, 16):
            counts = {be: count_ops(100, b, 40, args.new_rate, be) for be in BACKENDS}
            print(f"- B = {b:2d}: " + ", ".join(f"{be} {c:.1f}" for be, c in counts.items()))
    print()
    print("A_ob = A_c^T (A_im + I) A_c on demand (not part of update), ms:")
    print()
    print("|    N |    M |  B | float32 | bfloat16 |")
    print("|-----:|-----:|---:|--------:|---------:|")
    for n in (10, 100):
        for b in (1, 16):
            f32, bf16 = (time_a_ob(n, b, 20, dt) for dt in (torch.float32, torch.bfloat16))
            print(f"| {n:4d} | {5 * n:4d} | {b:2d} | {f32:7.3f} | {bf16:8.3f} |")


if __name__ == "__main__":
    main()
