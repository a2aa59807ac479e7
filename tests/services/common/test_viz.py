"""Rerun logging (services/common/viz.py) written to real .rrd files and read back with rerun's API."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from ferl.robot.fk import fk
from ferl.state import EE_POSITION, make_states
from ferl.world.sampling import sample_realistic_configs
from ferl.world.scene import DEFAULT_SCENE
from services.common import viz as V
from services.common.rrd import read_blueprint, read_rrd, read_session, read_values, views_without_data

ROOT = Path(__file__).resolve().parents[3]
N_STATES = 40


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    """A session 'demo' logged by two services: 'sim' (scene, arm, EE path) and 'feature-learner'."""
    root = tmp_path_factory.mktemp("recordings")
    q = sample_realistic_configs(N_STATES, 1)
    rot, pos = fk(q)
    with V.init_rerun("sim", "demo", "save", root, features=("laptop",)) as sim:
        sim.log_static_scene(DEFAULT_SCENE)
        for i in range(N_STATES):
            sim.log_arm(rot[i], pos[i], sim_time=0.01 * i, step=i)
            sim.log_arm_series(q[i], 0.1 * q[i], np.ones(7), np.zeros(7), pos[i, -1] - pos[0, -1], sim_time=0.01 * i,
                               step=i)
        sim.log_ee_path(pos[:, -1], sim_time=0.01 * N_STATES, step=N_STATES)
    states = make_states(q, DEFAULT_SCENE.objects)
    field_q = sample_realistic_configs(10_000, 2)
    _, field_pos = fk(field_q)
    points = field_pos[:, -1]
    with V.init_rerun("feature-learner", "demo", "save", root, features=("laptop",)) as learner:
        learner.log_trace("trace-0", states[:30], feature="laptop", sim_time=0.3)
        for epoch in range(4):
            learner.log_training_progress("laptop", epoch, 1.0 / (epoch + 1))
        learner.log_feature_field("laptop", points, points[:, 2], gt=-points[:, 2], train_iter=4)
    return root / "demo"


def test_each_service_saves_its_own_file_and_all_share_one_recording_id(session):
    assert sorted(p.name for p in session.glob("*.rrd")) == ["feature-learner.rrd", "sim.rrd"]
    summary = read_session(session)
    assert summary.application_ids == {"ferl"}
    assert summary.recording_ids == {V.recording_id("demo")}
    assert summary.complete
    assert summary.blueprints == 2  # each file carries the default blueprint


def test_arm_links_are_transforms_per_state_with_static_geometry(session):
    s = read_rrd(session / "sim.rrd")
    for k in range(1, 8):
        link = f"world/arm/link_{k}"
        assert s.count(link, "Transform3D:translation") == N_STATES
        assert s.count(link, "Transform3D:mat3x3") == N_STATES
        assert {"sim_time", "step"} <= s.entities[f"/{link}"].timelines
        geom = s.entities[f"/{link}/geom"]
        assert geom.static and geom.rows == 1 and "Capsules3D:lengths" in geom.components


def test_logged_link_transform_is_the_forward_kinematics_of_the_state(session):
    q = sample_realistic_configs(N_STATES, 1)
    _, pos = fk(q)
    logged = np.array(read_values(session / "sim.rrd", "world/arm/link_7", "Transform3D:translation")).reshape(-1, 3)
    np.testing.assert_allclose(logged, pos[:, -1], atol=1e-6)


def test_static_scene_and_objects(session):
    s = read_rrd(session / "sim.rrd")
    for part in ("table", "mount", "cabinet", "legs"):
        assert s.entities[f"/world/scene/{part}"].static
    assert s.entities["/world/scene/legs"].max_instances["Capsules3D:lengths"] == 4
    laptop = np.array(read_values(session / "sim.rrd", "world/objects/laptop", "Transform3D:translation"))
    np.testing.assert_allclose(laptop.reshape(3), np.add(DEFAULT_SCENE.object_b, (0, 0, -0.1016)), atol=1e-6)
    assert s.has("world/objects/human/geom") and s.has("world/ee_path")


def test_trace_is_a_strip_of_segments_coloured_by_order(session):
    s = read_rrd(session / "feature-learner.rrd")
    strip = s.entities["/world/traces/laptop/trace-0"]
    assert strip.max_instances["LineStrips3D:strips"] == 29  # 30 states -> 29 coloured segments
    assert s.points("world/traces/laptop/trace-0/states") == 30
    colours = read_values(session / "feature-learner.rrd", "world/traces/laptop/trace-0/states", "Points3D:colors")[0]
    assert colours[0] != colours[-1]  # start and end of the trace differ in colour


def test_feature_field_has_10000_points_learned_beside_ground_truth(session):
    s = read_rrd(session / "feature-learner.rrd")
    assert s.points("features/laptop/learned") == 10_000
    assert s.points("features/laptop/ground_truth") == 10_000
    values = read_values(session / "feature-learner.rrd", "features/laptop/learned", "value")[0]
    gt = read_values(session / "feature-learner.rrd", "features/laptop/ground_truth", "value")[0]
    np.testing.assert_allclose(values, -gt, atol=1e-9)
    assert "train_iter" in s.entities["/features/laptop/learned"].timelines


def test_training_loss_is_a_time_series_on_train_iter(session):
    losses = read_values(session / "feature-learner.rrd", "training/laptop/loss", "Scalars:scalars")
    np.testing.assert_allclose(np.concatenate(losses), [1.0, 0.5, 1 / 3, 0.25])


def test_the_blueprint_opens_on_log_time_following_the_end(session):
    for path in sorted(session.glob("*.rrd")):
        bp = read_blueprint(path)
        assert bp.timeline == V.LOG_TIME, path.name
        assert bp.play_state == 3, path.name  # following: the cursor at the newest data


def test_every_view_has_data_on_the_timeline_it_opens_on(session):
    bp = read_blueprint(session / "sim.rrd")
    kinds = {v.kind for v in bp.views}
    assert {"3D", "TimeSeries", "TextLog"} <= kinds and len(bp.views) >= 10
    assert views_without_data(bp, read_session(session)) == []


def test_the_emptiness_check_finds_the_views_a_sim_time_timeline_leaves_empty(session):
    empty = views_without_data(read_blueprint(session / "sim.rrd"), read_session(session), V.SIM_TIME)
    assert "Events" in empty and any(name.startswith("laptop: training loss") for name in empty)
    assert any(name.startswith("laptop: learned") for name in empty)


def test_feature_views_show_the_objects_and_a_colour_legend_with_the_values(session):
    views = [v for v in read_blueprint(session / "sim.rrd").views if v.name.startswith("laptop: ") and v.kind == "3D"]
    assert len(views) == 2
    for v in views:
        assert v.selects("/world/objects/laptop/geom") and v.selects("/world/scene/table")
        assert not v.selects("/world/arm/link_1")
    (legend,) = read_values(session / "feature-learner.rrd", "features/laptop/legend", "TextDocument:text")
    text = str(legend)
    _, pos = fk(sample_realistic_configs(10_000, 2))
    z = pos[:, -1, 2]
    lo, hi = min(z.min(), -z.max()), max(z.max(), -z.min())  # learned = z, ground truth = -z: one shared scale
    assert f"purple | {lo:.3g}" in text and f"yellow | {hi:.3g}" in text


def test_each_loss_curve_has_its_own_colour_and_name(tmp_path):
    with V.init_rerun("feature-learner", "loss", "save", tmp_path) as v:
        for f in ("laptop", "table"):
            v.log_training_progress(f, 0, 1.0)
    path = tmp_path / "loss" / "feature-learner.rrd"
    colours = {f: read_values(path, f"training/{f}/loss", "SeriesLines:colors")[0].tolist() for f in ("laptop", "table")}
    assert colours["laptop"] != colours["table"]
    assert read_values(path, "training/table/loss", "SeriesLines:names")[0].tolist() == ["table loss"]


def test_arm_time_series_hold_7_joints_and_the_ee_speed(session):
    path = session / "sim.rrd"
    for name in ("q", "dq", "tau", "tau_ext"):
        rows = read_values(path, f"robot/{name}", "Scalars:scalars")
        assert len(rows) == N_STATES and rows[0].shape == (7,), name
    speed = np.concatenate(read_values(path, "robot/ee_speed", "Scalars:scalars"))
    _, pos = fk(sample_realistic_configs(N_STATES, 1))
    np.testing.assert_allclose(speed, np.linalg.norm(pos[:, -1] - pos[0, -1], axis=1), rtol=1e-6)


def test_event_values_read_as_numbers_not_python_reprs():
    text = V.format_values({"laptop": np.float64(0.0), "table": np.float32(12.345)})
    assert text == "laptop 0.000, table 12.3" and "np." not in text


def test_off_mode_writes_nothing_and_accepts_every_call(tmp_path):
    v = V.init_rerun("sim", "quiet", "off", tmp_path)
    assert not v.enabled
    v.log_static_scene(DEFAULT_SCENE)
    v.log_feature_field("laptop", np.zeros((3, 3)), np.zeros(3))
    v.close()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"mode": "spawn"}, "rerun mode"), ({"session": "../x"}, "session"), ({"service": ""}, "service"),
     ({"mode": "connect", "url": "http://localhost:9876"}, "rerun url")],
)
def test_bad_configuration_is_rejected_naming_the_field(tmp_path, kwargs, field):
    args = {"service": "sim", "session": "s", "mode": "save", "recordings_dir": tmp_path} | kwargs
    with pytest.raises(V.RerunConfigError, match=field):
        V.init_rerun(**args)


def test_bad_arrays_are_rejected_naming_the_argument(tmp_path):
    with V.init_rerun("sim", "s", "save", tmp_path) as v:
        with pytest.raises(ValueError, match="log_arm"):
            v.log_arm(np.zeros((6, 3, 3)), np.zeros((6, 3)))
        with pytest.raises(ValueError, match="values"):
            v.log_feature_field("laptop", np.zeros((5, 3)), np.zeros(4))


def test_colormap_spans_its_range():
    c = V.colormap(np.array([0.0, 0.5, 1.0]))
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[-1]) == (253, 231, 37)
    assert tuple(V.colormap(np.array([2.0, 2.0]))[0]) == tuple(V.colormap(np.array([0.5]), 0, 1)[0])


@pytest.mark.slow
def test_recording_survives_a_killed_writer(tmp_path):
    """A service killed with SIGKILL leaves an .rrd without footer that still reads back."""
    script = textwrap.dedent(
        f"""
        import sys, time, numpy as np
        sys.path.insert(0, {str(ROOT)!r})
        from services.common.viz import init_rerun
        v = init_rerun("sim", "crash", "save", {str(tmp_path)!r})
        for i in range(20):
            v.log_ee_path(np.random.rand(5, 3), sim_time=i * 0.01, step=i)
        v.flush()
        print("flushed", flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "flushed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    s = read_rrd(tmp_path / "crash" / "sim.rrd")
    assert not s.complete
    assert s.count("world/ee_path", "LineStrips3D:strips") == 20


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _points_so_far(path: Path, entity: str) -> int:
    """Points of ``entity`` in a file the server may be writing (a half-written frame reads as 0)."""
    try:
        return read_rrd(path).points(entity) if path.exists() else 0
    except RuntimeError:
        return 0


def _stop(server: subprocess.Popen) -> None:
    """SIGINT (the server flushes its file), then SIGTERM, then SIGKILL: in the whole suite the rerun
    server has been seen to outlive a SIGINT by more than 60 s; the test reads the file only after
    the points were seen in it."""
    for sig, wait in ((signal.SIGINT, 20), (signal.SIGTERM, 10), (signal.SIGKILL, 10)):
        server.send_signal(sig)
        try:
            server.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


def test_connect_mode_streams_to_a_running_rerun_server(tmp_path):
    """Start the rerun binary itself (not the Python wrapper) as a gRPC server that saves what it gets."""
    import rerun_cli

    binary = Path(rerun_cli.__file__).parent / "rerun"
    port = _free_port()
    out = tmp_path / "viewer.rrd"
    server = subprocess.Popen([str(binary), "--bind", "127.0.0.1", "--port", str(port), "--save", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ | {"RUST_LOG": "warn"})
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "rerun server did not start listening"
                time.sleep(0.05)
        with V.init_rerun("feature-learner", "live", "connect", url=f"rerun+http://127.0.0.1:{port}/proxy") as v:
            v.log_feature_field("table", np.random.default_rng(0).random((500, 3)), np.arange(500.0))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not _points_so_far(out, "features/table/learned"):
            time.sleep(0.1)
    finally:
        _stop(server)
    s = read_rrd(out)
    assert s.recording_ids == {V.recording_id("live")}
    assert s.points("features/table/learned") == 500


# -- splits ---------------------------------------------------------------------------------------
SPLIT_BYTES = 200_000
"""A split's size in these tests: the blueprint alone is ~71 kB of an open file."""


def _texts(path: Path, service: str = "sim", component: str = "TextLog:text") -> list[str]:
    return [str(x) for row in read_values(path, f"events/{service}", component) for x in np.atleast_1d(row)]


def _log_split_session(root: Path, rows: int, **kw) -> tuple[V.Viz, list[V.Split], list[np.ndarray]]:
    """A 'sim' that logs the scene, the arm's static parts and ``rows`` EE paths of 2,000 points
    (24 kB each), flushing every row so that the file grows as it is logged."""
    rng = np.random.default_rng(3)
    q = sample_realistic_configs(2, 1)
    rot, pos = fk(q)
    splits: list[V.Split] = []
    paths = [rng.random((2000, 3)).astype(np.float32) for _ in range(rows)]
    with V.init_rerun("sim", "split", "save", root, **kw) as v:
        v.on_split = splits.append
        v.log_static_scene(DEFAULT_SCENE)
        v.log_arm(rot[0], pos[0], sim_time=0.0, step=0)
        v.log_arm_series(q[0], q[0], q[0], q[0], pos[0, -1], sim_time=0.0, step=0)
        for i, p in enumerate(paths):
            v.log_ee_path(p, sim_time=0.1 * i, step=i)
            v.flush()
    return v, splits, paths


def test_a_small_split_bytes_gives_several_splits_each_a_standalone_recording(tmp_path, monkeypatch):
    monkeypatch.setattr(V, "SPLIT_CHECK_S", 0.0)  # look at the file on every call (services: once a second)
    v, splits, paths = _log_split_session(tmp_path, 30, split_bytes=SPLIT_BYTES)
    session = tmp_path / "split"
    names = sorted(p.name for p in session.glob("*.rrd"))
    assert len(names) >= 4 and names[0] == "sim-0001.rrd" and names[-1] == "sim.rrd"
    ordered = [V.split_path(session / "sim.rrd", k) for k in range(len(names))]
    assert sorted(p.name for p in ordered) == names and v.files == ordered
    assert [s.index for s in splits] == list(range(1, len(names))) and all("split_bytes" in s.reason for s in splits)
    rows = []
    for path in ordered:
        s = read_rrd(path)  # each file alone
        assert s.complete and s.application_ids == {"ferl"} and s.recording_ids == {V.recording_id("split")}, path
        assert s.blueprints == 1 and read_blueprint(path).timeline == V.LOG_TIME, path
        for entity in ("world/scene/table", "world/scene/legs", "world/objects/laptop/geom", "world/arm/link_3/geom"):
            assert s.entities[f"/{entity}"].static, (path, entity)
        assert read_values(path, "robot/q", "SeriesLines:names")[-1].tolist() == [f"j{k}" for k in range(1, 8)]
        assert s.count("__properties", "RecordingInfo:name") >= 1, path
        rows += [r.reshape(-1, 3) for r in read_values(path, "world/ee_path", "LineStrips3D:strips")]
    assert len(rows) == len(paths)  # nothing lost, nothing twice, in order
    for got, want in zip(rows, paths):
        np.testing.assert_array_equal(got, want)
    assert any(t.startswith("split 1 of sim: continued from sim.rrd") for t in _texts(ordered[1]))
    assert any("continues in sim-0001.rrd" in t for t in _texts(ordered[0]))


def test_a_budget_removes_the_oldest_splits_and_the_new_split_records_it(tmp_path, monkeypatch):
    monkeypatch.setattr(V, "SPLIT_CHECK_S", 0.0)
    budget = 3 * SPLIT_BYTES
    v, splits, paths = _log_split_session(tmp_path, 30, split_bytes=SPLIT_BYTES, budget_bytes=budget)
    session = tmp_path / "split"
    left = sorted(session.glob("*.rrd"))
    assert (session / "sim.rrd") not in left and sorted(v.files) == left and v.path == v.files[-1]
    removed = [p for s in splits for p in s.removed]
    assert removed[0].name == "sim.rrd" and len(removed) + len(left) == len(splits) + 1
    assert all(s.total_bytes <= budget for s in splits if s.index >= 3)  # once there is enough to remove
    last = splits[-1]  # the file being written: it says what its split removed
    assert last.removed and last.path == v.path
    (text,) = [t for t in _texts(last.path) if "budget_bytes" in t]
    assert f"removed the oldest splits of sim {', '.join(p.name for p in last.removed)}" in text
    assert _texts(last.path, component="TextLog:level")[_texts(last.path).index(text)] == "WARN"
    rows = sum(len(read_values(p, "world/ee_path", "LineStrips3D:strips")) for p in left)
    assert 0 < rows < len(paths)


def test_split_seconds_splits_by_age(tmp_path):
    with V.init_rerun("sim", "aged", "save", tmp_path, split_seconds=0.2) as v:
        v.log_event("first")
        time.sleep(0.25)
        v.log_event("second")
        assert v.split_index == 1 and "split_seconds" in v.last_split.reason
    first, second = tmp_path / "aged" / "sim.rrd", tmp_path / "aged" / "sim-0001.rrd"
    assert "first" in _texts(first) and "second" not in _texts(first)
    assert "second" in _texts(second)


def test_the_logging_path_looks_at_the_file_at_most_once_a_second(tmp_path, monkeypatch):
    looked = []
    real = V.os.stat
    with V.init_rerun("sim", "cheap", "save", tmp_path, split_bytes=SPLIT_BYTES) as v:
        monkeypatch.setattr(V.os, "stat", lambda p, *a, **k: (looked.append(Path(p)), real(p, *a, **k))[1])
        start = time.monotonic()
        for i in range(300):
            v.log_ee_path(np.zeros((2, 3)), sim_time=i * 0.01, step=i)
        elapsed = time.monotonic() - start
        monkeypatch.undo()
    assert looked.count(v.path) <= 1 + int(elapsed / V.SPLIT_CHECK_S)


def test_a_restarted_service_replaces_the_splits_of_its_earlier_run(tmp_path):
    with V.init_rerun("sim", "again", "save", tmp_path, split_seconds=100) as v:
        v.split()
        v.split()
    assert sorted(p.name for p in (tmp_path / "again").glob("*.rrd")) == ["sim-0001.rrd", "sim-0002.rrd", "sim.rrd"]
    with V.init_rerun("sim", "again", "save", tmp_path):
        pass
    assert [p.name for p in (tmp_path / "again").glob("*.rrd")] == ["sim.rrd"]
    assert any("removed 2 splits of an earlier run" in t for t in _texts(tmp_path / "again" / "sim.rrd"))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"split_bytes": -1}, "split_bytes"), ({"split_bytes": 1.5}, "split_bytes"),
     ({"split_seconds": float("nan")}, "split_seconds"), ({"split_seconds": -1.0}, "split_seconds"),
     ({"budget_bytes": -5, "split_bytes": 10}, "budget_bytes"), ({"budget_bytes": 10}, "budget_bytes")],
)
def test_bad_split_options_are_rejected_naming_the_field(tmp_path, kwargs, field):
    with pytest.raises(V.RerunConfigError, match=f"^{field}: "):
        V.init_rerun("sim", "s", "save", tmp_path, **kwargs)


def test_services_take_the_split_options_from_the_command_line():
    import argparse

    from services.common.options import ConfigError
    from services.common.service import add_common_arguments, options_from_args

    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    o = options_from_args("sim", parser.parse_args([]))
    assert (o.rerun_split_bytes, o.rerun_split_seconds, o.rerun_budget_bytes) == (512_000_000, 0.0, 0)
    o = options_from_args("sim", parser.parse_args(["--rerun-split-seconds", "3600", "--rerun-budget-bytes", "10000"]))
    assert (o.rerun_split_seconds, o.rerun_budget_bytes) == (3600.0, 10_000)
    with pytest.raises(ConfigError, match="--rerun-split-bytes"):
        options_from_args("sim", parser.parse_args(["--rerun-split-bytes", "-1"]))
    with pytest.raises(ConfigError, match="--rerun-budget-bytes"):
        options_from_args("sim", parser.parse_args(["--rerun-split-bytes", "0", "--rerun-budget-bytes", "1"]))
