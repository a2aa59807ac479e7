"""How a ferl session is stored in MCAP (layout 2.0): session-independent topics, binary arrays, exact frames.

``recordings/<session>/session.mcap`` (profile ``ferl``; the session's name is in the metadata
``ferl.recording``, later splits are ``session_1.mcap``, ``session_2.mcap``, ...) has one channel
per message kind: the topic is the bus key below ``ferl/<session>/`` with a leading slash
(``/sim/state``, ``/status/sim``), except that every trace shares ``/capture/trace``. So a
Foxglove layout or a plot made for one session works for the next.

* A kind whose schema declares arrays (``state``, ``trace``, ``command``, ...) is a ROS 2 message
  (``message_encoding`` ``cdr``, schema encoding ``ros2msg``): ``ferl_msgs/msg/<Kind>`` holds one
  typed sequence per declared array (``float64[] q``: the array's elements in C order; its shape is
  in the header), then ``string key`` (the bus key below the session), ``string header`` (the
  frame's JSON header, verbatim: fields and array descriptors) and ``uint8[] frame`` (empty, or the
  original frame where header and arrays would not rebuild it byte for byte). Foxglove, ``mcap``'s
  ROS 2 decoder and ``rosbags`` decode it.
* A kind without arrays (commands, acks, status) is JSON (schema encoding ``jsonschema``):
  ``{"key": KEY, "frame": HEADER}`` with the frame's header text embedded verbatim.
* Every ``state`` is also written as a standard ``sensor_msgs/msg/JointState`` on
  ``/joint_states`` (names ``j1`` .. ``j7``, positions, velocities, efforts = joint torques, the
  stamp = the publish time), so a tool that knows joint states needs nothing of ferl.
* The recorder's own channels (``/recorder/...``: quarantine, liveliness, dropped, events) are JSON.

:func:`frame_of` rebuilds the bus frame of a message byte for byte: the prefix, the header text,
zero padding and the arrays at the header's offsets. Log time = receive time at the recorder;
publish time = the zenoh timestamp (the publisher's clock at the put), else the message's
``wall_time``, else the log time (ns since the epoch).
"""

from __future__ import annotations

import base64
import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import orjson

from . import codec

PROFILE = "ferl"
"""MCAP header profile of a ferl session recording."""
FORMAT_VERSION = "2.0"
"""Version of this layout (metadata ``ferl.recording``); 1.0 files are read by :mod:`services.session.legacy`."""
FILE_NAME = "session.mcap"
"""The first split of a session's log; later ones are :func:`split_name`."""
JOINT_STATES = "/joint_states"
JOINT_NAMES = tuple(f"j{i}" for i in range(1, 8))
QUARANTINE = "/recorder/quarantine"
"""Frames that could not be recorded as their kind: key, reason, bytes (base64, within a budget)."""
LIVELINESS = "/recorder/alive"
"""Which service instances were present when."""
DROPPED = "/recorder/dropped"
"""Messages the recorder dropped (queue over its byte budget, channel or schema limit): how many, why, which keys."""
EVENTS = "/recorder/events"
"""Things the recorder did that a reader should know: a limit reached, a split removed by the disk budget."""
TRACE_TOPIC = "/capture/trace"

_PREFIX = struct.Struct("<4sB3xI")
CDR_HEADER = b"\x00\x01\x00\x00"
"""CDR encapsulation: plain CDR, little-endian (what ROS 2 writes)."""
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")

_OBJECT = {"$schema": "https://json-schema.org/draft/2020-12/schema", "type": "object"}
LOCAL_SCHEMAS: dict[str, dict[str, Any]] = {
    QUARANTINE: {**_OBJECT, "title": "ferl.recorder-quarantine",
                 "description": "a frame the recorder received but could not record as its kind",
                 "required": ["key", "reason", "error", "size"],
                 "properties": {"key": {"type": "string"}, "reason": {"type": "string"}, "error": {"type": "string"},
                                "size": {"type": "integer"},
                                "frame_base64": {"type": "string", "contentEncoding": "base64",
                                                 "description": "the frame, while the quarantine byte budget lasts"},
                                "head_base64": {"type": "string", "contentEncoding": "base64",
                                                "description": "the frame's first bytes, where it is not kept whole"}}},
    LIVELINESS: {**_OBJECT, "title": "ferl.recorder-liveliness",
                 "description": "a service instance appeared (put) or disappeared (delete)",
                 "required": ["service", "instance", "kind"],
                 "properties": {"service": {"type": "string"}, "instance": {"type": "string"},
                                "kind": {"enum": ["put", "delete"]}}},
    DROPPED: {**_OBJECT, "title": "ferl.recorder-dropped",
              "description": "messages the recorder had to drop, by reason and key",
              "required": ["count", "reason", "keys"],
              "properties": {"count": {"type": "integer"}, "bytes": {"type": "integer"},
                             "reason": {"enum": ["queue-bytes", "queue-frames", "channels", "schemas"]},
                             "keys": {"type": "object", "additionalProperties": {"type": "integer"}}}},
    EVENTS: {**_OBJECT, "title": "ferl.recorder-event", "description": "a limit reached, a split removed, ...",
             "required": ["event"], "properties": {"event": {"type": "string"}}},
}


