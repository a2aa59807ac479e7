"""The runner every service uses: common CLI options, signals, bus, status, session folder, clean exit.

``run_service(name, argv, description=..., add_arguments=..., configure=..., body=...)``:

1. parses the common options (:func:`add_common_arguments`) plus the service's own (generated
   from its config dataclass, :mod:`.options`); a bad value exits with code 2 and
   ``<service>: error: <option>: <what is wrong>`` (``configure(args)`` raises a
   :class:`~ferl.errors.FerlError`, usually a :class:`ConfigError` naming the option, to report one);
2. opens the log (stderr + ``<recordings>/<session>/logs/<service>.jsonl``), the bus and the
   session folder (``config.json`` with schema versions and each service's configuration);
3. waits for ``--wait-for`` services (liveliness), opens Rerun through ``services.common.viz``
   unless ``--rerun off``, starts the status heartbeat (``ferl/<session>/status/<service>``,
   also a queryable);
4. calls ``body(ctx)`` (``lambda ctx: MyService(ctx).run()``: a class with one method per concern),
   which declares its subscriptions, calls ``ctx.ready()`` (liveliness token) and loops until
   ``ctx.stop`` is set by SIGINT/SIGTERM;
5. publishes the final status, closes Rerun, the bus and the log; returns body's exit code.
"""

from __future__ import annotations

import argparse
import faulthandler
import fcntl
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Callable, Literal

from ferl.errors import FerlError
from ferl.fileio import write_atomic

from . import codec
from .bus import MODES, Bus, BusConfig, BusError, Counters, host_name
from .keys import check_name
from .log import LEVELS, Logger
from .options import ConfigError, add_options, from_args, option

EXIT_CONFIG = 2
EXIT_FAILURE = 1


@dataclass(frozen=True)
class ServiceOptions:
    """The options every service takes (``service`` and ``bus`` are not options themselves; the
    bus's are :class:`BusConfig`'s fields, ``BUS_OPTIONS``)."""

    service: str = field(metadata=option(cli=False))
    session: str = "default"
    """Session name: key prefix ferl/<session>/ and recordings/<session>/."""
    bus: BusConfig = field(default_factory=BusConfig, metadata=option(cli=False))
    rerun: Literal["save", "connect", "off"] = "save"
    """Save to <recordings>/<session>/<service>.rrd, connect to a viewer, or off."""
    rerun_url: str | None = None
    """Viewer URL for --rerun connect (rerun+http://HOST:PORT/proxy)."""
    rerun_split_bytes: int = field(default=512_000_000, metadata=option(metavar="BYTES"))
    """--rerun save: continue in <service>-0001.rrd, -0002, ... once the file holds BYTES (0: never)."""
    rerun_split_seconds: float = field(default=0.0, metadata=option(metavar="S"))
    """--rerun save: continue in the next .rrd once the file is S seconds old (0: never)."""
    rerun_budget_bytes: int = field(default=0, metadata=option(metavar="BYTES"))
    """--rerun save: after a split, remove the service's oldest .rrd files until they total <= BYTES (0: keep all)."""
    recordings: Path = field(default=Path("recordings"), metadata=option(metavar="DIR"))
    """Root folder of session recordings."""
    instance: str = ""
    """Instance id (default: <host>-<pid>)."""
    status_period: float = field(default=1.0, metadata=option(metavar="S"))
    """Seconds between status messages."""
    wait_for: tuple[str, ...] = field(default=(), metadata=option(
        "wait until SERVICE is alive before starting (repeatable)", metavar="SERVICE", repeat=True))
    wait_timeout: float = field(default=30.0, metadata=option(metavar="S"))
    """How long --wait-for waits (s)."""
    log_level: str = field(default="info", metadata=option(choices=LEVELS))
    """Least severe log level written."""

    def __post_init__(self) -> None:
        check_name("session", self.session)
        object.__setattr__(self, "instance", check_name("instance", self.instance or f"{host_name()}-{os.getpid()}"))
        for s in self.wait_for:
            check_name("wait_for", s)
        if not self.status_period > 0:
            raise ConfigError(f"expected a positive number of seconds, got {self.status_period}", field="status_period")
        if not self.wait_timeout > 0:
            raise ConfigError(f"expected a positive number of seconds, got {self.wait_timeout}", field="wait_timeout")
        if self.rerun_url is not None and self.rerun != "connect":
            raise ConfigError("only used with --rerun connect", field="rerun_url")
        for name in ("rerun_split_bytes", "rerun_budget_bytes"):
            if getattr(self, name) < 0:
                raise ConfigError(f"expected a number of bytes >= 0 (0: off), got {getattr(self, name)}", field=name)
        if not (math.isfinite(self.rerun_split_seconds) and self.rerun_split_seconds >= 0):
            raise ConfigError(f"expected seconds >= 0 (0: off), got {self.rerun_split_seconds}",
                              field="rerun_split_seconds")
        if self.rerun_budget_bytes and not (self.rerun_split_bytes or self.rerun_split_seconds):
            raise ConfigError("needs --rerun-split-bytes or --rerun-split-seconds (it removes whole splits)",
                              field="rerun_budget_bytes")

    @property
    def session_dir(self) -> Path:
        return self.recordings / self.session


