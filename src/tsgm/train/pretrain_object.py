"""``tsgm-pretrain-object``: the object encoder, trained with Supervised Contrastive learning.

As in the paper's Appendix A/B: object features by ROI-align on a ResNet18 conv4 map, trained
with SupCon (Khosla et al. 2020) on
object *instance* labels from the training houses, each object seen from several viewpoints
(:mod:`tsgm.data.object_crops`). ``model.arch`` picks the network:

* ``shared`` (default): the trunk and object head of a
  :class:`~tsgm.models.encoders.SharedEncoder` (RGB-D with ``model.use_depth``), so the graph's
  image feature can later read the same feature map: ``tsgm-pretrain-image
  backbone_checkpoint=<this object_encoder.pt>`` trains the image branch on the frozen trunk,
  and the graph builder then runs one backbone pass per panorama;
* ``object``: the separate :class:`~tsgm.models.encoders.ObjectEncoder` (RGB), beside its own
  image encoder.

Evaluated on held-out objects of the test houses:

* ``nmi`` / ``purity`` of clustering all held-out detections into k = number of held-out
  instances (k-means on the unit vectors by default, ``eval.cluster_method``; ``clustering``
  has both k-means and agglomerative average-linkage figures), plus the same per house
  (``*_per_house``: clustering each house's detections alone, k = its instances);
* ``tau_o``: the largest-margin threshold (:func:`tsgm.train.metrics.select_threshold`) between
  same-instance and different-instance cosine similarities of detections in the same house
  *with the same category* - the graph builder merges two detections only if their categories
  match and their similarity is >= tau_o, so those are the pairs the threshold must separate
  (``tau_o_all_pairs`` uses every different-instance pair), with both distributions' summaries
  and the rates at the paper's 0.8.

Writes ``object_encoder.pt`` (:func:`~tsgm.models.encoders.load_object_encoder` loads it) and
``metrics.json`` into the run directory; logs through the configured Lightning logger.

The Lightning plumbing shared with the other stages lives in :mod:`tsgm.train.common`.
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

from tsgm.config import run_dir, stage_main
from tsgm.data.object_crops import ObjectDataConfig, ObjectViews, PlaceBatchSampler
from tsgm.models.encoders import ObjectEncoder, SharedEncoder
from tsgm.train import metrics as M
from tsgm.train.common import (  # noqa: F401  (OptimConfig re-exported for callers)
    OptimConfig,
    build_trainer,
    configure_adamw,
    loss_trend,
    quiet_lightning,
    set_threads,
    write_encoder_stage,
)
from tsgm.train.losses import supcon_loss

__all__ = [
    "ObjectAugConfig",
    "ObjectEvalConfig",
    "ObjectModelConfig",
    "OptimConfig",
    "PretrainObjectConfig",
    "SupConObjectModule",
    "build_object_network",
    "object_input",
    "evaluate_object_encoder",
    "main",
    "run",
]


# ----------------------------------------------------------------- the object stage


ARCHS = ("shared", "object")


@dataclass
class ObjectModelConfig:
    """The object network: ``arch`` (``shared``: a SharedEncoder's trunk and object head;
    ``object``: an ObjectEncoder) and its constructor arguments. ``use_depth`` and
    ``input_scale`` apply to ``shared`` only (ObjectEncoder reads RGB at full size)."""

    arch: str = "shared"
    embed_dim: int = 32
    width: int = 64
    norm: str = "group"
    output_stride: int = 8
    roi_size: int = 3
    hidden_dim: int = 512
    num_categories: int = 91
    category_hidden: int = 32
    category_dim: int = 32
    use_depth: bool = True
    max_depth: float = 10.0
    input_scale: float = 1.0


def build_object_network(model: dict[str, Any]) -> ObjectEncoder | SharedEncoder:
    """The network ``model`` (an :class:`ObjectModelConfig` as a dict) describes."""
    m = dict(model)
    arch = m.pop("arch", "object")
    if arch not in ARCHS:
        raise ValueError(f"model.arch={arch!r}: choose one of {ARCHS}")
    use_depth, max_depth = m.pop("use_depth", False), m.pop("max_depth", 10.0)
    input_scale = m.pop("input_scale", 1.0)
    if arch == "object":
        if use_depth or input_scale != 1.0:
            raise ValueError(f"model.arch=object (ObjectEncoder) reads RGB at full size: set "
                             f"model.use_depth=false and model.input_scale=1.0 (got "
                             f"{use_depth}, {input_scale}) or use model.arch=shared")
        return ObjectEncoder(**m)
    return SharedEncoder(
        width=m["width"], norm=m["norm"], use_depth=use_depth, max_depth=max_depth,
        output_stride=m["output_stride"], input_scale=input_scale, roi_size=m["roi_size"],
        object_dim=m["embed_dim"], object_hidden=m["hidden_dim"], image_dim=0,
        num_categories=m["num_categories"], category_hidden=m["category_hidden"],
        category_dim=m["category_dim"])


def object_input(encoder: ObjectEncoder | SharedEncoder, batch: dict[str, Tensor]) -> Tensor:
    """The network's input for an ObjectViews batch, on its device: RGB in [0, 1] (+ depth)."""
    if isinstance(encoder, SharedEncoder):
        return encoder.prepare(batch["rgb"], batch["depth"])
    return encoder.prepare(batch["rgb"])


