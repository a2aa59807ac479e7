"""The bridge's web endpoint as a real process on real zenoh: safe by default, a token on every request,
clear JSON errors naming the field for bad requests, and a bridge that keeps serving after them."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import uuid
from pathlib import Path
from urllib.error import HTTPError
from urllib.request import Request, urlopen

import pytest

from services.bridge.__main__ import BridgeConfig
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.options import ConfigError
from services.common.supervisor import ServiceGroup

TOKEN = "s3cret-token-for-tests-0123"


class Hub:
    def __init__(self, recordings: Path):
        self.endpoint = loopback_endpoint()
        self.session = f"t{uuid.uuid4().hex[:8]}"
        self.bus = Bus(BusConfig(listen=(self.endpoint,)), self.session, "tester")
        self.bus.announce()
        self.group = ServiceGroup()
        self.common = ["--session", self.session, "--connect", self.endpoint, "--rerun", "off",
                       "--recordings", str(recordings), "--status-period", "0.2"]

    def start_bridge(self, *args: str) -> str:
        p = self.group.start("bridge", *self.common, "--port", "0", *args)
        assert self.bus.wait_for("bridge", 30), p.stderr()
        return self.bus.status("bridge")["info"]["url"]

    def close(self) -> None:
        self.group.close()
        self.bus.close()


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    h = Hub(tmp_path_factory.mktemp("recordings"))
    yield h
    h.close()


@pytest.fixture(scope="module")
def open_bridge(hub):
    """A bridge without a token (loopback)."""
    return hub.start_bridge().rstrip("/")


def call(url: str, body: bytes | None = None, headers: dict | None = None, method: str | None = None) -> tuple[int, dict]:
    req = Request(url, data=body, headers=headers or {}, method=method)
    try:
        with urlopen(req, timeout=20) as r:
            return r.status, json.loads(r.read())
    except HTTPError as e:
        return e.code, json.loads(e.read())


def post(base: str, obj, headers: dict | None = None) -> tuple[int, dict]:
    return call(f"{base}/api/cmd", json.dumps(obj).encode(), {"Content-Type": "application/json", **(headers or {})})


# --- configuration: loopback unless told otherwise ----------------------------------------------------
def test_the_bridge_listens_on_loopback_by_default():
    assert BridgeConfig().host == "127.0.0.1"


@pytest.mark.parametrize("kw, field, words", [
    ({"host": "0.0.0.0"}, "host", "--allow-remote"),
    ({"host": "192.168.1.7", "allow_remote": True}, "token", "needs a --token"),
    ({"host": "0.0.0.0", "allow_remote": True, "token": "short"}, "token", "at least 16"),
    ({"port": 70000}, "port", "0-65535"),
    ({"viewer_url": "javascript:alert(1)"}, "viewer_url", "http"),
])
def test_serving_beyond_loopback_needs_the_flag_and_a_token(kw, field, words):
    with pytest.raises(ConfigError) as e:
        BridgeConfig(**kw)
    assert e.value.field == field and words in str(e.value)


def test_a_remote_bridge_with_the_flag_and_a_token_is_accepted_and_auto_draws_a_token():
    assert BridgeConfig(host="0.0.0.0", allow_remote=True, token=TOKEN).token == TOKEN
    auto = BridgeConfig(host="0.0.0.0", allow_remote=True, token="auto").token
    assert len(auto) >= 16 and auto != BridgeConfig(token="auto").token


@pytest.mark.slow
def test_ferl_serve_bridge_refuses_a_public_address_without_the_flag(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.bridge", "--host", "0.0.0.0", "--rerun", "off",
                        "--recordings", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--host: '0.0.0.0' is not loopback" in r.stderr and "--allow-remote" in r.stderr


# --- bad requests: JSON errors naming the field, never a crash ------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("body, status, field", [
    ({"action": "fly"}, 400, "action"),
    ([1, 2], 400, "request"),
    ({"action": "jog"}, 400, "v"),
    ({"action": "jog", "v": [1, 0]}, 400, "v"),
    ({"action": "jog", "v": [2, 0, 0]}, 400, "v[0]"),
    ({"action": "jog", "v": [0, 0, "up"]}, 400, "v[2]"),
    ({"action": "labels", "v0": 1.5}, 400, "v0"),
    ({"action": "labels", "vn": True}, 400, "vn"),
    ({"action": "feature", "name": "bad name/with slash"}, 400, "name"),
    ({"action": "feature"}, 400, "name"),
    ({"action": "delete", "trace": "0001-nothing"}, 400, "trace"),
    ({"action": "joint", "index": 7, "value": 0.0}, 400, "index"),
    ({"action": "record", "extra": 1}, 400, "extra"),
    ({"action": "train", "feature": "laptop"}, 400, "feature"),
    ({"action": "start_task"}, 400, "action"),
    ({"action": "jog", "v": [1, 0, 0]}, 400, "arm"),  # no sim in this session
])
def test_a_bad_request_gets_a_json_error_naming_the_field(open_bridge, body, status, field):
    code, reply = post(open_bridge, body)
    assert (code, reply["field"]) == (status, field), reply
    assert reply["error"]


@pytest.mark.slow
def test_malformed_bodies_and_unknown_paths_get_json_errors_and_the_bridge_keeps_serving(hub, open_bridge):
    assert call(f"{open_bridge}/api/cmd", b"{not json", {"Content-Type": "application/json"})[1]["field"] == "body"
    assert call(f"{open_bridge}/api/cmd", b"\xff\xfe", {"Content-Type": "application/json"})[1]["field"] == "body"
    code, reply = call(f"{open_bridge}/api/cmd", b"action=record", {"Content-Type": "application/x-www-form-urlencoded"})
    assert (code, reply["field"]) == (400, "Content-Type")
    code, reply = call(f"{open_bridge}/api/cmd", b"[" * 100_000, {"Content-Type": "application/json"})
    assert (code, reply["field"]) == (413, "body")
    assert call(f"{open_bridge}/nowhere")[0:1] == (404,) and call(f"{open_bridge}/nowhere")[1]["field"] == "path"
    assert call(f"{open_bridge}/static/..%2Fweb.py")[0] == 404
    assert call(f"{open_bridge}/api/field?feature=no/way")[1]["field"] == "feature"
    code, reply = call(f"{open_bridge}/api/state", headers={"Host": "evil.example:80"})
    assert (code, reply["field"]) == (403, "Host")  # no DNS rebinding
    code, reply = post(open_bridge, {"action": "record"}, {"Origin": "http://evil.example"})
    assert (code, reply["field"]) == (403, "Origin")  # another site in the same browser cannot drive the arm
    code, st = call(f"{open_bridge}/api/state")
    assert code == 200 and st["recording"] is False and st["feature"] == "laptop"
    assert hub.bus.status("bridge")["state"] == "ready"


@pytest.mark.slow
def test_the_websocket_pushes_the_state_and_answers_bad_messages_without_closing(open_bridge):
    import aiohttp

    async def talk():
        async with aiohttp.ClientSession() as s:
            async with s.ws_connect(open_bridge.replace("http", "ws") + "/ws") as ws:
                first = await ws.receive_json(timeout=20)
                await ws.send_str("not json")
                bad = await _reply(ws)
                await ws.send_json({"action": "labels", "v0": 7, "req": 3})
                labels = await _reply(ws)
                await ws.send_json({"action": "labels", "v0": 0.75, "req": 4})
                ok = await _reply(ws)
                return first, bad, labels, ok, ws.closed

    first, bad, labels, ok, closed = asyncio.run(talk())
    assert first["type"] == "state" and "traces" in first and "config" in first
    assert bad["field"] == "message"
    assert (labels["req"], labels["field"]) == (3, "v0")
    assert (ok["req"], ok["ok"]) == (4, True) and not closed


async def _reply(ws) -> dict:
    while True:
        m = await ws.receive_json(timeout=20)
        if m["type"] == "reply":
            return m


# --- a token on every request -----------------------------------------------------------------------------
@pytest.mark.slow
def test_with_a_token_every_request_must_carry_it(hub):
    import aiohttp

    hub.group.start("bridge", *hub.common, "--port", "0", "--token", TOKEN, "--instance", "tok")
    assert hub.bus.wait_for("bridge", 30, instance="tok")
    url = next(m.fields["info"]["url"] for m in hub.bus.query(hub.bus.keys.status("bridge"), "service-status")
               if m.fields["instance"] == "tok")
    assert url.endswith(f"?token={TOKEN}")
    base = url.split("?")[0].rstrip("/")
    for path in ("/", "/static/app.js", "/api/state"):
        code, reply = call(base + path)
        assert (code, reply["field"]) == (401, "token")
    assert call(base + "/api/state?token=wrong-wrong-wrong-wrong")[0] == 401
    assert post(base, {"action": "labels", "v0": 0.5})[0] == 401
    assert call(base + f"/api/state?token={TOKEN}")[0] == 200
    assert post(base, {"action": "labels", "v0": 0.5}, {"X-Ferl-Token": TOKEN}) == (200, {"ok": True})
    with urlopen(url, timeout=20) as r:  # the page itself, opened from the printed URL, sets the cookie
        assert r.status == 200 and "ferl_token=" in r.headers.get("Set-Cookie", "")

    async def ws(u):
        async with aiohttp.ClientSession() as s:
            try:
                async with s.ws_connect(u) as w:
                    return (await w.receive_json(timeout=20))["type"]
            except aiohttp.WSServerHandshakeError as e:
                return e.status

    wsbase = base.replace("http", "ws") + "/ws"
    assert asyncio.run(ws(wsbase)) == 401
    assert asyncio.run(ws(f"{wsbase}?token={TOKEN}")) == "state"
