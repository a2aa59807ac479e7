"""``ferl serve recorder``: every message of the session, durably, in ``recordings/<session>/session.mcap``.

Subscribes to ``ferl/<session>/**`` and to the session's liveliness tokens. The zenoh callbacks only
copy the frame and the receive time into a bounded queue (never blocking the bus: when the queue
is full the frame is dropped and counted, and the drop is recorded); one writer thread decodes
and writes (:mod:`services.recorder.writer`; layout in :mod:`services.common.recording`), closing
a compressed chunk every ``--chunk-seconds`` (a SIGKILL loses at most that). Invalid frames go to
the quarantine channel. A write error (disk full, permissions) is logged and shown in status
(``info.writing: error``); the recorder retries every second and, once it can write again,
carries over what the file held and goes on. The services' configurations (``config.json``) are
written as MCAP metadata whenever they change, the schemas as attachments and into
``<session>/schemas/``.
"""

from __future__ import annotations

import argparse
import json
import queue
import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..common import codec
from ..common import recording as R
from ..common.service import ConfigError, ServiceContext, run_service
from .writer import SessionWriter, WriterConfig, open_session_file

_STOP = object()


@dataclass(frozen=True)
class RecorderConfig:
    """Options of the recorder service."""

    writer: WriterConfig = field(default_factory=WriterConfig)
    queue: int = 50_000
    """Frames waiting for the writer at most (then new ones are dropped and counted)."""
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
    p.add_argument("--queue", type=int, default=RecorderConfig.queue, help="frames waiting for the writer at most")
    p.add_argument("--scenario", default="", help="label of what the session runs (shown by `ferl session ls`)")


def configure(args: argparse.Namespace) -> RecorderConfig:
    try:
        writer = WriterConfig(chunk_seconds=args.chunk_seconds, chunk_bytes=args.chunk_bytes,
                              compression=args.compression, fsync=not args.no_fsync)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.queue < 100:
        raise ConfigError(f"--queue: expected at least 100 frames, got {args.queue}")
    return RecorderConfig(writer=writer, queue=args.queue, scenario=args.scenario)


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


class WriterThread(threading.Thread):
    """Owns the file: takes frames from the queue, writes them, closes chunks on time, survives errors."""

    def __init__(self, ctx: ServiceContext, inbox: "queue.Queue[Any]", dropped: "Dropped"):
        super().__init__(name="recorder-writer", daemon=True)
        self.ctx, self.inbox, self.dropped = ctx, inbox, dropped
        self.cfg: RecorderConfig = ctx.config
        self.path = ctx.session_dir / R.FILE_NAME
        self.config_path = ctx.session_dir / "config.json"
        self._config_seen: bytes | None = None
        self._config_checked = 0.0
        self.writer: SessionWriter | None = None
        self.error: str | None = None
        self._failures = 0
        self._unflushed: list = []
        """Messages of a chunk whose write failed (kept for the next file)."""
        self.queue_high = 0
        """Most frames seen waiting for the writer."""

    # --- file ----------------------------------------------------------------------------------
    def _open(self) -> bool:
        try:
            self.writer, carried = open_session_file(self.path, self.ctx.options.session, self.cfg.writer, self.ctx.log)
        except OSError as exc:
            self._failed("open", exc)
            return False
        self.ctx.counters.inc("carried_over", carried)
        carried_until = self.writer.last_log_time
        for e in self._unflushed:  # the chunk whose write failed, again (unless it made it whole)
            if e.log_time > carried_until:
                self.writer.write_entry(e)
        self._unflushed = []
        self._config_seen = None
        self.error = None
        self.ctx.info.update(writing="ok", error=None)
        if self._failures:
            self.ctx.log.info("writing-again", path=str(self.path), carried_over=carried)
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
    def _write(self, item: Any) -> None:
        kind = item[0]
        if kind == "frame":
            _, key, payload, log_ns, zns = item
            schema = self.writer.write_frame(key, payload, log_ns, zns)
            self.ctx.counters.inc("recorded")
            if schema == "quarantine":
                self.ctx.counters.inc("quarantined")
        else:
            _, obj, log_ns = item
            self.writer.write_local(R.LIVELINESS, obj, log_ns)
        report = self.dropped.take()
        if report is not None:
            self.writer.write_local(R.DROPPED, report, time.time_ns())

    def run(self) -> None:
        stopping = False
        while True:
            if self.writer is None and not self._open():
                if stopping or self.ctx.stop.wait(self.cfg.retry):
                    stopping = True
                    if not self._open():
                        return  # still cannot write: what is queued is lost (logged above)
                continue
            due = self.writer.due()
            self.queue_high = max(self.queue_high, self.inbox.qsize())
            try:
                item = self.inbox.get(timeout=0.25 if due is None else max(due, 0.0))
            except queue.Empty:
                item = None
            try:
                if item is _STOP:
                    stopping = True
                    self._services_metadata(force=True)
                    self.writer.close()
                    self.ctx.info.update(chunks=self.writer.chunks, messages=self.writer.messages)
                    return
                if item is not None:
                    self._write(item)
                due = self.writer.due()
                if due is not None and due <= 0:
                    self.writer.flush()
                self._services_metadata()
            except OSError as exc:
                self._failed("write", exc)
                if item is _STOP:
                    return
            w = self.writer
            if w is not None:
                self.ctx.info.update(messages=w.messages, chunks=w.chunks, quarantined=w.quarantined,
                                     queued=self.inbox.qsize(), queue_high=self.queue_high,
                                     not_round_trip=w.not_round_trip)


