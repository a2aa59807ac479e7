"""``ferl serve recorder``: every message of the session, durably and within declared budgets, in ``recordings/<session>/``.

Subscribes to ``ferl/<session>/**`` and to the session's liveliness tokens. The zenoh callbacks only
append the frame and its receive time to an inbox bounded in bytes (``--queue-bytes``) and frames
(``--queue``): above either the frame is dropped, counted and the gap recorded
(``/recorder/dropped``), so neither a flood nor a stalled disk blocks the bus or exhausts memory. One
writer thread checks, encodes and writes (:mod:`services.recorder.writer`; layout in
:mod:`services.common.recording`), closing a compressed chunk every ``--chunk-seconds`` (a SIGKILL
loses at most that), splitting the log by size and age and keeping it within a disk budget.

Only one recorder writes a session: it holds ``<session>/recorder.lock`` (``flock``) and refuses to
start when another recorder of the session is alive on the bus or holds the lock. A write error
(disk full, permissions) is logged and shown in status (``state: error``, ``info.writing: error``
and the message); the recorder
retries every second and, once it can write again, carries over what the file held and goes on.
Any other failure of the writer is caught, shown in status (``state: error``, ``info.error``) and
logged, and the service exits 1; it never exits 0 over a file it did not close.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import fcntl
import json
import os
import shutil
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..common import codec
from ..common import recording as R
from ..common.service import ConfigError, ServiceContext, run_service
from ..session.reader import LOCK_NAME, lock_content
from .writer import SessionWriter, WriterConfig, open_session_log


IDLE_POLL = 0.01
"""Seconds the writer sleeps when the inbox is empty: frames wait at most this long (chunks close every
``--chunk-seconds`` anyway); polling costs the zenoh callbacks nothing, where a wake-up per frame would."""


@dataclass(frozen=True)
class RecorderConfig:
    """Options of the recorder service."""

    writer: WriterConfig = field(default_factory=WriterConfig)
    queue: int = 200_000
    """Frames waiting for the writer at most (then new ones are dropped and counted)."""
    queue_bytes: int = 64 << 20
    """Bytes of frames waiting for the writer at most (then new ones are dropped and counted)."""
    scenario: str = ""
    """What the session runs (``default``, ``online``; shown by ``ferl session ls``)."""
    retry: float = 1.0
    """Seconds between attempts to write again after a write error."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = WriterConfig()
    p.add_argument("--chunk-seconds", type=float, default=d.chunk_seconds,
                   help="close (compress, write, fsync) a chunk at most this long after its first message (<= 1 s)")
    p.add_argument("--chunk-bytes", type=int, default=d.chunk_bytes, help="... or once it holds this many bytes")
    p.add_argument("--compression", default=d.compression, choices=("zstd", "lz4"))
    p.add_argument("--no-fsync", action="store_true", help="do not fsync after each chunk")
    p.add_argument("--split-bytes", type=int, default=d.split_bytes, metavar="B",
                   help=f"start a new split of the log once a file holds B bytes (0: never; default {d.split_bytes})")
    p.add_argument("--split-seconds", type=float, default=d.split_seconds, metavar="S",
                   help="... or once it is S seconds old (0: never)")
    p.add_argument("--budget-bytes", type=int, default=d.budget_bytes, metavar="B",
                   help="remove the oldest splits while the session's splits exceed B bytes (0: keep all)")
    p.add_argument("--max-channels", type=int, default=d.max_channels, help="channels per session at most")
    p.add_argument("--max-schemas", type=int, default=d.max_schemas, help="schemas per session at most")
    p.add_argument("--quarantine-bytes", type=int, default=d.quarantine_bytes, metavar="B",
                   help="bytes of quarantined frames kept whole per session (later ones: key, reason and size only)")
    p.add_argument("--quarantine-frame-bytes", type=int, default=d.quarantine_frame_bytes, metavar="B",
                   help="largest quarantined frame kept whole (larger ones: their first bytes)")
    p.add_argument("--max-channels-per-pattern", type=int, default=d.max_channels_per_pattern,
                   help="channels per declared key pattern with a placeholder, and per kind on undeclared keys")
    p.add_argument("--queue", type=int, default=RecorderConfig.queue, help="frames waiting for the writer at most")
    p.add_argument("--queue-bytes", type=int, default=RecorderConfig.queue_bytes, metavar="B",
                   help="bytes of frames waiting for the writer at most")
    p.add_argument("--scenario", default="", help="label of what the session runs (shown by `ferl session ls`)")