BUS_OPTIONS = {
    "mode": option("zenoh mode (peer: embedded, no router; default peer, or the --zenoh-config file's)",
                   choices=MODES),
    "listen": option("endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)", metavar="ENDPOINT", repeat=True),
    "connect": option("endpoint to connect to: the listening peer or the router (repeatable)", metavar="ENDPOINT",
                      repeat=True),
    "multicast_scouting": option("enable UDP multicast discovery (off by default)"),
    "config_file": option("Zenoh's own json5 configuration (TLS, user/password authentication, ACLs); "
                          "--mode/--listen/--connect override the keys they name", flag="--zenoh-config",
                          metavar="FILE"),
    "connect_timeout": option("client mode: how long to keep trying to reach the router", metavar="S"),
}
"""The fields of :class:`BusConfig` that are options."""


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("common service options")
    add_options(g, ServiceOptions)
    add_options(g, BusConfig, only=BUS_OPTIONS, meta=BUS_OPTIONS)


def options_from_args(service: str, args: argparse.Namespace) -> ServiceOptions:
    """Validated :class:`ServiceOptions`; raises ConfigError naming the bad option."""
    bus = from_args(BusConfig, args, only=BUS_OPTIONS, meta=BUS_OPTIONS)
    return from_args(ServiceOptions, args, service=service, bus=bus)


def _jsonable(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None  # status messages are strict JSON
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) else str(value)


