"""The bridge's HTTP + WebSocket endpoint (aiohttp): the teaching page, its state, its requests.

Routes (every one behind :func:`guard`):

* ``GET /`` and ``GET /static/<file>``: the page (plain HTML/JS/CSS shipped in ``static/``);
* ``GET /api/state``: the :meth:`~.teaching.Teaching.snapshot`; ``GET /api/field?feature=NAME``:
  the drawn field of a feature;
* ``POST /api/cmd`` with a JSON request (:mod:`.requests`): ``200 {"ok": true, ...}`` or
  ``400 {"error": ..., "field": ...}``;
* ``GET /ws``: a WebSocket that pushes ``{"type": "state", ...}`` whenever the snapshot changed (at
  most every :data:`PUSH_PERIOD` s) and takes the same requests as ``/api/cmd`` (``{"req": n, ...}``
  is echoed in the ``{"type": "reply"}``).

Safety: the bridge listens on loopback unless told otherwise (``--host`` elsewhere needs
``--allow-remote`` and a ``--token``: :class:`~.__main__.BridgeConfig`). With a token, every request
(page, API, WebSocket) must carry it (``?token=``, ``X-Ferl-Token`` header or the cookie the page
gets), compared in constant time. The ``Host`` header must name the address the bridge is bound to
or ``localhost`` (no DNS rebinding), a WebSocket's ``Origin`` must match its host (another web site
open in the same browser cannot drive the arm), and requests must be ``application/json`` (no
cross-site form posts). Every error is a JSON object naming the field; nothing a client sends stops
the bridge.
"""

from __future__ import annotations

import asyncio
import hmac
import json
from importlib.resources import files
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from .requests import MAX_REQUEST_BYTES, BadRequest, parse
from .teaching import Teaching

PUSH_PERIOD = 0.1
"""Seconds between two state pushes to one WebSocket at most."""
STATIC = files(__package__) / "static"
TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css", ".png": "image/png", ".svg": "image/svg+xml"}
TEACHING = web.AppKey("teaching", Teaching)
SETTINGS = web.AppKey("settings", dict)


def error(status: int, problem: str, field: str | None = None) -> web.Response:
    return web.json_response({"error": problem, "field": field}, status=status)


def _token_of(request: web.Request) -> str:
    return request.query.get("token") or request.headers.get("X-Ferl-Token") or request.cookies.get("ferl_token") or ""


@web.middleware
async def guard(request: web.Request, handler) -> web.StreamResponse:
    """Host, token and origin checks on every request; every failure a JSON error, never a crash."""
    s = request.app[SETTINGS]
    host = (request.host or "").rsplit(":", 1)[0].strip("[]")
    if host not in s["hosts"]:
        return error(403, f"Host {request.host!r} is not this bridge's address", "Host")
    token = s["token"]
    if token and not hmac.compare_digest(_token_of(request).encode(), token.encode()):
        return error(401, "missing or wrong token (open the URL the bridge printed, with its ?token=)", "token")
    origin = request.headers.get("Origin")
    if origin is not None and urlsplit(origin).netloc != request.host:
        return error(403, f"Origin {origin!r} is not this page", "Origin")
    try:
        response = await handler(request)
    except BadRequest as exc:
        return error(400, exc.problem, exc.field)
    except web.HTTPRequestEntityTooLarge:
        return error(413, f"request larger than {MAX_REQUEST_BYTES} bytes", "body")
    except web.HTTPException as exc:
        if exc.status >= 400:
            return error(exc.status, exc.reason, "path" if exc.status == 404 else None)
        raise
    except Exception as exc:  # a bug must not take the bridge down: logged, answered
        log = s.get("log")
        if log is not None:
            log.error("request-failed", path=request.path, error=f"{type(exc).__name__}: {exc}")
        return error(500, f"internal error: {type(exc).__name__}: {exc}")
    if token and isinstance(response, web.Response) and request.path == "/":
        response.set_cookie("ferl_token", token, httponly=True, samesite="Strict")
    return response


async def index(request: web.Request) -> web.Response:
    return await static(request, "index.html")


async def static(request: web.Request, name: str | None = None) -> web.Response:
    name = name or request.match_info["name"]
    path = STATIC / name
    suffix = "." + name.rsplit(".", 1)[-1] if "." in name else ""
    if "/" in name or name.startswith(".") or suffix not in TYPES or not path.is_file():
        raise web.HTTPNotFound(reason=f"no such file: {name}")
    return web.Response(body=path.read_bytes(), content_type=TYPES[suffix], headers={"Cache-Control": "no-store"})


def _state(request: web.Request) -> dict[str, Any]:
    snap = request.app[TEACHING].snapshot()
    snap["config"] = request.app[SETTINGS]["page"]
    return snap


async def state(request: web.Request) -> web.Response:
    return web.json_response(_state(request))


async def field(request: web.Request) -> web.Response:
    from .requests import _name

    feature = _name("feature")(request.query.get("feature", ""))
    loop = asyncio.get_running_loop()
    return web.json_response(await loop.run_in_executor(None, request.app[TEACHING].field, feature))


async def _run(request: web.Request, body: Any) -> dict[str, Any]:
    action, fields = parse(body)
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(None, request.app[TEACHING].handle, action, fields)


async def command(request: web.Request) -> web.Response:
    if request.content_type != "application/json":
        raise BadRequest(f"expected Content-Type application/json, got {request.content_type!r}", field="Content-Type")
    try:
        body = json.loads(await request.read())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadRequest(f"not JSON: {exc}", field="body") from None
    return web.json_response(await _run(request, body))


async def websocket(request: web.Request) -> web.WebSocketResponse:
    ws = web.WebSocketResponse(max_msg_size=MAX_REQUEST_BYTES, heartbeat=20)
    await ws.prepare(request)
    teaching = request.app[TEACHING]

    async def push() -> None:
        last = -1
        while not ws.closed:
            if teaching.version != last:
                last = teaching.version
                await ws.send_json({"type": "state", **_state(request)})
            await asyncio.sleep(PUSH_PERIOD)

    pusher = asyncio.create_task(push())
    try:
        async for msg in ws:
            if msg.type != WSMsgType.TEXT:
                await ws.send_json({"type": "reply", "error": "expected a JSON text message", "field": "message"})
                continue
            req = None
            try:
                body = json.loads(msg.data)
                req = body.pop("req", None) if isinstance(body, dict) else None
                reply = await _run(request, body)
            except json.JSONDecodeError as exc:
                reply = {"error": f"not JSON: {exc}", "field": "message"}
            except BadRequest as exc:
                reply = {"error": exc.problem, "field": exc.field}
            except Exception as exc:  # answered, logged; the socket stays open
                reply = {"error": f"internal error: {type(exc).__name__}: {exc}", "field": None}
            await ws.send_json({"type": "reply", "req": req, **reply})
    finally:
        pusher.cancel()
    return ws


def make_app(teaching: Teaching, *, hosts: set[str], token: str = "", page: dict[str, Any] | None = None,
             log: Any = None) -> web.Application:
    """The bridge's aiohttp application (see the module docstring)."""
    app = web.Application(middlewares=[guard], client_max_size=MAX_REQUEST_BYTES)
    app[TEACHING] = teaching
    app[SETTINGS] = {"hosts": hosts, "token": token, "page": page or {}, "log": log}
    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/state", state)
    app.router.add_get("/api/field", field)
    app.router.add_post("/api/cmd", command)
    app.router.add_get("/ws", websocket)
    return app
