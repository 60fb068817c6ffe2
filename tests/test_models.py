"""The TSGM model parts and the composed agent, on synthetic tensors (no rendering, fast).

The mixer's edge network against a per-edge reference, the update types' information flow
(Table 3), padding and lane independence, attention masking, recurrent state carrying, the
vectorised object descriptor against the reference loop, checkpoint encoders, and the agent's
one code path: ``forward_sequence`` over a window == ``act`` step by step == two half windows
with the state carried."""

from __future__ import annotations

import math

import pytest
import torch

from tsgm.memory import GraphEvent
from tsgm.models import agent as agent_mod
from tsgm.models.agent import BoxStatsDescriptor, TSGMAgent
from tsgm.models.attention import MemoryAttention
from tsgm.models.descriptors import ObjectDescriptor
from tsgm.models.mixer import CrossGraphMixer, EdgeConditionedAggregation
from tsgm.models.panorama import PanoramaEncoder
from tsgm.models.policy import RecurrentPolicy

torch.set_num_threads(1)  # tiny ops: threads only add synchronisation on a shared machine

H, W, K = 64, 252, 6
SMALL = dict(
    dim=16,
    category_dim=4,
    encoder=dict(out_dim=16, width=4, spatial_channels=2),
    mixer=dict(L=2, rank=2),
    attention=dict(heads=2),
    policy=dict(hidden_dim=16, action_embed_dim=4),
)


def small_agent(seed: int = 0, **over) -> TSGMAgent:
    torch.manual_seed(seed)
    kw = {**SMALL, **{k: {**SMALL.get(k, {}), **v} if isinstance(v, dict) else v
                      for k, v in over.items()}}
    return TSGMAgent(**kw).eval()


