"""An MCAP file written with a fast message path: chunked, compressed, indexed, summarised.

``mcap``'s own :class:`mcap.writer.Writer` costs 5-7 us per message in Python (a record object, a
statistics update and five stream writes each); the recorder writes two messages per state at up to
10 kHz. :class:`McapFile` appends each message record to the chunk in progress with one
``struct.pack`` and keeps its index entry in a flat list; the rest of the file (header, schemas,
channels, chunks, message indexes, metadata, attachments, the summary with statistics and chunk,
attachment and metadata indexes, summary offsets, footer) is written with ``mcap``'s record
classes, in the layout of ``mcap.writer.Writer(chunk_size=..., index_types=ALL)`` (schemas and
channels in the chunk where they are first used, CRCs of every chunk and of the summary).
Tests read its files back with ``mcap``'s indexed and streaming readers and with Rerun's (Rust)
MCAP reader; ``bench/recorder.py`` times it against ``mcap.writer.Writer``.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO, Mapping

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, ChunkIndex, DataEnd, Footer, Header, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")
"""opcode, record length, channel id, sequence, log time, publish time (the data follows)."""
_CHUNK_HEAD = struct.Struct("<BQQQQI")
"""opcode, record length, message start time, end time, uncompressed size, uncompressed CRC."""
_INDEX_HEAD = struct.Struct("<BQHI")


def _compressor(compression: str):
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor().compress
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress
    if compression == "":
        return bytes
    raise ValueError(f"compression: expected zstd, lz4 or '', got {compression!r}")


class McapFile:
    """One MCAP file being written (not thread-safe). Call :meth:`flush` to close the chunk in
    progress, :meth:`finish` to write the summary and footer."""

    def __init__(self, stream: IO[bytes], *, profile: str, library: str, compression: str = "zstd"):
        self.stream = stream
        self.compression = compression
        self._compress = _compressor(compression)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}
        """Per channel of the chunk in progress: log time, offset, log time, offset, ..."""
        self._start = self._end = 0
        self._chunk_messages = 0
        self.message_count = 0
        self.channel_counts: dict[int, int] = {}
        self.message_start = self.message_end = 0
        self.chunk_indexes: list[ChunkIndex] = []
        self.attachment_indexes: list[AttachmentIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        stream.write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    # --- records outside chunks ----------------------------------------------------------------
    def _write_record(self, record) -> int:
        """Write one record directly; returns its length."""
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        self.stream.write(data)
        return len(data)

    def _chunk_record(self, record) -> None:
        b = RecordBuilder()
        record.write(b)
        self._chunk += b.end()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self.schemas) + 1
        if sid > 0xFFFF:
            raise OverflowError("an MCAP file holds at most 65535 schemas")
        self.schemas[sid] = s = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._chunk_record(s)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        cid = len(self.channels) + 1
        if cid > 0xFFFF:
            raise OverflowError("an MCAP file holds at most 65535 channels")
        self.channels[cid] = c = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                                         metadata=dict(metadata or {}))
        self._chunk_record(c)
        return cid

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self.flush()
        offset = self.stream.tell()
        n = self._write_record(Metadata(name=name, metadata=dict(data)))
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=n, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self.flush()
        offset = self.stream.tell()
        n = self._write_record(Attachment(create_time=create_time, log_time=log_time, name=name,
                                          media_type=media_type, data=data))
        self.attachment_indexes.append(AttachmentIndex(offset=offset, length=n, create_time=create_time,
                                                       log_time=log_time, data_size=len(data), name=name,
                                                       media_type=media_type))

    # --- messages ------------------------------------------------------------------------------
    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        """Append a message to the chunk in progress."""
        chunk = self._chunk
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = []
        idx += (log_time, len(chunk))
        chunk += _MESSAGE.pack(5, 22 + len(data), channel_id, 0, log_time, publish_time)
        chunk += data
        if self._chunk_messages:
            if log_time < self._start:
                self._start = log_time
            if log_time > self._end:
                self._end = log_time
        else:
            self._start = self._end = log_time
        self._chunk_messages += 1

    @property
    def chunk_size(self) -> int:
        """Uncompressed bytes of the chunk in progress."""
        return len(self._chunk)

    def flush(self) -> None:
        """Write the chunk in progress (compressed) and its message indexes, then flush the stream."""
        if not self._chunk:
            self.stream.flush()
            return
        raw = bytes(self._chunk)
        data = self._compress(raw)
        comp = self.compression.encode()
        start = self.stream.tell()
        length = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(data)
        self.stream.write(_CHUNK_HEAD.pack(Opcode.CHUNK, length, self._start, self._end, len(raw), zlib.crc32(raw)))
        self.stream.write(struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(data)))
        self.stream.write(data)
        chunk_length = 9 + length
        index_start = start + chunk_length
        offsets: dict[int, int] = {}
        parts = []
        pos = index_start
        for cid, entries in self._index.items():
            pairs = np.asarray(entries, dtype="<u8").tobytes()
            rec = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(pairs), cid, len(pairs)) + pairs
            offsets[cid] = pos
            pos += len(rec)
            parts.append(rec)
            self.channel_counts[cid] = self.channel_counts.get(cid, 0) + len(entries) // 2
        self.stream.write(b"".join(parts))
        if self._chunk_messages:
            if self.message_count == 0:
                self.message_start, self.message_end = self._start, self._end
            else:
                self.message_start = min(self.message_start, self._start)
                self.message_end = max(self.message_end, self._end)
        self.message_count += self._chunk_messages
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=self._start, message_end_time=self._end, chunk_start_offset=start,
            chunk_length=chunk_length, message_index_offsets=offsets, message_index_length=pos - index_start,
            compression=self.compression, compressed_size=len(data), uncompressed_size=len(raw)))
        self._chunk = bytearray()
        self._index = {}
        self._chunk_messages = 0
        self.stream.flush()

    def finish(self) -> None:
        """The last chunk, DataEnd, the summary (schemas, channels, statistics, indexes), offsets, footer."""
        self.flush()
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self.stream.tell()
        b = RecordBuilder()
        offsets = []

        def group(opcode: int, records) -> None:
            start = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=b.count - start))

        group(Opcode.SCHEMA, self.schemas.values())
        group(Opcode.CHANNEL, self.channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=self.message_count, schema_count=len(self.schemas), channel_count=len(self.channels),
            attachment_count=len(self.attachment_indexes), metadata_count=len(self.metadata_indexes),
            chunk_count=len(self.chunk_indexes), message_start_time=self.message_start,
            message_end_time=self.message_end, channel_message_counts=dict(self.channel_counts))])
        group(Opcode.CHUNK_INDEX, self.chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self.attachment_indexes)
        group(Opcode.METADATA_INDEX, self.metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self.stream.write(summary)
        self._write_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                  summary_crc=crc))
        self.stream.write(MAGIC)
        self.stream.flush()
