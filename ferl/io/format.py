"""The project's on-disk format for feature traces and trajectories (no pickle, no torch).

A file is a NumPy ``.npz`` (a zip) holding ``states`` (n, 97) float64, optional ``timestamps``
(n,) and ``meta``: UTF-8 JSON with ``format`` (``ferl.trace`` / ``ferl.trajectory``),
``schema_version`` ("MAJOR.MINOR"), feature name, relative values, object labels, units, order and
provenance. Readers accept any minor version of the same major. Writes are durable: temporary
file, fsync, atomic rename, fsync of the directory.

Reading trusts nothing in the file: every array header is checked against the size of its zip
member (and :data:`MAX_ARRAY_BYTES`) before anything is allocated, ``meta`` must be a JSON object
of at most :data:`MAX_META_BYTES`, and every problem (also a wrongly typed field) is a
:class:`BadFile` naming the file.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ferl.errors import FerlError
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.fileio import write_atomic
from ferl.trajectory import Trajectory

SCHEMA_VERSION = "1.0"
TRACE_FORMAT = "ferl.trace"
TRAJECTORY_FORMAT = "ferl.trajectory"
UNITS = {"angles": "rad", "positions": "m", "timestamps": "s"}
MAX_ARRAY_BYTES = 1 << 30
"""Largest array a trace or trajectory file may hold."""
MAX_META_BYTES = 1 << 20


class BadFile(FerlError, ValueError):
    """A trace or trajectory file is truncated, of another version, or malformed."""


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


def _meta_array(meta: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)


def save_trace(path: str | Path, trace: FeatureTrace, object_labels: tuple[str, str] = ("human", "laptop")) -> Path:
    """Write one trace durably; returns the path."""
    path = Path(path)
    meta = {
        "format": TRACE_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "name": trace.name,
        "feature": trace.feature,
        "v0": trace.v0,
        "vn": trace.vn,
        "order": "high_to_low",
        "object_labels": list(object_labels),
        "units": UNITS,
        "provenance": trace.provenance,
    }
    arrays = {"states": trace.states, "meta": _meta_array(meta)}
    if trace.timestamps is not None:
        arrays["timestamps"] = trace.timestamps
    _write_npz(path, arrays)
    return path


def save_trajectory(path: str | Path, traj: Trajectory, object_labels: tuple[str, str] = ("human", "laptop")) -> Path:
    path = Path(path)
    meta = {
        "format": TRAJECTORY_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "name": traj.name,
        "object_labels": list(object_labels),
        "units": UNITS,
        "provenance": traj.provenance,
    }
    arrays = {"states": traj.states, "meta": _meta_array(meta)}
    if traj.timestamps is not None:
        arrays["timestamps"] = traj.timestamps
    _write_npz(path, arrays)
    return path


def _check_members(path: Path) -> None:
    """Every ``.npy`` member's declared shape fits in the member and in MAX_ARRAY_BYTES."""
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) \
                    else np.lib.format.read_array_header_2_0
                shape, _, dtype = read_header(fh, max_header_size=10_000)
            need = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if need > min(info.file_size, MAX_ARRAY_BYTES):
                raise BadFile(f"{path}: member {info.filename!r} declares {shape} {dtype} ({need} bytes) "
                              f"but holds {info.file_size} bytes")