def synthetic_batch(B: int = 2, T: int = 10, seed: int = 0, places: int = 3) -> dict:
    """Lanes walking among a few 'places' (a base panorama and fixed detections each, plus
    pixel noise), so the graph builder sees new places, revisits (localisation) and stays."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randint(0, 256, (places, H, W, 3), generator=g, dtype=torch.uint8)
    depth = torch.rand(places, H, W, generator=g) * 6
    boxes = torch.zeros(places, K, 4)
    x0 = torch.randint(0, W - 30, (places, K), generator=g).float()
    y0 = torch.randint(0, H - 20, (places, K), generator=g).float()
    boxes[..., 0], boxes[..., 1] = x0, y0
    boxes[..., 2], boxes[..., 3] = x0 + 8 + 20 * torch.rand(places, K, generator=g), y0 + 10
    cats = torch.randint(1, 91, (places, K), generator=g)
    nmask = torch.rand(places, K, generator=g) < 0.8
    seq = torch.randint(0, places, (B, T), generator=g)
    seq[:, 1::2] = seq[:, ::2][:, : seq[:, 1::2].shape[1]]  # pairs of steps at one place
    noise = torch.randint(-3, 4, (B, T, H, W, 3), generator=g)
    rgb = (base[seq].long() + noise).clamp(0, 255).to(torch.uint8)
    action = torch.randint(0, 4, (B, T), generator=g)
    prev = torch.cat([torch.full((B, 1), -1), action[:, :-1]], 1)
    gi = torch.randint(0, places, (B,), generator=g)
    # the second step at a place sees no objects: similar to the current node, CO = 0 -> STAY
    det_mask = nmask[seq]
    det_mask[:, 1::2] = False
    return {
        "rgb": rgb, "depth": depth[seq], "det_boxes": boxes[seq], "det_categories": cats[seq],
        "det_scores": torch.rand(B, T, K, generator=g) * 0.5 + 0.5, "det_mask": det_mask,
        "action": action, "prev_action": prev, "progress": torch.rand(B, T, generator=g),
        "collided": torch.rand(B, T, generator=g) < 0.2,
        "goal_sensor": (torch.rand(B, T, generator=g) < 0.3).float(),
        "mask": torch.ones(B, T, dtype=torch.bool),
        "episode_start": torch.zeros(B, T, dtype=torch.bool).index_fill_(1, torch.tensor([0]),
                                                                         True),
        "continues": torch.zeros(B, dtype=torch.bool),
        "goal_rgb": base[gi], "goal_depth": depth[gi],
        "goal_det_boxes": boxes[gi], "goal_det_categories": cats[gi],
        "goal_det_scores": torch.full((B, K), 0.9), "goal_det_mask": nmask[gi],
    }


def fitted(agent: TSGMAgent, batch: dict) -> TSGMAgent:
    if agent.graph_encoders is not None:
        agent.graph_encoders.fit(batch["rgb"].flatten(0, 1), batch["depth"].flatten(0, 1))
    return agent


def window(batch: dict, t0: int, t1: int) -> dict:
    out = {}
    for k, v in batch.items():
        out[k] = v[:, t0:t1] if v.dim() >= 2 and v.shape[1] == batch["mask"].shape[1] and \
            not k.startswith("goal") else v
    out["episode_start"] = batch["episode_start"][:, t0:t1]
    out["continues"] = torch.full_like(batch["continues"], t0 > 0)
    return out


# ---------------------------------------------------------------------------- mixer


def test_edge_network_equals_per_edge_reference():
    """The factorised aggregation == materialising B(e_vw) = B_0 + sum_r (a_r(h_v) + b_r(h_w))
    B_r per edge, multiplying and averaging over neighbours."""
    torch.manual_seed(0)
    agg = EdgeConditionedAggregation(dim=5, dst_dim=3, src_dim=4, rank=3)
    with torch.no_grad():
        agg.basis.normal_()  # make the edge-dependent part large enough to matter
    adj = (torch.rand(2, 6, 7) < 0.4).float()
    adj[0, 2] = 0  # a node without neighbours
    x, hd, hs = torch.randn(2, 7, 5), torch.randn(2, 6, 3), torch.randn(2, 7, 4)
    out = agg(adj, x, hd, hs)
    a, b = agg.coef_dst(hd), agg.coef_src(hs)  # (2, 6, R), (2, 7, R)
    ref = torch.zeros(2, 6, 5)
    for i in range(2):
        for v in range(6):
            acc = torch.zeros(5)
            for w in range(7):
                if adj[i, v, w]:
                    Bmat = agg.basis[0] + sum((a[i, v, r] + b[i, w, r]) * agg.basis[r + 1]
                                              for r in range(3))
                    acc = acc + x[i, w] @ Bmat
            ref[i, v] = acc / max(float(adj[i, v].sum()), 1.0)
    assert torch.allclose(out, ref, atol=1e-5)
    assert out[0, 2].abs().max() == 0
    # the message depends on the receiving node's state through B (edge conditioning)
    hd2 = hd.clone()
    hd2[1, 0] += 1.0
    changed = agg(adj, x, hd2, hs)
    assert not torch.allclose(changed[1, 0], out[1, 0]) and torch.allclose(changed[1, 1:],
                                                                          out[1, 1:])


def random_graph(B=2, N=5, M=7, d=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    hi, ho = torch.randn(B, N, d, generator=g), torch.randn(B, M, d, generator=g)
    a_im = torch.rand(B, N, N, generator=g) < 0.4
    a_im = (a_im | a_im.transpose(1, 2)) & ~torch.eye(N, dtype=torch.bool)
    a_c = torch.rand(B, N, M, generator=g) < 0.3
    eye = torch.eye(N)
    a_ob = (a_c.float().transpose(1, 2) @ (a_im.float() + eye) @ a_c.float()) > 0
    im_mask = torch.ones(B, N, dtype=torch.bool)
    ob_mask = torch.ones(B, M, dtype=torch.bool)
    im_mask[1, -2:] = False  # lane 1 has fewer nodes: padded slots must not matter
    ob_mask[1, -3:] = False
    a_im &= im_mask[:, :, None] & im_mask[:, None, :]
    a_c &= im_mask[:, :, None] & ob_mask[:, None, :]
    a_ob &= ob_mask[:, :, None] & ob_mask[:, None, :]
    goal = torch.randn(B, d, generator=g)
    return hi, ho, a_im, a_ob, a_c, goal, im_mask, ob_mask


@pytest.mark.parametrize("update", ["none", "visual", "object", "cross"])
def test_update_types_route_information_as_table3_defines(update):
    """object: image -> object only; visual: object -> image only; cross: both; none: neither.
    Checked by perturbing one graph's inputs and watching the other graph's outputs."""
    torch.manual_seed(0)
    mixer = CrossGraphMixer(8, 8, L=2, update_type=update, rank=2)
    hi, ho, a_im, a_ob, a_c, goal, im, om = random_graph()
    mi, mo = mixer(hi, ho, a_im, a_ob, a_c, goal, im, om)
    mi2, mo2 = mixer(hi, ho + torch.randn_like(ho), a_im, a_ob, a_c, goal, im, om)
    mi3, mo3 = mixer(hi + torch.randn_like(hi), ho, a_im, a_ob, a_c, goal, im, om)
    image_sees_objects = not torch.allclose(mi, mi2, atol=1e-6)
    objects_see_images = not torch.allclose(mo, mo3, atol=1e-6)
    assert image_sees_objects == (update in ("visual", "cross"))
    assert objects_see_images == (update in ("object", "cross"))
    assert not torch.allclose(mo, mo2) and not torch.allclose(mi, mi3)  # self paths always
    # the goal conditions every message
    mi4, mo4 = mixer(hi, ho, a_im, a_ob, a_c, goal + 1.0, im, om)
    assert not torch.allclose(mi4, mi) and not torch.allclose(mo4, mo)


def test_mixer_padding_and_masks():
    torch.manual_seed(0)
    mixer = CrossGraphMixer(8, 8, L=2, update_type="cross", rank=2)
    hi, ho, a_im, a_ob, a_c, goal, im, om = random_graph()
    mi, mo = mixer(hi, ho, a_im, a_ob, a_c, goal, im, om)
    assert mi[1, -2:].abs().max() == 0 and mo[1, -3:].abs().max() == 0  # padded nodes: zeros
    # garbage in padded slots and extra padding change nothing for the valid nodes
    hi2, ho2 = hi.clone(), ho.clone()
    hi2[1, -2:] = 100.0
    ho2[1, -3:] = -50.0

    def pad(t, n, dim):  # n more zero (False) slots along dim
        return torch.cat([t, torch.zeros_like(t.narrow(dim, 0, 1)).repeat_interleave(n, dim)], dim)

    mi2, mo2 = mixer(pad(hi2, 3, 1), pad(ho2, 2, 1), pad(pad(a_im, 3, 1), 3, 2),
                     pad(pad(a_ob, 2, 1), 2, 2), pad(pad(a_c, 3, 1), 2, 2), goal,
                     pad(im, 3, 1), pad(om, 2, 1))
    assert torch.allclose(mi2[:, :5][im], mi[im], atol=1e-5)
    assert torch.allclose(mo2[:, :7][om], mo[om], atol=1e-5)
    # lanes are independent
    mi1, mo1 = mixer(hi[:1], ho[:1], a_im[:1], a_ob[:1], a_c[:1], goal[:1], im[:1], om[:1])
    assert torch.allclose(mi1, mi[:1], atol=1e-6) and torch.allclose(mo1, mo[:1], atol=1e-6)
    # image graph only (VGM): no object modules at all
    image_only = CrossGraphMixer(8, 8, L=2, update_type="cross", rank=2, objects=False)
    mi_only, none = image_only(hi, None, a_im, None, None, goal, im, None)
    assert none is None and mi_only.shape == hi.shape
    assert not any("_o" in name for name, _ in image_only.named_parameters())
    with pytest.raises(ValueError, match="object states"):
        mixer(hi, None, a_im, None, None, goal, im, None)
    assert len(CrossGraphMixer(8, 8, L=3).layers) == 3
    with pytest.raises(ValueError, match="update_type"):
        CrossGraphMixer(8, 8, update_type="both")


# ---------------------------------------------------------------------------- attention, policy


def test_memory_attention_masks_and_handles_empty_memory():
    torch.manual_seed(0)
    att = MemoryAttention(8, heads=2).eval()
    q, mem = torch.randn(3, 2, 8), torch.randn(3, 5, 8)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]], dtype=torch.bool)
    out, w = att(q, mem, mask)
    assert out.shape == (3, 2, 8) and w.shape == (3, 2, 5) and torch.isfinite(out).all()
    assert (w[~mask[:, None, :].expand_as(w)] == 0).all()  # nothing attends to padding
    assert (w[2] == 0).all()  # empty: only the null slot
    # the weights by hand: per-head softmax over [null, memory] with padding masked, averaged
    # over heads, the null column dropped (so each row falls short of 1 by the null's share)
    d, nh = 8, 2
    wq, wk, _ = att.attn.in_proj_weight.split(d)
    bq, bk, _ = att.attn.in_proj_bias.split(d)
    keys = torch.cat([att.null.expand(3, 1, d), mem], 1)
    qh = (q @ wq.T + bq).view(3, 2, nh, d // nh).transpose(1, 2)
    kh = (keys @ wk.T + bk).view(3, 6, nh, d // nh).transpose(1, 2)
    logits = qh @ kh.transpose(-1, -2) / (d // nh) ** 0.5
    valid = torch.cat([torch.ones(3, 1, dtype=torch.bool), mask], 1)
    p = logits.masked_fill(~valid[:, None, None, :], float("-inf")).softmax(-1).mean(1)
    with torch.no_grad():
        assert torch.allclose(w, p[..., 1:], atol=1e-6)
        assert torch.allclose(1 - w.sum(-1), p[..., 0], atol=1e-6)
        assert (p[..., 0] > 0).all() and torch.allclose(p[2, :, 0], torch.ones(2))
    mem2 = mem.clone()
    mem2[0, 3:] = 99.0
    out2, _ = att(q, mem2, mask)
    assert torch.allclose(out2, out, atol=1e-6)


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_policy_state_carry_and_resets(rnn):
    torch.manual_seed(0)
    pol = RecurrentPolicy(6, 4, hidden_dim=8, rnn=rnn, action_embed_dim=3)
    x, aux = torch.randn(2, 8, 6), torch.randn(2, 8, 4)
    prev = torch.randint(-1, 4, (2, 8))
    bump = torch.rand(2, 8) < 0.3
    full, _ = pol(x, prev, bump, aux, pol.initial_state(2))
    h = pol.initial_state(2)
    a, h = pol(x[:, :5], prev[:, :5], bump[:, :5], aux[:, :5], h)
    b, _ = pol(x[:, 5:], prev[:, 5:], bump[:, 5:], aux[:, 5:], h)
    assert torch.allclose(torch.cat([a.logits, b.logits], 1), full.logits, atol=1e-5)
    assert torch.allclose(torch.cat([a.progress, b.progress], 1), full.progress, atol=1e-5)
    # an episode start inside the sequence == a fresh run from there
    starts = torch.zeros(2, 8, dtype=torch.bool)
    starts[0, 4] = True
    mid, _ = pol(x, prev, bump, aux, pol.initial_state(2), starts)
    fresh, _ = pol(x[:, 4:], prev[:, 4:], bump[:, 4:], aux[:, 4:], pol.initial_state(2))
    assert torch.allclose(mid.logits[0, 4:], fresh.logits[0], atol=1e-5)
    assert torch.allclose(mid.logits[1], full.logits[1], atol=1e-5)
    assert not torch.allclose(mid.logits[0, 4:], full.logits[0, 4:])
    # the auxiliary heads read only the step's aux features, not the recurrent state: carrying
    # and resets leave them unchanged, and a change of aux at one step moves only that step
    for head in ("progress", "goal_sensor"):
        assert torch.allclose(getattr(mid, head), getattr(full, head), atol=1e-6), head
        assert torch.allclose(getattr(fresh, head)[0], getattr(full, head)[0, 4:], atol=1e-6)
    aux2 = aux.clone()
    aux2[0, 6] += 1.0
    moved, _ = pol(x, prev, bump, aux2, pol.initial_state(2))
    changed = ~torch.isclose(moved.progress, full.progress, atol=1e-7)
    assert changed[0, 6] and changed.sum() == 1
    assert torch.equal(moved.logits, full.logits)
    assert full.goal_sensor.shape == (2, 8) and full.features.shape == (2, 8, 8)


def test_policy_reads_the_collision_bit_from_that_step_on():
    """A collision at step 3 changes the action logits at step 3 and (through the recurrence)
    after it, and nothing before it."""
    torch.manual_seed(0)
    pol = RecurrentPolicy(6, 4, hidden_dim=8, action_embed_dim=3)
    x, aux, prev = torch.randn(1, 6, 6), torch.randn(1, 6, 4), torch.ones(1, 6, dtype=torch.long)
    free = torch.zeros(1, 6, dtype=torch.bool)
    hit = free.clone()
    hit[0, 3] = True
    a, _ = pol(x, prev, free, aux, pol.initial_state(1))
    b, _ = pol(x, prev, hit, aux, pol.initial_state(1))
    same = torch.isclose(a.logits, b.logits, atol=1e-7).all(-1)[0]
    assert same.tolist() == [True, True, True, False, False, False]


def test_panorama_encoder_archs_and_heading_sensitivity():
    rgb = torch.randint(0, 256, (2, H, W, 3), dtype=torch.uint8)
    depth = torch.rand(2, H, W) * 5
    for arch in ("small", "resnet18"):
        enc = PanoramaEncoder(arch=arch, out_dim=12, width=4, spatial_channels=2).eval()
        e = enc(rgb, depth)
        assert e.shape == (2, 12) and torch.isfinite(e).all()
        # a turn in place (circular shift) changes the embedding: the policy needs the heading
        shifted = enc(rgb.roll(63, dims=2), depth.roll(63, dims=2))
        assert not torch.allclose(shifted, e, atol=1e-4), arch


# ---------------------------------------------------------------------------- encoders


def test_box_stats_descriptor_equals_reference_loop():
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (3, H, W, 3), generator=g, dtype=torch.uint8)
    x0 = torch.randint(0, W - 2, (3, 9), generator=g).float()
    y0 = torch.randint(0, H - 2, (3, 9), generator=g).float()
    boxes = torch.stack([x0 + 0.3, y0, x0 + 1 + torch.randint(0, 40, (3, 9), generator=g),
                         y0 + 1 + torch.randint(0, 30, (3, 9), generator=g)], -1)
    boxes[0, 0] = torch.tensor([5.0, 5.0, 6.0, 6.0])  # a single pixel
    boxes[1, 1] = torch.tensor([0.0, 0.0, float(W), float(H)])  # everything
    mask = torch.rand(3, 9, generator=g) < 0.7
    mask[0, 0] = mask[1, 1] = True
    ref = ObjectDescriptor()(rgb, boxes, mask)
    out = BoxStatsDescriptor()(rgb, boxes, mask)
    assert torch.allclose(out, ref, atol=1e-5)


@pytest.mark.parametrize("layout", ["separate", "shared"])
def test_checkpoint_graph_encoders_build_and_rebuild(tmp_path, layout):
    from tsgm.models.encoders import ImageEncoder, ObjectEncoder, SharedEncoder, save_encoder

    torch.manual_seed(0)
    if layout == "shared":  # one file, one trunk pass for both features
        img = save_encoder(SharedEncoder(width=4, object_dim=6, object_hidden=8, image_dim=12,
                                         image_hidden=8, category_hidden=4, category_dim=4),
                           tmp_path / "shared.pt")
        obj = None
    else:
        img = save_encoder(ImageEncoder(embed_dim=12, width=4, hidden_dim=8, use_depth=True),
                           tmp_path / "image.pt")
        obj = save_encoder(ObjectEncoder(embed_dim=6, width=4, hidden_dim=8, category_hidden=4,
                                         category_dim=4), tmp_path / "object.pt")
    agent = small_agent(memory=dict(image_checkpoint=str(img),
                                    object_checkpoint=None if obj is None else str(obj)))
    ge = agent.graph_encoders
    assert (ge.shared is not None) == (layout == "shared")
    assert (ge.image_dim, ge.object_dim) == (12, 6) and not ge.needs_fit
    assert not any(p.requires_grad for p in ge.parameters())
    agent.train()
    assert not ge.training  # frozen encoders stay in inference mode
    batch = synthetic_batch(T=4)
    out, _ = agent.forward_sequence(batch)
    # a rebuilt agent (recorded architecture, weights from the state_dict) gives the same
    again = TSGMAgent(**SMALL, graph_encoder_arch=agent.graph_encoder_arch)
    again.load_state_dict(agent.state_dict())
    agent.eval()
    out1, _ = agent.forward_sequence(batch)
    out2, _ = again.eval().forward_sequence(batch)
    assert torch.allclose(out1.logits, out2.logits, atol=1e-5)
    assert out.num_object_nodes[:, -1].min() > 0


def test_unfitted_descriptor_is_refused():
    agent = small_agent()
    with pytest.raises(RuntimeError, match="not fitted"):
        agent.forward_sequence(synthetic_batch(T=2))


# ---------------------------------------------------------------------------- the agent


def test_forward_sequence_equals_act_step_by_step():
    """One code path: a window through forward_sequence == the same steps through act() (the
    env-step API), teacher-forcing the previous actions."""
    batch = synthetic_batch(B=2, T=10)
    agent = fitted(small_agent(), batch)
    out, state = agent.forward_sequence(batch)
    ev = out.events
    assert (ev == int(GraphEvent.NEW_NODE)).any() and (ev == int(GraphEvent.STAY)).any()
    assert (ev == int(GraphEvent.LOCALIZED)).any()
    s = agent.initial_state(2)
    logits = []
    for t in range(10):
        obs = {k: batch[k][:, t].numpy() for k in agent_mod.STEP_OBS_KEYS}
        obs.update({k: batch[k].numpy() for k in agent_mod.GOAL_OBS_KEYS})
        s.prev_action = batch["prev_action"][:, t].clone()
        a, s, o = agent.act(obs, s, deterministic=True)
        logits.append(o.logits[:, 0])
        assert torch.equal(a, o.logits[:, 0].argmax(-1))
    assert torch.allclose(torch.stack(logits, 1), out.logits, atol=1e-4)
    assert torch.equal(s.graph.image_mask, state.graph.image_mask)
    assert torch.allclose(s.graph.image_features, state.graph.image_features, atol=1e-6)


@pytest.mark.parametrize("over", [
    dict(node_age=True),
    dict(policy=dict(aux_from="context", direction_bins=12, feed_aux=True)),
    dict(policy=dict(aux_from="recurrent", direction_bins=12, feed_aux=True)),
    dict(fusion="early"),
    dict(goal_objects=True),
    dict(goal_similarity=True),
])
def test_goal_directed_options_keep_sequence_and_act_equal(over):
    """The node-age cue and the aux heads' sources through forward_sequence == act() step by
    step. The age embedding starts at zero (the model without it), so it is randomised here:
    a window reads its graphs from snapshots taken when they changed, act from one per step,
    and the current node's age must agree while the agent STAYs."""
    batch = synthetic_batch(B=2, T=10)
    agent = fitted(small_agent(**over), batch)
    if agent.node_age is not None:
        torch.nn.init.normal_(agent.node_age.weight)
    out, _ = agent.forward_sequence(batch)
    assert (out.events == int(GraphEvent.STAY)).any()
    s = agent.initial_state(2)
    logits, progress = [], []
    for t in range(10):
        obs = {k: batch[k][:, t].numpy() for k in agent_mod.STEP_OBS_KEYS}
        obs.update({k: batch[k].numpy() for k in (*agent_mod.GOAL_OBS_KEYS,
                                                   *agent_mod.GOAL_OBJECT_KEYS)})
        s.prev_action = batch["prev_action"][:, t].clone()
        _, s, o = agent.act(obs, s, deterministic=True)
        logits.append(o.logits[:, 0])
        progress.append(o.progress[:, 0])
    assert torch.allclose(torch.stack(logits, 1), out.logits, atol=1e-4)
    assert torch.allclose(torch.stack(progress, 1), out.progress, atol=1e-5)
    if agent.node_age is not None:  # and the cue is not a no-op: without it the actions differ
        agent.node_age = None
        assert not torch.allclose(agent.forward_sequence(batch)[0].logits, out.logits,
                                  atol=1e-4)
    if agent.goal_objects:  # the goal's detections matter: other goal objects, other actions
        other = {**batch, "goal_det_categories": (batch["goal_det_categories"] % 90) + 1}
        assert not torch.allclose(agent.forward_sequence(other)[0].logits, out.logits,
                                  atol=1e-4)
        with pytest.raises(ValueError, match="goal_objects=True needs object nodes"):
            small_agent(goal_objects=True, memory=dict(objects=False))
    if agent.goal_similarity is not None:  # the cue reads the goal: another goal, other logits
        # (the goal embedding and the cue both change; the cue alone is tested below)
        with pytest.raises(ValueError, match="goal_similarity=True needs the frozen graph"):
            small_agent(goal_similarity=True, memory=dict(type="none"))


