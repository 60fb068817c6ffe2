"""The training objectives against numbers computed by hand: the PPO terms (clipped surrogate
inside and outside the clip for both signs of the advantage, the value loss with and without
clipping, the entropy bonus and how the terms combine), GAE over two envs with episode ends in
the middle and at the last step, and the BC loss on a padded batch."""

from __future__ import annotations

import math

import pytest
import torch

from tsgm.data.dataset import IGNORE_ACTION
from tsgm.models.agent import AgentOutput
from tsgm.rl.losses import (
    categorical_entropy,
    clipped_surrogate_loss,
    normalize_advantages,
    ppo_loss,
    value_loss,
)
from tsgm.rl.storage import compute_gae
from tsgm.train.bc import bc_losses, drop_previous_actions, step_counts, summarize

CLIP = 0.2


# ----------------------------------------------------------------------------- PPO terms


@pytest.mark.parametrize("ratio, adv, expected", [
    # A > 0: min(r A, clip(r) A) = [0.5, 1.0, 1.1, 1.2] (r = 1.5 is clipped to 1.2,
    # r = 0.5 is not raised to 0.8: the pessimistic bound), mean 0.95
    ([0.5, 1.0, 1.1, 1.5], [1.0, 1.0, 1.0, 1.0], -0.95),
    # A < 0: [-0.8, -1.0, -1.1, -1.5] (r = 0.5 is clipped to 0.8), mean -1.1
    ([0.5, 1.0, 1.1, 1.5], [-1.0, -1.0, -1.0, -1.0], 1.1),
    # mixed: r A = [1.0, -4.5], clip(r) A = [1.6, -3.6], min [1.0, -4.5], mean -1.75
    ([0.5, 1.5], [2.0, -3.0], 1.75),
    # mixed, the other way: r A = [-1.0, 4.5], clip(r) A = [-1.6, 3.6], min [-1.6, 3.6]
    ([0.5, 1.5], [-2.0, 3.0], -1.0),
])
def test_clipped_surrogate_by_hand(ratio, adv, expected):
    loss = clipped_surrogate_loss(torch.tensor(ratio), torch.tensor(adv), CLIP)
    assert float(loss) == pytest.approx(expected, abs=1e-6)


def test_clipped_surrogate_gradient_stops_outside_the_clip_in_the_advantage_direction():
    """A > 0: r = 1.5 is past 1 + eps, so its gradient is 0; r = 0.5 and 1.1 keep -A / N.
    A < 0: r = 0.5 is past 1 - eps, its gradient is 0; the others keep -A / N."""
    ratio = torch.tensor([0.5, 1.1, 1.5], requires_grad=True)
    clipped_surrogate_loss(ratio, torch.ones(3), CLIP).backward()
    assert ratio.grad.tolist() == pytest.approx([-1 / 3, -1 / 3, 0.0])
    ratio.grad = None
    clipped_surrogate_loss(ratio, -torch.ones(3), CLIP).backward()
    assert ratio.grad.tolist() == pytest.approx([0.0, 1 / 3, 1 / 3])


def test_value_loss_with_and_without_clipping_by_hand():
    values = torch.tensor([1.0, 2.0, 2.0])
    old = torch.tensor([0.5, 2.5, 3.0])
    returns = torch.tensor([2.0, 1.0, 2.5])
    # unclipped: squared errors 1, 1, 0.25 -> 0.5 * 2.25 / 3
    assert float(value_loss(values, old, returns, None)) == pytest.approx(0.375)
    # clipped values 0.7, 2.3, 2.8 -> errors 1.69, 1.69, 0.09; the max with the unclipped
    # errors: 1.69, 1.69, 0.25 -> 0.5 * 3.63 / 3
    assert float(value_loss(values, old, returns, CLIP)) == pytest.approx(0.605)


