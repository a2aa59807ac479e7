"""Files written durably and read defensively: the atomic writer and the safetensors header check.

:func:`write_atomic` is the one way ferl (and its services) replace a file: the bytes go to a
temporary file in the same folder, which is fsynced, renamed over the target (atomic on POSIX)
and followed by an fsync of the folder, so after a crash the target is either the old or the new
file, never a mix, and the rename itself survives a power loss.

:func:`safetensors_metadata` checks the header of a versioned ferl safetensors file (learned
features, rewards) before any tensor is read.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_atomic(path: str | Path, data: bytes, mode: int | None = None) -> Path:
    """Replace ``path`` by ``data`` durably (temp file, fsync, rename, fsync of the folder).

    ``mode``: permission bits of the new file (default: the temporary file's 0o600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def fsync_dir(folder: str | Path) -> None:
    """Make the entries of ``folder`` (a rename into it) durable."""
    dfd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def safetensors_metadata(data: bytes, path: Path, fmt: str, version: str, what: str,
                         error: type[Exception]) -> dict[str, Any]:
    """The ``__metadata__`` of the safetensors file ``data`` read from ``path``, checked to be of
    format ``fmt`` and the major version of ``version``; else raises ``error`` naming the file and
    the problem (``what``: the kind of file, e.g. ``"reward file"``)."""
    if len(data) < 8:
        raise error(f"{path}: truncated or not a {what} ({len(data)} bytes)")
    n = int.from_bytes(data[:8], "little")
    if n > len(data) - 8:
        raise error(f"{path}: truncated or not a {what} (header of {n} bytes, file of {len(data)})")
    try:
        header = json.loads(data[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise error(f"{path}: not a {what} (no safetensors header)") from None
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise error(f"{path}: format is {got!r}, expected {fmt!r} (not a {what})")
    found = str(meta.get("schema_version", ""))
    if found.split(".")[0] != version.split(".")[0]:
        raise error(f"{path}: schema_version {found!r} is not supported (this reader: {version})")
    return meta
