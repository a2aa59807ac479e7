"""Reading a session's log: its splits as one, checks (missing, foreign, cut, recording), messages, recovery.

:func:`open_session` opens a session folder (``session.mcap``, ``session_1.mcap``, ...; layout 2.0
or 1.0) as one :class:`Session`; :func:`open_recording` opens one file. Problems raise
:class:`RecordingError` with a one-line message naming the file: ``missing`` (no file), ``foreign``
(not MCAP, or MCAP of another profile), ``recording`` (a live recorder holds the session: read up
to what it has written with ``allow_cut=True``), ``cut`` (no footer and no recorder: it was killed
or the disk filled; ``allow_cut=True`` reads every complete chunk before the cut) or ``damaged``
(a CRC or record that does not parse). :func:`recover` rewrites a cut file with everything before
the cut and a proper index, keeping the cut original beside it.
"""

from __future__ import annotations

import fcntl
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import orjson
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from ..common import codec
from ..common import recording as R
from . import legacy

MAGIC = b"\x89MCAP0\r\n"
LOCK_NAME = "recorder.lock"
"""Held (``flock``) by the recorder writing the session; it names its pid and instance."""
_READ_ERRORS = (McapError, EOFError, struct.error, ValueError, KeyError, zlib.error, MemoryError, RuntimeError)


