"""The sim service as a real process on real zenoh (loopback): state stream, commands, rejections, shutdown."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import uuid

import numpy as np
import pytest

from ferl.sim import EEVelocity, ExecuteTrajectory, HOME
from ferl.state import make_states
from services.common import codec, messages
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.log import read_log
from services.common.supervisor import Collector, ServiceGroup, wait_until


@pytest.fixture
def hub(tmp_path):
    """The test process as the listening peer; services connect to it."""
    ep = loopback_endpoint()
    session = f"t{uuid.uuid4().hex[:8]}"
    bus = Bus(BusConfig(listen=(ep,)), session, "tester")
    bus.announce()
    common = ["--session", session, "--connect", ep, "--rerun", "off", "--recordings", str(tmp_path),
              "--status-period", "0.2"]
    group = ServiceGroup()
    yield bus, common, group, tmp_path / session
    group.close()
    bus.close()


def _status(bus: Bus, service: str) -> dict:
    fields = bus.status(service)
    assert fields, f"no status from {service}"
    return fields


@pytest.mark.slow
def test_publishes_a_contiguous_stream_of_full_raw_states(hub):
    bus, common, group, _ = hub
    states = Collector()
    bus.subscribe(bus.keys.sim_state, "state", states)
    group.start("sim", *common, "--rate", "100", "--wait-for", "tester")
    assert states.wait(60, timeout=30)
    msgs = states.messages[:60]
    seqs = [m.fields["seq"] for m in msgs]
    assert seqs == list(range(60))
    np.testing.assert_allclose(np.diff([m.fields["sim_time"] for m in msgs]), 0.01, atol=1e-9)
    m = msgs[-1]
    assert m.fields["rate"] == 100.0 and m.fields["physics_rate"] == 500.0 and m.fields["step"] == 300
    np.testing.assert_allclose(m.arrays["q"], HOME, atol=1e-5)
    np.testing.assert_allclose(messages.state_vector(m), make_states(m.arrays["q"], m.arrays["objects"]), atol=1e-12)
    assert set(m.arrays) == {"q", "dq", "tau", "tau_ext", "fingers", "rot", "pos", "objects"}


@pytest.mark.slow
def test_teleoperation_commands_move_the_arm_and_are_echoed(hub):
    bus, common, group, _ = hub
    states = Collector()
    bus.subscribe(bus.keys.sim_state, "state", states)
    group.start("sim", *common, "--rate", "50", "--fast", "--wait-for", "tester")
    assert bus.wait_for("sim", 30)
    assert states.wait(5)
    start = states.messages[-1].arrays["pos"][6].copy()
    bus.put_encoded(bus.keys.sim_cmd, "command", messages.encode_command(EEVelocity(v=(0, 0, -0.1), duration=1.0), 7))
    assert wait_until(lambda: any(m.fields["cmd_id"] == 7 for m in states.messages[-5:]), 20)
    echoed = next(m for m in states.messages if m.fields["cmd_id"] == 7)
    assert wait_until(lambda: states.messages[-1].fields["sim_time"] > echoed.fields["sim_time"] + 2.0, 20)
    last = states.messages[-1]
    assert not last.fields["cmd_active"]
    np.testing.assert_allclose(last.arrays["pos"][6] - start, [0, 0, -0.1], atol=0.01)
    assert _status(bus, "sim")["counters"]["commands.ee_velocity"] == 1


@pytest.mark.slow
def test_bad_commands_are_rejected_and_counted_while_the_sim_keeps_working(hub):
    bus, common, group, _ = hub
    states = Collector()
    bus.subscribe(bus.keys.sim_state, "state", states)
    group.start("sim", *common, "--rate", "50", "--fast", "--wait-for", "tester")
    assert bus.wait_for("sim", 30)
    k = bus.keys.sim_cmd
    good = messages.encode_command(EEVelocity(v=(0.05, 0, 0), duration=0.5), 3)
    bus.zenoh.put(k, b"\x00garbage")
    bus.zenoh.put(k, good.replace(b'"version":"1.0"', b'"version":"2.0"'))
    bus.zenoh.put(k, codec.encode("trace-ack", {"event": "stored", "id": "x", "by": "me"}))
    backwards = ExecuteTrajectory(np.tile(HOME, (2, 1)), times=(1.0, 2.0)).parts()
    backwards[1]["times"] = np.array([2.0, 1.0])  # schema-valid, but not a valid trajectory
    bus.put(k, "command", {**backwards[0], "id": 2}, backwards[1])
    bus.put_encoded(k, "command", good)
    assert wait_until(lambda: states.messages and states.messages[-1].fields["cmd_id"] == 3, 20)
    c = _status(bus, "sim")["counters"]
    assert (c["rejected.malformed"], c["rejected.version"], c["rejected.wrong-schema"], c["rejected.invalid-command"]) == (1, 1, 1, 1)
    assert c["rejected"] == 4 and c["commands.ee_velocity"] == 1


@pytest.mark.slow
def test_sigterm_stops_with_a_final_status_and_a_log(hub):
    bus, common, group, session_dir = hub
    statuses = Collector()
    bus.subscribe(bus.keys.status("sim"), "service-status", statuses)
    sim = group.start("sim", *common, "--rate", "100")
    assert bus.wait_for("sim", 30)
    sim.signal(signal.SIGTERM)
    assert sim.wait(20) == 0
    assert wait_until(lambda: statuses.messages and statuses.messages[-1].fields["state"] == "stopped", 10)
    events = [e["event"] for e in read_log(session_dir / "logs" / "sim.jsonl")]
    assert events[0] == "starting" and "ready" in events and events[-1] == "stopped"
    assert bus.alive("sim") == []


@pytest.mark.slow
def test_a_second_signal_while_stopping_does_not_hang(hub):
    bus, common, group, _ = hub
    sim = group.start("sim", *common, "--rate", "100")
    assert bus.wait_for("sim", 30)
    for _ in range(5):
        sim.popen.send_signal(signal.SIGTERM)
    sim.popen.send_signal(signal.SIGINT)
    assert sim.wait(20) == 0


@pytest.mark.slow
def test_fast_mode_at_1_khz_runs_to_max_time_on_its_own(hub):
    bus, common, group, session_dir = hub
    states = Collector()
    bus.subscribe(bus.keys.sim_state, "state", states)
    sim = group.start("sim", *common, "--rate", "1000", "--fast", "--max-time", "1.0", "--wait-for", "tester")
    assert sim.wait(60) == 0
    assert wait_until(lambda: len(states) >= 1000, 10)
    msgs = states.messages
    assert [m.fields["seq"] for m in msgs] == list(range(1000))
    assert msgs[-1].fields["sim_time"] == pytest.approx(1.0) and msgs[-1].fields["physics_rate"] == 1000.0
    assert "state" in json.loads((session_dir / "config.json").read_text())["schema_versions"]


@pytest.mark.parametrize("args, message", [
    (["--rate", "3000"], "--rate"),
    (["--rate", "300"], "must divide the physics rate"),
    (["--mode", "client"], "--connect"),
    (["--session", "a/b"], "--session"),
    (["--listen", "localhost"], "endpoint like"),
])
@pytest.mark.slow
def test_bad_configuration_exits_2_with_a_clear_message(tmp_path, args, message):
    r = subprocess.run([sys.executable, "-m", "services.sim", "--rerun", "off", "--recordings", str(tmp_path), *args],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "ferl serve sim: error:" in r.stderr and message in r.stderr


def test_help_and_ferl_serve(capsys):
    r = subprocess.run([sys.executable, "-m", "services.sim", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--rate" in r.stdout and "--rerun" in r.stdout
    from ferl.cli.main import main

    with pytest.raises(SystemExit) as info:
        main(["serve", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "Available: sim, capture, feature-learner" in " ".join(out.split())
    with pytest.raises(SystemExit) as info:  # a usage error
        main(["serve", "no-such-service"])
    assert info.value.code == 2
