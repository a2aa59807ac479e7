"""Wire format of every bus message: a JSON header naming its schema and version + raw array buffers.

Layout (all integers little-endian)::

    b"FERL" | u8 framing version (1) | 3 zero bytes | u32 header length H | H bytes UTF-8 JSON header
    | zero padding to a multiple of 8 | array buffers, each starting at a multiple of 8

The header is ``{"schema": NAME, "version": "MAJOR.MINOR", "fields": {...}, "arrays": {name:
{"dtype": "<f8", "shape": [...], "offset": BYTES_FROM_DATA_START}}}``; arrays are C-contiguous,
little-endian, never JSON lists of floats. ``schemas/<NAME>.json`` is a JSON Schema of the header
(validated here with a small built-in validator: no extra dependency). A receiver accepts any minor
version of the major it knows and rejects everything else with a :class:`CodecError` whose
``reason`` (``malformed``, ``too-large``, ``unknown-schema``, ``wrong-schema``, ``version``, ``schema``)
is what services count. Any exception while decoding is a malformed message, never the caller's.

Limits, checked before anything is allocated for the message: a frame of at most the schema's
``x-ferl.limits.max_bytes`` (and :data:`MAX_MESSAGE` before the schema is known), a header of at most
:data:`MAX_HEADER` bytes nested at most ``x-ferl.limits.max_depth`` deep, no NaN/Infinity and no
integer of more than :data:`MAX_INT_DIGITS` digits in the header, array dimensions within the
schema's ``maximum``, and no bytes after the last array but its padding. String ``pattern``s match
the whole string (``re.fullmatch``: ``$`` does not accept a final newline).
"""

from __future__ import annotations

import importlib.resources
import json
import math
import re
import struct
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from ferl.errors import FerlError

MAGIC = b"FERL"
FRAMING_VERSION = 1
_PREFIX = struct.Struct("<4sB3xI")
MAX_HEADER = 1 << 20
MAX_MESSAGE = 32 << 20
"""No frame is larger than this, whatever its schema (``x-ferl.limits.max_bytes`` is the real limit)."""
MAX_DEPTH = 32
"""Default nesting limit of a header (objects and lists), when a schema declares none."""
MAX_INT_DIGITS = 30
DTYPES = ("<f8", "<f4", "<i8", "<i4", "|u1", "|b1")
"""Array dtypes allowed on the wire."""


def _schema_dir() -> Path:
    """The message schemas: package data ``ferl_services/schemas/`` when installed (read through
    importlib.resources), the repository's top-level ``schemas/`` in the source tree."""
    root = importlib.resources.files(__name__.split(".")[0])
    for d in (root / "schemas", root / ".." / "schemas"):
        if d.is_dir():
            return Path(str(d)).resolve()
    raise FileNotFoundError(f"message schemas not found in {root}/schemas or {root}/../schemas; "
                            "reinstall ferl (they ship as package data of ferl_services)")


SCHEMA_DIR = _schema_dir()


class CodecError(FerlError, ValueError):
    """A message could not be encoded or decoded; ``reason`` is a short counter name."""

    reason = "malformed"

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class MalformedMessage(CodecError):
    reason = "malformed"


class TooLarge(CodecError):
    reason = "too-large"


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


# --- JSON Schema subset, compiled to closures -----------------------------------------------------
# Kept instead of a library, by bench/codec.py (same run, same headers): fastjsonschema 2.21 knows
# drafts 4-7 only and silently skips ``prefixItems`` (every array shape check); jsonschema 4.26 keeps
# the checks but takes 0.4-1.7 ms per header, several times the whole decode. Both search patterns
# (``$`` lets a final newline through) where names must match whole. tests/services/common/test_codec.py checks this
# validator against jsonschema on a valid message of every schema and ~1,500 invalid neighbours.
Check = Callable[[Any, str], "str | None"]
"""A compiled schema node: ``check(value, path)`` returns the first violation or None."""