def test_goal_similarity_cue_by_hand():
    """The encoding puts a full bump on its centre (-0.2 and 1.0 are the end centres) and
    exp(-1) one width away; the agent's cue is the cosine of the frozen observation and goal
    features: the same panorama as observation and goal gives cosine 1, and replacing only the
    cue's input (not the goal embedding) changes the logits."""
    enc = agent_mod.SimilarityEncoding()
    phi = enc(torch.tensor([-0.2, 1.0, 1.0 - 0.08]))
    assert phi.shape == (3, 16)
    assert phi[0, 0] == 1.0 and phi[1, -1] == 1.0
    assert phi[2, -1] == pytest.approx(math.exp(-1.0), rel=1e-5)
    batch = synthetic_batch(B=2, T=4)
    agent = fitted(small_agent(goal_similarity=True), batch)
    same = {**batch, "goal_rgb": batch["rgb"][:, 0], "goal_depth": batch["depth"][:, 0]}
    mem = agent.build_memory(same, agent.initial_state(2))
    sim = torch.nn.functional.cosine_similarity(mem.image_features[:, 0],
                                                mem.goal_features, dim=-1)
    assert torch.allclose(sim, torch.ones(2), atol=1e-5)
    seen = []
    cue = agent.goal_similarity
    hook = cue.register_forward_hook(lambda m, args, out: seen.append(args[0]))
    out, _ = agent.forward_memory(same, mem, agent.initial_state(2))
    hook.remove()
    (cosines,) = seen  # the cue's input: step 0 sees the goal's own panorama
    assert torch.allclose(cosines.view(2, 4)[:, 0], torch.ones(2), atol=1e-5)
    # act reports the cosine, and the stop rules read it: the goal's own panorama (cos 1)
    # passes a 0.99 rule and gate, another place's does not
    obs = {k: same[k][:, 0].numpy() for k in agent_mod.STEP_OBS_KEYS}
    obs.update({k: same[k].numpy() for k in (*agent_mod.GOAL_OBS_KEYS,
                                              *agent_mod.GOAL_OBJECT_KEYS)})
    a, _, o = agent.act(obs, deterministic=True, goal_similarity_threshold=0.99)
    assert torch.allclose(o.goal_similarity[:, 0], torch.ones(2), atol=1e-5)
    assert (a == 0).all()
    away = {**obs, "goal_rgb": batch["rgb"][:, 3].flip(0).numpy(),
            "goal_depth": batch["depth"][:, 3].flip(0).numpy()}
    a, _, o = agent.act(away, deterministic=True, stop_threshold=1e-9,
                        goal_similarity_gate=0.99)
    assert (o.goal_similarity[:, 0] < 0.99).all() and (a != 0).all()  # vetoed though p >= 1e-9
    with torch.no_grad():  # the cue reaches the actions: silenced, the logits move
        cue[1].weight.zero_()
        cue[1].bias.fill_(-1.0)
    assert not torch.allclose(agent.forward_memory(same, mem, agent.initial_state(2))[0].logits,
                              out.logits, atol=1e-4)


