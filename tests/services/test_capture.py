"""The capture service as a real process on real zenoh: segmentation, durability, late joiners, bad input, SIGKILL."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from ferl.io.format import load_trace
from ferl.sim import EEVelocity, JointVelocity, Simulator
from services.common import codec, messages
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.log import read_log
from services.common.supervisor import Collector, ServiceGroup, wait_until

DOWN = EEVelocity(v=(0.0, 0.0, -0.1), duration=0.6)


class Hub:
    """The test process as the listening peer of one session."""

    def __init__(self, recordings: Path):
        self.endpoint = loopback_endpoint()
        self.session = f"t{uuid.uuid4().hex[:8]}"
        self.bus = Bus(BusConfig(listen=(self.endpoint,)), self.session, "tester")
        self.bus.announce()
        self.recordings = recordings
        self.session_dir = recordings / self.session
        self.group = ServiceGroup()
        self.common = ["--session", self.session, "--connect", self.endpoint, "--rerun", "off",
                       "--recordings", str(recordings), "--status-period", "0.2"]

    def announcements(self) -> Collector:
        """Announced traces, each with whether its file was complete when the announcement arrived."""

        def stored(msg, key):
            path = self.session_dir / msg.fields["path"]
            return path.exists() and np.array_equal(load_trace(path).states, msg.arrays["states"])

        c = Collector(stored)
        self.bus.subscribe(self.bus.keys.traces_pattern, "trace", c)
        return c

    def start_capture(self, *args: str):
        instance = f"capture-{uuid.uuid4().hex[:6]}"
        p = self.group.start("capture", *self.common, "--instance", instance, *args)
        assert self.bus.wait_for("capture", 30, instance=instance), p.stderr()
        return p

    def status(self, service: str = "capture") -> dict:
        fields = self.bus.status(service)
        assert fields
        return fields

    def close(self) -> None:
        self.group.close()
        self.bus.close()


@pytest.fixture
def hub(tmp_path):
    h = Hub(tmp_path)
    yield h
    h.close()


def simulated_states(moves, rate: float = 100.0) -> list:
    """States of an in-process simulator: for each (command or None, seconds) in turn, at ``rate``."""
    sim = Simulator()
    out = []
    for cmd, seconds in moves:
        if cmd is not None:
            sim.apply(cmd)
        for _ in range(int(round(seconds * rate))):
            sim.step(int(sim.config.physics_rate / rate))
            out.append(sim.state())
    return out


ONE_TRACE = [(None, 0.5), (DOWN, 1.6)]


def publish(hub: Hub, states, *, start_seq: int = 0, instance: str = "fake-sim", skip=(), inject=None,
            boot: str | None = None) -> int:
    """Publish states as a sim would (seq numbers from start_seq; seqs in ``skip`` are lost)."""
    pub = hub.bus.publisher(hub.bus.keys.sim_state, "state")
    assert pub.wait_matching(20)
    seq = start_seq
    for i, s in enumerate(states):
        if inject is not None and i in inject:
            for frame in inject[i] if isinstance(inject[i], list) else [inject[i]]:
                pub.put_bytes(frame)
        if seq not in skip:
            pub.put_bytes(messages.encode_state(s, seq, instance, rate=100.0, physics_rate=500.0, boot=boot))
        seq += 1
    pub.undeclare()
    return seq


# --- end to end with the real sim -------------------------------------------------------------------
@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One real session: sim + capture processes, an automatic trace then an explicit one."""
    hub = Hub(tmp_path_factory.mktemp("recordings"))
    try:
        traces = hub.announcements()
        acks = Collector()
        hub.bus.subscribe(hub.bus.keys.capture_ack, "trace-ack", acks)
        states = Collector()
        hub.bus.subscribe(hub.bus.keys.sim_state, "state", states)
        hub.start_capture("--feature", "table", "--rerun", "save")
        hub.group.start("sim", *hub.common, "--rate", "100", "--wait-for", "capture", "--rerun", "save")
        assert hub.bus.wait_for("sim", 30)
        assert wait_until(lambda: len(states) >= 50, 20)  # half a second at rest
        k = hub.bus.keys
        hub.bus.put_encoded(k.sim_cmd, "command", messages.encode_command(EEVelocity(v=(0, 0, -0.1), duration=1.0), 1))
        assert traces.wait(1, timeout=20)
        hub.bus.put(k.capture_cmd, "capture-command", {"action": "record", "feature": "laptop", "v0": 0.8, "vn": 0.1, "id": 11})
        assert wait_until(lambda: any(a.fields["event"] == "recording" for a in acks.messages), 10)
        hub.bus.put_encoded(k.sim_cmd, "command", messages.encode_command(JointVelocity(np.array([0.3, 0, 0, 0, 0, 0, 0]), 1.0), 2))
        assert wait_until(lambda: states.messages[-1].fields["cmd_id"] == 2, 10)
        t_cmd = states.messages[-1].fields["sim_time"]
        assert wait_until(lambda: states.messages[-1].fields["sim_time"] > t_cmd + 1.6, 20)
        hub.bus.put(k.capture_cmd, "capture-command", {"action": "stop", "id": 12})
        assert traces.wait(2, timeout=20)
        assert wait_until(lambda: any(a.fields["event"] == "stored" and a.fields["cmd_id"] == 12 for a in acks.messages), 10)
        yield hub, traces, acks
    finally:
        hub.close()


