"""Localisation accuracy on hand-made positions whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tsgm.memory import (
    GraphBuilder,
    GraphEvent,
    NodePositionRecorder,
    RevisitDetector,
    localization_accuracy,
    localization_correct,
)

LINE = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])  # three nodes on a line
ALL = torch.ones(3, dtype=torch.bool)


@pytest.mark.parametrize(("chosen", "expected"), [(1, True), (0, False), (2, False), (-1, False)])
def test_single_step(chosen, expected):
    correct, evaluable = localization_correct(LINE, torch.tensor(chosen), torch.tensor([0.9, 0.0]),
                                              ALL)
    assert bool(correct) is expected and bool(evaluable)


def test_masked_nodes_are_not_candidates():
    mask = torch.tensor([True, False, True])  # node 1 does not exist (yet)
    agent = torch.tensor([0.9, 0.0])  # node 1 would be closest; of the valid ones, node 0 is
    correct, _ = localization_correct(LINE, torch.tensor([0, 1, 2]), agent, mask)
    assert correct.tolist() == [True, False, False]


def test_ties_count_as_correct():
    pos = torch.tensor([[0.0, 0.0], [2.0, 0.0], [1.0, 5.0]])
    correct, _ = localization_correct(pos, torch.tensor([0, 1, 2]), torch.tensor([1.0, 0.0]), ALL)
    assert correct.tolist() == [True, True, False]


def test_rollout_accuracy_with_known_answer():
    # T=4 steps x B=2 envs; nodes appear over time (masks), env 1 has no node at t=0
    T, B = 4, 2
    pos = LINE.expand(T, B, 3, 2)
    masks = torch.ones(T, B, 3, dtype=torch.bool)
    masks[0, :, 1:] = False
    masks[0, 1] = False
    agent = torch.tensor(
        [
            [[0.1, 0.0], [5.0, 5.0]],  # env 0: node 0 (only one); env 1: no node -> not counted
            [[1.2, 0.0], [1.9, 0.1]],  # closest 1 / 2
            [[1.6, 0.0], [0.2, 0.0]],  # closest 2 / 0
            [[0.4, 0.0], [1.1, 0.0]],  # closest 0 / 1
        ]
    )
    chosen = torch.tensor([[0, 0], [1, 2], [1, 0], [0, -1]])
    # correct: (0,0) yes; (1,*) yes yes; (2,0) no, (2,1) yes; (3,0) yes, (3,1) no -> 5 / 7
    assert localization_accuracy(pos, chosen, agent, masks) == pytest.approx(5 / 7)
    step_mask = torch.ones(T, B, dtype=torch.bool)
    step_mask[3] = False  # padded steps are ignored: 4 / 5
    assert localization_accuracy(pos, chosen, agent, masks, step_mask) == pytest.approx(4 / 5)
    # node positions shared by all steps broadcast against the rollout
    assert localization_accuracy(LINE, chosen, agent, masks) == pytest.approx(5 / 7)


def test_numpy_inputs_and_no_evaluable_step():
    acc = localization_accuracy(LINE.numpy(), np.array([2]), np.array([[1.7, 0.3]]),
                                np.ones((1, 3), dtype=bool))
    assert acc == 1.0
    assert math.isnan(localization_accuracy(LINE, torch.tensor(0), torch.zeros(2),
                                            torch.zeros(3, dtype=torch.bool)))


def test_node_distances_override_positions():
    # geodesic distances (a wall between the agent and node 0) change the answer
    dist = torch.tensor([5.0, 1.5, 3.0])
    correct, _ = localization_correct(None, torch.tensor([0, 1]), None, ALL, node_distances=dist)
    assert correct.tolist() == [False, True]


def _e(i: int, d: int = 8) -> torch.Tensor:
    v = torch.zeros(d)
    v[i] = 1.0
    return v


def test_recorder_with_graph_builder_keeps_creation_position():
    """Walk x = 0, 1, 2 (new places), then back to x = 0.1 which re-localises to node 0."""
    gb = GraphBuilder(1, max_image_nodes=10, max_object_nodes=20, image_dim=8, object_dim=8)
    rec = NodePositionRecorder(1, 10, position_dim=2)
    places = [(0.0, 0), (1.0, 1), (2.0, 2), (0.1, 0)]  # (x, place feature index)
    for x, p in places:
        det = _e(p)[None, None]  # one object per place, so re-localisation passes CO
        ev = gb.update(_e(p)[None], det, torch.tensor([[p]]), torch.tensor([[0.9]]),
                       torch.ones(1, 1, dtype=torch.bool))
        rec.record(ev, gb.state.current_node, torch.tensor([[x, 0.0]]))
    assert ev.tolist() == [GraphEvent.LOCALIZED]
    assert rec.positions[0, :3, 0].tolist() == [0.0, 1.0, 2.0]  # node 0 stays at its creation
    assert torch.equal(rec.mask, gb.state.image_mask)
    correct, evaluable = rec.correct(gb.state.current_node, torch.tensor([[0.1, 0.0]]))
    assert correct.tolist() == [True] and evaluable.tolist() == [True]
    correct, _ = rec.correct(torch.tensor([0]), torch.tensor([[1.6, 0.0]]))  # closest is node 2
    assert correct.tolist() == [False]


def test_recorder_reset_some_envs():
    rec = NodePositionRecorder(2, 4, position_dim=3)
    ev = torch.tensor([GraphEvent.NEW_NODE, GraphEvent.NEW_NODE])
    rec.record(ev, torch.tensor([0, 0]), torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]))
    rec.record(torch.tensor([GraphEvent.STAY, GraphEvent.NEW_NODE]), torch.tensor([0, 1]),
               torch.tensor([[9.0, 9.0, 9.0], [7.0, 8.0, 9.0]]))
    assert rec.mask.sum(1).tolist() == [1, 2]
    assert rec.positions[0, 0].tolist() == [1.0, 2.0, 3.0]  # STAY records nothing
    rec.reset(torch.tensor([False, True]))
    assert rec.mask.sum(1).tolist() == [1, 0] and not rec.positions[1].any()


def test_revisits_on_a_walk_out_and_back_by_hand():
    """Out along x in 0.25 m steps (t = 0..8, x = 0.25 t) and back (t = 9..16, x = 2 - 0.25
    (t - 8)), radius 0.3 m, min_age 4: step t is a revisit iff some step s <= t - 4 stood
    within 0.3 m. Out: everything 4+ steps back is >= 1 m behind. t = 9 (1.75 m): s <= 5 ends
    at 1.25 m, 0.5 m away: no. t = 10 (1.5 m): s = 6 stood there: yes, and so on to t = 16."""
    xs = [0.25 * t for t in range(9)] + [2.0 - 0.25 * (t - 8) for t in range(9, 17)]
    det = RevisitDetector(1, radius=0.3, min_age=4)
    got = [bool(det.step([[x, 0.0]])[0]) for x in xs]
    assert [t for t, r in enumerate(got) if r] == list(range(10, 17))
    det.reset()
    assert not det.step([[1.5, 0.0]])[0]  # a reset lane has no past
    # an inactive lane neither counts nor records
    two = RevisitDetector(2, radius=0.3, min_age=1)
    two.step([[0.0, 0.0], [0.0, 0.0]], active=[True, False])
    assert two.step([[0.0, 0.0], [0.0, 0.0]]).tolist() == [True, False]
    with pytest.raises(ValueError, match="min_age 0"):
        RevisitDetector(1, radius=0.5, min_age=0)


def test_chance_baselines_random_valid_node_and_newest_node_by_hand():
    """Nodes created at steps 0, 2, 3 at x = 0, 2, 4 (step 1 stays). At x = 0.2 the closest is
    node 0: a random node is right 1/3 of the time, the newest (node 2) is wrong; at x = 3.9
    the newest is right; at x = 1.0 nodes 0 and 1 tie: random 2/3."""
    rec = NodePositionRecorder(1, 5, position_dim=2)
    for event, node, x in ((GraphEvent.NEW_NODE, 0, 0.0), (GraphEvent.STAY, 0, 0.5),
                           (GraphEvent.NEW_NODE, 1, 2.0), (GraphEvent.NEW_NODE, 2, 4.0)):
        rec.record(torch.tensor([int(event)]), torch.tensor([node]), [[x, 0.0]])
    assert rec.created[0, :3].tolist() == [0, 2, 3]
    for x, random, newest in ((0.2, 1 / 3, False), (3.9, 1 / 3, True), (1.0, 2 / 3, False)):
        r, n = rec.chance([[x, 0.0]])
        assert float(r[0]) == pytest.approx(random) and bool(n[0]) is newest, x
    empty = NodePositionRecorder(1, 5, position_dim=2)
    r, n = empty.chance([[0.0, 0.0]])
    assert float(r[0]) == 0.0 and not bool(n[0])
