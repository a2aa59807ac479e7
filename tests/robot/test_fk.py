"""Forward kinematics: numpy and torch agree, and both reproduce the real robot's recorded links."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ferl.io.safe_pickle import load_restricted
from ferl.robot.fk import fk
from ferl.robot.fk_torch import fk_torch
from ferl.robot.jaco import LOWER, UPPER, within_limits


def test_numpy_and_torch_fk_agree_to_1e9():
    rng = np.random.default_rng(0)
    q = rng.uniform(-15, 15, size=(300, 7))
    r_np, p_np = fk(q)
    r_t, p_t = fk_torch(torch.tensor(q))
    assert np.abs(p_np - p_t.numpy()).max() < 1e-9
    assert np.abs(r_np - r_t.numpy()).max() < 1e-9


def test_fk_batches_any_leading_shape():
    q = np.random.default_rng(1).uniform(0, 6, size=(4, 5, 7))
    r, p = fk(q)
    assert r.shape == (4, 5, 7, 3, 3) and p.shape == (4, 5, 7, 3)
    assert np.allclose(p[2, 3], fk(q[2, 3])[1])


def test_fk_rejects_wrong_width():
    with pytest.raises(ValueError, match="last dimension 7"):
        fk(np.zeros((3, 6)))


@pytest.mark.slow
def test_torch_fk_gradient_matches_finite_differences():
    q = torch.tensor(np.random.default_rng(2).uniform(0, 6, size=(3, 7)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: fk_torch(x)[1], (q,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(lambda x: fk_torch(x)[0], (q,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", ["laptop", "coffee", "proxemics"])
def test_fk_reproduces_the_real_robot_traces(dataset_dir, name):
    states = np.concatenate(load_restricted(dataset_dir / f"traces_{name}.p"))
    rot, pos = fk(states[:, 0:7])
    assert np.abs(pos.reshape(len(states), 21) - states[:, 70:91]).max() < 1e-5  # 0.01 mm
    assert np.abs(rot.reshape(len(states), 63) - states[:, 7:70]).max() < 1e-6


def test_joint_limits_are_the_hardware_limits():
    deg = np.degrees
    assert np.allclose(deg(LOWER[[1, 3, 5]]), [47, 30, 65]) and np.allclose(deg(UPPER[[1, 3, 5]]), [313, 330, 295])
    q = np.full(7, np.pi)
    assert within_limits(q)
    q[1] = 0.5
    assert not within_limits(q)
    q[1], q[0] = np.pi, 40.0  # continuous joints are never out of range
    assert within_limits(q)