@pytest.fixture(scope="module")
def recording(session):
    """The session's .rrd files, read back with rerun's own API once every service has stopped."""
    from services.common.rrd import read_session

    hub = session[0]
    hub.group.close()
    return read_session(hub.session_dir)


@pytest.mark.slow
def test_an_automatic_trace_from_rest_to_rest(session):
    _, traces, _ = session
    auto = traces.messages[0]
    f = auto.fields
    assert (f["source"], f["feature"], f["n"], f["v0"], f["vn"]) == ("auto", "table", 30, 1.0, 0.0)
    z = auto.arrays["states"][:, 90]
    assert z[0] - z[-1] == pytest.approx(0.1, abs=0.01)
    assert np.all(np.diff(z) < 1e-3)  # the EE goes down: table high -> low
    assert f["gaps"] == [] and f["end_seq"] > f["start_seq"]


def test_an_explicit_trace_between_record_and_stop_with_its_relative_values(session):
    _, traces, acks = session
    f = traces.messages[1].fields
    assert (f["source"], f["feature"], f["v0"], f["vn"], f["n"]) == ("explicit", "laptop", 0.8, 0.1, 30)
    q = traces.messages[1].arrays["states"][:, 0]
    assert q[-1] - q[0] == pytest.approx(0.3, abs=0.02)  # joint 1 turned 0.3 rad
    events = [(a.fields["event"], a.fields["cmd_id"]) for a in acks.messages]
    assert ("recording", 11) in events and ("stored", 12) in events
    stored = next(a for a in acks.messages if a.fields["cmd_id"] == 12)
    assert stored.fields["id"] == f["id"] and stored.fields["path"] == f["path"]


def test_every_trace_is_stored_durably_before_it_is_announced(session):
    hub, traces, _ = session
    assert [complete for _, _, complete in traces.items] == [True, True]
    ids = [m.fields["id"] for m in traces.messages]
    assert ids == ["0001-table", "0002-laptop"]
    assert sorted(p.stem for p in (hub.session_dir / "traces").glob("*.npz")) == ids
    log = read_log(hub.session_dir / "logs" / "capture.jsonl")
    assert [e["id"] for e in log if e["event"] == "trace-stored"] == ids