class RecordingError(Exception):
    """A session file cannot be read as asked; ``kind`` is missing, foreign, recording, cut, damaged or complete."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Entry:
    """One recorded message, in either layout."""

    topic: str
    """Session-independent topic (``/sim/state``; a 1.0 file's keys are mapped the same way)."""
    schema: str
    """ferl schema name (``state``), ``sensor_msgs/msg/JointState``, or the recorder channel's title."""
    version: str
    log_time: int
    publish_time: int
    data: bytes
    encoding: str
    """``cdr``, ``json`` or ``legacy`` (a 1.0 record)."""
    local: bool = False
    """A recorder channel (quarantine, liveliness, dropped, events), not a bus message."""
    legacy_key: str = ""

    @property
    def bus(self) -> bool:
        """A bus message (one that has a frame)."""
        return not self.local and self.topic != R.JOINT_STATES

    def keyed_frame(self) -> tuple[str, bytes]:
        """(the bus key below ``ferl/<session>/``, the bus frame byte for byte), from one decode."""
        if self.encoding == "legacy":
            return self.legacy_key, legacy.frame_of(self.data)
        if self.encoding == "json":
            return R.json_frame_of(self.data)
        try:
            arrays, key, header, raw = R.decode_cdr(R.kind(self.schema), self.data)
        except codec.CodecError as exc:
            raise R.FrameMismatch(f"{self.topic}: {exc}") from None
        return key, raw if raw else R.frame_from(header, arrays)

    @property
    def key(self) -> str:
        """The bus key below ``ferl/<session>/`` (``capture/trace/0001-laptop``)."""
        if self.encoding == "legacy":
            return self.legacy_key
        if self.encoding == "cdr":
            return R.decode_cdr(R.kind(self.schema), self.data)[1]
        return R.json_frame_of(self.data)[0]

    def record(self) -> dict[str, Any]:
        """A JSON message as a dict (recorder channels, JSON kinds, 1.0 records)."""
        if self.encoding == "cdr":
            raise R.FrameMismatch(f"{self.topic}: a CDR message, not a JSON record (use message())")
        return orjson.loads(self.data)

    def frame(self) -> bytes:
        """The bus frame, byte for byte."""
        return self.keyed_frame()[1]

    def message(self) -> codec.Message:
        """The decoded, validated bus message (raises codec.CodecError as a receiver would)."""
        return codec.decode(self.frame())


@dataclass
class Recording:
    """One opened file of a session's log (complete, or read up to its cut)."""

    path: Path
    profile: str
    library: str
    complete: bool
    size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    cut_at: int | None = None
    """Bytes of the file that were readable (a cut file)."""
    chunks: int = 0
    _counts: dict[int, int] | None = None

    def meta(self, name: str) -> dict[str, str]:
        """The last metadata record called ``name`` ({} when there is none)."""
        out: dict[str, str] = {}
        for m in self.metadata:
            if m.name == name:
                out = dict(m.metadata)
        return out

    @property
    def format_version(self) -> str:
        return self.meta("ferl.recording").get("format_version", legacy.FORMAT_VERSION)

    @property
    def session(self) -> str:
        return self.meta("ferl.recording").get("session") or self.path.parent.name

    def topic_of_channel(self, ch: Channel) -> str:
        if self.format_version != legacy.FORMAT_VERSION:
            return ch.topic
        rel = ch.topic.split("/", 2)[2] if ch.topic.count("/") >= 2 else ch.topic
        return "/" + rel if rel in legacy.LOCAL else R.topic_of(rel)

    def _entry(self, m: Message) -> Entry:
        ch = self.channels[m.channel_id]
        md = ch.metadata
        sch = self.schemas.get(ch.schema_id)
        title = sch.name if sch else ""
        if self.format_version == legacy.FORMAT_VERSION:
            rel = ch.topic.split("/", 2)[2] if ch.topic.count("/") >= 2 else ch.topic
            local = rel in legacy.LOCAL
            schema = md.get("ferl.schema", title)
            return Entry("/" + rel if local else R.topic_of(rel), ("ferl." + schema) if local else schema,
                         md.get("ferl.version", ""), m.log_time, m.publish_time, m.data,
                         "json" if local else "legacy", local, rel)
        local = ch.topic in R.LOCAL_SCHEMAS or ch.topic.startswith("/recorder/")
        return Entry(ch.topic, md.get("ferl.schema", title), md.get("ferl.version", ""), m.log_time, m.publish_time,
                     m.data, ch.message_encoding, local)

    def entries(self, topics: Iterable[str] | None = None) -> Iterator[Entry]:
        """Messages in log-time order (a cut file: in file order, which is arrival order); only those on
        ``topics`` (session-independent) when given."""
        wanted = set(topics) if topics is not None else None
        if not self.complete:
            for m in _stream(self.path, self):
                if isinstance(m, Message) and m.channel_id in self.channels and \
                        (wanted is None or self.topic_of_channel(self.channels[m.channel_id]) in wanted):
                    yield self._entry(m)
            return
        chosen = None
        if wanted is not None:
            chosen = [c.topic for c in self.channels.values() if self.topic_of_channel(c) in wanted]
            if not chosen:
                return
        try:
            with open(self.path, "rb") as fh:
                reader = make_reader(fh)
                for _, ch, m in reader.iter_messages(topics=chosen, log_time_order=True):
                    self.channels.setdefault(ch.id, ch)
                    yield self._entry(m)
        except _READ_ERRORS as exc:
            raise RecordingError("damaged", f"{self.path}: damaged: {type(exc).__name__}: {exc}") from None

    def counts(self) -> dict[int, int]:
        """Messages per channel id."""
        if self._counts is not None:
            return dict(self._counts)
        with open(self.path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        return dict(summary.statistics.channel_message_counts) if summary and summary.statistics else {}

    def topic_counts(self) -> dict[str, int]:
        """Messages per (session-independent) topic."""
        out: dict[str, int] = {}
        for cid, n in self.counts().items():
            if cid in self.channels:
                t = self.topic_of_channel(self.channels[cid])
                out[t] = out.get(t, 0) + n
        return out

    @property
    def message_count(self) -> int:
        return sum(self.counts().values())


def _check_head(path: Path) -> tuple[int, bool]:
    if not path.is_file():
        raise RecordingError("missing", f"{path}: missing: no such recording")
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(len(MAGIC))
        if size >= 2 * len(MAGIC):
            fh.seek(size - len(MAGIC))
            tail = fh.read(len(MAGIC))
        else:
            tail = b""
    if head != MAGIC:
        what = "empty" if size == 0 else f"starts with {head[:8]!r}"
        raise RecordingError("foreign", f"{path}: foreign: not an MCAP file ({what})")
    return size, tail == MAGIC


def _stream(path: Path, rec: Recording) -> Iterator[Any]:
    """Every record that parses, in file order, up to the first that does not (the cut); sets
    ``rec.cut_at`` to the end of the last complete record."""
    with open(path, "rb") as fh:
        stream = StreamReader(fh, emit_chunks=True, record_size_limit=1 << 30)
        rec.cut_at, chunks = 0, 0
        try:
            for r in stream.records:
                inner = breakup_chunk(r, validate_crc=True) if isinstance(r, Chunk) else [r]
                chunks += isinstance(r, Chunk)
                rec.cut_at, rec.chunks = getattr(stream._stream, "count", None) or fh.tell(), chunks
                yield from inner
        except _READ_ERRORS:
            return


def _scan(path: Path, rec: Recording) -> None:
    """Read the channels, schemas, metadata and attachments of a cut file and count its messages."""
    counts: dict[int, int] = {}
    for r in _stream(path, rec):
        if isinstance(r, Header):
            rec.profile, rec.library = r.profile, r.library
        elif isinstance(r, Schema):
            rec.schemas[r.id] = r
        elif isinstance(r, Channel):
            rec.channels[r.id] = r
        elif isinstance(r, Message):
            counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
        elif isinstance(r, Metadata):
            rec.metadata.append(r)
        elif isinstance(r, Attachment):
            rec.attachments.append(r)
    rec._counts = counts
    rec.size = max(rec.size, path.stat().st_size)  # a live file grows while it is read


def lock_content(fd: int) -> dict[str, Any]:
    """What a recorder wrote into its lock file (pid, instance, start), {} when unreadable."""
    try:
        info = json.loads(os.pread(fd, 4096, 0) or b"{}")
    except ValueError:
        return {}
    return info if isinstance(info, dict) else {}


def recorder_holding(session_dir: Path) -> dict[str, Any] | None:
    """The recorder writing ``session_dir`` now (its lock file's content), or None."""
    path = Path(session_dir) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return lock_content(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _recover_hint(path: Path, recordings: str | None) -> str:
    where = f" --recordings {recordings}" if recordings else f" --recordings {path.parent.parent}"
    return f"`ferl session recover {path.parent.name}{where}`"


def open_recording(path: str | Path, *, allow_cut: bool = False, recordings: str | None = None) -> Recording:
    """Open and check one file of a session's log (see the module docstring); ``recordings`` is the
    ``--recordings`` the user gave, for the messages."""
    path = Path(path)
    resume = path.with_name(path.name + ".resume")
    live = recorder_holding(path.parent)
    if resume.exists() and not allow_cut and live is None:
        raise RecordingError("cut", f"{path}: cut: the recorder stopped while carrying over {resume.name} (after a "
                                    f"crash or a write error); {_recover_hint(path, recordings)} keeps it")
    size, closed = _check_head(path)
    rec = Recording(path=path, profile="", library="", complete=closed, size=size)
    if closed:
        try:
            with open(path, "rb") as fh:
                reader = make_reader(fh)
                header = reader.get_header()
                rec.profile, rec.library = header.profile, header.library
                summary = reader.get_summary()
                if summary is None:
                    raise RecordingError("damaged", f"{path}: damaged: the footer points to no summary")
                rec.schemas, rec.channels = dict(summary.schemas), dict(summary.channels)
                rec.chunks = len(summary.chunk_indexes)
                rec.metadata = list(reader.iter_metadata())
                rec.attachments = list(reader.iter_attachments())
        except _READ_ERRORS as exc:
            raise RecordingError("damaged", f"{path}: damaged: {type(exc).__name__}: {exc}") from None
    else:
        _scan(path, rec)
        if not rec.profile and not rec.channels:
            if live is not None:
                raise RecordingError("recording", f"{path}: recording: recorder {live.get('instance', '?')} (pid "
                                                  f"{live.get('pid', '?')}) has just started it")
            raise RecordingError("cut", f"{path}: cut: not even the MCAP header is complete ({rec.size} bytes)")
    if rec.profile != R.PROFILE:
        raise RecordingError("foreign", f"{path}: foreign: an MCAP file of profile {rec.profile!r}, not a ferl "
                                        f"session recording (profile {R.PROFILE!r})")
    if not closed and not allow_cut:
        if live is not None:
            raise RecordingError("recording", f"{path}: recording: recorder {live.get('instance', '?')} (pid "
                                              f"{live.get('pid', '?')}) is writing it ({rec.cut_at} bytes written "
                                              f"so far); stop it, or read what it has written")
        raise RecordingError("cut", f"{path}: cut at byte {rec.cut_at} of {rec.size}: the file was not closed "
                                    f"(recorder killed or disk full); {_recover_hint(path, recordings)} keeps the "
                                    f"{rec.message_count} messages before the cut")
    return rec


@dataclass
class Session:
    """A session's log: its splits, oldest first, read as one."""

    path: Path
    """The session folder."""
    files: list[Recording]
    recording: dict[str, Any] | None = None
    """The live recorder writing it (its lock's content), or None."""

    @property
    def complete(self) -> bool:
        return all(f.complete for f in self.files)

    @property
    def session(self) -> str:
        return self.files[0].session

    @property
    def size(self) -> int:
        return sum(f.size for f in self.files)

    @property
    def chunks(self) -> int:
        return sum(f.chunks for f in self.files)

    @property
    def cut_at(self) -> int | None:
        return self.files[-1].cut_at

    @property
    def library(self) -> str:
        return self.files[-1].library

    @property
    def format_versions(self) -> list[str]:
        return sorted({f.format_version for f in self.files})

    def meta(self, name: str) -> dict[str, str]:
        """The last metadata record called ``name`` across the splits."""
        out: dict[str, str] = {}
        for f in self.files:
            out = f.meta(name) or out
        return out

    def entries(self, topics: Iterable[str] | None = None) -> Iterator[Entry]:
        """Every message, split after split (each in log-time order)."""
        wanted = list(topics) if topics is not None else None
        for f in self.files:
            yield from f.entries(wanted)

    def topics(self) -> list[str]:
        return sorted({f.topic_of_channel(c) for f in self.files for c in f.channels.values()})

    def topic_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for f in self.files:
            for t, n in f.topic_counts().items():
                out[t] = out.get(t, 0) + n
        return out

    @property
    def message_count(self) -> int:
        return sum(f.message_count for f in self.files)


def open_session(session_dir: str | Path, *, allow_cut: bool = False, recordings: str | None = None) -> Session:
    """Open every split of a session folder (see the module docstring)."""
    d = Path(session_dir)
    if not d.is_dir():
        where = f" in --recordings {recordings}" if recordings else ""
        raise RecordingError("missing", f"{d}: missing: no such session{where}")
    splits = R.split_files(d)
    if not splits:
        raise RecordingError("missing", f"{d / R.FILE_NAME}: missing: no such recording")
    live = recorder_holding(d)
    files = [open_recording(p, allow_cut=allow_cut, recordings=recordings) for _, p in splits]
    return Session(d, files, live)


def recover(path: str | Path) -> tuple[Path, int]:
    """Rewrite a cut split in place (indexed, footer), the original kept as ``<name>.cut``; returns
    (the cut original's path, messages kept)."""
    from ..recorder.writer import SessionWriter, WriterConfig, copy_into

    path = Path(path)
    live = recorder_holding(path.parent)
    if live is not None:
        raise RecordingError("recording", f"{path}: recording: recorder {live.get('instance', '?')} (pid "
                                          f"{live.get('pid', '?')}) is writing it; nothing to recover")
    resume = path.with_name(path.name + ".resume")
    cut = path.with_name(path.name + ".cut")
    if resume.exists():  # the recorder stopped while copying it: the file holds only part of it
        path.unlink(missing_ok=True)
        os.replace(resume, path)
    rec = open_recording(path, allow_cut=True)
    if rec.complete:
        raise RecordingError("complete", f"{path}: nothing to recover: the file is complete")
    os.replace(path, cut)
    rec.path = cut
    index = 0 if path.name == R.FILE_NAME else int(path.name[len("session_"):-len(".mcap")])
    w = SessionWriter(path.parent, rec.session, WriterConfig(fsync=False, split_bytes=0), index=index)
    n = copy_into(rec, w)
    for e in w.events:
        w.write_local(R.EVENTS, e, w.last_log_time)
    w.close()
    return cut, n
