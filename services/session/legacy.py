"""Reading recordings of layout 1.0 (written before layout 2.0, :mod:`services.common.recording`).

Layout 1.0: one channel per (bus key, schema, version), the topic being the whole key
(``ferl/<session>/sim/state``, one channel per trace), every message JSON: the frame's header with
the decoded arrays beside it (``{"schema", "version", "fields", "arrays", "values"}``; ``|u1``
arrays as base64) and, where that record would not rebuild the frame exactly, ``frame_base64``.
The recorder's channels were ``ferl/<session>/recorder/{quarantine,alive,dropped}``.
:func:`frame_of` rebuilds the bus frame of a record byte for byte.
"""

from __future__ import annotations

import base64
import json
import struct
from typing import Any, Mapping

import numpy as np
import orjson

from ..common import codec
from ..common.recording import FrameMismatch

FORMAT_VERSION = "1.0"
LOCAL = ("recorder/quarantine", "recorder/alive", "recorder/dropped")
"""The recorder's own channels, below ``ferl/<session>/``."""

_PREFIX = struct.Struct("<4sB3xI")
_VALUES = b',"values":{'


def _pad(n: int) -> int:
    return (-n) % 8


def frame_of(data: bytes) -> bytes:
    """The frame a 1.0 record was made from: the record's own leading text is the header (not
    re-serialised), only the values are parsed; any other JSON goes through :func:`frame`."""
    cut = data.rfind(_VALUES)
    if cut < 0 or b'"frame_base64"' in data[cut:] or not data.endswith(b"}}"):
        return frame(orjson.loads(data))
    text = data[:cut] + b"}"
    try:
        values = orjson.loads(data[cut + len(_VALUES) - 1:-1])
        arrays = orjson.loads(text).get("arrays", {})
        parts = [_PREFIX.pack(codec.MAGIC, codec.FRAMING_VERSION, len(text)), text, bytes(_pad(_PREFIX.size + len(text)))]
        pos = 0
        for name, d in sorted(arrays.items(), key=lambda kv: kv[1]["offset"]):
            v = values[name]
            raw = base64.b64decode(v) if d["dtype"] == "|u1" else np.asarray(v, dtype=np.dtype(d["dtype"])).tobytes()
            parts += [bytes(d["offset"] - pos), raw]
            pos = d["offset"] + len(raw)
    except (KeyError, TypeError, ValueError, AttributeError, orjson.JSONDecodeError) as exc:
        raise FrameMismatch(f"record does not rebuild a frame: {type(exc).__name__}: {exc}") from None
    parts.append(bytes(_pad(pos)))
    return b"".join(parts)


def frame(rec: Mapping[str, Any]) -> bytes:
    """The frame a parsed 1.0 record was made from, byte for byte."""
    raw = rec.get("frame_base64") if isinstance(rec, Mapping) else None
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
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FrameMismatch(f"record of {rec.get('schema') if isinstance(rec, Mapping) else rec!r} does not "
                            f"rebuild a frame: {type(exc).__name__}: {exc}") from None
    return b"".join(parts)
