"""How a ferl session is stored in MCAP: one JSON message per bus message, exact bytes on replay.

``recordings/<session>/session.mcap`` (profile ``ferl``) has one channel per (key, schema, version):
topic = the bus key (``ferl/<session>/sim/state``), ``message_encoding`` ``json``, schema encoding
``jsonschema`` (the JSON Schema of ``schemas/<name>.json`` plus ``values``). A recorded message is
the frame's JSON header with the decoded arrays beside it, so tools that know MCAP and JSON (the
``mcap`` CLI, Foxglove: plot ``/ferl/<s>/sim/state.values.q[0]``) read the numbers without ferl::

    {"schema": "state", "version": "1.0", "fields": {...}, "arrays": {"q": {"dtype": "<f8", "shape": [7],
     "offset": 0}, ...}, "values": {"q": [0.1, ...], ...}}

Arrays of numbers become (nested) JSON lists; float64 survives because the numbers are written in
their shortest round-trip form, float32 because every float32 is a float64; ``|u1`` arrays (model
files) become base64 strings. :func:`frame` rebuilds the original frame from such a record; the
recorder checks that it equals the received bytes and, when it does not (a frame that our encoder
would not have written), also stores ``"frame_base64"``, which :func:`frame` then returns.
Log time = receive time at the recorder; publish time = the zenoh timestamp (the publisher's clock
at the put; every ferl bus session timestamps), else the message's ``wall_time``, else the log time
(nanoseconds since the epoch).
"""

from __future__ import annotations

import base64
import copy
import json
import struct
from typing import Any, Mapping

import numpy as np
import orjson

from . import codec

PROFILE = "ferl"
"""MCAP header profile of a ferl session recording."""
FORMAT_VERSION = "1.0"
"""Version of this layout (metadata ``ferl.recording``)."""
FILE_NAME = "session.mcap"
QUARANTINE = "recorder/quarantine"
"""Channel (under ``ferl/<session>/``) of frames that did not decode: key, reason, bytes (base64)."""
LIVELINESS = "recorder/alive"
"""Channel of liveliness changes: which service instances were present when."""
DROPPED = "recorder/dropped"
"""Channel of messages the recorder had to drop (its queue was full): how many, on which keys."""

_PREFIX = struct.Struct("<4sB3xI")

QUARANTINE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "recorder-quarantine",
    "description": "a frame the recorder received but could not decode (kept byte for byte)",
    "type": "object", "required": ["key", "reason", "error", "size", "frame_base64"],
    "properties": {"key": {"type": "string"}, "reason": {"type": "string"}, "error": {"type": "string"},
                   "size": {"type": "integer"}, "frame_base64": {"type": "string", "contentEncoding": "base64"}}}
LIVELINESS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "recorder-liveliness",
    "description": "a service instance appeared (put) or disappeared (delete)",
    "type": "object", "required": ["service", "instance", "kind"],
    "properties": {"service": {"type": "string"}, "instance": {"type": "string"},
                   "kind": {"enum": ["put", "delete"]}}}
DROPPED_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "recorder-dropped",
    "description": "messages dropped because the recorder's queue was full (a stalled disk)",
    "type": "object", "required": ["count", "keys"],
    "properties": {"count": {"type": "integer"}, "keys": {"type": "object"}}}
LOCAL_SCHEMAS = {QUARANTINE: QUARANTINE_SCHEMA, LIVELINESS: LIVELINESS_SCHEMA, DROPPED: DROPPED_SCHEMA}


class FrameMismatch(ValueError):
    """A record does not rebuild to a valid frame (a damaged or hand-edited recording)."""


def _pad(n: int) -> int:
    return (-n) % 8


def _values(msg: codec.Message) -> bytes:
    arrays = {k: base64.b64encode(a.tobytes()).decode() if a.dtype.kind == "u" else a for k, a in msg.arrays.items()}
    return orjson.dumps(arrays, option=orjson.OPT_SERIALIZE_NUMPY)


def record_bytes(msg: codec.Message, payload: bytes) -> bytes:
    """The JSON record (MCAP message data) of a frame that :func:`codec.decode` turned into ``msg``:
    the frame's header text itself, with ``values`` added (orjson writes the numbers: shortest
    round-trip floats, 10x faster than ``json`` for a state)."""
    _, _, hlen = _PREFIX.unpack_from(payload)
    text = payload[_PREFIX.size:_PREFIX.size + hlen].rstrip()
    if text.endswith(b"}") and b'"values"' not in text and b'"frame_base64"' not in text:
        return text[:-1] + b',"values":' + _values(msg) + b"}"
    header = json.loads(text)  # a header our encoder would not write: rebuild the record from its parts
    return encode({"schema": header["schema"], "version": header["version"], "fields": header["fields"],
                   "arrays": header["arrays"], "values": orjson.loads(_values(msg))})


_VALUES = b',"values":{'


