"""Pushes detected from joint torques (ferl.sim.interaction), on the simulator and through the sim service."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from ferl.robot.fk import fk
from ferl.sim import HOME, ExecuteTrajectory, Push, Reset, Simulator, Stop
from ferl.sim.interaction import (
    InteractionConfig,
    InteractionDetector,
    InteractionError,
    Tracking,
    ee_force,
)
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.messages import encode_command
from services.common.supervisor import Collector, ServiceGroup, wait_until
from services.sim.interaction import interaction, interaction_key, progress_key

THR = np.array(InteractionConfig().thresholds)


def arc(n: int = 21) -> np.ndarray:
    """A trajectory turning the home posture about joint 1 (the hand sweeps sideways)."""
    q = np.tile(np.array(HOME), (n, 1))
    q[:, 0] += np.linspace(0.4, -0.4, n)
    return q


def feed(det: InteractionDetector, times, torques, tracking=None):
    events = []
    for t, tau in zip(times, torques):
        events += det.update(t, tau, np.array(HOME), np.zeros(3), tracking)
    return events


# --- the detector, transport-free -----------------------------------------------------------------

def test_a_push_above_threshold_is_recorded_at_100_hz_until_it_is_released():
    det = InteractionDetector(InteractionConfig(rate=100.0, release=0.05))
    t = np.arange(0, 2.0, 0.002)  # the physics clock (500 Hz)
    tau = np.zeros((len(t), 7))
    on = (t >= 0.5) & (t < 1.0)
    tau[on, 1] = 3.0 * THR[1]
    events = feed(det, t, tau)
    assert [e.phase for e in events] == ["start", "end"]
    start, end = events[0].interaction, events[1].interaction
    assert start.start_time == pytest.approx(0.5) and len(start.t) == 1
    assert len(end.t) == 50 and np.allclose(np.diff(end.t), 0.01)  # 100 Hz, not 500 Hz
    assert end.duration == pytest.approx(0.5, abs=0.003) and end.end_time == pytest.approx(1.0, abs=0.003)
    assert np.allclose(end.tau[:, 1], 3.0 * THR[1]) and np.all(end.index == -1) and end.cmd_id == -1
    assert not det.active and det.count == 1


def test_the_interaction_in_progress_holds_its_samples_so_far_and_they_begin_its_record():
    det = InteractionDetector(InteractionConfig(rate=100.0, release=0.05))
    t = np.arange(0, 2.0, 0.002)
    tau = np.zeros((len(t), 7))
    tau[(t >= 0.5) & (t < 1.0), 1] = 3.0 * THR[1]
    assert det.current() is None and det.recorded == 0
    events = feed(det, t[t < 0.8], tau[t < 0.8])
    now = det.current()
    assert [e.phase for e in events] == ["start"] and det.recorded == len(now.t) == 30 and now.end_time is None
    end = feed(det, t[t >= 0.8], tau[t >= 0.8])[0].interaction
    assert end.id == now.id and end.cmd_id == now.cmd_id
    np.testing.assert_array_equal(end.t[:30], now.t)
    np.testing.assert_array_equal(end.tau[:30], now.tau)
    assert det.current() is None and det.recorded == 0


def test_torques_below_every_threshold_are_no_interaction():
    det = InteractionDetector()
    t = np.arange(0, 1.0, 0.01)
    assert feed(det, t, np.tile(0.9 * THR, (len(t), 1))) == []
    assert det.count == 0


def test_a_short_dip_below_threshold_does_not_split_the_interaction():
    det = InteractionDetector(InteractionConfig(release=0.05))
    t = np.arange(0, 1.0, 0.01)
    tau = np.zeros((len(t), 7))
    tau[(t >= 0.2) & (t < 0.8), 0] = 5.0
    tau[(t >= 0.4) & (t < 0.43), 0] = 0.0  # 30 ms below: shorter than the release time
    events = feed(det, t, tau)
    assert [e.phase for e in events] == ["start", "end"]
    assert events[1].interaction.duration == pytest.approx(0.6, abs=0.011)
    # the quiet samples are not recorded: only torques above a threshold are the person's input
    assert np.all(np.abs(events[1].interaction.tau).max(1) > 0) and len(events[1].interaction.t) == 57


def test_each_sample_knows_the_waypoint_and_reference_of_the_tracked_trajectory():
    det = InteractionDetector()
    q_ref = np.array(HOME) + 0.1
    tr = Tracking(cmd_id=7, index=4, q_ref=q_ref, time=2.0, n_waypoints=41, running=True)
    events = feed(det, [0.0, 0.01, 0.02], [np.full(7, 5.0)] * 3, tracking=tr) + det.flush(0.03)
    it = events[-1].interaction
    assert it.cmd_id == 7 and it.n_waypoints == 41 and list(it.index) == [4, 4, 4]
    np.testing.assert_allclose(it.deviation, np.tile(np.array(HOME) - q_ref, (3, 1)))


def test_the_ee_force_is_recovered_from_the_torques():
    sim = Simulator()
    j = sim.ee_jacobian(np.array(HOME))[:3]
    f = np.array([4.0, -7.0, 2.0])
    np.testing.assert_allclose(ee_force(j.T @ f, j), f, atol=1e-9)


@pytest.mark.parametrize("kw, match", [
    ({"thresholds": (1.0,) * 6}, "thresholds"),
    ({"thresholds": (1.0,) * 6 + (0.0,)}, "thresholds"),
    ({"rate": 0}, "rate"),
    ({"release": -1.0}, "release"),
])
def test_bad_settings_name_the_field(kw, match):
    with pytest.raises(InteractionError, match=match):
        InteractionConfig(**kw)
    with pytest.raises(InteractionError, match="tau"):
        InteractionDetector().update(0.0, np.zeros(6), np.zeros(7), np.zeros(3))


# --- the simulator's view of the trajectory it tracks --------------------------------------------

def test_tracking_counts_the_commands_waypoints_and_freezes_when_a_yield_push_interrupts():
    sim = Simulator()
    q = arc()
    times = np.linspace(0.0, 2.0, len(q))
    assert sim.tracking() is None
    sim.apply(Reset(q=q[0]))
    sim.apply(ExecuteTrajectory(q, times), 5)
    sim.step(int(0.55 * 500))
    tr = sim.tracking()
    assert tr.cmd_id == 5 and tr.n_waypoints == len(q) and tr.running and tr.index == 5
    np.testing.assert_allclose(tr.q_ref[0], np.interp(tr.time, times, q[:, 0]))
    sim.apply(Push(force=(0.0, 5.0, 0.0), duration=0.2), 6)  # yield: the arm gives way, the trajectory stops
    sim.step(250)
    after = sim.tracking()
    assert not after.running and after.index == 5 and after.time == pytest.approx(tr.time, abs=0.003)
    sim.apply(Reset())
    assert sim.tracking() is None


def test_a_yield_push_on_the_simulator_is_one_interaction_with_the_push_force():
    sim = Simulator()
    q = arc()
    sim.apply(Reset(q=q[0]))
    sim.apply(ExecuteTrajectory(q, np.linspace(0.0, 2.0, len(q))), 1)
    det = InteractionDetector()
    events = []
    for i in range(300):
        sim.step(5)
        if i == 100:
            sim.apply(Push(force=(6.0, 4.0, 0.0), duration=0.4), 2)
        events += det.update(sim.time, sim.external_torques(), sim.data.qpos[sim.jaco.qpos_adr], sim.data.xpos[sim.ee_body],
                             sim.tracking, lambda qq: sim.ee_jacobian(qq)[:3])
    assert [e.phase for e in events] == ["start", "end"]
    it = events[1].interaction
    assert it.cmd_id == 1 and len(it.t) == 40 and np.all(it.index == 10)
    np.testing.assert_allclose(it.force, np.tile([6.0, 4.0, 0.0], (40, 1)), atol=1e-6)
    assert np.linalg.norm(it.ee[-1] - it.ee[0]) > 0.01  # the arm yielded: the hand moved


# --- the sim service ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A real sim process (real time) on loopback zenoh; the test process listens and plays the person."""
    ep = loopback_endpoint()
    session = f"t{uuid.uuid4().hex[:8]}"
    bus = Bus(BusConfig(listen=(ep,)), session, "tester")
    bus.announce()
    rec = tmp_path_factory.mktemp("interaction")
    states = Collector()
    bus.subscribe(bus.keys.sim_state, "state", states)
    events, progress = Collector(), Collector()
    bus.subscribe(interaction_key(bus.keys), "interaction", events)
    bus.subscribe(progress_key(bus.keys), "interaction", progress)
    group = ServiceGroup()
    group.start("sim", "--session", session, "--connect", ep, "--rerun", "off", "--recordings", str(rec),
                "--viewer", "off", "--wait-for", "tester")
    assert bus.wait_for("sim", 60)
    assert states.wait(1, 30)
    yield bus, states, events, progress
    group.close()
    bus.close()


