"""Sample-based MaxEnt IRL (Eq. 7-9) and offline FERL (Alg. 2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ferl.planning import PlannerConfig, plan
from ferl.reward.demos import resample, sample_start_goal, simulated_demos
from ferl.reward.linear import InvalidReward, LinearReward
from ferl.reward.maxent import (
    MaxEntConfig,
    MaxEntProblem,
    ProblemIndex,
    RowLinearCost,
    SegmentedCost,
    WarmPlanner,
    maxent_gradient,
    offline_ferl,
    offline_ferl_many,
    planner_calls,
    sferl_update,
    trajectory_counts,
)
from ferl.trajectory import Trajectory
from ferl.world.scene import DEFAULT_SCENE

FAST = PlannerConfig(n_inits=1, iterations=30, dtype="float32")


def test_eq8_on_a_hand_made_case():
    demo = np.array([[1.0, 2.0], [3.0, 4.0]])
    samples = np.array([[0.0, 0.0], [2.0, 2.0], [1.0, 0.0]])
    np.testing.assert_allclose(maxent_gradient(demo, samples), [2.0 - 1.0, 3.0 - 2.0 / 3.0])


def test_eq8_is_the_gradient_of_the_sample_based_likelihood():
    """Eq. 8 = -(1/|D*|) dL/dtheta of the importance-sampled log-likelihood with q ~ exp(R_theta0), at theta0.

    R_theta(tau) = -theta^T Phi(tau) (cost weights), L = sum_D* R - |D*| log mean_D' exp(R) / q.
    """
    rng = np.random.default_rng(0)
    phi_demo = torch.as_tensor(rng.random((3, 4)))
    phi_samples = torch.as_tensor(rng.random((7, 4)) * 2)
    theta0 = torch.as_tensor(rng.random(4))
    theta = theta0.clone().requires_grad_(True)
    log_q = -(phi_samples @ theta0)  # q(tau) proportional to exp(R_theta0(tau))
    r_demo, r_samples = -(phi_demo @ theta), -(phi_samples @ theta)
    loglik = r_demo.sum() - len(phi_demo) * torch.logsumexp(r_samples - log_q - np.log(len(phi_samples)), 0)
    (grad,) = torch.autograd.grad(loglik, theta)
    np.testing.assert_allclose(maxent_gradient(phi_demo.numpy(), phi_samples.numpy()),
                               -grad.numpy() / len(phi_demo), rtol=1e-10)


def test_eq9_steps_against_the_gradient():
    np.testing.assert_allclose(sferl_update([1.0, 1.0], [0.5, -2.0], lr=1.0), [0.5, 3.0])


def test_feature_counts_sum_each_feature_over_the_states():
    gt = LinearReward.ground_truth(("table", "coffee"), (1.0, 1.0))
    s, g = sample_start_goal(3, 0)
    traj = plan(s, g, gt.cost, DEFAULT_SCENE.objects, PlannerConfig(iterations=0, n_inits=1)).states
    counts = trajectory_counts(gt.features, traj)
    np.testing.assert_allclose(counts[:, 0], ((traj[..., 90] + 0.1016) / 0.98).sum(1), rtol=1e-9)
    path = trajectory_counts(gt.features, traj, counts="path")
    assert path.shape == (3, 2) and np.all(path >= 0)


@pytest.mark.slow
def test_offline_ferl_recovers_the_weight_direction():
    """Demos optimal under (table 10, coffee 10): the learned weights point within 10 degrees of it."""
    gt = LinearReward.ground_truth(("table", "coffee"), (10.0, 10.0))
    demos = simulated_demos(gt, 4, seed=1, config=FAST)
    result = offline_ferl(gt.features, demos.states, MaxEntConfig(iterations=12, planner=FAST), seed=0)
    w = result.reward.weights
    angle = np.degrees(np.arccos(w @ gt.weights / np.linalg.norm(w) / np.linalg.norm(gt.weights)))
    start = result.weights[0]
    start_angle = np.degrees(np.arccos(start @ gt.weights / np.linalg.norm(start) / np.linalg.norm(gt.weights)))
    assert angle < 10.0, (w, angle)
    assert np.linalg.norm(w) > 3 * np.linalg.norm(start)  # it moved: not the initial guess
    assert start_angle > angle
    assert result.gradients.shape == (12, 2) and result.sample_counts.shape == (12, 4, 2)
    assert result.reward.info["learner"] == "offline_ferl"


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.slow
def test_lockstep_runs_equal_separate_runs(dtype):
    """Runs planned together in one call learn exactly what each learns alone (the planner mixes no
    problems; see test_planner.test_batched_equals_unbatched)."""
    gt = LinearReward.ground_truth(("table",), (5.0,))
    cfg = MaxEntConfig(iterations=3, planner=PlannerConfig(n_inits=1, iterations=15, dtype=dtype))
    d1 = simulated_demos(gt, 2, seed=2, config=cfg.planner).states
    d2 = simulated_demos(gt, 3, seed=3, config=cfg.planner).states
    together = offline_ferl_many([MaxEntProblem(gt.features, d1, 0), MaxEntProblem(gt.features, d2, 1)], cfg)
    alone = [offline_ferl(gt.features, d1, cfg, 0), offline_ferl(gt.features, d2, cfg, 1)]
    for a, b in zip(together, alone):
        np.testing.assert_array_equal(a.weights, b.weights)
    # the same demonstrations in two runs (other seeds): separate planner calls, same as alone
    shared = offline_ferl_many([MaxEntProblem(gt.features, d1, 0), MaxEntProblem(gt.features, d1, 5)], cfg)
    np.testing.assert_array_equal(shared[1].weights, offline_ferl(gt.features, d1, cfg, 5).weights)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_segmented_cost_routes_every_problem_to_its_own_cost(dtype):
    s, g = sample_start_goal(4, 5)
    cheap = LinearReward.ground_truth(("table",), (0.0,))
    dear = LinearReward.ground_truth(("table",), (20.0,))
    cfg = PlannerConfig(n_inits=2, iterations=20, dtype=dtype)
    both = plan(s, g, SegmentedCost.of([cheap.cost, dear.cost], [s[:2], s[2:]], [g[:2], g[2:]]),
                DEFAULT_SCENE.objects, cfg)
    a = plan(s[:2], g[:2], cheap.cost, DEFAULT_SCENE.objects, cfg)
    b = plan(s[2:], g[2:], dear.cost, DEFAULT_SCENE.objects, cfg)
    np.testing.assert_array_equal(both.q, np.concatenate([a.q, b.q]))
    rows = RowLinearCost(dear.features, np.array([[0.0], [0.0], [20.0], [20.0]]), s, g)
    c = plan(s, g, rows, DEFAULT_SCENE.objects, cfg)
    np.testing.assert_array_equal(c.q, both.q)


def test_problem_index_rejects_foreign_trajectories_and_clashing_problems():
    s, g = sample_start_goal(2, 6)
    index = ProblemIndex(s, g)
    states = plan(s, g, LinearReward.ground_truth(("table",), (1.0,)).cost, DEFAULT_SCENE.objects,
                  PlannerConfig(iterations=0, n_inits=1)).states
    np.testing.assert_array_equal(index.lookup(torch.as_tensor(states[::-1].copy())), [1, 0])
    with pytest.raises(InvalidReward, match="none of the problems"):
        index.lookup(torch.as_tensor(states[:, ::-1].copy()))
    c = LinearReward.ground_truth(("table",), (1.0,)).cost
    with pytest.raises(InvalidReward, match="same start and goal as a problem of another group"):
        SegmentedCost.of([c, c], [s[:1], s[:1]], [g[:1], g[:1]])


def test_bad_demonstrations_are_rejected():
    gt = LinearReward.ground_truth(("table",), (1.0,))
    with pytest.raises(InvalidReward, match="expected at least one demonstration"):
        offline_ferl(gt.features, [])
    with pytest.raises(InvalidReward, match=r"expected \(n >= 1, T >= 2, 97\)"):
        offline_ferl(gt.features, np.zeros((2, 5, 7)))
    q = np.zeros((5, 7)) + np.pi
    uneven = [Trajectory.from_angles(q, DEFAULT_SCENE.objects), Trajectory.from_angles(q[:4], DEFAULT_SCENE.objects)]
    with pytest.raises(InvalidReward, match="equal numbers of states"):
        offline_ferl(gt.features, uneven)
    with pytest.raises(InvalidReward, match="MaxEntConfig.lr"):
        MaxEntConfig(lr=0.0)


def test_resampled_demonstration_keeps_its_ends_and_gets_41_states():
    q = np.linspace([3.0, 2.0, 3.0, 2.0, 3.0, 3.0, 2.0], [3.5, 2.5, 3.2, 2.2, 3.1, 3.3, 2.4], 17)
    t = resample(Trajectory.from_angles(q, DEFAULT_SCENE.objects), 41)
    assert t.states.shape == (41, 97)
    np.testing.assert_allclose(t.q[[0, -1]], q[[0, -1]])
    np.testing.assert_allclose(t.timestamps[[0, -1]], [0.0, 20.0])


@pytest.mark.parametrize("spaces", [("27d",) * 3, ("rel-objects",) * 3, ("27d", "rel-objects", "9d")])
def test_stacked_cost_of_many_learned_rewards_equals_each_reward(spaces):
    """Many runs' rewards over learned features evaluated together give each run's own costs and
    gradients, also when each run's feature has its own input space (as cross-validation picks them)."""
    from ferl.features.traces import FeatureTrace
    from ferl.features.training import TrainConfig, learn_feature
    from ferl.reward.linear import GroundTruthFeature
    from ferl.reward.maxent import StackedLinearCost
    from ferl.state import make_states
    from ferl.world.sampling import sample_realistic_configs

    states = make_states(sample_realistic_configs(60, 8), DEFAULT_SCENE.objects)
    order = np.argsort(-states[:, 90])
    rewards = []
    for seed in range(3):
        traces = [FeatureTrace(states[order[i::3][:15]], feature="table", name=f"t{i}") for i in range(2)]
        lf = learn_feature(traces, "table", TrainConfig(epochs=1 + seed, space=spaces[seed]), seed=seed)
        rewards.append(LinearReward((lf, GroundTruthFeature("coffee")), np.array([1.0 + seed, 2.0])))
    s, g = sample_start_goal(5, 9)
    groups = ([s[:2], s[2:3], s[3:]], [g[:2], g[2:3], g[3:]])
    stacked = StackedLinearCost.build(rewards, *groups)
    assert stacked is not None
    traj = torch.as_tensor(plan(s, g, rewards[0].cost, DEFAULT_SCENE.objects, PlannerConfig(iterations=0, n_inits=1)).states)
    traj = traj[[4, 0, 3, 1, 2]].clone().requires_grad_(True)  # any order, as the planner may ask
    owner = [2, 0, 2, 0, 1]
    c = stacked(traj)
    expected = torch.stack([rewards[o].cost(traj[i]) for i, o in enumerate(owner)])
    torch.testing.assert_close(c, expected, rtol=1e-5, atol=1e-6)
    (g1,) = torch.autograd.grad(c.sum(), traj)
    (g2,) = torch.autograd.grad(expected.sum(), traj)
    torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-6)


