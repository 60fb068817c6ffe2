"""Cross graph mixer (paper Section 3.3, Appendix C): L steps of message passing within and
between the image graph and the object graph, conditioned on the goal.

One step ``l`` (``||`` = concatenation, ``g`` = goal feature, sums normalised by the degree):

* self update, within each graph::

      mi^_v = mean_{w: A_im'[v,w]} B_i(h_v, h_w) f_i(hi_w || g)        A_im' = A_im + I
      mo^_k = mean_{j: A_ob'[k,j]} B_o(h_k, h_j) f_o(ho_j || g)        A_ob' = A_ob + I

* cross update, between the graphs (``A_c`` (N, M): image node v sees object k)::

      mi_v = mi^_v + f'_i( mean_{k: A_c[v,k]} B_ci(mi^_v, mo^_k) f''_i(mo^_k || g) )
      mo_k = mo^_k + f'_o( mean_{v: A_c[v,k]} B_co(mo^_k, mi^_v) f''_o(mi^_v || g) )

* vertex update with a residual: ``h^{l+1} = LayerNorm(h^l + U(h^l || m))``.

``f``, ``f'``, ``f''`` and ``U`` are two-layer MLPs; every step has its own weights.

**The edge network B** (Appendix C: ``B(e_vw) = v^T concat(W h_v, W h_w)``, a d x d matrix per
edge). Materialising a d x d matrix per edge is O(E d^2) memory. Two facts make it tractable
without changing its form: (1) ``v^T concat(W h_v, W h_w)`` is *linear* in the two endpoint
states, so it splits into ``a(h_v) + b(h_w)`` for two linear maps; (2) we restrict the matrix
to the span of ``rank`` learned basis matrices (the basis decomposition of R-GCN), plus a
constant one::

      B(e_vw) = B_0 + sum_r (a_r(h_v) + b_r(h_w)) B_r,       r = 1 .. rank

Then ``sum_w A[v,w] B(e_vw) x_w = B_0 (A x)_v + sum_r B_r (a_r(h_v) (A x)_v + (A (b_r * x))_v)``:
two batched matmuls with the adjacency, O(V W rank d) time and O(V rank d) memory, no per-edge
tensor at all. The paper's B is this with ``rank = 2 d_e`` (each coordinate of the edge vector
weighting its own matrix).

**Update types** (the paper's Table 3 ablation, ``update_type``): the self updates always run;
what differs is which cross message exists:

* ``"cross"``: both (TSGM);
* ``"object"``: only image nodes -> object nodes ("the update is done only to the image node to
  the object node"): object states see the image graph, image states never see objects;
* ``"visual"``: the opposite, only object nodes -> image nodes;
* ``"none"``: no cross message: two independent graph networks.

Inputs are padded batches with masks (``(B, N, d)`` image states, ``(B, M, d)`` object states,
boolean affinities as in :class:`tsgm.memory.GraphState`); padded nodes have no edges, take no
part and come out as zeros. A mixer built with ``objects=False`` runs the image graph alone
(VGM; it is called with ``object_states=None``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["UPDATE_TYPES", "CrossGraphMixer", "CrossGraphMixerLayer", "EdgeConditionedAggregation",
           "mlp"]

UPDATE_TYPES = ("none", "visual", "object", "cross")


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """A two-layer perceptron (Linear, ReLU, Linear)."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, out_dim))


