"""The FERL loss (Eq. 2-6): hand-worked values, the per-tuple specification, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ferl.features.loss import (
    loss_equiv,
    loss_ord,
    naive_tuple_loss,
    preference_logit,
    probability,
    total_loss,
)
from ferl.features.network import make_net


def _softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def test_probability_is_the_softmax_of_eq2():
    v = torch.tensor([2.0, 0.5], dtype=torch.float64)
    p = probability(v, [[0, 1], [1, 0]])
    e = math.exp(2.0) / (math.exp(2.0) + math.exp(0.5))
    np.testing.assert_allclose(p.numpy(), [e, 1 - e])


def test_hand_worked_loss_values():
    v = torch.tensor([2.0, 1.0, 0.0], dtype=torch.float64)
    ordered, equiv = [[0, 1], [1, 2]], [[0, 2]]
    # Eq. 4: -log(e^2 / (e^2 + e^1)) - log(e^1 / (e^1 + e^0)) = 2 * log(1 + e^-1)
    lo = 2 * math.log(1 + math.exp(-1))
    assert loss_ord(v, ordered).item() == pytest.approx(lo, rel=1e-12)
    # Eq. 5: -log(e^(2+0) / (e^2 + e^0)^2)
    le = -math.log(math.exp(2) / (math.exp(2) + 1) ** 2)
    assert le == pytest.approx(_softplus(2) + _softplus(-2))
    assert loss_equiv(v, equiv).item() == pytest.approx(le, rel=1e-12)
    # Eq. 6 with lambda = 10, sum and per-tuple mean
    assert total_loss(v, ordered, equiv, lam=10).item() == pytest.approx(lo + 10 * le, rel=1e-12)
    assert total_loss(v, ordered, equiv, lam=10, reduction="mean").item() == pytest.approx((lo + 10 * le) / 3)


def test_equivalence_loss_is_smallest_for_equal_values():
    d = torch.linspace(-3, 3, 61, dtype=torch.float64)
    v = torch.stack([d, torch.zeros_like(d)], 1).reshape(-1)
    pairs = np.stack([np.arange(0, 122, 2), np.arange(1, 122, 2)], 1)
    per = loss_equiv(v, pairs, reduction="none")
    assert per.argmin().item() == 30 and per.min().item() == pytest.approx(2 * math.log(2))


def test_relative_values_shift_the_compared_values():
    # App. A: starts with v0 = 0.3 and 1: altered values phi + (1 - v0) * range
    v = torch.tensor([0.5, 0.5], dtype=torch.float64)
    d = preference_logit(v, [[0, 1]], offsets=[[0.7, 0.0]], value_range=2.0)
    assert d.item() == pytest.approx(1.4)
    # equal altered values are optimal for the equivalence loss: phi(s_a) = phi(s_b) - 0.7 * range
    v2 = torch.tensor([0.5 - 1.4, 0.5], dtype=torch.float64)
    assert loss_equiv(v2, [[0, 1]], [[0.7, 0.0]], 2.0).item() == pytest.approx(2 * math.log(2))


def test_reduction_is_checked():
    with pytest.raises(ValueError, match="reduction"):
        loss_ord(torch.zeros(2), [[0, 1]], reduction="avg")
    with pytest.raises(ValueError, match="pairs"):
        loss_ord(torch.zeros(2), [0, 1])


def _net_and_tuples(seed: int = 0):
    rng = np.random.default_rng(seed)
    X = torch.from_numpy(rng.normal(size=(12, 5)))
    net = make_net(5, (8, 8), seed).double()
    ordered = rng.integers(0, 12, size=(20, 2))
    equiv = rng.integers(0, 12, size=(6, 2))
    offsets = rng.choice([0.0, 0.3, -0.4], size=(6, 2))
    return net, X, ordered, equiv, offsets


def test_vectorised_loss_and_gradient_equal_the_per_tuple_specification():
    net, X, ordered, equiv, offsets = _net_and_tuples()
    R, lam = 1.7, 10.0
    net.zero_grad()
    fast = total_loss(net(X), ordered, equiv, lam, offsets, R)
    fast.backward()
    g_fast = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    naive = sum(naive_tuple_loss(net, X[a], X[b], False, lam) for a, b in ordered)
    naive = naive + sum(naive_tuple_loss(net, X[a], X[b], True, lam, ca, cb, R) for (a, b), (ca, cb) in zip(equiv, offsets))
    naive.backward()
    assert fast.item() == pytest.approx(naive.item(), rel=1e-12)
    for gf, p in zip(g_fast, net.parameters()):
        torch.testing.assert_close(gf, p.grad, rtol=1e-10, atol=1e-12)


def test_loss_gradient_matches_finite_differences():
    _, _, ordered, equiv, offsets = _net_and_tuples(1)
    v = torch.rand(12, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: total_loss(x, ordered, equiv, 10.0, offsets, 1.3), (v,))
