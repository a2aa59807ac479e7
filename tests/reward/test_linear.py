"""Linear rewards (Sec. 5.1) in the cost convention, and reward files (save/load round trip)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ferl.features.ground_truth import ground_truth
from ferl.reward.deep_maxent import DeepReward, RewardNet
from ferl.reward.io import BadReward, load_reward, save_reward
from ferl.reward.linear import GroundTruthFeature, InvalidReward, LinearReward, feature_counts
from ferl.state import make_states
from ferl.world.sampling import sample_paper_test_configs
from ferl.world.scene import DEFAULT_SCENE


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    return make_states(sample_paper_test_configs(200, 3), DEFAULT_SCENE.objects)


def test_cost_is_weighted_sum_of_normalised_ground_truth_features(states):
    r = LinearReward.ground_truth(("table", "laptop"), (10.0, 5.0))
    expected = 10 * ground_truth("table", states) / 0.98 + 5 * ground_truth("laptop", states) / 0.3
    np.testing.assert_allclose(r.predict_cost(states), expected, rtol=1e-9, atol=1e-9)  # torch adds 1e-12 under sqrt
    assert r.names == ("table", "laptop")


def test_trajectory_reward_is_minus_weights_times_feature_counts(states):
    r = LinearReward.ground_truth(("table", "coffee"), (2.0, 3.0))
    traj = torch.as_tensor(states[:40].reshape(4, 10, 97))
    counts = feature_counts(r.features, traj)  # Phi(tau) = sum over states
    phi = np.stack([ground_truth("table", states[:40]) / 0.98, ground_truth("coffee", states[:40])], -1)
    np.testing.assert_allclose(counts.numpy(), phi.reshape(4, 10, 2).sum(1), rtol=1e-12)
    np.testing.assert_allclose(r.reward(traj).numpy(), -(counts.numpy() @ [2.0, 3.0]), rtol=1e-12)


def test_state_cost_is_differentiable_and_shaped_for_the_planner(states):
    r = LinearReward.ground_truth(("table",), (1.0,))
    s = torch.as_tensor(states[:12].reshape(3, 4, 97)).requires_grad_(True)
    c = r.state_cost(s)
    assert c.shape == (3, 4)
    c.sum().backward()
    assert s.grad[..., 90].abs().min() > 0  # d cost / d EE z = 1 / 0.98


@pytest.mark.parametrize("kwargs, message", [
    (dict(features=(), weights=[]), "at least one feature"),
    (dict(features=(GroundTruthFeature("table"),), weights=[1.0, 2.0]), "weights: expected shape (1,)"),
    (dict(features=(GroundTruthFeature("table"),), weights=[np.nan]), "non-finite"),
    (dict(features=("table",), weights=[1.0]), "has no forward"),
    (dict(features=(GroundTruthFeature("table"),), weights=[1.0], objects=[0, 0]), "objects: expected 6"),
])
def test_bad_rewards_are_rejected_naming_the_field(kwargs, message):
    with pytest.raises(InvalidReward, match=message.replace("(", r"\(").replace(")", r"\)")):
        LinearReward(**kwargs)


def test_unknown_ground_truth_feature_is_rejected():
    with pytest.raises(KeyError, match="unknown ground-truth feature"):
        GroundTruthFeature("teapot")


def test_states_of_wrong_width_are_rejected():
    r = LinearReward.ground_truth(("table",), (1.0,))
    with pytest.raises(InvalidReward, match=r"expected states \(\.\.\., 97\)"):
        r.cost(torch.zeros(3, 96, dtype=torch.float64))


def test_linear_reward_file_round_trip(tmp_path, states):
    r = LinearReward.ground_truth(("table", "proxemics"), (10.0, 3.5), objects=np.arange(6.0),
                                  info={"learner": "test", "seed": 4})
    back = load_reward(save_reward(tmp_path / "r.reward", r))
    assert isinstance(back, LinearReward)
    assert back.names == r.names
    np.testing.assert_array_equal(back.weights, r.weights)
    np.testing.assert_array_equal(back.objects, r.objects)
    assert back.info == {"learner": "test", "seed": 4}
    np.testing.assert_array_equal(back.predict_cost(states), r.predict_cost(states))


def test_linear_reward_over_a_learned_feature_embeds_the_feature(tmp_path, states):
    from ferl.features.training import TrainConfig, learn_feature
    from ferl.features.traces import FeatureTrace

    order = np.argsort(-states[:, 90])
    traces = [FeatureTrace(states[order[i::4][:12]], feature="table", name=f"t{i}") for i in range(2)]
    lf = learn_feature(traces, "table", TrainConfig(epochs=2, space="27d"), seed=0)
    r = LinearReward((lf, GroundTruthFeature("coffee")), np.array([2.0, 1.0]))
    path = save_reward(tmp_path / "learned.reward", r)
    back = load_reward(path)
    np.testing.assert_allclose(back.predict_cost(states), r.predict_cost(states), rtol=1e-6)
    assert back.names == ("table", "coffee")


def test_deep_reward_file_round_trip(tmp_path, states):
    r = DeepReward(RewardNet(27, (16, 16)).init_weights(3), info={"learner": "deep_maxent"})
    back = load_reward(save_reward(tmp_path / "deep.reward", r))
    assert isinstance(back, DeepReward)
    np.testing.assert_array_equal(back.predict_cost(states), r.predict_cost(states))


def test_reward_file_errors_name_the_file_and_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_reward(tmp_path / "missing.reward")
    (tmp_path / "short").write_bytes(b"abc")
    with pytest.raises(BadReward, match="truncated"):
        load_reward(tmp_path / "short")
    good = save_reward(tmp_path / "g.reward", LinearReward.ground_truth(("table",), (1.0,)))
    data = good.read_bytes()
    (tmp_path / "cut").write_bytes(data[:-4])
    with pytest.raises(BadReward, match="cut"):
        load_reward(tmp_path / "cut")
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    header["__metadata__"]["schema_version"] = "2.0"
    raw = json.dumps(header).encode()
    raw += b" " * ((8 - len(raw) % 8) % 8)
    (tmp_path / "v2").write_bytes(len(raw).to_bytes(8, "little") + raw + data[8 + n:])
    with pytest.raises(BadReward, match="schema_version '2.0' is not supported"):
        load_reward(tmp_path / "v2")
