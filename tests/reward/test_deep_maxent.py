"""Deep MaxEnt IRL baseline (App. C.4) and the shallow random-feature baseline (App. D.2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ferl.metrics import normalised_trajectory_rewards, reward_accuracy, sample_trajectories, test_probability
from ferl.planning import PlannerConfig
from ferl.reward.deep_maxent import (
    DeepMaxEntConfig,
    DeepMaxEntProblem,
    RewardNet,
    deep_maxent,
    deep_maxent_many,
    new_reward,
)
from ferl.reward.demos import simulated_demos
from ferl.reward.linear import GroundTruthFeature, InvalidReward, LinearReward
from ferl.reward.maxent import MaxEntConfig, offline_ferl_many
from ferl.reward.shallow import random_features, shallow_problem
from ferl.world.sampling import test_states
from ferl.world.scene import DEFAULT_SCENE

FAST = PlannerConfig(n_inits=1, iterations=25, dtype="float32")


@pytest.fixture(scope="module")
def task():
    gt = LinearReward.ground_truth(("table",), (10.0,))
    demos = simulated_demos(gt, 4, seed=3, config=FAST)
    samples = sample_trajectories(demos.starts, demos.goals, DEFAULT_SCENE.objects, 6, FAST, seed=0)
    return gt, demos, samples, test_states(3000, seed=2)


def log_likelihood(cost, demos, samples, states) -> float:
    r_opt = normalised_trajectory_rewards(cost, demos.states, states)
    r_samples = normalised_trajectory_rewards(cost, samples, states)
    return test_probability(r_opt, r_samples).mean_log


@pytest.mark.slow
def test_deep_maxent_improves_the_likelihood_of_its_demonstrations(task):
    gt, demos, samples, states = task
    config = DeepMaxEntConfig(iterations=8, planner=FAST)
    before = new_reward(DeepMaxEntProblem(demos.states, seed=0), config)
    result = deep_maxent(demos.states, config, seed=0)
    ll_before = log_likelihood(before.predict_cost, demos, samples, states)
    ll_after = log_likelihood(result.reward.predict_cost, demos, samples, states)
    assert ll_after > ll_before + 0.1, (ll_before, ll_after)
    assert reward_accuracy(result.reward.predict_cost(states), gt.predict_cost(states)) < \
        reward_accuracy(before.predict_cost(states), gt.predict_cost(states))
    assert result.losses.shape == (8,)
    assert result.reward.info["learner"] == "deep_maxent"


def test_reward_net_shapes_and_known_features():
    net = RewardNet(27, (128, 128), n_known=2).init_weights(0)
    assert [tuple(l.weight.shape) for l in net.layers] == [(128, 27), (128, 128), (1, 128)]
    c = net(torch.zeros(5, 3, 27), torch.ones(5, 3, 2))
    assert c.shape == (5, 3) and torch.all(c > 0)
    with pytest.raises(InvalidReward, match="known features"):
        net(torch.zeros(2, 27))


def test_lockstep_deep_runs_with_known_features(task):
    _, demos, _, _ = task
    problems = [DeepMaxEntProblem(demos.states[:2], seed=0, known=(GroundTruthFeature("table"),)),
                DeepMaxEntProblem(demos.states[2:], seed=1)]
    res = deep_maxent_many(problems, DeepMaxEntConfig(iterations=1, planner=PlannerConfig(n_inits=1, iterations=5)))
    assert res[0].reward.net.n_known == 1 and res[1].reward.net.n_known == 0
    assert np.isfinite(res[0].reward.predict_cost(demos.states[0])).all()


def test_bad_deep_configs_are_rejected():
    with pytest.raises(InvalidReward, match="DeepMaxEntConfig.lr"):
        DeepMaxEntConfig(lr=0.0)
    with pytest.raises(KeyError, match="unknown subspace"):
        DeepMaxEntConfig(space="12d")
    with pytest.raises(InvalidReward, match="seed"):
        DeepMaxEntProblem(np.zeros((1, 3, 97)), seed=-1)


def test_random_features_are_frozen_normalised_and_seeded(task):
    _, demos, _, states = task
    a = random_features(3, 7, demos.states)
    b = random_features(3, 7, demos.states)
    assert len(a) == 3 and all(f.net.hidden == (256, 256) for f in a)
    for fa, fb in zip(a, b):
        v = fa.predict(demos.states.reshape(-1, 97))
        assert v.min() == pytest.approx(0.0, abs=1e-6) and v.max() == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_array_equal(v, fb.predict(demos.states.reshape(-1, 97)))
    assert not np.allclose(a[0].predict(states), a[1].predict(states))


def test_shallow_maxent_learns_weights_over_random_features(task):
    _, demos, _, _ = task
    res = offline_ferl_many([shallow_problem(demos.states, 2, seed=0)],
                            MaxEntConfig(iterations=2, planner=PlannerConfig(n_inits=1, iterations=10)))
    assert res[0].reward.weights.shape == (2,)
    assert not np.allclose(res[0].weights[0], res[0].weights[-1])


@pytest.mark.parametrize("n_known", [0, 2])
def test_stacked_reward_networks_equal_each_network(task, n_known):
    """Many runs' networks evaluated together give each run's own costs and gradients, also with
    known features (the online experiment's ME-IRL: coffee and the known feature)."""
    from ferl.reward.deep_maxent import DeepReward, StackedDeepCost

    _, demos, _, _ = task
    known = (GroundTruthFeature("coffee"), GroundTruthFeature("table"))[:n_known]
    rewards = []
    for i in range(3):
        net = RewardNet(27, n_known=n_known).init_weights(i)
        if n_known:
            with torch.no_grad():
                net.combine.bias.fill_(0.1 * i)
        rewards.append(DeepReward(net, known=tuple(GroundTruthFeature(f.name) for f in known)))
    assert StackedDeepCost.possible(rewards)
    s, g = demos.starts, demos.goals
    stacked = StackedDeepCost(rewards, [s[:1], s[1:3], s[3:]], [g[:1], g[1:3], g[3:]])
    traj = torch.as_tensor(demos.states[[3, 1, 0, 2]]).requires_grad_(True)
    owner = [2, 1, 0, 1]
    c = stacked(traj)
    expected = torch.stack([rewards[o].cost(traj[i]) for i, o in enumerate(owner)])
    torch.testing.assert_close(c, expected, rtol=1e-5, atol=1e-6)
    (g1,) = torch.autograd.grad(c.sum(), traj)
    (g2,) = torch.autograd.grad(expected.sum(), traj)
    torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-6)
    other = DeepReward(RewardNet(27, n_known=1).init_weights(0), known=(GroundTruthFeature("laptop"),))
    assert not StackedDeepCost.possible(rewards + [other])


