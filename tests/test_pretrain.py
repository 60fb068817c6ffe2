"""The pretraining stages: encoders, checkpoints, caches, a few-step run of each stage."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
import torch

from stages import run_stage
from tsgm.models.encoders import (
    CheckpointError,
    ImageEncoder,
    ObjectEncoder,
    load_image_encoder,
    load_object_encoder,
    load_shared_encoder,
    prepare_panorama,
    save_encoder,
)
from tsgm.models.graph_encoders import graph_encoders_from_checkpoints

SMALL_OBJECT = dict(width=8, hidden_dim=16, embed_dim=8, category_hidden=8, category_dim=4)
SMALL_IMAGE = dict(width=8, hidden_dim=16, embed_dim=12)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """One pretraining-data cache for the whole module (the stage runs share it)."""
    return tmp_path_factory.mktemp("pretrain_cache")


# ------------------------------------------------------------------------- encoders


def test_object_encoder_shapes_masks_and_node_state():
    torch.manual_seed(0)
    enc = ObjectEncoder(**SMALL_OBJECT).eval()
    images = torch.rand(2, 3, 64, 252)
    boxes = torch.tensor([[[10.0, 20, 30, 50], [200, 5, 250, 60], [0, 0, 0, 0]],
                          [[100.0, 30, 104, 34], [0, 0, 0, 0], [0, 0, 0, 0]]])
    mask = torch.tensor([[True, True, False], [True, False, False]])
    assert enc.feature_map(images).shape == (2, 32, 8, 32)  # conv4, output stride 8
    f = enc(images, boxes, mask)
    assert f.shape == (2, 3, 8)
    norms = f.norm(dim=-1)
    assert torch.allclose(norms[mask], torch.ones(3), atol=1e-5) and (norms[~mask] == 0).all()
    # padded forward == ROI forward
    rois = torch.tensor([[0.0, 10, 20, 30, 50], [0, 200, 5, 250, 60], [1, 100, 30, 104, 34]])
    assert torch.allclose(f[mask], enc.embed_rois(images, rois), atol=1e-5)
    cats = torch.tensor([[62, 1, 0], [90, 0, 0]])
    z = enc.node_state(images, boxes, cats, mask)
    assert z.shape == (2, 3, enc.node_dim) and enc.node_dim == 8 + 4
    assert torch.equal(z[..., :8], f) and (z[~mask] == 0).all()
    with pytest.raises(ValueError, match=r"category ids must be in \[0, 90\]"):
        enc.embed_categories(torch.tensor([91]))
    assert ObjectEncoder(**SMALL_OBJECT, output_stride=16).feature_map(images).shape[-2:] == (4, 16)


def test_image_encoder_shapes_and_inputs():
    enc = ImageEncoder(**SMALL_IMAGE, use_depth=True).eval()
    rgb = np.random.default_rng(0).integers(0, 256, (3, 64, 252, 3), dtype=np.uint8)
    depth = np.full((3, 64, 252), 20.0, np.float32)
    x = enc.prepare(rgb, depth)
    assert x.shape == (3, 4, 64, 252) and float(x[:, 3].max()) == 1.0  # depth clipped
    y = enc(x)
    assert y.shape == (3, 12) and torch.allclose(y.norm(dim=-1), torch.ones(3), atol=1e-5)
    assert enc.features(x).shape == (3, 64)
    with pytest.raises(ValueError, match="use_depth=True"):
        enc.prepare(rgb)
    with pytest.raises(ValueError, match=r"expected input \(B, 4, H, W\)"):
        enc(torch.rand(1, 3, 64, 252))
    assert prepare_panorama(rgb[0]).shape == (1, 3, 64, 252)


# ------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip_is_weights_only_and_frozen(tmp_path):
    torch.manual_seed(0)
    enc = ObjectEncoder(**SMALL_OBJECT)
    path = save_encoder(enc, tmp_path / "obj.pt", meta={"tau_o": np.float32(0.8), "nmi": 0.5})
    raw = torch.load(path, weights_only=True)
    assert raw["kind"] == "object" and raw["config"]["width"] == 8
    assert raw["meta"] == {"tau_o": pytest.approx(0.8), "nmi": 0.5}
    loaded = load_object_encoder(path)
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    assert loaded.checkpoint_meta["nmi"] == 0.5
    images, boxes = torch.rand(1, 3, 64, 252), torch.tensor([[[5.0, 5, 40, 40]]])
    assert torch.allclose(enc.eval()(images, boxes), loaded(images, boxes))

    img = ImageEncoder(**SMALL_IMAGE)
    p2 = save_encoder(img, tmp_path / "img.pt")
    x = torch.rand(2, 3, 64, 252)
    assert torch.allclose(img.eval()(x), load_image_encoder(p2)(x))

    # the graph builder's calling convention, straight from observations
    image_fn, object_fn = graph_encoders_from_checkpoints(p2, path)
    rgb = torch.randint(0, 256, (1, 64, 252, 3), dtype=torch.uint8)
    assert torch.allclose(image_fn(rgb, torch.ones(1, 64, 252)), img(img.prepare(rgb)))
    f = object_fn(rgb, boxes, torch.ones(1, 1, dtype=torch.bool))
    assert torch.allclose(f, enc(enc.prepare(rgb), boxes))


def test_checkpoint_errors_name_the_file_and_the_mismatch(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_object_encoder(missing)

    img_path = save_encoder(ImageEncoder(**SMALL_IMAGE), tmp_path / "img.pt")
    with pytest.raises(CheckpointError, match=r"img\.pt.*'image' encoder, expected an 'object'"):
        load_object_encoder(img_path)

    good = save_encoder(ObjectEncoder(**SMALL_OBJECT), tmp_path / "obj.pt")
    ckpt = torch.load(good, weights_only=True)
    ckpt["state_dict"]["head.2.weight"] = torch.zeros(3, 16)
    torch.save(ckpt, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match=r"shape\.pt.*shape mismatch.*head\.2\.weight"):
        load_object_encoder(tmp_path / "shape.pt")

    ckpt = torch.load(good, weights_only=True)
    del ckpt["state_dict"]["trunk.conv1.weight"]
    ckpt["state_dict"]["extra.weight"] = torch.zeros(1)
    torch.save(ckpt, tmp_path / "keys.pt")
    with pytest.raises(CheckpointError, match=r"keys\.pt.*missing keys \['trunk\.conv1\.weight'\]"
                                              r".*unexpected keys \['extra\.weight'\]"):
        load_object_encoder(tmp_path / "keys.pt")

    ckpt = torch.load(good, weights_only=True)
    ckpt["config"]["widht"] = 8
    torch.save(ckpt, tmp_path / "config.pt")
    with pytest.raises(CheckpointError, match=r"config\.pt.*does not build.*widht"):
        load_object_encoder(tmp_path / "config.pt")

    torch.save({"model": torch.zeros(1)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match=r"foreign\.pt: not a tsgm encoder checkpoint"):
        load_object_encoder(tmp_path / "foreign.pt")

    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"garbage\.pt: not a readable"):
        load_image_encoder(tmp_path / "garbage.pt")


# ------------------------------------------------------------------------- caches


def test_object_view_cache_is_reproducible_and_a_corrupt_file_is_named(tmp_path):
    from tsgm.data.object_crops import ObjectDataConfig, ObjectViews, build_object_views
    from tsgm.data.panoramas import CacheError

    cfg = ObjectDataConfig(cache_dir=str(tmp_path), train_houses=1, places_per_house=2,
                           views_per_place=2)
    path = build_object_views(cfg, "train", log=lambda s: None)
    a = ObjectViews(path)
    assert path.parent == tmp_path / "object_views" and len(a) > 0
    assert (a.labels[a.mask] // 10000 == 1000).all()  # house-unique labels of house 1000
    again = build_object_views(ObjectDataConfig(**{**cfg.__dict__, "rebuild": True}), "train",
                               log=lambda s: None)
    b = ObjectViews(again)
    assert again == path and np.array_equal(a.boxes, b.boxes)  # same seed, same data
    assert np.array_equal(a.get_batch([0])["rgb"], b.get_batch([0])["rgb"])
    # depth for a shared RGB-D backbone: metres, as the renderer gives them (mm precision)
    from tsgm.data.panoramas import make_simulator

    first = a.get_batch([0])
    x, y, heading = a.src.array("pose")[0]
    sim = make_simulator()
    try:
        sim.load_house(1000)
        ref = sim.render_at(float(x), float(y), float(heading)).depth
    finally:
        sim.close()
    assert first["depth"].shape == first["rgb"].shape[:3] and first["depth"].dtype == torch.float32
    np.testing.assert_allclose(first["depth"][0].numpy(), ref, atol=5e-4)
    other = build_object_views(ObjectDataConfig(**{**cfg.__dict__, "seed": 1}), "train",
                               log=lambda s: None)
    assert other != path  # the key follows the config

    path.write_bytes(b"\x89HDF\r\n garbage")
    with pytest.raises(CacheError, match=rf"{path.name} is unreadable.*data\.rebuild=true"):
        build_object_views(cfg, "train", log=lambda s: None)
    rebuilt = build_object_views(ObjectDataConfig(**{**cfg.__dict__, "rebuild": True}),
                                 "train", log=lambda s: None)
    assert np.array_equal(ObjectViews(rebuilt).boxes, a.boxes)


def test_place_batches_are_whole_places_reshuffled_and_sharded_over_ranks():
    from tsgm.data.object_crops import PlaceBatchSampler

    groups = [np.arange(3 * g, 3 * g + 3) for g in range(10)]  # 10 places x 3 views
    one = PlaceBatchSampler(groups, 2, seed=0)
    epoch1, epoch2 = list(one), list(one)
    assert len(one) == 5 and all(len(b) == 6 for b in epoch1)
    assert all(len({i // 3 for i in b}) == 2 for b in epoch1)  # two whole places a batch
    assert sorted(i for b in epoch1 for i in b) == list(range(30)) and epoch1 != epoch2
    ranks = [list(PlaceBatchSampler(groups, 2, seed=0, rank=r, world_size=2)) for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == 2  # 5 batches -> 2 per rank (equal lengths)
    seen = [i for r in ranks for b in r for i in b]
    assert len(seen) == len(set(seen)) == 24  # disjoint across ranks


# ------------------------------------------------------------------------- the stages


def test_pretrain_object_smoke_loss_falls_writes_metrics_and_checkpoint(tmp_path, cache_dir):
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env["WANDB_DISABLE_GIT"] = "true"
    # logger=wandb with no WANDB_MODE and no API key: must run offline, never prompt
    res = run_stage("pretrain_object", ["preset=smoke", f"hydra.run.dir={out}",
                                        f"data.cache_dir={cache_dir}", "logger=wandb"],
                    tmp_path, env)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["train_loss_last"] < m["train_loss_first"]
    # the headline clustering figures are those of the configured method
    headline = m["clustering"][m["cluster_method"]]
    assert (m["nmi"], m["purity"], m["nmi_per_house"], m["purity_per_house"]) == (
        headline["nmi"], headline["purity"], headline["nmi_per_house"],
        headline["purity_per_house"])
    # tau_o is the centre of the chosen interval, and it maximises balanced accuracy on the
    # same pairs the paper's tau_o (conf: eval.paper_tau = 0.8) is scored on
    choice, paper = m["tau_o_choice"], m["at_paper_tau_o"]
    assert m["tau_o"] == choice["threshold"] == pytest.approx(sum(choice["interval"]) / 2)
    assert choice["balanced_accuracy"] == pytest.approx((choice["tpr"] + choice["tnr"]) / 2)
    assert paper["threshold"] == 0.8 and choice["balanced_accuracy"] >= paper["balanced_accuracy"]
    # trained: views of one instance are more alike than views of two (wide margin here)
    same, diff = m["same_instance_similarity"], m["different_instance_similarity"]
    assert same["n"] > 0 and diff["n"] > same["n"] and same["mean"] > diff["mean"] + 0.1
    assert m["different_instance_same_category_similarity"]["n"] <= diff["n"]
    assert m["eval_instances"] > 1 and m["steps"] == 15
    # the default arch: a shared backbone's trunk and object head, RGB-D, no image branch yet
    enc = load_shared_encoder(out / "object_encoder.pt")
    assert enc.config["width"] == 16 and enc.checkpoint_meta["tau_o"] == pytest.approx(m["tau_o"])
    assert enc.use_depth and not enc.has_image_branch
    assert list((out / "wandb").glob("offline-run-*")), "wandb did not write an offline run"


def test_pretrain_image_smoke_loss_falls_writes_metrics_and_checkpoint(tmp_path, cache_dir):
    out = tmp_path / "run"
    res = run_stage("pretrain_image", ["preset=smoke", f"hydra.run.dir={out}",
                                       f"data.cache_dir={cache_dir}"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["train_loss_last"] < m["train_loss_first"]
    # retrieval well above a random neighbour; near pairs more alike than far ones
    assert m["precision_at_1"] > m["precision_at_1_chance"] + 0.2
    near, far = m["near_similarity"], m["far_similarity"]
    assert near["n"] > 0 and far["n"] > 0 and near["mean"] > far["mean"]
    assert m["roc_auc"] > 0.5
    # tau_i: centre of the chosen interval, maximising balanced accuracy over the same pairs
    # the paper's tau_i (conf: eval.paper_tau = 0.75) is scored on
    choice, paper = m["tau_i_choice"], m["at_paper_tau_i"]
    assert m["tau_i"] == choice["threshold"] == pytest.approx(sum(choice["interval"]) / 2)
    assert choice["balanced_accuracy"] == pytest.approx((choice["tpr"] + choice["tnr"]) / 2)
    assert paper["threshold"] == 0.75 and choice["balanced_accuracy"] >= paper["balanced_accuracy"]
    assert m["prototype_epochs"] == 2  # epochs 1 and 2 after one warm-up epoch
    enc = load_image_encoder(out / "image_encoder.pt")
    assert enc.use_depth and enc.embed_dim == 64
    # the default logger: one row per training step, the loss trend read from those rows
    with open(out / "csv" / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["train/loss"]]
    assert [int(r["step"]) for r in rows] == list(range(m["steps"]))
    inst = [float(r["train/instance_loss"]) for r in rows]
    loss = [float(r["train/loss"]) for r in rows]
    assert all(np.isfinite(loss)) and all(np.isfinite(inst))
    # fewer than 20 steps: the trend's first and last 10 % are one step each
    assert (m["train_loss_first"], m["train_loss_last"]) == pytest.approx((inst[0], inst[-1]))
    # loss = instance loss + proto loss (weight 1), the latter from the warm-up epoch's end on
    with_proto = [r for r in rows if r["train/proto_loss"]]
    assert {int(r["epoch"]) for r in with_proto} == {1, 2} and len(with_proto) < len(rows)
    for r in rows:
        proto = float(r["train/proto_loss"]) if r["train/proto_loss"] else 0.0
        assert float(r["train/loss"]) == pytest.approx(float(r["train/instance_loss"]) + proto)


def test_presets_logger_configs_and_typed_schemas_compose(monkeypatch):
    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException

    import tsgm.train.pretrain_image  # noqa: F401  (registers the schemas)
    import tsgm.train.pretrain_object  # noqa: F401
    from tsgm.config import CONF_DIR

    monkeypatch.delenv("WANDB_MODE", raising=False)
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        for stage in ("pretrain_object", "pretrain_image"):
            smoke = compose(stage, overrides=["preset=smoke"])
            assert smoke.model.width == 16 and smoke.trainer.accelerator == "cpu"
            gpu = compose(stage, overrides=["preset=gpu"])
            assert gpu.trainer.accelerator == "gpu" and gpu.trainer.precision == "bf16-mixed"
            cpu = compose(stage, overrides=["preset=cpu"])
            assert cpu.num_threads == 2 and cpu.trainer.max_time == "00:00:25:00"
            # cpu/demo: the chosen shared backbone, width 16, both stages on one trunk size;
            # gpu: the separate full-width ResNet18s
            demo = compose(stage, overrides=["preset=demo"])
            assert cpu.model.width == demo.model.width == 16 and gpu.model.width == 64
            if stage == "pretrain_object":
                assert cpu.model.arch == demo.model.arch == "shared"
                assert gpu.model.arch == "object" and not gpu.model.use_depth
            wandb = compose(stage, overrides=["logger=wandb"])
            assert wandb.logger.mode == "offline"
            ddp = compose(stage, overrides=["trainer=ddp"])
            assert ddp.trainer.strategy == "ddp" and ddp.trainer.devices == -1
        monkeypatch.setenv("WANDB_MODE", "online")
        assert compose("pretrain_image", overrides=["logger=wandb"]).logger.mode == "online"
        # typed schemas: a misspelt key or a wrong type fails at composition, naming the key
        with pytest.raises(ConfigCompositionException, match="temperatur"):
            compose("pretrain_object", overrides=["temperatur=0.2"])
        with pytest.raises(ConfigCompositionException, match="warmup_epochs"):
            compose("pretrain_image", overrides=["pcl.warmup_epochs=two"])
