"""MSE_norm and Spearman (ferl.features.evaluation): the numbers every feature result is reported in."""

from __future__ import annotations

import numpy as np
import pytest

from ferl.features.evaluation import mse_norm, normalise_truth, random_predictions, spearman
from ferl.features.ground_truth import ground_truth
from ferl.world.sampling import test_states


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    return test_states(2000, seed=3)


@pytest.mark.parametrize("feature", ["table", "coffee", "laptop"])
def test_the_exact_ground_truth_scores_zero_and_random_networks_about_one(states, feature):
    truth = ground_truth(feature, states)
    rand = random_predictions("36d", states, n=4, seed=1)
    # any positive affine map of the truth is the same feature
    assert mse_norm(3.0 * truth + 7.0, truth, rand) == pytest.approx(0.0, abs=1e-12)
    assert mse_norm(rand[0], truth, rand[1:]) == pytest.approx(1.0, abs=0.5)


def test_table_height_is_negative_below_the_table_so_dividing_by_the_max_leaves_a_floor(states):
    truth = ground_truth("table", states)
    assert truth.min() < 0  # 16 % of the paper's test states put the EE below the table surface
    rand = random_predictions("36d", states, n=4, seed=1)
    assert mse_norm(truth, truth, rand, truth_norm="max") > 0.2  # the paper's normalisation
    assert mse_norm(truth, truth, rand, truth_norm="minmax") == pytest.approx(0.0, abs=1e-12)


def test_normalising_by_the_max_equals_min_max_when_the_minimum_is_zero():
    t = np.array([0.0, 0.1, 0.3, 0.2])
    np.testing.assert_allclose(normalise_truth(t, "max"), normalise_truth(t, "minmax"))
    with pytest.raises(ValueError, match="truth_norm"):
        normalise_truth(t, "z-score")


def test_shapes_must_agree():
    with pytest.raises(ValueError, match="shapes differ"):
        mse_norm(np.zeros(3), np.zeros(4), np.zeros((2, 4)))


def test_spearman_is_one_for_monotone_maps_and_handles_ties():
    a = np.array([1.0, 2.0, 3.0, 4.0])
    assert spearman(a, np.exp(a)) == pytest.approx(1.0)
    assert spearman(a, -a) == pytest.approx(-1.0)
    assert spearman(np.array([1.0, 1.0, 2.0]), np.array([0.0, 0.0, 5.0])) == pytest.approx(1.0)
