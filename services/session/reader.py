"""Reading a session's ``session.mcap``: checks (missing, foreign, cut), messages in log-time order, recovery.

:func:`open_recording` raises :class:`RecordingError` with a one-line message naming the problem:
``missing`` (no file), ``foreign`` (not MCAP, or MCAP of another profile), ``cut`` (no footer: the
recorder was killed or the disk filled; ``allow_cut=True`` reads every complete chunk before the
cut) or ``damaged`` (a CRC or record that does not parse). :func:`recover` rewrites a cut file
with everything before the cut and a proper index, keeping the cut original beside it.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from ..common import recording as R

MAGIC = b"\x89MCAP0\r\n"
_READ_ERRORS = (McapError, EOFError, struct.error, ValueError, KeyError, zlib.error, MemoryError, RuntimeError)


class RecordingError(Exception):
    """A session file cannot be read as asked; ``kind`` is missing, foreign, cut or damaged."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Entry:
    """One recorded message with its channel."""

    topic: str
    schema: str
    """ferl schema name (``state``), or the recorder channel's title (``recorder-quarantine``)."""
    version: str
    log_time: int
    publish_time: int
    data: bytes

    def record(self) -> dict[str, Any]:
        return R.parse(self.data)

    def frame(self) -> bytes:
        """The bus frame, byte for byte (for a bus channel)."""
        return R.frame_of(self.data)


@dataclass
class Recording:
    """An opened session recording (complete, or read up to its cut)."""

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
    """Messages per channel id of a cut file (counted while scanning)."""

    def meta(self, name: str) -> dict[str, str]:
        """The last metadata record called ``name`` ({} when there is none)."""
        out: dict[str, str] = {}
        for m in self.metadata:
            if m.name == name:
                out = dict(m.metadata)
        return out

    def _entry(self, m: Message) -> Entry:
        ch = self.channels[m.channel_id]
        md = ch.metadata
        sch = self.schemas.get(ch.schema_id)
        return Entry(ch.topic, md.get("ferl.schema", sch.name if sch else ""), md.get("ferl.version", ""),
                     m.log_time, m.publish_time, m.data)

    def entries(self, topics: Iterable[str] | None = None) -> Iterator[Entry]:
        """Messages in log-time order (a cut file: in file order, which is arrival order); only those on
        ``topics`` when given."""
        wanted = set(topics) if topics is not None else None
        if not self.complete:
            for m in _stream(self.path, self):
                if isinstance(m, Message) and (wanted is None or self.channels[m.channel_id].topic in wanted):
                    yield self._entry(m)
            return
        try:
            with open(self.path, "rb") as fh:
                reader = make_reader(fh)
                for _, ch, m in reader.iter_messages(topics=list(wanted) if wanted is not None else None,
                                                     log_time_order=True):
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
                rec.cut_at, rec.chunks = fh.tell(), chunks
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


def open_recording(path: str | Path, *, allow_cut: bool = False) -> Recording:
    """Open and check a session recording (see the module docstring)."""
    path = Path(path)
    resume = path.with_name(path.name + ".resume")
    if resume.exists() and not allow_cut:
        raise RecordingError("cut", f"{path}: cut: the recorder stopped while carrying over {resume.name} (after a "
                                    f"crash or a write error); `ferl session recover {path.parent.name}` keeps it")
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
            raise RecordingError("cut", f"{path}: cut: not even the MCAP header is complete ({size} bytes)")
    if rec.profile != R.PROFILE:
        raise RecordingError("foreign", f"{path}: foreign: an MCAP file of profile {rec.profile!r}, not a ferl "
                                        f"session recording (profile {R.PROFILE!r})")
    if not closed and not allow_cut:
        n = rec.message_count
        raise RecordingError("cut", f"{path}: cut at byte {rec.cut_at} of {size}: the file was not closed (recorder "
                                    f"killed or disk full); `ferl session recover {path.parent.name}` keeps the "
                                    f"{n} messages before the cut")
    return rec


def copy_into(rec: Recording, writer: Any) -> int:
    """Write a (cut) recording's metadata, attachments and messages into an open
    :class:`~services.recorder.writer.SessionWriter`; returns how many messages."""
    w = writer.mcap
    for a in rec.attachments:
        w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
    for m in rec.metadata:
        w.add_metadata(m.name, dict(m.metadata))
    n = 0
    for e in rec.entries():
        writer.write_entry(e)
        n += 1
        due = writer.due()
        if due is not None and due <= 0:
            writer.flush()
    return n


def recover(path: str | Path) -> tuple[Path, int]:
    """Rewrite a cut recording in place (indexed, footer), the original kept as ``<name>.cut``;
    returns (the cut original's path, messages kept)."""
    from ..recorder.writer import SessionWriter, WriterConfig

    path = Path(path)
    resume = path.with_name(path.name + ".resume")
    cut = path.with_name(path.name + ".cut")
    if resume.exists():  # the recorder stopped while copying it: session.mcap holds only part of it
        path.unlink(missing_ok=True)
        os.replace(resume, path)
    rec = open_recording(path, allow_cut=True)
    if rec.complete:
        raise RecordingError("complete", f"{path}: nothing to recover: the file is complete")
    os.replace(path, cut)
    rec.path = cut
    session = path.parent.name
    w = SessionWriter(path, session, WriterConfig(), attach=False)
    n = copy_into(rec, w)
    w.close()
    return cut, n
