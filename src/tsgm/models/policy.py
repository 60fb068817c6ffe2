"""Action policy network (paper Section 3.5) and the auxiliary heads (Section 3.6).

``h_a^t = G(h_c^t, h_g^t, h_a^{t-1}, a_{t-1})`` with G a GRU or an LSTM (``rnn``): the input at
step t is the agent's feature vector (memory-conditioned current and goal features and the
observation embeddings, assembled by :class:`tsgm.models.agent.TSGMAgent`) concatenated with an
embedding of the previous action and the collision bit (1 when the move that led to this
observation was blocked: the env's ``collided`` observation, the dataset's ``collided`` step
field). Without that bit a policy cannot tell a blocked forward from a free one when the view
barely changes, and a cloned policy repeats it. ``a_t ~ Categorical(W h_a^t + b)`` over the
4 actions (0 stop, 1 forward, 2 left, 3 right).

The previous action is ``-1`` at an episode's first step (the data contract of
``tsgm.data.dataset``): the embedding table has 5 rows, indexed by ``prev_action + 1``.

Auxiliary heads (``aux_from``): the progress monitor ``p^`` and the goal sensor ``s^`` are
two-layer MLPs with a sigmoid, trained with L2 losses in BC. They read, "from the current
observation and the target" as the paper says, ``aux_features`` (``"observation"``: the agent
passes the current and goal embeddings; ``"context"``: the whole per-step feature vector, memory
contexts included, as the reference implementation), or the recurrent output
(``"recurrent"``). ``direction_bins > 0`` adds goal-relative heads on the same input: logits of
the direction to the goal and to the path 1 m ahead in that many bins
(:func:`tsgm.data.dataset.direction_bins`) and the geodesic distance to the goal (metres,
softplus). ``feed_aux`` feeds the heads' estimates (p^, s^ and the two direction
distributions) into the policy, as the reference feeds its goal sensor: into the recurrent
input for ``"observation"``/``"context"``, into the actor's input for ``"recurrent"``.
The recurrent output ``features`` is returned too: PPO puts its value head (critic) on it.
(No critic lives here: a parameter that the BC loss never touches would be an untrained part
of every BC checkpoint and breaks DDP's gradient reduction.)

Recurrent state: GRU ``h (num_layers, B, hidden)``; LSTM a tuple ``(h, c)`` of that shape.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tsgm.sim.actions import NUM_ACTIONS

__all__ = ["AUX_SOURCES", "RNN_TYPES", "PolicyOutput", "RecurrentPolicy", "RNNState",
           "mask_state"]

RNN_TYPES = ("gru", "lstm")
AUX_SOURCES = ("observation", "context", "recurrent")
RNNState = Tensor | tuple[Tensor, Tensor]


class PolicyOutput(NamedTuple):
    """Per-step outputs, shapes ``(B, T, ...)``."""

    logits: Tensor  #: (B, T, num_actions)
    progress: Tensor  #: (B, T) p^ in [0, 1]
    goal_sensor: Tensor  #: (B, T) s^ in [0, 1]
    features: Tensor  #: (B, T, hidden) recurrent output (input of PPO's value head)
    goal_direction: Tensor | None = None  #: (B, T, bins) logits, direction_bins > 0
    path_direction: Tensor | None = None  #: (B, T, bins) logits
    distance: Tensor | None = None  #: (B, T) metres to the goal (geodesic), >= 0


def mask_state(state: RNNState, keep: Tensor) -> RNNState:
    """Zero the lanes of a recurrent state where ``keep`` (B,) is False."""
    k = keep.to(torch.bool)[None, :, None]
    if isinstance(state, tuple):
        return tuple(s * k for s in state)  # type: ignore[return-value]
    return state * k


class RecurrentPolicy(nn.Module):
    """GRU/LSTM policy with the action head and the two aux heads.

    Args:
        input_dim: size of the per-step feature vector.
        aux_dim: size of the aux heads' input.
        hidden_dim: recurrent state size.
        rnn: ``"gru"`` or ``"lstm"``.
        num_layers: stacked recurrent layers.
        action_embed_dim: size of the previous-action embedding.
        num_actions: action count (4).
        aux_from: what the auxiliary heads read (``AUX_SOURCES``, see the module docstring).
        direction_bins: goal-relative heads' bins (0: none).
        feed_aux: the heads' estimates are an input of the policy.

    ``forward(features (B, T, F), prev_action (B, T) long, collided (B, T) bool, aux_features
    (B, T, A), state, starts (B, T) bool or None) -> (PolicyOutput, state)``: ``state`` is
    zeroed for a lane at every step where ``starts`` is True (episode boundaries inside a
    sequence, e.g. PPO rollouts); at ``starts[:, 0]`` it is the caller's initial state that is
    zeroed.
    """

    def __init__(
        self,
        input_dim: int,
        aux_dim: int,
        hidden_dim: int = 256,
        rnn: str = "gru",
        num_layers: int = 1,
        action_embed_dim: int = 32,
        num_actions: int = NUM_ACTIONS,
        aux_from: str = "observation",
        direction_bins: int = 0,
        feed_aux: bool = False,
    ) -> None:
        super().__init__()
        if rnn not in RNN_TYPES:
            raise ValueError(f"rnn must be one of {RNN_TYPES}, got {rnn!r}")
        if aux_from not in AUX_SOURCES:
            raise ValueError(f"policy.aux_from must be one of {AUX_SOURCES}, got {aux_from!r}")
        if direction_bins < 0 or direction_bins == 1:
            raise ValueError(f"policy.direction_bins must be 0 (off) or >= 2, got "
                             f"{direction_bins}")
        self.rnn_type, self.hidden_dim, self.num_layers = rnn, hidden_dim, num_layers
        self.aux_from, self.direction_bins, self.feed_aux = aux_from, direction_bins, feed_aux
        feedback = (2 + 2 * direction_bins) if feed_aux else 0
        self.action_embed = nn.Embedding(num_actions + 1, action_embed_dim)  # index = a + 1
        into_rnn = feedback if aux_from != "recurrent" else 0
        self.input = nn.Sequential(
            nn.Linear(input_dim + action_embed_dim + 1 + into_rnn, hidden_dim),
            nn.ReLU(inplace=True)
        )
        cls = nn.GRU if rnn == "gru" else nn.LSTM
        self.rnn = cls(hidden_dim, hidden_dim, num_layers, batch_first=True)
        self.actor = nn.Linear(hidden_dim + feedback - into_rnn, num_actions)
        head_in = hidden_dim if aux_from == "recurrent" else aux_dim

        def head(out: int) -> nn.Module:
            return nn.Sequential(nn.Linear(head_in, hidden_dim), nn.ReLU(inplace=True),
                                 nn.Linear(hidden_dim, out))

        self.progress = head(1)
        self.goal_sensor = head(1)
        # goal direction logits, path direction logits, distance
        self.goal_relative = head(2 * direction_bins + 1) if direction_bins else None
        nn.init.orthogonal_(self.actor.weight, gain=0.01)  # near-uniform initial policy
        nn.init.zeros_(self.actor.bias)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None
                      ) -> RNNState:
        """A zero recurrent state for ``batch_size`` lanes."""
        h = torch.zeros(self.num_layers, batch_size, self.hidden_dim, device=device)
        return (h, h.clone()) if self.rnn_type == "lstm" else h

    def _heads(self, x: Tensor) -> dict[str, Tensor]:
        out = {"progress": torch.sigmoid(self.progress(x)).squeeze(-1),
               "goal_sensor": torch.sigmoid(self.goal_sensor(x)).squeeze(-1)}
        if self.goal_relative is not None:
            k = self.direction_bins
            r = self.goal_relative(x)
            out.update(goal_direction=r[..., :k], path_direction=r[..., k : 2 * k],
                       distance=F.softplus(r[..., 2 * k]))
        return out

    def _feedback(self, heads: dict[str, Tensor]) -> Tensor:
        """The estimates the policy reads (``feed_aux``): p^, s^, the direction softmaxes."""
        parts = [heads["progress"][..., None], heads["goal_sensor"][..., None]]
        if self.goal_relative is not None:
            parts += [heads["goal_direction"].softmax(-1), heads["path_direction"].softmax(-1)]
        return torch.cat(parts, -1)

    def _recur(self, x: Tensor, state: RNNState) -> tuple[Tensor, RNNState]:
        """The recurrence in the weights' dtype with autocast off. Autocast would run cuDNN's
        RNN in fp16 under bf16-mixed (no loss scaling) and oneDNN's in bf16 on the CPU (where an
        LSTM fails outright), and the rounding compounds over the BPTT window and the episode."""
        dtype = self.rnn.weight_ih_l0.dtype  # float32 unless the whole model was cast
        with torch.autocast(x.device.type, enabled=False):
            state = (tuple(h.to(dtype) for h in state) if isinstance(state, tuple)
                     else state.to(dtype))
            return self.rnn(x.to(dtype), state)

    def forward(
        self,
        features: Tensor,
        prev_action: Tensor,
        collided: Tensor,
        aux_features: Tensor,
        state: RNNState,
        starts: Tensor | None = None,
    ) -> tuple[PolicyOutput, RNNState]:
        B, T = features.shape[:2]
        a = self.action_embed((prev_action.long() + 1).clamp(0, self.action_embed.num_embeddings
                                                             - 1))
        bump = collided.to(features.dtype)[..., None]
        inputs = [features, a.to(features.dtype), bump]
        heads = None
        if self.aux_from != "recurrent":
            heads = self._heads(aux_features)
            if self.feed_aux:
                inputs.append(self._feedback(heads).to(features.dtype))
        x = self.input(torch.cat(inputs, -1))
        if starts is not None:
            state = mask_state(state, ~starts[:, 0])
        if starts is None or not bool(starts[:, 1:].any()):
            out, state = self._recur(x, state)
        else:  # episode boundaries inside the sequence: step by step, resetting lanes
            outs = []
            for t in range(T):
                if t > 0:
                    state = mask_state(state, ~starts[:, t])
                o, state = self._recur(x[:, t : t + 1], state)
                outs.append(o)
            out = torch.cat(outs, 1)
        actor_in = out
        if heads is None:
            heads = self._heads(out)
            if self.feed_aux:
                actor_in = torch.cat([out, self._feedback(heads).to(out.dtype)], -1)
        return PolicyOutput(logits=self.actor(actor_in), features=out, **heads), state