def test_published_demonstrations_load_resampled_to_the_planner_grid(dataset_dir):
    from ferl.reward.demos import load_demos

    demos = load_demos(dataset_dir / "demos_tablelaptop_case1.p")
    assert len(demos) == 20 and all(d.states.shape == (41, 97) for d in demos)
    np.testing.assert_allclose(demos[0].states[0, 91:97], DEFAULT_SCENE.objects)
    gt = LinearReward.ground_truth(("table", "laptop"), (10.0, 10.0))
    counts = trajectory_counts(gt.features, np.stack([d.states for d in demos]))
    assert counts.shape == (20, 2) and np.all(np.isfinite(counts))


def test_noisy_expert_demonstrations_differ_from_optimal_ones():
    gt = LinearReward.ground_truth(("table", "coffee"), (10.0, 10.0))
    cfg = PlannerConfig(n_inits=1, iterations=15)
    clean = simulated_demos(gt, 3, seed=4, config=cfg)
    noisy = simulated_demos(gt, 3, seed=4, config=cfg, noise=0.5)
    np.testing.assert_array_equal(clean.starts, noisy.starts)
    assert not np.allclose(noisy.weights, 10.0) and np.allclose(clean.weights, 10.0)
    assert np.abs(clean.states - noisy.states).max() > 1e-3


