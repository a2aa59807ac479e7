"""Shared pieces of the reward experiments (ferl.experiments.evaluation)."""

from __future__ import annotations

import math

import numpy as np

from ferl.experiments.evaluation import mean_se, save_tagged_reward
from ferl.reward.io import load_reward
from ferl.reward.linear import LinearReward


def test_mean_and_standard_error_skip_missing_values():
    assert mean_se([1.0, 3.0, None, float("nan")]) == {"mean": 2.0, "se": 1.0, "n": 2}
    assert mean_se([5.0]) == {"mean": 5.0, "se": 0.0, "n": 1}
    empty = mean_se([])
    assert empty["n"] == 0 and math.isnan(empty["mean"])


def test_a_saved_reward_carries_its_tags(tmp_path):
    reward = LinearReward.ground_truth(("table", "laptop"), (10.0, 5.0))
    save_tagged_reward(tmp_path / "r.reward", reward, task="two", N=10)
    back = load_reward(tmp_path / "r.reward")
    assert back.info["task"] == "two" and back.info["N"] == 10
    np.testing.assert_array_equal(back.weights, reward.weights)