class EdgeConditionedAggregation(nn.Module):
    """``mean_{w: A[v,w]} B(e_vw) x_w`` with the low-rank linear edge network of the module
    docstring.

    Args:
        dim: size of the messages ``x`` (and of the output).
        dst_dim, src_dim: sizes of the endpoint states ``h_v`` (receiver) and ``h_w`` (sender).
        rank: number of edge-conditioned basis matrices (0: a plain linear message B_0).

    ``forward(adj (B, V, W) float 0/1, x (B, W, dim), h_dst (B, V, dst_dim), h_src (B, W,
    src_dim)) -> (B, V, dim)``; rows of ``adj`` without neighbours give zeros.
    """

    def __init__(self, dim: int, dst_dim: int, src_dim: int, rank: int = 4) -> None:
        super().__init__()
        self.dim, self.rank = dim, rank
        # a(h_v) + b(h_w) = v^T concat(W h_v, W h_w): one bias is enough
        self.coef_dst = nn.Linear(dst_dim, rank) if rank else None
        self.coef_src = nn.Linear(src_dim, rank, bias=False) if rank else None
        basis = torch.empty(rank + 1, dim, dim)
        bound = 1.0 / math.sqrt(dim)
        nn.init.uniform_(basis[0], -bound, bound)  # B_0 as a default nn.Linear weight
        # the edge-dependent part starts small, so early training sees a plain GNN
        nn.init.uniform_(basis[1:], -bound / max(rank, 1), bound / max(rank, 1))
        self.basis = nn.Parameter(basis)
        if rank:
            nn.init.normal_(self.coef_dst.weight, std=0.1 / math.sqrt(dst_dim))
            nn.init.zeros_(self.coef_dst.bias)
            nn.init.normal_(self.coef_src.weight, std=0.1 / math.sqrt(src_dim))

    def forward(self, adj: Tensor, x: Tensor, h_dst: Tensor, h_src: Tensor) -> Tensor:
        B, V, W = adj.shape
        d = self.dim
        deg = adj.sum(-1, keepdim=True).clamp(min=1.0)
        ax = adj @ x  # (B, V, d)
        terms = [ax[:, :, None]]
        if self.rank:
            a = self.coef_dst(h_dst)  # (B, V, R)
            b = self.coef_src(h_src)  # (B, W, R)
            bx = (b[..., None] * x[:, :, None, :]).reshape(B, W, self.rank * d)
            abx = (adj @ bx).view(B, V, self.rank, d)
            terms.append(a[..., None] * ax[:, :, None] + abx)
        z = torch.cat(terms, 2)  # (B, V, R + 1, d): coefficient-weighted aggregates
        out = torch.einsum("bvrd,rde->bve", z, self.basis)
        return out / deg


class CrossGraphMixerLayer(nn.Module):
    """One message-passing step ``l`` of the cross graph mixer (module docstring)."""

    def __init__(self, dim: int, goal_dim: int, update_type: str = "cross", rank: int = 4,
                 hidden_dim: int | None = None, objects: bool = True) -> None:
        super().__init__()
        if update_type not in UPDATE_TYPES:
            raise ValueError(f"update_type must be one of {UPDATE_TYPES}, got {update_type!r}")
        h = hidden_dim or dim
        self.update_type, self.objects = update_type, objects
        # self update (an image-only mixer has no object modules: no parameter goes unused)
        self.f_i = mlp(dim + goal_dim, h, dim)
        self.s_i = EdgeConditionedAggregation(dim, dim, dim, rank)
        if objects:
            self.f_o = mlp(dim + goal_dim, h, dim)
            self.s_o = EdgeConditionedAggregation(dim, dim, dim, rank)
        # cross update: objects -> image nodes ("visual") and image nodes -> objects ("object")
        self.to_image = objects and update_type in ("visual", "cross")
        self.to_object = objects and update_type in ("object", "cross")
        if self.to_image:
            self.f2_i = mlp(dim + goal_dim, h, dim)
            self.c_i = EdgeConditionedAggregation(dim, dim, dim, rank)
            self.f1_i = mlp(dim, h, dim)
        if self.to_object:
            self.f2_o = mlp(dim + goal_dim, h, dim)
            self.c_o = EdgeConditionedAggregation(dim, dim, dim, rank)
            self.f1_o = mlp(dim, h, dim)
        # vertex update U(h || m) with a residual
        self.u_i = mlp(2 * dim, h, dim)
        self.norm_i = nn.LayerNorm(dim)
        if objects:
            self.u_o = mlp(2 * dim, h, dim)
            self.norm_o = nn.LayerNorm(dim)

    def forward(
        self,
        hi: Tensor,
        ho: Tensor | None,
        a_im: Tensor,
        a_ob: Tensor | None,
        a_c: Tensor | None,
        goal: Tensor,
        image_mask: Tensor,
        object_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor | None]:
        """Float 0/1 affinities with self loops already added (see :class:`CrossGraphMixer`)."""
        gi = goal[:, None].expand(-1, hi.shape[1], -1)
        mi_hat = self.s_i(a_im, self.f_i(torch.cat([hi, gi], -1)), hi, hi)
        if ho is None:  # image graph only
            if self.objects:
                raise ValueError("this mixer was built with objects=True: pass object states")
            hi = self.norm_i(hi + self.u_i(torch.cat([hi, mi_hat], -1)))
            return hi * image_mask[..., None], None
        go = goal[:, None].expand(-1, ho.shape[1], -1)
        mo_hat = self.s_o(a_ob, self.f_o(torch.cat([ho, go], -1)), ho, ho)
        mi, mo = mi_hat, mo_hat
        if self.to_image:
            msg = self.c_i(a_c, self.f2_i(torch.cat([mo_hat, go], -1)), mi_hat, mo_hat)
            mi = mi_hat + self.f1_i(msg)
        if self.to_object:
            msg = self.c_o(a_c.transpose(1, 2), self.f2_o(torch.cat([mi_hat, gi], -1)), mo_hat,
                           mi_hat)
            mo = mo_hat + self.f1_o(msg)
        hi = self.norm_i(hi + self.u_i(torch.cat([hi, mi], -1))) * image_mask[..., None]
        ho = self.norm_o(ho + self.u_o(torch.cat([ho, mo], -1))) * object_mask[..., None]
        return hi, ho


