"""The process supervisor (``ferl up``, scenarios, tests, benchmarks): start services as real
processes, wait until they are up, stop and kill them; a Zenoh router process; polling helpers.

    with ServiceGroup() as group:
        bus = Bus(BusConfig(listen=(ep := loopback_endpoint(),)), "s1", "tester")
        sim = group.start("sim", "--session", "s1", "--connect", ep, "--rerun", "off")
        bus.wait_for("sim", 20)
        ...
    # every process still running is terminated (then killed) on exit
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from ferl.errors import FerlError

_ROOT = __name__.split(".")[0]
"""Import name of the services package: ``services`` in the source tree, ``ferl_services`` installed."""


class ServiceProcess:
    """One ``python -m services.<name>`` child; stderr goes to a file (never a pipe that can fill)."""

    def __init__(self, name: str, args: list[str], *, env: dict[str, str] | None = None, cwd: str | Path | None = None,
                 stderr_path: str | Path | None = None):
        self.name, self.args = name, list(args)
        self._err_file: IO[bytes]
        if stderr_path is None:
            fd, path = tempfile.mkstemp(prefix=f"ferl-{name}-", suffix=".log")
            self._err_file = os.fdopen(fd, "wb")
            self.stderr_path = Path(path)
        else:
            self.stderr_path = Path(stderr_path)
            self._err_file = open(self.stderr_path, "wb")
        e = dict(os.environ)
        e.setdefault("OMP_NUM_THREADS", "1")
        e["PYTHONUNBUFFERED"] = "1"
        e.update(env or {})
        module = f"{_ROOT}.{name.replace('-', '_')}"
        self.popen = subprocess.Popen([sys.executable, "-m", module, *self.args], stdout=subprocess.DEVNULL,
                                      stderr=self._err_file, env=e, cwd=cwd)
        self.pid = self.popen.pid
        self.hung = False
        self._terminated = False
        """Set when the process ignored SIGTERM for the whole timeout of :meth:`stop`."""

    @property
    def running(self) -> bool:
        return self.popen.poll() is None

    def signal(self, signum: int) -> None:
        if self.running:
            self.popen.send_signal(signum)
            if signum == signal.SIGTERM:
                self._terminated = True

    def stop(self, timeout: float = 15.0) -> int:
        """SIGTERM (once) and wait (SIGKILL after ``timeout``); returns the exit code."""
        if not self._terminated:
            self.signal(signal.SIGTERM)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.hung = True
            self.signal(signal.SIGUSR1)  # the service dumps its threads' stacks to its stderr
            try:
                self.popen.wait(1.0)
            except subprocess.TimeoutExpired:
                pass
            self.popen.kill()
            return self.popen.wait(5)

    def kill(self) -> int:
        """SIGKILL now (what a crash looks like to the others)."""
        if self.running:
            self.popen.kill()
        return self.popen.wait(5)

    def wait(self, timeout: float | None = None) -> int:
        return self.popen.wait(timeout)

    def stderr(self) -> str:
        self._err_file.flush()
        return self.stderr_path.read_text(errors="replace")

    def close(self) -> None:
        if self.running:
            self.stop()
        self._err_file.close()


class ServiceGroup:
    """Processes that are stopped together (terminate, then kill) when the group closes."""

    def __init__(self, **defaults) -> None:
        self.defaults = defaults
        self.processes: list[ServiceProcess] = []

    def start(self, name: str, *args: str, **kw) -> ServiceProcess:
        p = ServiceProcess(name, list(args), **{**self.defaults, **kw})
        self.processes.append(p)
        return p

    def interrupt(self, timeout: float = 30.0, last: tuple[str, ...] = ("recorder",)) -> dict[str, int]:
        """SIGINT every process (those named in ``last`` only once the others have exited, so the
        recorder sees their final messages) and wait; returns each one's exit code (killed after
        ``timeout``)."""
        codes: dict[str, int] = {}
        for group in ([p for p in self.processes if p.name not in last], [p for p in self.processes if p.name in last]):
            for p in group:
                p.signal(signal.SIGINT)
            for p in group:
                try:
                    codes[p.name] = p.wait(timeout)
                except subprocess.TimeoutExpired:
                    codes[p.name] = p.kill()
        return codes

    def close(self) -> None:
        for p in reversed(self.processes):
            p.signal(signal.SIGTERM)
        for p in reversed(self.processes):
            try:
                p.close()
            except Exception:
                p.kill()
            if p.hung:
                sys.stderr.write(f"--- {p.name} (pid {p.pid}) ignored SIGTERM; its stderr:\n{p.stderr_path.read_text(errors='replace')[-6000:]}\n")

    def __enter__(self) -> "ServiceGroup":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class LocalSession:
    """The session of a stack launched on this machine (``ferl up``, the online scenario, ``ferl
    teach``): its name, folder ``recordings/<name>`` with ``logs/`` (made by :meth:`create`), and
    the loopback endpoint the launcher listens on and its services connect to."""

    name: str
    recordings: Path
    endpoint: str

    @classmethod
    def create(cls, prefix: str, name: str | None, recordings: str | Path) -> "LocalSession":
        """``name``, or ``<prefix>-<UTC time>-<4 hex>``; makes ``<recordings>/<name>/logs``."""
        name = name or time.strftime(f"{prefix}-%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:4]
        from .bus import loopback_endpoint

        session = cls(name, Path(recordings), loopback_endpoint())
        session.logs.mkdir(parents=True, exist_ok=True)
        return session

    @property
    def dir(self) -> Path:
        return self.recordings / self.name

    @property
    def logs(self) -> Path:
        return self.dir / "logs"

    def service_args(self, rerun: str | None = None, rerun_url: str | None = None,
                     zenoh_config: str | Path | None = None) -> list[str]:
        """The options every service of the session gets: session, endpoint, recordings, and where
        given its Rerun mode and URL and a Zenoh config file."""
        args = ["--session", self.name, "--connect", self.endpoint, "--recordings", str(self.recordings)]
        if rerun is not None:
            args += ["--rerun", rerun]
        if rerun_url:
            args += ["--rerun-url", rerun_url]
        if zenoh_config is not None:
            args += ["--zenoh-config", str(zenoh_config)]
        return args


class ServiceFailed(FerlError, RuntimeError):
    """A service process exited, or did not come up in time, while it was being started."""


def wait_up(bus, procs: "dict[str, ServiceProcess]", timeout: float) -> None:
    """Wait until each of ``procs`` (service name -> process) is alive on ``bus``; raise
    :class:`ServiceFailed` at once when one of them exits, with the end of its stderr."""
    deadline = time.monotonic() + timeout
    pending = dict(procs)
    while pending:
        for name, p in list(pending.items()):
            if not p.running:
                tail = "\n".join(p.stderr().strip().splitlines()[-8:])
                raise ServiceFailed(f"{name} exited with code {p.popen.poll()} while starting; "
                                    f"the end of {p.stderr_path}:\n{tail}")
            if bus.wait_for(name, 0.1):
                del pending[name]
        if pending and time.monotonic() > deadline:
            raise ServiceFailed(f"{', '.join(pending)} did not come up within {timeout:.0f} s; "
                                f"see {', '.join(str(p.stderr_path) for p in pending.values())}")


def wait_until(condition, timeout: float = 20.0, interval: float = 0.01) -> bool:
    """Poll ``condition()`` until it is truthy (True) or ``timeout`` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while True:
        if condition():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(interval)


