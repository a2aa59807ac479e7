"""What the reward experiments (offline, online) share: the test set, the metrics of one learned
reward on it (Sec. 6.1.1) and saving it, and mean / standard error over seeds."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ferl.experiments import plotting
from ferl.metrics import behavior_ratios, normalised_trajectory_rewards, test_probability
from ferl.planning import PlannerConfig, plan, trajectory_cost
from ferl.reward.io import save_reward
from ferl.reward.linear import LinearReward
from ferl.world.scene import DEFAULT_SCENE


@dataclass
class TestSet:
    __test__ = False

    states: np.ndarray
    """S_test (n, 97): Reward Accuracy."""
    starts: np.ndarray
    goals: np.ndarray
    """(P, 7) start/goal pairs: Behavior Accuracy and Test Probability."""
    samples: np.ndarray
    """(P, S, T, 97) trajectories optimal for random objectives."""


def evaluate_behavior(model: Any, truth: LinearReward, test: TestSet, gt_plan_cost: np.ndarray,
                      planner: PlannerConfig) -> np.ndarray:
    """Behavior Accuracy ratios of ``model`` on the test pairs."""
    p = plan(test.starts, test.goals, model.cost, DEFAULT_SCENE.objects.copy(), planner)
    with torch.no_grad():
        cost = trajectory_cost(torch.as_tensor(p.q), truth.cost, DEFAULT_SCENE.objects.copy(), planner).numpy()
    return behavior_ratios(cost, gt_plan_cost)


def evaluate_probability(model: Any, gt_plans: np.ndarray, test: TestSet) -> dict[str, float]:
    """Test Probability of the ground-truth optimal trajectories under ``model`` (beta fitted)."""
    r_opt = normalised_trajectory_rewards(model.predict_cost, gt_plans, test.states)
    r_samples = normalised_trajectory_rewards(model.predict_cost, test.samples, test.states)
    tp = test_probability(r_opt, r_samples)
    return {"test_probability": tp.mean, "test_log_probability": tp.mean_log, "beta": tp.beta}


def full_metrics(model: Any, truth: LinearReward, test: TestSet, gt_plan: Any, planner: PlannerConfig) -> dict[str, Any]:
    """Behavior Accuracy (per pair and mean) and Test Probability of ``model``; ``gt_plan`` is the
    ground truth's optimal plan of the test pairs."""
    ratios = evaluate_behavior(model, truth, test, gt_plan.cost, planner)
    return {"behavior_ratios": ratios.tolist(), "behavior_accuracy": float(np.mean(ratios)),
            **evaluate_probability(model, gt_plan.states, test)}


def save_tagged_reward(path: Path, model: Any, **info: Any) -> None:
    """Save a learned reward with ``info`` (task, N, ...) added to its metadata."""
    if isinstance(model, LinearReward):
        model = model.with_weights(model.weights, **info)
    else:
        model.info = {**model.info, **info}
    save_reward(path, model)


def mean_se(values: list[float | None]) -> dict[str, float]:
    """Mean, standard error and count of the finite values (None counts as missing)."""
    mean, se = plotting.mean_se(values)
    return {"mean": mean, "se": se, "n": int(np.isfinite(np.asarray(values, dtype=float)).sum())}
