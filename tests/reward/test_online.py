"""Online FERL: deformation (Eq. 10), confidence (Eq. 12), one-feature update (Eq. 11), the Alg. 3 driver."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from ferl.features.ground_truth import ground_truth
from ferl.features.training import TrainConfig, learn_feature
from ferl.planning import PlannerConfig, plan
from ferl.reward.linear import GroundTruthFeature, LinearReward
from ferl.reward.online import (
    OnlineConfig,
    OnlineFERL,
    beta_hat,
    confidence,
    joint_confidence,
    warm_waypoints,
    deform,
    deformation_shape,
    ee_push,
    feature_missing,
    input_objective,
    jsonable,
    optimal_input,
    optimal_inputs,
    trajectory_features,
    update_weights,
    window,
)
from ferl.state import make_states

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


@dataclass(frozen=True)
class _Coordinate:
    """phi(s) = s[j]: one raw-state coordinate as a feature."""

    j: int

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return states[..., self.j]


def _joint_feature(j: int) -> _Coordinate:
    return _Coordinate(j)


def test_joint_confidence_needs_the_whole_push_explained_by_the_feature_set():
    """Bobu et al. 2020's joint form: one u* must reproduce every known feature's change at once.
    A push along joints 0 and 3 is explained by the set {phi_0, phi_3} (beta large) though each
    feature alone sees only part of it; a push along joint 5 changes neither (beta 0)."""
    q = np.tile(np.linspace(0, 1, 15)[:, None], (1, 7))
    feats = [_joint_feature(0), _joint_feature(3)]
    config = OnlineConfig(mu=0.1)
    both = np.array([2.0, 0, 0, 2.0, 0, 0, 0])
    joint, per = joint_confidence(q, 3, both, feats, OBJECTS, config)
    assert joint > 10 and np.all(per < 1.5)  # each alone: about half of the push
    np.testing.assert_allclose(per, confidence(q, 3, both, feats, OBJECTS, config), rtol=1e-6)
    other, _ = joint_confidence(q, 3, np.array([0, 0, 0, 0, 0, 3.0, 0]), feats, OBJECTS, config)
    assert other < 1e-3


def test_beta_hat_is_the_references_ratio_for_one_feature_and_dof_scaled_for_a_set():
    assert beta_hat(5.0, 1.0) == pytest.approx(1.0 / 4.0)  # ||u*||^2 / (||u_H||^2 - ||u*||^2)
    # a push about none of k features keeps k/7 of its square norm in their span on average: scaled,
    # such a push has the same beta for any k
    for k in (1, 2, 3):
        assert beta_hat(7.0, float(k), k) == pytest.approx(beta_hat(7.0, 1.0, 1))


def test_warm_waypoints_continue_the_old_plan_from_the_new_start():
    q = np.tile(np.linspace(0, 1, 41)[:, None], (1, 7))
    start = q[20] + 0.01
    w = warm_waypoints(q, start, 5)
    assert w.shape == (5, 7)
    np.testing.assert_array_equal(w[0], start)
    np.testing.assert_allclose(w[-1], q[-1])
    np.testing.assert_allclose(w[1:, 0], np.linspace(q[20, 0], 1.0, 5)[1:])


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
    phi = trajectory_features(q.double(), [_joint_feature(0), _Coordinate(94)], OBJECTS)
    assert phi.shape == (2, 2) and torch.allclose(phi[:, 1], torch.full((2,), -8.0, dtype=torch.float64))


def test_update_changes_only_the_feature_that_changed_most_and_stays_non_negative():
    theta = np.array([1.0, 1.0, 0.0])
    out = update_weights(theta, phi_h=np.array([5.0, 3.9, 2.0]), phi=np.array([5.1, 4.0, 4.0]), alpha=1.0)
    assert np.allclose(out, [1.0, 1.0, 2.0])  # feature 3 dropped most -> its cost weight rises
    out = update_weights(theta, phi_h=np.array([9.0, 4.0, 4.0]), phi=np.array([5.0, 4.0, 4.0]))
    assert np.allclose(out, [0.0, 1.0, 0.0])  # clipped at zero
    with pytest.raises(ValueError, match="theta"):
        update_weights(theta, np.zeros(2), np.zeros(2))


# ---------------------------------------------------------------------------------------------
# u* (Eq. 12's optimisation): exact gradients and the right minimiser


def test_input_objective_gradient_matches_finite_differences():
    q = _plan((0.0, 10.0))
    u = torch.tensor(ee_push(q[20], np.array([12.0, -5.0, 3.0])), requires_grad=True)
    feature = GroundTruthFeature("coffee")
    qt = torch.as_tensor(q)
    f = input_objective(u, qt, 20, 1.5, feature, OBJECTS, OnlineConfig())
    (g,) = torch.autograd.grad(f, u)
    eps = 1e-6
    fd = []
    for j in range(7):
        e = torch.zeros(7, dtype=torch.float64)
        e[j] = eps
        hi = input_objective(u.detach() + e, qt, 20, 1.5, feature, OBJECTS, OnlineConfig())
        lo = input_objective(u.detach() - e, qt, 20, 1.5, feature, OBJECTS, OnlineConfig())
        fd.append(float(hi - lo) / (2 * eps))
    assert np.allclose(g.numpy(), fd, rtol=1e-5, atol=1e-6)


def test_optimal_input_is_the_closed_form_minimiser_for_a_linear_feature():
    # phi = angle of joint 2: Phi over the window is linear in u, Phi(u) = Phi_0 + g.u with
    # g = mu * sum(h) * e_2, so u* = penalty d g / (1 + penalty |g|^2) exactly
    q = np.tile(np.linspace(0, 1, 15)[:, None], (1, 7))
    cfg = OnlineConfig(mu=0.01, penalty=500.0)
    k = 4
    start, stop = window(k, len(q), cfg.n)
    phi0 = q[start:stop, 2].sum()
    target = phi0 + 0.2
    g = np.zeros(7)
    g[2] = cfg.mu * deformation_shape(cfg.n).sum()
    expected = cfg.penalty * (target - phi0) * g / (1 + cfg.penalty * g @ g)
    u = optimal_input(q, k, target, _joint_feature(2), OBJECTS, cfg, init=np.full(7, 3.0))
    assert np.allclose(u, expected, atol=1e-6)
    # batched over features: each problem is solved on its own
    both = optimal_inputs(q, k, np.array([target, q[start:stop, 5].sum()]), [_joint_feature(2), _joint_feature(5)],
                          OBJECTS, cfg, init=np.full(7, 3.0))
    assert np.allclose(both[0], expected, atol=1e-6) and np.allclose(both[1], 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Confidence of realistic pushes (the calibration of OnlineConfig)

# a start/goal pair of the Laptop Missing task: knowing only table (10) and coffee (0), the robot
# passes 10 cm from the laptop; the true optimum (laptop weight 10) keeps 22 cm away
START = np.array([0.7992, 1.9935, 1.2293, 5.365, 3.7598, 3.0814, 0.1693])
GOAL = np.array([5.0588, 1.678, 0.5837, 1.191, 1.8408, 4.8369, 3.0987])
PLANNER = PlannerConfig(n_inits=1)
TABLE, COFFEE = GroundTruthFeature("table"), GroundTruthFeature("coffee")


def _plan(weights) -> np.ndarray:
    cost = LinearReward((COFFEE, TABLE), np.asarray(weights, dtype=float)).cost
    return plan(START, GOAL, cost, OBJECTS, PLANNER).q[0]


def _laptop_push(q: np.ndarray) -> tuple[int, np.ndarray]:
    """(waypoint, unit xy direction away from the laptop) two waypoints before the laptop peak."""
    states = make_states(q, OBJECTS)
    k = int(np.argmax(ground_truth("laptop", states, normalised=True))) - 2
    away = np.r_[states[k + 2, 88:90] - OBJECTS[3:5], 0.0]
    return k, away / np.linalg.norm(away)


@pytest.mark.parametrize("newtons", [10.0, 25.0, 40.0])
def test_a_push_away_from_the_laptop_is_explained_by_no_known_feature(newtons):
    q = _plan((0.0, 10.0))
    k, away = _laptop_push(q)
    beta = confidence(q, k, ee_push(q[k], newtons * away), [TABLE, COFFEE], OBJECTS)
    assert beta.max() < OnlineConfig().epsilon
    assert feature_missing(beta, OnlineConfig().epsilon)


@pytest.mark.parametrize("newtons", [10.0, 25.0, 40.0])
def test_a_push_towards_the_table_is_explained_by_the_table_feature(newtons):
    q = _plan((0.0, 0.0))  # a robot that does not yet care about the table
    k, _ = _laptop_push(q)
    beta = confidence(q, k, ee_push(q[k], np.array([0.0, 0.0, -newtons])), [TABLE, COFFEE], OBJECTS)
    assert beta[0] > OnlineConfig().epsilon and beta[0] > beta[1]
    assert not feature_missing(beta, OnlineConfig().epsilon)


def test_ee_push_is_the_jacobian_transpose_of_the_force():
    q = _plan((0.0, 10.0))[12]
    f = np.array([3.0, -20.0, 7.0])
    eps = 1e-6
    jac = np.stack([(make_states(q + eps * np.eye(7)[j], OBJECTS)[88:91] - make_states(q - eps * np.eye(7)[j], OBJECTS)[88:91])
                    / (2 * eps) for j in range(7)], axis=1)
    assert np.allclose(ee_push(q, f), jac.T @ f, atol=1e-6)
    with pytest.raises(ValueError, match="force"):
        ee_push(q, np.zeros(2))


# ---------------------------------------------------------------------------------------------
# Alg. 3: the driver


def _laptop_teacher(calls: list[int]):
    """Learns a laptop feature from oracle traces (a fast, tiny setting)."""
    from ferl.experiments.online import oracle_traces

    def learn():
        calls.append(1)
        traces = oracle_traces("laptop", 10, seed=0, pool_size=3000)
        return ("laptop", learn_feature(traces, "laptop", TrainConfig(space="6d-laptop", epochs=20), seed=0))

    return learn


def _min_laptop_distance(q: np.ndarray) -> float:
    ee = make_states(q, OBJECTS)[:, 88:90]
    return float(np.linalg.norm(ee - OBJECTS[3:5], axis=1).min())


@pytest.mark.slow
def test_alg3_learns_the_missing_laptop_feature_and_the_new_plan_keeps_away_from_the_laptop():
    calls: list[int] = []
    driver = OnlineFERL([("coffee", COFFEE), ("table", TABLE)], [0.0, 10.0], OBJECTS, START, GOAL,
                        planner=PLANNER, learn_missing=_laptop_teacher(calls))
    q = driver.plan()
    k, away = _laptop_push(q)
    indices = k + (np.arange(50) / 100 / PLANNER.dt).astype(int)  # 0.5 s at 100 Hz while the robot moves on
    u_h = np.stack([ee_push(q[i], 25.0 * away) for i in indices])
    decision = driver.correct(q, indices, u_h)
    assert decision.missing and decision.names == ("coffee", "table") and calls == [1]
    assert driver.names == ("coffee", "table", "laptop")
    assert driver.weights[:2].tolist() == [0.0, 10.0] and driver.weights[2] > 0  # the new feature was updated
    assert _min_laptop_distance(driver.trajectory) > _min_laptop_distance(q) + 0.1
    events = [h["event"] for h in driver.history]
    assert events == ["plan", "correction", "feature_added", "update", "plan"]
    assert driver.history[3]["feature"] == "laptop" and driver.history[3]["samples_per_feature"].tolist() == [0, 0, 50]
    json.dumps(jsonable(driver.history))  # loggable
    assert driver.reward.names == ("coffee", "table", "laptop")


def test_a_push_explained_by_a_known_feature_updates_it_without_learning():
    calls: list[int] = []
    driver = OnlineFERL([("coffee", COFFEE), ("table", TABLE)], [0.0, 0.0], OBJECTS, START, GOAL,
                        planner=PLANNER, learn_missing=_laptop_teacher(calls))
    q = driver.plan()
    k, _ = _laptop_push(q)
    decision = driver.correct(q, k, ee_push(q[k], np.array([0.0, 0.0, -25.0])))
    assert not decision.missing and decision.best == "table" and calls == []
    assert driver.names == ("coffee", "table") and driver.weights[1] > 0 and driver.weights[0] == 0.0
    # the robot now keeps lower
    assert make_states(driver.trajectory, OBJECTS)[:, 90].mean() < make_states(q, OBJECTS)[:, 90].mean()


def test_driver_steps_and_bad_calls():
    driver = OnlineFERL([("table", TABLE)], [1.0], OBJECTS, START, GOAL, planner=PLANNER)
    with pytest.raises(ValueError, match="no correction"):
        driver.apply_correction()
    with pytest.raises(ValueError, match="continues a push"):
        driver.observe_correction(np.zeros((41, 7)), 3, np.ones(7), estimate=False)
    q = np.linspace(START, GOAL, 41)
    with pytest.raises(ValueError, match="index"):
        driver.observe_correction(q, 39, np.ones(7))  # no waypoint left to deform before the goal
    with pytest.raises(ValueError, match="u_h"):
        driver.observe_correction(q, 3, np.ones((4, 6)))
    d = driver.observe_correction(q, 3, np.ones(7))
    assert d.names == ("table",) and d.confidence.shape == (1,)
    assert driver.observe_correction(q, [4, 4], np.ones((2, 7)), estimate=False) is None  # continues the push
    driver.add_feature("coffee", COFFEE)
    with pytest.raises(ValueError, match="already known"):
        driver.add_feature("coffee", COFFEE)
    w = driver.apply_correction()
    assert w.shape == (2,) and w[0] == 1.0  # the push continued after coffee was learned: coffee is updated
    with pytest.raises(ValueError, match="weights"):
        OnlineFERL([("table", TABLE)], [-1.0], OBJECTS, START, GOAL)
    with pytest.raises(ValueError, match="features"):
        OnlineFERL([TABLE], [1.0], OBJECTS, START, GOAL)
    with pytest.raises(ValueError, match="OnlineConfig.mu"):
        OnlineConfig(mu=0.0)
