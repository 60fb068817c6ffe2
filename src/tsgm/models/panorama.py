"""The learned panorama RGB-D encoder of the policy (current observation and goal image).

The graph memory's node features come from *frozen* pretrained encoders (``tsgm.models.encoders``
or the training-free descriptors); this module is the policy's own, trained end to end by
behaviour cloning (and PPO). The same weights encode the current panorama ``x_t`` and the goal
panorama ``x_g`` (paper Section 3.4: both are queries of the memory attention).

Two architectures (``arch``):

* ``"resnet18"``: the original's choice, a GroupNorm ResNet18 (``tsgm.models.encoders
  .ResNet18Trunk``, from scratch) on 4-channel RGB-D, output stride 32 (a 2 x 8 map for a
  64 x 252 panorama).
* ``"small"``: a 4-layer GroupNorm CNN (output stride 16, a 4 x 16 map) that trains at a useful
  rate on two CPU cores. Its convolutions pad the width *circularly*: a panorama wraps around,
  so the left and right edges are neighbours.

Both keep the spatial layout: the map is compressed by a 1x1 convolution to
``spatial_channels`` and flattened into a linear layer. Global average pooling would make the
embedding invariant to the agent's heading, and the policy needs to know in which direction
things are (the frozen graph descriptors are heading-invariant on purpose; this one must not be).

Input: ``rgb`` uint8 ``(B, H, W, 3)`` (or float in [0, 1]) and ``depth`` metres ``(B, H, W)``;
output ``(B, out_dim)`` after a ReLU.

``paired=True`` is the *early fusion* option (as FGPrompt, NeurIPS 2023, found for ImageNav):
the goal panorama's channels are stacked onto the observation's before the first convolution,
``forward(rgb, depth, goal_rgb, goal_depth)``, so the whole trunk compares the two. (The agent
encodes the goal itself as the pair goal-goal: "what being at the goal looks like".)
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tsgm.models.encoders import ResNet18Trunk, make_norm, prepare_panorama

__all__ = ["ARCHS", "CircularConv", "PanoramaEncoder", "circular_pad_width"]

ARCHS = ("small", "resnet18")

# RGB centred on ImageNet statistics, depth (in [0, 1] after scaling) centred at 0.5
_MEAN = (0.485, 0.456, 0.406, 0.5)
_STD = (0.229, 0.224, 0.225, 0.25)


class _CircularPadWidth(torch.autograd.Function):
    """Pad the last dim circularly by ``p`` on both sides. Same values as
    ``F.pad(x, (p, p, 0, 0), mode="circular")``, with a backward that is one slice copy and two
    small in-place adds. Measured on 2 CPU cores (142 panoramas, width 32): the encoder's
    backward takes 1.13 s with F.pad's circular padding, 0.74 s with this, 0.67 s with plain
    zero padding."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, p: int) -> Tensor:
        ctx.p = p
        return torch.cat([x[..., -p:], x, x[..., :p]], -1)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:
        p = ctx.p
        g = grad[..., p:-p].clone()
        g[..., :p] += grad[..., -p:]  # the right pad is a copy of the first p columns
        g[..., -p:] += grad[..., :p]  # the left pad is a copy of the last p columns
        return g, None


def circular_pad_width(x: Tensor, p: int) -> Tensor:
    """``x`` padded circularly by ``p`` columns on each side of the last dim."""
    return _CircularPadWidth.apply(x, p) if p > 0 else x


class CircularConv(nn.Module):
    """Conv2d + GroupNorm + ReLU whose width is padded circularly (the panorama wraps around)
    and whose height is zero-padded."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, stride: int, norm: str) -> None:
        super().__init__()
        self.pad = kernel // 2
        self.conv = nn.Conv2d(in_ch, out_ch, kernel, stride, padding=(self.pad, 0), bias=False)
        self.norm = make_norm(norm, out_ch)

    def forward(self, x: Tensor) -> Tensor:
        x = circular_pad_width(x, self.pad)
        return F.relu(self.norm(self.conv(x)), inplace=True)


class PanoramaEncoder(nn.Module):
    """RGB-D panorama -> ``out_dim`` embedding (see the module docstring).

    Args:
        arch: ``"small"`` or ``"resnet18"``.
        out_dim: embedding size.
        width: channels of the first stage (ResNet18: 64 is the standard network; small: the
            stages have width x 1, 2, 2, 4).
        norm: ``"group"`` or ``"batch"`` (GroupNorm: identical behaviour at batch size 1).
        use_depth: RGB-D (4 channels) or RGB only.
        max_depth: metres mapped to 1.0 in the depth channel (clipped).
        spatial_channels: channels of the 1x1 compression before flattening the map.
        image_height, image_width: the panorama size (fixes the flattened size).
        paired: early fusion, the goal's channels stacked onto the observation's.
    """

    def __init__(
        self,
        arch: str = "small",
        out_dim: int = 128,
        width: int = 16,
        norm: str = "group",
        use_depth: bool = True,
        max_depth: float = 10.0,
        spatial_channels: int = 16,
        image_height: int = 64,
        image_width: int = 252,
        paired: bool = False,
    ) -> None:
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
        self.arch = arch
        self.out_dim = out_dim
        self.use_depth = use_depth
        self.max_depth = max_depth
        self.paired = paired
        single = 4 if use_depth else 3
        channels = 2 * single if paired else single
        if arch == "resnet18":
            self.trunk: nn.Module = ResNet18Trunk(channels, width, norm, depth=4)
            trunk_out = self.trunk.out_channels
        else:
            w = width
            self.trunk = nn.Sequential(
                CircularConv(channels, w, 5, 2, norm),
                CircularConv(w, 2 * w, 3, 2, norm),
                CircularConv(2 * w, 2 * w, 3, 2, norm),
                CircularConv(2 * w, 4 * w, 3, 2, norm),
            )
            trunk_out = 4 * w
        self.compress = nn.Sequential(
            nn.Conv2d(trunk_out, spatial_channels, 1, bias=False),
            make_norm(norm, spatial_channels),
            nn.ReLU(inplace=True),
        )
        with torch.no_grad():  # the flattened size for this panorama size
            probe = torch.zeros(1, channels, image_height, image_width)
            flat = self.compress(self.trunk(probe)).numel()
        self.fc = nn.Linear(flat, out_dim)
        self.register_buffer("mean", torch.tensor(_MEAN[:single]).view(1, -1, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(_STD[:single]).view(1, -1, 1, 1),
                             persistent=False)

    def prepare(self, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """Observations -> normalised ``(B, C, H, W)`` float input on this module's device."""
        dev = self.fc.weight.device
        x = prepare_panorama(rgb, depth if self.use_depth else None, self.max_depth, device=dev)
        return (x - self.mean) / self.std

    def forward(self, rgb: Tensor, depth: Tensor | None = None, goal_rgb: Tensor | None = None,
                goal_depth: Tensor | None = None) -> Tensor:
        if self.use_depth and depth is None:
            raise ValueError("this PanoramaEncoder takes RGB-D (use_depth=True): pass depth")
        x = self.prepare(rgb, depth)
        if self.paired:
            if goal_rgb is None:
                raise ValueError("a paired (early fusion) PanoramaEncoder needs the goal too")
            x = torch.cat([x, self.prepare(goal_rgb, goal_depth)], 1)
        x = self.compress(self.trunk(x))
        return F.relu(self.fc(x.flatten(1)))
