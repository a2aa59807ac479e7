"""The recorder's files: bus frames -> ``session.mcap`` and its splits (layout in :mod:`services.common.recording`).

:class:`SessionWriter` checks of each frame what storing it as its kind's message needs: the
envelope (magic, framing, header length), that the header is JSON naming a known schema and a
version of its major, the size limit, the array layout against the body and the schema's array
descriptors, finite floats. A frame that fails goes to the quarantine channel with the reason a
receiver gives (its bytes while the quarantine budget lasts). The fields are stored as the bus
carried them and not validated against the schema here (that took 13-22 us of a state's budget):
receivers validate, and ``ferl session info`` counts the messages a receiver would reject. Every
check and encoding step that depends only on a frame's array layout is computed once per
distinct layout, so a state costs one ``orjson`` parse, a dot product, a few slices and two MCAP
appends (``bench/recorder.py``: 20 us in one process against 6.6 us for ``mcap``'s plain Writer
storing the raw frames).

Bounded by construction: at most ``max_channels`` channels and ``max_schemas`` schemas per session
(over the limit: dropped, counted, recorded once as an event). The chunk in progress is closed
every ``chunk_seconds`` (or ``chunk_bytes``), flushed and fsynced, so a SIGKILL loses at most that
chunk. The log is split by size (``split_bytes``) and duration (``split_seconds``) into complete,
indexed files (``session.mcap``, ``session_1.mcap``, ...), and a disk budget (``budget_bytes``)
removes the oldest splits, recording that it did. :func:`open_session_log` starts the log and,
when the newest split was cut (a crash, a write error), first copies what of it is readable.
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import orjson

from ..common import codec
from ..common import recording as R
from ..common.keys import ROOT
from .mcap_file import McapFile

_U32 = struct.Struct("<I")
_MAGIC = codec.MAGIC + bytes([codec.FRAMING_VERSION])
_ARRAYS = b'"arrays":'
QUARANTINE_HEAD = 4096
"""Bytes kept of a quarantined frame that is not kept whole."""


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
    split_bytes: int = 1_000_000_000
    """Start a new split once the file holds this many bytes (0: never; ``ros2 bag record --max-bag-size``)."""
    split_seconds: float = 0.0
    """... or once it is this old (0: never; ``--max-bag-duration``)."""
    budget_bytes: int = 0
    """Remove the oldest splits while the session's splits exceed this (0: keep everything)."""
    max_channels: int = 2000
    """Channels per session at most (each distinct topic, kind and version is one), besides those of
    the keys a schema declares without a placeholder (``sim/state``: never refused)."""
    max_channels_per_pattern: int = 64
    """Channels per declared key pattern with a placeholder (``status/<service>``), and per kind on
    keys no schema declares: a flood on one pattern never starves another."""
    max_schemas: int = 200
    """Schemas per session at most (each distinct kind and version is one), besides the versions
    this code speaks (never refused)."""
    quarantine_bytes: int = 64 << 20
    """Bytes of quarantined frames kept whole per session; later ones are recorded with their first
    bytes only (``head_base64``)."""
    quarantine_frame_bytes: int = 1 << 20
    """Largest quarantined frame kept whole (larger ones: key, reason, size and their first bytes)."""

    def __post_init__(self) -> None:
        if not 0 < self.chunk_seconds <= 1.0:
            raise ValueError(f"--chunk-seconds: expected 0 < s <= 1, got {self.chunk_seconds!r}")
        if not isinstance(self.chunk_bytes, int) or self.chunk_bytes < 1024:
            raise ValueError(f"--chunk-bytes: expected an integer >= 1024, got {self.chunk_bytes!r}")
        if self.compression not in ("zstd", "lz4"):
            raise ValueError(f"--compression: expected zstd or lz4, got {self.compression!r}")
        if not isinstance(self.split_bytes, int) or not (self.split_bytes == 0 or self.split_bytes >= 1 << 20):
            raise ValueError(f"--split-bytes: expected 0 (never) or at least 1 MiB (1048576), got {self.split_bytes!r}")
        if not (self.split_seconds == 0 or self.split_seconds >= 1.0):
            raise ValueError(f"--split-seconds: expected 0 (never) or at least 1 s, got {self.split_seconds!r}")
        if not isinstance(self.budget_bytes, int) or self.budget_bytes < 0:
            raise ValueError(f"--budget-bytes: expected 0 (no budget) or a number of bytes, got {self.budget_bytes!r}")
        if self.budget_bytes and self.split_bytes and self.budget_bytes < 2 * self.split_bytes:
            raise ValueError(f"--budget-bytes: expected at least twice --split-bytes ({2 * self.split_bytes}), "
                             f"got {self.budget_bytes} (the split being written is never removed)")
        if self.budget_bytes and not (self.split_bytes or self.split_seconds):
            raise ValueError("--budget-bytes: needs --split-bytes or --split-seconds (only whole splits are removed)")
        for name in ("max_channels", "max_channels_per_pattern", "max_schemas"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 16 <= v <= 60_000:
                raise ValueError(f"--{name.replace('_', '-')}: expected 16..60000 (MCAP ids are 16-bit), got {v!r}")
        if not isinstance(self.quarantine_frame_bytes, int) or self.quarantine_frame_bytes < 0:
            raise ValueError(f"--quarantine-frame-bytes: expected bytes >= 0, got {self.quarantine_frame_bytes!r}")
        if not isinstance(self.quarantine_bytes, int) or self.quarantine_bytes < 0:
            raise ValueError(f"--quarantine-bytes: expected bytes >= 0, got {self.quarantine_bytes!r}")


@dataclass(frozen=True)
class _Layout:
    """What a frame's array layout implies, computed once per distinct layout."""

    descr: dict[str, Any]
    block: R.ArrayBlock | None
    """CDR array block (None: a JSON kind)."""
    end: int
    """Bytes of body the arrays need."""
    f8: int | None
    """How many float64s the body holds, to check for finiteness at once (when every array is float64)."""
    finite: tuple[tuple[str, Any, int, int], ...]
    """Other float arrays (name, dtype, offset, count) to check one by one."""
    gaps: tuple[tuple[int, int], ...]
    """Body ranges that must be zeros for the frame to rebuild exactly (padding between arrays)."""
    state: tuple[int, int, int] | None
    """Body offsets of q, dq, tau (a state: its joint state). Every offset here is relative to the
    body: the header's length, and so where the body starts, differs from frame to frame."""
    zeros: Any = None
    """``f8`` zeros (the finiteness check is one dot product)."""


@dataclass
class _Kind:
    schema: codec.Schema
    kind: R.Kind
    name: str
    max_bytes: int
    arrays_check: Callable[[Any, str], str | None]
    """The schema's check of the array descriptors (run once per distinct layout)."""
    layouts: dict[bytes, _Layout] = field(default_factory=dict)
    keys: dict[tuple[bytes, bytes], tuple[bytes, int]] = field(default_factory=dict)
    """(layout key, bus key) -> the CDR bytes of the key after that layout's arrays."""


class Channel:
    """A channel of the session: its key (what registers it) and its id in the current file."""

    __slots__ = ("ck", "cid", "gen")

    def __init__(self, ck: tuple):
        self.ck, self.cid, self.gen = ck, 0, -1


Pending = tuple
"""(channel, log time, publish time, data): a message of the chunk in progress, written again
into the next file after a write error."""


class Drops:
    """What the writer could not record, by reason (reported by the recorder as ``/recorder/dropped``)."""

    def __init__(self) -> None:
        self.by_reason: dict[str, dict[str, int]] = {}
        self.total = 0

    def add(self, reason: str, key: str, n: int = 1) -> None:
        keys = self.by_reason.setdefault(reason, {})
        if key in keys or len(keys) < 100:
            keys[key] = keys.get(key, 0) + n
        else:
            keys["(other keys)"] = keys.get("(other keys)", 0) + n
        self.total += n

    def take(self) -> list[dict[str, Any]]:
        out = [{"count": sum(k.values()), "reason": r, "keys": k} for r, k in self.by_reason.items()]
        self.by_reason = {}
        return out


class LogFile:
    """One open MCAP file of the log (a split): schemas and channels registered as they are first used."""

    generation = 0
    """Counts the files opened in this process (a channel's id is valid in its file's generation)."""

    def __init__(self, path: Path, session: str, index: int, config: WriterConfig, *, attach: bool = True):
        self.path, self.index, self.config = Path(path), index, config
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self.mcap = McapFile(self._fh, profile=R.PROFILE, library=f"ferl-recorder {R.FORMAT_VERSION}",
                             compression=config.compression)
        LogFile.generation += 1
        self.gen = LogFile.generation
        self.schemas: dict[tuple, int] = {}
        self.channels: dict[tuple, int] = {}
        self.opened = time.monotonic()
        self.closed = False
        self.mcap.add_metadata("ferl.recording", {
            "format_version": R.FORMAT_VERSION, "session": session, "split": str(index),
            "framing_version": str(codec.FRAMING_VERSION),
            "schema_versions": json.dumps(codec.schema_versions(), sort_keys=True), "started": repr(time.time())})
        if attach:
            now = time.time_ns()
            for name, sch in sorted(codec.schemas().items()):
                self.mcap.add_attachment(now, now, f"schemas/{name}.json", "application/schema+json",
                                         json.dumps(sch.document, indent=2).encode())
        self._fh.flush()

    def channel(self, ckey: tuple) -> int:
        """The channel id of ``(topic, encoding, schema name, schema encoding, schema data, metadata)``."""
        cid = self.channels.get(ckey)
        if cid is None:
            topic, encoding, sname, sencoding, sdata, meta = ckey
            sid = self.schemas.get((sname, sdata))
            if sid is None:
                sid = self.schemas[(sname, sdata)] = self.mcap.register_schema(sname, sencoding, sdata)
            cid = self.channels[ckey] = self.mcap.register_channel(topic, encoding, sid, dict(meta))
        return cid

    @property
    def size(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        self.mcap.flush()
        if self.config.fsync:
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.mcap.finish()
        os.fsync(self._fh.fileno())
        self._fh.close()

    def abandon(self) -> None:
        self.closed = True
        try:
            self._fh.close()
        except OSError:
            pass


_LOCAL = {t: Channel((t, "json", d["title"], "jsonschema", json.dumps(d).encode(), ())) for t, d in R.LOCAL_SCHEMAS.items()}
_JOINT_STATES = Channel((R.JOINT_STATES, "cdr", "sensor_msgs/msg/JointState", "ros2msg", R.JOINT_STATE_MSG.encode(),
                         (("joint_names", ",".join(R.JOINT_NAMES)), ("effort", "joint torques (N m)"))))


@lru_cache(maxsize=None)
def _patterns(schema: str) -> tuple[tuple[Any, bool], ...]:
    """The keys ``schemas/<schema>.json`` declares (``x-ferl.keys``) as (regex below the session, has a placeholder)."""
    declared = str(codec.schema(schema).document.get("x-ferl", {}).get("keys", ""))
    out = []
    for part in re.split(r"[,;]\s*", declared):
        part = part.strip()
        if part.startswith("ferl/<session>/"):
            rel = part[len("ferl/<session>/"):]
            out.append((re.compile(re.sub(r"<[a-z_]+>", "[^/]+", re.escape(rel).replace(r"\<", "<").replace(r"\>", ">"))),
                        "<" in rel))
    return tuple(out)


def _pattern_group(schema: str, rel: str) -> tuple[str, str] | None:
    """None for a declared key without a placeholder; else (schema, the pattern it matches or ``undeclared``)."""
    for rx, placeholder in _patterns(schema):
        if rx.fullmatch(rel):
            return (schema, rx.pattern) if placeholder else None
    return (schema, "undeclared")


class SessionWriter:
    """A session's log (not thread-safe: one writer thread owns it)."""

    def __init__(self, session_dir: Path, session: str, config: WriterConfig, *, index: int = 0, attach: bool = True):
        self.dir, self.session, self.config = Path(session_dir), session, config
        self.prefix = f"{ROOT}/{session}/"
        self.file = LogFile(self.dir / R.split_name(index), session, index, config, attach=attach)
        self._kinds: dict[tuple[str, str], _Kind] = {}
        self._channel_keys: dict[tuple, Channel] = {}
        """(topic, schema, version) -> channel, for every bus channel this session has (the limit)."""
        self._schema_keys: set[tuple[str, str]] = set()
        self._groups: dict[tuple[str, str], int] = {}
        """Channels per (kind, key pattern or ``undeclared``)."""
        self._fixed = 0
        """Channels of declared keys without a placeholder (not counted against ``max_channels``)."""
        self._topics: dict[str, tuple[bytes, str, str]] = {}
        """bus key -> (key below the session as bytes, topic, key below the session)."""
        self.pending: list[Pending] = []
        self.drops = Drops()
        self.events: list[dict[str, Any]] = []
        self._limit_said: set[tuple[str, str | None]] = set()
        self.last_log_time = 0
        self.chunk_started: float | None = None
        self.chunk_messages = 0
        self.messages = 0
        self.quarantined = 0
        self.quarantine_bytes = 0
        self.not_round_trip = 0
        self.chunks = 0
        self.splits_removed = 0
        self.closed = False

    @property
    def path(self) -> Path:
        return self.file.path

    # --- channels ------------------------------------------------------------------------------
    def _channel(self, topic: str, rel: str, sname: str, version: str) -> Channel | None:
        """The channel of a bus kind's topic, or None over a limit (counted, said once)."""
        ch = self._channel_keys.get((topic, sname, version))
        if ch is not None:
            return ch
        c = self.config
        group = _pattern_group(sname, rel)
        if group is not None:
            if len(self._channel_keys) - self._fixed >= c.max_channels:
                self._limit("channels", topic, c.max_channels)
                return None
            if self._groups.get(group, 0) >= c.max_channels_per_pattern:
                self._limit("channels-per-pattern", topic, c.max_channels_per_pattern, pattern=group[1])
                return None
        if (sname, version) not in self._schema_keys:
            if version != codec.schema(sname).version and len(self._schema_keys) >= c.max_schemas:
                self._limit("schemas", f"{sname} {version}", c.max_schemas)
                return None
            self._schema_keys.add((sname, version))
        if group is None:
            self._fixed += 1
        else:
            self._groups[group] = self._groups.get(group, 0) + 1
        k = self._kinds[(sname, version)].kind
        meta = (("ferl.schema", sname), ("ferl.version", version), ("ferl.encoding", k.encoding),
                ("ferl.arrays", ",".join(f"{n}:{d}" for n, d in k.arrays)))
        if k.encoding == "cdr":
            ck = (topic, "cdr", k.type_name, "ros2msg", k.ros2msg(version).encode(), meta)
        else:
            ck = (topic, "json", f"ferl.{sname}/{version}", "jsonschema", json.dumps(k.json_schema()).encode(), meta)
        ch = self._channel_keys[(topic, sname, version)] = Channel(ck)
        return ch

    def _limit(self, what: str, key: str, limit: int, pattern: str | None = None) -> None:
        self.drops.add("schemas" if what == "schemas" else "channels", key)
        said = (what, pattern)
        if said not in self._limit_said:
            self._limit_said.add(said)
            where = f" on key pattern {pattern}" if pattern else ""
            self.events.append({"event": "limit", "limit": what, "max": limit, "first_dropped": key,
                                **({"pattern": pattern} if pattern else {}),
                                "detail": f"the session has {limit} {'schemas' if what == 'schemas' else 'channels'}"
                                          f"{where}, the most allowed; messages that would need another are dropped "
                                          f"and counted in {R.DROPPED}"})

    def _kind(self, name: Any, version: Any) -> _Kind | None:
        k = self._kinds.get((name, version))
        if k is None and isinstance(name, str) and isinstance(version, str):
            try:
                sch = codec.schema(name)
            except codec.CodecError:
                return None
            parts = version.split(".")
            if len(parts) != 2 or not all(p.isdigit() and len(p) < 9 for p in parts) or int(parts[0]) != sch.major:
                return None
            node = sch.document["properties"].get("arrays", {"type": "object", "additionalProperties": False})
            k = self._kinds[(name, version)] = _Kind(sch, R.kind(name), name, sch.max_bytes,
                                                     codec.compile_schema(node, sch.document))
        return k

    # --- messages ------------------------------------------------------------------------------
    def _add(self, ch: Channel, data: bytes, log_ns: int, pub_ns: int) -> None:
        if self.chunk_started is None:
            self.chunk_started = time.monotonic()
        f = self.file
        if ch.gen != f.gen:
            ch.cid, ch.gen = f.channel(ch.ck), f.gen
        f.mcap.add_message(ch.cid, log_ns, data, pub_ns)
        self.pending.append((ch, log_ns, pub_ns, data))
        if log_ns > self.last_log_time:
            self.last_log_time = log_ns
        self.chunk_messages += 1
        self.messages += 1

    def _layout(self, k: _Kind, header: dict, akey: bytes) -> _Layout | None:
        """The layout of a frame's arrays, computed once per distinct layout (None: not one this kind
        can record; the caller quarantines)."""
        if akey in k.layouts:
            return None  # the text names a known layout but the header's arrays differ
        descr = header.get("arrays")
        if not isinstance(descr, dict) or orjson.loads(akey[len(_ARRAYS):]) != descr:
            return None
        if k.arrays_check(descr, f"{k.schema.name}.arrays") is not None:  # once per layout
            return None
        try:
            layout = codec._layout(k.schema.name, None, descr)
        except codec.CodecError:
            return None
        items = {n: (off, cnt, dt.itemsize) for n, dt, _, off, cnt in layout.items}
        spans = sorted((off, off + cnt * dt.itemsize) for _, dt, _, off, cnt in layout.items)
        gaps, pos = [], 0
        for a, b in spans:
            if a < pos:
                return None  # overlapping arrays: no exact rebuild from the arrays alone
            if a > pos:
                gaps.append((pos, a))
            pos = b
        f8 = layout.end // 8 if layout.all_f8 else None
        finite = () if layout.all_f8 else tuple((n, dt, off, cnt) for n, dt, _, off, cnt in layout.items if dt.kind == "f")
        block = R.array_block(k.kind, items) if k.kind.arrays else None
        state = None
        if k.schema.name == "state" and all(items.get(n, (0, 0, 0))[1] == 7 for n in ("q", "dq", "tau")):
            state = tuple(items[n][0] for n in ("q", "dq", "tau"))
        lay = _Layout(descr, block, layout.end, f8, finite, tuple(gaps), state, np.zeros(f8 or 0))
        if len(k.layouts) < 256:
            k.layouts[akey] = lay
        return lay

    def _topic(self, key: str) -> tuple[bytes, str, str] | None:
        t = self._topics.get(key)
        if t is None:
            if not key.startswith(self.prefix):
                return None
            rel = key[len(self.prefix):]
            t = (rel.encode(), R.topic_of(rel), rel)
            if len(self._topics) < 10_000:
                self._topics[key] = t
        return t

    def write_frame(self, key: str, payload: bytes, log_ns: int, zenoh_ns: int | None = None) -> str:
        """Record one bus frame received on ``key``; returns its schema name, ``quarantine`` or ``dropped``."""
        n = len(payload)
        topic = self._topics.get(key) or self._topic(key)
        if n < 12 or payload[:5] != _MAGIC or topic is None:
            return self._reject(key, payload, log_ns, "not below this session's prefix" if topic is None else None)
        (hlen,) = _U32.unpack_from(payload, 8)
        if hlen > codec.MAX_HEADER or 12 + hlen > n:
            return self._reject(key, payload, log_ns)
        text = payload[12:12 + hlen]
        try:
            header = orjson.loads(text)
            version = header["version"]
            k = self._kinds.get((header["schema"], version)) or self._kind(header["schema"], version)
        except (orjson.JSONDecodeError, KeyError, TypeError):
            return self._reject(key, payload, log_ns)
        if k is None or n > k.max_bytes:
            return self._reject(key, payload, log_ns)
        cut = text.rfind(_ARRAYS)
        akey = text[cut:-1]
        lay = k.layouts.get(akey)
        if lay is None or header.get("arrays") != lay.descr:
            lay = self._layout(k, header, akey) if cut > 0 and text[-1:] == b"}" else None
            if lay is None:
                return self._reject(key, payload, log_ns)
        start = 12 + hlen + (-(12 + hlen)) % 8
        have = n - start
        if lay.end > have or have > lay.end + (-lay.end) % 8 or (not lay.descr and have > 0):
            return self._reject(key, payload, log_ns)
        if lay.f8:  # NaN or inf anywhere makes the dot product with zeros NaN (finite values give 0)
            if np.frombuffer(payload, "<f8", lay.f8, start).dot(lay.zeros) != 0.0:
                if not self._finite_but_padding(payload, lay, start):
                    return self._reject(key, payload, log_ns)
        for _, dt, off, cnt in lay.finite:
            if cnt and not np.isfinite(np.frombuffer(payload, dt, cnt, start + off)).all():
                return self._reject(key, payload, log_ns)
        exact = payload.count(0, 12 + hlen, start) == start - 12 - hlen and \
            payload.count(0, start + lay.end, n) == n - start - lay.end and \
            (not lay.gaps or all(payload.count(0, start + a, start + b) == b - a for a, b in lay.gaps))
        ck = self._channel_keys.get((topic[1], k.name, version)) or self._channel(topic[1], topic[2], k.name, version)
        if ck is None:
            return "dropped"
        pub = zenoh_ns or R.publish_time_ns(header.get("fields"), None, log_ns)
        if lay.block is not None:
            kc = k.keys.get((akey, topic[0]))
            if kc is None:
                kc = R.cdr_key(lay.block, topic[0])
                if len(k.keys) < 1024:
                    k.keys[(akey, topic[0])] = kc
            data = R.encode_cdr(lay.block, payload, start, kc, text, b"" if exact else payload)
        elif exact:
            data = R.json_record(orjson.dumps(topic[2]), text)
        else:
            data = orjson.dumps({"key": topic[2], "frame_base64": base64.b64encode(payload).decode()})
            self.not_round_trip += 1
        self._add(ck, data, log_ns, pub)
        if lay.state is not None:
            q, dq, tau = lay.state
            self._add(_JOINT_STATES, R.joint_state_cdr(pub, payload[start + q:start + q + 56],
                                                       payload[start + dq:start + dq + 56],
                                                       payload[start + tau:start + tau + 56]), log_ns, pub)
        return k.name

    @staticmethod
    def _finite_but_padding(payload: bytes, lay: _Layout, start: int) -> bool:
        """Whether every array is finite (non-finite bytes only in padding between arrays are harmless)."""
        for name, d in lay.descr.items():
            cnt = int(np.prod(d["shape"])) if d["shape"] else 1
            if cnt and not np.isfinite(np.frombuffer(payload, "<f8", cnt, start + d["offset"])).all():
                return False
        return True

    def _reject(self, key: str, payload: bytes, log_ns: int, why: str | None = None) -> str:
        """Quarantine a frame with the reason a receiver would give (:func:`codec.decode`)."""
        if why is None:
            try:
                codec.decode(payload)
            except codec.CodecError as exc:
                reason, why = exc.reason, str(exc)
            else:  # valid for a receiver, but not in a layout this writer can store as its kind
                reason, why = "layout", "the frame's arrays cannot be stored as its kind's message"
        else:
            reason = "foreign-key"
        self.quarantine(key, payload, reason, why, log_ns)
        return "quarantine"

    def quarantine(self, key: str, payload: bytes | None, reason: str, error: str, log_ns: int, size: int | None = None) -> None:
        """Record a frame that could not be recorded as its kind (its bytes within the budget)."""
        size = len(payload) if payload is not None else int(size or 0)
        rec: dict[str, Any] = {"key": key[:300], "reason": reason, "error": error[:500], "size": size}
        if payload is not None:
            if size <= self.config.quarantine_frame_bytes and self.quarantine_bytes + size <= self.config.quarantine_bytes:
                rec["frame_base64"] = base64.b64encode(payload).decode()
                self.quarantine_bytes += size
            else:  # its beginning, to see what it was
                rec["head_base64"] = base64.b64encode(payload[:QUARANTINE_HEAD]).decode()
        self.quarantined += 1
        self.write_local(R.QUARANTINE, rec, log_ns)

    def write_local(self, topic: str, obj: Mapping[str, Any], log_ns: int) -> None:
        """A recorder channel message (quarantine, liveliness, dropped, events)."""
        self._add(_LOCAL[topic], orjson.dumps(obj), log_ns, log_ns)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self.file.mcap.add_metadata(name, dict(data))

    # --- chunks and splits ---------------------------------------------------------------------
    def chunk_full(self) -> bool:
        return self.file.mcap.chunk_size >= self.config.chunk_bytes

    def due(self, now: float | None = None) -> float | None:
        """Seconds until the chunk in progress must be closed (None: no chunk in progress)."""
        if self.chunk_started is None:
            return None
        if self.file.mcap.chunk_size >= self.config.chunk_bytes:
            return 0.0
        return self.chunk_started + self.config.chunk_seconds - (time.monotonic() if now is None else now)

    def flush(self) -> int:
        """Close the chunk in progress (compress, write, fsync) and start a new split when one is due;
        returns the chunk's messages."""
        n = self.chunk_messages
        self.file.flush()
        if n:
            self.chunks += 1
        self.chunk_started, self.chunk_messages = None, 0
        self.pending = []
        self._maybe_split()
        return n

    def _maybe_split(self) -> None:
        c = self.config
        if not ((c.split_bytes and self.file.size >= c.split_bytes)
                or (c.split_seconds and time.monotonic() - self.file.opened >= c.split_seconds)):
            return
        old = self.file
        old.close()
        self.file = LogFile(self.dir / R.split_name(old.index + 1), self.session, old.index + 1, c)
        self.events.append({"event": "split", "closed": old.path.name, "bytes": old.path.stat().st_size,
                            "opened": self.file.path.name})
        if c.budget_bytes:
            self._apply_budget()

    def _apply_budget(self) -> None:
        splits = R.split_files(self.dir)
        total = sum(p.stat().st_size for _, p in splits)
        for _, p in splits:
            if total <= self.config.budget_bytes or p == self.file.path:
                break
            size = p.stat().st_size
            p.unlink()
            total -= size
            self.splits_removed += 1
            self.events.append({"event": "split-removed", "file": p.name, "bytes": size,
                                "budget_bytes": self.config.budget_bytes,
                                "detail": "the oldest split, removed to keep the session within its disk budget"})

    def close(self) -> None:
        """Write the last chunk, the index and the footer; fsync and close."""
        if self.closed:
            return
        self.closed = True
        self.file.close()

    def abandon(self) -> list[Pending]:
        """Close the file without finishing (after a write error); returns the chunk in progress's messages."""
        self.closed = True
        self.file.abandon()
        return self.pending

    def rewrite(self, e: Pending) -> None:
        """Write again a message of an abandoned chunk."""
        ch, log_ns, pub_ns, data = e
        self._add(ch, data, log_ns, pub_ns)


def open_session_log(session_dir: Path, session: str, config: WriterConfig, log: Any = None,
) -> tuple[SessionWriter, int]:
    """A :class:`SessionWriter` on the session's log; returns (writer, messages carried over).

    A complete newest split stays as it is and the log goes on in the next one. A cut newest split
    (or one whose copy was interrupted: ``<name>.resume``) is renamed to ``<name>.resume``, its
    readable part copied into a new file of its name, and the ``.resume`` deleted once the copy is
    flushed; an unreadable one is set aside, never deleted."""
    from ..session.reader import RecordingError, open_recording

    session_dir = Path(session_dir)
    splits = R.split_files(session_dir) + R.split_files(session_dir, ".mcap.resume")
    index = max((i for i, _ in splits), default=0)
    path = session_dir / R.split_name(index)
    resume = path.with_name(path.name + ".resume")
    old = None
    if not resume.exists() and path.exists():
        try:
            rec = open_recording(path, allow_cut=True)
        except RecordingError:
            rec = None
        if rec is not None and rec.complete:
            index += 1
        else:
            os.replace(path, resume)
    if resume.exists():
        try:
            old = open_recording(resume, allow_cut=True)
        except RecordingError as exc:  # not ours, or nothing readable: set aside, never deleted
            keep = resume.with_name(f"{path.name}.unreadable-{int(time.time())}")
            os.replace(resume, keep)
            old = None
            if log is not None:
                log.error("resume-failed", path=str(resume), error=str(exc), kept=str(keep))
    writer = SessionWriter(session_dir, session, config, index=index)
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
            log.info("resumed", path=str(writer.path), messages=carried, complete=old.complete, cut_at=old.cut_at)
    return writer, carried


def copy_into(rec: Any, writer: SessionWriter) -> int:
    """Write a (cut) recording's metadata (the services' configurations) and messages into
    ``writer``: bus messages as frames again (any layout), the recorder's own channels as they are;
    returns how many messages."""
    for m in getattr(rec, "metadata", []):
        if m.name != "ferl.recording":
            writer.add_metadata(m.name, dict(m.metadata))
    n = 0
    for e in rec.entries():
        if e.topic == R.JOINT_STATES:
            continue  # written again with its state
        if e.local:
            writer.write_local(e.topic if e.topic in R.LOCAL_SCHEMAS else R.EVENTS, e.record(), e.log_time)
        else:
            key, frame = e.keyed_frame()
            writer.write_frame(writer.prefix + key, frame, e.log_time, e.publish_time)
        n += 1
        due = writer.due()
        if due is not None and due <= 0:
            writer.flush()
    return n
