"""The MuJoCo viewer's teaching keys without a window: key codes in, capture commands out, the status
line; and with a real capture and a real sim on zenoh, a trace recorded and saved by keys alone."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from ferl.sim import EEVelocity
from services.common import messages
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.supervisor import Collector, ServiceGroup, wait_until
from services.sim.keyboard import KEY_DELETE, KEY_END, KEY_HOME, KEY_INSERT, KEY_PAGE_DOWN, KEY_PAGE_UP, ViewerKeys


def keys(features=("laptop", "table")):
    sent = []
    return ViewerKeys(features, sent.append), sent


def test_insert_records_the_chosen_feature_with_its_labels_and_end_saves_it():
    k, sent = keys()
    k.press(KEY_HOME)
    k.press(KEY_HOME)
    assert k.press(KEY_INSERT) == {"action": "record", "id": 1, "feature": "laptop", "v0": 0.8, "vn": 0.0}
    k.on_ack({"event": "recording"})
    assert k.status.startswith("[REC] feature laptop (1/2)  v0 0.8")
    assert k.press(KEY_INSERT) is None and "already recording" in k.status
    assert k.press(KEY_END) == {"action": "stop", "id": 2, "v0": 0.8, "vn": 0.0}
    k.on_ack({"event": "stored", "id": "0001-laptop"})
    assert k.status.startswith("[ready]") and "stored 1" in k.status and "0001-laptop" in k.status
    assert [c["action"] for c in sent] == ["record", "stop"]


def test_delete_discards_and_page_keys_step_through_the_features_but_not_while_recording():
    k, sent = keys(("laptop", "table", "coffee"))
    assert k.press(KEY_PAGE_DOWN) == {"action": "configure", "id": 1, "feature": "table"}
    assert k.press(KEY_PAGE_UP)["feature"] == "laptop"
    assert k.press(KEY_PAGE_UP)["feature"] == "coffee"  # wraps around
    k.press(KEY_INSERT)
    k.on_ack({"event": "recording"})
    assert k.press(KEY_PAGE_DOWN) is None and k.feature == "coffee" and "stop or discard first" in k.status
    assert k.press(KEY_DELETE)["action"] == "discard"
    k.on_ack({"event": "discarded"})
    assert k.status.startswith("[ready]") and "discarded" in k.status


def test_end_without_a_recording_sends_nothing_and_other_keys_are_ignored():
    k, sent = keys()
    assert k.press(KEY_END) is None and "not recording" in k.status
    assert k.press(ord("A")) is None and k.press(32) is None
    assert sent == []
    for _ in range(6):
        k.press(KEY_HOME)
    assert k.v0 == 1.0  # 1.0, 0.9, ..., 0.5, then back to 1.0
    with pytest.raises(ValueError, match="features"):
        ViewerKeys((), sent.append)


@pytest.mark.slow
def test_keys_alone_record_and_save_a_trace_through_a_real_capture(tmp_path):
    endpoint, session = loopback_endpoint(), f"t{uuid.uuid4().hex[:8]}"
    bus = Bus(BusConfig(listen=(endpoint,)), session, "viewer-keys")
    bus.announce()
    group = ServiceGroup()
    common = ["--session", session, "--connect", endpoint, "--rerun", "off", "--recordings", str(tmp_path)]
    try:
        traces, acks, states = Collector(), Collector(), Collector()
        bus.subscribe(bus.keys.traces_pattern, "trace", traces)
        bus.subscribe(bus.keys.sim_state, "state", states)
        k = ViewerKeys(("table",), lambda f: bus.put(bus.keys.capture_cmd, "capture-command", f))
        bus.subscribe(bus.keys.capture_ack, "trace-ack", lambda m, key: (k.on_ack(m.fields), acks(m, key)))
        group.start("capture", *common, "--no-auto")
        group.start("sim", *common, "--viewer", "off", "--wait-for", "capture")
        assert bus.wait_for("capture", 30) and bus.wait_for("sim", 30)
        k.press(KEY_HOME)
        k.press(KEY_INSERT)
        assert wait_until(lambda: k.recording, 10)
        bus.put_encoded(bus.keys.sim_cmd, "command", messages.encode_command(EEVelocity(v=(0, 0, -0.1), duration=1.0), 1))
        assert wait_until(lambda: states.messages and states.messages[-1].fields["cmd_id"] == 1, 10)
        assert wait_until(lambda: not states.messages[-1].fields["cmd_active"], 10)  # the move is over
        k.press(KEY_END)
        assert traces.wait(1, 20)
        f = traces.messages[0].fields
        assert (f["feature"], f["source"], f["v0"], f["vn"]) == ("table", "explicit", 0.9, 0.0)
        z = traces.messages[0].arrays["states"][:, 90]
        assert z[0] - z[-1] == pytest.approx(0.1, abs=0.02)
        assert "stored 1" in k.status and not k.recording
    finally:
        group.close()
        bus.close()
