"""Mixed precision cannot change what is decided in float32: the graph's threshold tests, the
GRU's recurrence, contrastive logits and ROI coordinates run outside autocast (issue 19, GPU
correctness). All run on the CPU with ``torch.autocast("cpu", torch.bfloat16)``, the CPU twin
of Lightning's ``bf16-mixed`` on a GPU."""

from __future__ import annotations

import pytest
import torch

from tsgm.memory import GraphBuilder

DI, DO, K = 32, 16, 6


def walk(num_envs: int, steps: int, seed: int = 0):
    """Real-valued views of a ring of places: cosines spread around tau_i = 0.75, so a bf16
    similarity (8 bits of mantissa: ~0.004 near 0.75) flips some threshold tests."""
    g = torch.Generator().manual_seed(seed)
    places = torch.randn(10, DI, generator=g)
    objects = torch.randn(40, DO, generator=g)
    at = torch.randint(0, 10, (num_envs,), generator=g)
    for _ in range(steps):
        at = (at + torch.randint(-1, 2, (num_envs,), generator=g)) % 10
        img = places[at] + 0.6 * torch.rand(num_envs, 1, generator=g) * torch.randn(
            num_envs, DI, generator=g)
        ids = (at[:, None] * 4 + torch.arange(K)) % 40
        obj = objects[ids] + 0.5 * torch.randn(num_envs, K, DO, generator=g)
        cats = ids % 7
        scores = torch.rand(num_envs, K, generator=g)
        mask = torch.rand(num_envs, K, generator=g) < 0.8
        yield img, obj, cats, scores, mask


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_graph_events_are_the_same_under_bf16_autocast(backend):
    """16 lanes x 200 steps: the same events and the same graph with and without autocast (the
    BC trainer builds its graphs inside Lightning's autocast; PPO and evaluation outside)."""
    plain, mixed = (GraphBuilder(16, image_dim=DI, object_dim=DO, backend=backend,
                                 max_image_nodes=40, max_object_nodes=120) for _ in range(2))
    differ = 0
    for inputs in walk(16, 200):
        a = plain.update(*inputs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            b = mixed.update(*inputs)
        differ += int((a != b).sum())
    assert differ == 0, f"{differ} of 3200 events differ under autocast"
    for name in ("image_features", "A_im", "object_features", "current_node", "stats"):
        x, y = getattr(plain.state, name), getattr(mixed.state, name)
        assert torch.equal(x, y), name
    assert mixed.state.image_features.dtype == torch.float32


def test_the_c_step_refuses_inputs_it_would_misread():
    """The C step reads raw float32 buffers: a bf16 similarity row (half the bytes) would be
    read past its end. Such an input is refused, naming it, before the call."""
    from tsgm.memory import native

    gb = GraphBuilder(2, image_dim=DI, object_dim=DO, backend="native")
    inputs = next(walk(2, 1))
    gb.update(*inputs)
    s = gb.state
    f, sims = gb._image_similarities(s, inputs[0])
    cfg = gb._native_config
    with pytest.raises(ValueError, match=r"sims must be a contiguous CPU torch.float32 tensor "
                       r"of shape \(2, 100\), got torch.bfloat16"):
        native.step(cfg, s, f, sims.bfloat16(), *inputs[1:], None)
    with pytest.raises(ValueError, match=r"det_mask must be .* torch.bool"):
        native.step(cfg, s, f, sims, inputs[1], inputs[2], inputs[3], inputs[4].long(), None)


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_the_recurrence_runs_in_float32_under_autocast(rnn):
    """Under bf16 autocast the layers around the RNN run in bf16, but the recurrence itself
    gets float32 inputs and state and no autocast: over 64 steps its output equals the same
    recurrence outside autocast, where a bf16 recurrence is visibly off."""
    from tsgm.models.policy import RecurrentPolicy

    torch.manual_seed(0)
    policy = RecurrentPolicy(input_dim=24, aux_dim=24, hidden_dim=32, rnn=rnn)
    x = torch.randn(3, 64, 32)
    state = policy.initial_state(3)
    want, _ = policy._recur(x, state)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got, _ = policy._recur(x, state)
        out, _ = policy(torch.randn(3, 64, 24), torch.zeros(3, 64, dtype=torch.long),
                        torch.zeros(3, 64, dtype=torch.bool), torch.randn(3, 64, 24), state)
    assert got.dtype == torch.float32 and out.features.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    # what running it in bf16 would have given (the error the fix avoids is real)
    bf16_rnn = policy.rnn.to(torch.bfloat16)
    bf16_state = (tuple(h.bfloat16() for h in state) if isinstance(state, tuple)
                  else state.bfloat16())
    bf16, _ = bf16_rnn(x.bfloat16(), bf16_state)
    assert (bf16.float() - want).abs().max() > 1e-3


def test_exact_float32_turns_off_autocast_and_tf32_and_restores_them():
    from tsgm.models.precision import exact_float32

    cudnn, matmul = torch.backends.cudnn, torch.backends.cuda.matmul
    before = (cudnn.allow_tf32, matmul.allow_tf32)
    matmul.allow_tf32 = True
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            with exact_float32("cpu"):
                assert not torch.is_autocast_enabled("cpu")
                assert cudnn.allow_tf32 is False and matmul.allow_tf32 is False
                y = torch.randn(4, 8) @ torch.randn(8, 3)
            assert y.dtype == torch.float32
            assert torch.is_autocast_enabled("cpu") and matmul.allow_tf32 is True
        assert cudnn.allow_tf32 == before[0]
    finally:
        matmul.allow_tf32 = before[1]


def test_the_frozen_encoders_run_without_tf32_or_autocast():
    """What the graph's thresholds meet is computed with neither: the encoder's forward sees
    autocast off and TF32 off even when the caller runs under bf16 autocast with TF32 on."""
    from tsgm.models.agent import GraphEncoders

    seen = []

    class Spy(torch.nn.Module):
        embed_dim = 4

        def prepare(self, rgb, depth):
            return rgb.float()

        def forward(self, x):
            seen.append((torch.is_autocast_enabled("cpu"), torch.backends.cudnn.allow_tf32,
                         torch.backends.cuda.matmul.allow_tf32))
            return x.flatten(1)[:, :4]

    encoders = GraphEncoders(Spy(), None, arch={})
    matmul = torch.backends.cuda.matmul
    before, matmul.allow_tf32 = matmul.allow_tf32, True
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = encoders.encode_images(torch.rand(2, 3, 4, 4), torch.rand(2, 1, 4, 4))
    finally:
        matmul.allow_tf32 = before
    assert seen == [(False, False, False)] and out.dtype == torch.float32


def test_roi_pooling_keeps_float32_boxes_and_batch_indices():
    """A box on image 301 of a bf16 feature map pools image 301 (in bf16, 301 is 300), at
    sub-pixel edges: the same values as float32 pooling outside autocast."""
    from torchvision.ops import roi_align

    from tsgm.models.encoders import _roi_embeddings

    g = torch.Generator().manual_seed(0)
    fmap = torch.randn(303, 4, 8, 8, generator=g).bfloat16()  # as a conv under autocast gives
    rois = torch.tensor([[301.0, 1.3, 2.7, 6.1, 7.9], [5.0, 0.25, 0.75, 3.3, 4.1]])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = _roi_embeddings(fmap, rois, torch.nn.Identity(), roi_size=2, spatial_scale=1.0)
    want = roi_align(fmap.float(), rois, output_size=2, spatial_scale=1.0, sampling_ratio=2,
                     aligned=True).flatten(1)
    torch.testing.assert_close(got, torch.nn.functional.normalize(want, dim=-1), rtol=0,
                               atol=1e-6)
    other = roi_align(fmap.float(), rois.bfloat16().float(), output_size=2, spatial_scale=1.0,
                      sampling_ratio=2, aligned=True).flatten(1)
    assert (other - want).abs().max() > 0.1  # what rounding the ROIs to bf16 would pool


@pytest.mark.parametrize("which", ["supcon", "proto"])
def test_contrastive_logits_are_float32_under_autocast(which):
    """SupCon at t = 0.1 and ProtoNCE give the float32 loss under bf16 autocast (their
    ``.float()`` alone was undone by autocast's matmul)."""
    from tsgm.train.losses import Prototypes, proto_nce_loss, supcon_loss

    g = torch.Generator().manual_seed(1)
    z = torch.nn.functional.normalize(torch.randn(64, 32, generator=g), dim=1)
    labels = torch.randint(0, 8, (64,), generator=g)
    if which == "supcon":
        def loss():
            return supcon_loss(z, labels, 0.1)
    else:
        protos = [Prototypes(torch.nn.functional.normalize(torch.randn(8, 32, generator=g), dim=1),
                             labels, torch.full((8,), 0.05))]

        def loss():
            return proto_nce_loss(z, torch.arange(64), protos)
    want = loss()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = loss()
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
