"""Algorithm 1 rules of the topological semantic graph, on hand-made feature sequences."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest
import torch

from tsgm.memory import GraphBuilder, GraphEvent, GraphState, Stat

DI = 16  # image feature dim
DO = 16  # object feature dim
NEW, LOC, STAY = GraphEvent.NEW_NODE, GraphEvent.LOCALIZED, GraphEvent.STAY
DROP = GraphEvent.DROPPED


@pytest.fixture(autouse=True, params=["torch", "auto"])
def backend(request, monkeypatch):
    """Every rule test runs on the torch path and on the default backend ("auto": the native C
    step on a CPU float32 graph, see test_memory_native.py)."""
    monkeypatch.setitem(GraphBuilder.__init__.__kwdefaults__, "backend", request.param)
    return request.param


def e(i: int, d: int = DI) -> torch.Tensor:
    v = torch.zeros(d)
    v[i] = 1.0
    return v


def mix(a: torch.Tensor, b: torch.Tensor, cos: float) -> torch.Tensor:
    """Unit vector at cosine ``cos`` from unit ``a`` towards ``b`` (b orthogonal to a)."""
    return cos * a + math.sqrt(1.0 - cos**2) * b


def close(x: torch.Tensor, y: float) -> bool:
    return math.isclose(float(x), y, abs_tol=1e-6)


Det = tuple[torch.Tensor, int, float]  # (feature, category, score)


def dets_tensors(dets_per_env: list[list[Det]], k: int | None = None):
    k = max(1, max(len(d) for d in dets_per_env)) if k is None else k
    B = len(dets_per_env)
    feats = torch.zeros(B, k, DO)
    cats = torch.zeros(B, k, dtype=torch.long)
    scores = torch.zeros(B, k)
    mask = torch.zeros(B, k, dtype=torch.bool)
    for b, dets in enumerate(dets_per_env):
        for i, (f, c, s) in enumerate(dets):
            feats[b, i], cats[b, i], scores[b, i], mask[b, i] = f, c, s, True
    return feats, cats, scores, mask


def step(gb: GraphBuilder, img: torch.Tensor, dets: list[Det] = ()) -> GraphEvent:
    """One single-env update."""
    ev = gb.update(img[None], *dets_tensors([list(dets)]))
    return GraphEvent(int(ev[0]))


def builder(num_envs: int = 1, n: int = 10, m: int = 40, **kw) -> GraphBuilder:
    kw.setdefault("max_objects_per_node", 12)
    return GraphBuilder(num_envs, max_image_nodes=n, max_object_nodes=m, image_dim=DI,
                        object_dim=DO, **kw)


def obj(i: int) -> torch.Tensor:
    return e(i, DO)


def edges(gb: GraphBuilder, b: int = 0) -> set[tuple[int, int]]:
    a = gb.state.A_im[b]
    assert torch.equal(a, a.T), "A_im must be symmetric"
    assert not a.diagonal().any(), "no self loops"
    return {(i, j) for i, j in a.nonzero().tolist() if i < j}


def node_objs(gb: GraphBuilder, node: int, b: int = 0) -> set[int]:
    return set(gb.state.A_c[b, node].nonzero().squeeze(1).tolist())


# ---------------------------------------------------------------------------------------------
# new node / localisation / stay


def test_first_step_adds_node_and_objects_sorted_by_score():
    gb = builder()
    ev = step(gb, 3 * e(0), [(obj(1), 2, 0.4), (obj(0), 1, 0.9)])
    s = gb.state
    assert ev == NEW
    assert s.num_image_nodes.tolist() == [1] and s.current_node.tolist() == [0]
    assert torch.allclose(s.image_features[0, 0], e(0))  # stored L2-normalised
    assert s.image_created[0, 0] == 0 and s.step.tolist() == [1]
    # highest score first: slot 0 is the 0.9 detection
    assert s.object_categories[0, :3].tolist() == [1, 2, -1]
    assert torch.allclose(s.object_scores[0, :2], torch.tensor([0.9, 0.4]))
    assert torch.allclose(s.object_features[0, 0], obj(0))
    assert node_objs(gb, 0) == {0, 1}
    assert edges(gb) == set()


def test_new_node_connects_to_last_localised_node():
    gb = builder()
    assert [step(gb, e(i)) for i in range(3)] == [NEW, NEW, NEW]
    assert edges(gb) == {(0, 1), (1, 2)}
    assert gb.state.current_node.tolist() == [2]
    assert gb.state.image_created[0, :3].tolist() == [0, 1, 2]


def test_similar_to_last_node_without_common_objects_stays():
    gb = builder()
    step(gb, e(0))
    ev = step(gb, mix(e(0), e(1), 0.9))  # sim 0.9 > tau_i, but CO = 0/0 fails by default
    s = gb.state
    assert ev == STAY
    assert s.num_image_nodes.tolist() == [1]
    assert torch.allclose(s.image_features[0, 0], e(0))  # not updated
    assert s.image_last_visit[0, 0] == 1 and s.step.tolist() == [2]


@pytest.mark.parametrize(("cos", "expected"), [(0.7, NEW), (0.8, STAY)])
def test_new_node_iff_not_similar_to_last_node(cos, expected):
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5)])
    step(gb, e(1), [(obj(1), 1, 0.5)])
    # similar to the last node B (no common objects, so no localisation) or not
    assert step(gb, mix(e(1), e(2), cos), [(obj(5), 1, 0.5)]) == expected
    assert gb.state.num_image_nodes.tolist() == [3 if expected == NEW else 2]


def at_cos_three_quarters(a: int, others: tuple[int, int, int, int]) -> torch.Tensor:
    """A unit vector whose cosine with e(a) is exactly 0.75 in float32: (3, 2, 1, 1, 1) / 4."""
    v = 0.75 * e(a)
    for i, x in zip(others, (0.5, 0.25, 0.25, 0.25), strict=True):
        v[i] = x
    return v


def test_thresholds_at_exactly_tau():
    """sim == tau_i is "similar" (a candidate, >= tau_i) and also "new" (<= tau_i); cos ==
    tau_o is a match (>=)."""
    x = at_cos_three_quarters(1, (2, 3, 4, 5))
    assert float(x @ e(1)) == 0.75 and float(x.norm()) == 1.0
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5)])
    step(gb, e(1), [(obj(1), 1, 0.5)])
    # at exactly tau_i from the last node, no common objects: not localised, so a new node
    assert step(gb, x, [(obj(5), 1, 0.5)]) == NEW
    # a view at exactly tau_i from node 1 whose detection is at exactly tau_o from node 1's
    # object: CO = 1/1, localised there
    o = mix(obj(1), obj(6), 0.8)
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5)])
    step(gb, e(1), [(obj(1), 1, 0.5)])
    step(gb, e(7), [(obj(7), 1, 0.5)])
    assert float(o @ obj(1)) == torch.tensor(0.8).item()
    assert step(gb, x, [(o, 1, 0.5)]) == LOC
    assert gb.state.current_node.tolist() == [1]
    # a new node's detection at exactly tau_o from an object of O_l is that object
    gb = builder()
    step(gb, e(0), [(obj(1), 1, 0.5)])
    assert step(gb, e(1), [(o, 1, 0.4)]) == NEW
    assert gb.state.num_object_nodes.tolist() == [1] and node_objs(gb, 1) == {0}


def test_empty_co_passes_option_localises_without_objects():
    gb = builder(empty_co_passes=True, relocalize_feature_update="always")
    step(gb, e(0))
    v = mix(e(0), e(1), 0.9)
    assert step(gb, v) == LOC
    assert torch.allclose(gb.state.image_features[0, 0], v)


def _loop_with_objects(gb: GraphBuilder) -> None:
    """A(e0: o0 c1, o1 c2) - B(e1: o2) - C(e2: o3)."""
    assert step(gb, e(0), [(obj(0), 1, 0.5), (obj(1), 2, 0.5)]) == NEW
    assert step(gb, e(1), [(obj(2), 3, 0.5)]) == NEW
    assert step(gb, e(2), [(obj(3), 4, 0.5)]) == NEW


def test_localisation_updates_feature_connects_and_moves_current():
    gb = builder()
    _loop_with_objects(gb)
    before = gb.state.clone()
    v = mix(e(0), e(5), 0.9)
    seen = [(mix(obj(0), obj(9), 0.95), 1, 0.99), (mix(obj(1), obj(9), 0.95), 2, 0.99)]
    assert step(gb, v, seen) == LOC
    s = gb.state
    assert s.num_image_nodes.tolist() == [3]
    assert torch.allclose(s.image_features[0, 0], v)  # node A's feature replaced
    assert torch.equal(s.image_features[0, 1:], before.image_features[0, 1:])
    assert edges(gb) == {(0, 1), (1, 2), (0, 2)}  # loop closure C - A
    assert s.current_node.tolist() == [0] and s.image_last_visit[0, 0] == 3
    # localisation does not touch objects, even with higher-scoring detections
    for name in ("object_features", "object_scores", "object_mask", "node_objects"):
        assert torch.equal(getattr(s, name), getattr(before, name)), name


def test_localisation_literal_reading_keeps_last_node():
    gb = builder(relocalize_updates_current=False)
    _loop_with_objects(gb)
    assert step(gb, e(0), [(obj(0), 1, 0.5), (obj(1), 2, 0.5)]) == LOC
    assert gb.state.current_node.tolist() == [2]
    assert (0, 2) in edges(gb)


def test_localisation_to_the_current_node_adds_no_self_loop():
    gb = builder(relocalize_feature_update="always")
    step(gb, e(0), [(obj(0), 1, 0.5)])
    v = mix(e(0), e(1), 0.8)
    assert step(gb, v, [(obj(0), 1, 0.5)]) == LOC
    assert edges(gb) == set()
    assert torch.allclose(gb.state.image_features[0, 0], v)


def _drifting_walk(gb: GraphBuilder, steps: int = 12) -> list[GraphEvent]:
    """A view that turns slowly away from e0 (cos 0.95 per step) with the same object in view
    all along: the panoramic case where CO stays above 10 %."""
    events, v = [], e(0)
    for k in range(steps):
        angle = 0.3 * k  # 0.3 rad per step: consecutive cos ~ 0.955
        v = math.cos(angle) * e(0) + math.sin(angle) * e(1)
        events.append(step(gb, v, [(obj(0), 1, 0.5)]))
    return events


def test_relocalize_feature_update_modes():
    # literal Algorithm 1: the node follows the view, no second node is ever made
    always = builder(relocalize_feature_update="always")
    _drifting_walk(always)
    assert always.state.num_image_nodes.tolist() == [1]
    # default: staying at l leaves l as it was, so the view drifts out of it into a new node
    other = builder()
    events = _drifting_walk(other)
    assert GraphEvent.NEW_NODE in events[1:] and other.state.num_image_nodes[0] >= 3
    assert torch.allclose(other.state.image_features[0, 0], e(0))  # creation feature kept
    # localising to a node other than l does replace its feature (loop closure)
    gb = builder()
    _loop_with_objects(gb)
    v = mix(e(0), e(5), 0.9)
    seen = [(mix(obj(0), obj(9), 0.95), 1, 0.99), (mix(obj(1), obj(9), 0.95), 2, 0.99)]
    assert step(gb, v, seen) == LOC and torch.allclose(gb.state.image_features[0, 0], v)
    never = builder(relocalize_feature_update="never")
    _loop_with_objects(never)
    assert step(never, v, seen) == LOC
    assert torch.allclose(never.state.image_features[0, 0], e(0))
    with pytest.raises(ValueError, match="relocalize_feature_update"):
        builder(relocalize_feature_update="sometimes")


def test_localises_to_most_similar_node_that_passes_co():
    gb = builder()
    assert step(gb, e(0), [(obj(0), 1, 0.5), (obj(1), 2, 0.5)]) == NEW  # A
    assert step(gb, e(1)) == NEW  # B
    a2 = mix(e(0), e(2), 0.8)  # similar to A but different objects
    assert step(gb, a2, [(obj(5), 1, 0.5)]) == NEW  # A2 (CO with A is 0)
    assert step(gb, e(3)) == NEW  # C
    v = 0.85 * e(0) + 0.45 * e(2) + math.sqrt(1 - 0.85**2 - 0.45**2) * e(4)
    sims = gb.state.image_features[0, :4] @ v
    assert sims[2] > sims[0] >= 0.75  # A2 is the most similar node overall
    assert step(gb, v, [(obj(0), 1, 0.5), (obj(1), 2, 0.5)]) == LOC
    assert gb.state.current_node.tolist() == [0]  # A, the most similar one passing CO


# ---------------------------------------------------------------------------------------------
# the CO gate


def _ten_object_node(gb: GraphBuilder) -> list[Det]:
    a_objs = [(obj(i), 1, 0.5) for i in range(10)]
    assert step(gb, e(0), a_objs) == NEW  # A with 10 objects
    assert step(gb, e(1)) == NEW  # B (no objects)
    return a_objs


@pytest.mark.parametrize(
    ("n_common", "n_unmatched", "mode", "expected"),
    [
        (1, 0, "detections", NEW),  # CO = 1/10: not > 10%
        (2, 0, "detections", LOC),  # CO = 2/10
        (2, 10, "detections", NEW),  # CO = 2/(10 + 10): unmatched detections enlarge the union
        (3, 10, "detections", LOC),  # CO = 3/20
        (1, 0, "memory", NEW),  # CO = 1/10
        (2, 10, "memory", LOC),  # unmatched detections are not memory objects: CO = 2/10
    ],
)
def test_co_gate(n_common, n_unmatched, mode, expected):
    gb = builder(co_mode=mode)
    a_objs = _ten_object_node(gb)
    unseen = [(mix(obj(10), obj(11), i / 20), 1, 0.5) for i in range(n_unmatched)]
    assert all(float(u[0] @ o[0]) < 0.8 for u in unseen for o in a_objs)
    ev = step(gb, e(0), a_objs[:n_common] + unseen)  # identical image: sim 1 >= tau_i
    assert ev == expected
    assert gb.state.num_image_nodes.tolist() == [2 if expected == LOC else 3]


def test_co_counts_objects_not_detections():
    gb = builder()
    a_objs = _ten_object_node(gb)
    twice = [a_objs[0], (mix(obj(0), obj(12), 0.95), 1, 0.4)]  # one object, two detections
    assert step(gb, e(0), twice) == NEW  # CO = 1/10


def test_co_memory_mode_counts_matched_objects_elsewhere_in_the_union():
    gb = builder(co_mode="memory", max_objects_per_node=16)
    a_objs = [(obj(i), 1, 0.5) for i in range(10)]
    b_objs = [(mix(obj(10), obj(11 + i % 5), 0.5) if i < 5 else mix(obj(11), obj(i), 0.5), 2, 0.5)
              for i in range(10)]
    step(gb, e(0), a_objs)
    step(gb, e(1), b_objs)
    assert gb.state.num_object_nodes.tolist() == [20]
    # 2 of A's + all 10 of B's objects: CO(A) = 2 / (10 + 12 - 2) = 10%
    assert step(gb, e(0), a_objs[:2] + b_objs) == NEW
    gb2 = builder(co_mode="memory", max_objects_per_node=16)
    step(gb2, e(0), a_objs)
    step(gb2, e(1), b_objs)
    assert step(gb2, e(0), a_objs[:3] + b_objs) == LOC  # 3 / 20


def test_co_requires_same_category():
    gb = builder()
    a_objs = _ten_object_node(gb)
    other_cat = [(f, c + 1, s) for f, c, s in a_objs[:5]]
    assert step(gb, e(0), other_cat) == NEW  # same features, other category: CO = 0
    gb = builder()
    a_objs = _ten_object_node(gb)
    assert step(gb, e(0), a_objs[:5]) == LOC


def test_co_requires_object_similarity():
    gb = builder()
    a_objs = _ten_object_node(gb)
    near = [(mix(f, obj(15), 0.85), c, s) for f, c, s in a_objs[:3]]  # cos 0.85 >= 0.8
    far = [(mix(f, obj(15), 0.75), c, s) for f, c, s in a_objs[:3]]  # cos 0.75 < 0.8
    assert step(gb, e(0), far) == NEW
    gb = builder()
    _ten_object_node(gb)
    assert step(gb, e(0), near) == LOC


# ---------------------------------------------------------------------------------------------
# object node rules


def test_matching_requires_same_category():
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5)])
    step(gb, e(1), [(obj(0), 2, 0.9)])  # identical feature, other category: a new object
    s = gb.state
    assert s.num_object_nodes.tolist() == [2]
    assert s.object_categories[0, :2].tolist() == [1, 2]
    assert torch.allclose(s.object_scores[0, :2], torch.tensor([0.5, 0.9]))


def test_higher_score_replaces_feature_lower_does_not():
    gb = builder()
    o0 = obj(0)
    o0b = mix(o0, obj(1), 0.9)  # same object, another view
    o0c = mix(o0b, obj(2), 0.9)  # cos 0.9 to the stored o0b
    step(gb, e(0), [(o0, 1, 0.5)])  # A
    step(gb, e(1), [(o0b, 1, 0.9)])  # B: higher score -> replaced
    s = gb.state
    assert s.num_object_nodes.tolist() == [1]
    assert torch.allclose(s.object_features[0, 0], o0b) and close(s.object_scores[0, 0], 0.9)
    assert node_objs(gb, 0) == {0} and node_objs(gb, 1) == {0}  # seen from both places
    step(gb, e(2), [(o0c, 1, 0.3)])  # C: lower score -> kept, still connected
    assert s.num_object_nodes.tolist() == [1]
    assert torch.allclose(s.object_features[0, 0], o0b) and close(s.object_scores[0, 0], 0.9)
    assert node_objs(gb, 2) == {0}
    step(gb, e(3), [(o0c, 1, 0.9)])  # D: equal score -> not replaced (strictly higher only)
    assert torch.allclose(s.object_features[0, 0], o0b)
    assert s.object_last_seen[0, 0] == 3


def test_connect_matched_objects_false_is_literal_algorithm():
    gb = builder(connect_matched_objects=False)
    step(gb, e(0), [(obj(0), 1, 0.5)])
    step(gb, e(1), [(mix(obj(0), obj(1), 0.9), 1, 0.9), (obj(5), 2, 0.5)])
    s = gb.state
    assert s.num_object_nodes.tolist() == [2]
    assert close(s.object_scores[0, 0], 0.9)  # replaced ...
    assert node_objs(gb, 1) == {1}  # ... but only the new object is connected


def test_several_detections_of_one_object_one_edge_best_score_wins():
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5)])
    d1 = mix(obj(0), obj(1), 0.95)
    d2 = mix(obj(0), obj(2), 0.95)
    step(gb, e(1), [(d2, 1, 0.7), (d1, 1, 0.9)])
    s = gb.state
    assert s.num_object_nodes.tolist() == [1]
    assert torch.allclose(s.object_features[0, 0], d1) and close(s.object_scores[0, 0], 0.9)
    assert (s.node_objects[0, 1] == 0).sum() == 1


def test_most_similar_matching_object_is_chosen():
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5), (mix(obj(0), obj(1), 0.85), 1, 0.5)])  # two similar objects
    assert gb.state.num_object_nodes.tolist() == [2]
    d = mix(obj(0), obj(1), 0.8)  # cos(obj0)=0.8, cos(second)=0.8*0.85+0.6*0.53=0.998
    step(gb, e(1), [(d, 1, 0.9)])
    s = gb.state
    assert s.num_object_nodes.tolist() == [2]
    assert node_objs(gb, 1) == {1}
    assert torch.allclose(s.object_features[0, 1], d)
    assert torch.allclose(s.object_features[0, 0], obj(0))


@pytest.mark.parametrize(("hops", "at", "matched"), [(1, 2, True), (0, 2, False), (1, 3, False)])
def test_only_neighbouring_objects_are_matched(hops, at, matched):
    """Chain A(o0) - B - C - D; o0 seen again when node `at` is created from node at-1."""
    gb = builder(neighbor_hops=hops)
    step(gb, e(0), [(obj(0), 1, 0.5)])
    for i in range(1, at):
        step(gb, e(i))
    step(gb, e(at), [(obj(0), 1, 0.9)])  # identical object
    s = gb.state
    assert s.num_object_nodes.tolist() == [1 if matched else 2]
    assert node_objs(gb, at) == ({0} if matched else {1})
    assert close(s.object_scores[0, 0], 0.9 if matched else 0.5)


def test_node_object_lists_stay_packed():
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5)])
    # B: two detections of o0 (one edge) between two new objects -> a hole if not packed
    step(gb, e(1), [(obj(1), 2, 0.9), (mix(obj(0), obj(9), 0.9), 1, 0.8), (obj(0), 1, 0.7),
                    (obj(2), 3, 0.6)])
    assert gb.state.node_objects[0, 1, :4].tolist() == [1, 0, 2, -1]
    step(gb, e(2), [(obj(2), 3, 0.9)])  # C, next to B, sees B's last object again
    assert gb.state.num_object_nodes.tolist() == [3]


def test_neighbour_pool_in_a_batch_with_different_degrees():
    """Env 0's current node has 3 neighbours, env 1's only one: env 1's O_l must not take in
    the objects of other nodes (the bounded neighbour search fills up with non-neighbours)."""
    gb = builder(2, n=5)
    s = gb.state
    s.image_mask[:] = True
    s.image_last_visit[:] = torch.arange(5)
    s.node_objects[:, :, 0] = torch.arange(5)  # node i sees object i
    s.object_mask[:, :5] = True
    s.object_categories[:, :5] = 0
    s.current_node[:] = 0
    for b, nbs in ((0, (1, 2, 3)), (1, (1,))):
        for n in nbs:
            s.A_im[b, 0, n] = s.A_im[b, n, 0] = True
    assert gb.neighbouring_objects() == [[0, 1, 2, 3], [0, 1]]
    gb2 = builder(2, n=5, neighbor_hops=0)
    gb2.state = s.clone()
    assert gb2.neighbouring_objects() == [[0], [0]]


def test_objects_added_in_the_same_step_are_not_matched():
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.9), (obj(0), 1, 0.5)])
    assert gb.state.num_object_nodes.tolist() == [2]


def test_detections_beyond_max_objects_per_node_are_dropped_lowest_first():
    gb = builder(max_objects_per_node=2)
    step(gb, e(0), [(obj(i), 1, s) for i, s in enumerate([0.1, 0.8, 0.3, 0.9])])
    s = gb.state
    assert s.num_object_nodes.tolist() == [2]
    assert torch.allclose(s.object_scores[0, :2], torch.tensor([0.9, 0.8]))
    assert s.stat(Stat.DROPPED_DETECTIONS).tolist() == [2]


def test_detection_order_does_not_matter():
    dets = [(obj(i), i % 3, s) for i, s in enumerate([0.2, 0.9, 0.5, 0.7])]
    gb1, gb2 = builder(), builder()
    step(gb1, e(0), dets)
    step(gb2, e(0), dets[::-1])
    assert_states_equal(gb1.state, gb2.state)


def test_candidate_bound_is_counted():
    def run(num_candidates: int) -> GraphBuilder:
        gb = builder(num_candidates=num_candidates)
        step(gb, e(0), [(obj(0), 1, 0.5)])  # A
        step(gb, e(1))  # B
        step(gb, mix(e(0), e(2), 0.8), [(obj(1), 1, 0.5)])  # A' (CO with A is 0)
        step(gb, e(3))  # C
        # most similar to A (0.95), but the objects are A''s (sim 0.76)
        v = 0.95 * e(0) + 0.1 * e(2) + math.sqrt(1 - 0.95**2 - 0.1**2) * e(4)
        step(gb, v, [(obj(1), 1, 0.5)])
        return gb

    gb = run(1)  # only A is tested: no localisation, a new node
    assert gb.state.num_image_nodes.tolist() == [5]
    assert gb.state.stat(Stat.TRUNCATED_CANDIDATES).tolist() == [1]
    gb = run(2)
    assert gb.state.current_node.tolist() == [2]
    assert gb.state.stat(Stat.TRUNCATED_CANDIDATES).tolist() == [0]


@pytest.mark.parametrize(("max_neighbors", "matched"), [(1, False), (2, True)])
def test_neighbour_bound_keeps_most_recent(max_neighbors, matched):
    gb = builder(max_neighbor_nodes=max_neighbors)
    step(gb, e(0), [(obj(0), 1, 0.5)])  # A
    step(gb, e(1), [(obj(1), 2, 0.5)])  # B
    step(gb, e(2))  # C
    assert step(gb, e(1), [(obj(1), 2, 0.5)]) == LOC  # back at B: neighbours A (t0), C (t2)
    step(gb, e(3), [(obj(0), 1, 0.5)])  # D from B sees A's object
    s = gb.state
    assert s.num_object_nodes.tolist() == [2 if matched else 3]
    assert s.stat(Stat.TRUNCATED_NEIGHBORS).tolist() == [0 if matched else 1]


# ---------------------------------------------------------------------------------------------
# affinities


def test_A_ob_hand_checked():
    gb = builder()
    step(gb, e(0), [(obj(0), 1, 0.5), (obj(1), 2, 0.5)])  # A: o0, o1
    step(gb, e(1), [(obj(2), 3, 0.5)])  # B: o2
    step(gb, e(2), [(obj(3), 4, 0.5)])  # C: o3
    a_ob = gb.state.A_ob[0, :4, :4]
    expected = torch.tensor(
        [[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, 1], [0, 0, 1, 1]], dtype=torch.bool
    )
    assert torch.equal(a_ob, expected)
    assert not gb.state.A_ob[0, 4:].any()


def test_A_ob_and_A_c_against_direct_computation():
    gb = builder(2, n=12, m=30)
    for seq_step in random_sequences(2, 25, seed=3):
        gb.update(*seq_step)
    s = gb.state
    a_c, a_ob = s.A_c.numpy(), s.A_ob.numpy()
    for b in range(2):
        # A_c[n, j] is 1 exactly for the ids listed for node n
        direct_c = np.zeros_like(a_c[b])
        for n, ids in enumerate(s.node_objects[b].tolist()):
            for j in ids:
                if j >= 0:
                    direct_c[n, j] = True
        assert np.array_equal(a_c[b], direct_c)
        # A_ob[j, k] = 1 iff j and k hang off the same or adjacent image nodes
        adj = s.A_im[b].numpy() | np.eye(12, dtype=bool)
        n_obj = a_c.shape[2]
        direct = np.zeros((n_obj, n_obj), dtype=bool)
        for n, m in zip(*np.nonzero(adj), strict=True):
            direct |= np.outer(direct_c[n], direct_c[m])
        assert np.array_equal(a_ob[b], direct)
        assert direct.sum() > n_obj  # the graph is not trivial
    assert torch.equal(s.object_affinity(torch.bfloat16), s.A_ob)  # exact in bf16 too


# ---------------------------------------------------------------------------------------------
# capacity


def test_image_capacity_drop():
    gb = builder(n=3)
    evs = [step(gb, e(i), [(obj(i), 1, 0.5)]) for i in range(5)]
    s = gb.state
    assert evs == [NEW, NEW, NEW, DROP, DROP]
    assert s.num_image_nodes.tolist() == [3] and s.current_node.tolist() == [2]
    assert s.stat(Stat.DROPPED_IMAGE_NODES).tolist() == [2]
    assert s.num_object_nodes.tolist() == [3]  # detections of dropped steps are ignored
    assert edges(gb) == {(0, 1), (1, 2)}
    # the full graph still localises
    assert step(gb, e(0), [(obj(0), 1, 0.5)]) == LOC
    assert s.current_node.tolist() == [0]


def test_object_capacity_drop_keeps_highest_scores():
    gb = builder(m=3)
    step(gb, e(0), [(obj(i), 1, s) for i, s in enumerate([0.1, 0.5, 0.2, 0.4, 0.3])])
    s = gb.state
    assert s.num_object_nodes.tolist() == [3]
    assert torch.allclose(s.object_scores[0], torch.tensor([0.5, 0.4, 0.3]))
    assert s.stat(Stat.DROPPED_OBJECT_NODES).tolist() == [2]
    assert node_objs(gb, 0) == {0, 1, 2}
    step(gb, e(1), [(obj(1), 1, 0.9), (obj(9), 1, 0.9)])  # matched one still connects
    assert node_objs(gb, 1) == {0}
    assert s.stat(Stat.DROPPED_OBJECT_NODES).tolist() == [3]


def test_image_capacity_replace_lru():
    gb = builder(n=3, capacity_policy="replace_lru")
    for i in range(3):
        step(gb, e(i), [(obj(i), 1, 0.5)])  # A(t0) B(t1) C(t2)
    assert step(gb, e(0), [(obj(0), 1, 0.5)]) == LOC  # back at A: visits A=3, B=1, C=2
    assert step(gb, e(3), [(obj(3), 1, 0.5)]) == NEW  # D evicts B (least recently visited)
    s = gb.state
    assert s.num_image_nodes.tolist() == [3] and s.current_node.tolist() == [1]
    assert torch.allclose(s.image_features[0, 1], e(3)) and s.image_created[0, 1] == 4
    assert edges(gb) == {(0, 2), (0, 1)}  # B's edges gone, D hangs off A
    assert node_objs(gb, 1) == {3}
    assert s.stat(Stat.EVICTED_IMAGE_NODES).tolist() == [1]
    assert s.num_object_nodes.tolist() == [4]  # B's object stays, connected to nothing
    assert not s.A_c[0, :, 1].any()


def test_image_capacity_replace_lru_ties_evict_the_lowest_slot():
    gb = builder(n=3, capacity_policy="replace_lru")
    for i in range(3):
        step(gb, e(i), [(obj(i), 1, 0.5)])
    state = gb.state.clone()
    state.image_last_visit[0] = torch.tensor([1, 1, 2])  # nodes 0 and 1 visited equally long ago
    gb.state = state
    assert step(gb, e(3), [(obj(3), 1, 0.5)]) == NEW
    assert gb.state.current_node.tolist() == [0]
    assert torch.equal(gb.state.image_features[0, 0], e(3))


def test_image_capacity_replace_lru_never_evicts_current_node():
    gb = builder(n=1, capacity_policy="replace_lru")
    assert [step(gb, e(i)) for i in range(2)] == [NEW, DROP]
    assert gb.state.stat(Stat.DROPPED_IMAGE_NODES).tolist() == [1]


def test_object_capacity_replace_lru():
    gb = builder(m=2, capacity_policy="replace_lru")
    step(gb, e(0), [(obj(0), 1, 0.5)])  # A: o0 (seen t0)
    step(gb, e(1), [(obj(1), 1, 0.5)])  # B: o1 (seen t1)
    # C, next to B (O_l = objects of B and A): o0 seen again, o2 new; M full.
    # o0 is the oldest but is seen this step, so o1 is evicted.
    step(gb, e(2), [(obj(0), 1, 0.5), (obj(2), 1, 0.4)])
    s = gb.state
    assert torch.allclose(s.object_features[0, 1], obj(2))
    assert torch.allclose(s.object_features[0, 0], obj(0))
    assert s.object_last_seen[0].tolist() == [2, 2]
    assert node_objs(gb, 1) == set()  # o1 removed from B
    assert node_objs(gb, 2) == {0, 1} and node_objs(gb, 0) == {0}
    assert s.stat(Stat.EVICTED_OBJECT_NODES).tolist() == [1]
    step(gb, e(3), [(obj(3), 1, 0.5)])  # D: both seen at t2; the tie goes to the lower slot
    assert s.num_object_nodes.tolist() == [2] and s.stat(Stat.EVICTED_OBJECT_NODES).tolist() == [2]
    assert node_objs(gb, 3) == {0} and torch.allclose(s.object_features[0, 0], obj(3))
    assert node_objs(gb, 0) == set() and node_objs(gb, 2) == {1}


# ---------------------------------------------------------------------------------------------
# batching, resets, active mask, state utilities


def random_sequences(num_envs: int, steps: int, seed: int, k: int = 6):
    """Random walks over a ring of places, each with its own objects, seen with noise."""
    g = torch.Generator().manual_seed(seed)
    n_places, n_objects = 8, 20
    place_f = torch.randn(num_envs, n_places, DI, generator=g)
    obj_f = torch.randn(num_envs, n_objects, DO, generator=g)
    obj_c = torch.randint(0, 4, (num_envs, n_objects), generator=g)
    place_objs = torch.stack(
        [(torch.arange(k) + 2 * p) % n_objects for p in range(n_places)]
    )  # neighbouring places share objects
    pos = torch.zeros(num_envs, dtype=torch.long)
    out = []
    for _ in range(steps):
        pos = (pos + torch.randint(-1, 2, (num_envs,), generator=g)) % n_places
        img = place_f[torch.arange(num_envs), pos] + 0.25 * torch.randn(num_envs, DI, generator=g)
        ids = place_objs[pos]  # (B, k)
        feats = obj_f[torch.arange(num_envs)[:, None], ids]
        feats = feats + 0.3 * torch.randn(feats.shape, generator=g)
        cats = obj_c[torch.arange(num_envs)[:, None], ids]
        scores = torch.rand(num_envs, k, generator=g)
        mask = torch.rand(num_envs, k, generator=g) < 0.8
        mask &= torch.rand(num_envs, 1, generator=g) > 0.15  # sometimes nothing is detected
        out.append((img, feats, cats, scores, mask))
    return out


def assert_states_equal(a: GraphState, b: GraphState) -> None:
    for f in fields(GraphState):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.shape == y.shape, f.name
        if x.is_floating_point():
            assert torch.allclose(x, y, atol=1e-6), f.name
        else:
            assert torch.equal(x, y), f.name


def assert_invariants(s: GraphState) -> None:
    """Valid slots are prefixes, node lists are left-packed and point at valid objects."""
    for mask in (s.image_mask, s.object_mask, s.node_objects >= 0):
        assert (mask[..., 1:] <= mask[..., :-1]).all()
    listed = s.node_objects.clamp(min=0)
    assert (s.object_mask.gather(1, listed.flatten(1)).view_as(listed) | (s.node_objects < 0)).all()
    assert not (s.node_objects[~s.image_mask] >= 0).any()
    assert not s.A_im[~s.image_mask].any()
    # symmetric, zero diagonal (update's unmasked edge write relies on the diagonal)
    assert torch.equal(s.A_im, s.A_im.transpose(-1, -2))
    assert not s.A_im.diagonal(dim1=-2, dim2=-1).any()
    n = s.num_image_nodes
    assert ((s.current_node >= 0) == (n > 0)).all() and (s.current_node < n.clamp(min=1)).all()


def test_batch_equals_separate_single_env_runs():
    B, T = 4, 40
    seq = random_sequences(B, T, seed=0)
    gb = builder(B, n=16, m=40, max_objects_per_node=6)
    events, replaced = [], 0
    for x in seq:
        scores, mask = gb.state.object_scores.clone(), gb.state.object_mask.clone()
        events.append(gb.update(*x))
        replaced += int((mask & (gb.state.object_scores != scores)).sum())
    events = torch.stack(events)
    singles = []
    for b in range(B):
        g1 = builder(1, n=16, m=40, max_objects_per_node=6)
        ev1 = torch.stack([g1.update(*(t[b : b + 1] for t in x)) for x in seq])
        assert torch.equal(ev1[:, 0], events[:, b])
        singles.append(g1.state)
    assert_states_equal(gb.state, GraphState.cat(singles))
    assert_invariants(gb.state)
    # the sequences exercise every branch, and objects are matched and replaced
    for ev in (NEW, LOC, STAY):
        assert (events == ev).sum() > 0, ev
    assert replaced > 0
    assert (gb.state.A_c.sum(1) >= 2).any(1).all()  # objects seen from several nodes


@pytest.mark.parametrize("policy", ["drop", "replace_lru"])
def test_batch_equals_single_runs_under_capacity_pressure(policy):
    """Tiny N and M: long random walks keep hitting capacity; no errors, batch == singles."""
    B, T = 3, 60
    seq = random_sequences(B, T, seed=7)
    kw = dict(n=4, m=9, max_objects_per_node=6, capacity_policy=policy)
    gb = builder(B, **kw)
    events = torch.stack([gb.update(*x) for x in seq])
    singles = []
    for b in range(B):
        g1 = builder(1, **kw)
        for x in seq:
            g1.update(*(t[b : b + 1] for t in x))
        singles.append(g1.state)
    assert_states_equal(gb.state, GraphState.cat(singles))
    assert_invariants(gb.state)
    s = gb.state
    assert (s.num_image_nodes == 4).all() and (s.num_object_nodes == 9).all()
    if policy == "drop":
        assert (events == DROP).any() and (s.stat(Stat.DROPPED_IMAGE_NODES) > 0).all()
        assert (s.stat(Stat.DROPPED_OBJECT_NODES) > 0).all()
    else:
        assert not (events == DROP).any()
        assert (s.stat(Stat.EVICTED_IMAGE_NODES) > 0).all()
        assert (s.stat(Stat.EVICTED_OBJECT_NODES) > 0).all()


def test_reset_some_envs_mid_batch():
    B = 3
    seq = random_sequences(B, 20, seed=1)
    gb = builder(B, n=16, m=40, max_objects_per_node=6)
    for x in seq[:10]:
        gb.update(*x)
    before = gb.state.clone()
    gb.reset(torch.tensor([False, True, False]))
    s = gb.state
    fresh = builder(1, n=16, m=40, max_objects_per_node=6).state
    assert_states_equal(s[1:2], fresh)
    assert_states_equal(s[[0, 2]], before[[0, 2]])
    for x in seq[10:]:
        gb.update(*x)
    # env 1 is a run of the last 10 steps only; envs 0 and 2 of all 20
    for b, steps in ((0, seq), (1, seq[10:]), (2, seq)):
        g1 = builder(1, n=16, m=40, max_objects_per_node=6)
        for x in steps:
            g1.update(*(t[b : b + 1] for t in x))
        assert_states_equal(s[b : b + 1], g1.state)
    assert_invariants(s)
    gb.reset()
    assert not gb.state.image_mask.any() and (gb.state.current_node == -1).all()


def test_inactive_envs_are_untouched():
    seq = random_sequences(3, 6, seed=2)
    gb = builder(3)
    for x in seq[:5]:
        gb.update(*x)
    before = gb.state.clone()
    ev = gb.update(*seq[5], active=torch.tensor([True, False, True]))
    assert ev[1] == GraphEvent.INACTIVE and (ev[[0, 2]] != GraphEvent.INACTIVE).all()
    assert_states_equal(gb.state[1], before[1])
    assert gb.state.step.tolist() == [6, 5, 6]


@pytest.mark.parametrize("policy", ["drop", "replace_lru"])
def test_all_active_fast_path_equals_an_all_true_active_mask(policy):
    """active=None skips the `active` masks: the same events and the same state, exactly."""
    seq = random_sequences(3, 40, seed=8)
    kw = dict(n=6, m=12, max_objects_per_node=6, capacity_policy=policy)
    fast, masked = builder(3, **kw), builder(3, **kw)
    for x in seq:
        assert torch.equal(fast.update(*x), masked.update(*x, active=torch.ones(3, dtype=bool)))
    for f in fields(GraphState):
        assert torch.equal(getattr(fast.state, f.name), getattr(masked.state, f.name)), f.name
    assert_invariants(fast.state)


def test_state_container_utilities():
    gb = builder(2)
    for x in random_sequences(2, 8, seed=4):
        gb.update(*x)
    s = gb.state
    snap = s.clone()
    assert snap.image_features.data_ptr() != s.image_features.data_ptr()
    assert_states_equal(GraphState.cat([s[0:1], s[1:2]]), s)
    st = GraphState.stack([s, snap])
    assert st.image_features.shape == (2, 2, 10, DI) and st.A_c.shape == (2, 2, 10, 40)
    assert torch.equal(st.A_ob[1], s.A_ob)
    one = s[1]
    assert one.A_im.shape == (10, 10) and torch.equal(one.A_c, s.A_c[1])
    s64 = s.to(torch.float64)
    assert s64.image_features.dtype == torch.float64 and s64.node_objects.dtype == torch.long
    assert s.to("cpu").device.type == "cpu"
    # a restored snapshot continues exactly like the original
    nxt = random_sequences(2, 9, seed=4)[8]
    g2 = builder(2)
    g2.state = snap.clone()
    assert torch.equal(gb.update(*nxt), g2.update(*nxt))
    assert_states_equal(gb.state, g2.state)
    with pytest.raises(ValueError):
        builder(3).state = snap


def test_lazy_allocation_infers_dims_and_module_moves():
    gb = GraphBuilder(2)  # all paper defaults: N=100, M=500, tau_i=0.75, tau_o=0.8
    with pytest.raises(RuntimeError):
        _ = gb.state
    x = random_sequences(2, 1, seed=5)[0]
    gb.update(*x)
    assert gb.state.image_features.shape == (2, 100, DI)
    assert gb.state.object_features.shape == (2, 500, DO)
    gb.to("cpu")
    assert gb.device.type == "cpu"
    with pytest.raises(ValueError):
        gb.update(torch.zeros(2, DI + 1), *x[1:])


def test_dtype_conversion_moves_the_graph():
    gb = builder().double()
    step(gb, e(0), [(obj(0), 1, 0.5)])
    assert gb.state.image_features.dtype == torch.float64
    assert gb.state.object_features.dtype == torch.float64
    assert step(gb, e(0).double(), [(obj(0).double(), 1, 0.5)]) == LOC


def test_non_positive_image_threshold_never_picks_empty_slots():
    gb = GraphBuilder(1, max_image_nodes=5, max_object_nodes=10, image_threshold=-1.0,
                      image_dim=DI, object_dim=DO, empty_co_passes=True)
    step(gb, e(0))
    assert step(gb, e(1)) == LOC  # sim 0 >= -1 and CO(empty, empty) passes: node 0 only
    assert gb.state.current_node.tolist() == [0] and gb.state.num_image_nodes.tolist() == [1]


def test_non_contiguous_inputs():
    img, feats, cats, scores, mask = random_sequences(2, 1, seed=6)[0]
    g1, g2 = builder(2), builder(2)
    g1.update(img, feats, cats, scores, mask)
    g2.update(img.T.contiguous().T, feats.transpose(1, 2).contiguous().transpose(1, 2),
              cats.T.contiguous().T, scores.T.contiguous().T, mask.T.contiguous().T)
    assert_states_equal(g1.state, g2.state)


@pytest.mark.parametrize("field", ["image", "object", "score", "padded"])
def test_non_finite_inputs_are_refused_naming_the_input_and_env(field):
    gb = builder(num_envs=2)
    img = torch.stack([e(0), e(1)])
    feats, cats, scores, mask = dets_tensors([[(obj(0), 1, 0.5)], [(obj(1), 1, 0.5)]], k=2)
    if field == "image":
        img[1, 3] = float("nan")
    elif field == "object":
        feats[1, 0, 2] = float("inf")
    elif field in ("score", "padded"):
        scores[1, 0 if field == "score" else 1] = float("nan")  # slot 1 is padding
    if field == "padded":
        assert gb.update(img, feats, cats, scores, mask).tolist() == [NEW, NEW]
        return
    # an inactive env's inputs are not read
    active = torch.tensor([True, False])
    assert gb.update(img, feats, cats, scores, mask, active=active).tolist() == [NEW, 0]
    before = gb.state.clone()
    with pytest.raises(ValueError, match=r"(image_features|object_features|object_scores).* "
                                         r"of env 1 is not finite"):
        gb.update(img, feats, cats, scores, mask)
    for f in fields(GraphState):  # nothing was written
        assert torch.equal(getattr(gb.state, f.name), getattr(before, f.name)), f.name


def test_no_detections_tensor():
    gb = builder()
    ev = gb.update(e(0)[None], torch.zeros(1, 0, DO), torch.zeros(1, 0, dtype=torch.long),
                   torch.zeros(1, 0), torch.zeros(1, 0, dtype=torch.bool))
    assert ev.tolist() == [NEW] and gb.state.num_object_nodes.tolist() == [0]


def test_graph_config_is_the_one_source_of_the_rules():
    """The builder, the train schema's model.memory, the localisation experiment's graph node
    and tsgm-draw-graph's memory node all take GraphConfig's defaults (the paper's N = 100,
    M = 500, tau_i = 0.75, tau_o = 0.8, CO > 10 %); rules are overridden by name."""
    from dataclasses import fields

    from omegaconf import OmegaConf

    from tsgm.eval.localization import LocalizationGraphConfig
    from tsgm.memory import GraphConfig
    from tsgm.train.schema import MemoryConfig
    from tsgm.viz.draw_graph import DrawGraphMemoryConfig

    paper = {"max_image_nodes": 100, "max_object_nodes": 500, "image_threshold": 0.75,
             "object_threshold": 0.8, "co_threshold": 0.1}
    assert {k: getattr(GraphBuilder(1).config, k) for k in paper} == paper
    for schema in (MemoryConfig, LocalizationGraphConfig, DrawGraphMemoryConfig):
        node = OmegaConf.structured(schema)
        assert GraphConfig.from_node(node) == GraphConfig(), schema.__name__
    built = GraphBuilder(1, GraphConfig(max_image_nodes=7), image_threshold=0.5).config
    assert (built.max_image_nodes, built.image_threshold, built.object_threshold) == (7, 0.5, 0.8)
    assert {f.name for f in fields(GraphConfig)} <= set(OmegaConf.structured(MemoryConfig))
    with pytest.raises(TypeError, match="unknown graph rule"):
        GraphBuilder(1, image_treshold=0.5)
    with pytest.raises(TypeError, match="config must be a GraphConfig"):
        GraphBuilder(1, 100)  # the old positional max_image_nodes
    with pytest.raises(ValueError, match="co_mode"):
        GraphBuilder(1, co_mode="memry")
    # a threshold must be a number (past the measure's range is allowed: SMT's tau_i = 1.01)
    with pytest.raises(ValueError, match="image_threshold must be a number, got nan"):
        GraphConfig(image_threshold=float("nan"))
    with pytest.raises(ValueError, match="co_threshold must be a number, got 'high'"):
        GraphConfig(co_threshold="high")
    assert GraphConfig(image_threshold=1.01).image_threshold == 1.01
