"""The recorder as a real process on real zenoh: every message, exact frames, SIGKILL, resume, quarantine, write errors."""

from __future__ import annotations

import base64
import dataclasses
import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from ferl.features.traces import FeatureTrace
from ferl.sim import JointVelocity, Simulator
from ferl.state import make_states
from services.common import codec, messages
from services.common import recording as R
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.supervisor import Collector, ServiceGroup, wait_until
from services.recorder.writer import SessionWriter, WriterConfig
from services.session.reader import RecordingError, open_recording, open_session

ROOT = Path(__file__).resolve().parents[2]


def frames_of_every_kind() -> dict[str, bytes]:
    """One real frame per message kind that carries arrays (float64, float32-free ints, bytes) or none."""
    sim = Simulator()
    sim.step(10)
    st = sim.state()
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (30, 7))
    trace = FeatureTrace(states=make_states(q, np.tile([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], (30, 1))), v0=0.8, vn=0.1,
                         feature="laptop", name="0001-laptop", timestamps=np.linspace(0, 1, 30) + 1e-17,
                         provenance={"source": "explicit", "gaps": []})
    return {
        "state": messages.encode_state(st, 7, "sim-x", rate=100.0, physics_rate=500.0),
        "trace": messages.encode_trace(trace, "0001-laptop", "traces/0001-laptop.npz", stored_at=1.5),
        "command": messages.encode_command(JointVelocity(np.array([0.1, -0.2, 1e-300, 0, 0, 0, np.pi]), 0.1), 3),
        "capture-command": codec.encode("capture-command", {"action": "record", "feature": "table", "v0": 0.9, "id": 2}),
        "learned-feature": codec.encode("learned-feature", {
            "name": "laptop", "path": "features/laptop.safetensors", "n_traces": 3, "subspace": "36d",
            "format": "safetensors", "version": 1, "mse_norm": 0.125, "input_indices": [0, 1, 96]}, {"model": np.frombuffer(bytes(range(256)) * 3, np.uint8)}),
    }


def write(tmp_path, frames: dict[str, bytes], **config) -> Path:
    w = SessionWriter(tmp_path, "s", WriterConfig(fsync=False, **config))
    for name, payload in frames.items():
        w.write_frame(f"ferl/s/{name}", payload, time.time_ns(), time.time_ns())
    w.close()
    return tmp_path / "session.mcap"


def test_every_kind_is_stored_in_its_encoding_and_rebuilt_byte_for_byte(tmp_path):
    frames = frames_of_every_kind()
    w = SessionWriter(tmp_path, "s", WriterConfig(fsync=False))
    for name, payload in frames.items():
        assert w.write_frame(f"ferl/s/{name}", payload, time.time_ns()) == name
    text = b'{"schema": "capture-command","version":"1.1","fields":{"action":"stop","id":5},"arrays":{}}'
    # valid, but its padding is not zeros: no record rebuilds it, so the raw frame is kept too
    odd = b"FERL\x01\x00\x00\x00" + len(text).to_bytes(4, "little") + text + b"\x07" * (-(12 + len(text)) % 8)
    assert codec.decode(odd).fields["action"] == "stop"
    w.write_frame("ferl/s/odd", odd, time.time_ns())
    w.close()
    assert w.not_round_trip == 1
    rec = open_session(tmp_path)
    got = {e.key: e for e in rec.entries() if e.bus}
    for name, payload in {**frames, "odd": odd}.items():
        assert got[name].frame() == payload, name
    assert {e.key: e.encoding for e in got.values()} == {
        "state": "cdr", "trace": "cdr", "command": "cdr", "learned-feature": "cdr", "capture-command": "json", "odd": "json"}
    assert got["capture-command"].record() == {"key": "capture-command", "frame": codec.decode(frames["capture-command"]) and
                                               orjson.loads(frames["capture-command"][12:].rstrip(b"\x00"))}