def test_entropy_by_hand():
    probs = torch.tensor([[0.25, 0.25, 0.25, 0.25], [0.7, 0.1, 0.1, 0.1]])
    h_uniform = math.log(4)
    h_peaked = -(0.7 * math.log(0.7) + 3 * 0.1 * math.log(0.1))  # 0.940448
    assert float(categorical_entropy(probs.log())) == pytest.approx((h_uniform + h_peaked) / 2)


def test_normalized_advantages_by_hand():
    out = normalize_advantages(torch.tensor([1.0, 2.0, 3.0]))  # mean 2, sample std 1
    assert out.tolist() == pytest.approx([-1.0, 0.0, 1.0], abs=1e-6)


def test_ppo_loss_adds_the_entropy_as_a_bonus():
    """L = L_clip + 0.5 L_V - 0.01 H + 0.1 L_aux with the hand values above."""
    probs = torch.tensor([[0.25, 0.25, 0.25, 0.25], [0.7, 0.1, 0.1, 0.1]])
    terms = ppo_loss(ratio=torch.tensor([0.5, 1.0, 1.1, 1.5]), advantages=torch.ones(4),
                     log_probs=probs.log(), values=torch.tensor([1.0, 2.0, 2.0]),
                     old_values=torch.tensor([0.5, 2.5, 3.0]),
                     returns=torch.tensor([2.0, 1.0, 2.5]), aux=torch.tensor(0.3),
                     clip_coef=CLIP, clip_vloss=True, vf_coef=0.5, ent_coef=0.01, aux_coef=0.1)
    h = (math.log(4) - (0.7 * math.log(0.7) + 0.3 * math.log(0.1))) / 2  # 1.163371
    assert float(terms.policy) == pytest.approx(-0.95)
    assert float(terms.value) == pytest.approx(0.605)
    assert float(terms.entropy) == pytest.approx(h)
    assert float(terms.loss) == pytest.approx(-0.95 + 0.5 * 0.605 - 0.01 * h + 0.1 * 0.3)


def _step(logits: torch.Tensor, adv: float, ent_coef: float) -> torch.Tensor:
    """One SGD step of the PPO loss on a single state's logits (action 1 taken, ratio 1)."""
    logits = logits.clone().requires_grad_(True)
    logp = torch.log_softmax(logits, -1)
    old = logp[1].detach()
    ratio = (logp[1] - old).exp()[None]
    terms = ppo_loss(ratio=ratio, advantages=torch.tensor([adv]), log_probs=logp[None],
                     values=torch.zeros(1), old_values=torch.zeros(1), returns=torch.zeros(1),
                     aux=torch.tensor(0.0), clip_coef=CLIP, clip_vloss=True, vf_coef=0.5,
                     ent_coef=ent_coef, aux_coef=0.0)
    terms.loss.backward()
    return (logits - 0.5 * logits.grad).detach().softmax(-1)


def test_a_ppo_step_follows_the_advantage_and_the_entropy_bonus():
    logits = torch.tensor([0.5, 0.0, -0.5, 0.2])
    before = logits.softmax(-1)
    assert _step(logits, +1.0, 0.0)[1] > before[1]  # a good action becomes more likely
    assert _step(logits, -1.0, 0.0)[1] < before[1]  # a bad one less
    after = _step(logits, 0.0, 1.0)  # no advantage: the bonus alone flattens the policy
    assert categorical_entropy(after.log()[None]) > categorical_entropy(before.log()[None])


# ----------------------------------------------------------------------------- GAE