class FrameMismatch(codec.CodecError):
    """A record does not rebuild a frame (a damaged or hand-edited recording)."""


def split_name(index: int) -> str:
    """File name of split ``index`` of a session's log (0: ``session.mcap``)."""
    return FILE_NAME if index == 0 else f"session_{index}.mcap"


def split_files(session_dir: str | Path, suffix: str = ".mcap") -> list[tuple[int, Path]]:
    """The session's splits that exist, oldest first: (index, path) (``suffix`` ``.mcap.resume``:
    the splits a recorder was carrying over)."""
    out = []
    for p in Path(session_dir).glob(f"session*{suffix}"):
        stem = p.name[:-len(suffix)]
        if stem == "session":
            out.append((0, p))
        elif stem.startswith("session_") and stem[8:].isdigit():
            out.append((int(stem[8:]), p))
    return sorted(out)


def topic_of(key: str) -> str:
    """The topic of a bus key below ``ferl/<session>/`` (``capture/trace/0001-x`` -> ``/capture/trace``)."""
    if key.startswith("capture/trace/"):
        return TRACE_TOPIC
    return "/" + key


def _pad(n: int) -> int:
    return (-n) % 8


def publish_time_ns(fields: Mapping[str, Any], zenoh_time_ns: int | None, log_time_ns: int) -> int:
    """The publish time of a message (see the module docstring)."""
    if zenoh_time_ns:
        return zenoh_time_ns
    wall = fields.get("wall_time") if isinstance(fields, Mapping) else None
    if isinstance(wall, (int, float)) and not isinstance(wall, bool) and 0 < wall < 1e11:
        return int(round(wall * 1e9))
    return log_time_ns


# --- kinds ---------------------------------------------------------------------------------------
_ROS_TYPES = {"<f8": ("float64", 8), "<f4": ("float32", 4), "<i8": ("int64", 8), "<i4": ("int32", 4),
              "|u1": ("uint8", 1), "|b1": ("bool", 1)}


@dataclass(frozen=True)
class Kind:
    """How the messages of one ferl schema are recorded."""

    schema: str
    arrays: tuple[tuple[str, str], ...]
    """Declared arrays (name, dtype) in the schema's order; empty: a JSON kind."""

    @property
    def encoding(self) -> str:
        return "cdr" if self.arrays else "json"

    @property
    def type_name(self) -> str:
        """``ferl_msgs/msg/LearnedFeature`` for ``learned-feature``."""
        return "ferl_msgs/msg/" + "".join(p.capitalize() for p in self.schema.split("-"))

    def ros2msg(self, version: str) -> str:
        """The ``.msg`` definition (every field commented)."""
        doc = codec.schema(self.schema).document
        props = doc["properties"].get("arrays", {}).get("properties", {})
        lines = [f"# ferl {self.schema} {version} (schemas/{self.schema}.json): the bus frame's arrays as typed",
                 "# sequences (C order; shapes in the header's arrays), its key and its JSON header"]
        for name, dtype in self.arrays:
            what = props.get(name, {}).get("description", "")
            lines.append(f"{_ROS_TYPES[dtype][0]}[] {name}" + (f"  # {what}" if what else ""))
        lines += ["string key  # bus key below ferl/<session>/ (e.g. sim/state)",
                  "string header  # the frame's JSON header, verbatim: schema, version, fields, arrays",
                  "uint8[] frame  # the whole frame, only where header and arrays would not rebuild it exactly"]
        return "\n".join(lines) + "\n"

    def json_schema(self) -> dict[str, Any]:
        return {**_OBJECT, "title": f"ferl.{self.schema}",
                "description": f"a ferl {self.schema} message: its bus key and the frame's header",
                "required": ["key"], "properties": {
                    "key": {"type": "string", "description": "bus key below ferl/<session>/"},
                    "frame": codec.schema(self.schema).document,
                    "frame_base64": {"type": "string", "contentEncoding": "base64",
                                     "description": "the frame, where the header alone would not rebuild it"}}}


