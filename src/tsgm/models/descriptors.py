"""Training-free descriptors for the graph builder: a heading-invariant panorama descriptor and
a colour/shape object descriptor.

They are *not* the paper's encoders (those are trained by ``tsgm-pretrain-image`` and
``tsgm-pretrain-object``); they exist so the graph memory can be built, visualised and tested
before any training, and as a no-learning baseline for the similarity thresholds.

Panorama descriptor: the panorama is averaged into ``rows`` horizontal bands; along each band
(a circular signal, since the panorama wraps around) the magnitudes of the first ``harmonics``
Fourier coefficients are taken. A turn in place circularly shifts the panorama, which leaves
Fourier magnitudes unchanged, so the descriptor depends on *where* the agent is, not where it
looks. Channels: RGB (0..1) and depth (clipped at ``max_depth``, scaled to 0..1).

Object descriptor: mean and standard deviation of the crop's RGB, the box's aspect ratio and
its relative height in the panorama; the category is not included (the graph builder compares
categories itself).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PanoramaDescriptor(nn.Module):
    """Heading-invariant band-spectrum descriptor; call :meth:`fit` on panoramas from training
    houses first (it subtracts their mean spectrum, without which all indoor panoramas look
    alike: cosine ~0.9 for any pair). Measured on 300 random poses of test house 3000 after
    fitting on training houses: nearest neighbour within 1 m for 96 % of poses."""

    def __init__(self, rows: int = 4, harmonics: int = 6, max_depth: float = 8.0,
                 dc_weight: float = 0.3) -> None:
        super().__init__()
        self.rows, self.harmonics, self.max_depth = rows, harmonics, max_depth
        self.dc_weight = dc_weight
        self.register_buffer("mean", torch.zeros(self.dim))

    @property
    def dim(self) -> int:
        return 4 * self.rows * self.harmonics

    def spectrum(self, rgb: Tensor, depth: Tensor) -> Tensor:
        x = torch.cat([rgb.float() / 255.0,
                       (depth.float().clamp(0, self.max_depth) / self.max_depth)[..., None]], -1)
        b, h, w, c = x.shape
        bands = x[:, : h - h % self.rows].reshape(b, self.rows, -1, w, c).mean(2)  # (B,R,W,C)
        spec = torch.fft.rfft(bands, dim=2).abs()[:, :, : self.harmonics] / w  # (B,R,K,C)
        spec[:, :, 0] *= self.dc_weight
        return spec.reshape(b, -1)

    @torch.no_grad()
    def fit(self, rgb: Tensor, depth: Tensor) -> PanoramaDescriptor:
        self.mean.copy_(self.spectrum(rgb, depth).mean(0))
        return self

    def forward(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """rgb (B, H, W, 3) uint8, depth (B, H, W) metres -> (B, dim) L2-normalised."""
        return nn.functional.normalize(self.spectrum(rgb, depth) - self.mean, dim=-1)


class ObjectDescriptor(nn.Module):
    dim = 8

    def forward(self, rgb: Tensor, boxes: Tensor, mask: Tensor,
                depth: Tensor | None = None) -> Tensor:
        """rgb (B, H, W, 3) uint8, boxes (B, K, 4) px, mask (B, K) -> (B, K, 8) normalised
        (zeros where ``mask`` is False); ``depth`` is not read (the graph object encoders'
        common signature)."""
        b, k = boxes.shape[:2]
        h = rgb.shape[1]
        out = torch.zeros(b, k, self.dim)
        img = rgb.float() / 255.0
        for i in range(b):
            for j in torch.nonzero(mask[i]).flatten().tolist():
                x0, y0, x1, y1 = boxes[i, j].round().long().tolist()
                crop = img[i, max(y0, 0) : max(y1, y0 + 1), max(x0, 0) : max(x1, x0 + 1)]
                pix = crop.reshape(-1, 3)
                bw, bh = max(x1 - x0, 1), max(y1 - y0, 1)
                out[i, j] = torch.cat([
                    pix.mean(0) - 0.5, pix.std(0, unbiased=False),
                    torch.tensor([0.2 * torch.log(torch.tensor(bh / bw)).item(), bh / h - 0.5]),
                ])
        return nn.functional.normalize(out, dim=-1) * mask[..., None]