class Dropped:
    """Frames dropped on a full queue (counted in the zenoh thread, recorded by the writer)."""

    def __init__(self, counters: Any) -> None:
        self._lock = threading.Lock()
        self._keys: dict[str, int] = {}
        self.counters = counters

    def add(self, key: str) -> None:
        with self._lock:
            self._keys[key] = self._keys.get(key, 0) + 1
        self.counters.inc("dropped")

    def take(self) -> dict[str, Any] | None:
        if not self._keys:
            return None
        with self._lock:
            keys, self._keys = self._keys, {}
        return {"count": sum(keys.values()), "keys": keys}


def body(ctx: ServiceContext) -> int:
    cfg: RecorderConfig = ctx.config
    bus = ctx.bus
    copy_schemas(ctx.session_dir)
    inbox: queue.Queue = queue.Queue(maxsize=cfg.queue)
    dropped = Dropped(ctx.counters)
    counters = ctx.counters

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            inbox.put_nowait(("frame", key, sample.payload.to_bytes(), time.time_ns(), _zenoh_ns(sample.timestamp)))
        except queue.Full:
            dropped.add(key)
        counters.inc("received")

    def on_token(sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        kind = "put" if str(sample.kind).upper().endswith("PUT") else "delete"
        try:
            inbox.put_nowait(("alive", {"service": parts[-2], "instance": parts[-1], "kind": kind}, time.time_ns()))
        except queue.Full:
            dropped.add(str(sample.key_expr))

    ctx.info.update({"path": str(ctx.session_dir / R.FILE_NAME), "scenario": cfg.scenario,
                     "chunk_seconds": cfg.writer.chunk_seconds, "writing": "ok", "error": None, "messages": 0,
                     "chunks": 0, "quarantined": 0, "queued": 0, "queue_high": 0, "not_round_trip": 0})  # every key, before the writer runs
    thread = WriterThread(ctx, inbox, dropped)
    thread.start()
    sub = bus.zenoh.declare_subscriber(f"{bus.keys.prefix}/**", on_sample)
    tokens = bus.zenoh.liveliness().declare_subscriber(bus.keys.alive_pattern(), on_token, history=True)
    ctx.ready()
    while ctx.sleep(0.5):
        if not thread.is_alive():
            ctx.log.error("writer-died")
            return 1
    sub.undeclare()
    tokens.undeclare()
    inbox.put(_STOP)  # after every frame received before the stop
    thread.join()
    ctx.log.info("recorded", path=str(thread.path), messages=ctx.info.get("messages"), chunks=ctx.info.get("chunks"),
                 dropped=counters.get("dropped"), quarantined=counters.get("quarantined"))
    return 0 if thread.error is None else 1


def main(argv: list[str] | None = None) -> int:
    return run_service("recorder", argv, description="record every message of the session to session.mcap",
                       add_arguments=add_arguments, configure=configure, body=body)


if __name__ == "__main__":
    sys.exit(main())