_TYPES: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "null": lambda v: v is None,
}
_KNOWN = {"$schema", "$id", "$defs", "$ref", "title", "description", "x-ferl", "type", "const", "enum", "minimum",
          "maximum", "exclusiveMinimum", "pattern", "maxLength", "minItems", "maxItems", "prefixItems", "items",
          "required", "properties", "additionalProperties", "allOf", "anyOf", "if", "then", "else"}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def compile_schema(node: Mapping[str, Any], root: Mapping[str, Any] | None = None) -> Check:
    """Compile a JSON Schema (draft 2020-12 subset: the keywords in ``_KNOWN``) into a check function."""
    root = node if root is None else root
    unknown = set(node) - _KNOWN
    if unknown:
        raise ValueError(f"schema: unsupported keyword(s) {sorted(unknown)}")
    checks: list[Check] = []
    if "$ref" in node:
        ref = node["$ref"]
        if not ref.startswith("#/"):
            raise ValueError(f"schema: only local $ref supported, got {ref!r}")
        target: Any = root
        for part in ref[2:].split("/"):
            target = target[part]
        checks.append(compile_schema(target, root))
    if "type" in node:
        types = (node["type"],) if isinstance(node["type"], str) else tuple(node["type"])
        preds = tuple(_TYPES[t] for t in types)
        expected = " or ".join(types)

        def c_type(v: Any, path: str) -> str | None:
            for pred in preds:
                if pred(v):
                    return None
            return f"{path}: expected {expected}, got {type(v).__name__}"

        checks.append(c_type)
    if "const" in node:
        const = node["const"]
        checks.append(lambda v, path: None if v == const and type(v) is not bool or v is const
                      else f"{path}: expected {const!r}, got {v!r}")
    if "enum" in node:
        enum = list(node["enum"])
        checks.append(lambda v, path: None if v in enum else f"{path}: expected one of {enum}, got {v!r}")
    lo, hi, xlo = node.get("minimum"), node.get("maximum"), node.get("exclusiveMinimum")
    if lo is not None or hi is not None or xlo is not None:
        def c_range(v: Any, path: str) -> str | None:
            if not _is_number(v):
                return None
            if v != v:
                return f"{path}: NaN is not allowed"
            if lo is not None and v < lo:
                return f"{path}: {v!r} is below the minimum {lo}"
            if hi is not None and v > hi:
                return f"{path}: {v!r} is above the maximum {hi}"
            if xlo is not None and v <= xlo:
                return f"{path}: {v!r} must exceed {xlo}"
            return None

        checks.append(c_range)
    if "pattern" in node or "maxLength" in node:
        rx = re.compile(node["pattern"]) if "pattern" in node else None
        maxlen = node.get("maxLength")

        def c_str(v: Any, path: str) -> str | None:
            if not isinstance(v, str):
                return None
            if maxlen is not None and len(v) > maxlen:
                return f"{path}: longer than {maxlen} characters ({len(v)})"
            if rx is not None and not rx.fullmatch(v):
                return f"{path}: {v!r} does not match {rx.pattern!r}"
            return None

        checks.append(c_str)
    if any(k in node for k in ("minItems", "maxItems", "prefixItems", "items")):
        mn, mx = node.get("minItems"), node.get("maxItems")
        prefix = [compile_schema(n, root) for n in node.get("prefixItems", [])]
        items = compile_schema(node["items"], root) if "items" in node else None

        def c_list(v: Any, path: str) -> str | None:
            if not isinstance(v, list):
                return None
            if mn is not None and len(v) < mn:
                return f"{path}: expected at least {mn} items, got {len(v)}"
            if mx is not None and len(v) > mx:
                return f"{path}: expected at most {mx} items, got {len(v)}"
            for i, (check, item) in enumerate(zip(prefix, v)):
                err = check(item, f"{path}[{i}]")
                if err:
                    return err
            if items is not None:
                for i in range(len(prefix), len(v)):
                    err = items(v[i], f"{path}[{i}]")
                    if err:
                        return err
            return None

        checks.append(c_list)
    if any(k in node for k in ("required", "properties", "additionalProperties")):
        required = tuple(node.get("required", ()))
        props = {k: compile_schema(n, root) for k, n in node.get("properties", {}).items()}
        extra = node.get("additionalProperties", True)
        extra_check = compile_schema(extra, root) if isinstance(extra, dict) else None

        def c_obj(v: Any, path: str) -> str | None:
            if not isinstance(v, dict):
                return None
            for name in required:
                if name not in v:
                    return f"{path}: missing required {name!r}"
            for name, item in v.items():
                check = props.get(name)
                if check is not None:
                    err = check(item, f"{path}.{name}")
                elif extra is False:
                    err = f"{path}: unexpected {name!r}"
                elif extra_check is not None:
                    err = extra_check(item, f"{path}.{name}")
                else:
                    continue
                if err:
                    return err
            return None

        checks.append(c_obj)
    for sub in node.get("allOf", []):
        checks.append(compile_schema(sub, root))
    if "anyOf" in node:
        alternatives = [compile_schema(n, root) for n in node["anyOf"]]

        def c_any(v: Any, path: str) -> str | None:
            errs = [alt(v, path) for alt in alternatives]
            return None if not all(errs) else errs[0]

        checks.append(c_any)
    if "if" in node:
        cond = compile_schema(node["if"], root)
        then = compile_schema(node["then"], root) if "then" in node else None
        other = compile_schema(node["else"], root) if "else" in node else None

        def c_if(v: Any, path: str) -> str | None:
            branch = then if cond(v, path) is None else other
            return branch(v, path) if branch is not None else None

        checks.append(c_if)
    if not checks:
        return lambda v, path: None
    if len(checks) == 1:
        return checks[0]

    def c_all(v: Any, path: str) -> str | None:
        for check in checks:
            err = check(v, path)
            if err:
                return err
        return None

    return c_all