def _send(bus: Bus, cmd, cmd_id: int) -> None:
    bus.put_encoded(bus.keys.sim_cmd, "command", encode_command(cmd, cmd_id))


def _run_trajectory(bus, states, cmd_id: int, push=None, push_after: float = 0.8, seconds: float = 2.0):
    q = arc()
    _send(bus, Reset(q=q[0]), cmd_id - 1)
    assert wait_until(lambda: states.messages[-1].fields["cmd_id"] == cmd_id - 1, 10)
    _send(bus, ExecuteTrajectory(q, np.linspace(0.0, seconds, len(q))), cmd_id)
    assert wait_until(lambda: states.messages[-1].fields["cmd_id"] == cmd_id, 10)
    t0 = states.messages[-1].fields["sim_time"]
    if push is not None:
        assert wait_until(lambda: states.messages[-1].fields["sim_time"] >= t0 + push_after, 10)
        _send(bus, push, cmd_id + 1)
    end = t0 + seconds + 0.5
    assert wait_until(lambda: states.messages[-1].fields["sim_time"] >= end, 20)
    return q


@pytest.mark.slow
def test_the_sim_service_reports_a_push_during_a_trajectory_but_not_a_quiet_execution(live):
    bus, states, events, progress = live
    before, seen = len(events), len(progress)
    _run_trajectory(bus, states, 11)  # quiet: no one touches the arm
    _send(bus, Stop(), 13)
    time.sleep(0.2)
    assert len(events) == before
    q = _run_trajectory(bus, states, 21, push=Push(force=(0.0, -8.0, 0.0), duration=0.5), push_after=0.8)
    assert events.wait(before + 2, 10)
    start, end = events.messages[before:before + 2]
    assert (start.fields["phase"], end.fields["phase"]) == ("start", "end")
    assert start.fields["cmd_id"] == end.fields["cmd_id"] == 21 and end.fields["n_waypoints"] == len(q)
    it = interaction(end)
    assert 48 <= len(it.t) <= 51 and np.allclose(np.diff(it.t), 0.01)  # 100 Hz for the push's 0.5 s
    assert it.duration == pytest.approx(0.5, abs=0.021)
    # pushed 0.8 s into a 2 s trajectory of 21 waypoints (0.1 s apart): waypoint 8
    assert set(it.index.tolist()) <= {7, 8, 9}
    np.testing.assert_allclose(it.force, np.tile([0.0, -8.0, 0.0], (len(it.t), 1)), atol=1e-6)
    assert np.all(np.abs(it.tau).max(1) > 0) and np.abs(it.deviation).max() > 0.01
    np.testing.assert_allclose(it.ee[0], fk(it.q[0])[1][-1], atol=1e-6)
    # while it lasted: its samples so far every 5 samples (20 Hz), each the beginning of the whole record
    during = [interaction(m) for m in progress.messages[seen:]]
    assert 8 <= len(during) <= 10 and all(m.fields["phase"] == "progress" for m in progress.messages[seen:])
    assert [len(p.t) for p in during] == [6 + 5 * i for i in range(len(during))]
    for p in during:
        assert p.id == it.id and p.end_time is None
        np.testing.assert_array_equal(p.tau, it.tau[:len(p.t)])


@pytest.mark.slow
def test_a_touch_below_the_thresholds_is_not_an_interaction(live):
    bus, states, events, progress = live
    before, seen = len(events), len(progress)
    _run_trajectory(bus, states, 31, push=Push(force=(0.0, 0.0, 0.3), duration=0.5, mode="spring"), push_after=0.5)
    time.sleep(0.2)
    assert len(events) == before and len(progress) == seen