def test_a_late_joiner_fetches_every_stored_trace(session):
    hub, traces, _ = session
    late = Bus(BusConfig(connect=(hub.endpoint,)), hub.session, "late")
    try:
        assert late.wait_for("capture", 20)  # joined: capture's queryable is known once its token is
        all_traces = late.query(late.keys.capture_traces, "trace")
        assert [m.fields["id"] for m in all_traces] == [m.fields["id"] for m in traces.messages]
        for fetched, announced in zip(all_traces, traces.messages):
            np.testing.assert_array_equal(fetched.arrays["states"], announced.arrays["states"])
            assert messages.trace(fetched).v0 == announced.fields["v0"]
        assert [m.fields["id"] for m in late.query(late.keys.capture_traces + "?feature=laptop", "trace")] == ["0002-laptop"]
        (index,) = late.query(late.keys.capture_traces + "?index", "trace-index")
        assert [t["id"] for t in index.fields["traces"]] == ["0001-table", "0002-laptop"]
        laptop = messages.fetch_traces(late, "laptop")
        assert [(t.name, t.feature, t.v0, t.vn, len(t)) for t in laptop] == [("0002-laptop", "laptop", 0.8, 0.1, 30)]
    finally:
        late.close()


def test_the_session_folder_holds_its_configuration(session):
    hub, _, _ = session
    config = json.loads((hub.session_dir / "config.json").read_text())
    assert config["schema_versions"]["trace"] == codec.schema("trace").version
    assert set(config["services"]) == {"capture", "sim"}
    assert config["services"]["capture"]["config"]["capture"]["n_states"] == 30


@pytest.mark.slow
def test_the_session_is_recorded_to_rerun(session, recording):
    _, traces, _ = session
    assert {p.name for p in recording.paths} == {"sim.rrd", "capture.rrd"}
    assert len(recording.recording_ids) == 1 and recording.complete
    for k in range(1, 8):
        assert recording.count(f"world/arm/link_{k}", "Transform3D:translation") > 10
    assert recording.count("world/ee_path", "LineStrips3D:strips") > 10
    assert recording.has("world/objects/laptop") and recording.has("world/scene/table")
    for m in traces.messages:
        f = m.fields
        entity = f"world/traces/{f['feature']}/{f['id']}"
        assert recording.count(entity, "LineStrips3D:strips") == 1
        assert recording.points(entity + "/states") == f["n"]


# --- driven by a synthetic stream -------------------------------------------------------------------
@pytest.mark.slow
def test_gaps_in_the_stream_are_counted_logged_and_kept_in_the_trace(hub):
    traces = hub.announcements()
    hub.start_capture("--feature", "table")
    publish(hub, simulated_states(ONE_TRACE), skip=range(80, 85))
    assert traces.wait(1, timeout=20)
    (gap,) = traces.messages[0].fields["gaps"]
    assert (gap["after_seq"], gap["missing"], gap["kind"]) == (79, 5, "gap")
    assert traces.messages[0].fields["provenance"]["missing"] == 5
    c = hub.status()["counters"]
    assert (c["gaps"], c["lost"]) == (1, 5)
    logged = [e for e in read_log(hub.session_dir / "logs" / "capture.jsonl") if e["event"] == "gap"]
    assert [(e["after_seq"], e["missing"]) for e in logged] == [(79, 5)]


def test_bad_state_messages_are_rejected_and_counted_while_capture_keeps_working(hub):
    traces = hub.announcements()
    hub.start_capture("--feature", "table")
    states = simulated_states(ONE_TRACE)
    good = messages.encode_state(states[0], 0, "x")
    inject = {60: b"FERL\x01\x00\x00\x00garbage", 70: good.replace(b'"version":"1.1"', b'"version":"3.1"'),
              75: codec.encode("trace-ack", {"event": "stored", "id": "x", "by": "me"})}
    publish(hub, states, inject=inject)
    assert traces.wait(1, timeout=20)
    assert traces.messages[0].fields["gaps"] == []
    assert wait_until(lambda: hub.status()["counters"].get("received.state") == len(states), 10)
    c = hub.status()["counters"]
    assert (c["rejected.malformed"], c["rejected.version"], c["rejected.wrong-schema"]) == (1, 1, 1)
    assert "gaps" not in c and "lost" not in c


