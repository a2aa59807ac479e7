"""Zenoh plumbing shared by the services: configuration, typed publishers/subscribers, queries, liveliness.

* :class:`BusConfig` — peer (default: embedded, no router; one process ``--listen``s, the others
  ``--connect``) or client (through a router). Multicast scouting is off unless asked for.
  ``--zenoh-config FILE`` starts from Zenoh's own json5 configuration (TLS, user/password
  authentication, ACLs); the command-line options override the keys they name. A session that
  listens on a non-loopback address without TLS or authentication logs a loud warning.
* :class:`Bus` — one zenoh session of one service instance. Publishers are reliable and, by
  default, ``CongestionControl.BLOCK`` (traces, commands, acks: nothing may be lost); the
  high-rate state stream is ``DROP`` (``congestion="drop"``): a stalled subscriber loses states
  (receivers see the gap in ``seq``) instead of stalling the sim's real-time loop;
  subscriptions decode with :mod:`services.common.codec` and count + log every rejected message
  (``rejected.<reason>``) instead of raising; :meth:`Bus.announce` declares the instance's
  liveliness token and :meth:`Bus.wait_for` waits for another service's token (no sleeps).
"""

from __future__ import annotations

import ipaddress
import json
import socket
import sys
import threading
import time
import traceback
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import zenoh

from ferl.errors import FerlError

from . import codec
from .codec import CodecError, Message
from .keys import Keys, check_name
from .log import Logger

MODES = ("peer", "client")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a peer with no --listen/--connect listens (the hub of a one-machine session)."""
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws", "unixpipe")
_SECURE = ("tls", "quic")
_LOCAL = ("unixsock-stream", "unixpipe")
CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}
_ZENOH_DEFAULT_LISTEN = zenoh.Config().get_json("listen/endpoints")


class BusError(FerlError, ValueError):
    """The bus cannot be configured or opened (bad endpoint, port in use, router unreachable)."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now on ``host``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int | None = None) -> str:
    """``tcp/127.0.0.1:<port>`` (a free port when none is given)."""
    return f"tcp/127.0.0.1:{free_port() if port is None else int(port)}"


def host_name() -> str:
    """This machine's name, cut to 40 characters of a valid name (instance ids are ``<host>-<...>``)."""
    host = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())[:40].lstrip("_.-")
    return host or "host"


def _check_endpoint(what: str, ep: str) -> str:
    if not isinstance(ep, str) or "/" not in ep or ep.split("/", 1)[0] not in _PROTOCOLS or not ep.split("/", 1)[1]:
        raise BusError(f"expected an endpoint like tcp/127.0.0.1:7447, got {ep!r}", field=what)
    return ep


@dataclass(frozen=True)
class BusConfig:
    """How a service joins the zenoh network."""

    mode: str | None = None
    """``peer`` (embedded network, no router) or ``client`` (through a router); None: the
    ``config_file``'s mode, else peer."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on (peer mode). A peer with neither listen nor connect listens on DEFAULT_ENDPOINT."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (the listening peer, or the router in client mode)."""
    multicast_scouting: bool = False
    """UDP multicast discovery; off so that tests and CI never find strangers' sessions."""
    connect_timeout: float = 10.0
    """Client mode: how long to retry reaching the router before failing (s)."""
    config_file: Path | None = None
    """Zenoh's own json5 configuration to start from (``--zenoh-config``); the other fields override
    the keys they set (mode, listen/connect endpoints when given, multicast scouting)."""

    def __post_init__(self) -> None:
        if self.mode is None:
            object.__setattr__(self, "mode", file_mode(Path(self.config_file)) if self.config_file else "peer")
        if self.mode not in MODES:
            raise BusError(f"expected one of {MODES}, got {self.mode!r}", field="mode")
        object.__setattr__(self, "listen", tuple(_check_endpoint("listen", e) for e in self.listen))
        object.__setattr__(self, "connect", tuple(_check_endpoint("connect", e) for e in self.connect))
        file_connect: list[str] = []
        if self.config_file is not None:
            object.__setattr__(self, "config_file", Path(self.config_file))
            file_connect = _endpoints(_read_config_file(self.config_file), "connect", self.mode)
        if self.mode == "client" and not self.connect and not file_connect:
            raise BusError("mode client: give the router's endpoint with --connect (e.g. tcp/router:7447)")
        if self.mode == "client" and self.listen:
            raise BusError("mode client: a client cannot --listen; use --mode peer or drop --listen")
        if not self.connect_timeout > 0:
            raise BusError(f"expected a positive number of seconds, got {self.connect_timeout!r}",
                           field="connect_timeout")

    def zenoh_config(self) -> zenoh.Config:
        c = _read_config_file(self.config_file) if self.config_file is not None else zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        # every sample carries its publisher's time (HLC): the recorder's publish time, the order of a replay
        c.insert_json5("timestamping/enabled", "true")
        # zenoh's own default listens on every interface: ours (loopback) unless the file names endpoints
        file_listens = self.config_file is not None and c.get_json("listen/endpoints") != _ZENOH_DEFAULT_LISTEN
        if self.mode == "peer" and (self.listen or not file_listens):
            listen = list(self.listen) or (["tcp/127.0.0.1:0"] if self.connect else [DEFAULT_ENDPOINT])
            c.insert_json5("listen/endpoints", json.dumps(listen))
        if self.connect:
            c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.mode == "client":
            c.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout * 1000)))
        if self.config_file is None:  # zenoh reassembles messages up to 1 GiB by default
            c.insert_json5("transport/link/rx/max_message_size", json.dumps(codec.MAX_MESSAGE))
        return c