def test_lockstep_runs_sharing_demonstrations_equal_separate_runs(task):
    # two runs on the same start/goal pairs (different seeds, so different rewards) need separate
    # planner calls: one call would plan both under one run's reward
    _, demos, _, _ = task
    config = DeepMaxEntConfig(iterations=2, planner=PlannerConfig(n_inits=1, iterations=5))
    problems = [DeepMaxEntProblem(demos.states[:2], seed=0), DeepMaxEntProblem(demos.states[:2], seed=1),
                DeepMaxEntProblem(demos.states[2:], seed=2)]
    together = deep_maxent_many(problems, config)
    for p, r in zip(problems, together):
        alone = deep_maxent_many([p], config)[0]
        np.testing.assert_allclose(r.losses, alone.losses, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("n_known,counts", [(0, "states"), (1, "path")])
def test_lockstep_adam_steps_equal_one_run_and_pair_at_a_time(task, n_known, counts):
    """``lockstep_updates``: the runs' per-pair Adam steps taken together on stacked weights give each
    run the weights of torch.optim.Adam stepping through its pairs alone (up to float32 rounding),
    for runs of different numbers of pairs."""
    import dataclasses

    _, demos, _, _ = task
    known = (GroundTruthFeature("table"),)[:n_known]
    problems = [DeepMaxEntProblem(demos.states[:1], seed=0, known=known),
                DeepMaxEntProblem(demos.states[1:4], seed=1, known=known),
                DeepMaxEntProblem(demos.states[1:3], seed=2, known=known)]
    config = DeepMaxEntConfig(iterations=1, counts=counts, planner=PlannerConfig(n_inits=1, iterations=5))
    assert config.lockstep_updates
    together = deep_maxent_many(problems, config)
    alone = deep_maxent_many(problems, dataclasses.replace(config, lockstep_updates=False))
    for a, b in zip(together, alone):
        np.testing.assert_allclose(a.losses, b.losses, rtol=1e-5, atol=1e-7)
        for pa, pb in zip(a.reward.net.parameters(), b.reward.net.parameters()):
            torch.testing.assert_close(pa, pb, rtol=0, atol=1e-5)
    start = new_reward(problems[1], config).net  # the steps moved the weights
    assert not torch.allclose(together[1].reward.net.layers[0].weight, start.layers[0].weight)
