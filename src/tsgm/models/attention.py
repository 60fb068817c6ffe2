"""Memory attention (paper Section 3.4): the goal and the current observation query the
contextual image memory ``mi`` and object memory ``mo`` with transformer-decoder attention,
giving ``Ci_g``, ``Ci_t`` (image memory) and ``Co_g``, ``Co_t`` (object memory).

The paper's formula ``softmax((W_q q)(W_k m)^T / sqrt(d)) (W_v q)`` has ``W_v`` applied to the
query, a typo for the memory (a transformer decoder's values are the memory). Each block is
the cross-attention half of a transformer decoder layer (Vaswani et al. 2017), post-norm::

    x = LayerNorm(q + MultiHeadAttention(q, m, m, mask))
    C = LayerNorm(x + FFN(x))

A learned *null slot* is prepended to every memory and never masked: a memory with no valid
node (an object memory before anything was detected, a padded lane) then attends to it
instead of producing NaNs from an all-masked softmax. The returned attention weights exclude it
(rows sum to less than one by the null slot's share).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["MemoryAttention"]


class MemoryAttention(nn.Module):
    """Queries ``(B, Q, d)`` over a masked memory ``(B, S, d)``.

    Args:
        dim: model size d (queries and memory).
        heads: attention heads (``dim`` must be divisible by it).
        ff_mult: hidden width of the feed-forward block, as a multiple of ``dim``.
        dropout: dropout of the attention weights and the feed-forward block.

    ``forward(queries, memory, mask (B, S) bool) -> (out (B, Q, d), weights (B, Q, S))``;
    ``weights`` are averaged over heads.
    """

    def __init__(self, dim: int, heads: int = 4, ff_mult: int = 2, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.null = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.norm1 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(
            nn.Linear(dim, ff_mult * dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(ff_mult * dim, dim),
        )
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, queries: Tensor, memory: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        B = memory.shape[0]
        mem = torch.cat([self.null.expand(B, 1, -1).to(memory.dtype), memory], 1)
        ignore = torch.cat([mask.new_zeros(B, 1), ~mask.bool()], 1)  # True = not attended
        att, weights = self.attn(queries, mem, mem, key_padding_mask=ignore, need_weights=True,
                                 average_attn_weights=True)
        x = self.norm1(queries + att)
        return self.norm2(x + self.ff(x)), weights[:, :, 1:]
