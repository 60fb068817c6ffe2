"""One backbone pass per panorama (issue 15): the SharedEncoder, its two training stages, the
graph encoders built on it, and the errors for checkpoints that do not belong together."""

from __future__ import annotations

import json

import pytest
import torch

from stages import run_stage
from tsgm.models.agent import GraphEncoders
from tsgm.models.encoders import (
    CheckpointError,
    ImageEncoder,
    ObjectEncoder,
    SharedEncoder,
    load_shared_encoder,
    save_encoder,
)

SMALL = dict(width=8, object_hidden=16, object_dim=8, image_dim=12, image_hidden=16,
             category_hidden=8, category_dim=4)


def _frames(n: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (n, 64, 252, 3), dtype=torch.uint8, generator=g)
    depth = torch.rand(n, 64, 252, generator=g) * 6
    boxes = torch.tensor([[10.0, 20, 30, 50], [200, 5, 250, 60], [100, 30, 104, 34],
                          [0, 0, 0, 0]]).expand(n, 4, 4).clone()
    mask = torch.tensor([True, True, True, False]).expand(n, 4).clone()
    mask[-1, 1:] = False  # the last frame has one detection
    return rgb, depth, boxes, mask


def test_shared_encoder_one_pass_equals_each_half_alone():
    torch.manual_seed(0)
    enc = SharedEncoder(**SMALL).eval()
    rgb, depth, boxes, mask = _frames()
    x = enc.prepare(rgb, depth)
    assert x.shape == (3, 4, 64, 252)
    img, obj = enc.encode(x, boxes, mask)
    # the image half alone (forward) and the object half alone (ROI per valid box)
    assert torch.allclose(img, enc(x), atol=1e-6)
    b, k = mask.nonzero(as_tuple=True)
    rois = torch.cat([b[:, None].float(), boxes[b, k]], 1)
    assert torch.allclose(obj[mask], enc.embed_rois(x, rois), atol=1e-6)
    assert (obj[~mask] == 0).all()
    assert torch.allclose(img.norm(dim=-1), torch.ones(3), atol=1e-5)
    assert img.shape == (3, 12) and obj.shape == (3, 4, 8)
    # the trunk is conv4 at stride 8: an 8 x 32 map for a 64 x 252 panorama; half the input
    # size halves it, and boxes stay in the original pixels
    assert enc.feature_map(x).shape == (3, 32, 8, 32)
    half = SharedEncoder(**SMALL, input_scale=0.5).eval()
    assert half.feature_map(x).shape[-2:] == (4, 16)
    _, obj_half = half.encode(x, boxes, mask)
    assert obj_half.shape == (3, 4, 8) and (obj_half[~mask] == 0).all()


def test_graph_encoders_shared_pass_equals_two_pass_path_with_equal_weights(tmp_path):
    """The shared layout's one pass gives the features the separate layout gives when its two
    encoders hold the same weights (the same SharedEncoder as the image and as the object
    encoder, each run on its own)."""
    torch.manual_seed(1)
    enc = SharedEncoder(**SMALL)
    path = save_encoder(enc, tmp_path / "shared.pt", {"tau_i": 0.7})
    ge = GraphEncoders.from_paths(str(path), None)
    assert ge.shared is not None and ge.has_objects and ge.image_dim == 12 and ge.object_dim == 8
    rgb, depth, boxes, mask = _frames(4, seed=2)
    one_img, one_obj = ge.encode_frames(rgb, depth, boxes, mask)
    ref = load_shared_encoder(path)
    x = ref.prepare(rgb, depth)
    two_img = ref(x)                                        # pass 1: image
    two_obj = ref.encode(x, boxes, mask, images=False)[1]   # pass 2: objects
    assert torch.allclose(one_img, two_img, atol=1e-6)
    assert torch.allclose(one_obj, two_obj, atol=1e-6)
    assert torch.allclose(ge.encode_images(rgb, depth), two_img, atol=1e-6)
    assert torch.allclose(ge.encode_objects(rgb, boxes, mask, depth), two_obj, atol=1e-6)
    with pytest.raises(ValueError, match="reads RGB-D, pass depth"):
        ge.encode_objects(rgb, boxes, mask)
    # a batch of (B, T) frames (what BC and act use) == frame by frame
    batch = {"rgb": rgb.view(2, 2, 64, 252, 3), "depth": depth.view(2, 2, 64, 252),
             "det_boxes": boxes.view(2, 2, 4, 4), "det_mask": mask.view(2, 2, 4),
             "mask": torch.tensor([[True, True], [True, False]]),
             "goal_rgb": rgb[:2], "goal_depth": depth[:2]}
    out = ge.encode_batch(batch, chunk=1)
    assert torch.allclose(out["graph_image_features"][0], two_img[:2], atol=1e-6)
    assert torch.allclose(out["graph_object_features"][1, 0], two_obj[2], atol=1e-6)
    assert (out["graph_image_features"][1, 1] == 0).all()  # the masked frame
    # a saved agent's recorded arch rebuilds the same layout (weights come from its state)
    rebuilt = GraphEncoders.from_arch(ge.arch)
    rebuilt.load_state_dict(ge.state_dict())
    assert torch.allclose(rebuilt.encode_frames(rgb, depth, boxes, mask)[1], one_obj)
    # VGM-style use (objects=False): the object half is not run and not offered
    img_only = GraphEncoders.from_paths(str(path), None, objects=False)
    assert img_only.encode_frames(rgb, depth, boxes, mask)[1] is None
    assert not img_only.has_objects


