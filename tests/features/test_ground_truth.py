"""Ground-truth features: hand-computed values, numpy == torch, and the real traces rise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ferl.features.ground_truth import NORMALISERS, STATE_FEATURES, efficiency, ground_truth
from ferl.io.dataset import read_dataset_traces


def _state(ee, objects=(-0.2, -0.5, 0.6, -0.8, 0.0, 0.0), r20=0.0):
    s = np.zeros(97)
    s[88:91] = ee
    s[91:97] = objects
    s[61 + 6] = r20
    return s


def test_hand_computed_values():
    above_laptop = _state((-0.8, 0.1, 0.3))
    assert ground_truth("laptop", above_laptop) == pytest.approx(0.2)
    assert ground_truth("table", above_laptop) == pytest.approx(0.3 + 0.1016)
    assert ground_truth("coffee", _state((0, 0, 0), r20=-1.0)) == pytest.approx(2.0)
    assert ground_truth("human", _state((-0.2, -0.4, 0.0))) == pytest.approx(0.2)
    # proxemics: y distance counts a third
    assert ground_truth("proxemics", _state((-0.2, -0.2, 0.0))) == pytest.approx(0.2)
    assert ground_truth("proxemics", _state((0.0, -0.5, 0.0))) == pytest.approx(0.1)
    # between objects: O1 (-0.6,-0.2), O2 (-0.2, 0); midpoint is on the segment, 0.8 * 0 -> 0.2
    objs = (-0.6, -0.2, 0.0, -0.2, 0.0, 0.0)
    assert ground_truth("between_objects", _state((-0.4, -0.1, 0.5), objs)) == pytest.approx(0.2)
    assert ground_truth("between_objects", _state((-0.6, -0.1, 0.5), objs)) == pytest.approx(0.2 - 0.8 * 0.1 * 2 / np.sqrt(5))
    far = _state((1.0, 1.0, 0.5), objs)
    assert ground_truth("between_objects", far) == 0.0
    assert ground_truth("laptop", far, normalised=True) == 0.0
    assert ground_truth("laptop", above_laptop, normalised=True) == pytest.approx(0.2 / NORMALISERS["laptop"])


def test_between_objects_point_off_the_segment_end_uses_object_distance():
    objs = (-0.6, -0.2, 0.0, -0.2, 0.0, 0.0)
    # 0.1 beyond O2 along the segment direction: d_line = d_O2 = 0.1, 0.8 * 0.1 wins
    direction = np.array([0.4, 0.2]) / np.hypot(0.4, 0.2)
    ee = np.array([-0.2, 0.0]) + 0.1 * direction
    assert ground_truth("between_objects", _state((*ee, 0.0), objs)) == pytest.approx(0.2 - 0.08)


def test_numpy_and_torch_agree_and_torch_is_differentiable():
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, size=(500, 97))
    s[:, 91:97] = (-0.2, -0.5, 0.6, -0.8, 0.0, 0.0)
    st = torch.tensor(s, requires_grad=True)
    for name, f in STATE_FEATURES.items():
        assert np.allclose(f(s), f(st).detach().numpy(), atol=2e-6), name
        f(st).sum().backward()
        assert torch.isfinite(st.grad).all(), name
        st.grad = None


def test_efficiency_is_squared_step_length():
    q = np.array([[0.0] * 7, [0.1] * 7, [0.1] * 7])
    assert np.allclose(efficiency(q), [0.07, 0.0])
    assert torch.allclose(efficiency(torch.tensor(q)), torch.tensor([0.07, 0.0], dtype=torch.float64))


def test_unknown_feature_is_named():
    with pytest.raises(KeyError, match="unknown ground-truth feature 'speed'"):
        ground_truth("speed", np.zeros((1, 97)))


@pytest.mark.parametrize("name", ["laptop", "coffee", "proxemics"])
def test_feature_rises_along_the_published_traces(dataset_dir, name):
    # the files store traces low -> high; the importer reverses them, so the imported ones fall
    traces = read_dataset_traces(dataset_dir / f"traces_{name}.p")
    steps = np.concatenate([np.diff(ground_truth(name, t.states[::-1])) for t in traces])
    assert (steps >= 0).mean() >= 0.8