class Collector:
    """Thread-safe list of what a subscription received: ``bus.subscribe(key, schema, collector)``."""

    def __init__(self, check=None) -> None:
        self._lock = threading.Lock()
        self.items: list = []
        self.check = check
        """Optional ``check(message, key)`` run in the callback; its result is stored beside the message."""

    def __call__(self, message, key: str) -> None:
        extra = self.check(message, key) if self.check is not None else None
        with self._lock:
            self.items.append((message, key, extra))

    @property
    def messages(self) -> list:
        with self._lock:
            return [m for m, _, _ in self.items]

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)

    def wait(self, n: int = 1, timeout: float = 20.0) -> bool:
        return wait_until(lambda: len(self) >= n, timeout)


_ROUTER_CODE = """
import json, signal, sys, threading, zenoh
c = zenoh.Config.from_file(sys.argv[1])
for key, value in json.loads(sys.argv[2]).items():
    c.insert_json5(key, json.dumps(value))
session = zenoh.open(c)
print("ready", flush=True)
done = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: done.set())
done.wait()
session.close()
"""


class RouterProcess:
    """A Zenoh router in its own Python process (``zenoh.open`` with ``mode: "router"``), started from
    a json5 configuration file with some keys replaced (``{"listen/endpoints": [...], ...}``)."""

    def __init__(self, config_file: str | Path, overrides: dict | None = None, timeout: float = 20.0):
        self.popen = subprocess.Popen([sys.executable, "-c", _ROUTER_CODE, str(config_file), json.dumps(overrides or {})],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.popen.stdout.readline() if self.popen.stdout else ""
        if line.strip() != "ready":
            self.popen.kill()
            err = self.popen.stderr.read() if self.popen.stderr else ""
            raise RuntimeError(f"the router did not start: {err[-2000:]}")

    def close(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)

    def __enter__(self) -> "RouterProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