def configure(args: argparse.Namespace) -> RecorderConfig:
    try:
        writer = WriterConfig(chunk_seconds=args.chunk_seconds, chunk_bytes=args.chunk_bytes,
                              compression=args.compression, fsync=not args.no_fsync, split_bytes=args.split_bytes,
                              split_seconds=args.split_seconds, budget_bytes=args.budget_bytes,
                              max_channels=args.max_channels, max_schemas=args.max_schemas,
                              max_channels_per_pattern=args.max_channels_per_pattern,
                              quarantine_bytes=args.quarantine_bytes,
                              quarantine_frame_bytes=args.quarantine_frame_bytes)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.queue < 100:
        raise ConfigError(f"--queue: expected at least 100 frames, got {args.queue}")
    if args.queue_bytes < 1 << 20:
        raise ConfigError(f"--queue-bytes: expected at least 1 MiB (1048576), got {args.queue_bytes}")
    return RecorderConfig(writer=writer, queue=args.queue, queue_bytes=args.queue_bytes, scenario=args.scenario)


def _zenoh_ns(ts: Any) -> int | None:
    """A zenoh timestamp (the publisher's HLC time, NTP64 since the UNIX epoch) in ns, or None."""
    return None if ts is None else int(ts.get_time_as_ntp64().as_nanos())


def copy_schemas(session_dir: Path) -> Path:
    """``<session>/schemas/`` with the JSON Schemas this code speaks."""
    out = session_dir / "schemas"
    out.mkdir(parents=True, exist_ok=True)
    for name in codec.schemas():
        shutil.copyfile(codec.SCHEMA_DIR / f"{name}.json", out / f"{name}.json")
    return out


def _fixed_mmap_threshold() -> None:
    """Large frames come from mmap and go back to the system when freed (glibc otherwise raises its
    threshold after the first free, and a burst of big frames stays in the heap as RSS)."""
    try:
        ctypes.CDLL("libc.so.6").mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD: 1 MiB, fixed
    except (OSError, AttributeError):
        pass


class Inbox:
    """Frames between the zenoh callbacks and the writer, bounded in frames and bytes.

    ``put`` never blocks (zenoh's threads); what does not fit is counted by reason and key and taken
    by the writer as a drop report."""

    def __init__(self, max_frames: int, max_bytes: int, counters: Any):
        self.items: collections.deque = collections.deque()
        self.max_frames, self.max_bytes = max_frames, max_bytes
        self.bytes = 0
        self.high_frames = self.high_bytes = 0
        self._lock = threading.Lock()
        self._dropped: dict[str, dict[str, list[int]]] = {}
        self.counters = counters
        self.received = self.dropped = 0
        """Frames and tokens the callbacks were given (counted here, under the lock they take anyway)."""

    def fits(self, size: int, key: str) -> bool:
        """Whether a frame of ``size`` bytes would fit now; if not it is counted as dropped here."""
        if self.bytes + size <= self.max_bytes and len(self.items) < self.max_frames:
            return True
        return self.put(None, size, key)

    def put(self, item: tuple | None, size: int, key: str) -> bool:
        with self._lock:
            self.received += 1
            reason = "queue-bytes" if self.bytes + size > self.max_bytes else \
                "queue-frames" if len(self.items) >= self.max_frames else None
            if item is None:  # fits() found no room a moment ago
                reason = reason or "queue-bytes"
            if reason is None:
                self.bytes += size
                self.items.append(item)
                if self.bytes > self.high_bytes:
                    self.high_bytes = self.bytes
                return True
            keys = self._dropped.setdefault(reason, {})
            slot = keys.get(key) or keys.get("(other keys)")
            if slot is None:
                slot = keys[key if len(keys) < 100 else "(other keys)"] = [0, 0]
            slot[0] += 1
            slot[1] += size
            self.dropped += 1
        return False

    def take(self, most: int = 512) -> list[tuple]:
        """Up to ``most`` frames, oldest first."""
        out = []
        pop = self.items.popleft
        try:
            for _ in range(most):
                out.append(pop())
        except IndexError:
            pass
        if out:
            n = sum(it[-1] for it in out)
            with self._lock:
                self.bytes -= n
                self.high_frames = max(self.high_frames, len(self.items) + len(out))
        return out

    def drops(self) -> list[dict[str, Any]]:
        if not self._dropped:
            return []
        with self._lock:
            d, self._dropped = self._dropped, {}
        return [{"count": sum(v[0] for v in keys.values()), "bytes": sum(v[1] for v in keys.values()), "reason": r,
                 "keys": {k: v[0] for k, v in keys.items()}} for r, keys in d.items()]

    def __len__(self) -> int:
        return len(self.items)


