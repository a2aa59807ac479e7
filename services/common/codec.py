"""Wire format of every bus message: a JSON header naming its schema and version + raw array buffers.

Layout (all integers little-endian)::

    b"FERL" | u8 framing version (1) | 3 zero bytes | u32 header length H | H bytes UTF-8 JSON header
    | zero padding to a multiple of 8 | array buffers, each starting at a multiple of 8

The header is ``{"schema": NAME, "version": "MAJOR.MINOR", "fields": {...}, "arrays": {name:
{"dtype": "<f8", "shape": [...], "offset": BYTES_FROM_DATA_START}}}``; arrays are C-contiguous,
little-endian, never JSON lists of floats. ``schemas/<NAME>.json`` is a JSON Schema of the header
(validated here with a small built-in validator: no extra dependency). A receiver accepts any minor
version of the major it knows and rejects everything else with a :class:`CodecError` whose
``reason`` (``malformed``, ``unknown-schema``, ``wrong-schema``, ``version``, ``schema``) is what
services count.
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

MAGIC = b"FERL"
FRAMING_VERSION = 1
_PREFIX = struct.Struct("<4sB3xI")
MAX_HEADER = 1 << 20
DTYPES = ("<f8", "<f4", "<i8", "<i4", "|u1", "|b1")
"""Array dtypes allowed on the wire."""
SCHEMA_DIR = Path(__file__).resolve().parents[2] / "schemas"


class CodecError(ValueError):
    """A message could not be encoded or decoded; ``reason`` is a short counter name."""

    reason = "malformed"

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class MalformedMessage(CodecError):
    reason = "malformed"


class UnknownSchema(CodecError):
    reason = "unknown-schema"


class WrongSchema(CodecError):
    reason = "wrong-schema"


class UnsupportedVersion(CodecError):
    reason = "version"


class SchemaViolation(CodecError):
    reason = "schema"


@dataclass(frozen=True)
class Message:
    """A decoded message: schema name and version, JSON fields and numpy arrays (read-only copies)."""

    schema: str
    version: str
    fields: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Any:
        """A field or an array by name."""
        if name in self.arrays:
            return self.arrays[name]
        return self.fields[name]

    def get(self, name: str, default: Any = None) -> Any:
        try:
            return self[name]
        except KeyError:
            return default


# --- JSON Schema subset ------------------------------------------------------------------------
_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


_PY_TYPES = {"object": dict, "array": list, "string": str}


def _is(t: str, v: Any) -> bool:
    """Whether ``v`` is of JSON Schema type ``t`` (booleans are not numbers)."""
    py = _PY_TYPES.get(t)
    if py is not None:
        return isinstance(v, py)
    if t == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if t == "integer":
        return isinstance(v, int) and not isinstance(v, bool)
    if t == "boolean":
        return isinstance(v, bool)
    return v is None


def _check(node: Mapping[str, Any], value: Any, path: str, root: Mapping[str, Any]) -> str | None:
    """First violation of ``value`` against the JSON Schema ``node`` (a draft 2020-12 subset), or None."""
    if "$ref" in node:
        ref = node["$ref"]
        if not ref.startswith("#/"):
            raise ValueError(f"schema: only local $ref supported, got {ref!r}")
        target: Any = root
        for part in ref[2:].split("/"):
            target = target[part]
        err = _check(target, value, path, root)
        if err:
            return err
    t = node.get("type")
    if t is not None:
        if not (_is(t, value) if isinstance(t, str) else any(_is(x, value) for x in t)):
            types = [t] if isinstance(t, str) else t
            return f"{path}: expected {' or '.join(types)}, got {type(value).__name__}"
    if "const" in node and value != node["const"]:
        return f"{path}: expected {node['const']!r}, got {value!r}"
    if "enum" in node and value not in node["enum"]:
        return f"{path}: expected one of {node['enum']}, got {value!r}"
    if _is("number", value):
        if "minimum" in node and value < node["minimum"]:
            return f"{path}: {value!r} is below the minimum {node['minimum']}"
        if "maximum" in node and value > node["maximum"]:
            return f"{path}: {value!r} is above the maximum {node['maximum']}"
        if "exclusiveMinimum" in node and value <= node["exclusiveMinimum"]:
            return f"{path}: {value!r} must exceed {node['exclusiveMinimum']}"
        if isinstance(value, float) and value != value:
            return f"{path}: NaN is not allowed"
    if isinstance(value, str):
        if "pattern" in node and not re.search(node["pattern"], value):
            return f"{path}: {value!r} does not match {node['pattern']!r}"
        if "maxLength" in node and len(value) > node["maxLength"]:
            return f"{path}: longer than {node['maxLength']} characters"
    if isinstance(value, list):
        if "minItems" in node and len(value) < node["minItems"]:
            return f"{path}: expected at least {node['minItems']} items, got {len(value)}"
        if "maxItems" in node and len(value) > node["maxItems"]:
            return f"{path}: expected at most {node['maxItems']} items, got {len(value)}"
        prefix = node.get("prefixItems", [])
        for i, (sub, item) in enumerate(zip(prefix, value)):
            err = _check(sub, item, f"{path}[{i}]", root)
            if err:
                return err
        if "items" in node:
            for i, item in enumerate(value[len(prefix):], start=len(prefix)):
                err = _check(node["items"], item, f"{path}[{i}]", root)
                if err:
                    return err
    if isinstance(value, dict):
        for name in node.get("required", []):
            if name not in value:
                return f"{path}: missing required {name!r}"
        props = node.get("properties", {})
        for name, item in value.items():
            if name in props:
                err = _check(props[name], item, f"{path}.{name}", root)
            elif "additionalProperties" in node:
                extra = node["additionalProperties"]
                if extra is False:
                    err = f"{path}: unexpected {name!r}"
                elif isinstance(extra, dict):
                    err = _check(extra, item, f"{path}.{name}", root)
                else:
                    err = None
            else:
                err = None
            if err:
                return err
    for sub in node.get("allOf", []):
        err = _check(sub, value, path, root)
        if err:
            return err
    if "anyOf" in node:
        errs = [_check(sub, value, path, root) for sub in node["anyOf"]]
        if all(errs):
            return errs[0]
    if "if" in node:
        branch = node.get("then") if _check(node["if"], value, path, root) is None else node.get("else")
        if branch:
            err = _check(branch, value, path, root)
            if err:
                return err
    return None


@dataclass(frozen=True)
class Schema:
    """One message schema (``schemas/<name>.json``)."""

    name: str
    version: str
    document: dict[str, Any]
    _fast: dict[str, Any] = field(init=False, repr=False, compare=False)
    """The document without the array descriptors' checks (used once a descriptor set has passed)."""
    _passed: set = field(init=False, repr=False, compare=False, default_factory=set)

    def __post_init__(self) -> None:
        fast = dict(self.document)
        fast["properties"] = dict(fast["properties"], arrays={"type": "object"})
        object.__setattr__(self, "_fast", fast)
        object.__setattr__(self, "_passed", set())

    @property
    def major(self) -> int:
        return int(self.version.split(".")[0])

    def validate(self, header: Mapping[str, Any]) -> None:
        """Raise SchemaViolation unless ``header`` matches. Array descriptor sets that passed once
        (same names, dtypes, shapes, offsets: every state message) are not checked again."""
        arrays = header.get("arrays") if isinstance(header, Mapping) else None
        key = repr(arrays) if isinstance(arrays, dict) else None  # exact: 7, 7.0 and "7" differ
        if key is not None and key in self._passed:
            err = _check(self._fast, header, self.name, self.document)
        else:
            err = _check(self.document, header, self.name, self.document)
            if err is None and key is not None and len(self._passed) < 4096:
                self._passed.add(key)
        if err:
            raise SchemaViolation(f"{self.name} message does not match its schema: {err}")