def test_goal_similarity_stays_right_in_the_lanes_another_lanes_reset_passes_by():
    """The evaluator resets one lane while the others play on: each lane's cue must stay
    cos(its observation, its own goal) (a dropped cache once left the other lanes' goal rows
    at zero, cosine 0, until their own reset)."""
    batch = synthetic_batch(B=2, T=4)
    agent = fitted(small_agent(goal_similarity=True), batch)
    enc = agent.graph_encoders

    def obs_at(t: int, goal_rgb, goal_depth) -> dict:
        o = {k: batch[k][:, t].numpy() for k in agent_mod.STEP_OBS_KEYS}
        o.update({k: batch[k].numpy() for k in agent_mod.GOAL_OBJECT_KEYS})
        return {**o, "goal_rgb": goal_rgb.numpy(), "goal_depth": goal_depth.numpy()}

    def expected(t: int, goal_rgb, goal_depth) -> torch.Tensor:
        f = enc.encode_images(batch["rgb"][:, t], batch["depth"][:, t])
        return torch.nn.functional.cosine_similarity(f, enc.encode_images(goal_rgb, goal_depth))

    goal_rgb, goal_depth = batch["goal_rgb"].clone(), batch["goal_depth"].clone()
    _, s, o = agent.act(obs_at(0, goal_rgb, goal_depth))
    assert torch.allclose(o.goal_similarity[:, 0], expected(0, goal_rgb, goal_depth), atol=1e-5)
    s = agent.reset_state(s, torch.tensor([True, False]))  # lane 0: a new episode, new goal
    goal_rgb[0], goal_depth[0] = batch["rgb"][0, 3], batch["depth"][0, 3]
    for t in (1, 2):
        _, s, o = agent.act(obs_at(t, goal_rgb, goal_depth), s)
        assert torch.allclose(o.goal_similarity[:, 0], expected(t, goal_rgb, goal_depth),
                              atol=1e-5), t


