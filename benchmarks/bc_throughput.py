"""Behaviour-cloning throughput on the CPU preset: the real pipeline against its limit.

* **pipeline**: training steps as ``tsgm-train`` runs them - the lane DataLoader (HDF5 read,
  decompression, collate), the frozen encoders and the step-by-step graph building
  (``TSGMAgent.build_memory``), then the model's forward, backward and AdamW step.
* **pipeline, cached features**: the same, the loader joining the frozen features cached by
  ``tsgm.data.features.cache_features`` (``data.cache_features``) instead of the encoders
  running (the one-off caching time is reported too).
* **limit**: the same model's forward + backward + step on random tensors of exactly the same
  shapes (same batches' masks, graph sizes and deduplicated-graph layout; random pixels and node
  features), i.e. what the step would cost if data and graph memory were free.

Reported: samples (real steps) per second of each, the overhead ratio (target: <= 15 %), and a
breakdown of the pipeline's time. Machines are noisy: compare within one run.

    .venv/bin/python benchmarks/bc_throughput.py                 # CPU preset, 1 thread
    .venv/bin/python benchmarks/bc_throughput.py --threads 2 --batches 12 --data <collection>

Without ``--data`` a small collection (2 training houses x 6 episodes, all difficulties) is
made once under ``data/trajectories/bc_bench``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import fields, replace
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from tsgm.config import CONF_DIR
from tsgm.data.dataset import EpisodeLaneBatchSampler, TrajectoryDataset, collate_windows
from tsgm.data.features import cache_features
from tsgm.models.agent import FEATURE_KEYS, MemoryBatch, MemoryView
from tsgm.models.checkpoint import build_agent
from tsgm.models.graph_encoders import fit_on_shards
from tsgm.train.bc import EncodingCollate, bc_losses


def ensure_data(path: Path) -> Path:
    if (path / "manifest.json").is_file():
        return path
    from tsgm.data.collect import CollectConfig, run_collection

    cfg = OmegaConf.merge(OmegaConf.structured(CollectConfig), {
        "name": "bc_bench", "out_dir": str(path), "houses": [1000, 1001],
        "episodes_per_house": 6, "episodes_per_shard": 6,
        "difficulty_mix": ["easy", "medium", "hard"], "workers": 1, "progress": False})
    run_collection(cfg)
    return path


def randomized(batch: dict, mem: MemoryBatch) -> tuple[dict, MemoryBatch]:
    """Same shapes, masks and graph structure; random pixels and node features."""
    b = dict(batch)
    for k in ("rgb", "goal_rgb"):
        b[k] = torch.randint(0, 256, batch[k].shape, dtype=torch.uint8)
    for k in ("depth", "goal_depth"):
        b[k] = torch.rand(batch[k].shape) * 8
    v = mem.view
    if v is None:
        return b, mem
    new = {}
    for f in fields(v):
        t = getattr(v, f.name)
        new[f.name] = torch.nn.functional.normalize(torch.randn_like(t), dim=-1) \
            if f.name in ("image_features", "object_features") and t is not None else t
    feats = None if mem.image_features is None else torch.randn_like(mem.image_features)
    goal = None if mem.goal_features is None else torch.randn_like(mem.goal_features)
    return b, replace(mem, view=MemoryView(**new), image_features=feats, goal_features=goal)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/trajectories/bc_bench"))
    p.add_argument("--preset", default="cpu", help="conf/preset/train/<preset>.yaml")
    p.add_argument("--batches", type=int, default=12, help="timed batches (after 2 warm-up)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("overrides", nargs="*", help="train config overrides, e.g. experiment=vgm")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    root = ensure_data(args.data)
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"preset={args.preset}", *args.overrides])
    torch.manual_seed(0)
    agent = build_agent(cfg.model)
    fit_on_shards(agent, root, cfg.model.memory.fit_frames, 0)
    agent.train()
    opt = torch.optim.AdamW([q for q in agent.parameters() if q.requires_grad], lr=1e-4)

    def step(batch: dict, mem: MemoryBatch, state):
        out, state = agent.forward_memory(batch, mem, state)
        loss = bc_losses(out, batch, 1.0)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return state.detach()

    def pipeline(loader, total: int, record: bool) -> tuple[dict[str, float], int, list]:
        """Train ``total`` batches (2 warm-up, untimed); time the parts: wall clock, and CPU
        time of this thread (``<part>_cpu``; one torch thread, so it is all of this process's
        compute, unaffected by other processes taking the cores)."""
        timings = {"data": 0.0, "encode": 0.0, "graph": 0.0, "model": 0.0}
        cpu = {"data": 0.0, "encode": 0.0, "graph": 0.0, "model": 0.0}
        recorded, samples, state, epoch, done = [], 0, None, 0, 0
        while done < total:
            loader.batch_sampler.set_epoch(epoch)
            epoch += 1
            it = iter(loader)
            while done < total:
                c0, t0 = time.thread_time(), time.perf_counter()
                try:
                    batch = next(it)
                except StopIteration:
                    break
                c1, t1 = time.thread_time(), time.perf_counter()
                B = batch["mask"].shape[0]
                state = agent.initial_state(B) if state is None else state
                if agent.has_graph and FEATURE_KEYS[0] not in batch:  # frozen encoders here
                    batch.update(agent.graph_encoders.encode_batch(batch))
                c2, t2 = time.thread_time(), time.perf_counter()
                mem = agent.build_memory(batch, state)
                c3, t3 = time.thread_time(), time.perf_counter()
                snapshot = state
                state = step(batch, mem, state)
                c4, t4 = time.thread_time(), time.perf_counter()
                if done >= 2:
                    for k, dt, dc in zip(timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3),
                                         (c1 - c0, c2 - c1, c3 - c2, c4 - c3), strict=True):
                        timings[k] += dt
                        cpu[k] += dc
                    samples += int(batch["mask"].sum())
                    if record:
                        recorded.append((batch, mem, snapshot))
                done += 1
        timings.update({f"{k}_cpu": v for k, v in cpu.items()})
        return timings, samples, recorded

    total = args.batches + 2
    ds = TrajectoryDataset(root, seq_len=cfg.data.seq_len, verify="size")

    def loader(workers: int, collate, dataset: TrajectoryDataset = ds
               ) -> torch.utils.data.DataLoader:
        sampler = EpisodeLaneBatchSampler(dataset, cfg.data.batch_size, seed=0)
        return torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate,
                                           num_workers=workers, persistent_workers=workers > 0)

    parts = ("data", "encode", "graph", "model")
    serial, samples, recorded = pipeline(loader(0, collate_windows), total, record=True)
    t_serial = sum(serial[k] for k in parts)
    c_serial = sum(serial[f"{k}_cpu"] for k in parts)
    workers = int(cfg.data.num_workers)
    with_workers = None
    if workers > 0:
        collate = (EncodingCollate(agent.graph_encoders) if cfg.data.encode_in_workers
                   and agent.graph_encoders is not None else collate_windows)
        with_workers, samples_w, _ = pipeline(loader(workers, collate), total, record=False)
        assert samples_w == samples
    cached = cached_workers = None
    if agent.graph_encoders is not None:
        t0 = time.perf_counter()
        feats = cache_features(root, agent.graph_encoders, chunk=agent.encode_chunk,
                               progress=False)
        cache_s = time.perf_counter() - t0
        ds_cached = TrajectoryDataset(root, seq_len=cfg.data.seq_len, verify="size",
                                      features_dir=feats)
        cached, samples_c, _ = pipeline(loader(0, collate_windows, ds_cached), total, False)
        assert samples_c == samples
        if workers > 0:
            cached_workers, _, _ = pipeline(loader(workers, collate_windows, ds_cached), total,
                                            record=False)
    limit = limit_cpu = 0.0
    for batch, mem, st in recorded:
        b, m = randomized(batch, mem)
        c0, t0 = time.thread_time(), time.perf_counter()
        step(b, m, st)
        limit += time.perf_counter() - t0
        limit_cpu += time.thread_time() - c0

    n_graphs = [r[1].view.num_graphs for r in recorded if r[1].view is not None]
    print(f"preset {args.preset} {' '.join(args.overrides)}: B={cfg.data.batch_size} "
          f"T={cfg.data.seq_len}, torch threads {args.threads}, {args.batches} batches, "
          f"{samples} real steps of {args.batches * cfg.data.batch_size * cfg.data.seq_len} "
          f"slots; collection {root} ({ds.num_episodes} episodes)")
    if n_graphs:
        slots = cfg.data.batch_size * cfg.data.seq_len
        print(f"distinct graphs per batch (mixer inputs, of B*T = {slots}): "
              f"mean {sum(n_graphs) / len(n_graphs):.0f}")
    print()
    head = "| part (one process, serial) | wall s | share | CPU s | share |"
    rule = "| --- | ---: | ---: | ---: | ---: |"
    if cached is not None:
        head += " cached features: wall s | CPU s |"
        rule += " ---: | ---: |"
    print(head)
    print(rule)
    for k, label in (("data", "data loading (HDF5 + collate)"),
                     ("encode", "frozen graph encoders"),
                     ("graph", "graph building (Algorithm 1) + snapshots"),
                     ("model", "model forward + backward + AdamW")):
        c = serial[f"{k}_cpu"]
        row = (f"| {label} | {serial[k]:.3f} | {serial[k] / t_serial:.1%} | {c:.3f} | "
               f"{c / c_serial:.1%} |")
        if cached is not None:
            row += f" {cached[k]:.3f} | {cached[f'{k}_cpu']:.3f} |"
        print(row)
    print()
    print("| run | samples/s (wall) | s per batch (wall) | over the limit (wall) | "
          "training process CPU over the limit's CPU |")
    print("| --- | ---: | ---: | ---: | ---: |")
    def tag(cached_run: bool, worker_run: bool) -> str:  # which row is what the preset runs
        is_preset = (cached_run == bool(cfg.data.cache_features)
                     and worker_run == (workers > 0))
        return " (the preset)" if is_preset else ""

    rows = [(f"pipeline, one process (num_workers=0){tag(False, False)}", t_serial, c_serial)]
    if with_workers is not None:
        what = "data + frozen encoders" if cfg.data.encode_in_workers else "data"
        rows.append((f"pipeline, {workers} loader worker(s) doing {what}{tag(False, True)}",
                     sum(with_workers[k] for k in parts),
                     sum(with_workers[f"{k}_cpu"] for k in parts)))
    if cached is not None:
        rows.append((f"pipeline, cached features, one process{tag(True, False)}",
                     sum(cached[k] for k in parts), sum(cached[f"{k}_cpu"] for k in parts)))
    if cached_workers is not None:
        rows.append((f"pipeline, cached features, {workers} loader worker(s) doing data"
                     f"{tag(True, True)}",
                     sum(cached_workers[k] for k in parts),
                     sum(cached_workers[f"{k}_cpu"] for k in parts)))
    rows.append(("limit: same model on random tensors of the same shapes", limit, limit_cpu))
    for label, t, c in rows:
        print(f"| {label} | {samples / t:.1f} | {t / args.batches:.3f} | {t / limit - 1:+.1%} | "
              f"{c / limit_cpu - 1:+.1%} |")
    if with_workers is not None:
        print(f"\n(with workers, the training process waited {with_workers['data']:.3f} s "
              f"wall for batches; graph building took {with_workers['graph_cpu']:.3f} s CPU)")
    if cached is not None:
        print(f"(cache_features took {cache_s:.2f} s for {ds.num_episodes} episodes: a run "
              f"that finds the files complete only checks them)")
    print("target: data loading + graph building <= 15 % over the limit")


if __name__ == "__main__":
    main()