class CrossGraphMixer(nn.Module):
    """``L`` steps of :class:`CrossGraphMixerLayer` (the paper's L = 2), each its own weights.

    Args:
        dim: node state size d (image and object states are projected to it beforehand).
        goal_dim: size of the goal feature g concatenated into the messages.
        L: number of steps (0: the identity, node states pass through).
        update_type: ``"none" | "visual" | "object" | "cross"`` (module docstring).
        rank: basis matrices of the edge network B.
        hidden_dim: hidden width of the MLPs (default ``dim``).
        objects: build the object graph's modules (False: an image-graph-only mixer, VGM).

    ``forward(image_states (B, N, d), object_states (B, M, d) or None, A_im (B, N, N) bool,
    A_ob (B, M, M) bool or None, A_c (B, N, M) bool or None, goal (B, goal_dim), image_mask
    (B, N), object_mask (B, M) or None) -> (mi (B, N, d), mo (B, M, d) or None)``. ``A_im`` has
    no self loops (as ``GraphState.A_im``); they are added here for valid nodes, as they are for
    objects (``A_ob`` already has them for objects seen from some image node).
    """

    def __init__(self, dim: int, goal_dim: int, L: int = 2, update_type: str = "cross",
                 rank: int = 4, hidden_dim: int | None = None, objects: bool = True) -> None:
        super().__init__()
        if L < 0:
            raise ValueError(f"L must be >= 0, got {L}")
        if update_type not in UPDATE_TYPES:
            raise ValueError(f"update_type must be one of {UPDATE_TYPES}, got {update_type!r}")
        self.update_type, self.L = update_type, L
        self.layers = nn.ModuleList(
            CrossGraphMixerLayer(dim, goal_dim, update_type, rank, hidden_dim, objects)
            for _ in range(L)
        )

    @staticmethod
    def _with_self_loops(adj: Tensor, mask: Tensor) -> Tensor:
        eye = torch.eye(adj.shape[-1], dtype=torch.bool, device=adj.device)
        valid = mask[:, :, None] & mask[:, None, :]
        return ((adj | eye) & valid).to(torch.get_default_dtype())

    def forward(
        self,
        image_states: Tensor,
        object_states: Tensor | None,
        A_im: Tensor,
        A_ob: Tensor | None,
        A_c: Tensor | None,
        goal: Tensor,
        image_mask: Tensor,
        object_mask: Tensor | None,
    ) -> tuple[Tensor, Tensor | None]:
        image_mask = image_mask.bool()
        hi = image_states * image_mask[..., None]
        a_im = self._with_self_loops(A_im.bool(), image_mask).to(hi.dtype)
        ho = a_ob = a_c = None
        if object_states is not None:
            object_mask = object_mask.bool()
            ho = object_states * object_mask[..., None]
            a_ob = self._with_self_loops(A_ob.bool(), object_mask).to(ho.dtype)
            a_c = (A_c.bool() & image_mask[:, :, None] & object_mask[:, None, :]).to(hi.dtype)
        for layer in self.layers:
            hi, ho = layer(hi, ho, a_im, a_ob, a_c, goal, image_mask, object_mask)
        return hi, ho