def _read_config_file(path: Path) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh.ZError, or a json5 error
        raise BusError(f"cannot read {path}: {exc}", field="--zenoh-config") from None


def file_mode(path: Path) -> str:
    """The ``mode`` of a zenoh json5 configuration file (``peer`` when it sets ``router``)."""
    mode = json.loads(_read_config_file(path).get_json("mode"))
    return mode if mode in MODES else "peer"


def _endpoints(c: zenoh.Config, what: str, mode: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints a zenoh config gives a session of ``mode``."""
    try:
        eps = json.loads(c.get_json(f"{what}/endpoints"))
    except Exception:
        return []
    if isinstance(eps, dict):  # per-mode form {"router": [...], "peer": [...], "client": [...]}
        eps = eps.get(mode, [])
    return [str(e) for e in eps or []]


def _is_local(endpoint: str) -> bool:
    proto, _, addr = endpoint.partition("/")
    if proto in _LOCAL:
        return True
    host = addr.split("#", 1)[0].split("?", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: assume it is reachable from elsewhere
        return False


def insecure_listeners(c: zenoh.Config, mode: str) -> list[str]:
    """Endpoints ``c`` listens on beyond this machine with neither TLS nor authentication of the
    connecting side (a ``transport/auth/usrpwd/dictionary_file``)."""
    try:
        auth = json.loads(c.get_json("transport/auth/usrpwd"))
    except Exception:
        auth = None
    authenticated = isinstance(auth, dict) and bool(auth.get("dictionary_file"))
    return [e for e in _endpoints(c, "listen", mode)
            if not _is_local(e) and e.partition("/")[0] not in _SECURE and not authenticated]


class Counters:
    """Thread-safe named counters (reported in service-status messages)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, float] = {}

    def inc(self, name: str, n: float = 1) -> None:
        with self._lock:
            self._values[name] = self._values.get(name, 0) + n

    def set(self, name: str, value: float) -> None:
        with self._lock:
            self._values[name] = value

    def get(self, name: str, default: float = 0) -> float:
        with self._lock:
            return self._values.get(name, default)

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            return dict(self._values)


class Publisher:
    """Publishes messages of one schema on one key, reliably; under congestion it waits (``block``,
    the default) or drops for the congested receivers only (``drop``: the state stream)."""

    def __init__(self, bus: "Bus", key: str, schema: str, *, express: bool = False,
                 priority: zenoh.Priority | None = None, congestion: str = "block"):
        codec.schema(schema)
        if congestion not in CONGESTION:
            raise BusError(f"congestion: expected one of {sorted(CONGESTION)}, got {congestion!r}")
        self.bus, self.key, self.schema, self.congestion = bus, key, schema, congestion
        kw: dict[str, Any] = {"congestion_control": CONGESTION[congestion],
                              "reliability": zenoh.Reliability.RELIABLE, "express": express}
        if priority is not None:
            kw["priority"] = priority
        self._pub = bus.zenoh.declare_publisher(key, **kw)

    def put(self, fields: Mapping[str, Any] | None = None, arrays: Mapping[str, Any] | None = None) -> int:
        """Encode and send; returns the payload size in bytes."""
        payload = codec.encode(self.schema, fields, arrays)
        self.put_bytes(payload)
        return len(payload)

    def put_bytes(self, payload: bytes) -> None:
        self._pub.put(payload)
        self.bus.counters.inc(f"published.{self.schema}")

    @property
    def matching(self) -> bool:
        """Whether a subscriber matches this publisher now."""
        return bool(self._pub.matching_status.matching)

    def wait_matching(self, timeout: float = 10.0) -> bool:
        """Wait until some subscriber matches (so the first messages are not sent to nobody)."""
        deadline = time.monotonic() + timeout
        while not self.matching:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def undeclare(self) -> None:
        self._pub.undeclare()