@lru_cache(maxsize=None)
def schemas(directory: str | None = None) -> dict[str, Schema]:
    """Every schema in ``directory`` (default: the repository's ``schemas/``), by name."""
    d = Path(directory) if directory else SCHEMA_DIR
    if not d.is_dir():
        raise FileNotFoundError(f"schema directory {d} not found (the services need the repository's schemas/)")
    out: dict[str, Schema] = {}
    for p in sorted(d.glob("*.json")):
        doc = json.loads(p.read_text())
        meta = doc.get("x-ferl", {})
        name, version = meta.get("name"), meta.get("version")
        if name != p.stem or not re.fullmatch(r"\d+\.\d+", str(version)):
            raise ValueError(f"{p}: x-ferl.name must be {p.stem!r} and x-ferl.version MAJOR.MINOR")
        out[name] = Schema(name, version, doc)
    return out


def schema(name: str) -> Schema:
    try:
        return schemas()[name]
    except KeyError:
        raise UnknownSchema(f"unknown message schema {name!r}; known: {sorted(schemas())}") from None


def schema_versions() -> dict[str, str]:
    """{schema name: version} of every schema this code speaks (written into session config.json)."""
    return {name: s.version for name, s in schemas().items()}


# --- encode / decode ---------------------------------------------------------------------------
def _wire_array(name: str, value: Any) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype == np.bool_:
        a = a.astype("|b1")
    elif a.dtype.kind == "f":
        a = a.astype("<f4" if a.dtype.itemsize == 4 else "<f8", copy=False)
    elif a.dtype.kind in "iu" and a.dtype != np.uint8:
        a = a.astype("<i4" if a.dtype.itemsize <= 4 and a.dtype.kind == "i" else "<i8", copy=False)
    if a.dtype.str not in DTYPES:
        raise CodecError(f"array {name!r}: dtype {a.dtype} cannot be sent (allowed: {DTYPES})")
    return np.ascontiguousarray(a)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _pad(n: int) -> int:
    return (-n) % 8