def test_checkpoints_that_do_not_belong_together_stop_with_both_names(tmp_path):
    torch.manual_seed(2)
    backbone = SharedEncoder(**{**SMALL, "image_dim": 0})
    b_path = save_encoder(backbone, tmp_path / "object_encoder.pt")
    full = SharedEncoder(**SMALL)
    full.load_state_dict(backbone.state_dict(), strict=False)
    from tsgm.data.shards import sha256_file

    f_path = save_encoder(full, tmp_path / "image_encoder.pt",
                          {"backbone_checkpoint": str(b_path),
                           "backbone_sha256": sha256_file(b_path)})
    # the object stage's checkpoint the image stage was built on: accepted, one pass
    assert GraphEncoders.from_paths(str(f_path), str(b_path)).shared is not None
    # another object checkpoint: refused, naming both files
    other = save_encoder(SharedEncoder(**{**SMALL, "image_dim": 0}), tmp_path / "other.pt")
    with pytest.raises(CheckpointError) as e:
        GraphEncoders.from_paths(str(f_path), str(other))
    assert "other.pt" in str(e.value) and "image_encoder.pt" in str(e.value)
    # a separate ObjectEncoder beside a shared image checkpoint: refused too
    sep = save_encoder(ObjectEncoder(width=8, hidden_dim=16, embed_dim=8), tmp_path / "sep.pt")
    with pytest.raises(CheckpointError, match="sep.pt"):
        GraphEncoders.from_paths(str(f_path), str(sep))
    # the object stage's output alone has no image branch
    with pytest.raises(CheckpointError, match="without an image branch"):
        GraphEncoders.from_paths(str(b_path), None)
    # a shared object checkpoint beside a separate image encoder
    img = save_encoder(ImageEncoder(width=8, hidden_dim=16, embed_dim=12), tmp_path / "img.pt")
    with pytest.raises(CheckpointError, match="img.pt"):
        GraphEncoders.from_paths(str(img), str(b_path))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("shared_cache")