def test_gae_two_envs_ends_in_the_middle_and_at_the_last_step():
    """gamma 0.9, lambda 0.8. Env 0 ends after step 1; env 1 ends after the last step, so its
    bootstrap value 5.0 is not used (time-limit truncations are terminal too: no bootstrap)."""
    rewards = torch.tensor([[1.0, 0.5], [0.0, -1.0], [2.0, 3.0]])
    values = torch.tensor([[0.5, 1.0], [0.2, 0.4], [0.1, -0.2]])
    dones = torch.tensor([[False, False], [True, False], [False, True]])
    next_value = torch.tensor([0.3, 5.0])
    # env 0: d2 = 2 + .9 * .3 - .1 = 2.17; d1 = 0 - .2 (no bootstrap); d0 = 1 + .9 * .2 - .5
    #        a = [0.68 + .72 * -0.2, -0.2, 2.17]
    # env 1: d2 = 3 - (-.2) = 3.2 (no bootstrap); d1 = -1 + .9 * -.2 - .4 = -1.58;
    #        a1 = -1.58 + .72 * 3.2 = 0.724; d0 = .5 + .9 * .4 - 1 = -0.14; a0 = -0.14 + .72 * a1
    expected = torch.tensor([[0.536, 0.38128], [-0.2, 0.724], [2.17, 3.2]])
    adv, ret = compute_gae(rewards, values, dones, next_value, 0.9, 0.8)
    assert torch.allclose(adv, expected, atol=1e-5)
    assert torch.allclose(ret, torch.tensor([[1.036, 1.38128], [0.0, 1.124], [2.27, 3.0]]),
                          atol=1e-5)


def test_gae_without_ends_bootstraps_the_last_value():
    """One env, no end: a2 = r2 + g V_next - V2; lambda = 1 gives the discounted return."""
    rewards = torch.tensor([[1.0], [1.0], [1.0]])
    values = torch.zeros(3, 1)
    adv, ret = compute_gae(rewards, values, torch.zeros(3, 1, dtype=torch.bool),
                           torch.tensor([4.0]), 0.5, 1.0)
    # returns: 1 + .5 * 4 = 3 at t = 2, 1 + .5 * 3 = 2.5 at t = 1, 1 + .5 * 2.5 at t = 0
    assert ret[:, 0].tolist() == pytest.approx([2.25, 2.5, 3.0])


# ----------------------------------------------------------------------------- BC loss


def _outputs(logits, progress, goal) -> AgentOutput:
    logits = torch.as_tensor(logits, dtype=torch.float32).requires_grad_(True)
    progress = torch.as_tensor(progress, dtype=torch.float32).requires_grad_(True)
    goal = torch.as_tensor(goal, dtype=torch.float32).requires_grad_(True)
    return AgentOutput(logits, progress, goal, torch.zeros(*progress.shape, 1), None, None,
                       None, None)


def _padded_batch():
    """Lane 0: 3 real steps; lane 1: 2 real steps and 1 padded step full of junk (a real
    action id, huge outputs, inf / nan targets)."""
    ln3 = math.log(3)
    logits = [[[ln3, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]],
              [[0, 0, 0, 0], [0, 0, 0, 0], [1e4, -1e4, 3e3, 0]]]
    out = _outputs(logits, [[0.5, 0.5, 0.5], [0.2, 0.2, 1e3]], [[0.0, 0.0, 0.0], [0.0, 0.0, 9.0]])
    batch = {"mask": torch.tensor([[True, True, True], [True, True, False]]),
             "action": torch.tensor([[0, 1, 2], [3, 1, 2]]),
             "progress": torch.tensor([[0.0, 0.5, 1.0], [0.2, 0.6, -7.0]]),
             "goal_sensor": torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, float("nan")]])}
    batch["progress"][1, 2] = float("inf")
    return out, batch


def test_bc_loss_by_hand_on_a_padded_batch():
    out, batch = _padded_batch()
    losses = bc_losses(out, batch, aux_weight=0.5)
    # NLL: step (0, 0) has p(a*) = 3 / 6 -> ln 2; the other 4 real steps are uniform -> ln 4
    action = (math.log(2) + 4 * math.log(4)) / 5
    progress = (0.25 + 0 + 0.25 + 0 + 0.16) / 5  # errors .5, 0, .5 | 0, .4
    goal = (0 + 0 + 1 + 0 + 1) / 5
    assert losses["loss_action"].item() == pytest.approx(action)
    assert losses["loss_progress"].item() == pytest.approx(progress)
    assert losses["loss_goal_sensor"].item() == pytest.approx(goal)
    assert losses["loss"].item() == pytest.approx(action + 0.5 * (progress + goal))
    losses["loss"].backward()
    for name, t in (("logits", out.logits), ("progress", out.progress),
                    ("goal_sensor", out.goal_sensor)):
        assert torch.isfinite(t.grad).all(), name
        assert not t.grad[1, 2].any(), f"{name}: the padded step gets a gradient"