class WriterThread(threading.Thread):
    """Owns the log: takes frames from the inbox, writes them, closes chunks on time, survives errors."""

    def __init__(self, ctx: ServiceContext, inbox: Inbox):
        super().__init__(name="recorder-writer", daemon=True)
        self.ctx, self.inbox = ctx, inbox
        self.cfg: RecorderConfig = ctx.config
        self.config_path = ctx.session_dir / "config.json"
        self.stopping = threading.Event()
        self._config_seen: bytes | None = None
        self._config_checked = 0.0
        self._reported = 0.0
        self.writer: SessionWriter | None = None
        self.error: str | None = None
        """The last write error (None: writing)."""
        self.fatal: str | None = None
        """Why the writer stopped for good (a failure that is not a write error)."""
        self.closed = False
        self.recorded = self.limit_dropped = 0
        """Frames written as their kind, and dropped over a channel or schema limit (plain ints: only
        this thread counts them; status shows them every ``chunk_seconds``)."""
        self._failures = 0
        self._unflushed: list = []

    @property
    def path(self) -> Path:
        return self.writer.path if self.writer is not None else self.ctx.session_dir / R.FILE_NAME

    # --- file ----------------------------------------------------------------------------------
    def _open(self) -> bool:
        try:
            self.writer, carried = open_session_log(self.ctx.session_dir, self.ctx.options.session, self.cfg.writer,
                                                    self.ctx.log)
        except OSError as exc:
            self._failed("open", exc)
            return False
        self.ctx.counters.inc("carried_over", carried)
        carried_until = self.writer.last_log_time
        for e in self._unflushed:  # the chunk whose write failed, again (unless it made it whole)
            if e[1] > carried_until:
                self.writer.rewrite(e)
        self._unflushed = []
        self._config_seen = None
        self.error = None
        self.ctx.info.update(writing="ok", error=None, path=str(self.writer.path))
        if self.ctx.state == "error":
            self.ctx.state = "ready"
        if self._failures:
            self.ctx.log.info("writing-again", path=str(self.writer.path), carried_over=carried)
        return True

    def _failed(self, what: str, exc: OSError) -> None:
        if self.writer is not None:
            self._unflushed += self.writer.abandon()
            self.writer = None
        msg = f"cannot {what} {self.path}: {exc.strerror or exc} (errno {exc.errno})"
        if msg != self.error:
            self.ctx.log.error("write-error", error=msg, retry_s=self.cfg.retry)
        self.error = msg
        self._failures += 1
        self.ctx.counters.inc("write_errors")
        self.ctx.info.update(writing="error", error=msg)
        self.ctx.state = "error"

    def _services_metadata(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._config_checked < 1.0:
            return
        self._config_checked = now
        try:
            raw = self.config_path.read_bytes()
            services = json.loads(raw).get("services", {})
        except (OSError, ValueError):
            return
        if raw != self._config_seen:
            self._config_seen = raw
            self.writer.add_metadata("ferl.services", {k: json.dumps(v, sort_keys=True) for k, v in services.items()})

    # --- loop ----------------------------------------------------------------------------------
    def _write(self, item: tuple) -> None:
        w = self.writer
        kind = item[0]
        if kind == "frame":
            _, key, payload, log_ns, ts, _ = item
            try:
                schema = w.write_frame(key, payload, log_ns, _zenoh_ns(ts))
            except OSError:
                raise
            except Exception as exc:  # a frame this code cannot handle: kept, never fatal
                w.quarantine(key, payload, "recorder-error", f"{type(exc).__name__}: {exc}", log_ns)
                self.ctx.log.warning("frame-failed", key=key, error=f"{type(exc).__name__}: {exc}")
                schema = "quarantine"
            if schema == "quarantine":
                self.ctx.counters.inc("quarantined")
            elif schema == "dropped":
                self.limit_dropped += 1
            else:
                self.recorded += 1
        elif kind == "too-large":
            _, key, size, log_ns, _ = item
            w.quarantine(key, None, "too-large", f"frame of {size} bytes exceeds {codec.MAX_MESSAGE}", log_ns, size)
            self.ctx.counters.inc("quarantined")
        else:
            _, obj, log_ns, _ = item
            w.write_local(R.LIVELINESS, obj, log_ns)

    def _report(self, force: bool = False) -> None:
        """Drops, events and status, at most every ``chunk_seconds``."""
        now = time.monotonic()
        if not force and now - self._reported < self.cfg.writer.chunk_seconds:
            return
        self._reported = now
        w = self.writer
        t = time.time_ns()
        c = self.ctx.counters
        c.set("recorded", self.recorded)
        c.set("received", self.inbox.received)
        c.set("dropped", self.inbox.dropped + self.limit_dropped)
        for d in self.inbox.drops() + w.drops.take():
            w.write_local(R.DROPPED, d, t)
        while w.events:
            e = w.events.pop(0)
            detail = {k: v for k, v in e.items() if k != "event"}
            if e["event"] == "split":
                self.ctx.log.info("split", **detail)
            else:
                self.ctx.log.warning(e["event"], **detail)
            w.write_local(R.EVENTS, e, t)
        self.ctx.info.update(messages=w.messages, chunks=w.chunks, quarantined=w.quarantined, queued=len(self.inbox),
                             queued_bytes=self.inbox.bytes, queue_high=self.inbox.high_frames,
                             queue_high_bytes=self.inbox.high_bytes, not_round_trip=w.not_round_trip,
                             path=str(w.path), split=w.file.index, splits_removed=w.splits_removed,
                             channels=len(w._channel_keys), quarantine_bytes=w.quarantine_bytes)

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - never die silently
            self.fatal = f"{type(exc).__name__}: {exc}"
            self.ctx.log.error("writer-failed", error=self.fatal, traceback=traceback.format_exc())
            self.ctx.info.update(writing="error", error=self.fatal)
            self.ctx.state = "error"
            try:
                if self.writer is not None:
                    self.writer.close()
                    self.closed = True
            except Exception:
                pass

    def _run(self) -> None:
        while True:
            if self.writer is None and not self._open():
                if self.stopping.is_set() or self.ctx.stop.wait(self.cfg.retry):
                    if not self._open():
                        return  # still cannot write: what is queued is lost (logged above)
                continue
            try:
                items = self.inbox.take()
                for item in items:
                    self._write(item)
                    if self.writer.chunk_full():  # a chunk never holds much more than --chunk-bytes
                        self.writer.flush()
                due = self.writer.due()
                if due is not None and due <= 0:
                    self.writer.flush()
                self._report()
                self._services_metadata()
                if not items:
                    if self.stopping.is_set():
                        self._report(force=True)
                        self._services_metadata(force=True)
                        self.writer.close()
                        self.closed = True
                        self.ctx.info.update(chunks=self.writer.chunks, messages=self.writer.messages)
                        return
                    due = self.writer.due()
                    time.sleep(IDLE_POLL if due is None else min(IDLE_POLL, max(due, 0.0005)))
            except OSError as exc:
                self._failed("write", exc)
                if self.stopping.is_set():
                    return  # stopping on a write error: the file stays cut (`ferl session recover` keeps it)


def _take_lock(ctx: ServiceContext) -> int:
    """Hold ``<session>/recorder.lock`` (raises ConfigError naming the recorder that holds it)."""
    path = ctx.session_dir / LOCK_NAME
    ctx.session_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        other = lock_content(fd)
        os.close(fd)
        raise ConfigError(f"another recorder (instance {other.get('instance', '?')}, pid {other.get('pid', '?')}) "
                          f"is recording session {ctx.options.session!r} into {ctx.session_dir}; stop it first",
                          field="--session") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps({"pid": os.getpid(), "instance": ctx.bus.instance, "started": time.time()}).encode(), 0)
    return fd