@dataclass(frozen=True)
class Schema:
    """One message schema (``schemas/<name>.json``), compiled once."""

    name: str
    version: str
    document: dict[str, Any]
    _check: Check = field(init=False, repr=False, compare=False)
    _fast: Check = field(init=False, repr=False, compare=False)
    """The checks without the array descriptors' (used once a descriptor set has passed)."""
    _passed: set = field(init=False, repr=False, compare=False, default_factory=set)

    def __post_init__(self) -> None:
        fast = dict(self.document)
        fast["properties"] = dict(fast["properties"], arrays={"type": "object"})
        object.__setattr__(self, "_check", compile_schema(self.document))
        object.__setattr__(self, "_fast", compile_schema(fast))
        object.__setattr__(self, "_passed", set())

    @property
    def major(self) -> int:
        return int(self.version.split(".")[0])

    @property
    def max_bytes(self) -> int:
        """Largest frame of this schema (``x-ferl.limits.max_bytes``)."""
        return int(self.document.get("x-ferl", {}).get("limits", {}).get("max_bytes", MAX_HEADER + 64))

    @property
    def max_depth(self) -> int:
        return int(self.document.get("x-ferl", {}).get("limits", {}).get("max_depth", MAX_DEPTH))

    def validate(self, header: Mapping[str, Any], key: str | None = None) -> None:
        """Raise SchemaViolation unless ``header`` matches. Array descriptor sets that passed once
        (same names, dtypes, shapes, offsets: every state message) are not checked again;
        ``key`` is ``repr(header["arrays"])`` when the caller has it."""
        if key is None:
            arrays = header.get("arrays") if isinstance(header, Mapping) else None
            key = repr(arrays) if isinstance(arrays, dict) else None  # exact: 7, 7.0 and "7" differ
        if key is not None and key in self._passed:
            err = self._fast(header, self.name)
        else:
            err = self._check(header, self.name)
            if err is None and key is not None and len(self._passed) < 4096:
                self._passed.add(key)
        if err:
            raise SchemaViolation(f"{self.name} message does not match its schema: {err}")


@lru_cache(maxsize=None)
def schemas(directory: str | None = None) -> dict[str, Schema]:
    """Every schema in ``directory`` (default: the repository's ``schemas/``), by name."""
    d = Path(directory) if directory else SCHEMA_DIR
    if not d.is_dir():
        raise FileNotFoundError(f"schema directory {d} not found")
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
    out = b"".join(parts)
    if len(out) > sch.max_bytes:
        raise TooLarge(f"{schema_name}: message of {len(out)} bytes exceeds the schema's limit of {sch.max_bytes}")
    return out


def _to_bytes(payload: Any) -> bytes:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if to_bytes is not None:
        return to_bytes()
    raise MalformedMessage(f"payload of type {type(payload).__name__} is not bytes")


def decode(payload: Any, expect: str | Iterable[str] | None = None) -> Message:
    """Decode and validate a message; ``expect`` restricts the accepted schema name(s).

    Raises only :class:`CodecError`: whatever else goes wrong on a hostile frame (recursion, huge
    numbers, memory) is reported as a malformed message."""
    try:
        return _decode(payload, expect)
    except CodecError:
        raise
    except Exception as exc:
        raise MalformedMessage(f"undecodable message ({type(exc).__name__}: {str(exc)[:200]})") from None


_NUMBER_CLASSES = bytes(48 if chr(c).isdigit() and c < 128 else 101 if c in b"eE" else 115 if c in b"+-" else 32
                        for c in range(256))
"""Digits -> ``0``, ``eE`` -> ``e``, ``+-`` -> ``s``, the rest -> space (for :func:`_suspect_numbers`)."""


def _suspect_numbers(raw: bytes) -> bool:
    """Whether ``raw`` has a run of more than MAX_INT_DIGITS digits or a 3-digit exponent: only then can
    a number be out of range, and only then is the header parsed with the (slow) number hooks."""
    t = raw.translate(_NUMBER_CLASSES)
    return b"0" * (MAX_INT_DIGITS + 1) in t or b"e000" in t or b"es000" in t


