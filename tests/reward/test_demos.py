"""Demonstrations (ferl.reward.demos): the human-like demonstrator as a specification.

A person's demonstration is about 64 states long, near-optimal (its ground-truth cost within a
stated band of the exact optimum's), paced like the published demonstrations, ends exactly at the
pair's start and goal, and is deterministic per seed. Budget: about 5 s (one planner call of 16
pairs for each demonstrator).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from ferl.planning import PlannerConfig, trajectory_cost
from ferl.reward.demos import (
    PUBLISHED_PROGRESS,
    HumanDemoConfig,
    expert_demos,
    human_demos,
    human_pace,
    load_real_demos,
    pace_statistics,
    sample_start_goal,
)
from ferl.reward.linear import InvalidReward, LinearReward
from ferl.world.scene import DEFAULT_SCENE

PLANNER = PlannerConfig(n_inits=1)
DATASET = Path(os.environ.get("FERL_SHARED", Path(__file__).resolve().parents[3] / "shared")) / "data" / "ferl-dataset"


@pytest.fixture(scope="module")
def task():
    gt = LinearReward.ground_truth(("table", "laptop"), [10.0, 10.0], objects=DEFAULT_SCENE.objects)
    starts, goals = sample_start_goal(16, np.random.default_rng(0), DEFAULT_SCENE, focus=gt.features)
    exact = expert_demos(gt, starts, goals, PLANNER)
    human = human_demos(gt, starts, goals, PLANNER, rng=1)
    return gt, starts, goals, exact, human


def _cost(gt, states):
    with torch.no_grad():
        return trajectory_cost(torch.as_tensor(states[..., :7]), gt.cost, torch.as_tensor(DEFAULT_SCENE.objects),
                               PLANNER).numpy()


def test_near_optimal_within_the_stated_band(task):
    gt, _, _, exact, human = task
    ratio = _cost(gt, human.states) / _cost(gt, exact.states)
    assert 1.02 <= np.median(ratio) <= 1.3
    assert np.mean(ratio >= 0.98) >= 0.75  # cheaper only where its own trade-off found a better local optimum


def test_about_64_states_as_recorded_and_the_planners_waypoints_for_irl(task):
    human = task[4]
    cfg = HumanDemoConfig()
    lengths = np.array([len(r.q) for r in human.recordings])
    assert np.all((lengths >= cfg.states_range[0]) & (lengths <= cfg.states_range[1]))
    assert abs(lengths.mean() - 64) < 12 and lengths.std() > 5
    assert human.states.shape == (16, PLANNER.n_upsampled, 97)
    assert all(np.all(np.diff(r.timestamps) > 0) for r in human.recordings)


def test_starts_and_ends_exactly_where_the_exact_demonstration_does(task):
    _, starts, goals, exact, human = task
    for i in (0, -1):  # the planner's endpoints (the pair, to float32 precision)
        assert np.array_equal(human.states[:, i, :7], exact.states[:, i, :7])
        assert np.array_equal(human.recordings[3].q[i], exact.states[3, i, :7])
    assert np.allclose(human.states[:, 0, :7], starts, atol=1e-6) and np.allclose(human.states[:, -1, :7], goals, atol=1e-6)


def test_paced_like_the_published_demonstrations(task):
    stats = pace_statistics(task[4].recordings)
    assert np.max(np.abs(np.array(stats["progress_at_tenths"]) - PUBLISHED_PROGRESS)) < 0.06
    # the slow approach to the goal: the last tenth of the time covers well under a tenth of the path
    assert 1 - stats["progress_at_tenths"][-1] < 0.06


def test_the_persons_own_weights_and_path_differ_from_the_exact(task):
    gt, _, _, exact, human = task
    assert not np.allclose(human.weights, exact.weights) and np.all(human.weights > 0)
    log_ratio = np.log(human.weights / gt.weights)
    assert 0.15 < log_ratio.std() < 0.45  # weight_noise 0.3
    assert np.abs(human.states[:, 1:-1, :7] - exact.states[:, 1:-1, :7]).max() > 0.05


def test_deterministic_per_seed_and_demo_i_independent_of_the_others(task):
    gt, starts, goals, _, human = task
    again = human_demos(gt, starts[:2], goals[:2], PLANNER, rng=1)
    assert np.array_equal(again.states, human.states[:2])
    assert np.array_equal(again.recordings[1].q, human.recordings[1].q)
    other = human_demos(gt, starts[:2], goals[:2], PLANNER, rng=2)
    assert not np.array_equal(other.states, again.states)


def test_pace_is_monotone_from_zero_to_one():
    s = human_pace(64, np.random.default_rng(0))
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0) and np.all(np.diff(s) > 0)


def test_bad_settings_are_clear_errors():
    with pytest.raises(InvalidReward, match="HumanDemoConfig.weight_noise"):
        HumanDemoConfig(weight_noise=-1.0)
    with pytest.raises(InvalidReward, match="HumanDemoConfig.ramp_out"):
        HumanDemoConfig(ramp_out=0.7)
    with pytest.raises(InvalidReward, match="HumanDemoConfig.states_range"):
        HumanDemoConfig(states_range=(50, 20))
    with pytest.raises(InvalidReward, match="human: expected a HumanDemoConfig"):
        human_demos(LinearReward.ground_truth(("table",), [1.0]), np.zeros((1, 7)), np.ones((1, 7)), human=0.3)


@pytest.mark.skipif(not (DATASET / "demos_tablelaptop_case1.p").exists(), reason="published dataset (../shared) absent")
def test_the_stated_measurements_of_the_published_demonstrations():
    from ferl.io.dataset import read_dataset_demos

    demos = [t for c in ("demos_tablelaptop_case1.p", "demos_tablelaptop_case2.p", "demos_tableproxemics_case3.p")
             for t in read_dataset_demos(DATASET / c)]
    stats = pace_statistics(demos)
    cfg = HumanDemoConfig()
    assert stats["states_mean"] == pytest.approx(cfg.states_mean, abs=0.05)
    assert stats["states_sd"] == pytest.approx(cfg.states_sd, abs=0.05)
    assert (stats["states_min"], stats["states_max"]) == cfg.states_range
    assert np.allclose(stats["progress_at_tenths"], PUBLISHED_PROGRESS, atol=0.0005)
    assert 0.5 < stats["ee_step_cv"] < 0.65
    assert len(load_real_demos(DATASET / "demos_tablelaptop_case1.p")[0].q) == 41
