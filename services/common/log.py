"""Structured log lines: one JSON object per line with ``ts``, ``level``, ``service``, ``session``, ``event``.

Lines go to stderr and, when a file is given, are appended to it (flushed per line; fsync on close
and on ``durable=True`` events), e.g. ``recordings/<session>/logs/capture.jsonl``.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

LEVELS = ("debug", "info", "warning", "error")


def _default(value: Any) -> Any:
    item = getattr(value, "item", None)
    if callable(item):
        try:
            return item()
        except (ValueError, TypeError):
            pass
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return tolist()
    return str(value)


class Logger:
    """Writes structured events of one service instance."""

    def __init__(self, service: str, session: str, instance: str = "", *, stream: IO[str] | None = sys.stderr,
                 path: str | Path | None = None, level: str = "info"):
        if level not in LEVELS:
            raise ValueError(f"log level: expected one of {LEVELS}, got {level!r}")
        self.service, self.session, self.instance = service, session, instance
        self.stream = stream
        self.min_level = LEVELS.index(level)
        self._lock = threading.Lock()
        self._file: IO[str] | None = None
        self.path: Path | None = None
        self.file_errors = 0
        """Lines that could not be written to the file (disk full); they went to the stream."""
        if path is not None:
            self.open_file(path)

    def open_file(self, path: str | Path) -> None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        with self._lock:
            self._file = open(p, "a", encoding="utf-8")
            self.path = p

    def line(self, event: str, level: str = "info", **fields: Any) -> str:
        record = {"ts": round(time.time(), 6), "level": level, "service": self.service, "session": self.session,
                  "instance": self.instance, "event": event}
        for k, v in fields.items():
            record[k if k not in record else f"field_{k}"] = v
        return json.dumps(record, default=_default, separators=(",", ":"))

    def event(self, event: str, level: str = "info", *, durable: bool = False, **fields: Any) -> None:
        """Log ``event`` with ``fields``; ``durable`` fsyncs the file (gaps, stored traces)."""
        if level not in LEVELS:
            level = "info"
        if LEVELS.index(level) < self.min_level:
            return
        text = self.line(event, level, **fields)
        with self._lock:
            if self.stream is not None:
                try:
                    self.stream.write(text + "\n")
                    self.stream.flush()
                except (ValueError, OSError):
                    pass
            if self._file is not None:
                try:
                    self._file.write(text + "\n")
                    self._file.flush()
                    if durable:
                        os.fsync(self._file.fileno())
                except OSError:  # a full disk: the line still went to stderr
                    self.file_errors += 1

    def info(self, event: str, **fields: Any) -> None:
        self.event(event, "info", **fields)

    def warning(self, event: str, **fields: Any) -> None:
        self.event(event, "warning", **fields)

    def error(self, event: str, **fields: Any) -> None:
        self.event(event, "error", **fields)

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                try:
                    self._file.flush()
                    os.fsync(self._file.fileno())
                except OSError:
                    self.file_errors += 1
                try:
                    self._file.close()
                except OSError:
                    pass
                self._file = None


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """The events of a log file (a torn last line, from a killed writer, is skipped)."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
