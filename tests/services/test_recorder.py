"""The recorder as a real process on real zenoh: every message, exact frames, SIGKILL, resume, quarantine, write errors."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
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
from services.session.reader import RecordingError, open_recording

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


def test_every_kind_of_frame_is_stored_as_json_and_rebuilt_byte_for_byte(tmp_path):
    frames = frames_of_every_kind()
    w = SessionWriter(tmp_path / "session.mcap", "s", WriterConfig(fsync=False))
    for name, payload in frames.items():
        assert w.write_frame(f"ferl/s/{name}", payload, time.time_ns()) == name
    text = b'{"schema": "capture-command","version":"1.0","fields":{"action":"stop","id":5},"arrays":{}}'
    # valid, but its padding is not zeros: no record rebuilds it, so the raw frame is kept too
    odd = b"FERL\x01\x00\x00\x00" + len(text).to_bytes(4, "little") + text + b"\x07" * (-(12 + len(text)) % 8)
    assert codec.decode(odd).fields["action"] == "stop"
    w.write_frame("ferl/s/odd", odd, time.time_ns())
    w.close()
    assert w.not_round_trip == 1
    rec = open_recording(tmp_path / "session.mcap")
    got = {e.topic.rsplit("/", 1)[-1]: e for e in rec.entries()}
    for name, payload in {**frames, "odd": odd}.items():
        assert got[name].frame() == payload, name
    state = got["state"].record()
    assert state["values"]["q"] == codec.decode(frames["state"]).arrays["q"].tolist()  # plain JSON numbers
    assert "frame_base64" not in state and "frame_base64" in got["odd"].record()


def test_a_standard_mcap_reader_finds_the_joint_angles_and_their_schema_without_ferl(tmp_path):
    """Only the mcap package and json: what a tool that knows MCAP + JSON Schema sees."""
    frames = frames_of_every_kind()
    w = SessionWriter(tmp_path / "session.mcap", "s", WriterConfig(fsync=False))
    w.write_frame("ferl/s/sim/state", frames["state"], time.time_ns())
    w.close()
    with open(tmp_path / "session.mcap", "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ferl"
        ((schema, channel, message),) = list(reader.iter_messages())
        attachments = {a.name for a in reader.iter_attachments()}
    assert (schema.name, schema.encoding, channel.message_encoding) == (f"ferl.state/{codec.schema('state').version}", "jsonschema", "json")
    doc = json.loads(schema.data)
    assert doc["properties"]["values"]["properties"]["q"] == {
        "type": "array", "items": {"type": "number"}, "description": "joint angles (rad, unwrapped)"}
    assert doc["properties"]["values"]["properties"]["pos"]["items"]["type"] == "array"  # (links, 3)
    q = json.loads(message.data)["values"]["q"]
    assert len(q) == 7 and all(isinstance(x, float) for x in q)
    assert "schemas/state.json" in attachments


def test_rerun_mcap_cli_reads_a_recording(tmp_path):
    """A second, independent MCAP implementation (Rust, shipped with the rerun-sdk pin) checks the file."""
    w = SessionWriter(tmp_path / "session.mcap", "s", WriterConfig(fsync=False))
    w.write_frame("ferl/s/sim/state", frames_of_every_kind()["state"], time.time_ns())
    w.close()
    r = subprocess.run([sys.executable, "-m", "rerun", "mcap", "info", str(tmp_path / "session.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "ferl/s/sim/state" in r.stdout and f"ferl.state/{codec.schema('state').version}" in r.stdout and "zstd" in r.stdout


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
    return [e.record()["fields"]["seq"] for e in rec.entries() if e.schema == "state"]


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
    garbage = [b"", b"FERL\x01\x00\x00\x00\xff\xff\xff\x7f", b"\x00" * 40,
               codec.encode("capture-command", {"action": "explode"}, validate=False)]
    for g in garbage:
        hub.bus.zenoh.put(hub.bus.keys.capture_cmd, g)
    hub.bus.put(hub.bus.keys.capture_cmd, "capture-command", {"action": "stop", "id": 9})
    assert wait_until(lambda: hub.status().get("counters", {}).get("quarantined", 0) == len(garbage), 10)
    hub.group.interrupt(30)
    rec = open_recording(hub.path)
    q = [e.record() for e in rec.entries([f"ferl/{hub.session}/{R.QUARANTINE}"])]
    import base64

    assert [base64.b64decode(x["frame_base64"]) for x in q] == garbage
    assert [x["reason"] for x in q] == ["malformed"] * 3 + ["schema"] and all(x["key"].endswith("capture/cmd") for x in q)
    (ok,) = [e.record() for e in rec.entries([hub.bus.keys.capture_cmd])]
    assert ok["fields"] == {"action": "stop", "id": 9}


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
        info = hub.status()["info"]
        assert "File too large" in info["error"] and str(hub.path) in info["error"]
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