def test_invalid_capture_commands_are_rejected_and_acknowledged(hub):
    acks = Collector()
    hub.bus.subscribe(hub.bus.keys.capture_ack, "trace-ack", acks)
    hub.start_capture()
    hub.bus.put(hub.bus.keys.capture_cmd, "capture-command", {"action": "stop", "id": 4})
    hub.bus.zenoh.put(hub.bus.keys.capture_cmd, b"nonsense")
    assert acks.wait(1, timeout=10)
    a = acks.messages[0].fields
    assert (a["event"], a["cmd_id"]) == ("rejected", 4) and "no recording" in a["reason"]
    assert wait_until(lambda: hub.status()["counters"].get("rejected.malformed") == 1, 10)
    assert hub.status()["counters"]["rejected.invalid-command"] == 1


@pytest.mark.slow
def test_a_deleted_trace_is_withdrawn_acknowledged_and_stays_deleted_after_a_restart(hub):
    acks = Collector()
    hub.bus.subscribe(hub.bus.keys.capture_ack, "trace-ack", acks)
    traces = hub.announcements()
    capture = hub.start_capture("--feature", "table")
    publish(hub, simulated_states(ONE_TRACE * 2))
    assert traces.wait(2, timeout=20)
    first, second = (m.fields["id"] for m in traces.messages)
    k = hub.bus.keys
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "delete", "trace": first, "id": 7})
    assert wait_until(lambda: any(a.fields["event"] == "deleted" for a in acks.messages), 10)
    ack = next(a.fields for a in acks.messages if a.fields["event"] == "deleted")
    assert (ack["id"], ack["cmd_id"], ack["path"]) == (first, 7, f"deleted/traces/{first}.npz")
    assert not (hub.session_dir / "traces" / f"{first}.npz").exists()
    assert (hub.session_dir / ack["path"]).is_file()  # kept for the record, no longer served
    (index,) = hub.bus.query(k.capture_traces + "?index", "trace-index")
    assert [t["id"] for t in index.fields["traces"]] == [second]
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "delete", "trace": first, "id": 8})
    assert wait_until(lambda: any(a.fields["cmd_id"] == 8 for a in acks.messages), 10)
    again = next(a.fields for a in acks.messages if a.fields["cmd_id"] == 8)
    assert again["event"] == "rejected" and f"no stored trace {first!r}" in again["reason"]
    capture.stop()
    hub.start_capture("--feature", "table")
    assert [m.fields["id"] for m in hub.bus.query(k.capture_traces, "trace")] == [second]


@pytest.mark.slow
def test_sigkill_mid_session_loses_no_announced_trace_and_a_restart_serves_them(hub):
    traces = hub.announcements()
    capture = hub.start_capture("--feature", "table")
    states = simulated_states(ONE_TRACE * 3)
    pub = hub.bus.publisher(hub.bus.keys.sim_state, "state")
    assert pub.wait_matching(20)
    seq = 0
    for s in states:
        pub.put_bytes(messages.encode_state(s, seq, "fake-sim"))
        seq += 1
        if len(traces) >= 2:
            break  # the third trace is being recorded: kill now
    assert traces.wait(2, timeout=20)
    capture.kill()
    announced = {m.fields["id"]: m for m in traces.messages}
    for trace_id, msg in announced.items():
        stored = load_trace(hub.session_dir / msg.fields["path"])
        np.testing.assert_array_equal(stored.states, msg.arrays["states"])
    hub.start_capture("--feature", "table")
    fetched = hub.bus.query(hub.bus.keys.capture_traces, "trace")
    assert set(announced) <= {m.fields["id"] for m in fetched}
    publish(hub, simulated_states(ONE_TRACE), instance="fake-sim-2")
    assert wait_until(lambda: len(traces) > len(announced), 20)
    new_id = traces.messages[-1].fields["id"]
    assert new_id not in announced and int(new_id[:4]) > max(int(i[:4]) for i in announced)


@pytest.mark.slow
def test_bad_configuration_exits_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.capture", "--rerun", "off", "--recordings", str(tmp_path),
                        "--n-states", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "ferl serve capture: error:" in r.stderr and "n-states" in r.stderr



