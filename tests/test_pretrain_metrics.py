"""Metric functions and contrastive losses of the pretraining stages, against known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tsgm.train import metrics as M
from tsgm.train.losses import (
    Prototypes,
    estimate_concentration,
    info_nce_loss,
    proto_nce_loss,
    spherical_kmeans,
    supcon_loss,
)

# ------------------------------------------------------------------------- clustering metrics


def test_perfect_clusters_give_one_whatever_the_cluster_ids():
    labels = [0, 0, 1, 1, 2, 2]
    clusters = [5, 5, 3, 3, 9, 9]
    assert M.purity(labels, clusters) == 1.0
    assert M.nmi(labels, clusters) == pytest.approx(1.0)


def test_known_imperfect_case_hand_computed():
    labels = [0, 0, 0, 1, 1, 1]
    clusters = [0, 0, 1, 1, 1, 1]
    # purity: cluster 0 = {0, 0} -> 2, cluster 1 = {0, 1, 1, 1} -> 3: (2 + 3) / 6
    assert M.purity(labels, clusters) == pytest.approx(5 / 6)
    # NMI (arithmetic): H(Y) = ln 2; H(C) with sizes 2, 4; I = sum p(y,c) ln p(y,c)/(p(y)p(c))
    h_y = math.log(2)
    h_c = -(1 / 3 * math.log(1 / 3) + 2 / 3 * math.log(2 / 3))
    mi = (2 / 6) * math.log((2 / 6) / (1 / 2 * 1 / 3)) \
        + (1 / 6) * math.log((1 / 6) / (1 / 2 * 2 / 3)) \
        + (3 / 6) * math.log((3 / 6) / (1 / 2 * 2 / 3))
    expected = mi / ((h_y + h_c) / 2)
    assert expected == pytest.approx(0.4787, abs=1e-4)
    assert M.nmi(labels, clusters) == pytest.approx(expected)


def test_independent_clusters_give_zero_nmi_and_majority_purity():
    labels = [0, 0, 1, 1]
    clusters = [0, 1, 0, 1]
    assert M.nmi(labels, clusters) == pytest.approx(0.0, abs=1e-12)
    assert M.purity(labels, clusters) == 0.5


def test_purity_rejects_mismatched_inputs():
    with pytest.raises(ValueError, match="equal non-empty"):
        M.purity([0, 1], [0])


@pytest.mark.parametrize("method", ["agglomerative", "kmeans"])
def test_clustering_recovers_separated_synthetic_clusters(method):
    rng = np.random.default_rng(0)
    centres = np.eye(8)[:5]
    labels = np.repeat(np.arange(5), 12)
    x = centres[labels] + rng.normal(0, 0.05, (60, 8))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    clusters = M.cluster_embeddings(x, 5, method, seed=0)
    assert M.nmi(labels, clusters) == pytest.approx(1.0)
    assert M.purity(labels, clusters) == 1.0
    with pytest.raises(ValueError, match="cluster method"):
        M.cluster_embeddings(x, 5, "spectral")


# ------------------------------------------------------------------------- thresholds


def test_separable_distributions_threshold_is_the_centre_of_the_gap():
    choice = M.select_threshold([0.9, 0.95], [0.1, 0.5])
    assert choice.threshold == pytest.approx(0.7)
    assert choice.balanced_accuracy == 1.0 and choice.tpr == 1.0 and choice.tnr == 1.0
    assert choice.interval == pytest.approx((0.5, 0.9))


def test_overlapping_distributions_threshold_maximises_balanced_accuracy():
    # by hand: t in (0.7, 0.8] keeps 0.8, 0.9 (TPR 2/4) and rejects every negative (TNR 1):
    # BA 0.75; (0.3, 0.6] gives (3/4 + 2/3) / 2 = 0.708; (0.1, 0.2] gives (1 + 1/3) / 2 = 0.667
    choice = M.select_threshold([0.2, 0.6, 0.8, 0.9], [0.1, 0.3, 0.7])
    assert choice.balanced_accuracy == pytest.approx(0.75)
    assert choice.threshold == pytest.approx(0.75)
    assert (choice.tpr, choice.tnr) == (0.5, 1.0)
    rates = M.rates_at([0.2, 0.6, 0.8, 0.9], [0.1, 0.3, 0.7], 0.5)
    assert rates == {"threshold": 0.5, "tpr": 0.75, "tnr": 2 / 3,
                     "balanced_accuracy": pytest.approx((0.75 + 2 / 3) / 2)}


def test_threshold_runs_of_equal_accuracy_take_the_widest_and_clip_to_cosine_range():
    # every positive above every negative, but a single negative: the optimum spans (0.2, 0.6]
    choice = M.select_threshold([0.6, 0.99], [0.2])
    assert choice.interval == pytest.approx((0.2, 0.6)) and choice.threshold == pytest.approx(0.4)
    # all equal: BA 0.5 everywhere; the widest run is clipped to [-1, 1]
    # by hand: t in (-inf, 0.5] accepts both (TPR 1, TNR 0), t in (0.5, inf) rejects both
    # (TPR 0, TNR 1): one run over the whole line, clipped to (-1, 1], centre 0
    choice = M.select_threshold([0.5], [0.5])
    assert choice.balanced_accuracy == 0.5
    assert choice.interval == (-1.0, 1.0) and choice.threshold == 0.0
    assert (choice.tpr, choice.tnr) == (1.0, 0.0)  # the rates of the run's first interval
    with pytest.raises(ValueError):
        M.select_threshold([], [0.1])


def test_quantile_gap_and_auc():
    pos = np.linspace(0.8, 1.0, 21)
    neg = np.linspace(0.0, 0.5, 21)
    gap = M.quantile_gap(pos, neg, q=0.0)
    assert gap["pos_low"] == pytest.approx(0.8) and gap["neg_high"] == pytest.approx(0.5)
    assert gap["centre"] == pytest.approx(0.65) and gap["width"] == pytest.approx(0.3)
    assert M.roc_auc(pos, neg) == 1.0
    assert M.roc_auc([0.1], [0.9]) == 0.0


def test_summarize():
    s = M.summarize([1.0, 2.0, 3.0, 4.0, 5.0])
    assert s["n"] == 5 and s["mean"] == 3.0 and s["p50"] == 3.0
    assert s["min"] == 1.0 and s["max"] == 5.0 and s["p25"] == 2.0
    assert M.summarize([]) == {"n": 0}


def test_group_pairs_stay_within_groups():
    x = np.eye(3)[[0, 0, 1, 2]]
    sims, same, i, j = M.group_pairs(x, labels=[7, 7, 8, 7], groups=[0, 0, 0, 1])
    assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 1), (0, 2), (1, 2)]
    by_pair = {(a, b): (s, t) for a, b, s, t in zip(i, j, sims, same, strict=True)}
    assert by_pair[(0, 1)] == (1.0, True) and by_pair[(0, 2)] == (0.0, False)


def test_precision_at_1_and_chance():
    sim = np.array([[1.0, 0.9, 0.1], [0.9, 1.0, 0.2], [0.1, 0.8, 1.0]])
    dist = np.array([[0.0, 0.5, 4.0], [0.5, 0.0, 4.0], [4.0, 4.0, 0.0]])
    # item 0 -> 1 (0.5 m, hit), item 1 -> 0 (hit), item 2 -> 1 (4 m, miss)
    p1, chance = M.precision_at_1(sim, dist, radius=1.0)
    assert p1 == pytest.approx(2 / 3)
    assert chance == pytest.approx((1 / 2 + 1 / 2 + 0) / 3)


# ------------------------------------------------------------------------- losses


def test_supcon_hand_computed_value():
    z = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    labels = torch.tensor([0, 0, 1])
    # t = 0.5: anchors 0 and 1 each -log(e^2 / (e^2 + e^0)); anchor 2 has no positive: skipped
    expected = math.log(1 + math.exp(-2))
    assert float(supcon_loss(z, labels, temperature=0.5)) == pytest.approx(expected, rel=1e-5)


def test_supcon_matches_a_naive_loop():
    g = torch.Generator().manual_seed(0)
    z = F.normalize(torch.randn(12, 5, generator=g), dim=1)
    labels = torch.tensor([0, 0, 1, 1, 1, 2, 3, 3, 4, 4, 4, 4])
    t = 0.2
    total, anchors = 0.0, 0
    for i in range(12):
        pos = [p for p in range(12) if p != i and labels[p] == labels[i]]
        if not pos:
            continue
        denom = sum(math.exp(float(z[i] @ z[a]) / t) for a in range(12) if a != i)
        total += -sum(math.log(math.exp(float(z[i] @ z[p]) / t) / denom) for p in pos) / len(pos)
        anchors += 1
    assert float(supcon_loss(z, labels, t)) == pytest.approx(total / anchors, rel=1e-5)


def test_supcon_without_positives_is_zero_and_differentiable():
    z = F.normalize(torch.randn(4, 3), dim=1).requires_grad_()
    loss = supcon_loss(z, torch.arange(4))
    loss.backward()
    # no anchor has a positive: the loss is a constant 0 of z, so its gradient is exactly zero
    assert float(loss.detach()) == 0.0
    assert z.grad is not None and torch.isfinite(z.grad).all()
    assert torch.equal(z.grad, torch.zeros_like(z))


def test_info_nce_is_supcon_of_paired_views():
    g = torch.Generator().manual_seed(1)
    z1 = F.normalize(torch.randn(6, 4, generator=g), dim=1)
    z2 = F.normalize(torch.randn(6, 4, generator=g), dim=1)
    labels = torch.arange(6).repeat(2)
    assert float(info_nce_loss(z1, z2, 0.3)) == pytest.approx(
        float(supcon_loss(torch.cat([z1, z2]), labels, 0.3)))


def test_spherical_kmeans_prototypes_and_proto_nce():
    g = torch.Generator().manual_seed(0)
    centres = torch.eye(6)[:3]
    truth = torch.arange(3).repeat_interleave(10)
    x = F.normalize(centres[truth] + 0.05 * torch.randn(30, 6, generator=g), dim=1)
    c, a = spherical_kmeans(x, 3, seed=0)
    assert M.nmi(truth.numpy(), a.numpy()) == pytest.approx(1.0)
    phi = estimate_concentration(x, c, a, temperature=0.2)
    assert phi.shape == (3,) and float(phi.mean()) == pytest.approx(0.2)
    protos = [Prototypes(c, a, phi)]
    idx = torch.arange(30)
    good = proto_nce_loss(x, idx, protos)
    shuffled = Prototypes(c, a.roll(10), phi)  # every item assigned to a wrong prototype
    assert float(good) < 0.05 < float(proto_nce_loss(x, idx, [shuffled]))
    # unclustered items (-1) are left out; none clustered -> 0
    unclustered = Prototypes(c, torch.full((30,), -1), phi)
    assert float(proto_nce_loss(x, idx, [unclustered])) == 0.0
    assert float(proto_nce_loss(x, idx, [])) == 0.0
    with pytest.raises(ValueError, match="k must be"):
        spherical_kmeans(x, 31)
