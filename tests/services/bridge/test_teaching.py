"""The teaching state and the page's requests on a real bus with a real sim, capture and feature-learner
(no browser: the requests the page sends, handled as the bridge handles them)."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from ferl.robot.fk import fk_single
from services.bridge.requests import BadRequest, parse
from services.bridge.teaching import Teaching
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.supervisor import Collector, ServiceGroup, wait_until


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    recordings = tmp_path_factory.mktemp("recordings")
    endpoint, session = loopback_endpoint(), f"t{uuid.uuid4().hex[:8]}"
    bus = Bus(BusConfig(listen=(endpoint,)), session, "tester")
    bus.announce()
    group = ServiceGroup()
    common = ["--session", session, "--connect", endpoint, "--rerun", "off", "--recordings", str(recordings)]
    traces = Collector()
    bus.subscribe(bus.keys.traces_pattern, "trace", traces)
    try:
        group.start("capture", *common, "--no-auto")
        group.start("feature-learner", *common, "--n-traces", "0", "--epochs", "10", "--field-points", "500",
                    "--test-states", "500")
        group.start("sim", *common, "--viewer", "off", "--wait-for", "capture")
        for name in ("capture", "feature-learner", "sim"):
            assert bus.wait_for(name, 60), name
        t = Teaching(bus, features=("laptop", "table"))
        assert wait_until(lambda: t.arm is not None, 20)
        yield t, traces, recordings / session
        t.close()
    finally:
        group.close()
        bus.close()


def do(t: Teaching, **body):
    return t.handle(*parse(body))


def still(t: Teaching, seconds: float = 0.6) -> np.ndarray:
    """The hand once it has stopped moving (no command active for ``seconds`` of wall time)."""
    assert wait_until(lambda: not t.arm["cmd_active"], 20)
    time.sleep(seconds)
    return np.array(t.arm["ee"])


def jog(t: Teaching, v, seconds: float) -> None:
    """As the page does while a key is held: one jog every 0.1 s."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        do(t, action="jog", v=list(v))
        time.sleep(0.1)


@pytest.mark.slow
def test_jogs_recorded_between_record_and_stop_make_a_trace_with_the_sliders_labels(live):
    t, traces, session_dir = live
    start = still(t)
    do(t, action="labels", v0=0.8, vn=0.2)
    do(t, action="record")
    assert wait_until(lambda: t.recording, 10)
    jog(t, (0, 0, 1), 1.0)
    assert wait_until(lambda: len(t.live) > 5, 10)  # drawn as it is recorded
    end = still(t)
    do(t, action="stop")
    assert traces.wait(1, 20)
    f = traces.messages[0].fields
    assert (f["feature"], f["source"], f["v0"], f["vn"]) == ("laptop", "explicit", 0.8, 0.2)
    assert end[2] - start[2] > 0.07  # up, about 0.1 m/s for 1 s
    assert wait_until(lambda: f["id"] in t.traces and not t.recording and not t.live, 10)
    assert (session_dir / f["path"]).is_file()
    with pytest.raises(BadRequest) as e:
        do(t, action="stop")
    assert e.value.field == "action"


@pytest.mark.slow
def test_a_drag_moves_the_hand_there_and_undo_brings_it_back(live):
    t, _, _ = live
    before = still(t)
    target = before + np.array([0.08, -0.05, 0.04])
    do(t, action="move_to", x=float(target[0]), y=float(target[1]), z=float(target[2]))
    assert np.linalg.norm(still(t, 1.0) - target) < 0.02
    q = np.array(t.arm["q"])
    do(t, action="joint", index=0, value=float(q[0] + 0.2))
    assert wait_until(lambda: abs(t.arm["q"][0] - (q[0] + 0.2)) < 0.02, 20)
    do(t, action="undo")
    still(t, 1.0)
    do(t, action="undo")
    assert np.linalg.norm(still(t, 1.5) - before) < 0.02
    with pytest.raises(BadRequest, match="cannot reach"):
        do(t, action="move_to", x=1.4, y=1.4, z=1.4)


@pytest.mark.slow
def test_a_discarded_take_stores_nothing_a_deleted_trace_is_gone_and_training_uses_the_stored_ones(live):
    t, traces, session_dir = live
    n = len(traces)
    do(t, action="record")
    assert wait_until(lambda: t.recording, 10)
    jog(t, (0, 1, 0), 0.6)
    do(t, action="discard")
    assert wait_until(lambda: not t.recording, 10)
    time.sleep(1.0)
    assert len(traces) == n
    for v in ((1, 0, 0), (0, -1, 0)):
        do(t, action="record")
        assert wait_until(lambda: t.recording, 10)
        jog(t, v, 0.8)
        still(t)
        do(t, action="stop")
        assert wait_until(lambda: not t.recording, 10)
    assert traces.wait(n + 2, 20)
    gone = traces.messages[-1].fields["id"]
    do(t, action="delete", trace=gone)
    assert wait_until(lambda: gone not in t.traces, 10)
    assert not (session_dir / "traces" / f"{gone}.npz").exists()
    kept = sorted(i for i, tr in t.traces.items() if tr["feature"] == "laptop")
    assert len(kept) == n + 1
    reply = do(t, action="train")
    assert reply["traces"] == kept
    assert wait_until(lambda: "laptop" in t.fields, 180)
    assert sorted(t.models["laptop"]["trace_ids"]) == kept  # the deleted one was forgotten
    fld = t.field("laptop")
    assert len(fld["learned"]) == len(fld["truth"]) == len(fld["points"]) and 0 <= min(fld["learned"]) <= max(fld["learned"]) == 1


@pytest.mark.slow
def test_a_new_feature_name_goes_to_capture_and_is_refused_while_recording(live):
    t, traces, _ = live
    do(t, action="feature", name="coffee.cup")
    assert t.snapshot()["feature"] == "coffee.cup" and "coffee.cup" in t.snapshot()["features"]
    do(t, action="record")
    assert wait_until(lambda: t.recording, 10)
    with pytest.raises(BadRequest) as e:
        do(t, action="feature", name="table")
    assert e.value.field == "name"
    do(t, action="discard")
    assert wait_until(lambda: not t.recording, 10)
    do(t, action="feature", name="laptop")
