"""``ferl session``: ls, info, play (a replay rebuilds the traces exactly), export, view, recover, bad files."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from ferl.io.format import load_traces
from ferl.sim import EEVelocity, JointVelocity
from services.common import codec, messages
from services.common import recording as R
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.supervisor import Collector, ServiceGroup, wait_until
from services.session.reader import open_recording, open_session

CAPTURE_ARGS = ("--feature", "table")


def session_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.session", *args], capture_output=True, text=True,
                          timeout=timeout)


class Hub:
    """The test process as the listening peer; services connect to it."""

    def __init__(self, recordings: Path, session: str):
        self.endpoint = loopback_endpoint()
        self.recordings, self.session = recordings, session
        self.bus = Bus(BusConfig(listen=(self.endpoint,)), session, "tester")
        self.group = ServiceGroup()
        self.common = ["--session", session, "--connect", self.endpoint, "--rerun", "off", "--recordings",
                       str(recordings), "--status-period", "0.2"]

    def start(self, name: str, *args: str, session: str | None = None):
        common = list(self.common)
        if session is not None:
            common[1] = session
        return self.group.start(name, *common, *args)

    def close(self) -> None:
        self.group.close()
        self.bus.close()


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    """A recorded session: sim, capture and recorder; an automatic trace, then a recorded (explicit) one."""
    root = tmp_path_factory.mktemp("recordings")
    hub = Hub(root, f"orig{uuid.uuid4().hex[:6]}")
    try:
        traces, states, acks = Collector(), Collector(), Collector()
        k = hub.bus.keys
        hub.bus.subscribe(k.traces_pattern, "trace", traces)
        hub.bus.subscribe(k.sim_state, "state", states)
        hub.bus.subscribe(k.capture_ack, "trace-ack", acks)
        hub.start("recorder", "--chunk-seconds", "0.2", "--scenario", "test", "--split-seconds", "1")  # several splits
        hub.start("capture", *CAPTURE_ARGS)
        for s in ("recorder", "capture"):
            assert hub.bus.wait_for(s, 30)
        hub.start("sim", "--rate", "100", "--wait-for", "capture", "--wait-for", "recorder")
        assert hub.bus.wait_for("sim", 30)
        assert wait_until(lambda: len(states) >= 50, 20)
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
        hub.bus.zenoh.put(k.capture_cmd, b"not a ferl frame")  # quarantined, not lost
        codes = hub.group.interrupt(30)
        assert codes == {"recorder": 0, "capture": 0, "sim": 0}, codes
        yield hub, root / hub.session
    finally:
        hub.close()


def test_ls_lists_the_session_with_its_traces_and_recording(original):
    hub, session_dir = original
    r = session_cli("ls", "--recordings", str(hub.recordings))
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith(hub.session))
    n = len(list(session_dir.glob("session*.mcap")))
    assert n >= 3 and "table 1, laptop 1" in line and " test " in line and line.endswith(f" ok, {n} splits")


def test_info_shows_channels_counts_rates_gaps_schemas_and_services(original):
    hub, session_dir = original
    r = session_cli("info", hub.session, "--recordings", str(hub.recordings))
    assert r.returncode == 0, r.stderr
    rec = open_session(session_dir)
    times = [e.log_time for e in rec.entries(["/sim/state"])]
    row = next(x for x in r.stdout.splitlines() if x.startswith("/sim/state "))
    cols = row.split()
    assert cols[1:4] == ["state", codec.schema("state").version, str(len(times))]
    assert cols[6:9] == ["0", "0", "(0)"]  # none invalid, no sequence gaps
    assert cols[4] == f"{(len(times) - 1) / ((times[-1] - times[0]) / 1e9):.1f}"  # messages per second of log time
    assert cols[5] == f"{max(b - a for a, b in zip(times, times[1:])) / 1e9:.3f}"  # the longest interval
    trace_row = next(x for x in r.stdout.splitlines() if x.startswith("/capture/trace "))
    assert trace_row.split()[3] == "2"  # both traces on one channel
    for text in ("complete", "/joint_states ", "/recorder/quarantine", "layout 2.0",
                 "schema versions: ", f"state {codec.schema('state').version}", "services:", "capture ", "--feature table"):
        assert text in r.stdout, text


def test_play_into_a_new_session_rebuilds_the_same_traces_exactly(original):
    hub, session_dir = original
    new = f"{hub.session}-replay"
    recorder = hub.start("recorder", session=new)
    capture = hub.start("capture", *CAPTURE_ARGS, session=new)
    r = session_cli("play", hub.session, "--as", new, "--rate", "0", "--connect", hub.endpoint, "--wait-for", "capture",
                    "--wait-for", "recorder", "--recordings", str(hub.recordings))
    assert r.returncode == 0, r.stderr
    assert "sim/state" in r.stdout and "capture/cmd" in r.stdout
    replay_dir = hub.recordings / new
    assert wait_until(lambda: len(list((replay_dir / "traces").glob("*.npz"))) >= 2, 30)
    for p in (capture, recorder):
        p.signal(2)
        assert p.wait(30) == 0
    before = {t.name: t for t in load_traces(session_dir / "traces")}
    after = {t.name: t for t in load_traces(replay_dir / "traces")}
    assert sorted(after) == sorted(before) == ["0001-table", "0002-laptop"]
    for name, t in before.items():
        u = after[name]
        assert np.array_equal(u.states, t.states) and np.array_equal(u.timestamps, t.timestamps)
        assert (u.feature, u.v0, u.vn) == (t.feature, t.v0, t.vn)
        # (not recorded_samples: live, capture and the recorder may see a button press one state apart,
        # which the trimming of the still ends makes irrelevant to the trace)
        for key in ("source", "start_seq", "end_seq", "start_time", "end_time", "trimmed_samples", "sim"):
            assert u.provenance[key] == t.provenance[key], key
    # the replayed session is recorded too, and says where it came from
    cfg = json.loads((replay_dir / "config.json").read_text())
    assert cfg["services"]["session-play"]["source"] == hub.session
    replayed = open_session(replay_dir)
    original_frames = [e.frame() for e in open_session(session_dir).entries(["/sim/state"])]
    assert [e.frame() for e in replayed.entries(["/sim/state"])] == original_frames


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_export_writes_states_traces_and_events_tables(original, tmp_path, fmt):
    hub, session_dir = original
    r = session_cli("export", hub.session, "--format", fmt, "--out", str(tmp_path), "--recordings", str(hub.recordings))
    assert r.returncode == 0, r.stderr
    read = pq.read_table if fmt == "parquet" else pacsv.read_csv

    def columns(table, names):
        return np.column_stack([table.column(n).to_numpy() for n in names])

    states = read(tmp_path / f"states.{fmt}")
    recorded = [e.message() for e in open_session(session_dir).entries(["/sim/state"])]
    assert states.num_rows == len(recorded)
    assert states.column("seq").to_pylist() == [x.fields["seq"] for x in recorded]
    assert np.array_equal(columns(states, [f"q_{j}" for j in range(7)]), [x.arrays["q"] for x in recorded])
    traces = read(tmp_path / f"traces.{fmt}")
    ids = np.array(traces.column("trace_id").to_pylist())
    for t in load_traces(session_dir / "traces"):
        rows = traces.filter(pa.array(ids == t.name))
        assert rows.column("index").to_pylist() == list(range(30))
        assert set(rows.column("feature").to_pylist()) == {t.feature} and set(rows.column("v0").to_pylist()) == {t.v0}
        assert np.array_equal(columns(rows, [f"s_{j}" for j in range(97)]), t.states)
    events = read(tmp_path / f"events.{fmt}")
    assert {"capture-command", "trace-ack", "service-status", "ferl.recorder-quarantine"} <= set(events.column("schema").to_pylist())


def test_view_writes_the_joint_angles_for_rerun_and_opens_everything(original):
    hub, session_dir = original
    r = session_cli("view", hub.session, "--dry-run", "--recordings", str(hub.recordings))
    assert r.returncode == 0, r.stderr
    splits = [str(p) for _, p in R.split_files(session_dir)]
    assert r.stdout.split()[1:3] == ["-m", "rerun"] and r.stdout.split()[-len(splits):] == splits
    from services.common.rrd import read_session

    rec = read_session(session_dir)
    n_states = sum(1 for _ in open_session(session_dir).entries(["/sim/state"]))
    assert rec.count("mcap/state/q/joint_1", "Scalars:scalars") == n_states


def test_missing_cut_and_foreign_files_exit_2_with_one_line_naming_the_problem(original, tmp_path):
    hub, session_dir = original
    data = (session_dir / "session.mcap").read_bytes()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "session.mcap").write_bytes(data[: len(data) // 2])
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "session.mcap").write_bytes(b"PK\x03\x04 a zip file, not a recording")
    (tmp_path / "ros").mkdir()
    from mcap.writer import Writer

    with open(tmp_path / "ros" / "session.mcap", "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        w.finish()
    for name, problem in (("nothing", "missing"), ("cut", "cut"), ("foreign", "foreign"), ("ros", "foreign")):
        for command in ("info", "export"):
            extra = ["--out", str(tmp_path / "out")] if command == "export" else []
            r = session_cli(command, name, "--recordings", str(tmp_path), *extra)
            assert r.returncode == 2, (name, command, r.stderr)
            lines = r.stderr.strip().splitlines()
            assert len(lines) == 1 and f": {problem}" in lines[0] and "Traceback" not in r.stderr, r.stderr
    cut = session_cli("info", "cut", "--recordings", str(tmp_path)).stderr
    assert f"ferl session recover cut --recordings {tmp_path}" in cut
    at, size = map(int, cut.split("cut at byte ")[1].split(":")[0].split(" of "))
    assert at <= size == len(data) // 2
    for args, what in ((["--keys", "ferl/x/sim/state"], "--keys"), (["--rate", "-1"], "--rate"),
                       (["--as", hub.session], "--as"), (["--keys", "nothing/here"], "nothing recorded matches")):
        r = session_cli("play", hub.session, *args, "--recordings", str(hub.recordings))
        assert r.returncode == 2 and what in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_recover_keeps_every_message_before_the_cut(original, tmp_path):
    hub, session_dir = original
    largest = max((p for _, p in R.split_files(session_dir)), key=lambda p: p.stat().st_size)
    data = largest.read_bytes()
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.mcap").write_bytes(data[: int(len(data) * 0.7)])
    readable = open_recording(tmp_path / "s" / "session.mcap", allow_cut=True)
    kept = [(e.topic, e.log_time, e.data) for e in readable.entries()]
    assert 0 < len(kept) < open_recording(largest).message_count
    r = session_cli("recover", "s", "--recordings", str(tmp_path))
    assert r.returncode == 0, r.stderr
    fixed = open_recording(tmp_path / "s" / "session.mcap")
    assert fixed.complete and [(e.topic, e.log_time, e.data) for e in fixed.entries()] == kept
    assert (tmp_path / "s" / "session.mcap.cut").stat().st_size == int(len(data) * 0.7)
    shutil.rmtree(tmp_path / "s")


def test_play_order_is_publish_time_within_the_window():
    from services.session.play import in_publish_order
    from services.session.reader import Entry

    def e(name: str, pub: float, log: float) -> Entry:
        return Entry(f"/{name}", "capture-command", "1.0", int(log * 1e9), int(pub * 1e9), b"{}", "json")

    # the press was sent at 1.05 s but reached the recorder after the states of 1.1 and 1.2 s
    received = [e("s1", 1.0, 1.0), e("s2", 1.1, 1.1), e("s3", 1.2, 1.2), e("press", 1.05, 1.3), e("s4", 1.3, 1.31)]
    assert [x.topic[1:] for x in in_publish_order(received, 2.0)] == ["s1", "press", "s2", "s3", "s4"]
    # a window shorter than the lag: what was already let through (s2) stays before the press
    assert [x.topic[1:] for x in in_publish_order(received, 0.01)] == ["s1", "s2", "press", "s3", "s4"]