def test_optional_clipping_and_averaging_of_the_weights():
    gt = LinearReward.ground_truth(("table",), (10.0,))
    cfg = PlannerConfig(n_inits=1, iterations=10)
    demos = simulated_demos(gt, 2, seed=5, config=cfg).states
    anti = LinearReward.ground_truth(("table",), (-5.0,))  # demonstrations that seek height push theta < 0
    high = simulated_demos(anti, 2, seed=5, config=cfg).states
    clipped = offline_ferl(gt.features, high, MaxEntConfig(iterations=3, planner=cfg, min_weight=0.0), seed=0)
    assert np.all(clipped.weights >= 0.0) and clipped.reward.weights[0] == 0.0
    avg = offline_ferl(gt.features, demos, MaxEntConfig(iterations=4, planner=cfg, average_last=2), seed=0)
    np.testing.assert_allclose(avg.reward.weights, avg.weights[-2:].mean(0))
    with pytest.raises(InvalidReward, match="average_last"):
        MaxEntConfig(iterations=3, average_last=5)


def test_runs_sharing_a_start_and_goal_are_planned_in_separate_calls():
    a, b = np.zeros((2, 7)), np.ones((2, 7))
    c = np.full((1, 7), 2.0)
    # runs 0 and 1 share both pairs, run 2 shares none
    assert planner_calls([a, a, c], [b, b, c]) == [[0, 2], [1]]
    assert planner_calls([a, c], [b, c]) == [[0, 1]]