def write_session_config(session_dir: Path, service: str, config: dict[str, Any]) -> Path:
    """Merge ``service``'s entry into ``<session_dir>/config.json`` (locked, atomic, durable); a
    config.json that is not such a file is moved to ``quarantine/`` and a new one started."""
    session_dir.mkdir(parents=True, exist_ok=True)
    path = session_dir / "config.json"
    with open(session_dir / ".config.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        data: dict[str, Any] = {}
        if path.exists():
            try:
                data = json.loads(path.read_text())
                if not isinstance(data, dict) or not isinstance(data.get("services", {}), dict):
                    raise ValueError("not an object with a 'services' object")
            except (ValueError, RecursionError, UnicodeDecodeError, OSError):
                (session_dir / "quarantine").mkdir(exist_ok=True)
                os.replace(path, session_dir / "quarantine" / f"config.json.{time.time_ns()}")
                data = {}
        data.setdefault("session", session_dir.name)
        data.setdefault("created", time.time())
        data["schema_versions"] = codec.schema_versions()
        data["framing_version"] = codec.FRAMING_VERSION
        from ferl.io.format import SCHEMA_VERSION as TRACE_FORMAT_VERSION

        data["trace_format_version"] = TRACE_FORMAT_VERSION
        data.setdefault("services", {})[service] = _jsonable(config)
        write_atomic(path, json.dumps(data, indent=2, sort_keys=True).encode(), mode=0o644)
    return path


class ServiceContext:
    """What a service body gets: options, its own config, bus, log, stop event, Rerun handle, status."""

    def __init__(self, options: ServiceOptions, args: argparse.Namespace, config: Any, bus: Bus, log: Logger,
                 stop: threading.Event, viz: Any):
        self.options, self.args, self.config = options, args, config
        self.bus, self.log, self.stop, self.viz = bus, log, stop, viz
        self.service = options.service
        self.session_dir = options.session_dir
        self.info: dict[str, Any] = {}
        """Service-specific status details (sent in every status message's ``info``)."""
        self.state = "starting"
        self.started = time.monotonic()
        self._status_pub = bus.publisher(bus.keys.status(options.service), "service-status")
        bus.serve(bus.keys.status(options.service), lambda key, params: [self._status_payload()])

    @property
    def counters(self) -> Counters:
        return self.bus.counters

    def _status_payload(self) -> bytes:
        return codec.encode("service-status", {
            "service": self.service, "instance": self.bus.instance, "session": self.options.session,
            "pid": os.getpid(), "state": self.state, "uptime": time.monotonic() - self.started,
            "wall_time": time.time(), "counters": self.counters.snapshot(), "info": _jsonable(self.info)})

    def publish_status(self, state: str | None = None) -> None:
        if state is not None:
            self.state = state
        self._status_pub.put_bytes(self._status_payload())

    def ready(self) -> None:
        """Declare the liveliness token (others' ``wait_for`` returns) and publish status ``ready``."""
        self.bus.announce()
        self.publish_status("ready")
        self.log.info("ready")

    def sleep(self, seconds: float) -> bool:
        """Sleep unless stopped; False once the service should stop."""
        return not self.stop.wait(seconds)


def _open_viz(options: ServiceOptions, log: Logger) -> Any:
    if options.rerun == "off":
        return None
    from . import viz

    kw = {"url": options.rerun_url} if options.rerun_url else {}
    handle = viz.init_rerun(options.service, options.session, options.rerun, options.recordings,
                            split_bytes=options.rerun_split_bytes, split_seconds=options.rerun_split_seconds,
                            budget_bytes=options.rerun_budget_bytes, **kw)

    def on_split(s: Any) -> None:
        log.info("rerun-split", path=str(s.path), previous=str(s.previous), previous_bytes=s.previous_bytes,
                 reason=s.reason)
        if s.removed:
            log.warning("rerun-budget", budget_bytes=options.rerun_budget_bytes, removed=[str(p) for p in s.removed],
                        removed_bytes=s.removed_bytes, total_bytes=s.total_bytes)

    handle.on_split = on_split
    log.info("rerun", mode=options.rerun, path=str(getattr(handle, "path", "") or ""), url=options.rerun_url)
    return handle


def run_service(service: str, argv: list[str] | None, *, description: str,
                add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
                configure: Callable[[argparse.Namespace], Any] | None = None,
                body: Callable[[ServiceContext], int | None]) -> int:
    """Run one service to completion; returns its exit code (see the module docstring)."""
    prog = f"ferl serve {service}"
    parser = argparse.ArgumentParser(prog=prog, description=description)
    if add_arguments is not None:
        add_arguments(parser)
    add_common_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2), message already printed
        return int(exc.code or 0)
    try:
        options = options_from_args(service, args)
        config = configure(args) if configure is not None else None
    except (FerlError, ValueError, KeyError, FileNotFoundError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return EXIT_CONFIG

    stop = threading.Event()
    # The handler only writes to a pipe: taking a lock in a signal handler (Event.set) deadlocks when
    # a second signal arrives while the first handler holds it. A watcher thread sets the event.
    wake_r, wake_w = os.pipe()

    def on_signal(signum: int, _frame: Any) -> None:
        try:
            os.write(wake_w, bytes([signum]))
        except OSError:
            pass

    def watch_signals() -> None:
        try:
            os.read(wake_r, 1)
        except OSError:
            return
        stop.set()

    threading.Thread(target=watch_signals, name="signals", daemon=True).start()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: stacks to stderr

    log = Logger(service, options.session, options.instance, level=options.log_level)
    try:
        log.open_file(options.session_dir / "logs" / f"{service}.jsonl")
    except OSError as exc:
        print(f"{prog}: error: --recordings: cannot write {options.session_dir}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    log.info("starting", pid=os.getpid(), mode=options.bus.mode, listen=list(options.bus.listen),
             connect=list(options.bus.connect), rerun=options.rerun, argv=list(argv if argv is not None else sys.argv[1:]))
    try:
        bus = Bus(options.bus, options.session, service, options.instance, log)
    except BusError as exc:
        log.error("bus-error", error=str(exc))
        print(f"{prog}: error: {exc}", file=sys.stderr)
        log.close()
        return EXIT_CONFIG
    viz = None
    ctx: ServiceContext | None = None
    rc = EXIT_FAILURE
    heartbeat: threading.Thread | None = None
    try:
        ctx = ServiceContext(options, args, config, bus, log, stop, None)
        write_session_config(options.session_dir, service, {
            "instance": options.instance, "pid": os.getpid(), "started": time.time(),
            "argv": list(argv if argv is not None else sys.argv[1:]), "options": options, "config": config})
        ctx.publish_status("starting")
        for other in options.wait_for:
            log.info("waiting-for", target=other, timeout=options.wait_timeout)
            if not bus.wait_for(other, options.wait_timeout) and not stop.is_set():
                raise ConfigError(f"service {other!r} did not appear within {options.wait_timeout} s", field="--wait-for")
        viz = _open_viz(options, log)
        ctx.viz = viz

        def beat() -> None:
            while not stop.wait(options.status_period):
                try:
                    ctx.publish_status()
                except Exception as exc:  # the bus may be closing
                    log.warning("status-error", error=str(exc))

        heartbeat = threading.Thread(target=beat, name="status", daemon=True)
        heartbeat.start()
        rc = int(body(ctx) or 0)
    except ConfigError as exc:
        log.error("config-error", error=str(exc))
        print(f"{prog}: error: {exc}", file=sys.stderr)
        rc = EXIT_CONFIG
    except Exception as exc:
        log.error("crashed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
        print(f"{prog}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        rc = EXIT_FAILURE
    finally:
        stop.set()
        if heartbeat is not None:
            heartbeat.join(timeout=2.0)
        try:
            if ctx is not None:
                ctx.publish_status("stopped" if rc == 0 else "failed")
        except Exception:
            pass
        if viz is not None:
            try:
                viz.close()
            except Exception as exc:
                log.warning("rerun-close-error", error=str(exc))
        bus.close()
        log.info("stopped", rc=rc, counters=bus.counters.snapshot())
        log.close()
    return rc
