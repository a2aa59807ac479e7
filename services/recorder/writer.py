"""The recorder's file: bus frames -> ``session.mcap`` (layout in :mod:`services.common.recording`).

:class:`SessionWriter` decodes each frame (an invalid one goes to the quarantine channel, bytes
kept), registers a channel per (key, schema, version) with the schema record of that version,
and closes the chunk in progress every ``chunk_seconds`` (or ``chunk_bytes``), flushing it to the
file (and fsync), so a SIGKILL loses at most that chunk. :func:`open_session_file` starts the file
and, when a previous ``session.mcap`` is there (a recorder restarted after a crash, or after a
write error), first copies what of it is readable into the new file.
"""

from __future__ import annotations

import base64
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from mcap.writer import CompressionType, Writer

from ..common import codec
from ..common import recording as R


@dataclass(frozen=True)
class PendingEntry:
    """A message written to a chunk that was not yet flushed (the fields of a reader's Entry)."""

    topic: str
    schema: str
    version: str
    log_time: int
    publish_time: int
    data: bytes


@dataclass(frozen=True)
class WriterConfig:
    """How the recorder writes."""

    chunk_seconds: float = 0.5
    """A chunk is closed (compressed, written, flushed) this long after its first message at most:
    the most data a SIGKILL can lose."""
    chunk_bytes: int = 4 << 20
    """... or once it holds this many bytes of messages."""
    compression: str = "zstd"
    """zstd or lz4."""
    fsync: bool = True
    """fsync after every chunk (also survive a power cut, not only a killed process)."""

    def __post_init__(self) -> None:
        if not 0 < self.chunk_seconds <= 1.0:
            raise ValueError(f"--chunk-seconds: expected 0 < s <= 1, got {self.chunk_seconds!r}")
        if not isinstance(self.chunk_bytes, int) or self.chunk_bytes < 1024:
            raise ValueError(f"--chunk-bytes: expected an integer >= 1024, got {self.chunk_bytes!r}")
        if self.compression not in ("zstd", "lz4"):
            raise ValueError(f"--compression: expected zstd or lz4, got {self.compression!r}")


