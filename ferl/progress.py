"""Progress lines of long runs (experiments, reward learning) on stderr."""

from __future__ import annotations

import sys
import time
from typing import Callable

Progress = Callable[[str], None]
"""Receives one human-readable line per step."""


def progress_printer(name: str | None = None) -> Progress:
    """A :data:`Progress` printing ``[name  seconds since this call s] line`` (``name`` None: the
    bare line) to stderr."""
    t0 = time.perf_counter()

    def progress(line: str) -> None:
        text = line if name is None else f"[{name} {time.perf_counter() - t0:7.1f} s] {line}"
        print(text, file=sys.stderr, flush=True)

    return progress
