"""The simulator (real MuJoCo): raw state consistent with FK, every command does what it says, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from ferl.robot.jaco import LOWER, UPPER
from ferl.sim import (
    HOME,
    CommandError,
    EEVelocity,
    ExecuteTrajectory,
    JointTarget,
    JointVelocity,
    Push,
    Reset,
    SetObjects,
    SimConfig,
    Simulator,
    Stop,
    command_from_parts,
)
from ferl.state import make_states


def settle(sim: Simulator, seconds: float = 1.0) -> None:
    sim.step(int(seconds * sim.config.physics_rate))


@pytest.fixture
def sim() -> Simulator:
    return Simulator()


def test_starts_at_rest_at_home_with_a_raw_state_equal_to_fk(sim):
    s = sim.state()
    np.testing.assert_allclose(s.q, HOME)
    assert np.all(s.dq == 0) and s.cmd_kind == "hold" and not s.cmd_active
    settle(sim, 0.5)
    s = sim.state()
    np.testing.assert_allclose(s.q, HOME, atol=1e-6)  # gravity-compensated servos hold the pose
    np.testing.assert_allclose(s.vector(), make_states(s.q, s.objects), atol=1e-12)
    np.testing.assert_allclose(s.objects, sim.scene.objects)
    assert sim.dt == pytest.approx(0.002) and s.time == pytest.approx(0.5)


def test_state_arrays_are_copies(sim):
    s = sim.state()
    s.q[0] += 1.0
    s.pos[6] += 1.0
    assert sim.state().q[0] == pytest.approx(HOME[0])


def test_joint_target_is_reached(sim):
    goal = np.asarray(HOME) + np.array([0.2, -0.1, 0.1, 0.1, -0.2, 0.1, 0.3])
    sim.apply(JointTarget(goal), cmd_id=5)
    settle(sim, 2.0)
    s = sim.state()
    np.testing.assert_allclose(s.q, goal, atol=5e-3)
    assert s.cmd_id == 5


def test_joint_velocity_moves_the_targets_for_its_duration(sim):
    dq = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    sim.apply(JointVelocity(dq, duration=1.0))
    settle(sim, 0.5)
    assert sim.state().cmd_active and sim.state().cmd_kind == "joint_velocity"
    settle(sim, 1.5)
    s = sim.state()
    assert not s.cmd_active
    np.testing.assert_allclose(s.q - np.asarray(HOME), dq * 1.0, atol=5e-3)


def test_joint_velocity_is_limited(sim):
    sim.apply(JointVelocity(np.full(7, 10.0), duration=0.2))
    settle(sim, 1.5)
    moved = np.abs(sim.state().q - np.asarray(HOME))
    assert moved.max() <= sim.config.max_joint_speed * 0.2 + 5e-3


def test_ee_velocity_moves_the_end_effector_along_the_command(sim):
    start = sim.state().ee.copy()
    v = np.array([0.05, -0.08, -0.06])
    sim.apply(EEVelocity(v=v, duration=1.0))
    settle(sim, 2.0)
    moved = sim.state().ee - start
    np.testing.assert_allclose(moved, v * 1.0, atol=0.01)


def test_ee_angular_velocity_turns_the_hand_in_place(sim):
    s0 = sim.state()
    sim.apply(EEVelocity(v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.5), duration=1.0))
    settle(sim, 2.0)
    s1 = sim.state()
    np.testing.assert_allclose(s1.ee, s0.ee, atol=0.01)
    r = s1.rot[6] @ s0.rot[6].T  # world-frame rotation applied to the hand
    angle = np.arctan2(r[1, 0] - r[0, 1], r[0, 0] + r[1, 1])
    assert angle == pytest.approx(0.5, abs=0.03)


def test_trajectory_passes_its_waypoints_at_their_times(sim):
    home = np.asarray(HOME)
    w = np.stack([home + 0.1, home + np.array([0.3, 0.1, 0.2, 0.2, 0.1, 0.0, -0.2])])
    sim.apply(ExecuteTrajectory(w, times=(1.0, 2.0)))
    settle(sim, 1.0)
    np.testing.assert_allclose(sim.target, w[0], atol=1e-9)
    np.testing.assert_allclose(sim.state().q, w[0], atol=0.03)
    settle(sim, 1.0)
    assert not sim.state().cmd_active
    settle(sim, 1.0)
    np.testing.assert_allclose(sim.state().q, w[1], atol=5e-3)


def test_a_yield_push_moves_the_arm_which_stays_there(sim):
    start = sim.state().ee.copy()
    sim.apply(Push(force=(0.0, 6.0, 0.0), duration=0.3))
    sim.step(50)
    s = sim.state()
    assert s.cmd_kind == "push" and np.abs(s.tau_ext).max() > 0.1
    settle(sim, 2.0)
    moved = sim.state().ee - start
    assert moved[1] > 0.03 and abs(moved[1]) > 3 * max(abs(moved[0]), abs(moved[2]))
    settle(sim, 1.0)
    np.testing.assert_allclose(sim.state().ee, start + moved, atol=0.01)  # it stays
    assert np.all(sim.state().tau_ext == 0)


def test_external_torques_are_the_jacobian_transpose_of_the_push(sim):
    f = np.array([3.0, -2.0, 1.0])
    sim.apply(Push(force=f, duration=1.0, mode="spring"))
    sim.step(1)
    jac = sim.ee_jacobian(sim.state().q)
    np.testing.assert_allclose(sim.state().tau_ext, jac[:3].T @ f, rtol=1e-6, atol=1e-9)


def test_a_spring_push_deflects_the_arm_which_springs_back(sim):
    start = sim.state().ee.copy()
    sim.apply(Push(force=(0.0, 0.0, 20.0), duration=0.5, mode="spring"))
    sim.step(200)
    assert sim.state().ee[2] - start[2] > 0.005
    settle(sim, 3.0)
    np.testing.assert_allclose(sim.state().ee, start, atol=3e-3)


def test_mouse_style_perturbations_make_the_arm_yield(sim):
    start = sim.state().ee.copy()
    sim.data.xfrc_applied[sim.ee_body, :3] = (0.0, 0.0, 8.0)  # what the viewer writes while dragging
    sim.step(150)
    assert np.abs(sim.state().tau_ext).max() > 0.1
    sim.data.xfrc_applied[:] = 0.0
    settle(sim, 2.0)
    assert sim.state().ee[2] - start[2] > 0.02


def test_set_objects_moves_the_objects_in_the_state_and_the_model(sim):
    objects = np.array([-0.3, -0.6, 0.5, -0.5, 0.2, 0.0])
    sim.apply(SetObjects(objects))
    s = sim.state()
    np.testing.assert_allclose(s.objects, objects)
    np.testing.assert_allclose(s.vector()[91:97], objects)
    np.testing.assert_allclose(sim.data.mocap_pos[sim.jaco.mocap_ids["laptop"]][:2], objects[3:5])
    sim.apply(SetObjects(objects, labels=("object1", "object2")))
    assert sim.state().object_labels == ("object1", "object2")


def test_reset_and_stop(sim):
    sim.apply(JointVelocity(np.full(7, 0.5), duration=2.0))
    settle(sim, 0.5)
    sim.apply(Stop())
    held = sim.state().q.copy()
    assert not sim.state().cmd_active
    settle(sim, 1.0)
    np.testing.assert_allclose(sim.state().q, held, atol=0.02)
    sim.apply(Reset())
    np.testing.assert_allclose(sim.state().q, HOME)
    assert np.all(sim.state().dq == 0)
    t = sim.time
    sim.apply(Reset(q=np.asarray(HOME) + 0.1))
    np.testing.assert_allclose(sim.state().q, np.asarray(HOME) + 0.1)
    assert sim.time == t  # the clock keeps running across resets


def test_targets_stay_inside_the_joint_limits(sim):
    q = np.asarray(HOME).copy()
    q[1] = UPPER[1] + 1.0
    sim.apply(JointTarget(q))
    assert sim.target[1] == pytest.approx(UPPER[1])
    with pytest.raises(CommandError, match="joint limits"):
        sim.apply(ExecuteTrajectory(np.array([q]), times=(1.0,)))
    assert LOWER[1] <= sim.state().q[1] <= UPPER[1]


def test_same_commands_give_the_same_states():
    runs = []
    for _ in range(2):
        s = Simulator()
        s.apply(EEVelocity(v=(0.02, 0.03, -0.04), duration=0.5))
        s.step(300)
        s.apply(Push(force=(2.0, 0.0, 0.0), duration=0.2))
        s.step(300)
        runs.append(s.state().vector())
    np.testing.assert_array_equal(runs[0], runs[1])


def test_physics_rate_is_configurable():
    sim = Simulator(SimConfig(physics_rate=1000.0))
    sim.step(1000)
    assert sim.dt == pytest.approx(0.001) and sim.time == pytest.approx(1.0)
    with pytest.raises(ValueError, match="physics_rate"):
        SimConfig(physics_rate=10.0)
    with pytest.raises(ValueError, match="home"):
        SimConfig(home=(0.0,) * 6)


@pytest.mark.parametrize("fields, arrays, match", [
    ({"kind": "joint_target"}, {"q": np.zeros(6)}, r"joint_target\.q: expected shape \(7,\)"),
    ({"kind": "joint_velocity", "duration": -1.0}, {"dq": np.zeros(7)}, r"joint_velocity\.duration"),
    ({"kind": "push", "duration": 1.0}, {"force": np.array([1e4, 0, 0])}, r"push\.force: at most"),
    ({"kind": "push", "mode": "bounce"}, {"force": np.zeros(3)}, r"push\.mode"),
    ({"kind": "trajectory"}, {"waypoints": np.zeros((2, 7)), "times": np.array([1.0, 0.5])}, r"trajectory\.times"),
    ({"kind": "teleport"}, {}, r"command\.kind"),
    ({"kind": "stop", "speed": 3}, {}, r"unexpected field"),
])
def test_invalid_commands_name_the_field(fields, arrays, match):
    with pytest.raises(CommandError, match=match):
        command_from_parts(fields, arrays)