class SessionWriter:
    """An open ``session.mcap`` (not thread-safe: one writer thread owns it)."""

    def __init__(self, path: Path, session: str, config: WriterConfig, *, attach: bool = True):
        self.path, self.session, self.config = Path(path), session, config
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        compression = CompressionType.ZSTD if config.compression == "zstd" else CompressionType.LZ4
        self.mcap = Writer(self._fh, chunk_size=1 << 40, compression=compression)  # we close chunks ourselves
        self.mcap.start(profile=R.PROFILE, library=f"ferl-recorder {R.FORMAT_VERSION}")
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[tuple[str, str, str], int] = {}
        self._channel_key: dict[int, tuple[str, str, str]] = {}
        self.pending: list[PendingEntry] = []
        self.last_log_time = 0
        """The messages of the chunk in progress (written again by the next file after a write error)."""
        self.chunk_started: float | None = None
        self.chunk_bytes = 0
        self.chunk_messages = 0
        self.messages = 0
        self.quarantined = 0
        self.not_round_trip = 0
        self.chunks = 0
        self.closed = False
        if attach:
            self.mcap.add_metadata("ferl.recording", {
                "format_version": R.FORMAT_VERSION, "session": session, "framing_version": str(codec.FRAMING_VERSION),
                "schema_versions": json.dumps(codec.schema_versions(), sort_keys=True), "started": repr(time.time())})
            for name, sch in sorted(codec.schemas().items()):
                self.mcap.add_attachment(time.time_ns(), time.time_ns(), f"schemas/{name}.json", "application/schema+json",
                                         json.dumps(sch.document, indent=2).encode())
            self._fh.flush()

    # --- channels ------------------------------------------------------------------------------
    def _schema_id(self, name: str, version: str) -> int:
        sid = self._schemas.get((name, version))
        if sid is None:
            if name in codec.schemas():
                doc, title = R.mcap_schema(name), R.schema_name(name, version)
            else:
                doc = next(d for d in R.LOCAL_SCHEMAS.values() if d["title"] == name)
                title = f"ferl.{name}"
            sid = self.mcap.register_schema(title, "jsonschema", json.dumps(doc).encode())
            self._schemas[(name, version)] = sid
        return sid

    def _channel_id(self, topic: str, schema: str, version: str) -> int:
        cid = self._channels.get((topic, schema, version))
        if cid is None:
            cid = self.mcap.register_channel(topic, "json", self._schema_id(schema, version),
                                             {"ferl.schema": schema, "ferl.version": version})
            self._channels[(topic, schema, version)] = cid
            self._channel_key[cid] = (topic, schema, version)
        return cid

    # --- messages ------------------------------------------------------------------------------
    def _add(self, cid: int, data: bytes, log_ns: int, pub_ns: int, now: float) -> None:
        if self.chunk_started is None:
            self.chunk_started = now
        self.pending.append(PendingEntry(*self._channel_key[cid], log_ns, pub_ns, data))
        self.last_log_time = max(self.last_log_time, log_ns)
        self.mcap.add_message(cid, log_time=log_ns, data=data, publish_time=pub_ns)
        self.chunk_bytes += len(data)
        self.chunk_messages += 1
        self.messages += 1

    def write_frame(self, key: str, payload: bytes, log_ns: int, zenoh_ns: int | None = None) -> str:
        """Record one bus frame; returns its schema name, or ``quarantine``."""
        now = time.monotonic()
        try:
            msg = codec.decode(payload)
        except codec.CodecError as exc:
            self.write_local(R.QUARANTINE, {"key": key, "reason": exc.reason, "error": str(exc), "size": len(payload),
                                            "frame_base64": base64.b64encode(payload).decode()}, log_ns)
            self.quarantined += 1
            return "quarantine"
        data = R.record_bytes(msg, payload)
        if R.frame_of(data) != payload:  # the record alone would not replay this frame exactly
            rec = R.parse(data)
            rec["frame_base64"] = base64.b64encode(payload).decode()
            data = R.encode(rec)
            self.not_round_trip += 1
        cid = self._channel_id(key, msg.schema, msg.version)
        self._add(cid, data, log_ns, R.publish_time_ns(msg.fields, zenoh_ns, log_ns), now)
        return msg.schema

    def write_local(self, suffix: str, obj: Mapping[str, Any], log_ns: int) -> None:
        """A recorder channel message (quarantine, liveliness, dropped)."""
        title = R.LOCAL_SCHEMAS[suffix]["title"]
        cid = self._channel_id(R.local_topic(self.session, suffix), title, "1.0")
        self._add(cid, R.encode(obj), log_ns, log_ns, time.monotonic())

    def write_entry(self, e: Any) -> None:
        """A message read back from a recording (:class:`services.session.reader.Entry`), unchanged."""
        cid = self._channel_id(e.topic, e.schema, e.version or "1.0")
        self._add(cid, e.data, e.log_time, e.publish_time, time.monotonic())

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self.mcap.add_metadata(name, dict(data))

    # --- chunks --------------------------------------------------------------------------------
    def due(self, now: float | None = None) -> float | None:
        """Seconds until the chunk in progress must be closed (None: no chunk in progress)."""
        if self.chunk_started is None:
            return None
        if self.chunk_bytes >= self.config.chunk_bytes:
            return 0.0
        return self.chunk_started + self.config.chunk_seconds - (time.monotonic() if now is None else now)

    def flush(self) -> int:
        """Close the chunk in progress: compress, write, flush (and fsync); returns its messages."""
        n = self.chunk_messages
        self.mcap.flush()
        if self.config.fsync:
            os.fsync(self._fh.fileno())
        if n:
            self.chunks += 1
        self.chunk_started, self.chunk_bytes, self.chunk_messages = None, 0, 0
        self.pending = []
        return n

    def close(self) -> None:
        """Write the last chunk, the index and the footer; fsync and close."""
        if self.closed:
            return
        self.closed = True
        self.mcap.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()

    def abandon(self) -> list["PendingEntry"]:
        """Close the file handle without finishing (after a write error); returns the messages of the
        chunk in progress, for the next file."""
        self.closed = True
        try:
            self._fh.close()
        except OSError:
            pass
        return self.pending


def open_session_file(path: Path, session: str, config: WriterConfig, log: Any = None) -> tuple[SessionWriter, int]:
    """A new :class:`SessionWriter` on ``path`` holding first whatever of an earlier file there was
    readable; returns (writer, messages carried over).

    The earlier file is renamed to ``<name>.resume`` before the copy and deleted only once the copy
    is flushed; a ``.resume`` left by a copy that was itself interrupted is the one copied (the
    partial copy in ``path`` holds nothing else)."""
    from ..session.reader import RecordingError, copy_into, open_recording

    path = Path(path)
    resume = path.with_name(path.name + ".resume")
    if not resume.exists() and path.exists():
        os.replace(path, resume)
    old = None
    if resume.exists():
        try:
            old = open_recording(resume, allow_cut=True)
        except RecordingError as exc:  # not ours, or nothing readable: set aside, never deleted
            keep = resume.with_name(f"{path.name}.unreadable-{int(time.time())}")
            os.replace(resume, keep)
            if log is not None:
                log.error("resume-failed", path=str(resume), error=str(exc), kept=str(keep))
    writer = SessionWriter(path, session, config, attach=old is None)
    carried = 0
    if old is not None:
        try:
            carried = copy_into(old, writer)
            writer.flush()
        except OSError:
            writer.abandon()  # the .resume file stays: the next attempt copies it again
            raise
        os.unlink(resume)
        if log is not None:
            log.info("resumed", path=str(path), messages=carried, complete=old.complete, cut_at=old.cut_at)
    return writer, carried
