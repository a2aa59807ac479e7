"""The 97-D raw state: layout, named views and the input subspaces."""

from __future__ import annotations

import numpy as np
import pytest

from ferl.robot.fk import fk
from ferl.state import SUBSPACES, RawState, make_states, subspace


def test_layout_matches_the_published_dataset():
    q = np.random.default_rng(0).uniform(0, 6, size=(5, 7))
    objects = np.array([-0.2, -0.5, 0.6, -0.8, 0.0, 0.0])
    s = make_states(q, objects)
    rot, pos = fk(q)
    assert s.shape == (5, 97)
    assert np.array_equal(s[:, 0:7], q)
    assert np.allclose(s[:, 61 + 3 * 2 + 0], rot[:, 6, 2, 0])  # R_EE[2,0] at 61 + 3i + j
    assert np.allclose(s[:, 88:91], pos[:, 6])  # EE = link 7 origin
    assert np.allclose(s[:, 70:73], pos[:, 0])
    assert np.allclose(s[:, 91:97], objects)


def test_named_views():
    rs = RawState.from_angles(np.zeros(7), np.arange(6.0))
    assert rs.angles.shape == (1, 7) and rs.rotations.shape == (1, 7, 3, 3) and rs.positions.shape == (1, 7, 3)
    assert np.allclose(rs.objects[0, 1], [3, 4, 5])
    assert np.allclose(rs.ee_position, rs.positions[:, 6])
    with pytest.raises(ValueError):
        rs.vector[0, 0] = 1.0  # read-only


def test_subspaces_select_the_paper_indices():
    s = np.arange(97.0)[None]
    assert np.array_equal(SUBSPACES["36d"](s)[0], np.arange(61, 97))
    assert np.array_equal(SUBSPACES["27d"](s)[0], np.arange(70, 97))
    assert np.array_equal(SUBSPACES["9d"](s)[0], np.arange(61, 70))
    assert np.array_equal(SUBSPACES["6d-laptop"](s)[0], [88, 89, 90, 94, 95, 96])
    assert np.array_equal(SUBSPACES["6d-human"](s)[0], [88, 89, 90, 91, 92, 93])
    with pytest.raises(KeyError, match="unknown subspace"):
        subspace("12d")


@pytest.mark.parametrize("bad,match", [(np.zeros((3, 96)), "shape"), (np.full((2, 97), np.nan), "non-finite")])
def test_bad_states_are_rejected(bad, match):
    with pytest.raises(ValueError, match=match):
        RawState(bad)


def test_torch_states_equal_numpy_states():
    import torch

    q = np.random.default_rng(3).uniform(-7, 7, size=(4, 6, 7))
    objects = np.array([-0.2, -0.5, 0.6, -0.8, 0.0, 0.0])
    from ferl.state_torch import make_states_torch

    st = make_states_torch(torch.tensor(q), torch.tensor(objects))
    assert st.shape == (4, 6, 97)
    assert np.allclose(st.numpy(), make_states(q, objects), atol=1e-12)