def test_inflection_and_stop_weighted_action_loss_by_hand():
    out, batch = _padded_batch()
    # lane 0's labels 0 -> 1 -> 2: the first step and the change to 2 are marked here (the
    # weights read the flag as given); the padded step's flag is junk and must not count
    batch["inflection"] = torch.tensor([[True, False, True], [True, True, True]])
    losses = bc_losses(out, batch, aux_weight=0.5, inflection_weight=2.0, stop_weight=3.0)
    # weights: (0,0) inflection and STOP: 2 * 3 = 6, NLL ln 2; (0,1): 1, ln 4; (0,2), (1,0),
    # (1,1): inflections, 2 each, ln 4 -> (6 ln 2 + 7 ln 4) / 13 = 20 ln 2 / 13
    assert losses["loss_action"].item() == pytest.approx(20 * math.log(2) / 13)
    progress = (0.25 + 0 + 0.25 + 0 + 0.16) / 5  # the aux terms are not weighted
    assert losses["loss_progress"].item() == pytest.approx(progress)
    losses["loss"].backward()
    assert not out.logits.grad[1, 2].any()
    # both weights 1: the plain mean of the unweighted test above
    out, batch = _padded_batch()
    batch["inflection"] = torch.ones(2, 3, dtype=torch.bool)
    plain = bc_losses(out, batch, aux_weight=0.5, inflection_weight=1.0, stop_weight=1.0)
    assert plain["loss_action"].item() == pytest.approx((math.log(2) + 4 * math.log(4)) / 5)


def test_previous_action_dropout_hides_a_fraction_of_the_inputs():
    prev = torch.arange(10_000) % 4
    assert torch.equal(drop_previous_actions(prev, 0.0), prev)
    assert (drop_previous_actions(prev, 1.0) == -1).all()
    g = torch.Generator().manual_seed(0)
    dropped = drop_previous_actions(prev, 0.5, g)
    hidden = dropped == -1
    assert 0.47 < float(hidden.float().mean()) < 0.53  # 10,000 draws: 3 std ~ 0.015
    assert torch.equal(dropped[~hidden], prev[~hidden])  # the rest untouched


def test_stop_precision_recall_and_inflection_accuracy_by_hand():
    # predictions (argmax): STOP, FWD, STOP, LEFT | STOP, FWD; labels: STOP, FWD, FWD, LEFT |
    # FWD, STOP; inflection flags on steps 0, 2 (lane 0) and 0, 1 (lane 1)
    e = torch.eye(4) * 5
    logits = torch.stack([e[[0, 1, 0, 2]], e[[0, 1, 1, 1]]])
    out = _outputs(logits, torch.zeros(2, 4), torch.zeros(2, 4))
    batch = {"mask": torch.tensor([[True] * 4, [True, True, False, False]]),
             "action": torch.tensor([[0, 1, 1, 2], [1, 0, 1, 1]]),
             "inflection": torch.tensor([[True, False, True, False], [True, True, False, False]]),
             "progress": torch.zeros(2, 4), "goal_sensor": torch.zeros(2, 4)}
    m = summarize([step_counts(out, batch)])
    # STOP predicted at (0,0), (0,2), (1,0): one right of 3 -> precision 1/3; STOP labels at
    # (0,0), (1,1): one found -> recall 1/2
    assert m["stop_precision"] == pytest.approx(1 / 3) and m["stop_recall"] == pytest.approx(0.5)
    # inflection steps (0,0) right, (0,2) wrong, (1,0) wrong, (1,1) wrong -> 1/4 of 6 real steps
    assert m["inflection_accuracy"] == pytest.approx(0.25)
    assert m["inflection_fraction"] == pytest.approx(4 / 6)
    assert m["action_accuracy"] == pytest.approx(3 / 6)


