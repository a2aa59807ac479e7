"""Online FERL pieces: deformation (Eq. 10), confidence (Eq. 12), one-feature update (Eq. 11)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ferl.reward.online import (
    OnlineConfig,
    confidence,
    deform,
    deformation_shape,
    feature_missing,
    trajectory_features,
    update_weights,
)

OBJECTS = np.array([-0.2, -0.5, 0.6, -0.8, 0.0, 0.0])


def test_deformation_shape_is_the_smooth_acceleration_minimiser():
    h = deformation_shape(5)
    assert np.linalg.norm(h) == pytest.approx(np.sqrt(5))
    assert np.all(h > 0)
    assert np.argmax(h) == 1 and h[-1] < h[0]  # rises then decays to the end of the window
    # A h is proportional to e_1: h minimises the acceleration norm for a unit push at the first waypoint
    k = np.zeros((7, 5))
    for i in range(5):
        k[i, i], k[i + 1, i], k[i + 2, i] = 1, -2, 1
    ah = k.T @ k @ h
    assert np.allclose(ah[1:], 0, atol=1e-12) and ah[0] > 0


def test_deform_moves_only_the_window_after_the_push_and_scales_with_mu():
    q = np.zeros((20, 7))
    u = np.array([1.0, 0, 0, 0, 0, 0, -2.0])
    cfg = OnlineConfig(n=5, mu=0.1)
    qh = deform(q, 4, u, cfg)
    moved = np.flatnonzero(np.abs(qh - q).sum(1) > 0)
    assert list(moved) == [5, 6, 7, 8, 9]
    assert np.allclose(qh[5:10], 0.1 * deformation_shape(5)[:, None] * u)
    assert np.allclose(deform(q, 4, u, OnlineConfig(n=5, mu=0.2)) - q, 2 * (qh - q))
    # near the end the window is clipped and the goal is never moved
    assert np.array_equal(deform(q, 17, u, cfg)[19], q[19])
    # torch and numpy agree, and torch is differentiable in u
    ut = torch.tensor(u, requires_grad=True)
    qt = deform(torch.tensor(q), 4, ut, cfg)
    assert np.allclose(qt.detach().numpy(), qh)
    qt.sum().backward()
    assert torch.isfinite(ut.grad).all()


@pytest.mark.parametrize("bad", [np.zeros(6), np.full(7, np.nan)])
def test_deform_rejects_bad_pushes(bad):
    with pytest.raises(ValueError, match="u_h"):
        deform(np.zeros((10, 7)), 2, bad)


def _joint_feature(j: int):
    return lambda s: s[..., j]


def test_confidence_is_high_for_an_explained_push_and_low_otherwise():
    # phi_j = angle of joint j: a push along joint 0 is exactly the cheapest way to change phi_0
    # (u* = u_H, confidence huge) and changes phi_3 not at all (u* = 0, confidence 0)
    q = np.tile(np.linspace(0, 1, 15)[:, None], (1, 7))
    u = np.array([3.0, 0, 0, 0.4, 0, 0, 0])
    beta = confidence(q, 3, u, [_joint_feature(0), _joint_feature(3)], OBJECTS, OnlineConfig(mu=0.1))
    assert beta[0] > 10 and beta[1] < 0.1
    # a feature that sees the whole push explains it; a feature that sees little of it does not
    assert not feature_missing(beta, 0.1)
    assert feature_missing(beta[1:], 0.1)


def test_trajectory_features_sum_over_waypoints():
    q = torch.zeros(2, 10, 7)
    phi = trajectory_features(q.double(), [_joint_feature(0), lambda s: s[..., 94]], OBJECTS)
    assert phi.shape == (2, 2) and torch.allclose(phi[:, 1], torch.full((2,), -8.0, dtype=torch.float64))


def test_update_changes_only_the_feature_that_changed_most_and_stays_non_negative():
    theta = np.array([1.0, 1.0, 0.0])
    out = update_weights(theta, phi_h=np.array([5.0, 3.9, 2.0]), phi=np.array([5.1, 4.0, 4.0]), alpha=1.0)
    assert np.allclose(out, [1.0, 1.0, 2.0])  # feature 3 dropped most -> its cost weight rises
    out = update_weights(theta, phi_h=np.array([9.0, 4.0, 4.0]), phi=np.array([5.0, 4.0, 4.0]))
    assert np.allclose(out, [0.0, 1.0, 0.0])  # clipped at zero
    with pytest.raises(ValueError, match="theta"):
        update_weights(theta, np.zeros(2), np.zeros(2))
