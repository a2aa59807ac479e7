"""Object-relative input spaces (ferl.features.spaces). Budget: about 3 s."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ferl.features.spaces import (
    RELATIVE_SPACES,
    input_space,
    space_names,
)
from ferl.features.traces import FeatureTrace
from ferl.features.evaluation import random_predictions
from ferl.features.learned import LearnedFeature
from ferl.features.training import TrainConfig, learn_feature
from ferl.state import SUBSPACES, make_states
from ferl.world.sampling import test_states
from ferl.world.scene import DEFAULT_SCENE


@pytest.fixture(scope="module")
def states():
    return test_states(64, seed=1)


@pytest.mark.parametrize("name", list(space_names()))
def test_shapes_and_numpy_equals_torch(states, name):
    sp = input_space(name)
    x = sp(states)
    assert x.shape == (64, sp.dim)
    batched = sp(states.reshape(8, 8, 97))
    assert batched.shape == (8, 8, sp.dim)
    xt = sp(torch.from_numpy(states))
    assert isinstance(xt, torch.Tensor)
    assert np.allclose(xt.numpy(), x, atol=1e-6)


def test_subspaces_resolve_to_their_indices(states):
    for name, sub in SUBSPACES.items():
        sp = input_space(name)
        assert sp.indices == sub.indices
        assert np.array_equal(sp(states), sub(states))
    assert all(input_space(n).indices is None for n in RELATIVE_SPACES)


def test_relative_coordinates_are_what_they_say():
    q = np.array([2.9, 1.8, 4.3, 2.4, 3.3, 3.5, 2.2])
    s = make_states(q, DEFAULT_SCENE.objects)
    ee, human, laptop = s[88:91], s[91:94], s[94:97]
    r = input_space("rel-laptop")(s)
    assert np.allclose(r[:3], ee - laptop) and np.isclose(r[3], np.hypot(*(ee - laptop)[:2]))
    o = input_space("rel-objects")(s)
    assert np.allclose(o[:3], ee - human) and np.allclose(o[6:9], laptop - human)
    assert np.isclose(o[9], np.hypot(*(ee - human)[:2]))
    # moving the EE and the laptop together leaves rel-laptop unchanged
    s2 = s.copy()
    s2[88:91] += 0.1
    s2[94:97] += 0.1
    assert np.allclose(input_space("rel-laptop")(s2), r)


def test_torch_spaces_are_differentiable(states):
    x = torch.from_numpy(states[:4]).requires_grad_(True)
    input_space("ee-rel")(x).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad[:, 88:91].abs().sum() > 0


def test_unknown_space_and_bad_states_are_clear_errors(states):
    with pytest.raises(KeyError, match="unknown input space"):
        input_space("nope")
    with pytest.raises(ValueError, match="last dimension 97"):
        input_space("rel-human")(states[:, :50])


def _traces():
    s = test_states(200, seed=2)
    g = np.hypot(*(s[:, 88:90] - s[:, 94:96]).T)  # farther from the laptop = lower
    out = []
    for k in range(3):
        idx = np.arange(k * 8, k * 8 + 8)
        out.append(FeatureTrace(s[idx[np.argsort(g[idx])]], feature="laptop", name=f"t{k}"))
    return out


def test_a_feature_learned_in_a_relative_space_orders_its_traces_and_round_trips(states, tmp_path):
    traces = _traces()
    f = learn_feature(traces, "laptop", TrainConfig(epochs=200), seed=0, space="rel-laptop")
    assert f.space == "rel-laptop" and f.indices == () and f.net.input_dim == 4
    v = f.predict(traces[0].states)
    i, j = np.triu_indices(8, k=1)
    assert v.shape == (8,) and np.mean(v[i] > v[j]) >= 0.9
    g = LearnedFeature.load(f.save(tmp_path / "rel.safetensors"))
    np.testing.assert_array_equal(g.predict(states), f.predict(states))
    # differentiable through the transform, as the planner needs
    x = torch.from_numpy(states[:3]).requires_grad_()
    g.forward(x).sum().backward()
    assert torch.all(torch.isfinite(x.grad)) and x.grad[:, 88:91].abs().sum() > 0
    assert random_predictions("rel-laptop", states, n=2).shape == (2, 64)


def test_a_relative_space_can_be_a_heuristic_candidate():
    cfg = TrainConfig(epochs=3, heuristic_epochs=2, heuristic_candidates=("27d", "rel-laptop"))
    f = learn_feature(_traces(), "laptop", cfg, seed=1, space="auto")
    assert f.heuristic["chosen"] == f.space in ("27d", "rel-laptop")


def test_an_unknown_space_without_indices_is_refused(states):
    f = learn_feature(_traces(), "laptop", TrainConfig(epochs=1), seed=0, space="rel-laptop")
    with pytest.raises(ValueError, match="not a known input space"):
        LearnedFeature(net=f.net, space="rel-nothing", indices=(), normaliser=(0.0, 1.0))
    with pytest.raises(ValueError, match="space: 'rel-objects' gives 11 inputs"):
        LearnedFeature(net=f.net, space="rel-objects", indices=(), normaliser=(0.0, 1.0))