def test_early_fusion_sees_the_goal_in_every_frame():
    """fusion=early: the panorama encoder takes observation and goal stacked (8 channels), so
    a frame's embedding changes with the goal; late fusion's does not."""
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (2, H, W, 3), generator=g, dtype=torch.uint8)
    depth = torch.rand(2, H, W, generator=g) * 5
    goal_a = torch.randint(0, 256, (2, H, W, 3), generator=g, dtype=torch.uint8)
    goal_b = torch.randint(0, 256, (2, H, W, 3), generator=g, dtype=torch.uint8)
    valid = torch.ones(2, dtype=torch.bool)
    early = small_agent(fusion="early")
    assert early.encoder.trunk[0].conv.in_channels == 8
    a = early._embed_frames(rgb, depth, valid, goal_a, depth)
    b = early._embed_frames(rgb, depth, valid, goal_b, depth)
    assert not torch.allclose(a, b)
    late = small_agent()
    assert late.encoder.trunk[0].conv.in_channels == 4
    with pytest.raises(ValueError, match="fusion must be one of"):
        small_agent(fusion="middle")
    with pytest.raises(ValueError, match="needs the goal"):
        early.encoder(rgb, depth)


def test_windows_carry_rnn_and_graph_state():
    batch = synthetic_batch(B=2, T=10, seed=1)
    agent = fitted(small_agent(), batch)
    full, _ = agent.forward_sequence(batch)
    a, st = agent.forward_sequence(window(batch, 0, 6))
    b, _ = agent.forward_sequence(window(batch, 6, 10), st)
    assert torch.allclose(torch.cat([a.logits, b.logits], 1), full.logits, atol=1e-5)
    assert torch.allclose(torch.cat([a.progress, b.progress], 1), full.progress, atol=1e-5)
    assert torch.equal(torch.cat([a.num_image_nodes, b.num_image_nodes], 1),
                       full.num_image_nodes)
    # continues=False starts the lanes afresh: the carried state is ignored
    fresh, _ = agent.forward_sequence(window(batch, 0, 6), st)
    assert torch.allclose(fresh.logits, a.logits, atol=1e-6)


