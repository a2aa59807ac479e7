"""The compiled training step (``trainer="compiled"``, :mod:`ferl.features.compiled`): the same Adam
steps as autograd with torch's Adam, for any depth and width, relative values and standardised
inputs; bit-identical for the same seed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ferl.features import compiled
from ferl.features.training import TrainConfig, learn_feature
from ferl.state import make_states
from ferl.features.traces import FeatureTrace
from ferl.features.ground_truth import ground_truth
from ferl.world.sampling import sample_within_limits
from ferl.world.scene import DEFAULT_SCENE

BASE = TrainConfig(hidden=(16, 16), epochs=3, space="36d", trainer="compiled")


def traces_for(n: int, feature: str = "table", relative: bool = False, seed: int = 0) -> list[FeatureTrace]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        s = make_states(sample_within_limits(10, rng), DEFAULT_SCENE.objects)
        s = s[np.argsort(-ground_truth(feature, s), kind="stable")]
        v0, vn = (0.9, 0.2) if relative and k % 2 else (1.0, 0.0)
        out.append(FeatureTrace(s, v0=v0, vn=vn, feature=feature, name=f"t{k}"))
    return out


def weights(model) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.net.state_dict().items()}


def test_the_compiled_step_runs_on_this_machine():
    assert compiled.available(), compiled.unavailable_reason()


@pytest.mark.parametrize("hidden, space, relative, standardise", [
    ((16, 16), "36d", False, False),
    ((24,), "27d", True, False),  # one hidden layer, relative start / end values
    ((7, 13, 5), "9d", True, True),  # three odd-sized layers, standardised inputs
])
def test_compiled_steps_equal_autograd_with_torch_adam(hidden, space, relative, standardise):
    traces = traces_for(3, relative=relative)
    cfg = dataclasses.replace(BASE, hidden=hidden, space=space, standardise_inputs=standardise, epochs=4)
    ours = learn_feature(traces, "table", cfg, seed=5)
    ref = learn_feature(traces, "table", dataclasses.replace(cfg, trainer="torch"), seed=5)
    for k, v in weights(ref).items():
        torch.testing.assert_close(weights(ours)[k], v, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ours.history, ref.history, rtol=1e-5)
    np.testing.assert_allclose(ours.normaliser, ref.normaliser, rtol=1e-5)


def test_the_same_seed_gives_bit_identical_weights_and_another_seed_does_not():
    traces = traces_for(4, relative=True)
    a, b = (learn_feature(traces, "table", BASE, seed=2) for _ in range(2))
    c = learn_feature(traces, "table", BASE, seed=3)
    for k, v in weights(a).items():
        assert torch.equal(v, weights(b)[k])
    assert not all(torch.equal(v, weights(c)[k]) for k, v in weights(a).items())


def test_a_long_run_stays_within_float_rounding_of_the_numpy_kernel_in_quality():
    # training is chaotic over many epochs (rounding alone moves weights), so compare what matters:
    # both order held-out states of the feature the same way
    traces = traces_for(6)
    cfg = dataclasses.replace(BASE, hidden=(32, 32), epochs=30)
    ours = learn_feature(traces, "table", cfg, seed=1)
    numpy_kernel = learn_feature(traces, "table", dataclasses.replace(cfg, trainer="fast"), seed=1)
    held_out = traces_for(3, seed=9)
    for t in held_out:
        a, b = ours.predict(t.states), numpy_kernel.predict(t.states)
        assert np.corrcoef(a, b)[0, 1] > 0.98
    assert abs(ours.history[-1] - numpy_kernel.history[-1]) < 0.05 * numpy_kernel.history[0]
