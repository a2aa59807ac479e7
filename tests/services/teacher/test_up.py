"""``ferl up --quick`` end to end as a real subprocess, and the teacher's teleoperation law."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from ferl.features.ground_truth import ground_truth
from ferl.features.learned import LearnedFeature
from ferl.io.format import load_traces
from services.common.rrd import read_blueprint, read_session, views_without_data
from services.common.viz import recording_id
from services.teacher.teleop import joint_error, paced, teleop_velocity

pytestmark = pytest.mark.slow  # `ferl up --quick`, the whole live system

SESSION = "uptest"


@pytest.fixture(scope="module")
def up_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("recordings")
    r = subprocess.run([sys.executable, "-m", "ferl.cli.main", "up", "--quick", "--session", SESSION,
                        "--recordings", str(root)], capture_output=True, text=True, timeout=600)
    return r, root / SESSION


def test_exits_0_and_prints_what_was_learned_and_how_to_open_it(up_run):
    r, session = up_run
    assert r.returncode == 0, r.stderr[-4000:]
    for feature in ("laptop", "table"):
        # each number next to what it means: the held-out ranking on the person's own traces (with the
        # untrained network's), MSE_norm with the untrained (1) and all-zero references
        m = re.search(rf"{feature}\s+from (\d+) traces, \S+ input \(chosen by cross-validation: [^)]+\) -> .*\n"
                      rf"\s+held-out ranking accuracy ([0-9.]+) on your own traces .*untrained network ([0-9.]+),"
                      rf" chance 0.50.*\n\s+MSE_norm ([0-9.]+) vs ground truth .*untrained network 1.000, "
                      rf"all-zero predictor ([0-9.]+)", r.stdout)
        assert m, r.stdout
        assert int(m.group(1)) == 3
        assert float(m.group(2)) > 0.8  # orders held-out traces as the person did
        assert 0.0 <= float(m.group(4)) < 1.0  # better than an untrained network
    assert f"rerun {session}/*.rrd" in r.stdout


def test_traces_were_taught_by_teleoperation_and_captured_high_to_low(up_run):
    r, session = up_run
    traces = load_traces(session / "traces")
    assert sorted(t.feature for t in traces) == ["laptop"] * 3 + ["table"] * 3
    for t in traces:
        g = ground_truth(t.feature, t.states)
        assert g[0] > g[-1] and np.mean(np.diff(g) <= 1e-9) > 0.6  # mostly decreasing, start above end
        assert t.provenance["source"] == "explicit"  # record/stop buttons
    learner_log = [json.loads(x) for x in (session / "logs" / "feature-learner.jsonl").read_text().splitlines()]
    assert [e["feature"] for e in learner_log if e["event"] == "feature-stored"] == ["laptop", "table"]
    for f in ("laptop", "table"):
        assert LearnedFeature.load(session / "features" / f"{f}.safetensors").feature == f


def test_every_service_stopped_cleanly(up_run):
    r, session = up_run
    for service in ("sim", "capture", "feature-learner", "recorder"):
        events = [json.loads(x) for x in (session / "logs" / f"{service}.jsonl").read_text().splitlines()]
        assert events[-1]["event"] == "stopped" and events[-1]["rc"] == 0, service


def test_the_session_recording_holds_arm_traces_fields_and_losses(up_run):
    r, session = up_run
    assert sorted(p.name for p in session.glob("*.rrd")) == ["capture.rrd", "feature-learner.rrd", "sim.rrd",
                                                              "teacher.rrd"]
    rec = read_session(session)
    assert rec.recording_ids == {recording_id(SESSION)} and rec.complete
    for k in range(1, 8):
        assert rec.count(f"world/arm/link_{k}", "Transform3D:translation") > 100
    strips = [e for e in rec.under("world/traces") if not e.endswith("/states")]
    assert len([e for e in strips if e.count("/") == 4]) == 6
    for f in ("laptop", "table"):
        assert rec.points(f"features/{f}/learned") == 10_000
        assert rec.points(f"features/{f}/ground_truth") == 10_000
        assert rec.count(f"training/{f}/loss", "Scalars:scalars") == 30
    assert views_without_data(read_blueprint(session / "sim.rrd"), rec) == []


def test_the_terminal_gets_one_human_line_per_taught_trace_and_no_json(up_run):
    r, session = up_run
    taught = [line for line in r.stderr.splitlines() if " taught " in line]
    assert len(taught) == 6 and any("laptop 3/3" in line for line in taught), r.stderr
    assert not [line for line in r.stderr.splitlines() if line.startswith("{")]
    events = [json.loads(x) for x in (session / "logs" / "up.jsonl").read_text().splitlines()]
    ids = [e["id"] for e in events if e["event"] == "taught"]  # the JSON twin of each line, in the log file
    assert len(ids) == 6 and all(f"trace {i}," in r.stderr for i in ids)


def test_the_session_mcap_holds_every_message_and_a_replay_rebuilds_the_traces_exactly(up_run):
    from services.common.bus import Bus, BusConfig, loopback_endpoint
    from services.common.supervisor import ServiceGroup, wait_until
    from services.session.reader import open_session

    r, session = up_run
    rec = open_session(session)
    topics = rec.topic_counts()
    assert rec.complete and topics["/sim/state"] > 1000 and topics["/joint_states"] == topics["/sim/state"]
    assert topics["/capture/trace"] == 6 and rec.session == SESSION
    assert {"/feature/laptop/model", "/feature/table/model"} <= set(topics)
    # the joint states decode with standard tools alone: mcap's ROS 2 decoder and Rerun's MCAP reader
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(session / "session.mcap", "rb") as fh:
        js = [m for _, _, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/joint_states"])]
    states = [e.message() for e in rec.files[0].entries(["/sim/state"])]
    assert len(js) == len(states) > 1000 and js[-1].position == states[-1].arrays["q"].tolist()
    info = subprocess.run([sys.executable, "-m", "rerun", "mcap", "info", str(session / "session.mcap")],
                          capture_output=True, text=True, timeout=120)
    assert info.returncode == 0 and "sensor_msgs/msg/JointState" in info.stdout, info.stderr
    assert {"capture", "sim", "feature-learner", "recorder"} <= set(rec.meta("ferl.services"))
    new = f"{SESSION}-replay"
    ep = loopback_endpoint()
    with Bus(BusConfig(listen=(ep,)), new, "tester") as bus, ServiceGroup() as group:
        common = ["--session", new, "--connect", ep, "--rerun", "off", "--recordings", str(session.parent)]
        group.start("capture", *common, "--no-auto")
        assert bus.wait_for("capture", 30)
        play = subprocess.run([sys.executable, "-m", "services.session", "play", SESSION, "--as", new, "--rate", "0",
                               "--connect", ep, "--wait-for", "capture", "--recordings", str(session.parent)],
                              capture_output=True, text=True, timeout=300)
        assert play.returncode == 0, play.stderr
        assert wait_until(lambda: len(list((session.parent / new / "traces").glob("*.npz"))) == 6, 60)
    before = {t.name: t for t in load_traces(session / "traces")}
    after = {t.name: t for t in load_traces(session.parent / new / "traces")}
    assert sorted(before) == sorted(after)
    for name, t in before.items():
        assert np.array_equal(after[name].states, t.states) and np.array_equal(after[name].timestamps, t.timestamps)
        assert (after[name].feature, after[name].v0, after[name].vn) == (t.feature, t.v0, t.vn)


def test_bad_options_are_a_clean_error():
    r = subprocess.run([sys.executable, "-m", "ferl.cli.main", "up", "--scenario", "moon"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "--scenario" in r.stderr and "default" in r.stderr


def test_an_unreadable_zenoh_config_is_a_clean_error(tmp_path):
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: ")
    r = subprocess.run([sys.executable, "-m", "ferl.cli.main", "up", "--zenoh-config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "--zenoh-config: cannot read" in r.stderr


def test_teleoperation_follows_the_path_and_corrects_the_error():
    t = np.linspace(0.0, 2.0, 201)
    q = np.outer(t, np.linspace(0.1, 0.7, 7))  # constant joint velocities
    qd = np.gradient(q, t, axis=0)
    on_path = teleop_velocity(t, q, qd, 1.0, q[100], gain=4.0)
    np.testing.assert_allclose(on_path, np.linspace(0.1, 0.7, 7), atol=1e-9)
    behind = teleop_velocity(t, q, qd, 1.0, q[100] - 0.1, gain=4.0)
    np.testing.assert_allclose(behind - on_path, 0.4, atol=1e-9)
    # continuous joints wrap: 6.2 rad and 0.0 are 0.083 rad apart
    assert abs(joint_error(np.full(7, 6.2), np.zeros(7))[0] - (6.2 - 2 * np.pi)) < 1e-12
    tp, qdp, pace = paced(t, q, pace=3.0, max_speed=1.2)
    assert pace == pytest.approx(1.2 / 0.7) and np.abs(qdp).max() == pytest.approx(1.2)
    assert tp[-1] == pytest.approx(2.0 / pace)