@lru_cache(maxsize=None)
def kind(schema: str) -> Kind:
    """The :class:`Kind` of a known ferl schema (raises codec.UnknownSchema)."""
    doc = codec.schema(schema).document
    props = doc["properties"].get("arrays", {}).get("properties", {})
    arrays = []
    for name, node in props.items():
        dtype = node.get("properties", {}).get("dtype", {}).get("const")
        if dtype not in _ROS_TYPES:
            raise ValueError(f"schemas/{schema}.json: arrays.{name}: a recorded array needs a const dtype, got {dtype!r}")
        arrays.append((name, dtype))
    return Kind(schema, tuple(arrays))


# --- CDR -----------------------------------------------------------------------------------------
def _cdr_string(out: list, pos: int, text: bytes) -> int:
    """Append a CDR string at ``pos`` (bytes after the encapsulation header); returns the new position."""
    pad = (-pos) % 4
    out.append(bytes(pad) + _U32.pack(len(text) + 1) + text + b"\x00")
    return pos + pad + 4 + len(text) + 1


@dataclass(frozen=True)
class ArrayBlock:
    """The CDR bytes of a kind's array sequences for one array layout, as slices of the frame.

    ``parts`` alternates constant bytes (padding, sequence lengths) and ``(start, stop)`` ranges of
    the frame's body; ``end`` is the position after the block (relative to the CDR body)."""

    parts: tuple[Any, ...]
    end: int


def array_block(k: Kind, items: Mapping[str, tuple[int, int, int]]) -> ArrayBlock:
    """The :class:`ArrayBlock` of kind ``k`` whose frame has its arrays at ``items[name] = (offset
    in the body, count, itemsize)``."""
    parts: list[Any] = []
    pos = 0
    for name, dtype in k.arrays:
        size = _ROS_TYPES[dtype][1]
        off, count, _ = items.get(name, (0, 0, size))
        pad = (-pos) % 4
        head = bytes(pad) + _U32.pack(count)
        pos += pad + 4
        if count:
            pad = (-pos) % size
            head += bytes(pad)
            pos += pad
        parts.append(head)
        if count:
            parts.append((off, off + count * size))
            pos += count * size
    merged: list[Any] = []
    for p in parts:
        if isinstance(p, bytes) and merged and isinstance(merged[-1], bytes):
            merged[-1] += p
        else:
            merged.append(p)
    return ArrayBlock(tuple(merged), pos)


def cdr_key(block: ArrayBlock, key: bytes) -> tuple[bytes, int]:
    """The CDR bytes of ``string key`` after a kind's arrays, and the position after them (computed
    once per layout and key: every message of a channel shares them)."""
    out: list = []
    pos = _cdr_string(out, block.end, key)
    return b"".join(out), pos


def encode_cdr(block: ArrayBlock, frame: bytes | memoryview, start: int, key: tuple[bytes, int], header: bytes,
               raw: bytes = b"") -> bytes:
    """A ``ferl_msgs`` CDR message: the arrays (sliced from ``frame``, whose body begins at
    ``start``), the key (:func:`cdr_key`), the header and the raw frame (empty unless the frame
    would not rebuild exactly)."""
    out = [CDR_HEADER]
    for p in block.parts:
        out.append(p if p.__class__ is bytes else frame[start + p[0]:start + p[1]])
    key_bytes, pos = key
    pad = (-pos) % 4
    n = len(header) + 1
    pos += pad + 4 + n
    out += (key_bytes, bytes(pad), _U32.pack(n), header, b"\x00", bytes((-pos) % 4), _U32.pack(len(raw)), raw)
    return b"".join(out)


_JS_NAMES = b"".join(_U32.pack(3) + n.encode() + b"\x00" + b"\x00" for n in JOINT_NAMES)
"""The seven names as a CDR string sequence's elements (each ``j<i>``: 4 + 3 bytes, padded to 8)."""


