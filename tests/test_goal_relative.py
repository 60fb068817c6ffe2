"""Issue 16's goal-directed recipe, part by part, against numbers worked out by hand: the
goal-relative direction labels (bins of the bearing to the goal and to the path 1 m ahead),
the node-age buckets, the auxiliary heads' sources and feedback, and their losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tsgm.data.dataset import IGNORE_ACTION, _mirror_bins, direction_bins, path_targets
from tsgm.models.agent import NODE_AGE_BUCKETS, AgentOutput, MemoryView, node_age_buckets
from tsgm.models.policy import RecurrentPolicy
from tsgm.train.bc import bc_losses, direction_losses, step_counts, summarize

torch.set_num_threads(1)


# ----------------------------------------------------------------------------- labels


def test_direction_bins_by_hand():
    deg = math.pi / 180
    here = np.zeros((8, 2))
    # heading 0 (east): ahead, 29 deg left (rounds to bin 1), 14 deg left (bin 0), 16 deg right
    # (bin 11), behind (6), due south = 90 deg right (9), 0.05 m away (ignored)
    targets = np.array([[1, 0], [math.cos(29 * deg), math.sin(29 * deg)],
                        [math.cos(14 * deg), math.sin(14 * deg)],
                        [math.cos(-16 * deg), math.sin(-16 * deg)], [-1, 0], [0, -1],
                        [0.05, 0], [0, 2]])
    heading = np.zeros(8)
    heading[7] = math.pi / 2  # facing north, the target (0, 2) is straight ahead
    got = direction_bins(here, heading, targets)
    assert got.tolist() == [0, 1, 0, 11, 6, 9, IGNORE_ACTION, 0]
    # facing north, a target to the east is 90 degrees to the right: bin 12 - 3 = 9
    assert direction_bins(np.zeros((1, 2)), np.array([math.pi / 2]), np.array([[3.0, 0]])
                          ).tolist() == [9]
    # the mirror image: angle -> -angle, the ignore index left alone
    assert _mirror_bins(np.array([0, 1, 6, 9, 11, IGNORE_ACTION])).tolist() == [
        0, 11, 6, 3, 1, IGNORE_ACTION]


def test_path_targets_are_the_first_position_a_metre_on_else_the_goal():
    # a walk east in 0.25 m steps with a turn in place at x = 0.5 (the position repeats)
    xs = [0.0, 0.25, 0.5, 0.5, 0.75, 1.0, 1.25, 1.5]
    ahead = np.array([[x, 0.0] for x in xs])
    goal = np.array([1.6, 0.4])
    got = path_targets(ahead[:4], ahead, goal, lookahead=1.0)
    # t=0 (x 0): x 1.0 is the first >= 1 m; t=1 (0.25): 1.25; t=2, 3 (0.5): 1.5; the window
    # is the first 4 steps
    np.testing.assert_allclose(got, [[1.0, 0], [1.25, 0], [1.5, 0], [1.5, 0]])
    # nearer the end nothing later is 1 m away: the goal itself
    got = path_targets(ahead[5:], ahead[5:], goal)
    np.testing.assert_allclose(got, np.tile(goal, (3, 1)))
    # a later step only: the step itself never counts, even with lookahead 0
    np.testing.assert_allclose(path_targets(ahead[:1], ahead[:2], goal, lookahead=0.0),
                               [[0.25, 0.0]])


# ----------------------------------------------------------------------------- node age


def test_node_age_buckets_by_hand():
    # one graph of 5 slots, its current node is slot 2; the last update was step 9 (the
    # counter reads 10 after it)
    view = MemoryView(image_features=torch.zeros(1, 5, 4), image_mask=torch.ones(1, 5).bool(),
                      A_im=torch.zeros(1, 5, 5).bool(),
                      image_last_visit=torch.tensor([[5, 8, 9, 1, -1]]),
                      current_node=torch.tensor([2]))
    src = torch.tensor([0, 0])
    got = node_age_buckets(view, src, torch.tensor([10, 300]))
    # step 9: ages 4, 1, current, 8, (padding 10): buckets 1 + floor(log2 age): 3, 1, 0, 4, 4
    # step 299 (the agent stayed at slot 2 since): ages 294, 291, current, 298 -> capped at 9
    assert got.tolist() == [[3, 1, 0, 4, 4], [9, 9, 0, 9, 9]]
    assert NODE_AGE_BUCKETS == 10


# ----------------------------------------------------------------------------- heads


def _policy(aux_from: str, feed: bool, bins: int = 12) -> RecurrentPolicy:
    torch.manual_seed(0)
    return RecurrentPolicy(6, 3, hidden_dim=8, action_embed_dim=2, aux_from=aux_from,
                           direction_bins=bins, feed_aux=feed)


def _run(policy: RecurrentPolicy, feats: torch.Tensor, aux: torch.Tensor):
    B, T = feats.shape[:2]
    return policy(feats, torch.zeros(B, T, dtype=torch.long), torch.zeros(B, T, dtype=torch.bool),
                  aux, policy.initial_state(B))[0]


def test_aux_heads_read_their_source_and_feed_the_policy_when_asked():
    g = torch.Generator().manual_seed(0)
    feats, aux = torch.randn(2, 5, 6, generator=g), torch.randn(2, 5, 3, generator=g)
    other_aux = torch.randn(2, 5, 3, generator=g)
    # observation heads read aux only: new aux changes the heads, not the actions (no feed)
    p = _policy("observation", feed=False)
    a, b = _run(p, feats, aux), _run(p, feats, other_aux)
    assert torch.equal(a.logits, b.logits) and not torch.allclose(a.progress, b.progress)
    assert a.goal_direction.shape == (2, 5, 12) and a.distance.shape == (2, 5)
    assert (a.distance >= 0).all() and ((a.progress > 0) & (a.progress < 1)).all()
    # fed back, the same change reaches the actions
    p = _policy("observation", feed=True)
    assert not torch.allclose(_run(p, feats, aux).logits, _run(p, feats, other_aux).logits)
    # recurrent heads ignore aux altogether; fed, they go into the actor: changing a head's
    # weights changes the actions without changing the recurrent output
    p = _policy("recurrent", feed=True)
    a, b = _run(p, feats, aux), _run(p, feats, other_aux)
    assert torch.equal(a.logits, b.logits) and torch.equal(a.progress, b.progress)
    with torch.no_grad():
        p.goal_sensor[-1].bias += 3.0
    c = _run(p, feats, aux)
    assert torch.equal(c.features, a.features) and not torch.allclose(c.logits, a.logits)
    # no goal-relative heads: those outputs are absent
    assert _run(_policy("recurrent", feed=True, bins=0), feats, aux).goal_direction is None
    for bad, match in ((dict(aux_from="hidden"), "policy.aux_from"),
                       (dict(direction_bins=1), "policy.direction_bins")):
        with pytest.raises(ValueError, match=match):
            RecurrentPolicy(6, 3, **bad)


def test_direction_losses_and_accuracies_by_hand():
    B, T, K = 1, 3, 12
    logits = torch.zeros(B, T, K, requires_grad=True)  # uniform: CE = ln 12 on every step
    path = torch.zeros(B, T, K)
    path[0, :, 4] = 50.0  # predicts bin 4 everywhere: CE 0 where the label is 4
    distance = torch.tensor([[0.0, 0.0, 0.0]], requires_grad=True)
    out = AgentOutput(torch.zeros(B, T, 4), torch.zeros(B, T), torch.zeros(B, T),
                      torch.zeros(B, T, 1), None, None, None, None, logits,
                      path.requires_grad_(True), distance)
    batch = {"mask": torch.tensor([[True, True, False]]),  # step 2 is padding
             "action": torch.tensor([[1, 1, IGNORE_ACTION]]),
             "progress": torch.zeros(B, T), "goal_sensor": torch.zeros(B, T),
             "goal_direction": torch.tensor([[3, IGNORE_ACTION, 5]]),  # step 1 near its target
             "path_direction": torch.tensor([[4, 7, 4]]),
             "distance_to_goal": torch.tensor([[math.exp(0.5) - 1, 0.0, 9.0]])}
    terms = direction_losses(out, batch)
    assert terms["loss_goal_direction"].item() == pytest.approx(math.log(12))
    # path: bin 4 right (CE ~0), bin 7 against a logit gap of 50 (CE ~50): mean 25
    assert terms["loss_path_direction"].item() == pytest.approx(25.0, rel=1e-4)
    # log1p(0) - log1p(e^0.5 - 1) = -0.5 -> smooth L1 0.5 * 0.25; step 1 error 0; over 2 steps
    assert terms["loss_distance"].item() == pytest.approx(0.125 / 2)
    total = bc_losses(out, batch, aux_weight=0.0, direction_weight=0.5)
    action = math.log(4)  # uniform action logits
    assert total["loss"].item() == pytest.approx(action + 0.5 * sum(v.item()
                                                                   for v in terms.values()))
    total["loss"].backward()
    assert not logits.grad[0, 2].any() and not distance.grad[0, 2]  # padding: no gradient
    m = summarize([step_counts(out, batch)])
    # goal: argmax of uniform logits is bin 0, label 3 -> 0 of 1; path: 1 right of 2;
    # majority bins among the labelled real steps: goal {3: 1} -> 1.0, path {4: 1, 7: 1} -> 0.5
    assert m["goal_direction_accuracy"] == 0.0 and m["path_direction_accuracy"] == 0.5
    assert m["goal_direction_majority"] == 1.0 and m["path_direction_majority"] == 0.5
    assert m["distance_mae"] == pytest.approx((math.exp(0.5) - 1) / 2)


# ----------------------------------------------------------------------------- selection


def test_better_prefers_success_then_spl_then_distance_then_the_earlier():
    from tsgm.train.selection import better

    def e(success, spl, dist):
        return {"success": success, "spl": spl, "distance_to_goal": dist}

    assert better(e(0.0, 0.0, 9.0), None)
    assert better(e(0.5, 0.1, 9.0), e(0.4, 0.4, 0.1))  # success first
    assert better(e(0.5, 0.3, 9.0), e(0.5, 0.2, 0.1))  # then SPL
    assert better(e(0.5, 0.3, 2.0), e(0.5, 0.3, 2.5))  # then the nearer end
    assert not better(e(0.5, 0.3, 2.0), e(0.5, 0.3, 2.0))  # a tie keeps the earlier


def test_time_fitted_schedule_ends_inside_the_cap_by_hand():
    import time

    import lightning.pytorch as L

    from tsgm.train.selection import TimeFittedSchedule

    class Clock(L.callbacks.Timer):  # the cap's remaining seconds, set by the test
        def __init__(self, remaining: float) -> None:
            super().__init__(duration="00:00:30:00")
            self.remaining = remaining

        def time_remaining(self, stage="train"):
            return self.remaining

    class Trainer:
        def __init__(self, step: int, remaining: float) -> None:
            self.global_step, self.callbacks = step, [Clock(remaining)]

    s = TimeFittedSchedule(max_steps=2000)
    s.started, s.start_step = time.perf_counter() - 100.0, 0  # 100 steps in 100 s
    s.refit(Trainer(100, 900.0))  # 900 s left at 1 step/s, 3 % margin: 100 + 873
    assert s.total == 973
    s.refit(Trainer(100, 1e6))  # never beyond max_steps
    assert s.total == 2000
    s.refit(Trainer(100, 0.0))  # out of time: the decay ends at the next step
    assert s.total == 101
    no_cap = TimeFittedSchedule(max_steps=500)
    no_cap.start(0)
    no_cap.refit(type("T", (), {"global_step": 50, "callbacks": []})())
    assert no_cap.total == 500  # without a Timer nothing changes


# ----------------------------------------------------------------------------- blind baseline


def test_ngram_policy_by_hand():
    from tsgm.train.blind import NgramPolicy

    # labels / executed: forward, forward, left, stop; and forward, stop
    train = [(np.array([1, 1, 2, 0]), np.array([1, 1, 2, 0])),
             (np.array([1, 0]), np.array([1, 0]))]
    pol = NgramPolicy(train, n=1, alpha=0.5)
    # after "nothing" (-1): forward twice in 2 episodes -> (2 + .5) / (2 + 2) for forward
    np.testing.assert_allclose(pol.probabilities([]), [0.125, 0.625, 0.125, 0.125])
    # after forward: forward once, left once, stop once -> (1.5, 1.5, 1.5 for 1, 2, 0; .5 for 3)
    np.testing.assert_allclose(pol.probabilities([2, 1]), np.array([1.5, 1.5, 1.5, 0.5]) / 5)
    # an unseen context (after right): the action frequencies 2/6, 3/6, 1/6, 0
    np.testing.assert_allclose(pol.probabilities([3]), [2 / 6, 3 / 6, 1 / 6, 0])


def test_blind_agent_through_the_evaluator(tmp_path):
    from omegaconf import OmegaConf

    from tsgm.eval.evaluate import EvaluateConfig, evaluate
    from tsgm.train.bc import make_tiny_data

    data = make_tiny_data(tmp_path / "data")
    cfg = OmegaConf.structured(EvaluateConfig)
    for k, v in dict(agent="blind", blind_data=str(data), max_episodes=2, max_steps=30,
                     progress=False).items():
        OmegaConf.update(cfg, k, v)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, b = evaluate(cfg, tmp_path / "a"), evaluate(cfg, tmp_path / "b")
    assert a["episodes"] == 2 and a["overall"]["steps"] == b["overall"]["steps"]  # seeded
    OmegaConf.update(cfg, "blind_data", str(tmp_path / "none"))
    with pytest.raises(FileNotFoundError, match="blind_data"):
        evaluate(cfg, tmp_path / "b")