def frame_of(data: bytes) -> bytes:
    """:func:`frame` of a record's bytes as the recorder wrote them: the header is the record's own
    leading text (not re-serialised), only the values are parsed. Any other JSON goes through :func:`frame`."""
    cut = data.rfind(_VALUES)
    if cut < 0 or b'"frame_base64"' in data[cut:] or not data.endswith(b"}}"):
        return frame(parse(data))
    text = data[:cut] + b"}"
    values = orjson.loads(data[cut + len(_VALUES) - 1:-1])
    arrays = orjson.loads(text).get("arrays", {})
    parts = [_PREFIX.pack(codec.MAGIC, codec.FRAMING_VERSION, len(text)), text, bytes(_pad(_PREFIX.size + len(text)))]
    pos = 0
    try:
        for name, d in sorted(arrays.items(), key=lambda kv: kv[1]["offset"]):
            v = values[name]
            raw = base64.b64decode(v) if d["dtype"] == "|u1" else np.asarray(v, dtype=np.dtype(d["dtype"])).tobytes()
            parts += [bytes(d["offset"] - pos), raw]
            pos = d["offset"] + len(raw)
    except (KeyError, TypeError, ValueError) as exc:
        raise FrameMismatch(f"record does not rebuild a frame: {type(exc).__name__}: {exc}") from None
    parts.append(bytes(_pad(pos)))
    return b"".join(parts)


def parse(data: bytes) -> dict[str, Any]:
    """A JSON record back as a dict."""
    return orjson.loads(data)


def frame(rec: Mapping[str, Any]) -> bytes:
    """The frame a record was made from, byte for byte (see the module docstring)."""
    raw = rec.get("frame_base64")
    if raw is not None:
        return base64.b64decode(raw)
    try:
        header = {"schema": rec["schema"], "version": rec["version"], "fields": rec["fields"], "arrays": rec["arrays"]}
        text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
        parts = [_PREFIX.pack(codec.MAGIC, codec.FRAMING_VERSION, len(text)), text,
                 bytes(_pad(_PREFIX.size + len(text)))]
        pos = 0
        for name, d in sorted(rec["arrays"].items(), key=lambda kv: kv[1]["offset"]):
            v = rec["values"][name]
            if d["dtype"] == "|u1":
                data = base64.b64decode(v)
            else:
                data = np.asarray(v, dtype=np.dtype(d["dtype"])).reshape(d["shape"]).tobytes()
            parts.append(bytes(d["offset"] - pos))
            parts.append(data)
            pos = d["offset"] + len(data)
        parts.append(bytes(_pad(pos)))
    except (KeyError, TypeError, ValueError) as exc:
        raise FrameMismatch(f"record of {rec.get('schema')!r} does not rebuild a frame: {type(exc).__name__}: {exc}") from None
    return b"".join(parts)


def encode(rec: Mapping[str, Any]) -> bytes:
    """The MCAP message data of a record (compact JSON)."""
    return orjson.dumps(rec)


def _rank(node: Mapping[str, Any]) -> int:
    shape = node.get("properties", {}).get("shape", {})
    if "const" in shape:
        return len(shape["const"])
    return int(shape.get("minItems", 1))


def _value_schema(descriptor: Mapping[str, Any]) -> dict[str, Any]:
    dtype = descriptor.get("properties", {}).get("dtype", {}).get("const")
    if dtype == "|u1":
        return {"type": "string", "contentEncoding": "base64", "description": "the array's bytes, base64"}
    item: dict[str, Any] = {"type": "boolean" if dtype == "|b1" else "integer" if dtype in ("<i4", "<i8") else "number"}
    for _ in range(_rank(descriptor)):
        item = {"type": "array", "items": item}
    if "description" in descriptor:
        item["description"] = descriptor["description"]
    return item


def mcap_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of a recorded ``name`` message: ``schemas/<name>.json`` plus ``values`` (and
    ``frame_base64``), so a tool knows each array's element type and rank."""
    doc = copy.deepcopy(codec.schema(name).document)
    arrays = doc["properties"].get("arrays", {}).get("properties", {})
    doc["properties"]["values"] = {
        "type": "object", "description": "the arrays' values, decoded from the frame's little-endian buffers",
        "properties": {k: _value_schema(v) for k, v in arrays.items()}}
    doc["properties"]["frame_base64"] = {
        "type": "string", "contentEncoding": "base64",
        "description": "the original frame, only where the record alone would not rebuild it byte for byte"}
    return doc


def schema_name(name: str, version: str) -> str:
    """MCAP schema record name of a ferl schema version, e.g. ``ferl.state/1.0``."""
    return f"ferl.{name}/{version}"


def local_topic(session: str, suffix: str) -> str:
    """Topic of a recorder channel (not a bus key), e.g. ``ferl/<session>/recorder/quarantine``."""
    return f"ferl/{session}/{suffix}"


def publish_time_ns(fields: Mapping[str, Any], zenoh_time_ns: int | None, log_time_ns: int) -> int:
    """The publish time of a message (see the module docstring)."""
    if zenoh_time_ns:
        return zenoh_time_ns
    wall = fields.get("wall_time")
    if isinstance(wall, (int, float)) and not isinstance(wall, bool) and wall > 0:
        return int(round(wall * 1e9))
    return log_time_ns