def encode(schema_name: str, fields: Mapping[str, Any] | None = None,
           arrays: Mapping[str, Any] | None = None, *, validate: bool = True) -> bytes:
    """Bytes of a ``schema_name`` message (current version); raises CodecError on a bad message."""
    sch = schema(schema_name)
    wire = {k: _wire_array(k, v) for k, v in (arrays or {}).items() if v is not None}
    descr: dict[str, Any] = {}
    offset = 0
    for k, a in wire.items():
        descr[k] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": offset}
        offset += a.nbytes + _pad(a.nbytes)
    header = {"schema": sch.name, "version": sch.version,
              "fields": {k: v for k, v in (fields or {}).items() if v is not None}, "arrays": descr}
    try:
        text = json.dumps(header, default=_json_default, allow_nan=False, separators=(",", ":")).encode()
        header = json.loads(text)
    except (TypeError, ValueError) as exc:
        raise CodecError(f"{schema_name}: fields are not JSON serialisable ({exc})") from None
    if validate:
        sch.validate(header)
    parts = [_PREFIX.pack(MAGIC, FRAMING_VERSION, len(text)), text, bytes(_pad(_PREFIX.size + len(text)))]
    for a in wire.values():
        parts.append(a.tobytes())
        parts.append(bytes(_pad(a.nbytes)))
    return b"".join(parts)


def _to_bytes(payload: Any) -> bytes:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if to_bytes is not None:
        return to_bytes()
    raise MalformedMessage(f"payload of type {type(payload).__name__} is not bytes")


def decode(payload: Any, expect: str | Iterable[str] | None = None) -> Message:
    """Decode and validate a message; ``expect`` restricts the accepted schema name(s)."""
    data = _to_bytes(payload)
    if len(data) < _PREFIX.size:
        raise MalformedMessage(f"message of {len(data)} bytes is shorter than the {_PREFIX.size}-byte prefix")
    magic, framing, hlen = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise MalformedMessage(f"not a ferl message (magic {magic!r})")
    if framing != FRAMING_VERSION:
        raise UnsupportedVersion(f"framing version {framing} is not supported (this reader: {FRAMING_VERSION})")
    if hlen > MAX_HEADER or _PREFIX.size + hlen > len(data):
        raise MalformedMessage(f"header length {hlen} exceeds the message ({len(data)} bytes)")
    try:
        header = json.loads(data[_PREFIX.size:_PREFIX.size + hlen].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MalformedMessage(f"header is not valid JSON ({exc})") from None
    if not isinstance(header, dict) or not isinstance(header.get("schema"), str) \
            or not isinstance(header.get("version"), str):
        raise MalformedMessage("header must be an object with string 'schema' and 'version'")
    name, version = header["schema"], header["version"]
    if expect is not None:
        allowed = {expect} if isinstance(expect, str) else set(expect)
        if name not in allowed:
            raise WrongSchema(f"expected a {' or '.join(sorted(allowed))} message, got {name!r}")
    sch = schema(name)
    major = version.split(".")[0]
    if not re.fullmatch(r"\d+\.\d+", version) or int(major) != sch.major:
        raise UnsupportedVersion(f"{name} version {version!r} is not supported (this reader: {sch.version})")
    sch.validate(header)
    start = _PREFIX.size + hlen + _pad(_PREFIX.size + hlen)
    body = bytearray(data[start:])  # one private copy that every array views
    arrays: dict[str, np.ndarray] = {}
    for k, d in header["arrays"].items():
        dtype, shape, offset = np.dtype(d["dtype"]), tuple(d["shape"]), d["offset"]
        if d["dtype"] not in DTYPES:
            raise MalformedMessage(f"{name}: array {k!r} has dtype {d['dtype']!r} (allowed: {DTYPES})")
        count = math.prod(shape)
        if any(s < 0 for s in shape) or offset + count * dtype.itemsize > len(body):
            raise MalformedMessage(f"{name}: array {k!r} {shape} runs past the end of the message")
        a = np.frombuffer(body, dtype=dtype, count=count, offset=offset).reshape(shape)
        if dtype.kind == "f" and not np.isfinite(a).all():
            raise MalformedMessage(f"{name}: array {k!r} contains NaN or infinite values")
        a.flags.writeable = False
        arrays[k] = a
    return Message(name, version, dict(header["fields"]), arrays)
