"""The zenoh helpers on real loopback sessions: nothing dropped, bad messages counted, liveliness, queries."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from services.common import codec
from services.common.bus import Bus, BusConfig, BusError, loopback_endpoint


@pytest.fixture
def pair():
    ep = loopback_endpoint()
    a = Bus(BusConfig(listen=(ep,)), "bus-test", "hub")
    b = Bus(BusConfig(connect=(ep,)), "bus-test", "client")
    yield a, b
    b.close()
    a.close()


def _wait(cond, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _progress(i: int) -> dict:
    return {"name": "laptop", "phase": "training", "epoch": i, "epochs": 10**6}


def test_a_burst_of_blocking_puts_arrives_complete_and_in_order(pair):
    a, b = pair
    got: list[int] = []
    a.subscribe("ferl/bus-test/burst", "training-progress", lambda m, k: got.append(m.fields["epoch"]))
    pub = b.publisher("ferl/bus-test/burst", "training-progress")
    assert pub.wait_matching(10)
    n = 5000
    for i in range(n):
        pub.put(_progress(i), {})
    assert _wait(lambda: len(got) >= n)
    assert got == list(range(n))
    assert b.counters.get("published.training-progress") == n


def test_one_ordered_subscription_keeps_the_order_across_keys_and_ignores_other_keys(pair):
    a, b = pair
    got: list[tuple[str, int]] = []
    keys = ("ferl/bus-test/x/states", "ferl/bus-test/x/cmd")
    a.subscribe_in_order("ferl/bus-test/x/*", {k: ("training-progress", lambda m, k: got.append((k, m.fields["epoch"])))
                                               for k in keys})
    pubs = [b.publisher(k, "training-progress") for k in (*keys, "ferl/bus-test/x/other")]
    assert all(p.wait_matching(10) for p in pubs)
    n = 3000
    sent = []
    for i in range(n):
        j = 1 if i % 50 == 0 else 2 if i % 7 == 0 else 0  # a command now and then, a key nobody routes
        pubs[j].put(_progress(i), {})
        if j < 2:
            sent.append((keys[j], i))
    assert _wait(lambda: len(got) >= len(sent))
    time.sleep(0.2)
    assert got == sent  # the same interleaving: no command overtakes queued states
    assert a.counters.get("rejected") == 0


def test_bad_messages_are_counted_and_the_subscriber_keeps_working(pair):
    a, b = pair
    got: list[int] = []
    a.subscribe("ferl/bus-test/x", "training-progress", lambda m, k: got.append(m.fields["epoch"]))
    pub = b.publisher("ferl/bus-test/x", "training-progress")
    assert pub.wait_matching(10)
    pub.put_bytes(b"not a message")
    good = codec.encode("training-progress", _progress(1))
    pub.put_bytes(good.replace(b'"version":"1.0"', b'"version":"9.0"'))
    pub.put_bytes(codec.encode("trace-ack", {"event": "stored", "id": "x", "by": "t"}))
    pub.put(_progress(2))
    assert _wait(lambda: got == [2])
    c = a.counters.snapshot()
    assert (c["rejected"], c["rejected.malformed"], c["rejected.version"], c["rejected.wrong-schema"]) == (3, 1, 1, 1)


def test_a_handler_error_is_logged_and_counted_not_raised(pair):
    a, b = pair
    seen = []

    def handler(m, k):
        seen.append(m.fields["epoch"])
        if m.fields["epoch"] == 0:
            raise RuntimeError("boom")

    a.subscribe("ferl/bus-test/h", "training-progress", handler)
    pub = b.publisher("ferl/bus-test/h", "training-progress")
    assert pub.wait_matching(10)
    pub.put(_progress(0))
    pub.put(_progress(1))
    assert _wait(lambda: seen == [0, 1])
    assert a.counters.get("errors.handler") == 1


def test_wait_for_uses_liveliness_tokens(pair):
    a, b = pair
    assert a.wait_for("client", timeout=0.3) == []
    found: list[list[str]] = []
    t = threading.Thread(target=lambda: found.append(a.wait_for("client", timeout=10)))
    t.start()
    time.sleep(0.1)
    b.announce()
    t.join(10)
    assert found == [[b.instance]]
    assert ("client", b.instance) in a.alive("client")
    b.withdraw()
    assert _wait(lambda: a.alive("client") == [])


def test_queries_collect_every_reply(pair):
    a, b = pair
    a.serve("ferl/bus-test/q", lambda key, params: [codec.encode("training-progress", _progress(int(params["n"]) + i))
                                                    for i in range(3)])
    replies: list = []
    assert _wait(lambda: bool(replies.extend(b.query("ferl/bus-test/q?n=10", "training-progress", timeout=1.0)) or replies))
    assert [r.fields["epoch"] for r in replies] == [10, 11, 12]


def test_bad_configuration_is_reported_clearly():
    with pytest.raises(BusError, match="--connect"):
        BusConfig(mode="client")
    with pytest.raises(BusError, match="endpoint like"):
        BusConfig(listen=("127.0.0.1:7447",))
    with pytest.raises(BusError, match="mode"):
        BusConfig(mode="router")
    ep = loopback_endpoint()
    first = Bus(BusConfig(listen=(ep,)), "bus-test", "one")
    try:
        with pytest.raises(BusError, match="Address already in use"):
            Bus(BusConfig(listen=(ep,)), "bus-test", "two")
    finally:
        first.close()


def test_binary_arrays_survive_the_wire(pair):
    a, b = pair
    got = []
    a.subscribe("ferl/bus-test/m", "learned-feature", lambda m, k: got.append(m))
    pub = b.publisher("ferl/bus-test/m", "learned-feature")
    assert pub.wait_matching(10)
    blob = np.random.default_rng(0).integers(0, 256, 100_000, dtype=np.uint8)
    pub.put({"name": "laptop", "version": 1, "subspace": "27d", "n_traces": 3, "path": "p", "format": "safetensors"},
            {"model": blob})
    assert _wait(lambda: len(got) == 1)
    np.testing.assert_array_equal(got[0].arrays["model"], blob)


def test_client_mode_through_a_router():
    ep = loopback_endpoint()
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", f'["{ep}"]')
    router = zenoh.open(c)
    a = Bus(BusConfig(mode="client", connect=(ep,)), "bus-test", "a")
    b = Bus(BusConfig(mode="client", connect=(ep,)), "bus-test", "b")
    try:
        got: list[int] = []
        a.subscribe("ferl/bus-test/r", "training-progress", lambda m, k: got.append(m.fields["epoch"]))
        pub = b.publisher("ferl/bus-test/r", "training-progress")
        assert pub.wait_matching(10)
        for i in range(200):
            pub.put(_progress(i))
        assert _wait(lambda: len(got) == 200) and got == list(range(200))
        b.announce()
        assert a.wait_for("b", 10) == [b.instance]
    finally:
        a.close()
        b.close()
        router.close()


def test_a_client_keeps_trying_to_reach_the_router_then_fails_clearly():
    with pytest.raises(BusError, match="cannot open the zenoh session"):
        Bus(BusConfig(mode="client", connect=(loopback_endpoint(),), connect_timeout=0.5), "bus-test", "c")