# --- hardening: nothing a sender or a file does stops or blinds capture ------------------------------
def unchecked(schema: str, fields: dict) -> bytes:
    """A frame that skips the sender-side schema check (what a hostile or buggy sender can put)."""
    return codec.encode(schema, fields, validate=False)


def test_an_overlong_or_newline_feature_name_is_refused_before_any_file_and_capture_keeps_working(hub):
    """Defects 1 and 5: a record of 120 or 300 characters (or "laptop\\n") used to kill capture."""
    acks = Collector()
    hub.bus.subscribe(hub.bus.keys.capture_ack, "trace-ack", acks)
    traces = hub.announcements()
    p = hub.start_capture("--no-auto")
    k = hub.bus.keys
    for i, name in enumerate(("b" * 120, "b" * 300, "laptop\n")):
        hub.bus.put_encoded(k.capture_cmd, "capture-command",
                            unchecked("capture-command", {"action": "record", "feature": name, "id": i}))
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "record", "feature": "b" * 64, "id": 7})
    publish(hub, simulated_states(ONE_TRACE))
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "stop", "id": 8})
    assert traces.wait(1, timeout=20), ([a.fields for a in acks.messages], p.stderr()[-3000:])
    assert traces.messages[0].fields["feature"] == "b" * 64 and p.running
    c = hub.status()["counters"]
    assert c["rejected.schema"] == 3 and "errors" not in c
    assert sorted(x.name for x in (hub.session_dir / "traces").iterdir()) == [f"0001-{'b' * 64}.npz"]


def test_a_trace_that_cannot_be_written_is_acknowledged_rejected_and_the_next_one_is_stored(hub):
    """A full or broken disk: the store fails, capture says so and keeps going."""
    acks = Collector()
    hub.bus.subscribe(hub.bus.keys.capture_ack, "trace-ack", acks)
    traces = hub.announcements()
    p = hub.start_capture("--no-auto")
    k, tdir = hub.bus.keys, hub.session_dir / "traces"
    tdir.rename(hub.session_dir / "traces-away")
    tdir.write_text("not a folder")  # every write into traces/ now fails with an OSError
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "record", "feature": "table", "id": 1})
    states = simulated_states(ONE_TRACE)
    seq = publish(hub, states)
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "stop", "id": 2})
    assert wait_until(lambda: any(a.fields["cmd_id"] == 2 for a in acks.messages), 20)
    failed = next(a.fields for a in acks.messages if a.fields["cmd_id"] == 2)
    assert failed["event"] == "rejected" and "Error" in failed["reason"] and len(traces) == 0
    tdir.unlink()
    (hub.session_dir / "traces-away").rename(tdir)
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "record", "feature": "table", "id": 3})
    publish(hub, states, start_seq=seq)
    hub.bus.put(k.capture_cmd, "capture-command", {"action": "stop", "id": 4})
    assert traces.wait(1, timeout=20) and p.running
    assert traces.items[0][2]  # stored completely before it was announced
    assert hub.status()["counters"]["traces.rejected"] == 1


def _npz(path: Path, members: dict[str, bytes]) -> None:
    import zipfile

    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)


