"""The metrics of Sec. 6.1.1 on constructed cases: Reward Accuracy, Behavior Accuracy, Test Probability."""

from __future__ import annotations

import numpy as np
import pytest

from ferl.metrics import (
    BETA_MAX,
    behavior_accuracy,
    behavior_ratios,
    boltzmann_log_prob,
    fit_beta,
    normalise01,
    normalised_trajectory_rewards,
    reward_accuracy,
    test_probability,
)
from ferl.planning import PlannerConfig
from ferl.reward.demos import sample_start_goal
from ferl.reward.linear import LinearReward
from ferl.world.sampling import test_states
from ferl.world.scene import DEFAULT_SCENE


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    return test_states(2000, seed=1)


def test_perfect_reward_has_zero_mse_even_after_an_affine_change(states):
    gt = LinearReward.ground_truth(("table", "laptop"), (10.0, 10.0))
    c = gt.predict_cost(states)
    assert reward_accuracy(c, c) == 0.0
    assert reward_accuracy(3.0 * c - 7.0, c) == pytest.approx(0.0, abs=1e-24)


def test_reward_accuracy_of_a_constructed_case():
    gt = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    model = np.array([0.0, 4.0, 2.0, 3.0, 1.0])  # normalised: [0, 1, .5, .75, .25] vs [0, .25, .5, .75, 1]
    assert reward_accuracy(model, gt) == pytest.approx((0.75**2 + 0.75**2) / 5)
    assert reward_accuracy(np.ones(5), gt) == pytest.approx(np.mean(normalise01(gt) ** 2))  # a constant maps to 0
    assert reward_accuracy(-gt, gt) == pytest.approx(np.mean((1 - 2 * normalise01(gt)) ** 2))  # sign matters


def test_behavior_ratio_of_the_ground_truth_is_one():
    gt = LinearReward.ground_truth(("table", "laptop"), (10.0, 10.0))
    s, g = sample_start_goal(3, 2)
    cfg = PlannerConfig(n_inits=1, iterations=20)
    result = behavior_accuracy(gt.cost, gt.cost, s, g, DEFAULT_SCENE.objects, cfg)
    np.testing.assert_allclose(result.ratios, 1.0, rtol=1e-9)
    worse = behavior_accuracy(LinearReward.ground_truth(("table",), (-10.0,)).cost, gt.cost, s, g,
                              DEFAULT_SCENE.objects, cfg)
    assert np.all(worse.ratios > 1.0) and worse.mean > 1.2


def test_behavior_ratios_of_constructed_costs():
    np.testing.assert_allclose(behavior_ratios([2.0, 3.0], [2.0, 1.5]), [1.0, 2.0])
    with pytest.raises(ValueError, match="must be positive"):
        behavior_ratios([1.0], [0.0])
    with pytest.raises(ValueError, match="one per pair"):
        behavior_ratios([1.0, 2.0], [1.0])


def test_boltzmann_probability_over_the_optimum_and_its_samples():
    r_opt = np.array([0.0, -1.0])
    r_samples = np.array([[0.0, 0.0, 0.0], [-1.0, -1.0, -1.0]])
    np.testing.assert_allclose(np.exp(boltzmann_log_prob(r_opt, r_samples, 2.0)), [0.25, 0.25])
    lp = boltzmann_log_prob(np.array([0.0]), np.array([[-1.0, -2.0]]), 1.0)
    np.testing.assert_allclose(lp, -np.log(1 + np.exp(-1) + np.exp(-2)))


def test_ml_beta_maximises_the_likelihood():
    rng = np.random.default_rng(0)
    r_samples = -rng.random((20, 30)) * 10
    r_opt = r_samples.mean(1) + rng.normal(0, 2, 20) + 1.0
    beta = fit_beta(r_opt, r_samples)
    grid = np.linspace(0, 5, 2001)
    ll = [boltzmann_log_prob(r_opt, r_samples, b).sum() for b in grid]
    assert 0 < beta < 5
    assert boltzmann_log_prob(r_opt, r_samples, beta).sum() >= max(ll) - 1e-9
    assert abs(beta - grid[int(np.argmax(ll))]) < 5 / 2000


def test_a_model_ranking_every_optimum_first_gets_probability_near_one():
    r_samples = -np.ones((5, 10)) * np.arange(1, 11)
    tp = test_probability(np.zeros(5), r_samples)
    assert tp.beta == BETA_MAX and tp.mean > 0.999
    indifferent = test_probability(-np.ones(5), -np.ones((5, 10)))
    assert indifferent.beta == 0.0
    np.testing.assert_allclose(indifferent.probs, 1 / 11)


def test_normalised_trajectory_rewards_use_the_test_state_range(states):
    gt = LinearReward.ground_truth(("table",), (1.0,))
    traj = states[:40].reshape(2, 20, 97)
    r = normalised_trajectory_rewards(gt.predict_cost, traj, states)
    c = gt.predict_cost(states)
    expected = -((gt.predict_cost(traj.reshape(-1, 97)) - c.min()) / (c.max() - c.min())).reshape(2, 20).sum(1)
    np.testing.assert_allclose(r, expected)
    scaled = normalised_trajectory_rewards(lambda s: 5 * gt.predict_cost(s) + 2, traj, states)
    np.testing.assert_allclose(scaled, r)  # invariant to affine changes of the reward


def test_bad_metric_inputs_are_rejected():
    with pytest.raises(ValueError, match="one per test state"):
        reward_accuracy(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        reward_accuracy(np.array([np.nan, 1.0]), np.zeros(2))
    with pytest.raises(ValueError, match=r"r_samples: expected shape \(2, S >= 1\)"):
        test_probability(np.zeros(2), np.zeros((3, 4)))