@dataclass
class ObjectAugConfig:
    """Batch augmentations. No hue/saturation jitter: colour is what tells two instances of a
    category apart. Box jitter (a fraction of the box size per edge) models detector noise."""

    hflip: bool = True
    brightness: float = 0.1
    contrast: float = 0.1
    box_jitter: float = 0.05


@dataclass
class ObjectEvalConfig:
    cluster_method: str = "kmeans"  # kmeans | agglomerative (both are reported)
    paper_tau: float = 0.8
    batch_size: int = 64
    init_baseline: bool = True  # also evaluate the untrained encoder (a reference point)


@dataclass
class PretrainObjectConfig:
    """Typed schema of conf/pretrain_object.yaml: a misspelt key or wrong type fails early."""

    seed: int = 0
    num_threads: int | None = None
    places_per_batch: int = 8
    temperature: float = 0.1
    checkpoint: str = "object_encoder.pt"
    model: ObjectModelConfig = field(default_factory=ObjectModelConfig)
    data: ObjectDataConfig = field(default_factory=ObjectDataConfig)
    aug: ObjectAugConfig = field(default_factory=ObjectAugConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: ObjectEvalConfig = field(default_factory=ObjectEvalConfig)
    trainer: Any = None
    logger: Any = None


ConfigStore.instance().store(name="pretrain_object_schema", node=PretrainObjectConfig)


def augment_objects(images: Tensor, boxes: Tensor, cfg: Any) -> tuple[Tensor, Tensor]:
    """Random horizontal flip (boxes mirrored), brightness/contrast, box-edge jitter. A depth
    channel (``images`` with 4 channels) is flipped with the image, never recoloured."""
    B, _, _, W = images.shape
    dev = images.device
    boxes = boxes.clone()
    if cfg.hflip:
        flip = torch.rand(B, device=dev) < 0.5
        images = torch.where(flip[:, None, None, None], images.flip(-1), images)
        mirrored = torch.stack([W - boxes[..., 2], boxes[..., 1], W - boxes[..., 0],
                                boxes[..., 3]], -1)
        boxes = torch.where(flip[:, None, None], mirrored, boxes)
    rgb, extra = images[:, :3], images[:, 3:]
    if cfg.brightness > 0:
        rgb = rgb * (1 + (torch.rand(B, 1, 1, 1, device=dev) * 2 - 1) * cfg.brightness)
    if cfg.contrast > 0:
        mean = rgb.mean((1, 2, 3), keepdim=True)
        c = 1 + (torch.rand(B, 1, 1, 1, device=dev) * 2 - 1) * cfg.contrast
        rgb = (rgb - mean) * c + mean
    images = torch.cat([rgb, extra], 1) if extra.shape[1] else rgb
    if cfg.box_jitter > 0:
        size = torch.stack([boxes[..., 2] - boxes[..., 0], boxes[..., 3] - boxes[..., 1]], -1)
        boxes = boxes + torch.randn_like(boxes) * cfg.box_jitter * size.repeat(1, 1, 2)
        H = images.shape[2]
        x0 = boxes[..., 0].clamp(0, W - 1)
        y0 = boxes[..., 1].clamp(0, H - 1)
        x1 = torch.maximum(boxes[..., 2].clamp(max=W), x0 + 1)  # keep at least a pixel
        y1 = torch.maximum(boxes[..., 3].clamp(max=H), y0 + 1)
        boxes = torch.stack([x0, y0, x1, y1], -1)
    return images.clamp(0, 1), boxes


def _rois(boxes: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    b, k = mask.nonzero(as_tuple=True)
    return torch.cat([b[:, None].to(boxes.dtype), boxes[b, k]], 1), b, k


class SupConObjectModule(L.LightningModule):
    """SupCon on the visual object embedding; labels are house-unique instance ids."""

    def __init__(self, model: dict[str, Any], temperature: float, optim: Any, aug: Any) -> None:
        super().__init__()
        self.encoder = build_object_network(model)
        self.temperature = temperature
        self.optim_cfg = optim
        self.aug_cfg = aug
        self.loss_history: list[float] = []

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        images, boxes = augment_objects(object_input(self.encoder, batch), batch["boxes"],
                                        self.aug_cfg)
        rois, b, k = _rois(boxes, batch["mask"])
        labels = batch["labels"][b, k]
        z = self.encoder.embed_rois(images, rois)
        loss = supcon_loss(z, labels, self.temperature)
        same = labels[:, None] == labels[None, :]
        with_pos = ((same.sum(1) - 1) > 0).float().mean()
        self.log("train/loss", loss, prog_bar=True, batch_size=len(labels))
        self.log("train/anchors_with_positive", with_pos, batch_size=len(labels))
        self.log("train/detections", float(len(labels)), batch_size=len(labels))
        self.loss_history.append(float(loss.detach()))
        return loss

    def configure_optimizers(self) -> dict[str, Any]:
        return configure_adamw(self, self.optim_cfg)


@torch.no_grad()
def embed_views(encoder: ObjectEncoder | SharedEncoder, views: ObjectViews, batch_size: int = 64
                ) -> dict[str, np.ndarray]:
    """Embeddings of every detection in ``views`` with their labels, houses and categories."""
    was_training = encoder.training
    encoder.eval()
    dev = encoder.device
    feats, labels, houses, cats = [], [], [], []
    for batch in views.batches(batch_size):
        mask = batch["mask"]
        rois, b, k = _rois(batch["boxes"], mask)
        z = encoder.embed_rois(object_input(encoder, batch), rois.to(dev))
        feats.append(z.float().cpu().numpy())
        labels.append(batch["labels"][b, k].numpy())
        houses.append(batch["house"][b].numpy())
        cats.append(batch["categories"][b, k].numpy())
    encoder.train(was_training)
    return {"features": np.concatenate(feats), "labels": np.concatenate(labels),
            "houses": np.concatenate(houses), "categories": np.concatenate(cats)}


def evaluate_object_encoder(
    encoder: ObjectEncoder | SharedEncoder,
    views: ObjectViews,
    cluster_method: str = "kmeans",
    paper_tau: float = 0.8,
    batch_size: int = 64,
    seed: int = 0,
) -> dict[str, Any]:
    """NMI, purity and the threshold figures of ``encoder`` on held-out ``views`` (see the
    module docstring for the definitions)."""
    e = embed_views(encoder, views, batch_size)
    x, y, h, c = e["features"], e["labels"], e["houses"], e["categories"]
    k = int(np.unique(y).size)
    clustering = {}
    for method in ("kmeans", "agglomerative"):  # both reported; cluster_method is the headline
        clusters = M.cluster_embeddings(x, k, method, seed)
        per_house = []
        for house in np.unique(h):
            sel = h == house
            kh = int(np.unique(y[sel]).size)
            ch = M.cluster_embeddings(x[sel], kh, method, seed)
            per_house.append((M.nmi(y[sel], ch), M.purity(y[sel], ch)))
        clustering[method] = {
            "nmi": M.nmi(y, clusters),
            "purity": M.purity(y, clusters),
            "nmi_per_house": float(np.mean([p[0] for p in per_house])),
            "purity_per_house": float(np.mean([p[1] for p in per_house])),
        }
    if cluster_method not in clustering:
        raise ValueError(f"cluster_method must be one of {sorted(clustering)}, got "
                         f"{cluster_method!r}")
    sims, same, i, j = M.group_pairs(x, y, h)
    same_cat = c[i] == c[j]
    pos, neg, neg_cat = sims[same], sims[~same], sims[~same & same_cat]
    out: dict[str, Any] = {
        **clustering[cluster_method],
        "cluster_method": cluster_method,
        "clustering": clustering,
        "eval_instances": k,
        "eval_detections": int(len(y)),
        "eval_houses": int(np.unique(h).size),
        "same_instance_similarity": M.summarize(pos),
        "different_instance_similarity": M.summarize(neg),
        "different_instance_same_category_similarity": M.summarize(neg_cat),
    }
    if pos.size and neg_cat.size:
        choice = M.select_threshold(pos, neg_cat)
        out["tau_o"] = choice.threshold
        out["tau_o_choice"] = choice.as_dict()
        out["at_paper_tau_o"] = M.rates_at(pos, neg_cat, paper_tau)
        out["quantile_gap"] = M.quantile_gap(pos, neg_cat)
        out["roc_auc_same_category"] = M.roc_auc(pos, neg_cat)
    if pos.size and neg.size:
        choice = M.select_threshold(pos, neg)
        out["tau_o_all_pairs"] = choice.threshold
        out["tau_o_all_pairs_choice"] = choice.as_dict()
        out["at_paper_tau_o_all_pairs"] = M.rates_at(pos, neg, paper_tau)
        out["roc_auc_all_pairs"] = M.roc_auc(pos, neg)
    return out


def run(cfg: DictConfig, out: Path) -> dict[str, Any]:
    """The stage: data, training, checkpoint, evaluation, metrics.json (returned)."""
    from tsgm.data.object_crops import build_object_views

    quiet_lightning()
    set_threads(cfg.num_threads)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    data_cfg = ObjectDataConfig(**OmegaConf.to_container(cfg.data, resolve=True))

    t0 = time.perf_counter()
    train_views = ObjectViews(build_object_views(data_cfg, "train"))
    eval_views = ObjectViews(build_object_views(data_cfg, "eval"))
    data_s = time.perf_counter() - t0
    print(f"train: {len(train_views)} panoramas, {train_views.num_detections} detections of "
          f"{train_views.num_instances} instances; eval: {len(eval_views)} panoramas, "
          f"{eval_views.num_detections} detections of {eval_views.num_instances} instances")

    module = SupConObjectModule(OmegaConf.to_container(cfg.model, resolve=True),
                                cfg.temperature, cfg.optim, cfg.aug)
    ev = dict(cluster_method=cfg.eval.cluster_method, paper_tau=cfg.eval.paper_tau,
              batch_size=cfg.eval.batch_size, seed=cfg.seed)
    init = evaluate_object_encoder(module.encoder, eval_views, **ev) if cfg.eval.init_baseline \
        else None

    # the place sampler shards batches over ranks itself (Lightning cannot wrap it)
    trainer, logger = build_trainer(cfg, use_distributed_sampler=False)
    sampler = PlaceBatchSampler(train_views.groups(), cfg.places_per_batch, seed=cfg.seed,
                                rank=trainer.global_rank, world_size=trainer.world_size)
    loader = torch.utils.data.DataLoader(train_views, batch_sampler=sampler,
                                         collate_fn=_identity, num_workers=0)
    t0 = time.perf_counter()
    trainer.fit(module, loader)
    train_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    encoder = module.encoder
    result = evaluate_object_encoder(encoder, eval_views, **ev)
    eval_s = time.perf_counter() - t0
    metrics: dict[str, Any] = {
        **result,
        **loss_trend(module.loss_history),
        "steps": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "train_panoramas": len(train_views),
        "train_detections": train_views.num_detections,
        "train_instances": train_views.num_instances,
        "data_seconds": data_s,
        "train_seconds": train_s,
        "eval_seconds": eval_s,
        "paper": {"nmi": 0.839, "purity": 0.878, "tau_o": 0.8},
    }
    if init is not None:
        metrics["init"] = {k: init[k] for k in ("nmi", "purity", "nmi_per_house",
                                                 "purity_per_house", "tau_o") if k in init}
    meta = {"stage": "pretrain_object", **{k: metrics[k] for k in (
        "nmi", "purity", "tau_o", "tau_o_all_pairs", "eval_instances") if k in metrics},
        "eval_split": data_cfg.eval_split, "steps": metrics["steps"]}
    ckpt = write_encoder_stage(trainer, logger, cfg, out, encoder, meta, metrics)
    print(f"NMI {metrics['nmi']:.3f} purity {metrics['purity']:.3f} tau_o "
          f"{metrics.get('tau_o', float('nan')):.3f} (paper 0.839 / 0.878 / 0.8); "
          f"wrote {ckpt} and {out}/metrics.json")
    return metrics


def _identity(batch: Any) -> Any:
    return batch


@stage_main("pretrain_object")
def main(cfg: DictConfig) -> dict[str, Any]:
    """tsgm-pretrain-object: object encoder with Supervised Contrastive learning."""
    return run(cfg, run_dir())