def test_lanes_are_independent_and_padding_is_inert():
    batch = synthetic_batch(B=3, T=8, seed=2)
    agent = fitted(small_agent(), batch)
    out, _ = agent.forward_sequence(batch)
    one = {k: v[1:2] for k, v in batch.items()}
    out1, _ = agent.forward_sequence(one)  # lane 1 alone: smaller graphs, no cross-lane padding
    assert torch.allclose(out1.logits, out.logits[1:2], atol=1e-5)
    padded = {k: v.clone() for k, v in batch.items()}
    padded["mask"][0, 5:] = False  # lane 0's last steps become padding
    out_p, st = agent.forward_sequence(padded)
    assert torch.allclose(out_p.logits[0, :5], out.logits[0, :5], atol=1e-5)
    assert torch.allclose(out_p.logits[1:], out.logits[1:], atol=1e-5)
    assert int(st.graph.step[0]) == 5  # padded steps did not update the graph


def test_deduplicated_mixer_equals_recomputing_every_step(monkeypatch):
    batch = synthetic_batch(B=2, T=10, seed=3)
    agent = fitted(small_agent(), batch)
    out, _ = agent.forward_sequence(batch)
    mem = agent.build_memory(batch, agent.initial_state(2))
    assert mem.view.num_graphs < 2 * 10  # STAY steps share their graph
    monkeypatch.setattr(agent_mod, "_UNCHANGED", ())  # snapshot every step
    every, _ = agent.forward_sequence(batch)
    assert agent.build_memory(batch, agent.initial_state(2)).view.num_graphs == 2 * 10
    assert torch.allclose(every.logits, out.logits, atol=1e-6)