def test_warm_planner_plans_cold_first_then_from_the_previous_plan():
    """The IRL loops' planner: call 0 is the cold plan; later calls start (also) from the call's last
    plan with ``warm_iterations`` iterations, so under the same reward they are never worse."""
    from dataclasses import replace

    gt = LinearReward.ground_truth(("table", "coffee"), (10.0, 5.0))
    s, g = sample_start_goal(3, 4)
    cfg = PlannerConfig(n_inits=1, iterations=20, dtype="float64")
    planner = WarmPlanner(cfg, 6)
    objs = [np.tile(DEFAULT_SCENE.objects, (1, 1)), np.tile(DEFAULT_SCENE.objects, (2, 1))]
    first, sizes = planner(0, gt.cost, [s[:1], s[1:]], [g[:1], g[1:]], objs)
    assert sizes == [1, 2]
    np.testing.assert_array_equal(first.q, plan(s, g, gt.cost, DEFAULT_SCENE.objects, cfg).q)
    second, _ = planner(0, gt.cost, [s[:1], s[1:]], [g[:1], g[1:]], objs)
    expected = plan(s, g, gt.cost, DEFAULT_SCENE.objects, replace(cfg, iterations=6), init=first.waypoints)
    np.testing.assert_array_equal(second.q, expected.q)
    assert np.all(second.cost <= first.cost + 1e-9)
    other, _ = planner(1, gt.cost, [s], [g], [np.tile(DEFAULT_SCENE.objects, (3, 1))])  # another call: cold
    np.testing.assert_array_equal(other.q, first.q)
    cold = WarmPlanner(cfg, 0)
    for _ in range(2):
        again, _ = cold(0, [gt.cost], [s], [g], [np.tile(DEFAULT_SCENE.objects, (3, 1))])
        np.testing.assert_array_equal(again.q, first.q)
    with pytest.raises(InvalidReward, match="warm_iterations"):
        MaxEntConfig(warm_iterations=-1)


def test_stacked_mlp_buckets_models_of_different_row_counts_and_gives_each_model_its_own_output():
    """Models with few rows are not padded to the largest model's rows (deep ME-IRL plans runs of
    N = 2 .. 10 together): they go into buckets of similar counts; outputs and gradients are each
    model's own, as with one padded batch and as with each network alone."""
    import torch.nn.functional as F

    from ferl.reward.maxent import StackedMLP

    g = torch.Generator().manual_seed(0)
    r = 6
    layers = [(torch.randn(r, 16, 5, generator=g, dtype=torch.float64), torch.randn(r, 16, generator=g, dtype=torch.float64)),
              (torch.randn(r, 1, 16, generator=g, dtype=torch.float64), torch.randn(r, 1, generator=g, dtype=torch.float64))]
    inputs = [70, 71, 72, 91, 92]
    bucketed = StackedMLP(layers, F.relu, inputs)
    padded = StackedMLP(layers, F.relu, inputs, buckets=False)
    counts = np.array([20, 18, 4, 0, 10, 2])  # model 3 has no rows
    assert [list(m) for m in bucketed.bucket_models(counts)] == [[0, 1], [4], [2], [5]]
    assert [list(m) for m in padded.bucket_models(counts)] == [list(range(r))]
    model = np.random.default_rng(1).permutation(np.repeat(np.arange(r), counts))
    states = torch.randn(len(model), 3, 97, generator=g, dtype=torch.float64, requires_grad=True)
    y = bucketed(states, model)
    alone = torch.stack([F.softplus(F.relu(states[i][:, inputs] @ layers[0][0][m].T + layers[0][1][m])
                                    @ layers[1][0][m].T + layers[1][1][m])[:, 0] for i, m in enumerate(model)])
    torch.testing.assert_close(y, alone, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(padded(states, model), alone, rtol=1e-12, atol=1e-12)
    (g1,) = torch.autograd.grad(y.sum(), states)
    (g2,) = torch.autograd.grad(alone.sum(), states)
    torch.testing.assert_close(g1, g2, rtol=1e-12, atol=1e-12)
