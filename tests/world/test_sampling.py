"""Specification of the seeded configuration samplers and test-state sets."""

from __future__ import annotations

import numpy as np
import pytest

from ferl.robot.fk import fk
from ferl.robot.jaco import LIMITED, LOWER, UPPER, within_limits
from ferl.world.mjcf import JacoModel
from ferl.state import STATE_DIM, make_states
from ferl.world import sampling
from ferl.world.scene import (
    BETWEEN_OBJECTS_SCENE,
    CABINET_CENTER,
    CABINET_HALF,
    DEFAULT_SCENE,
    TABLE_CENTER,
    TABLE_HALF,
    TABLE_Z,
)

TWO_PI = 2 * np.pi


@pytest.fixture(scope="module")
def realistic() -> np.ndarray:
    return sampling.sample_realistic_configs(2000, 7)


# --- the paper's test distribution -----------------------------------------------------------------
def test_paper_configs_are_uniform_in_zero_two_pi():
    q = sampling.sample_paper_test_configs(20000, 0)
    assert q.shape == (20000, 7) and q.dtype == np.float64
    assert q.min() >= 0.0 and q.max() < TWO_PI
    assert np.abs(q.mean(axis=0) - np.pi).max() < 0.05
    assert np.abs(q.std(axis=0) - TWO_PI / np.sqrt(12)).max() < 0.05


def test_paper_configs_are_not_filtered():
    q = sampling.sample_paper_test_configs(20000, 0)
    outside = 1 - within_limits(q).mean()
    expected = 1 - np.prod((UPPER - LOWER)[LIMITED] / TWO_PI)
    assert outside == pytest.approx(expected, abs=0.02)


def test_samplers_are_deterministic_given_the_seed():
    a = sampling.sample_paper_test_configs(50, 3)
    assert np.array_equal(a, sampling.sample_paper_test_configs(50, 3))
    assert np.array_equal(a, sampling.sample_paper_test_configs(50, np.random.default_rng(3)))
    assert not np.array_equal(a, sampling.sample_paper_test_configs(50, 4))
    r = sampling.sample_realistic_configs(50, 3)
    assert np.array_equal(r, sampling.sample_realistic_configs(50, 3))
    assert not np.array_equal(r, sampling.sample_realistic_configs(50, 4))


def test_invalid_arguments_are_named():
    with pytest.raises(ValueError, match="n:"):
        sampling.sample_paper_test_configs(-1, 0)
    with pytest.raises(ValueError, match="rng:"):
        sampling.sample_paper_test_configs(3, "seed")
    with pytest.raises(ValueError, match="kind:"):
        sampling.test_states(3, 0, kind="uniform")


# --- the realistic reachable set -------------------------------------------------------------------
def test_realistic_configs_respect_the_hardware_limits(realistic):
    assert realistic.shape == (2000, 7)
    assert within_limits(realistic).all()
    cont = realistic[:, ~LIMITED]
    assert cont.min() >= 0.0 and cont.max() < TWO_PI


def test_realistic_link_origins_are_above_the_table(realistic):
    _, pos = fk(realistic)
    over = np.all(np.abs(pos[..., :2] - TABLE_CENTER[:2]) < TABLE_HALF[:2], axis=-1)
    assert over.any()
    assert np.all(pos[..., 2][over] > TABLE_Z)


def test_realistic_ee_is_outside_the_cabinet(realistic):
    ee = fk(realistic)[1][:, -1]
    assert not np.any(np.all(np.abs(ee - CABINET_CENTER) < CABINET_HALF, axis=-1))


def test_realistic_configs_are_free_of_self_collision(realistic):
    assert not JacoModel.create().in_self_collision(realistic).any()


@pytest.mark.parametrize("n, seed", [(1, 0), (64, 3), (700, 5), (2500, 1)])
def test_realistic_configs_are_the_first_accepted_in_draw_order(n, seed):
    # the definition: draw batches of 1,024, keep those clear of the furniture and of self-collision,
    # in draw order; the sampler checks contacts only until it has n, which must not change the result
    # nor what the generator draws next
    jaco = JacoModel.create()
    g_ref = np.random.default_rng(seed)
    kept = []
    while sum(map(len, kept)) < n:
        q = sampling.sample_within_limits(1024, g_ref)
        q = q[sampling.clear_of_furniture(q)]
        kept.append(q[~jaco.in_self_collision(q)])
    g = np.random.default_rng(seed)
    np.testing.assert_array_equal(sampling.sample_realistic_configs(n, g), np.concatenate(kept)[:n])
    assert g.random() == g_ref.random()


def test_the_realistic_filter_rejects_something():
    q = sampling.sample_within_limits(3000, 0)
    assert within_limits(q).all()
    cheap = sampling.clear_of_furniture(q)
    collides = JacoModel.create().in_self_collision(q)
    assert 0.02 < 1 - cheap.mean() < 0.5
    assert 0.001 < collides.mean() < 0.2


# --- test states -----------------------------------------------------------------------------------
def test_default_test_set_is_the_papers_ten_thousand_states():
    s = sampling.test_states()
    assert s.shape == (10000, STATE_DIM)
    q = sampling.sample_paper_test_configs(10000, 0)
    assert np.array_equal(s, make_states(q, DEFAULT_SCENE.objects))


def test_test_states_carry_the_scene_objects():
    s = sampling.test_states(100, seed=5, scene=BETWEEN_OBJECTS_SCENE, kind="realistic")
    assert s.shape == (100, STATE_DIM)
    assert np.array_equal(s[:, 91:97], np.broadcast_to(BETWEEN_OBJECTS_SCENE.objects, (100, 6)))
    assert np.array_equal(s[:, :7], sampling.sample_realistic_configs(100, 5))