class Bus:
    """The zenoh session of one service instance, with its keys, counters and logger."""

    def __init__(self, config: BusConfig, session: str, service: str, instance: str | None = None,
                 log: Logger | None = None, counters: Counters | None = None):
        self.config = config
        self.keys = Keys(session)
        self.service = check_name("service", service)
        self.instance = check_name("instance", instance or f"{host_name()}-{uuid.uuid4().hex[:8]}")
        self.log = log or Logger(service, session, self.instance)
        self.counters = counters or Counters()
        self._reject_logged: dict[str, int] = {}
        self._token: Any = None
        self._entities: list[Any] = []
        zconfig = config.zenoh_config()
        exposed = insecure_listeners(zconfig, config.mode)
        if exposed:
            self.counters.set("insecure_listeners", len(exposed))
            self.log.warning("insecure-listener", endpoints=exposed,
                             error="listening beyond loopback without TLS or authentication: anyone who "
                                   "reaches these endpoints can read and write every session; use "
                                   "--zenoh-config with tls/ endpoints or transport/auth/usrpwd and ACLs")
            print(f"WARNING: {service}: listening on {', '.join(exposed)} without TLS or authentication: anyone "
                  "who can reach it can read and command every ferl session (see README, 'Limits and trust')",
                  file=sys.stderr, flush=True)
        try:
            self.zenoh = zenoh.open(zconfig)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open the zenoh session ({config.mode}, listen={list(config.listen)}, "
                           f"connect={list(config.connect)}): {exc}") from None
        self._closed = False

    # --- sending -------------------------------------------------------------------------------
    def publisher(self, key: str, schema: str, **kw: Any) -> Publisher:
        pub = Publisher(self, key, schema, **kw)
        self._entities.append(pub)
        return pub

    def put(self, key: str, schema: str, fields: Mapping[str, Any] | None = None,
            arrays: Mapping[str, Any] | None = None) -> None:
        """One reliable put (BLOCK) without declaring a publisher."""
        self.put_encoded(key, schema, codec.encode(schema, fields, arrays))

    def put_encoded(self, key: str, schema: str, payload: bytes) -> None:
        """One reliable put (BLOCK) of an already encoded ``schema`` message."""
        self.zenoh.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self.counters.inc(f"published.{schema}")

    # --- receiving -----------------------------------------------------------------------------
    def reject(self, key: str, error: CodecError | Exception, reason: str | None = None) -> None:
        """Count and log a rejected message (the first 20 per reason, then every 1000th)."""
        reason = reason or getattr(error, "reason", "malformed")
        self.counters.inc("rejected")
        self.counters.inc(f"rejected.{reason}")
        n = self._reject_logged.get(reason, 0) + 1
        self._reject_logged[reason] = n
        if n <= 20 or n % 1000 == 0:
            self.log.warning("rejected", key=str(key), reason=reason, error=str(error), count=n)

    def error(self, handler: str, exc: BaseException, **context: Any) -> None:
        """Count (``errors.<handler>``) and log (the first 20, then every 1000th) an exception a message
        handler raised, then carry on."""
        self.counters.inc("errors")
        self.counters.inc(f"errors.{handler}")
        n = self._reject_logged.get(f"error:{handler}", 0) + 1
        self._reject_logged[f"error:{handler}"] = n
        if n <= 20 or n % 1000 == 0:
            self.log.error("handler-error", handler=handler, error=f"{type(exc).__name__}: {str(exc)[:500]}",
                           traceback=traceback.format_exc(limit=5), count=n, **context)

    def subscribe(self, key: str, schema: str | Iterable[str], callback: Callable[[Message, str], None],
                  handler: str | None = None) -> Any:
        """Call ``callback(message, key)`` for each valid message on ``key``; reject the rest (counted).
        An exception in ``callback`` is counted as ``errors.<handler>`` (default: the schema) and logged."""
        sub = self.zenoh.declare_subscriber(key, self._decoding(schema, callback, handler))
        self._entities.append(sub)
        return sub

    def subscribe_in_order(self, pattern: str, routes: Mapping[str, tuple[str, Callable[[Message, str], None]]]) -> Any:
        """One subscription on ``pattern`` for several keys ``{key: (schema, callback)}`` (others are
        ignored undecoded), so that their callbacks run in arrival order: zenoh-python runs each
        subscription's callbacks on a thread of its own, where a message of one key can overtake
        queued messages of another."""
        handlers = {k: self._decoding(schema, cb) for k, (schema, cb) in routes.items()}

        def on_sample(sample: zenoh.Sample) -> None:
            handler = handlers.get(str(sample.key_expr))
            if handler is not None:
                handler(sample)

        sub = self.zenoh.declare_subscriber(pattern, on_sample)
        self._entities.append(sub)
        return sub

    def _decoding(self, schema: str | Iterable[str], callback: Callable[[Message, str], None],
                  handler: str | None = None) -> Callable[[zenoh.Sample], None]:
        expect = schema if isinstance(schema, str) else tuple(schema)
        label = handler or (expect if isinstance(expect, str) else "|".join(expect))

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            try:
                msg = codec.decode(sample.payload, expect)
            except CodecError as exc:
                self.reject(k, exc)
                return
            self.counters.inc(f"received.{msg.schema}")
            try:
                callback(msg, k)
            except Exception as exc:  # a bad message must never kill the zenoh thread
                self.error(label, exc, key=k)

        return on_sample

    def serve(self, key: str, handler: Callable[[str, dict[str, str]], Iterable[bytes]]) -> Any:
        """A queryable on ``key``: ``handler(key, parameters)`` yields encoded replies (any number)."""

        def on_query(query: zenoh.Query) -> None:
            params = {k: v for k, v in dict(query.parameters).items()}
            self.counters.inc("queries")
            try:
                for payload in handler(str(query.key_expr), params):
                    query.reply(key, payload)
            except Exception as exc:
                self.counters.inc("errors.query")
                self.log.error("query-error", key=str(query.selector), error=f"{type(exc).__name__}: {exc}")
                query.reply_err(f"{type(exc).__name__}: {exc}".encode())
            finally:
                query.drop()

        q = self.zenoh.declare_queryable(key, on_query)
        self._entities.append(q)
        return q

    def query(self, selector: str, schema: str | Iterable[str] | None = None, timeout: float = 10.0) -> list[Message]:
        """Every reply to ``selector`` (no consolidation), decoded; bad replies are rejected and counted."""
        out: list[Message] = []
        replies = self.zenoh.get(selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE,
                                 target=zenoh.QueryTarget.ALL)
        for reply in replies:
            if reply.ok is None:
                self.counters.inc("rejected.query-error")
                self.log.warning("query-error", selector=selector, error=reply.err.payload.to_bytes().decode(errors="replace"))
                continue
            try:
                out.append(codec.decode(reply.ok.payload, schema))
            except CodecError as exc:
                self.reject(str(reply.ok.key_expr), exc)
        return out

    # --- liveliness ----------------------------------------------------------------------------
    def announce(self) -> None:
        """Declare this instance alive (``ferl/<session>/alive/<service>/<instance>``)."""
        if self._token is None:
            self._token = self.zenoh.liveliness().declare_token(self.keys.alive(self.service, self.instance))

    def withdraw(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def alive(self, service: str | None = None, timeout: float = 2.0) -> list[tuple[str, str]]:
        """(service, instance) of every live instance (of ``service``) right now."""
        out = []
        for reply in self.zenoh.liveliness().get(self.keys.alive_pattern(service), timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                out.append((parts[-2], parts[-1]))
        return sorted(out)

    def status(self, service: str, timeout: float = 5.0) -> dict[str, Any]:
        """The fields of ``service``'s status (its queryable ``status/<service>``); {} when none replies."""
        replies = self.query(self.keys.status(service), "service-status", timeout=timeout)
        return replies[0].fields if replies else {}

    def wait_for(self, service: str, timeout: float = 30.0, instance: str | None = None) -> list[str]:
        """Instances of ``service`` once one (or ``instance``) is alive; [] after ``timeout`` seconds."""
        found: set[str] = set()
        event = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if sample.kind == zenoh.SampleKind.PUT:
                found.add(name)
            else:
                found.discard(name)
            if found and (instance is None or instance in found):
                event.set()

        sub = self.zenoh.liveliness().declare_subscriber(self.keys.alive_pattern(service), on_token, history=True)
        try:
            ok = event.wait(timeout)
        finally:
            sub.undeclare()
        return sorted(found) if ok else []

    # --- lifetime ------------------------------------------------------------------------------
    def close(self) -> None:
        """Withdraw the token, undeclare everything and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.withdraw()
        finally:
            for e in reversed(self._entities):
                try:
                    e.undeclare()
                except Exception:
                    pass
            self.zenoh.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