def joint_state_cdr(stamp_ns: int, q: bytes, dq: bytes, tau: bytes) -> bytes:
    """``sensor_msgs/msg/JointState`` in CDR: stamp, ``frame_id`` "", names j1..j7, 7 positions,
    velocities and efforts (``q``, ``dq``, ``tau``: 56 little-endian float64 bytes each)."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    # stamp (0..8), frame_id "" (8..13) + pad, name count (16..20), 7 names (20..75) + pad, position
    # count (76..80), data at 80 (8-aligned); velocity count at 136 + pad -> 144; effort count at 200 + pad -> 208
    return b"".join((CDR_HEADER, _STAMP.pack(sec, nsec), b"\x01\x00\x00\x00\x00\x00\x00\x00", _U32.pack(7),
                     _JS_NAMES, b"\x07\x00\x00\x00", q, b"\x07\x00\x00\x00\x00\x00\x00\x00", dq,
                     b"\x07\x00\x00\x00\x00\x00\x00\x00", tau))


JOINT_STATE_MSG = """# sensor_msgs/msg/JointState
std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


class _Cursor:
    """Reads CDR fields from a message body (after the 4-byte encapsulation header)."""

    def __init__(self, data: bytes):
        if len(data) < 4 or data[:2] not in (b"\x00\x01", b"\x00\x00"):
            raise FrameMismatch("not a little-endian CDR message")
        self.data, self.pos = memoryview(data)[4:], 0

    def u32(self) -> int:
        self.pos += (-self.pos) % 4
        if self.pos + 4 > len(self.data):
            raise FrameMismatch("CDR message ends early")
        (v,) = _U32.unpack_from(self.data, self.pos)
        self.pos += 4
        return v

    def take(self, n: int, align: int = 1) -> memoryview:
        self.pos += (-self.pos) % align
        if n < 0 or self.pos + n > len(self.data):
            raise FrameMismatch(f"CDR message ends early (need {n} bytes at {self.pos}, have {len(self.data)})")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def string(self) -> bytes:
        n = self.u32()
        s = self.take(n)
        if n == 0 or s[-1] != 0:
            raise FrameMismatch("CDR string is not NUL-terminated")
        return bytes(s[:-1])


def decode_cdr(k: Kind, data: bytes) -> tuple[dict[str, memoryview], str, bytes, bytes]:
    """(raw array bytes by name, key, header text, raw frame) of a ``ferl_msgs`` CDR message."""
    c = _Cursor(data)
    arrays: dict[str, memoryview] = {}
    for name, dtype in k.arrays:
        size = _ROS_TYPES[dtype][1]
        n = c.u32()
        arrays[name] = c.take(n * size, size if n else 1)
    key = c.string().decode("utf-8", "replace")
    header = c.string()
    raw = bytes(c.take(c.u32()))
    return arrays, key, header, raw


def frame_from(header: bytes, arrays: Mapping[str, Any]) -> bytes:
    """The frame of a header text and its arrays' raw bytes (placed at the header's offsets)."""
    try:
        descr = orjson.loads(header).get("arrays", {})
        parts = [_PREFIX.pack(codec.MAGIC, codec.FRAMING_VERSION, len(header)), header,
                 bytes(_pad(_PREFIX.size + len(header)))]
        pos = 0
        for name, d in sorted(descr.items(), key=lambda kv: kv[1]["offset"]):
            raw = bytes(arrays[name])
            if d["offset"] < pos:
                raise ValueError(f"array {name!r} overlaps the one before")
            parts += [bytes(d["offset"] - pos), raw]
            pos = d["offset"] + len(raw)
        parts.append(bytes(_pad(pos)))
    except (KeyError, TypeError, ValueError, AttributeError, orjson.JSONDecodeError) as exc:
        raise FrameMismatch(f"record does not rebuild a frame: {type(exc).__name__}: {exc}") from None
    return b"".join(parts)


# --- JSON kinds ----------------------------------------------------------------------------------
def json_record(key: bytes, header: bytes) -> bytes:
    """``{"key": KEY, "frame": HEADER}`` with ``header`` embedded verbatim (``key`` already JSON-quoted)."""
    return b'{"key":' + key + b',"frame":' + header + b"}"


def json_frame_of(data: bytes) -> tuple[str, bytes]:
    """(key, frame) of a JSON kind's record."""
    try:
        rec = orjson.loads(data)
        key = rec["key"]
        if "frame_base64" in rec:
            return key, base64.b64decode(rec["frame_base64"])
        head = b'{"key":' + orjson.dumps(key) + b',"frame":'
        if not data.startswith(head) or not data.endswith(b"}"):
            raise ValueError("the frame is not embedded verbatim")
        text = data[len(head):-1]
    except (KeyError, TypeError, ValueError, orjson.JSONDecodeError) as exc:
        raise FrameMismatch(f"JSON record does not rebuild a frame: {type(exc).__name__}: {exc}") from None
    return key, _PREFIX.pack(codec.MAGIC, codec.FRAMING_VERSION, len(text)) + text + bytes(_pad(_PREFIX.size + len(text)))
