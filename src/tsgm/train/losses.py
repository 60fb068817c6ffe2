"""Contrastive losses of the two pretraining stages and PCL's prototype estimation.

* :func:`supcon_loss` - Supervised Contrastive loss (Khosla et al. 2020, eq. 2, "L_out"), used
  by ``tsgm-pretrain-object`` with object instance ids as labels.
* :func:`info_nce_loss` - in-batch instance contrast of two views (NT-Xent, SimCLR), the
  instance term of our PCL relative in ``tsgm-pretrain-image``.
* :func:`proto_nce_loss`, :func:`spherical_kmeans`, :func:`estimate_concentration` - the
  prototype term of PCL (Li et al. 2021, ProtoNCE, eq. 11-12): k-means prototypes at several
  granularities, each with its own concentration (temperature) ``phi``.

All inputs are L2-normalised embeddings; all losses are means over anchors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from tsgm.models.precision import exact_float32

__all__ = [
    "Prototypes",
    "estimate_concentration",
    "info_nce_loss",
    "proto_nce_loss",
    "spherical_kmeans",
    "supcon_loss",
]


def supcon_loss(features: Tensor, labels: Tensor, temperature: float = 0.1) -> Tensor:
    """Supervised Contrastive loss ``L_out`` (Khosla et al. 2020, eq. 2).

    For anchor ``i`` with positives ``P(i)`` (other rows with its label) and all other rows
    ``A(i)``: ``-1/|P(i)| sum_p log(exp(z_i.z_p / t) / sum_a exp(z_i.z_a / t))``, averaged over
    the anchors that have at least one positive (others contribute nothing; with none at all the
    loss is 0, still differentiable).

    Args:
        features: ``(N, D)`` L2-normalised embeddings (every view is a row).
        labels: ``(N,)`` integer class / instance labels.
        temperature: ``t``.
    """
    if features.dim() != 2 or labels.shape != features.shape[:1]:
        raise ValueError(
            f"features must be (N, D) and labels (N,), got {tuple(features.shape)} and "
            f"{tuple(labels.shape)}"
        )
    n = features.shape[0]
    # the logits in float32 with autocast off: under autocast ``.float()`` alone does nothing
    # (the matmul casts back to bf16), and at t = 0.1 a bf16 logit is ~0.04 off
    with exact_float32(features.device.type):
        features = features.float()
        logits = features @ features.T / temperature
        self_mask = torch.eye(n, dtype=torch.bool, device=features.device)
        logits = logits.masked_fill(self_mask, float("-inf"))  # never a row's own contrast
        log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    pos = (labels[:, None] == labels[None, :]) & ~self_mask
    n_pos = pos.sum(1)
    has_pos = n_pos > 0
    if not bool(has_pos.any()):
        return features.sum() * 0.0
    # masked_fill, not multiply: log_prob is -inf on the diagonal and 0 * -inf is nan
    pos_sum = log_prob.masked_fill(~pos, 0.0).sum(1)
    return -(pos_sum[has_pos] / n_pos[has_pos]).mean()


def info_nce_loss(z1: Tensor, z2: Tensor, temperature: float = 0.2) -> Tensor:
    """NT-Xent over two views (SimCLR): row ``i`` of ``z1`` and of ``z2`` are positives, every
    other row of both views is a negative; symmetric, mean over the 2N anchors.

    Equal to :func:`supcon_loss` with labels ``[0..N-1, 0..N-1]``.
    """
    if z1.shape != z2.shape or z1.dim() != 2:
        raise ValueError(f"z1, z2 must be equal (N, D), got {tuple(z1.shape)}, {tuple(z2.shape)}")
    n = z1.shape[0]
    labels = torch.arange(n, device=z1.device)
    return supcon_loss(torch.cat([z1, z2]), torch.cat([labels, labels]), temperature)


@dataclass
class Prototypes:
    """One k-means granularity: ``centroids (K, D)`` (L2-normalised), ``assignments (N,)`` of
    every dataset item (-1: not clustered), and the per-cluster concentration ``phi (K,)``."""

    centroids: Tensor
    assignments: Tensor
    phi: Tensor

    @property
    def num_clusters(self) -> int:
        return int(self.centroids.shape[0])


def spherical_kmeans(
    x: Tensor, k: int, iters: int = 20, seed: int = 0
) -> tuple[Tensor, Tensor]:
    """k-means on the unit sphere (cosine similarity), k-means++-style seeded, in torch.

    Returns ``(centroids (k, D) L2-normalised, assignments (N,))``. Empty clusters are
    re-seeded with the points farthest from their centroid, so every cluster is used.
    """
    n = x.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}] for {n} points, got {k}")
    g = torch.Generator(device="cpu").manual_seed(seed)
    x = F.normalize(x.float(), dim=1)
    # k-means++ seeding on cosine distance (exact, O(N k D); fine for our N <= 1e5, k <= 1e3)
    first = int(torch.randint(n, (1,), generator=g))
    chosen = [first]
    best = 1.0 - x @ x[first]
    for _ in range(1, k):
        # weight = cosine distance to the nearest centre so far; drawn on the data's device
        # (one seeded CPU uniform per centre, no copy of the weights off the GPU)
        cum = torch.cumsum(best.clamp_min(0) + 1e-12, 0)
        u = float(torch.rand(1, generator=g)) * float(cum[-1])
        nxt = min(int(torch.searchsorted(cum, torch.tensor([u], device=cum.device))), n - 1)
        chosen.append(nxt)
        best = torch.minimum(best, 1.0 - x @ x[nxt])
    c = x[chosen].clone()
    assign = torch.zeros(n, dtype=torch.long, device=x.device)
    for _ in range(iters):
        sim = x @ c.T
        assign = sim.argmax(1)
        sums = torch.zeros_like(c).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k)
        empty = torch.nonzero(counts == 0).flatten()
        if empty.numel():
            far = sim.max(1).values.argsort()[: empty.numel()]
            sums[empty] = x[far]
        c = F.normalize(sums, dim=1)
    assign = (x @ c.T).argmax(1)
    return c, assign


def estimate_concentration(
    x: Tensor,
    centroids: Tensor,
    assignments: Tensor,
    temperature: float = 0.2,
    alpha: float = 10.0,
) -> Tensor:
    """PCL's concentration (eq. 12): ``phi = sum_z ||v_z - c|| / (Z log(Z + alpha))`` per
    cluster of size ``Z``. As in the PCL code: clusters of one item get the largest phi seen,
    values are clipped to the 10-90 % percentiles and rescaled to mean ``temperature``."""
    k = centroids.shape[0]
    dist = (x - centroids[assignments]).norm(dim=1)
    counts = torch.bincount(assignments, minlength=k).float()
    sums = torch.zeros(k, device=x.device).index_add_(0, assignments, dist)
    phi = sums / (counts * torch.log(counts + alpha)).clamp_min(1e-12)
    big = counts > 1
    dmax = phi[big].max() if bool(big.any()) else torch.tensor(temperature, device=x.device)
    phi = torch.where(big, phi, dmax)
    lo, hi = torch.quantile(phi, 0.1), torch.quantile(phi, 0.9)
    phi = phi.clamp(lo, hi)
    return temperature * phi / phi.mean().clamp_min(1e-12)


def proto_nce_loss(features: Tensor, indices: Tensor, prototypes: list[Prototypes]) -> Tensor:
    """The prototype term of ProtoNCE (PCL eq. 11), averaged over granularities.

    For each granularity: cross-entropy of ``features @ centroids.T / phi`` against the
    cluster each item (by dataset ``indices``) was assigned to; items assigned -1 (not
    clustered) are left out. PCL samples r negative prototypes; we use all of them (exact
    softmax, affordable for our cluster counts).
    """
    losses = []
    for p in prototypes:
        target = p.assignments[indices]
        keep = target >= 0
        if not bool(keep.any()):
            continue
        with exact_float32(features.device.type):  # float32 logits, as in supcon_loss
            logits = features[keep].float() @ p.centroids.float().T / p.phi[None, :].float()
            losses.append(F.cross_entropy(logits, target[keep]))
    if not losses:
        return features.sum() * 0.0
    return torch.stack(losses).mean()

