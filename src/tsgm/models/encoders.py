"""The two frozen encoders the graph builder needs, their ResNet18 trunks and checkpoint files.

* :class:`ObjectEncoder` (object nodes, Appendix B "Object node"): a ResNet18 trunk up to conv4
  (``layer3``), ``torchvision.ops.roi_align`` on each detection box, an MLP to ``embed_dim``
  (32) and L2 normalisation -> the visual feature ``F^o`` compared against ``tau_o``. The COCO
  category is encoded by a two-layer network and concatenated for the node state
  (:meth:`ObjectEncoder.node_state`). Trained by ``tsgm-pretrain-object`` (SupCon).
* :class:`ImageEncoder` (image nodes): a full ResNet18 (to ``layer4``), global average pooling, a
  two-layer head to ``embed_dim`` (512) and L2 normalisation -> the feature ``F^i`` compared
  against ``tau_i``. Trained by ``tsgm-pretrain-image`` (PCL-style, no labels).

Inputs are ``(B, C, H, W)`` float tensors: RGB in [0, 1], plus (image encoder with
``use_depth``) a depth channel in metres divided by ``max_depth`` and clipped to [0, 1];
:func:`prepare_panorama` (or the encoders' ``prepare``) builds them from the env's uint8
``(H, W, 3)`` / float ``(H, W)`` observations. Mean/std normalisation happens inside.

Why the object trunk runs at output stride 8: a panorama is only 64 px high and the smallest
detections are ~3 x 4 px. A stock ResNet18 conv4 is stride 16, a 4 x 16 map, so most boxes would
cover less than one feature cell and their ROI features would be mostly the neighbours'. Like
DeepLab, ``output_stride=8`` keeps conv4's layers and weights shape but replaces its stride by a
dilation of 2 (receptive field unchanged), giving an 8 x 32 map at ~1.6x the cost of stride 16
(trunk forward + backward on 2 CPU threads: 46 vs 74 panoramas/s; dropping the stem max-pool
instead measured ~3.4x). ``output_stride=16`` is the literal paper architecture.

Why GroupNorm by default: the frozen encoders later run on single panoramas inside the graph
builder and BC/PPO loops, from houses they were not trained on; GroupNorm behaves identically in
training and inference (no running statistics to drift, no dependence on batch size or on how a
batch mixes houses). ``norm="batch"`` is available.

Checkpoints are plain dicts (``torch.load(path, weights_only=True)`` loads them): ``format``,
``format_version``, ``kind`` ("object" | "image"), ``config`` (the constructor arguments,
primitives only), ``state_dict`` and ``meta`` (metrics and thresholds measured by the stage).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import roi_align

from tsgm.models.precision import exact_float32

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "ImageEncoder",
    "ObjectEncoder",
    "ResNet18Trunk",
    "SharedEncoder",
    "load_image_encoder",
    "load_object_encoder",
    "load_shared_encoder",
    "check_backbone_pair",
    "load_encoder",
    "make_norm",
    "prepare_panorama",
    "read_checkpoint",
    "save_encoder",
]

CHECKPOINT_FORMAT = "tsgm-encoder"
CHECKPOINT_VERSION = 1
NUM_COCO_CATEGORIES = 91  # COCO ids 1..90 plus 0 = background / padding

# ImageNet statistics for RGB; depth (already in [0, 1]) is centred at 0.5.
_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)


def make_norm(kind: str, channels: int) -> nn.Module:
    """A normalisation layer: ``"group"`` (GroupNorm, 32 groups or fewer when ``channels`` is
    not divisible by 32) or ``"batch"`` (BatchNorm2d)."""
    if kind == "group":
        return nn.GroupNorm(math.gcd(32, channels), channels)
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    raise ValueError(f"norm must be 'group' or 'batch', got {kind!r}")


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with optional dilation (torchvision's has none)."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        stride: int,
        dilation: int,
        first_dilation: int,
        norm: str,
    ) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(
            in_ch, out_ch, 3, stride, padding=first_dilation, dilation=first_dilation, bias=False
        )
        self.bn1 = make_norm(norm, out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn2 = make_norm(norm, out_ch)
        # Zero-init the last norm's scale: each block starts as the identity (Goyal et al. 2017),
        # which makes from-scratch training noticeably more stable.
        nn.init.zeros_(self.bn2.weight)
        self.downsample: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), make_norm(norm, out_ch)
            )

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.downsample(x), inplace=True)


class ResNet18Trunk(nn.Module):
    """ResNet18 body (He et al. 2016) from scratch: stem + ``layer1`` .. ``layer<depth>``.

    Args:
        in_channels: input channels (3 RGB, 4 RGB-D).
        width: channels of ``layer1`` (64 is ResNet18; the stages have width x 1, 2, 4, 8).
        norm: ``"group"`` or ``"batch"``.
        depth: last stage kept: 3 = conv4_x (``layer3``, 4*width channels), 4 = conv5_x.
        output_stride: total stride of the output; stages whose stride would exceed it are
            dilated instead (DeepLab). ``None``: the natural stride (16 for depth 3, 32 for 4).

    ``forward(x (B, C, H, W)) -> (B, out_channels, ceil(H / stride), ceil(W / stride))``.
    """

    def __init__(
        self,
        in_channels: int = 3,
        width: int = 64,
        norm: str = "group",
        depth: int = 4,
        output_stride: int | None = None,
    ) -> None:
        super().__init__()
        if depth not in (3, 4):
            raise ValueError(f"depth must be 3 (conv4) or 4 (conv5), got {depth}")
        natural = 4 * 2 ** (depth - 1)
        output_stride = natural if output_stride is None else int(output_stride)
        if output_stride not in (4, 8, 16, 32) or output_stride > natural:
            raise ValueError(
                f"output_stride must be a power of two in [4, {natural}] for depth {depth}, "
                f"got {output_stride}"
            )
        if width < 1:
            raise ValueError(f"width must be >= 1, got {width}")
        self.conv1 = nn.Conv2d(in_channels, width, 7, 2, 3, bias=False)
        self.bn1 = make_norm(norm, width)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        stride, dilation = 4, 1
        layers = []
        in_ch = width
        for i in range(depth):
            out_ch = width * 2**i
            s = 1 if i == 0 else 2
            first_dilation = dilation
            if stride * s > output_stride:  # dilate instead of striding
                dilation *= s
                s = 1
            stride *= s
            layers.append(
                nn.Sequential(
                    BasicBlock(in_ch, out_ch, s, dilation, first_dilation, norm),
                    BasicBlock(out_ch, out_ch, 1, dilation, dilation, norm),
                )
            )
            in_ch = out_ch
        self.layers = nn.ModuleList(layers)
        self.out_channels = in_ch
        self.stride = stride
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x)), inplace=True))
        for layer in self.layers:
            x = layer(x)
        return x


def _normalise_input(x: Tensor, channels: int) -> Tensor:
    if x.dim() != 4 or x.shape[1] != channels:
        raise ValueError(f"expected input (B, {channels}, H, W), got {tuple(x.shape)}")
    mean = torch.tensor(_RGB_MEAN + (0.5,) * (channels - 3), device=x.device, dtype=x.dtype)
    std = torch.tensor(_RGB_STD + (0.25,) * (channels - 3), device=x.device, dtype=x.dtype)
    return (x - mean[:, None, None]) / std[:, None, None]


def prepare_panorama(
    rgb: np.ndarray | Tensor,
    depth: np.ndarray | Tensor | None = None,
    max_depth: float = 10.0,
    device: torch.device | str | None = None,
) -> Tensor:
    """Env observations -> encoder input.

    ``rgb``: uint8 ``(H, W, 3)`` or ``(B, H, W, 3)``; ``depth`` (optional): metres ``(H, W)`` or
    ``(B, H, W)``. Returns float32 ``(B, 3 or 4, H, W)``: RGB / 255 and depth / ``max_depth``
    clipped to [0, 1].
    """
    rgb_t = torch.as_tensor(rgb, device=device)
    if rgb_t.dim() == 3:
        rgb_t = rgb_t[None]
    if rgb_t.dim() != 4 or rgb_t.shape[-1] != 3:
        raise ValueError(f"rgb must be (H, W, 3) or (B, H, W, 3), got {tuple(rgb_t.shape)}")
    x = rgb_t.permute(0, 3, 1, 2).float()
    if rgb_t.dtype == torch.uint8:
        x = x / 255.0
    if depth is None:
        return x.contiguous()
    d = torch.as_tensor(depth, device=x.device).float()
    if d.dim() == 2:
        d = d[None]
    if d.shape != (x.shape[0], x.shape[2], x.shape[3]):
        raise ValueError(f"depth shape {tuple(d.shape)} does not match rgb {tuple(rgb_t.shape)}")
    d = (d / max_depth).clamp_(0.0, 1.0)
    return torch.cat([x, d[:, None]], 1).contiguous()


class _Encoder(nn.Module):
    """Shared plumbing: the constructor arguments as ``config`` (for checkpoints)."""

    kind: str = ""
    config: dict[str, Any]

    def _remember(self, **config: Any) -> None:
        self.config = dict(config)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device


class ObjectEncoder(_Encoder):
    """Object features by ROI-align on a ResNet18 conv4 map, and object node states.

    Args:
        embed_dim: size D of the visual feature (L2-normalised).
        width: ResNet18 width (64 = the standard network).
        norm: ``"group"`` or ``"batch"``.
        output_stride: stride of the conv4 map, 8 (dilated, default) or 16 (stock).
        roi_size: ROI-align output is ``roi_size x roi_size`` cells per box.
        hidden_dim: hidden width of the MLP from the flattened ROI to D.
        num_categories: category vocabulary, COCO ids 0..90 (0 = background / padding).
        category_hidden, category_dim: the two-layer category network's widths.

    Shapes: ``forward(images (B, 3, H, W), boxes (B, K, 4) [x0, y0, x1, y1] px, mask (B, K))
    -> (B, K, embed_dim)``, zero rows where ``mask`` is false; ``embed_rois(images, rois (R, 5)
    [batch_index, x0, y0, x1, y1]) -> (R, embed_dim)``; ``embed_categories(c (...)) ->
    (..., category_dim)``; ``node_state(images, boxes, categories, mask) -> (B, K, node_dim)``
    with ``node_dim = embed_dim + category_dim``.
    """

    kind = "object"

    def __init__(
        self,
        embed_dim: int = 32,
        width: int = 64,
        norm: str = "group",
        output_stride: int = 8,
        roi_size: int = 3,
        hidden_dim: int = 512,
        num_categories: int = NUM_COCO_CATEGORIES,
        category_hidden: int = 32,
        category_dim: int = 32,
    ) -> None:
        super().__init__()
        self._remember(
            embed_dim=embed_dim, width=width, norm=norm, output_stride=output_stride,
            roi_size=roi_size, hidden_dim=hidden_dim, num_categories=num_categories,
            category_hidden=category_hidden, category_dim=category_dim,
        )
        if output_stride not in (8, 16):
            raise ValueError(f"output_stride must be 8 or 16, got {output_stride}")
        self.embed_dim = embed_dim
        self.roi_size = roi_size
        self.num_categories = num_categories
        self.category_dim = category_dim
        self.trunk = ResNet18Trunk(3, width, norm, depth=3, output_stride=output_stride)
        self.head = _object_head(self.trunk.out_channels, roi_size, hidden_dim, embed_dim)
        self.category_encoder = _category_network(num_categories, category_hidden, category_dim)

    @property
    def node_dim(self) -> int:
        return self.embed_dim + self.category_dim

    def prepare(self, rgb: np.ndarray | Tensor) -> Tensor:
        """uint8 ``(H, W, 3)`` / ``(B, H, W, 3)`` panoramas -> input on this encoder's device."""
        return prepare_panorama(rgb, device=self.device)

    def feature_map(self, images: Tensor) -> Tensor:
        """The conv4 map ``(B, 4 * width, H / s, W / s)`` of ``images`` (B, 3, H, W) in [0, 1]."""
        return self.trunk(_normalise_input(images, 3))

    def pool_rois(self, fmap: Tensor, rois: Tensor) -> Tensor:
        """Embeddings ``(R, embed_dim)`` of ``rois`` (R, 5) on a precomputed conv4 map."""
        return _roi_embeddings(fmap, rois, self.head, self.roi_size, 1.0 / self.trunk.stride)

    def embed_rois(self, images: Tensor, rois: Tensor) -> Tensor:
        """Embeddings ``(R, embed_dim)`` for ``rois`` (R, 5) = [batch index, x0, y0, x1, y1]."""
        return self.pool_rois(self.feature_map(images), rois)

    def forward(self, images: Tensor, boxes: Tensor, mask: Tensor | None = None) -> Tensor:
        """Visual features ``(B, K, embed_dim)`` of padded detections; zeros where masked."""
        return _padded_objects(self.feature_map(images), boxes, mask, self.embed_dim,
                               self.pool_rois)

    def embed_categories(self, categories: Tensor) -> Tensor:
        """Category embeddings ``(..., category_dim)`` of COCO ids ``(...)`` in [0, 90]."""
        return _embed_categories(self.category_encoder, self.num_categories, categories)

    def node_state(
        self,
        images: Tensor,
        boxes: Tensor,
        categories: Tensor,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Object node states ``[F^o || category embedding]`` ``(B, K, node_dim)``; zero rows
        where ``mask`` is false. (The detection score, the third part of the paper's node, is
        kept by the graph builder alongside.)"""
        feat = self.forward(images, boxes, mask)
        cat = self.embed_categories(categories)
        if mask is not None:
            cat = cat * mask.to(cat.dtype)[..., None]
        return torch.cat([feat, cat.to(feat.dtype)], -1)


class ImageEncoder(_Encoder):
    """Panorama similarity features: ResNet18, global average pool, two-layer head, L2 norm.

    Args:
        embed_dim: output size (512).
        width: ResNet18 width (64 = the standard network; pooled features are 8 * width).
        norm: ``"group"`` or ``"batch"``.
        hidden_dim: hidden width of the two-layer head.
        use_depth: take RGB-D (4 channels) instead of RGB.
        max_depth: metres mapped to 1.0 in the depth channel (see :func:`prepare_panorama`).

    Shapes: ``forward(x (B, 3 or 4, H, W)) -> (B, embed_dim)`` L2-normalised;
    ``features(x) -> (B, 8 * width)`` (pooled trunk output, before the head).
    """

    kind = "image"

    def __init__(
        self,
        embed_dim: int = 512,
        width: int = 64,
        norm: str = "group",
        hidden_dim: int = 512,
        use_depth: bool = False,
        max_depth: float = 10.0,
    ) -> None:
        super().__init__()
        self._remember(
            embed_dim=embed_dim, width=width, norm=norm, hidden_dim=hidden_dim,
            use_depth=use_depth, max_depth=max_depth,
        )
        self.embed_dim = embed_dim
        self.use_depth = use_depth
        self.max_depth = max_depth
        self.in_channels = 4 if use_depth else 3
        self.trunk = ResNet18Trunk(self.in_channels, width, norm, depth=4)
        c = self.trunk.out_channels
        self.head = nn.Sequential(
            nn.Linear(c, hidden_dim), nn.ReLU(inplace=True), nn.Linear(hidden_dim, embed_dim)
        )

    def prepare(self, rgb: np.ndarray | Tensor, depth: np.ndarray | Tensor | None = None) -> Tensor:
        """Observations -> input on this encoder's device (depth required iff ``use_depth``)."""
        return _prepare_rgbd(self, rgb, depth)

    def features(self, x: Tensor) -> Tensor:
        return self.trunk(_normalise_input(x, self.in_channels)).mean((2, 3))

    def forward(self, x: Tensor) -> Tensor:
        return F.normalize(self.head(self.features(x)), dim=-1)


class SharedEncoder(_Encoder):
    """Both graph encoders on one trunk: one backbone pass per panorama (issue 15).

    The trunk (stem + ``layer1`` .. ``layer3`` of a ResNet18 of the given ``width``, at
    ``output_stride`` 8 by default, on RGB or RGB-D) gives one feature map. The object
    features are ROI-aligned on it exactly as in :class:`ObjectEncoder` (``head``, an MLP to
    ``object_dim``, L2 norm; ``category_encoder`` for the node state). The image feature reads
    the same map: an optional extra ResNet stage (``image_stage``: two basic blocks, stride 2,
    twice the channels, the role of ``layer4``), global average pooling and a two-layer head to
    ``image_dim`` (L2 norm), as :class:`ImageEncoder`. ``image_dim=0`` builds the object part
    alone (what ``tsgm-pretrain-object model.arch=shared`` trains; ``tsgm-pretrain-image
    backbone_checkpoint=...`` then adds the image branch on the frozen trunk).

    ``input_scale`` < 1 resizes the panorama (bilinear, antialiased) before the trunk; boxes
    stay in the original pixels (``roi_align``'s ``spatial_scale`` absorbs the factor).

    Shapes: ``encode(x (B, C, H, W), boxes (B, K, 4), mask (B, K)) -> (images (B, image_dim),
    objects (B, K, object_dim))`` from one trunk pass; ``forward(x) -> (B, image_dim)``;
    ``embed_rois(x, rois (R, 5)) -> (R, object_dim)``. ``x`` is :meth:`prepare`'s output:
    RGB in [0, 1] (+ depth / ``max_depth``).
    """

    kind = "shared"

    def __init__(
        self,
        width: int = 32,
        norm: str = "group",
        use_depth: bool = True,
        max_depth: float = 10.0,
        output_stride: int = 8,
        input_scale: float = 1.0,
        roi_size: int = 3,
        object_dim: int = 32,
        object_hidden: int = 512,
        image_dim: int = 512,
        image_hidden: int = 512,
        image_stage: bool = True,
        num_categories: int = NUM_COCO_CATEGORIES,
        category_hidden: int = 32,
        category_dim: int = 32,
    ) -> None:
        super().__init__()
        self._remember(
            width=width, norm=norm, use_depth=use_depth, max_depth=max_depth,
            output_stride=output_stride, input_scale=input_scale, roi_size=roi_size,
            object_dim=object_dim, object_hidden=object_hidden, image_dim=image_dim,
            image_hidden=image_hidden, image_stage=image_stage, num_categories=num_categories,
            category_hidden=category_hidden, category_dim=category_dim,
        )
        if output_stride not in (8, 16):
            raise ValueError(f"output_stride must be 8 or 16, got {output_stride}")
        if not 0.0 < input_scale <= 1.0:
            raise ValueError(f"input_scale must be in (0, 1], got {input_scale}")
        if image_dim < 0:
            raise ValueError(f"image_dim must be >= 0 (0: no image branch), got {image_dim}")
        self.use_depth = use_depth
        self.max_depth = max_depth
        self.in_channels = 4 if use_depth else 3
        self.input_scale = float(input_scale)
        self.roi_size = roi_size
        self.embed_dim = object_dim  # the object feature's size (ObjectEncoder's name)
        self.object_dim = object_dim
        self.image_dim = image_dim
        self.num_categories = num_categories
        self.category_dim = category_dim
        self.trunk = ResNet18Trunk(self.in_channels, width, norm, depth=3,
                                   output_stride=output_stride)
        c = self.trunk.out_channels
        self.head = _object_head(c, roi_size, object_hidden, object_dim)
        self.category_encoder = _category_network(num_categories, category_hidden, category_dim)
        self.image_stage: nn.Module | None = None
        self.image_head: nn.Module | None = None
        if image_dim:
            ci = c
            if image_stage:
                ci = 2 * c
                self.image_stage = nn.Sequential(
                    BasicBlock(c, ci, 2, 1, 1, norm), BasicBlock(ci, ci, 1, 1, 1, norm))
                for m in self.image_stage.modules():
                    if isinstance(m, nn.Conv2d):
                        nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            self.image_head = nn.Sequential(
                nn.Linear(ci, image_hidden), nn.ReLU(inplace=True),
                nn.Linear(image_hidden, image_dim))

    @property
    def has_image_branch(self) -> bool:
        return self.image_head is not None

    @property
    def node_dim(self) -> int:
        return self.object_dim + self.category_dim

    def backbone_config(self) -> dict[str, Any]:
        """The arguments that determine the trunk and the object part (what a backbone
        checkpoint must agree on with the image stage's config)."""
        keys = ("width", "norm", "use_depth", "max_depth", "output_stride", "input_scale",
                "roi_size", "object_dim", "object_hidden", "num_categories",
                "category_hidden", "category_dim")
        return {k: self.config[k] for k in keys}

    def backbone_parameters(self) -> list[nn.Parameter]:
        """Trunk, object head and category network: what the object stage trains."""
        return [*self.trunk.parameters(), *self.head.parameters(),
                *self.category_encoder.parameters()]

    def prepare(self, rgb: np.ndarray | Tensor, depth: np.ndarray | Tensor | None = None
                ) -> Tensor:
        """Observations -> input on this encoder's device (depth required iff ``use_depth``)."""
        return _prepare_rgbd(self, rgb, depth)

    def feature_map(self, x: Tensor) -> Tensor:
        """The trunk's map ``(B, 4 * width, ~H s / stride, ~W s / stride)`` of prepared input."""
        x = _normalise_input(x, self.in_channels)
        if self.input_scale != 1.0:
            x = F.interpolate(x, scale_factor=self.input_scale, mode="bilinear",
                              align_corners=False, antialias=True)
        return self.trunk(x)

    def objects_from_map(self, fmap: Tensor, rois: Tensor) -> Tensor:
        """Object embeddings ``(R, object_dim)`` of ``rois`` (R, 5) [b, x0, y0, x1, y1] in the
        original pixels, on a precomputed map."""
        return _roi_embeddings(fmap, rois, self.head, self.roi_size,
                               self.input_scale / self.trunk.stride)

    def images_from_map(self, fmap: Tensor) -> Tensor:
        """Image embeddings ``(B, image_dim)`` from a precomputed map."""
        if self.image_head is None:
            raise RuntimeError("this SharedEncoder has no image branch (image_dim=0): train "
                               "one with tsgm-pretrain-image backbone_checkpoint=...")
        if self.image_stage is not None:
            fmap = self.image_stage(fmap)
        return F.normalize(self.image_head(fmap.mean((2, 3))), dim=-1)

    def embed_rois(self, x: Tensor, rois: Tensor) -> Tensor:
        return self.objects_from_map(self.feature_map(x), rois)

    def forward(self, x: Tensor) -> Tensor:
        return self.images_from_map(self.feature_map(x))

    def encode(self, x: Tensor, boxes: Tensor, mask: Tensor | None = None,
               images: bool = True) -> tuple[Tensor | None, Tensor]:
        """One trunk pass: ``(image features (B, image_dim) or None, object features
        (B, K, object_dim), zero rows where ``mask`` is false)``."""
        fmap = self.feature_map(x)
        img = self.images_from_map(fmap) if images else None
        return img, _padded_objects(fmap, boxes, mask, self.object_dim, self.objects_from_map)

    def embed_categories(self, categories: Tensor) -> Tensor:
        return _embed_categories(self.category_encoder, self.num_categories, categories)


def _object_head(channels: int, roi_size: int, hidden: int, dim: int) -> nn.Module:
    """The MLP from a flattened ``roi_size x roi_size`` ROI of ``channels`` to ``dim``."""
    return nn.Sequential(nn.Linear(channels * roi_size * roi_size, hidden),
                         nn.ReLU(inplace=True), nn.Linear(hidden, dim))


def _category_network(num_categories: int, hidden: int, dim: int) -> nn.Module:
    """Two layers over one-hot COCO ids: an embedding table is the first linear layer."""
    return nn.Sequential(nn.Embedding(num_categories, hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, dim))


def _roi_embeddings(fmap: Tensor, rois: Tensor, head: nn.Module, roi_size: int,
                    spatial_scale: float) -> Tensor:
    """L2-normalised ``head`` embeddings (R, D) of ``rois`` (R, 5) ROI-aligned on ``fmap``.

    The pooling runs in float32 with autocast off whatever ``fmap``'s dtype: ROIs in bf16
    would round box coordinates (8 mantissa bits: 0.5 px at 100) and batch indices above 256
    (301 becomes 300, another image's feature map). The head may then run under autocast."""
    with exact_float32(fmap.device.type):
        pooled = roi_align(
            fmap.float(), rois.float(), output_size=roi_size, spatial_scale=spatial_scale,
            sampling_ratio=2,
            aligned=True,  # box edges are continuous pixel coordinates ([x0, x1) exclusive)
        )
    return F.normalize(head(pooled.flatten(1)), dim=-1)


def _prepare_rgbd(encoder: Any, rgb: np.ndarray | Tensor, depth: np.ndarray | Tensor | None
                  ) -> Tensor:
    """``prepare`` of an encoder with ``use_depth`` / ``max_depth``: the input on its device."""
    if encoder.use_depth and depth is None:
        raise ValueError(f"this {type(encoder).__name__} was built with use_depth=True: "
                         "pass depth")
    return prepare_panorama(rgb, depth if encoder.use_depth else None, encoder.max_depth,
                            device=encoder.device)


def _padded_objects(fmap: Tensor, boxes: Tensor, mask: Tensor | None, dim: int, pool: Any
                    ) -> Tensor:
    """``pool(fmap, rois)`` of the valid (b, k) boxes, scattered into (B, K, dim) zeros."""
    B, K = boxes.shape[:2]
    valid = (torch.ones(B, K, dtype=torch.bool, device=boxes.device) if mask is None
             else mask.to(torch.bool))
    out = boxes.new_zeros(B, K, dim, dtype=fmap.dtype)
    b, k = valid.nonzero(as_tuple=True)
    if b.numel() == 0:
        return out
    rois = torch.cat([b[:, None].to(boxes.dtype), boxes[b, k]], 1)
    out[b, k] = pool(fmap, rois).to(out.dtype)
    return out


def _embed_categories(net: nn.Module, num_categories: int, categories: Tensor) -> Tensor:
    categories = categories.long()
    if categories.numel() and (
        int(categories.min()) < 0 or int(categories.max()) >= num_categories
    ):
        raise ValueError(
            f"category ids must be in [0, {num_categories - 1}], got "
            f"[{int(categories.min())}, {int(categories.max())}]"
        )
    return net(categories)


# ---------------------------------------------------------------------------- checkpoints


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


_KINDS: dict[str, type[_Encoder]] = {"object": ObjectEncoder, "image": ImageEncoder,
                                     "shared": SharedEncoder}


def _primitive(value: Any, where: str) -> Any:
    """``value`` as JSON-like primitives (what ``torch.load(weights_only=True)`` accepts)."""
    if isinstance(value, Mapping):
        return {str(k): _primitive(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_primitive(v, f"{where}[]") for v in value]
    if isinstance(value, (np.generic, Tensor)) and np.ndim(value) == 0:
        value = value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"{where}: {type(value).__name__} is not a primitive (str/int/float/...)")


def save_encoder(
    encoder: _Encoder, path: str | Path, meta: Mapping[str, Any] | None = None
) -> Path:
    """Write ``encoder`` as a plain-dict checkpoint (weights-only loadable); returns the path."""
    if encoder.kind not in _KINDS:
        raise TypeError(f"not a tsgm encoder: {type(encoder).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "kind": encoder.kind,
        "config": _primitive(encoder.config, "config"),
        "state_dict": {k: v.detach().cpu().clone() for k, v in encoder.state_dict().items()},
        "meta": _primitive(dict(meta or {}), "meta"),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Load and validate a checkpoint dict (``kind`` checked when given); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"encoder checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle / zip errors of many types
        raise CheckpointError(
            f"{path}: not a readable weights-only torch checkpoint ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''})"
        ) from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(
            f"{path}: not a tsgm encoder checkpoint (format {found!r}, expected "
            f"{CHECKPOINT_FORMAT!r}; save it with tsgm.models.encoders.save_encoder)"
        )
    if ckpt.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format_version {ckpt.get('format_version')!r}, this code reads "
            f"{CHECKPOINT_VERSION}"
        )
    for key, typ in (("kind", str), ("config", dict), ("state_dict", dict), ("meta", dict)):
        if not isinstance(ckpt.get(key), typ):
            raise CheckpointError(f"{path}: field {key!r} missing or not a {typ.__name__}")
    if ckpt["kind"] not in _KINDS:
        raise CheckpointError(f"{path}: unknown encoder kind {ckpt['kind']!r}")
    if kind is not None and ckpt["kind"] != kind:
        raise CheckpointError(
            f"{path}: holds an {ckpt['kind']!r} encoder, expected an {kind!r} encoder"
        )
    return ckpt


def _build(path: Path, ckpt: dict[str, Any]) -> _Encoder:
    cls = _KINDS[ckpt["kind"]]
    try:
        encoder = cls(**ckpt["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: config {ckpt['config']} does not build a "
                              f"{cls.__name__}: {err}") from err
    own = encoder.state_dict()
    saved = ckpt["state_dict"]
    missing = sorted(set(own) - set(saved))
    unexpected = sorted(set(saved) - set(own))
    shapes = [
        f"{k}: checkpoint {tuple(saved[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in saved and tuple(saved[k].shape) != tuple(own[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    if unexpected:
        problems.append(
            f"unexpected keys {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}"
        )
    if shapes:
        problems.append(f"shape mismatch {shapes[:3]}{' ...' if len(shapes) > 3 else ''}")
    if problems:
        raise CheckpointError(
            f"{path}: state_dict does not match a {cls.__name__}{ckpt['config']}: "
            + "; ".join(problems)
        )
    encoder.load_state_dict(saved)
    encoder.checkpoint_meta = ckpt["meta"]  # type: ignore[attr-defined]
    return encoder


def _load(path: str | Path, kind: str | None, map_location: Any, freeze: bool) -> _Encoder:
    path = Path(path)
    encoder = _build(path, read_checkpoint(path, kind)).to(map_location)
    if freeze:
        encoder.eval().requires_grad_(False)
    return encoder


def load_object_encoder(
    path: str | Path, map_location: torch.device | str = "cpu", freeze: bool = True
) -> ObjectEncoder:
    """Build an :class:`ObjectEncoder` from a checkpoint's config and load its weights.

    ``freeze`` (default): eval mode, no gradients. The stage's measured metrics (``tau_o``,
    NMI, purity ...) are in ``encoder.checkpoint_meta``. A missing file raises
    FileNotFoundError; a wrong kind, a shape mismatch or missing keys raise
    :class:`CheckpointError`, each naming the file.
    """
    return _load(path, "object", map_location, freeze)  # type: ignore[return-value]


def load_image_encoder(
    path: str | Path, map_location: torch.device | str = "cpu", freeze: bool = True
) -> ImageEncoder:
    """Build an :class:`ImageEncoder` from a checkpoint (see :func:`load_object_encoder`)."""
    return _load(path, "image", map_location, freeze)  # type: ignore[return-value]


def load_shared_encoder(
    path: str | Path, map_location: torch.device | str = "cpu", freeze: bool = True
) -> SharedEncoder:
    """Build a :class:`SharedEncoder` from a checkpoint (see :func:`load_object_encoder`)."""
    return _load(path, "shared", map_location, freeze)  # type: ignore[return-value]


def load_encoder(
    path: str | Path, map_location: torch.device | str = "cpu", freeze: bool = True
) -> _Encoder:
    """Whichever encoder a checkpoint holds (its ``kind``: an ObjectEncoder, ImageEncoder or
    SharedEncoder), from one read of the file (see :func:`load_object_encoder`)."""
    return _load(path, None, map_location, freeze)


def check_backbone_pair(image_checkpoint: str | Path, object_checkpoint: str | Path | None,
                        meta: Mapping[str, Any] | None = None) -> None:
    """With a shared-backbone ``image_checkpoint`` (its own object head), the object
    checkpoint must be absent, the same file, or the object-stage checkpoint the image stage
    was built on (the sha256 its meta records; ``meta``: that checkpoint's, when already
    loaded); anything else raises :class:`CheckpointError` naming both files."""
    from tsgm.data.shards import sha256_file

    if object_checkpoint is None or str(object_checkpoint) == "":
        return
    img, obj = Path(image_checkpoint), Path(object_checkpoint)
    if not obj.is_file():
        raise FileNotFoundError(f"object checkpoint {obj} does not exist")
    if img.resolve() == obj.resolve():
        return
    if meta is None:
        meta = read_checkpoint(img, "shared")["meta"]
    recorded = meta.get("backbone_sha256")
    if recorded and sha256_file(obj) == recorded:
        return
    raise CheckpointError(
        f"object checkpoint {obj} is not the backbone of the shared encoder {img} (which was "
        f"built on {meta.get('backbone_checkpoint', 'an unrecorded file')}, sha256 "
        f"{str(recorded)[:12]}...): with a shared-backbone image checkpoint pass the same file "
        "as object_checkpoint, or null"
    )