def test_topics_are_session_independent_and_traces_share_one_channel(tmp_path):
    frames = frames_of_every_kind()
    w = SessionWriter(tmp_path, "up-20261222-122306-88a2", WriterConfig(fsync=False))
    p = "ferl/up-20261222-122306-88a2"
    for i in range(20):
        w.write_frame(f"{p}/capture/trace/{i:04d}-laptop", frames["trace"], time.time_ns())
    w.write_frame(f"{p}/sim/state", frames["state"], time.time_ns())
    w.close()
    with open(tmp_path / "session.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    topics = sorted(c.topic for c in summary.channels.values())
    assert topics == ["/capture/trace", "/joint_states", "/sim/state"]
    assert meta["ferl.recording"]["session"] == "up-20261222-122306-88a2" and meta["ferl.recording"]["format_version"] == "2.0"
    keys = [e.key for e in open_session(tmp_path).entries(["/capture/trace"])]
    assert keys == [f"capture/trace/{i:04d}-laptop" for i in range(20)]


def test_standard_readers_decode_the_joint_state_and_the_full_state_without_ferl(tmp_path):
    """Only mcap, its ROS 2 decoder and rosbags: what Foxglove-like tools see."""
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    frames = frames_of_every_kind()
    path = write(tmp_path, {"sim/state": frames["state"], "capture/trace/0001-laptop": frames["trace"]})
    st = codec.decode(frames["state"])
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        decoded = {c.topic: (s, m) for s, c, _, m in reader.iter_decoded_messages()}
    js_schema, js = decoded["/joint_states"]
    assert (js_schema.name, js_schema.encoding) == ("sensor_msgs/msg/JointState", "ros2msg")
    assert js.name == ["j1", "j2", "j3", "j4", "j5", "j6", "j7"] and js.header.frame_id == ""
    assert js.position == st.arrays["q"].tolist() and js.velocity == st.arrays["dq"].tolist()
    assert js.effort == st.arrays["tau"].tolist()
    full_schema, full = decoded["/sim/state"]
    assert full_schema.name == "ferl_msgs/msg/State" and full.key == "sim/state"
    assert full.q == st.arrays["q"].tolist() and full.pos == st.arrays["pos"].ravel().tolist()
    assert orjson.loads(full.header)["fields"]["seq"] == 7 and list(full.frame) == []
    trace = decoded["/capture/trace"][1]
    assert np.array_equal(np.reshape(trace.states, (30, 97)), codec.decode(frames["trace"]).arrays["states"])
    # rosbags' CDR deserialiser, with the definitions embedded in the file
    store = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            if schema.name.startswith("ferl_msgs/"):
                store.register(get_types_from_msg(schema.data.decode(), schema.name))
            msg = store.deserialize_cdr(message.data, schema.name)
            if channel.topic == "/joint_states":
                assert np.array_equal(msg.position, st.arrays["q"]) and list(msg.name) == list(R.JOINT_NAMES)
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == message.publish_time
            elif channel.topic == "/sim/state":
                assert np.array_equal(msg.tau_ext, st.arrays["tau_ext"])


def test_rerun_mcap_cli_reads_a_recording(tmp_path):
    """A second, independent MCAP implementation (Rust, shipped with the rerun-sdk pin) checks the file."""
    path = write(tmp_path, {"sim/state": frames_of_every_kind()["state"]})
    r = subprocess.run([sys.executable, "-m", "rerun", "mcap", "info", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "/sim/state" in r.stdout and "/joint_states" in r.stdout and "zstd" in r.stdout
    assert "sensor_msgs/msg/JointState" in r.stdout and "ferl_msgs/msg/State" in r.stdout


def test_the_fast_mcap_file_reads_back_like_the_mcap_writers(tmp_path):
    """Indexed reading, streaming reading with CRCs, statistics and metadata of McapFile's output."""
    from mcap.stream_reader import StreamReader

    frames = frames_of_every_kind()
    w = SessionWriter(tmp_path, "s", WriterConfig(fsync=False, chunk_bytes=4096))
    for i in range(300):
        w.write_frame("ferl/s/sim/state", frames["state"], 1_000 + i, 2_000 + i)
        if w.due() == 0:
            w.flush()
    w.add_metadata("extra", {"a": "b"})
    w.close()
    with open(tmp_path / "session.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs = list(reader.iter_messages(topics=["/joint_states"], log_time_order=True, reverse=True))
        assert [m.log_time for _, _, m in msgs] == list(range(1_299, 999, -1))
        assert summary.statistics.message_count == 600 and len(summary.chunk_indexes) > 10
        assert {m.name for m in reader.iter_metadata()} == {"ferl.recording", "extra"}
        assert len(list(reader.iter_attachments())) == len(codec.schemas())
        fh.seek(0)
        records = list(StreamReader(fh, validate_crcs=True).records)
    assert sum(type(r).__name__ == "Message" for r in records) == 600


def test_a_legacy_1_0_recording_still_reads_and_replays_its_exact_frames():
    import hashlib

    d = ROOT / "tests" / "data" / "legacy-1.0"
    expected = json.loads((d / "frames.json").read_text())
    rec = open_session(d)
    assert rec.format_versions == ["1.0"] and rec.complete
    got = [e for e in rec.entries() if e.bus]
    assert [hashlib.sha256(e.frame()).hexdigest() for e in got] == [x["sha256"] for x in expected]
    assert [e.message().fields["seq"] for e in got if e.schema == "state"] == list(range(60))
    assert {e.topic for e in rec.entries()} >= {"/sim/state", "/capture/trace", "/recorder/quarantine"}
    assert [e.key for e in got if e.topic == "/capture/trace"] == ["capture/trace/0001-laptop"]
    from services.session.summary import channel_infos

    checked, quick = channel_infos(rec), channel_infos(rec, check=False)
    assert [(c.topic, c.messages, c.seq_gaps, c.invalid) for c in checked] == \
        [(c.topic, c.messages, c.seq_gaps, c.invalid) for c in quick]
    assert {c.topic: c.messages for c in checked}["/sim/state"] == 60


def test_a_flood_of_keys_or_versions_costs_its_own_budget_and_never_starves_the_rest(tmp_path):
    frames = frames_of_every_kind()
    status = codec.encode("service-status", {"service": "x", "instance": "x", "session": "s", "pid": 1,
                                             "state": "ready", "uptime": 1.0, "counters": {}})
    w = SessionWriter(tmp_path, "s", WriterConfig(fsync=False, max_channels=100, max_channels_per_pattern=16,
                                                   max_schemas=20))
    undeclared = [w.write_frame(f"ferl/s/flood/k{i}", frames["capture-command"], time.time_ns()) for i in range(200)]
    statuses = [w.write_frame(f"ferl/s/status/svc{i}", status, time.time_ns()) for i in range(200)]
    assert undeclared.count("capture-command") == 16 and undeclared.count("dropped") == 184
    assert statuses.count("service-status") == 16
    text = frames["capture-command"][12:].rstrip(b"\x00")
    for minor in range(2, 40):  # distinct minor versions on a declared key: one schema each
        t = text.replace(b'"version":"1.1"', b'"version":"1.%d"' % minor)
        payload = b"FERL\x01\x00\x00\x00" + len(t).to_bytes(4, "little") + t + bytes(-(12 + len(t)) % 8)
        w.write_frame("ferl/s/capture/cmd", payload, time.time_ns())
    assert len(w._schema_keys) == 20
    # what the session's own services send still finds its channel
    assert w.write_frame("ferl/s/sim/state", frames["state"], time.time_ns()) == "state"
    assert w.write_frame("ferl/s/feature/laptop/model", frames["learned-feature"], time.time_ns()) == "learned-feature"
    assert w.write_frame("ferl/s/capture/cmd", frames["capture-command"], time.time_ns()) == "capture-command"
    limits = sorted((e["limit"], e.get("pattern")) for e in w.events if e["event"] == "limit")
    assert limits == [("channels-per-pattern", "status/[^/]+"), ("channels-per-pattern", "undeclared"),
                      ("schemas", None)]  # each said once
    w.close()
    assert w.drops.total == 184 + 184 + (38 - (20 - 2))  # two schemas were there before the versions came
    rec = open_session(tmp_path)
    assert {"/sim/state", "/feature/laptop/model", "/capture/cmd"} <= set(rec.topics())


def test_quarantined_frames_keep_their_bytes_within_the_budget(tmp_path):
    w = SessionWriter(tmp_path, "s", WriterConfig(fsync=False, quarantine_bytes=3000))
    for i in range(5):
        assert w.write_frame("ferl/s/sim/cmd", b"\xff" * 1000, time.time_ns()) == "quarantine"
    w.close()
    q = [e.record() for e in open_session(tmp_path).entries([R.QUARANTINE])]
    assert [("frame_base64" in x) for x in q] == [True, True, True, False, False]
    assert all(x["size"] == 1000 and x["reason"] == "malformed" for x in q)


def test_the_log_splits_by_size_each_split_complete_and_a_budget_removes_the_oldest(tmp_path):
    w = SessionWriter(tmp_path, "s", WriterConfig(fsync=False, split_bytes=1 << 20, budget_bytes=3 << 20, chunk_bytes=64 << 10))
    st, n, rng = Simulator().state(), 0, np.random.default_rng(0)
    for i in range(16000):  # random joint values: about 0.4 kB a state once compressed
        s = dataclasses.replace(st, q=rng.uniform(-3, 3, 7), dq=rng.uniform(-1, 1, 7), tau=rng.uniform(-9, 9, 7),
                                tau_ext=rng.uniform(-9, 9, 7))
        w.write_frame("ferl/s/sim/state", messages.encode_state(s, i, "sim-x"), 1_000_000 + i)
        n += 1
        if w.due() == 0:
            w.flush()
    for e in w.events:
        w.write_local(R.EVENTS, e, 2_000_000)
    w.close()
    splits = R.split_files(tmp_path)
    assert len(splits) >= 2 and splits[0][0] > 0  # the oldest were removed
    removed = [e for e in w.events if e["event"] == "split-removed"]
    assert removed and removed[0]["file"] == "session.mcap" and w.splits_removed == len(removed)
    assert sum(p.stat().st_size for _, p in splits) <= 3 << 20
    for _, p in splits:
        assert open_recording(p).complete  # each split alone is a complete, indexed file
    rec = open_session(tmp_path)
    seqs = [e.message().fields["seq"] for e in rec.entries(["/sim/state"])]
    assert seqs == list(range(seqs[0], n))  # what is kept is contiguous up to the end


class Hub:
    def __init__(self, recordings: Path):
        self.endpoint = loopback_endpoint()
        self.session = f"r{uuid.uuid4().hex[:8]}"
        self.bus = Bus(BusConfig(listen=(self.endpoint,)), self.session, "tester")
        self.recordings = recordings
        self.path = recordings / self.session / "session.mcap"
        self.group = ServiceGroup()
        self.common = ["--session", self.session, "--connect", self.endpoint, "--rerun", "off",
                       "--recordings", str(recordings), "--status-period", "0.2"]
        self.states = Collector()
        self.bus.subscribe(self.bus.keys.sim_state, "state", self.states)

    def recorder(self, *args: str, instance: str | None = None):
        instance = instance or f"rec-{uuid.uuid4().hex[:6]}"
        p = self.group.start("recorder", *self.common, "--instance", instance, *args)
        assert self.bus.wait_for("recorder", 30, instance=instance), p.stderr()
        return p

    def status(self, service: str = "recorder") -> dict:
        return self.bus.status(service)

    def close(self) -> None:
        self.group.close()
        self.bus.close()


@pytest.fixture
def hub(tmp_path):
    h = Hub(tmp_path)
    yield h
    h.close()


def state_seqs(rec) -> list[int]:
    return [e.message().fields["seq"] for e in rec.entries(["/sim/state"])]


def test_sigkill_loses_at_most_the_last_chunk_and_a_restarted_recorder_carries_on(hub):
    rec = hub.recorder("--chunk-seconds", "0.2")
    sim = hub.group.start("sim", *hub.common, "--rate", "100", "--wait-for", "recorder")
    assert hub.bus.wait_for("sim", 30)
    assert wait_until(lambda: len(hub.states) >= 150, 30)
    seq_at_kill = hub.states.messages[-1].fields["seq"]
    rec.kill()
    with pytest.raises(RecordingError, match="cut"):
        open_recording(hub.path)
    survived = state_seqs(open_recording(hub.path, allow_cut=True))
    assert survived == list(range(len(survived)))  # from the first state on, nothing missing
    lost = seq_at_kill + 1 - len(survived)
    assert 0 <= lost <= 100  # at most 1 s of states: the chunk in progress (0.2 s) and what was still queued
    hub.recorder("--chunk-seconds", "0.2")  # restarted: copies what survived, then records on
    n = len(hub.states)
    assert wait_until(lambda: len(hub.states) >= n + 100, 30)
    hub.group.interrupt(30)
    assert sim.wait(5) == 0
    final = open_recording(hub.path)
    assert final.complete and not hub.path.with_name("session.mcap.resume").exists()
    seqs = state_seqs(final)
    assert seqs[: len(survived)] == survived and seqs[-1] > seq_at_kill + 100
    assert sorted(seqs) == seqs and len(set(seqs)) == len(seqs)


def test_invalid_frames_are_quarantined_byte_for_byte_and_the_recorder_goes_on(hub):
    hub.recorder()
    garbage = [b"", b"FERL\x01\x00\x00\x00\xff\xff\xff\x7f", b"\x00" * 40]
    for g in garbage:
        hub.bus.zenoh.put(hub.bus.keys.capture_cmd, g)
    # a well-formed frame whose fields break the schema: recorded as the bus carried it (receivers reject it)
    explode = codec.encode("capture-command", {"action": "explode"}, validate=False)
    hub.bus.zenoh.put(hub.bus.keys.capture_cmd, explode)
    hub.bus.put(hub.bus.keys.capture_cmd, "capture-command", {"action": "stop", "id": 9})
    assert wait_until(lambda: hub.status().get("counters", {}).get("quarantined", 0) == len(garbage), 10)
    assert wait_until(lambda: hub.status().get("counters", {}).get("recorded", 0) >= 2, 10)
    hub.group.interrupt(30)
    rec = open_session(hub.path.parent)
    q = [e.record() for e in rec.entries([R.QUARANTINE])]
    assert [base64.b64decode(x["frame_base64"]) for x in q] == garbage
    assert [x["reason"] for x in q] == ["malformed"] * 3 and all(x["key"].endswith("capture/cmd") for x in q)
    cmds = list(rec.entries(["/capture/cmd"]))
    assert [e.frame() for e in cmds][0] == explode
    with pytest.raises(codec.SchemaViolation):
        cmds[0].message()
    assert cmds[1].message().fields == {"action": "stop", "id": 9}
    info = subprocess.run([sys.executable, "-m", "services.session", "info", hub.session, "--recordings",
                           str(hub.recordings)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    row = next(x for x in info.stdout.splitlines() if x.startswith("/capture/cmd "))
    assert row.split()[3] == "2" and row.split()[6] == "1"  # two messages, one a receiver rejects


def test_a_write_error_is_reported_in_status_and_what_was_written_before_is_kept(hub):
    """A file-size limit (EFBIG, as a full disk gives ENOSPC): the recorder reports it, keeps
    serving, never blocks the sim, and what it wrote before the error is recoverable."""
    limit = 120_000
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (%d, %d)); "
            "from services.recorder.__main__ import main; sys.exit(main(sys.argv[1:]))" % (limit, limit))
    instance = "rec-limited"
    p = subprocess.Popen([sys.executable, "-c", code, *hub.common, "--instance", instance, "--chunk-seconds", "0.2"],
                         cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        assert hub.bus.wait_for("recorder", 30, instance=instance)
        # BLOCK: this test is about the recorder's write error, not about states a loaded machine drops in transit
        hub.group.start("sim", *hub.common, "--rate", "500", "--wait-for", "recorder", "--state-congestion", "block")
        assert wait_until(lambda: hub.status().get("info", {}).get("writing") == "error", 60)
        st = hub.status()
        assert st["state"] == "error" and "File too large" in st["info"]["error"] and str(hub.path) in st["info"]["error"]
        n = len(hub.states)
        assert wait_until(lambda: len(hub.states) > n + 200, 10)  # the sim goes on
        p.send_signal(2)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1 and '"write-error"' in err
    r = subprocess.run([sys.executable, "-m", "services.session", "recover", hub.session, "--recordings",
                        str(hub.recordings)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    seqs = state_seqs(open_recording(hub.path))
    assert len(seqs) > 50 and seqs == list(range(len(seqs)))


def session_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.session", *args], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)


def test_a_second_recorder_of_the_session_is_refused_and_the_first_records_on(hub):
    first = hub.recorder()
    sim = hub.group.start("sim", *hub.common, "--rate", "100", "--wait-for", "recorder")
    assert hub.bus.wait_for("sim", 30) and wait_until(lambda: len(hub.states) >= 50, 30)
    second = subprocess.run([sys.executable, "-m", "services.recorder", *hub.common, "--instance", "rec-second"],
                            capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert second.returncode == 2 and "Traceback" not in second.stderr
    assert "another recorder" in second.stderr and "--session" in second.stderr, second.stderr
    # also from another recordings folder (a recorder elsewhere on the bus): liveliness says who records
    other = subprocess.run([sys.executable, "-m", "services.recorder", *hub.common[:-4], "--recordings",
                            str(hub.recordings / "elsewhere"), "--instance", "rec-third"],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert other.returncode == 2 and "alive on the bus" in other.stderr, other.stderr
    n = len(hub.states)
    assert wait_until(lambda: len(hub.states) > n + 50, 30) and first.running
    codes = hub.group.interrupt(30)
    assert codes["recorder"] == 0 and sim.wait(5) == 0
    seqs = state_seqs(open_session(hub.path.parent))
    assert seqs == list(range(len(seqs))) and len(seqs) > n  # one writer, nothing lost, nothing interleaved


def test_a_live_recording_reads_as_recording_and_a_killed_one_as_cut(hub):
    rec = hub.recorder("--chunk-seconds", "0.2")
    hub.group.start("sim", *hub.common, "--rate", "100", "--wait-for", "recorder")
    assert hub.bus.wait_for("sim", 30) and wait_until(lambda: len(hub.states) >= 100, 30)
    ls = session_cli("ls", "--recordings", str(hub.recordings))
    assert next(x for x in ls.stdout.splitlines() if x.startswith(hub.session)).endswith(" recording"), ls.stdout
    info = session_cli("info", hub.session, "--recordings", str(hub.recordings))
    assert info.returncode == 0 and "recording: recorder rec-" in info.stdout and "/sim/state" in info.stdout, info.stderr
    rec.kill()
    ls = session_cli("ls", "--recordings", str(hub.recordings))
    assert next(x for x in ls.stdout.splitlines() if x.startswith(hub.session)).endswith(" cut"), ls.stdout
    info = session_cli("info", hub.session, "--recordings", str(hub.recordings))
    assert info.returncode == 2 and len(info.stderr.strip().splitlines()) == 1
    at, size = map(int, info.stderr.split("cut at byte ")[1].split(":")[0].split(" of "))
    assert 0 < at <= size == hub.path.stat().st_size
    assert f"ferl session recover {hub.session} --recordings {hub.recordings}" in info.stderr


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


@pytest.mark.slow
def test_a_flood_of_keys_and_huge_frames_costs_its_budget_and_the_sim_is_still_recorded(hub):
    """66,000 small valid messages on distinct keys, then 120 undecodable 8 MiB frames."""
    import zenoh

    rec = hub.recorder()
    hub.group.start("sim", *hub.common, "--rate", "100", "--wait-for", "recorder")
    assert hub.bus.wait_for("sim", 30) and wait_until(lambda: len(hub.states) >= 50, 30)
    before, peak = rss_mb(rec.pid), 0.0
    small = codec.encode("capture-command", {"action": "stop", "id": 1})
    block = zenoh.CongestionControl.BLOCK
    for i in range(66_000):
        hub.bus.zenoh.put(f"{hub.bus.keys.prefix}/flood/k{i}", small, congestion_control=block)
        if i % 3000 == 0:
            peak = max(peak, rss_mb(rec.pid))
    junk = bytes(range(256)) * (8 << 12)  # 8 MiB, not a ferl frame
    for i in range(120):
        hub.bus.zenoh.put(hub.bus.keys.capture_cmd, junk, congestion_control=block)
        if i % 4 == 0:
            peak = max(peak, rss_mb(rec.pid))
    n = len(hub.states)
    assert wait_until(lambda: len(hub.states) > n + 100, 30) and rec.running
    peak = max(peak, rss_mb(rec.pid))
    assert peak < before + 300, (before, peak)
    st = hub.status()
    assert st["state"] == "ready" and st["counters"]["dropped"] >= 66_000 - 64
    codes = hub.group.interrupt(60)
    assert codes["recorder"] == 0
    session = open_session(hub.path.parent)
    seqs = state_seqs(session)
    assert seqs == list(range(len(seqs))) and len(seqs) > n  # the sim's states, all of them, throughout
    drops = [e.record() for e in session.entries([R.DROPPED])]
    assert sum(d["count"] for d in drops if d["reason"] == "channels") >= 66_000 - 64
    quarantined = [e.record() for e in session.entries([R.QUARANTINE])]
    assert all("frame_base64" not in q and base64.b64decode(q["head_base64"]) == junk[:4096] for q in quarantined)
    assert len(quarantined) + sum(d["count"] for d in drops if d["reason"].startswith("queue")) == 120
    assert [e.record()["limit"] for e in session.entries([R.EVENTS])].count("channels-per-pattern") == 1