def test_bc_loss_of_a_padded_batch_equals_the_trimmed_batch():
    out, batch = _padded_batch()
    padded = bc_losses(out, batch, aux_weight=0.5)
    real = batch["mask"]  # the real steps of both lanes as one lane of 5
    trimmed_out = _outputs(out.logits.detach()[real][None], out.progress.detach()[real][None],
                           out.goal_sensor.detach()[real][None])
    trimmed = {k: v[real][None] for k, v in batch.items()}
    trimmed = bc_losses(trimmed_out, trimmed, aux_weight=0.5)
    for key, value in padded.items():
        assert value.item() == pytest.approx(trimmed[key].item(), rel=1e-6), key


def test_bc_loss_of_an_all_padding_batch_is_zero_and_differentiable():
    out, batch = _padded_batch()
    batch["mask"][:] = False
    batch["action"][:] = IGNORE_ACTION
    losses = bc_losses(out, batch, aux_weight=0.5)
    assert losses["loss"].item() == 0.0
    losses["loss"].backward()
    assert not out.logits.grad.any()


def test_blind_previous_action_ngram_and_majority_by_hand():
    import numpy as np

    from tsgm.train.blind import previous_action_ngram

    # training: labels = executed = 1, 1, 1, 0. With n = 1 the contexts are -1 -> 1, 1 -> 1,
    # 1 -> 1, 1 -> 0: after -1 predict 1, after 1 predict 1 (2 of 3); majority label 1
    train = [(np.array([1, 1, 1, 0]), np.array([1, 1, 1, 0]))]
    val = [(np.array([1, 2, 2, 0]), np.array([1, 2, 2, 0]))]
    m = previous_action_ngram(train, val, n=1)
    # val contexts: -1 -> 1 (right), 1 -> 1 (label 2: wrong), 2 unseen -> majority 1 (wrong),
    # 2 -> 1 (label 0: wrong); inflection steps t = 0, 1, 3: only t = 0 right
    assert m["ngram_accuracy"] == pytest.approx(1 / 4)
    assert m["ngram_inflection_accuracy"] == pytest.approx(1 / 3)
    assert m["majority_action"] == 1 and m["majority_accuracy"] == pytest.approx(1 / 4)
    assert (m["steps"], m["inflection_steps"]) == (4, 3)
    # n = 2, scored on its own training sequence: (1, 1) was followed by 1 and by 0 (a tie,
    # broken by the first seen), so only the last step is wrong
    m2 = previous_action_ngram(train, train, n=2)
    # contexts (-1,-1) -> 1, (-1,1) -> 1, (1,1) -> 1 and (1,1) -> 0: the last one is wrong
    assert m2["ngram_accuracy"] == pytest.approx(3 / 4)
    with pytest.raises(ValueError, match="n must be >= 1"):
        previous_action_ngram(train, val, n=0)


