"""``tsgm-pretrain-image``: the unsupervised image-similarity encoder of the image graph.

The paper uses a pretrained PCL model (Li et al. 2021) and ``tau_i = 0.75``. Ours is a close,
documented relative of PCL trained from scratch on panoramas of oracle trajectories in the
training houses (:mod:`tsgm.data.panoramas`), without any label:

* **instance term**: in-batch NT-Xent (SimCLR) between two augmented views, instead of PCL's
  MoCo queue + momentum encoder (one encoder, no queue: simpler, and on our dataset sizes the
  batch supplies enough negatives). The second view is, with ``pcl.temporal_window = w > 0``,
  a frame at most ``w`` kept frames away on the same trajectory (what an agent sees a step or
  two later - temporal adjacency, not a pose label); ``w = 0`` is PCL's two augmentations of
  one panorama.
* **prototype term**: ProtoNCE with k-means prototypes at several granularities
  (``pcl.num_clusters``) and PCL's per-cluster concentration ``phi``, re-clustered at the start
  of every epoch after ``pcl.warmup_epochs`` (PCL: 20 warm-up epochs of instance loss only).
  The features clustered are a memory bank of each item's embedding from its last training
  step (PCL runs an extra pass of the momentum encoder; the bank is free and at most one epoch
  stale).
* **augmentations that suit panoramas**: a circular horizontal shift by any amount (a turn in
  place; the pooled feature should not care), horizontal flip, a small random resized crop
  (scale >= ``aug.crop_scale``), brightness / contrast / saturation jitter, depth scaling.

Input is RGB-D by default (``model.use_depth``): depth is free in the simulator (the paper's
agent has it too) and separates rooms that share a look. Output: 512-d, L2-normalised.

**Network.** Without ``backbone_checkpoint``, the separate
:class:`~tsgm.models.encoders.ImageEncoder` (a full ResNet18). With ``backbone_checkpoint`` (a
``tsgm-pretrain-object model.arch=shared`` checkpoint), the image branch of a
:class:`~tsgm.models.encoders.SharedEncoder` (``model.image_stage``: one more ResNet stage on
the trunk's map, pooling, the two-layer head) is trained on that checkpoint's *frozen* trunk,
whose object head is kept as is: the written checkpoint holds both, and the graph builder then
gets both features from one trunk pass. The trunk settings in ``model`` (width, norm,
use_depth, max_depth) must equal the backbone's; a mismatch stops with an error naming both.

Evaluation on held-out houses (:class:`~tsgm.data.panoramas.PlacePanoramas`: random places,
views within 0.75 m, random headings, exact geodesic distances): the cosine-similarity
distributions of pairs closer than ``eval.near`` (1 m, geodesic) and farther than ``eval.far``
(3 m), what the paper's ``tau_i`` does on them, the largest-margin threshold between them, the
mean similarity by distance, and same-place retrieval precision@1 (is the nearest neighbour in
feature space, among the other panoramas of the house, within 1 m?) with its chance level.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning.pytorch as L
import numpy as np
import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from torchvision.ops import roi_align

from tsgm.config import run_dir, stage_main
from tsgm.data.panoramas import PanoramaDataConfig, PlacePanoramas, TrajectoryPanoramas
from tsgm.models.encoders import (
    CheckpointError,
    ImageEncoder,
    SharedEncoder,
    load_shared_encoder,
    prepare_panorama,
)
from tsgm.models.precision import exact_float32
from tsgm.train import metrics as M
from tsgm.train.common import (
    OptimConfig,
    build_trainer,
    configure_adamw,
    loss_trend,
    quiet_lightning,
    set_threads,
    write_encoder_stage,
)
from tsgm.train.losses import (
    Prototypes,
    estimate_concentration,
    info_nce_loss,
    proto_nce_loss,
    spherical_kmeans,
)

__all__ = [
    "ImageAugConfig",
    "ImageEvalConfig",
    "ImageModelConfig",
    "PCLConfig",
    "PCLImageModule",
    "PretrainImageConfig",
    "augment_panoramas",
    "evaluate_image_encoder",
    "main",
    "run",
]

DISTANCE_BINS = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, float("inf"))  # m, for similarity_by_distance


@dataclass
class ImageModelConfig:
    """:class:`~tsgm.models.encoders.ImageEncoder` constructor arguments."""

    embed_dim: int = 512
    width: int = 64
    norm: str = "group"
    hidden_dim: int = 512
    use_depth: bool = True
    max_depth: float = 10.0
    image_stage: bool = True  # shared backbone only: one more ResNet stage before pooling


#: model keys that describe the trunk: they must agree with a backbone checkpoint's
BACKBONE_KEYS = ("width", "norm", "use_depth", "max_depth")


def build_image_network(model: dict[str, Any], backbone_checkpoint: str | None
                        ) -> tuple[ImageEncoder | SharedEncoder, dict[str, Any]]:
    """The image network and what the checkpoint's meta should record about its backbone."""
    m = dict(model)
    image_stage = m.pop("image_stage", True)
    if not backbone_checkpoint:
        if not image_stage:
            raise ValueError("model.image_stage=false applies to a shared backbone only "
                             "(set backbone_checkpoint)")
        return ImageEncoder(**m), {}
    from tsgm.data.shards import sha256_file

    backbone = load_shared_encoder(backbone_checkpoint)
    have = backbone.config
    wrong = [f"model.{k}={m[k]!r} vs {have[k]!r}" for k in BACKBONE_KEYS if m[k] != have[k]]
    if wrong:
        raise CheckpointError(
            f"backbone_checkpoint {backbone_checkpoint} does not match the config: "
            + ", ".join(wrong) + " (config vs checkpoint); set them to the checkpoint's values")
    enc = SharedEncoder(**{**backbone.backbone_config(), "image_dim": m["embed_dim"],
                           "image_hidden": m["hidden_dim"], "image_stage": image_stage})
    missing, unexpected = enc.load_state_dict(backbone.state_dict(), strict=False)
    if unexpected or any(not k.startswith(("image_stage.", "image_head.")) for k in missing):
        raise CheckpointError(f"backbone_checkpoint {backbone_checkpoint}: weights do not fit "
                              f"(missing {missing[:4]}, unexpected {unexpected[:4]})")
    for prm in enc.backbone_parameters():
        prm.requires_grad_(False)
    meta = {"backbone_checkpoint": str(backbone_checkpoint),
            "backbone_sha256": sha256_file(backbone_checkpoint),
            **{f"object_{k}": v for k, v in backbone.checkpoint_meta.items()
               if isinstance(v, (int, float, str))}}
    return enc, meta