@pytest.mark.slow  # ~28 s: a whole pretraining stage
def test_image_stage_trains_its_branch_on_the_frozen_backbone(tmp_path, cache_dir):
    torch.manual_seed(3)
    # the smoke preset's trunk: width 16, RGB-D, GroupNorm
    backbone = SharedEncoder(width=16, object_hidden=64, image_dim=0)
    b_path = save_encoder(backbone, tmp_path / "object_encoder.pt", {"tau_o": 0.6, "nmi": 0.5})
    out = tmp_path / "run"
    res = run_stage("pretrain_image", ["preset=smoke", f"hydra.run.dir={out}",
                                       f"data.cache_dir={cache_dir}",
                                       f"backbone_checkpoint={b_path}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["train_loss_last"] < m["train_loss_first"]
    enc = load_shared_encoder(out / "image_encoder.pt")
    assert enc.has_image_branch and enc.image_dim == 64
    # the trunk and object head are the backbone's, bit for bit (frozen during training)
    saved = backbone.state_dict()
    for k, v in enc.state_dict().items():
        if not k.startswith(("image_stage.", "image_head.")):
            assert torch.equal(v, saved[k]), k
    meta = enc.checkpoint_meta
    assert meta["backbone_checkpoint"] == str(b_path) and meta["object_tau_o"] == 0.6
    assert meta["tau_i"] == pytest.approx(m["tau_i"])
    # and the pair is accepted by the graph encoders
    assert GraphEncoders.from_paths(str(out / "image_encoder.pt"), str(b_path)).shared is not None

    # a backbone whose trunk does not match the config: the error names both
    narrow = save_encoder(SharedEncoder(width=8, image_dim=0), tmp_path / "narrow.pt")
    res = run_stage("pretrain_image", ["preset=smoke", f"hydra.run.dir={tmp_path / 'bad'}",
                                       f"data.cache_dir={cache_dir}",
                                       f"backbone_checkpoint={narrow}"], tmp_path)
    assert res.returncode != 0
    assert "narrow.pt" in res.stderr and "model.width=16 vs 8" in res.stderr


def test_batched_act_over_envs_equals_one_env_at_a_time(tmp_path):
    """One forward for all lanes of a vector env gives each lane what it gets alone."""
    from hydra import compose, initialize_config_dir

    from tsgm.config import CONF_DIR
    from tsgm.models.checkpoint import build_agent

    torch.manual_seed(4)
    path = save_encoder(SharedEncoder(**SMALL), tmp_path / "shared.pt")
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[
            "preset=smoke", "experiment=tsgm", f"model.memory.image_checkpoint={path}",
            "model.memory.image_threshold=0.9999", "model.memory.object_threshold=0.9999"])
    agent = build_agent(cfg.model).eval()
    B, T = 3, 6
    g = torch.Generator().manual_seed(0)
    steps = []
    for _ in range(T):
        rgb, depth, boxes, mask = _frames(B, seed=int(torch.randint(0, 1000, (1,), generator=g)))
        steps.append({"rgb": rgb.numpy(), "depth": depth.numpy(), "det_boxes": boxes.numpy(),
                      "det_categories": torch.randint(1, 80, (B, 4), generator=g).numpy(),
                      "det_scores": torch.rand(B, 4, generator=g).numpy(),
                      "det_mask": mask.numpy(), "collided": torch.zeros(B, dtype=torch.int8)
                      .numpy()})
    goal = _frames(B, seed=99)
    for o in steps:
        o["goal_rgb"], o["goal_depth"] = goal[0].numpy(), goal[1].numpy()

    def lanes(o: dict, sel: slice) -> dict:
        return {k: v[sel] for k, v in o.items()}

    with torch.inference_mode():
        state, batched_logits, batched_actions = None, [], []
        for o in steps:
            a, state, out = agent.act(o, state, deterministic=True)
            batched_actions.append(a)
            batched_logits.append(out.logits[:, 0])
        nodes = state.graph.num_image_nodes.clone()
        for b in range(B):
            state = None
            for t, o in enumerate(steps):
                a, state, out = agent.act(lanes(o, slice(b, b + 1)), state, deterministic=True)
                assert int(a[0]) == int(batched_actions[t][b])
                assert torch.allclose(out.logits[0, 0], batched_logits[t][b], atol=1e-5)
            assert int(state.graph.num_image_nodes[0]) == int(nodes[b])
        assert int(nodes.max()) >= 2  # the graphs grew

        # lane 1 starts a new episode (another goal) at step 3: only its goal is re-encoded,
        # and every lane still acts as it would alone
        new_goal = _frames(B, seed=123)
        for o in steps[3:]:
            o["goal_rgb"] = o["goal_rgb"].copy()
            o["goal_depth"] = o["goal_depth"].copy()
            o["goal_rgb"][1], o["goal_depth"][1] = new_goal[0][1].numpy(), new_goal[1][1].numpy()
        state, batched_logits = None, []
        for t, o in enumerate(steps):
            if t == 3:
                state = agent.reset_state(state, torch.tensor([False, True, False]))
                assert state.stale_goal_lanes().tolist() == [1]
            _, state, out = agent.act(o, state, deterministic=True)
            assert state.stale_goal_lanes().numel() == 0
            batched_logits.append(out.logits[:, 0])
        for b, start in ((0, 0), (1, 3)):
            state = None
            for t, o in enumerate(steps[start:], start):
                _, state, out = agent.act(lanes(o, slice(b, b + 1)), state, deterministic=True)
                assert torch.allclose(out.logits[0, 0], batched_logits[t][b], atol=1e-5), (b, t)