def _no_constant(name: str) -> Any:
    raise MalformedMessage(f"header contains {name} (not JSON)")


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise MalformedMessage(f"header contains an integer of {len(text)} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise MalformedMessage(f"header contains the number {text[:40]} (not a finite float)")
    return v


def _depth_ok(header: Any, limit: int) -> bool:
    """Whether ``header`` nests at most ``limit`` objects/lists deep (iterative: no recursion)."""
    stack = [(header, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            items = v.values()
        elif isinstance(v, list):
            items = v
        else:
            continue
        if d > limit:
            return False
        stack.extend((x, d + 1) for x in items if isinstance(x, (dict, list)))
    return True


def _decode(payload: Any, expect: str | Iterable[str] | None) -> Message:
    size = len(payload) if hasattr(payload, "__len__") else None
    if size is not None and size > MAX_MESSAGE:
        raise TooLarge(f"message of {size} bytes exceeds {MAX_MESSAGE}")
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
    raw = data[_PREFIX.size:_PREFIX.size + hlen]
    numbers = {"parse_int": _bounded_int, "parse_float": _finite_float} if _suspect_numbers(raw) else {}
    try:  # (the number hooks cost a Python call per number: only when a number could be out of range)
        header = json.loads(raw.decode(), parse_constant=_no_constant, **numbers)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MalformedMessage(f"header is not valid JSON ({exc})") from None
    except RecursionError:
        raise MalformedMessage("header nests too deep") from None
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
    if len(data) > sch.max_bytes:
        raise TooLarge(f"{name} message of {len(data)} bytes exceeds the schema's limit of {sch.max_bytes}")
    if raw.count(b"[") + raw.count(b"{") > sch.max_depth and not _depth_ok(header, sch.max_depth):
        raise MalformedMessage(f"{name} header nests deeper than {sch.max_depth}")
    descr = header.get("arrays")
    key = repr(descr) if isinstance(descr, dict) else None
    sch.validate(header, key)
    start = _PREFIX.size + hlen + _pad(_PREFIX.size + hlen)
    layout = _layout(name, key, descr)
    have = len(data) - start
    if layout.end > have:
        raise MalformedMessage(f"{name}: arrays run past the end of the message (need {layout.end} bytes, have {have})")
    if have > layout.end + _pad(layout.end) or (not layout.items and have > 0):
        raise MalformedMessage(f"{name}: {have - layout.end} bytes after the last array (at most its padding)")
    body = bytearray(data[start:start + layout.end])  # one private copy that every array views
    if layout.all_f8:  # one finiteness check over the whole body (padding is zeros)
        if not np.isfinite(np.frombuffer(body, "<f8", count=layout.end // 8)).all():
            bad = [k for k, dt, shape, off, n in layout.items
                   if not np.isfinite(np.frombuffer(body, dt, count=n, offset=off)).all()]
            if bad:  # (non-finite bytes in padding alone are harmless)
                raise MalformedMessage(f"{name}: array {bad[0]!r} contains NaN or infinite values")
    arrays: dict[str, np.ndarray] = {}
    for k, dt, shape, off, n in layout.items:
        a = np.frombuffer(body, dt, count=n, offset=off).reshape(shape)
        if not layout.all_f8 and dt.kind == "f" and not np.isfinite(a).all():
            raise MalformedMessage(f"{name}: array {k!r} contains NaN or infinite values")
        a.flags.writeable = False
        arrays[k] = a
    return Message(name, version, dict(header["fields"]), arrays)


@dataclass(frozen=True)
class _Layout:
    items: tuple[tuple[str, np.dtype, tuple[int, ...], int, int], ...]
    """(name, dtype, shape, offset, count) per array."""
    end: int
    """Bytes of the body the arrays need."""
    all_f8: bool


_LAYOUTS: dict[tuple[str, str], _Layout] = {}


def _layout(name: str, key: str | None, descr: dict[str, Any]) -> _Layout:
    """The (validated) array layout of a descriptor set, computed once per distinct set."""
    cached = _LAYOUTS.get((name, key)) if key is not None else None
    if cached is not None:
        return cached
    items, end = [], 0
    for k, d in descr.items():
        if d["dtype"] not in DTYPES:
            raise MalformedMessage(f"{name}: array {k!r} has dtype {d['dtype']!r} (allowed: {DTYPES})")
        dt, shape, off = np.dtype(d["dtype"]), tuple(int(x) for x in d["shape"]), int(d["offset"])
        if any(x < 0 for x in shape) or off < 0:
            raise MalformedMessage(f"{name}: array {k!r} has a negative shape or offset")
        n = math.prod(shape)
        items.append((k, dt, shape, off, n))
        end = max(end, off + n * dt.itemsize)
    layout = _Layout(tuple(items), end, all(dt.str == "<f8" for _, dt, _, _, _ in items) and end % 8 == 0)
    if key is not None and len(_LAYOUTS) < 4096:
        _LAYOUTS[(name, key)] = layout
    return layout