@dataclass
class ImageAugConfig:
    roll: bool = True  # circular horizontal shift by a uniform amount
    hflip: bool = True
    crop_scale: float = 0.8  # random resized crop, side fraction in [crop_scale, 1]
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    depth_scale: float = 0.05  # depth multiplied by U(1 - d, 1 + d)


@dataclass
class PCLConfig:
    temperature: float = 0.2  # instance (NT-Xent) temperature; also the mean prototype phi
    proto_weight: float = 1.0
    num_clusters: list[int] = field(default_factory=lambda: [100, 200, 400])
    warmup_epochs: int = 1
    kmeans_iters: int = 20
    alpha: float = 10.0  # PCL's concentration smoothing
    temporal_window: int = 1  # second view: a frame <= w kept frames away; 0 = the same frame


@dataclass
class ImageEvalConfig:
    near: float = 1.0  # m (geodesic): "same place"
    far: float = 3.0  # m (geodesic): "another place"
    paper_tau: float = 0.75
    batch_size: int = 64
    init_baseline: bool = True


@dataclass
class PretrainImageConfig:
    """Typed schema of conf/pretrain_image.yaml."""

    seed: int = 0
    num_threads: int | None = None
    batch_size: int = 32
    checkpoint: str = "image_encoder.pt"
    backbone_checkpoint: str | None = None  # a shared object-stage checkpoint: train on its trunk
    model: ImageModelConfig = field(default_factory=ImageModelConfig)
    data: PanoramaDataConfig = field(default_factory=PanoramaDataConfig)
    aug: ImageAugConfig = field(default_factory=ImageAugConfig)
    pcl: PCLConfig = field(default_factory=PCLConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: ImageEvalConfig = field(default_factory=ImageEvalConfig)
    trainer: Any = None
    logger: Any = None


ConfigStore.instance().store(name="pretrain_image_schema", node=PretrainImageConfig)


def augment_panoramas(x: Tensor, cfg: Any) -> Tensor:
    """Batched panorama augmentations of ``x`` (B, 3 or 4, H, W) in [0, 1] (see the module
    docstring); channel 3, if present, is depth and only gets ``depth_scale``."""
    B, C, H, W = x.shape
    dev = x.device
    if cfg.roll:
        shift = torch.randint(0, W, (B,), device=dev)
        idx = (torch.arange(W, device=dev)[None] + shift[:, None]) % W
        x = x.gather(3, idx[:, None, None, :].expand(B, C, H, W))
    if cfg.hflip:
        flip = torch.rand(B, device=dev) < 0.5
        x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    if cfg.crop_scale < 1:
        s = cfg.crop_scale + (1 - cfg.crop_scale) * torch.rand(B, device=dev)
        h, w = H * s, W * s
        y0 = (H - h) * torch.rand(B, device=dev)
        x0 = (W - w) * torch.rand(B, device=dev)
        # float32 boxes: batch indices above 256 and sub-pixel edges do not survive bf16
        boxes = torch.stack([torch.arange(B, device=dev, dtype=torch.float32), x0.float(),
                             y0.float(), (x0 + w).float(), (y0 + h).float()], 1)
        with exact_float32(dev.type):  # bilinear crop + resize of every sample at once
            x = roi_align(x.float(), boxes, output_size=(H, W), spatial_scale=1.0,
                          sampling_ratio=2, aligned=True).to(x.dtype)
    rgb = x[:, :3]

    def factor(strength: float) -> Tensor:
        return 1 + (torch.rand(B, 1, 1, 1, device=dev) * 2 - 1) * strength

    if cfg.brightness > 0:
        rgb = rgb * factor(cfg.brightness)
    if cfg.contrast > 0:
        mean = rgb.mean((1, 2, 3), keepdim=True)
        rgb = (rgb - mean) * factor(cfg.contrast) + mean
    if cfg.saturation > 0:
        gray = (rgb * torch.tensor([0.299, 0.587, 0.114], device=dev)[:, None, None]).sum(
            1, keepdim=True)
        rgb = (rgb - gray) * factor(cfg.saturation) + gray
    parts = [rgb.clamp(0, 1)]
    if C > 3:
        d = x[:, 3:]
        if cfg.depth_scale > 0:
            d = d * factor(cfg.depth_scale)
        parts.append(d.clamp(0, 1))
    return torch.cat(parts, 1)


class PCLImageModule(L.LightningModule):
    """Instance NT-Xent + ProtoNCE over a memory bank (our PCL relative, module docstring)."""

    def __init__(self, model: dict[str, Any], pcl: Any, optim: Any, aug: Any,
                 dataset_size: int, seed: int = 0, backbone_checkpoint: str | None = None
                 ) -> None:
        super().__init__()
        self.encoder, self.backbone_meta = build_image_network(model, backbone_checkpoint)
        self.frozen_trunk = isinstance(self.encoder, SharedEncoder)
        self.pcl = pcl
        self.optim_cfg = optim
        self.aug_cfg = aug
        self.seed = seed
        d = self.encoder.image_dim if self.frozen_trunk else self.encoder.embed_dim
        self.register_buffer("bank", torch.zeros(dataset_size, d), persistent=False)
        self.register_buffer("bank_seen", torch.zeros(dataset_size, dtype=torch.bool),
                             persistent=False)
        self.prototypes: list[Prototypes] = []
        self.loss_history: list[float] = []
        self.cluster_log: list[dict[str, Any]] = []

    def _input(self, batch: dict[str, Tensor], suffix: str) -> Tensor:
        enc = self.encoder
        depth = batch[f"depth{suffix}"] if enc.use_depth else None
        return prepare_panorama(batch[f"rgb{suffix}"], depth, enc.max_depth)

    def train(self, mode: bool = True) -> PCLImageModule:
        super().train(mode)
        if self.frozen_trunk:  # the frozen backbone stays in inference mode (BatchNorm)
            self.encoder.trunk.eval()
        return self

    def embed(self, x: Tensor) -> Tensor:
        """Image embeddings of prepared input; a frozen trunk runs without autograd."""
        if not self.frozen_trunk:
            return self.encoder(x)
        with torch.no_grad():
            fmap = self.encoder.feature_map(x)
        return self.encoder.images_from_map(fmap)

    def on_train_epoch_start(self) -> None:
        self.prototypes = []
        seen = self.bank_seen
        if (self.current_epoch < self.pcl.warmup_epochs or self.pcl.proto_weight <= 0
                or int(seen.sum()) < 2):
            return
        # Cluster the items seen so far (all of them after the first epoch, except the few a
        # drop_last loader may not have reached yet: those are left out of ProtoNCE).
        x = self.bank[seen].float()
        n = x.shape[0]
        stats: dict[str, Any] = {"epoch": int(self.current_epoch), "clustered": n}
        for i, k in enumerate(self.pcl.num_clusters):
            k = min(int(k), n)
            c, a = spherical_kmeans(x, k, self.pcl.kmeans_iters,
                                    seed=self.seed * 1000 + self.current_epoch * 10 + i)
            phi = estimate_concentration(x, c, a, self.pcl.temperature, self.pcl.alpha)
            full = torch.full((len(seen),), -1, dtype=torch.long, device=a.device)
            full[seen] = a
            self.prototypes.append(Prototypes(c, full, phi))
            used = int(torch.unique(a).numel())
            stats[f"k{k}_used"] = used
            self.log(f"pcl/clusters_used_k{k}", float(used))
        self.cluster_log.append(stats)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        x1 = augment_panoramas(self._input(batch, ""), self.aug_cfg)
        x2 = augment_panoramas(self._input(batch, "2"), self.aug_cfg)
        z1, z2 = self.embed(torch.cat([x1, x2])).chunk(2)
        index = batch["index"]
        inst = info_nce_loss(z1, z2, self.pcl.temperature)
        loss = inst
        if self.prototypes:
            proto = 0.5 * (proto_nce_loss(z1, index, self.prototypes)
                           + proto_nce_loss(z2, index, self.prototypes))
            loss = inst + self.pcl.proto_weight * proto
            self.log("train/proto_loss", proto, batch_size=len(index))
        # every rank keeps the whole bank (identical prototypes everywhere under DDP)
        idx_all, z_all = self.all_gather(index), self.all_gather(z1.detach().float())
        if idx_all.dim() > index.dim():
            idx_all, z_all = idx_all.flatten(0, 1), z_all.flatten(0, 1)
        self.bank[idx_all] = z_all
        self.bank_seen[idx_all] = True
        self.log("train/instance_loss", inst, batch_size=len(index))
        self.log("train/loss", loss, prog_bar=True, batch_size=len(index))
        self.loss_history.append(float(inst.detach()))
        return loss

    def configure_optimizers(self) -> dict[str, Any]:
        return configure_adamw(self, self.optim_cfg)


@torch.no_grad()
def embed_places(encoder: ImageEncoder | SharedEncoder, places: PlacePanoramas, batch_size: int = 64
                 ) -> np.ndarray:
    """L2-normalised features ``(N, embed_dim)`` of every held-out panorama."""
    was_training = encoder.training
    encoder.eval()
    out = []
    for batch in places.batches(batch_size, encoder.use_depth):
        x = encoder.prepare(batch["rgb"], batch.get("depth"))
        out.append(encoder(x).float().cpu().numpy())
    encoder.train(was_training)
    return np.concatenate(out)


def evaluate_image_encoder(
    encoder: ImageEncoder | SharedEncoder,
    places: PlacePanoramas,
    near: float = 1.0,
    far: float = 3.0,
    paper_tau: float = 0.75,
    batch_size: int = 64,
) -> dict[str, Any]:
    """Similarity distributions, thresholds and retrieval of ``encoder`` on ``places``."""
    f = embed_places(encoder, places, batch_size)
    near_s, far_s, all_s, all_d = [], [], [], []
    hits, chance, n_items = 0.0, 0.0, 0
    for house in places.houses:
        idx = np.flatnonzero(places.house == house)
        S = f[idx] @ f[idx].T
        D = places.geodesic(house).astype(np.float64)
        a, b = np.triu_indices(len(idx), k=1)
        s, d = S[a, b], D[a, b]
        near_s.append(s[d < near])
        far_s.append(s[d > far])
        all_s.append(s)
        all_d.append(d)
        p1, ch = M.precision_at_1(S, D, near)
        hits += p1 * len(idx)
        chance += ch * len(idx)
        n_items += len(idx)
    near_a, far_a = np.concatenate(near_s), np.concatenate(far_s)
    s_all, d_all = np.concatenate(all_s), np.concatenate(all_d)
    by_dist = {}
    for lo, hi in zip(DISTANCE_BINS[:-1], DISTANCE_BINS[1:], strict=True):
        sel = (d_all >= lo) & (d_all < hi)
        by_dist[f"{lo:g}-{hi:g}m"] = {"n": int(sel.sum()),
                                      "mean": float(s_all[sel].mean()) if sel.any() else None}
    out: dict[str, Any] = {
        "precision_at_1": hits / n_items,
        "precision_at_1_chance": chance / n_items,
        "near_similarity": M.summarize(near_a),
        "far_similarity": M.summarize(far_a),
        "similarity_by_distance": by_dist,
        "eval_panoramas": n_items,
        "eval_houses": len(places.houses),
        "near_m": near,
        "far_m": far,
    }
    if near_a.size and far_a.size:
        choice = M.select_threshold(near_a, far_a)
        out["tau_i"] = choice.threshold
        out["tau_i_choice"] = choice.as_dict()
        out["at_paper_tau_i"] = M.rates_at(near_a, far_a, paper_tau)
        out["quantile_gap"] = M.quantile_gap(near_a, far_a)
        out["roc_auc"] = M.roc_auc(near_a, far_a)
    return out


def run(cfg: DictConfig, out: Path) -> dict[str, Any]:
    """The stage: data, training, checkpoint, evaluation, metrics.json (returned)."""
    from tsgm.data.panoramas import (
        build_place_panoramas,
        build_trajectory_panoramas,
        collate_identity,
    )

    quiet_lightning()
    set_threads(cfg.num_threads)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    data_cfg = PanoramaDataConfig(**OmegaConf.to_container(cfg.data, resolve=True))

    t0 = time.perf_counter()
    train = TrajectoryPanoramas(build_trajectory_panoramas(data_cfg), cfg.model.use_depth,
                                cfg.pcl.temporal_window, seed=cfg.seed)
    places = PlacePanoramas(build_place_panoramas(data_cfg))
    data_s = time.perf_counter() - t0
    print(f"train: {len(train)} panoramas in {len(np.unique(train.house))} houses; eval: "
          f"{len(places)} panoramas in {len(places.houses)} houses")

    module = PCLImageModule(OmegaConf.to_container(cfg.model, resolve=True), cfg.pcl,
                            cfg.optim, cfg.aug, len(train), cfg.seed, cfg.backbone_checkpoint)
    ev = dict(near=cfg.eval.near, far=cfg.eval.far, paper_tau=cfg.eval.paper_tau,
              batch_size=cfg.eval.batch_size)
    init = evaluate_image_encoder(module.encoder, places, **ev) if cfg.eval.init_baseline \
        else None

    if len(train) < cfg.batch_size:
        raise ValueError(f"batch_size {cfg.batch_size} > {len(train)} training panoramas")
    loader = torch.utils.data.DataLoader(
        train, batch_size=cfg.batch_size, shuffle=True, drop_last=True,
        collate_fn=collate_identity, num_workers=0,
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    trainer, logger = build_trainer(cfg)
    t0 = time.perf_counter()
    trainer.fit(module, loader)
    train_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    encoder = module.encoder
    result = evaluate_image_encoder(encoder, places, **ev)
    eval_s = time.perf_counter() - t0
    metrics: dict[str, Any] = {
        **result,
        **loss_trend(module.loss_history),
        "loss_trend_of": "instance (NT-Xent) term",
        "steps": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "prototype_epochs": len(module.cluster_log),
        "clusters": module.cluster_log,
        "train_panoramas": len(train),
        "data_seconds": data_s,
        "train_seconds": train_s,
        "eval_seconds": eval_s,
        "paper": {"tau_i": 0.75},
    }
    if init is not None:
        metrics["init"] = {k: init[k] for k in ("precision_at_1", "tau_i", "roc_auc")
                           if k in init}
        metrics["init"]["near_mean"] = init["near_similarity"].get("mean")
        metrics["init"]["far_mean"] = init["far_similarity"].get("mean")
    meta = {"stage": "pretrain_image", **{k: metrics[k] for k in (
        "tau_i", "precision_at_1", "roc_auc") if k in metrics},
        "eval_split": data_cfg.eval_split, "steps": metrics["steps"], **module.backbone_meta}
    ckpt = write_encoder_stage(trainer, logger, cfg, out, encoder, meta, metrics)
    at = metrics.get("at_paper_tau_i", {})
    print(f"P@1 {metrics['precision_at_1']:.3f} (chance {metrics['precision_at_1_chance']:.3f}); "
          f"near/far mean sim {result['near_similarity'].get('mean', float('nan')):.3f}/"
          f"{result['far_similarity'].get('mean', float('nan')):.3f}; at tau_i=0.75: near "
          f"{at.get('tpr', float('nan')):.3f} above, far {1 - at.get('tnr', float('nan')):.3f} "
          f"above; wrote {ckpt} and {out}/metrics.json")
    return metrics


@stage_main("pretrain_image")
def main(cfg: DictConfig) -> dict[str, Any]:
    """tsgm-pretrain-image: unsupervised image-similarity encoder (PCL-style)."""
    return run(cfg, run_dir())