def test_stop_rule_by_hand():
    from tsgm.models.agent import choose_actions

    # lane 0: p = (STOP .3, FWD .5, LEFT .1, RIGHT .1); lane 1: (.1, .2, .6, .1)
    logits = torch.tensor([[0.3, 0.5, 0.1, 0.1], [0.1, 0.2, 0.6, 0.1]]).log()
    assert choose_actions(logits, deterministic=True).tolist() == [1, 2]
    # tau = .25: lane 0's .3 passes -> STOP; lane 1's .1 does not -> the best move
    assert choose_actions(logits, True, stop_threshold=0.25).tolist() == [0, 2]
    assert choose_actions(logits, True, stop_threshold=0.5).tolist() == [1, 2]
    # sampled: lane 0 always STOPs, lane 1 never, its moves drawn from (.2, .6, .1) / .9
    g = torch.Generator().manual_seed(0)
    draws = torch.stack([choose_actions(logits, False, g, 0.25) for _ in range(3000)])
    assert (draws[:, 0] == 0).all() and (draws[:, 1] != 0).all()
    assert float((draws[:, 1] == 2).float().mean()) == pytest.approx(0.6 / 0.9, abs=0.03)
    with pytest.raises(ValueError, match="stop_threshold must be in"):
        choose_actions(logits, True, stop_threshold=0.0)
    # the goal-sensor rule: lane 1's sensor .9 >= .8 -> STOP though p(STOP) is .1; lane 0's
    # .2 does not pass -> its best move (STOP excluded), not the STOP argmax would not take
    sensor = torch.tensor([0.2, 0.9])
    assert choose_actions(logits, True, goal_sensor=sensor,
                          goal_sensor_threshold=0.8).tolist() == [1, 0]
    # both rules: either passing stops (lane 0 by p(STOP) .3 >= .25, lane 1 by its sensor)
    assert choose_actions(logits, True, stop_threshold=0.25, goal_sensor=sensor,
                          goal_sensor_threshold=0.8).tolist() == [0, 0]
    with pytest.raises(ValueError, match="goal_sensor_threshold must be in"):
        choose_actions(logits, True, goal_sensor=sensor, goal_sensor_threshold=1.5)
    with pytest.raises(ValueError, match="needs the goal sensor"):
        choose_actions(logits, True, goal_sensor_threshold=0.5)


def test_goal_similarity_stop_rule_and_gate_by_hand():
    from tsgm.models.agent import choose_actions

    # lane 0: p = (STOP .6, FWD .3, LEFT .05, RIGHT .05): argmax STOPs; lane 1: (.1, .2, .6, .1)
    logits = torch.tensor([[0.6, 0.3, 0.05, 0.05], [0.1, 0.2, 0.6, 0.1]]).log()
    sim = torch.tensor([0.3, 0.95])  # cos(observation, goal): lane 1 looks like the goal
    # the rule: lane 1's .95 >= .9 -> STOP; lane 0's .3 does not -> its best move, FWD
    assert choose_actions(logits, True, similarity=sim,
                          goal_similarity_threshold=0.9).tolist() == [1, 0]
    # the gate alone vetoes the policy's own STOP where the cosine is low: lane 0's argmax
    # STOP at cos .3 < .5 becomes FWD; lane 1 keeps its LEFT (the gate forces nothing)
    assert choose_actions(logits, True, similarity=sim,
                          goal_similarity_gate=0.5).tolist() == [1, 2]
    assert choose_actions(logits, True, similarity=sim,
                          goal_similarity_gate=0.2).tolist() == [0, 2]
    # the gate over another rule: p(STOP) >= .05 stops both lanes, the gate keeps lane 1's
    assert choose_actions(logits, True, stop_threshold=0.05, similarity=sim,
                          goal_similarity_gate=0.5).tolist() == [1, 0]
    # sampled with the gate closed on lane 0: never STOP, and the moves keep the policy's odds
    # (FWD .3 / .4 = .75); lane 1 (gate open) draws STOP at the policy's .1
    g = torch.Generator().manual_seed(0)
    draws = torch.stack([choose_actions(logits, False, g, similarity=sim,
                                        goal_similarity_gate=0.5) for _ in range(4000)])
    assert (draws[:, 0] != 0).all()
    assert float((draws[:, 0] == 1).float().mean()) == pytest.approx(0.75, abs=0.025)
    assert float((draws[:, 1] == 0).float().mean()) == pytest.approx(0.1, abs=0.015)
    assert float((draws[:, 1] == 2).float().mean()) == pytest.approx(0.6, abs=0.025)
    with pytest.raises(ValueError, match="goal_similarity_gate must be in"):
        choose_actions(logits, True, similarity=sim, goal_similarity_gate=1.5)
    with pytest.raises(ValueError, match="goal_similarity_threshold must be in"):
        choose_actions(logits, True, similarity=sim, goal_similarity_threshold=0.0)
    with pytest.raises(ValueError, match="model.goal_similarity=true"):
        choose_actions(logits, True, goal_similarity_gate=0.5)