def body(ctx: ServiceContext) -> int:
    cfg: RecorderConfig = ctx.config
    bus = ctx.bus
    others = [i for _, i in bus.alive("recorder", timeout=1.0) if i != bus.instance]
    deadline = time.monotonic() + 3.0  # a recorder killed a moment ago: its token goes when zenoh sees the link close
    while others and time.monotonic() < deadline and not ctx.stop.wait(0.5):
        others = [i for _, i in bus.alive("recorder", timeout=1.0) if i != bus.instance]
    if others:
        raise ConfigError(f"another recorder of session {ctx.options.session!r} is alive on the bus (instance "
                          f"{others[0]}); only one records a session", field="--session")
    lock = _take_lock(ctx)
    _fixed_mmap_threshold()
    copy_schemas(ctx.session_dir)
    inbox = Inbox(cfg.queue, cfg.queue_bytes, ctx.counters)
    counters = ctx.counters
    limit = codec.MAX_MESSAGE

    def on_sample(sample: Any) -> None:  # zenoh's thread: as little as possible (the writer converts the timestamp)
        key = str(sample.key_expr)
        z = sample.payload
        size = len(z)
        if size > limit:  # never copied: recorded as its key and size
            inbox.put(("too-large", key, size, time.time_ns(), 64), 64, key)
        elif inbox.fits(size, key):  # (checked before the copy: a frame over the budget is never copied)
            inbox.put(("frame", key, z.to_bytes(), time.time_ns(), sample.timestamp, size), size, key)

    def on_token(sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        kind = "put" if str(sample.kind).upper().endswith("PUT") else "delete"
        inbox.put(("alive", {"service": parts[-2], "instance": parts[-1], "kind": kind}, time.time_ns(), 64), 64,
                  str(sample.key_expr))

    ctx.info.update({"path": str(ctx.session_dir / R.FILE_NAME), "scenario": cfg.scenario,
                     "chunk_seconds": cfg.writer.chunk_seconds, "writing": "ok", "error": None, "messages": 0,
                     "chunks": 0, "quarantined": 0, "queued": 0, "queued_bytes": 0, "queue_high": 0,
                     "queue_high_bytes": 0, "not_round_trip": 0, "split": 0, "splits_removed": 0, "channels": 0,
                     "quarantine_bytes": 0, "limits": {"queue": cfg.queue, "queue_bytes": cfg.queue_bytes,
                                                      "max_channels": cfg.writer.max_channels,
                                                      "max_schemas": cfg.writer.max_schemas,
                                                      "quarantine_bytes": cfg.writer.quarantine_bytes}})
    thread = WriterThread(ctx, inbox)
    thread.start()
    sub = bus.zenoh.declare_subscriber(f"{bus.keys.prefix}/**", on_sample)
    tokens = bus.zenoh.liveliness().declare_subscriber(bus.keys.alive_pattern(), on_token, history=True)
    ctx.ready()
    failed = False
    while ctx.sleep(0.5):
        if not thread.is_alive():
            failed = True
            break
    sub.undeclare()
    tokens.undeclare()
    thread.stopping.set()  # writes what was received before the stop, then closes
    thread.join()
    os.close(lock)
    if failed or thread.fatal:
        ctx.log.error("writer-died", error=thread.fatal or thread.error, path=str(thread.path))
        print(f"ferl serve recorder: error: the writer stopped: {thread.fatal or thread.error} "
              f"({'closed' if thread.closed else 'not closed: `ferl session recover` keeps what it holds'})",
              file=sys.stderr)
        return 1
    ctx.log.info("recorded", path=str(thread.path), messages=ctx.info.get("messages"), chunks=ctx.info.get("chunks"),
                 dropped=counters.get("dropped"), quarantined=counters.get("quarantined"))
    return 0 if thread.error is None and thread.closed else 1


def main(argv: list[str] | None = None) -> int:
    return run_service("recorder", argv, description="record every message of the session to session.mcap",
                       add_arguments=add_arguments, configure=configure, body=body)


if __name__ == "__main__":
    sys.exit(main())