def _npy_header(shape, dtype="<f8") -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def hostile_trace_files(traces_dir: Path, good: Path) -> list[str]:
    """Files an innocent user or a hostile one leaves in traces/; returns their names."""
    import io
    import json as _json
    import shutil

    from ferl.io.format import _meta_array

    def meta_bytes(meta) -> bytes:
        buf = io.BytesIO()
        np.save(buf, np.frombuffer(_json.dumps(meta).encode() if not isinstance(meta, bytes) else meta, np.uint8))
        return buf.getvalue()

    states = io.BytesIO()
    np.save(states, np.zeros((3, 97)))
    base = _json.loads(_meta_array({}).tobytes() or b"{}")
    base = {"format": "ferl.trace", "schema_version": "1.0", "order": "high_to_low", "v0": 1.0, "vn": 0.0}
    files = {
        "0002-table (copy).npz": None,  # a copy made in a file manager: not a valid trace id
        "0003-deep.npz": {"meta.npy": meta_bytes(b"[" * 100_000 + b"]" * 100_000), "states.npy": states.getvalue()},
        "0004-prov.npz": {"meta.npy": meta_bytes({**base, "provenance": 5}), "states.npy": states.getvalue()},
        "0005-feat.npz": {"meta.npy": meta_bytes({**base, "feature": 5}), "states.npy": states.getvalue()},
        "0006-huge.npz": {"meta.npy": meta_bytes(base), "states.npy": _npy_header((10**9, 97)) + bytes(800)},
        "0007-garbage.npz": b"PK\x03\x04 not really a zip",
        "notes.txt": b"the user's notes",
    }
    for name, content in files.items():
        if content is None:
            shutil.copy(good, traces_dir / name)
        elif isinstance(content, bytes):
            (traces_dir / name).write_bytes(content)
        else:
            _npz(traces_dir / name, content)
    (traces_dir / ".0008-table.npz.x1y2.tmp").write_bytes(b"half a write")
    return sorted(files)


def test_files_that_cannot_be_served_are_quarantined_and_the_rest_is_served(hub):
    """Defect 2: a copy named '0001-table (copy).npz', a deep meta, provenance: 5, feature: 5 or an
    npy header claiming 1e9 rows used to stop capture at start-up (a crash loop under compose)."""
    from ferl.features.traces import FeatureTrace
    from ferl.io.format import save_trace

    tdir = hub.session_dir / "traces"
    tdir.mkdir(parents=True)
    good = save_trace(tdir / "0001-table.npz", FeatureTrace(np.zeros((5, 97)), feature="table", name="0001-table"))
    bad = hostile_trace_files(tdir, good)
    (hub.session_dir / "config.json").write_text("[1, 2]")  # valid JSON, not a session configuration
    p = hub.start_capture()
    c = hub.status()["counters"]
    assert (c["quarantined"], c["removed_tmp"]) == (len(bad), 1) and p.running
    index = hub.bus.query(hub.bus.keys.capture_traces + "?index", "trace-index", timeout=5.0)[0].fields["traces"]
    assert [t["id"] for t in index] == ["0001-table"]
    assert sorted(x.name for x in (hub.session_dir / "quarantine" / "traces").iterdir()) == bad
    assert sorted(x.name for x in tdir.iterdir()) == ["0001-table.npz"]
    assert "capture" in json.loads((hub.session_dir / "config.json").read_text())["services"]
    assert len(list((hub.session_dir / "quarantine").glob("config.json.*"))) == 1
    events = [e for e in read_log(hub.session_dir / "logs" / "capture.jsonl") if e["event"] == "quarantined"]
    assert len(events) == len(bad) and all(e["error"] for e in events)


def test_a_spoofed_seq_jump_never_silences_the_stream(hub):
    """Defect 3: one frame with the sim's identity and seq + 1e9 used to make capture drop every real state."""
    traces = hub.announcements()
    hub.start_capture("--feature", "table")
    states = simulated_states(ONE_TRACE)
    spoof = messages.encode_state(states[30], 30 + 10**9, "fake-sim", boot="b0b0b0b0")
    small = messages.encode_state(states[100], 100 + 50, "fake-sim", boot="b0b0b0b0")
    old = messages.encode_state(states[0], 160 + 1, "fake-sim", boot="b0b0b0b0")  # seq fits, sim time does not
    acks = Collector()
    hub.bus.subscribe(hub.bus.keys.capture_ack, "trace-ack", acks)
    publish(hub, states, boot="b0b0b0b0", inject={30: spoof, 100: small, 160: old})
    assert traces.wait(1, timeout=20), ([a.fields["reason"] for a in acks.messages], hub.status()["counters"])
    assert wait_until(lambda: hub.status()["counters"].get("received.state") == len(states) + 3, 10)
    # "received" is counted as a frame is decoded, the stream verdicts once capture's loop took it: wait for those
    # (9 real states held back before the resync, resync_after = 10, and the old one)
    assert wait_until(lambda: hub.status()["counters"].get("out_of_order") == 9 + 1, 10), hub.status()["counters"]
    c = hub.status()["counters"]
    assert c["jumps"] == 1 and c["resyncs"] == 1  # +1e9 held back; +50 taken, then resynced to the real stream
    assert traces.messages[0].fields["provenance"]["boot"] == "b0b0b0b0"