@pytest.mark.parametrize("variant", ["vgm", "rgbd_rl", "lstm"])
def test_baselines_are_compositions_of_the_same_parts(variant):
    over = {
        "vgm": dict(memory=dict(objects=False), mixer=dict(update_type="none")),
        "rgbd_rl": dict(memory=dict(type="none")),
        "lstm": dict(policy=dict(rnn="lstm")),
    }[variant]
    batch = synthetic_batch(B=2, T=6, seed=4)
    agent = fitted(small_agent(**over), batch)
    out, state = agent.forward_sequence(batch)
    assert out.logits.shape == (2, 6, 4) and torch.isfinite(out.logits).all()
    other = {**batch, "det_boxes": batch["det_boxes"].flip(1),
             "det_categories": (batch["det_categories"] + 7) % 90 + 1}
    out2, _ = agent.forward_sequence(other)
    if variant == "vgm":
        assert agent.graph_encoders.obj is None and not hasattr(agent, "object_attention")
        assert torch.allclose(out2.logits, out.logits, atol=1e-6)  # detections are ignored
        assert (out.num_image_nodes > 0).all() and (out.num_object_nodes == 0).all()
    elif variant == "rgbd_rl":
        assert state.graph is None and agent.graph_encoders is None
        assert out.num_image_nodes is None
        assert torch.allclose(out2.logits, out.logits, atol=1e-6)
    else:
        assert isinstance(state.rnn, tuple)
        assert not torch.allclose(out2.logits, out.logits, atol=1e-6)  # TSGM sees objects
    # every trainable parameter gets a gradient from the BC loss (DDP needs no unused ones)
    loss = out.logits.logsumexp(-1).mean() + out.progress.mean() + out.goal_sensor.mean()
    loss.backward()
    unused = [n for n, p in agent.named_parameters() if p.requires_grad and p.grad is None]
    assert unused == []
