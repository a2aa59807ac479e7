"""Specification of the MuJoCo model of the JACO2 arm and the FERL scene (real MuJoCo)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from ferl.robot.fk import fk
from ferl.robot.fk_torch import fk_torch
from ferl.robot.jaco import FINGER_LIMITS, JOINTS, LIMITED, LOWER, TOOL_OFFSET, UPPER
from ferl.world.mjcf import (
    FINGER_NAMES,
    JOINT_NAMES,
    LINK_NAMES,
    PARKED,
    TIMESTEP,
    JacoModel,
    build_mjcf,
    load_model,
)
from ferl.io.safe_pickle import load_restricted
from ferl.world.scene import BETWEEN_OBJECTS_SCENE, DEFAULT_SCENE, LAPTOP_HALF, TABLE_Z, Scene

torch.set_num_threads(1)

HOME = np.array([0.0, np.pi, np.pi, np.pi, 0.0, np.pi, 0.0])
"""Arm straight up: every pair of neighbouring capsules overlaps at their shared joint."""
FOLDED = np.array([3.7, 4.3, 5.9, 0.6, 0.5, 4.8, 0.8])
"""Hand folded back onto the upper arm (link_7 touches link_2)."""
ON_TABLE = np.array([1.0, 5.1, 0.7, 0.9, 3.2, 4.9, 3.7])
"""Wrist pressed into the table and mount."""


@pytest.fixture(scope="module")
def jaco() -> JacoModel:
    return JacoModel.create()


def body_id(model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    assert i >= 0, name
    return i


# --- the model -------------------------------------------------------------------------------------
def test_mjcf_declares_radians_and_compiles():
    xml = build_mjcf()
    assert '<compiler angle="radian"' in xml
    model = load_model()
    assert model.opt.timestep == TIMESTEP == 0.002
    assert np.allclose(model.opt.gravity, [0, 0, -9.81])
    assert model.nu == 10 and model.nmocap == 4


def test_limited_joints_have_the_hardware_limits(jaco):
    m = jaco.model
    for k, name in enumerate(JOINT_NAMES):
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        assert bool(m.jnt_limited[j]) == bool(LIMITED[k])
        if LIMITED[k]:
            assert m.jnt_range[j] == pytest.approx([LOWER[k], UPPER[k]], abs=1e-12)


def test_continuous_joints_are_unlimited_and_their_actuators_unclamped(jaco):
    m = jaco.model
    for k, joint in enumerate(JOINTS):
        assert bool(m.actuator_ctrllimited[k]) == (not joint.continuous)
        if joint.continuous:
            assert not m.jnt_limited[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT_NAMES[k])]


def test_three_fingers_with_limited_hinges(jaco):
    m = jaco.model
    for f in FINGER_NAMES:
        assert m.body_parentid[body_id(m, f)] == body_id(m, "link_7")
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{f}_joint")
        assert m.jnt_limited[j] and tuple(m.jnt_range[j]) == FINGER_LIMITS


def test_link_masses_are_those_of_the_jaco2(jaco):
    m = jaco.model
    masses = [m.body_subtreemass[body_id(m, n)] for n in LINK_NAMES]
    assert masses[-1] == pytest.approx(0.99)  # hand incl. fingers
    assert 5.0 < masses[0] < 5.6  # everything that moves
    assert np.all(np.diff(masses) < 0)


def test_ee_and_tool_sites(jaco):
    d = jaco.make_data()
    q = np.array([0.3, 2.0, 1.0, 2.5, 0.2, 3.0, 1.0])
    jaco.set_configuration(d, q)
    mujoco.mj_kinematics(jaco.model, d)
    rot, pos = fk(q)
    site = lambda n: d.site_xpos[mujoco.mj_name2id(jaco.model, mujoco.mjtObj.mjOBJ_SITE, n)]  # noqa: E731
    assert site("ee") == pytest.approx(pos[-1], abs=1e-12)
    assert site("tool") == pytest.approx(pos[-1] + rot[-1] @ np.array(TOOL_OFFSET), abs=1e-12)


# --- forward kinematics ----------------------------------------------------------------------------
def test_three_way_fk_agreement_mujoco_numpy_torch(jaco):
    rng = np.random.default_rng(1)
    q = rng.uniform(-4 * np.pi, 4 * np.pi, size=(200, 7))  # unwrapped angles beyond 2pi included
    assert np.abs(q).max() > 2 * np.pi
    r_mj, p_mj = jaco.mj_fk(q)
    r_np, p_np = fk(q)
    r_t, p_t = fk_torch(torch.tensor(q, dtype=torch.float64))
    assert r_mj.shape == (200, 7, 3, 3) and p_mj.shape == (200, 7, 3)
    for r, p in ((r_np, p_np), (r_t.numpy(), p_t.numpy())):
        assert np.abs(p_mj - p).max() < 1e-9
        assert np.abs(r_mj - r).max() < 1e-9


def test_link_poses_are_read_from_the_link_bodies(jaco):
    d = jaco.make_data()
    jaco.set_configuration(d, FOLDED)
    mujoco.mj_kinematics(jaco.model, d)
    rot, pos = jaco.link_poses(d)
    assert np.array_equal(pos, d.xpos[[body_id(jaco.model, n) for n in LINK_NAMES]])
    assert np.abs(rot - fk(FOLDED)[0]).max() < 1e-12


@pytest.mark.slow
def test_torch_fk_gradient_matches_finite_differences():
    q = torch.tensor(np.random.default_rng(2).uniform(-7, 7, (3, 7)), dtype=torch.float64, requires_grad=True)

    def flat(x: torch.Tensor) -> torch.Tensor:
        rot, pos = fk_torch(x)
        return torch.cat([rot.reshape(3, -1), pos.reshape(3, -1)], dim=1)

    assert torch.autograd.gradcheck(flat, (q,), eps=1e-6, atol=1e-7, rtol=1e-5)


# --- dynamics --------------------------------------------------------------------------------------
RECORDED = np.array([2.97, 1.77, 4.27, 1.44, 3.45, 5.07, 2.15])
"""First state of the first recorded laptop trace."""
REACHING = np.array([np.pi, np.pi / 2 + 0.3, 0.0, np.pi, 0.0, np.pi, 0.0])
"""Arm stretched out over the table: the largest gravity load on the shoulder."""


@pytest.mark.parametrize("q", [HOME, RECORDED, REACHING], ids=["home", "recorded", "reaching"])
def test_position_actuators_hold_a_pose_for_two_seconds(jaco, q):
    m, d = jaco.model, jaco.make_data()
    jaco.set_configuration(d, q)
    mujoco.mj_forward(m, d)
    _, start = jaco.link_poses(d)
    for _ in range(int(2.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    _, end = jaco.link_poses(d)
    assert np.all(np.isfinite(d.qpos))
    assert np.abs(end - start).max() < 3e-3


def test_position_actuators_track_a_small_step(jaco):
    m, d = jaco.model, jaco.make_data()
    q = np.array([2.97, 1.77, 4.27, 1.44, 3.45, 4.5, 2.15])
    jaco.set_configuration(d, q)
    d.ctrl[:7] = q + 0.2
    for _ in range(1000):
        mujoco.mj_step(m, d)
    assert np.abs(jaco.configuration(d) - (q + 0.2)).max() < 5e-3
    assert np.abs(d.qvel).max() < 0.05


# --- objects are parameters ------------------------------------------------------------------------
def test_objects_come_from_the_scene_argument():
    scene = Scene(object_a=(-0.1, -0.6, 0.5), object_b=(-0.5, 0.1, 0.0))
    m = load_model(scene)
    assert m.body_pos[body_id(m, "human")] == pytest.approx(scene.object_a)
    assert m.body_pos[body_id(m, "laptop")] == pytest.approx([-0.5, 0.1, TABLE_Z])
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "laptop_geom")
    assert m.geom_size[g] == pytest.approx(LAPTOP_HALF)
    default = load_model(DEFAULT_SCENE)
    assert default.body_pos[body_id(default, "laptop")] == pytest.approx([-0.8, 0.0, TABLE_Z])


def test_set_objects_moves_the_mocap_bodies_without_recompiling(jaco):
    m, d = jaco.model, jaco.make_data()
    jaco.set_objects(d, DEFAULT_SCENE.with_laptop((-0.4, 0.3, 0.0)))
    mujoco.mj_kinematics(m, d)
    assert d.xpos[body_id(m, "laptop")] == pytest.approx([-0.4, 0.3, TABLE_Z])
    jaco.set_objects(d, BETWEEN_OBJECTS_SCENE)
    mujoco.mj_kinematics(m, d)
    assert d.xpos[body_id(m, "object1")] == pytest.approx([-0.6, -0.2, TABLE_Z])
    assert d.xpos[body_id(m, "object2")] == pytest.approx([-0.2, 0.0, TABLE_Z])
    assert d.xpos[body_id(m, "human")] == pytest.approx(PARKED)
    assert d.xpos[body_id(m, "laptop")] == pytest.approx(PARKED)


def test_unknown_object_label_is_rejected():
    with pytest.raises(ValueError, match="Scene.labels"):
        build_mjcf(Scene(labels=("human", "teapot")))


# --- collisions ------------------------------------------------------------------------------------
def test_neighbouring_links_are_not_a_self_collision(jaco):
    d = jaco.collide(HOME)
    assert not jaco.self_collision(d) and not jaco.table_collision(d)


def test_folded_arm_is_a_self_collision(jaco):
    d = jaco.collide(FOLDED)
    assert jaco.self_collision(d)
    assert ("link_2", "link_7") in jaco.self_collision_pairs(d)
    assert not jaco.furniture_contacts(d)


def test_wrist_in_the_table_is_a_table_collision(jaco):
    d = jaco.collide(ON_TABLE)
    assert jaco.table_collision(d) and not jaco.self_collision(d)
    assert {"table", "mount"} <= jaco.furniture_contacts(d)


def test_self_collision_check_agrees_with_a_full_forward_pass(jaco):
    q = np.random.default_rng(3).uniform(0, 2 * np.pi, (300, 7))
    fast = jaco.in_self_collision(q)
    d = jaco.make_data()
    full = []
    for qi in q:
        jaco.set_configuration(d, qi)
        mujoco.mj_forward(jaco.model, d)
        full.append(jaco.self_collision(d))
    assert np.array_equal(fast, full) and 0 < fast.sum() < len(q)


def test_recorded_robot_states_are_free_of_self_collision(jaco, dataset_dir):
    """Every configuration the real arm visited in the published traces and demonstrations."""
    files = sorted(dataset_dir.glob("*.p"))
    assert len(files) == 6, [f.name for f in files]  # 3 trace files, 3 demonstration files
    n = 0
    for path in files:
        q = np.concatenate([np.asarray(a)[:, :7] for a in load_restricted(path)])
        n += len(q)
        assert not jaco.in_self_collision(q).any(), path.name
    assert n > 1000
