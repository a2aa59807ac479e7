"""The zenoh helpers on real loopback sessions: nothing dropped, bad messages counted, liveliness, queries."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.common import codec
from services.common.bus import Bus, BusConfig, BusError, free_port, insecure_listeners, loopback_endpoint
from services.common.supervisor import RouterProcess, ServiceGroup, wait_until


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
    assert (a.counters.get("errors"), a.counters.get("errors.training-progress")) == (1, 1)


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


# --- access control: --zenoh-config, TLS, user/password, per-session ACLs --------------------------
DEPLOY = Path(__file__).resolve().parents[3] / "deploy"


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    """deploy/router.json5 in a real router process on loopback, with certificates, users and client
    configurations from deploy/make_demo_certs.sh (paths moved into a temporary folder)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the demo certificates")
    certs = tmp_path_factory.mktemp("certs")
    subprocess.run(["sh", str(DEPLOY / "make_demo_certs.sh"), str(certs)], check=True, capture_output=True)
    port = free_port()
    overrides = {"listen/endpoints": [f"tls/127.0.0.1:{port}"],
                 "transport/link/tls/listen_private_key": str(certs / "router.key"),
                 "transport/link/tls/listen_certificate": str(certs / "router.pem"),
                 "transport/auth/usrpwd/dictionary_file": str(certs / "users.txt")}
    for f in certs.glob("client-*.json5"):  # the container paths of the generated files, made local
        f.write_text(f.read_text().replace("/config/certs", str(certs)))
    with RouterProcess(DEPLOY / "router.json5", overrides):
        yield certs, f"tls/localhost:{port}"


def _client(certs, endpoint: str, session: str, user: str | None = None, service: str = "tester") -> Bus:
    return Bus(BusConfig(mode="client", connect=(endpoint,), connect_timeout=3.0,
                         config_file=certs / f"client-{user or session}.json5"), session, service)


def test_a_client_needs_the_ca_and_a_valid_user_to_reach_the_secure_router(secure_router, tmp_path):
    certs, ep = secure_router
    with pytest.raises(BusError, match="cannot open"):  # TLS without trusting the CA
        Bus(BusConfig(mode="client", connect=(ep,), connect_timeout=2.0), "demo", "stranger")
    wrong = tmp_path / "wrong.json5"
    wrong.write_text((certs / "client-demo.json5").read_text().replace('password: "', 'password: "x'))
    with pytest.raises(BusError, match="cannot open"):
        Bus(BusConfig(mode="client", connect=(ep,), connect_timeout=2.0, config_file=wrong), "demo", "stranger")
    _client(certs, ep, "demo").close()


def test_acls_isolate_sessions_a_client_of_lab2_cannot_read_or_command_demo(secure_router, tmp_path):
    """A real capture service of session demo behind the router; lab2's credentials reach nothing of demo."""
    certs, ep = secure_router
    demo = _client(certs, ep, "demo")
    intruder = _client(certs, ep, "demo", user="lab2", service="intruder")  # keys of demo, user lab2
    group = ServiceGroup()
    try:
        p = group.start("capture", "--session", "demo", "--connect", ep, "--zenoh-config",  # mode from the file
                        str(certs / "client-demo.json5"), "--rerun", "off", "--recordings", str(tmp_path),
                        "--status-period", "0.2")
        assert demo.wait_for("capture", 30), p.stderr()
        assert "WARNING" not in p.stderr()
        k = demo.keys
        assert demo.query(k.status("capture"), "service-status", timeout=5.0)
        assert intruder.wait_for("capture", 2.0) == []  # liveliness of demo is invisible
        assert intruder.query(k.status("capture"), "service-status", timeout=2.0) == []
        assert intruder.query(k.capture_traces + "?index", "trace-index", timeout=2.0) == []
        seen = []
        intruder.subscribe(k.status_pattern, "service-status", lambda m, key: seen.append(key))
        for i in range(3):
            intruder.put(k.capture_cmd, "capture-command", {"action": "discard", "id": i})
        demo.put(k.capture_cmd, "capture-command", {"action": "discard", "id": 9})

        def commands() -> float:
            replies = demo.query(k.status("capture"), "service-status", timeout=5.0)
            return replies[0].fields["counters"].get("received.capture-command", 0) if replies else -1

        assert wait_until(lambda: commands() == 1, 10)  # only demo's own command arrived
        time.sleep(0.6)  # three status periods: none reached the intruder
        assert commands() == 1 and seen == []
    finally:
        group.close()
        intruder.close()
        demo.close()


def test_zenoh_config_file_is_read_and_the_options_override_it(tmp_path):
    f = tmp_path / "peer.json5"
    f.write_text('// comment: json5\n{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, }\n')
    c = BusConfig(listen=(loopback_endpoint(),), config_file=f).zenoh_config()
    assert json.loads(c.get_json("mode")) == "peer" and json.loads(c.get_json("scouting/multicast/enabled")) is False
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(BusError, match="--zenoh-config: cannot read"):
        BusConfig(config_file=bad)


def test_listening_beyond_loopback_without_tls_or_auth_warns_loudly(tmp_path):
    with ServiceGroup() as group:
        p = group.start("capture", "--session", "warn", "--listen", f"tcp/0.0.0.0:{free_port()}", "--rerun", "off",
                        "--recordings", str(tmp_path))
        assert wait_until(lambda: "WARNING" in p.stderr(), 20), p.stderr()
        assert "without TLS or authentication" in p.stderr() and p.running
    assert insecure_listeners(BusConfig(listen=("tcp/127.0.0.1:7447",)).zenoh_config(), "peer") == []
    assert insecure_listeners(BusConfig(listen=("tls/0.0.0.0:7447",)).zenoh_config(), "peer") == []
    assert insecure_listeners(BusConfig(listen=("tcp/[::]:7447",)).zenoh_config(), "peer") == ["tcp/[::]:7447"]


def test_a_peer_config_file_without_endpoints_still_listens_on_loopback_only(tmp_path):
    f = tmp_path / "plain.json5"
    f.write_text("{ transport: { link: { tx: { lease: 10000 } } } }\n")
    c = BusConfig(connect=(loopback_endpoint(),), config_file=f).zenoh_config()
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert insecure_listeners(c, "peer") == []
    exposed = tmp_path / "exposed.json5"
    exposed.write_text('{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }\n')
    assert insecure_listeners(BusConfig(config_file=exposed).zenoh_config(), "peer") == ["tcp/0.0.0.0:7447"]
