"""The memory attention supervised by the stored poses (``loss.attention_weight``,
``loss.goal_attention_weight``): where the graph keeps each node's place, the labels and the
loss by hand, that the loss moves the attention, and the refusals."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from stages import compose_stage
from tsgm.data.dataset import TrajectoryDataset, collate_windows
from tsgm.memory import GraphBuilder, GraphEvent
from tsgm.models.checkpoint import load_agent
from tsgm.train.bc import (
    BCModule,
    attention_labels,
    attention_nll,
    attention_targets,
    make_tiny_data,
    run,
)

torch.set_num_threads(1)


def _e(i: int, dim: int = 8) -> torch.Tensor:
    v = torch.zeros(dim)
    v[i] = 1.0
    return v


def test_the_graph_keeps_where_each_node_was_created():
    """Places 0, 1, 2 at x = 0, 1, 2 are new nodes; back at x = 0.3 with place 0's view the
    agent re-localises to node 0, whose place stays x = 0; a reset clears the places."""
    gb = GraphBuilder(1, max_image_nodes=10, max_object_nodes=20, image_dim=8, object_dim=8)
    for x, p in ((0.0, 0), (1.0, 1), (2.0, 2), (0.3, 0)):
        det = _e(p)[None, None]  # one object per place, so re-localisation passes CO
        ev = gb.update(_e(p)[None], det, torch.tensor([[p]]), torch.tensor([[0.9]]),
                       torch.ones(1, 1, dtype=torch.bool), positions=torch.tensor([[x, 5.0]]))
    assert ev.tolist() == [GraphEvent.LOCALIZED] and gb.state.current_node.tolist() == [0]
    assert gb.state.image_position[0, :4].tolist() == [[0, 5], [1, 5], [2, 5], [0, 0]]
    with pytest.raises(ValueError, match=r"positions must be \(B=1, 2\)"):
        gb.update(_e(3)[None], _e(3)[None, None], torch.tensor([[3]]), torch.tensor([[0.9]]),
                  torch.ones(1, 1, dtype=torch.bool), positions=torch.zeros(2))
    assert gb.state.num_image_nodes.tolist() == [3]  # the refused update changed nothing
    gb.reset()
    assert not gb.state.image_position.any()


def test_targets_by_hand():
    """Nodes created at x = 0, 2, 5 (a fourth slot empty); slot 0 is the null slot."""
    pos = torch.tensor([[[[0.0, 0.0], [2.0, 0.0], [5.0, 0.0], [1.0, 0.0]]]])  # (1, 1, 4, 2)
    mask = torch.tensor([[[True, True, True, False]]])
    here = torch.tensor([[[1.8, 0.1]]])
    assert attention_targets(pos, mask, here).tolist() == [[2]]  # node 1, not the empty slot
    assert attention_targets(pos, mask, torch.tensor([[[0.9, 0.0]]])).tolist() == [[1]]
    goal_near, goal_far = torch.tensor([[[3.0, 1.0]]]), torch.tensor([[[9.0, 0.0]]])
    assert attention_targets(pos, mask, goal_near, radius=1.5).tolist() == [[2]]  # 1.41 m
    assert attention_targets(pos, mask, goal_near, radius=1.4).tolist() == [[0]]
    assert attention_targets(pos, mask, goal_far, radius=2.0).tolist() == [[0]]  # 4 m: null
    assert attention_targets(pos, ~mask & False, here).tolist() == [[0]]  # no node at all


def test_nll_by_hand():
    """Weights 0.5 and 0.25 on two nodes leave 0.25 on the null slot."""
    w = torch.tensor([[[0.5, 0.25], [0.5, 0.25], [0.5, 0.25]]])  # (1, 3, 2)
    valid = torch.tensor([[True, True, True]])
    for target, p in ((0, 0.25), (1, 0.5), (2, 0.25)):
        nll = attention_nll(w, torch.full((1, 3), target), valid)
        assert float(nll) == pytest.approx(-math.log(p))
    mixed = attention_nll(w, torch.tensor([[1, 0, 2]]), torch.tensor([[True, False, True]]))
    assert float(mixed) == pytest.approx((-math.log(0.5) - math.log(0.25)) / 2)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, dict]:
    """Three smoke BC steps with both attention losses on the tiny collection."""
    root = tmp_path_factory.mktemp("att")
    data = make_tiny_data(root / "data")
    out = root / "run"
    m = run(compose_stage("train", out, "preset=smoke", f"data_dir={data}", "~logger",
                          "trainer.max_steps=3", "loss.attention_weight=0.5",
                          "loss.goal_attention_weight=0.5"), out)
    return data, m


def test_training_reports_them_beside_their_baselines_and_bad_values_are_refused(trained,
                                                                               tmp_path):
    data, m = trained
    tr = m["train"]
    for key in ("loss_attention", "loss_goal_attention"):
        assert np.isfinite(tr[key]), key
    for key in ("attention_accuracy", "attention_newest_baseline", "goal_attention_accuracy",
                "goal_attention_null_baseline"):
        assert 0 <= tr[key] <= 1, key
    common = ("preset=smoke", f"data_dir={data}", "~logger", "trainer.max_steps=3")
    for bad, match in (("loss.attention_weight=-1", r"loss.attention_weight must be >= 0"),
                       ("loss.goal_attention_radius=0", r"loss.goal_attention_radius must be > 0"),
                       ("experiment=rgbd_rl loss.goal_attention_weight=1",
                        r"loss.goal_attention_weight=1.0 .* no memory graph")):
        with pytest.raises(ValueError, match=match):
            run(compose_stage("train", tmp_path / "bad", *common, *bad.split()), tmp_path / "bad")
    assert not list((tmp_path / "bad").rglob("*.ckpt"))


def test_the_loss_moves_the_attention_onto_the_labelled_node(trained):
    """On one fixed window of the tiny collection, 30 Adam steps on the two attention losses
    alone take them under half of where they started, and the observation query's top node
    to the labelled one on most steps."""
    data, m = trained
    agent = load_agent(m["checkpoint"])
    module = BCModule(model={}, loss={"aux_weight": 1.0, "attention_weight": 1.0,
                                      "goal_attention_weight": 1.0}, optim={}, agent=agent)
    batch = collate_windows([TrajectoryDataset(data, seq_len=16)[0]])
    state = agent.initial_state(1)
    mem = agent.build_memory(batch, state.clone())
    opt = torch.optim.Adam(agent.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        out, _ = agent.forward_memory(batch, mem, state.clone())
        terms, _ = module._losses_and_counts(out, batch)
        loss = terms["loss_attention"] + terms["loss_goal_attention"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert int(out.node_mask.any(-1).sum()) >= 8, "the window built no graph to attend to"
    # the labels come from the real poses: node k sits where the k-th NEW_NODE step stood
    created = (mem.events[0] == int(GraphEvent.NEW_NODE)).nonzero().squeeze(1)
    n = int(out.node_mask[0, -1].sum())
    assert n == created.numel() >= 2
    assert torch.allclose(out.node_positions[0, -1, :n], batch["position"][0, created])
    assert losses[-1] < 0.5 * losses[0], losses
    target, valid = attention_labels(out, batch, module.goal_attention_radius)["attention"]
    hits = (out.image_attention.argmax(-1) + 1 == target) & valid
    assert int(hits.sum()) >= 0.8 * int(valid.sum())