def test_a_restart_with_the_same_instance_is_a_new_stream_and_a_second_sim_is_not_interleaved(hub):
    traces = hub.announcements()
    hub.start_capture("--feature", "table")
    states = simulated_states(ONE_TRACE)
    other = [messages.encode_state(s, i, "fake-sim", boot="2222222222") for i, s in enumerate(states[:100])]
    publish(hub, states, boot="1111111111", inject={i + 1: other[i] for i in range(100)})
    assert traces.wait(1, timeout=20)
    c = hub.status()["counters"]
    assert c["other_sim"] == 100 and "out_of_order" not in c and "gaps" not in c
    first = traces.messages[0].fields
    assert first["provenance"]["boot"] == "1111111111"
    time.sleep(2.5)  # the first stream is silent: a restarted sim (same instance, new boot) takes over
    publish(hub, states, boot="3333333333")
    assert traces.wait(2, timeout=20)
    c = hub.status()["counters"]
    assert c["restarts"] == 1 and "out_of_order" not in c
    assert traces.messages[1].fields["provenance"]["boot"] == "3333333333"


def test_a_second_sim_in_a_session_refuses_to_start(hub):
    hub.group.start("sim", *hub.common, "--rate", "50", "--fast")
    assert hub.bus.wait_for("sim", 30)
    second = hub.group.start("sim", *hub.common, "--rate", "50", "--fast")
    assert second.wait(60) == 2 and "already running in session" in second.stderr()


def _rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def test_hostile_frames_are_rejected_counted_and_kept_nowhere(hub):
    """Defect 4: trailing padding, a 100k-deep header, a 5,000-digit integer, wall_time NaN; frames
    of 50 MB are dropped by zenoh itself (``transport/link/rx/max_message_size`` = codec.MAX_MESSAGE)."""
    traces = hub.announcements()
    p = hub.start_capture("--feature", "table")
    states = simulated_states(ONE_TRACE)
    good = messages.encode_state(states[0], 0, "x")
    text = good[12:12 + int.from_bytes(good[8:12], "little")]
    nan = good.replace(text, text.replace(b'"wall_time":', b'"wall_time":NaN,"x":'))
    hostile = [good + bytes(16),  # trailing bytes
               good[:8] + (100_000 * 2).to_bytes(4, "little") + b"[" * 100_000 + b"]" * 100_000,
               good.replace(b'"cmd_id":-1', b'"cmd_id":' + b"9" * 5000), nan]
    rss0 = _rss(p.pid)
    pub = hub.bus.publisher(hub.bus.keys.sim_state, "state")
    assert pub.wait_matching(20)
    for _ in range(20):  # a valid frame and 50 MB of padding: beyond the transport's max_message_size
        pub.put_bytes(good + bytes(50 << 20))
    for _ in range(20):  # ... and 1 MB: beyond the state schema's max_bytes
        pub.put_bytes(good + bytes(1 << 20))
    publish(hub, states, inject={10: hostile})
    assert traces.wait(1, timeout=60)
    assert wait_until(lambda: hub.status()["counters"].get("rejected", 0) == 24, 30)
    c = hub.status()["counters"]
    assert (c["rejected.too-large"], c["rejected.malformed"]) == (20, 4) and p.running
    assert _rss(p.pid) - rss0 < 100 << 20, (_rss(p.pid) - rss0) / 1e6  # nothing of the 1 GB was kept (it took 74 -> 582 MB before)
    assert isinstance(hub.status()["info"]["latency"].get("n"), int)  # the status queryable still answers