def _read(path: Path, expected: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    try:
        _check_members(path)
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise BadFile(f"{path}: no such file") from None
    except BadFile:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, TypeError, MemoryError) as exc:
        raise BadFile(f"{path}: truncated or not a ferl file ({type(exc).__name__}: {exc})") from None
    if "meta" not in arrays or "states" not in arrays:
        raise BadFile(f"{path}: missing 'meta' or 'states' (not a ferl file)")
    raw = arrays.pop("meta")
    if raw.nbytes > MAX_META_BYTES:
        raise BadFile(f"{path}: meta of {raw.nbytes} bytes (at most {MAX_META_BYTES})")
    try:
        meta = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise BadFile(f"{path}: meta is not valid JSON ({type(exc).__name__}: {str(exc)[:200]})") from None
    if not isinstance(meta, dict):
        raise BadFile(f"{path}: meta must be a JSON object, got {type(meta).__name__}")
    if meta.get("format") != expected:
        raise BadFile(f"{path}: format is {meta.get('format')!r}, expected {expected!r}")
    version = str(meta.get("schema_version", ""))
    if version.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
        raise BadFile(f"{path}: schema_version {version!r} is not supported (this reader: {SCHEMA_VERSION})")
    states = arrays["states"]
    if states.ndim != 2 or states.shape[1] != 97 or states.dtype.kind != "f":
        raise BadFile(f"{path}: states must be float (n, 97), got {states.dtype} {states.shape}")
    if not np.all(np.isfinite(states)):
        raise BadFile(f"{path}: states contains NaN or infinite values")
    return meta, arrays


def _object(path: Path, meta: dict[str, Any], name: str) -> dict[str, Any]:
    value = meta.get(name, {})
    if not isinstance(value, dict):
        raise BadFile(f"{path}: meta.{name} must be an object, got {type(value).__name__}")
    return value


def load_trace(path: str | Path) -> FeatureTrace:
    path = Path(path)
    meta, arrays = _read(path, TRACE_FORMAT)
    if meta.get("order") != "high_to_low":
        raise BadFile(f"{path}: order {meta.get('order')!r} is not 'high_to_low'")
    for name in ("feature", "name"):
        if not isinstance(meta.get(name, ""), str):
            raise BadFile(f"{path}: meta.{name} must be a string, got {type(meta[name]).__name__}")
    try:
        return FeatureTrace(
            states=arrays["states"],
            v0=meta.get("v0", 1.0),
            vn=meta.get("vn", 0.0),
            feature=meta.get("feature", ""),
            name=meta.get("name", path.stem),
            timestamps=arrays.get("timestamps"),
            provenance=dict(_object(path, meta, "provenance"), file=str(path)),
        )
    except (InvalidTrace, TypeError, ValueError) as exc:
        raise BadFile(f"{path}: {exc}") from None


def load_trajectory(path: str | Path) -> Trajectory:
    path = Path(path)
    meta, arrays = _read(path, TRAJECTORY_FORMAT)
    try:
        return Trajectory(
            states=arrays["states"],
            timestamps=arrays.get("timestamps"),
            name=meta.get("name", path.stem),
            provenance=dict(_object(path, meta, "provenance"), file=str(path)),
        )
    except (TypeError, ValueError) as exc:
        raise BadFile(f"{path}: {exc}") from None


def _files(path: Path, fmt: str) -> list[Path]:
    if path.is_dir():
        files = []
        for p in sorted(path.glob("*.npz")):
            try:
                with np.load(p, allow_pickle=False) as z:
                    ok = "meta" in z.files and json.loads(z["meta"].tobytes().decode()).get("format") == fmt
            except Exception:
                ok = True  # let the loader report what is wrong with it
            if ok:
                files.append(p)
        return files
    return [path]


def load_traces(path: str | Path, feature: str | None = None) -> list[FeatureTrace]:
    """Traces from a file or a directory of trace files (sorted by name); optionally one feature only."""
    path = Path(path)
    if not path.exists():
        raise BadFile(f"{path}: no such file or directory")
    traces = [load_trace(p) for p in _files(path, TRACE_FORMAT)]
    if feature is not None:
        traces = [t for t in traces if not t.feature or t.feature == feature]
    return traces


def load_trajectories(path: str | Path) -> list[Trajectory]:
    path = Path(path)
    if not path.exists():
        raise BadFile(f"{path}: no such file or directory")
    return [load_trajectory(p) for p in _files(path, TRAJECTORY_FORMAT)]
