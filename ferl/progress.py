"""Progress lines of long runs (experiments, reward learning, evaluation) on stderr.

:func:`progress_printer` prints one line per step. :class:`Ticker` is a :data:`Progress` that also
never stays silent: while a step runs longer than ``interval`` seconds it repeats the step with the
time spent on it (every ``interval`` s when piped; one line rewritten in place on a terminal).
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Callable, TextIO

Progress = Callable[[str], None]
"""Receives one human-readable line per step."""

TICK_S = 1.5
"""The longest silence of a :class:`Ticker` (s): under the 2 s a person waits before wondering."""


def progress_printer(name: str | None = None) -> Progress:
    """A :data:`Progress` printing ``[name  seconds since this call s] line`` (``name`` None: the
    bare line) to stderr."""
    t0 = time.perf_counter()

    def progress(line: str) -> None:
        text = line if name is None else f"[{name} {time.perf_counter() - t0:7.1f} s] {line}"
        print(text, file=sys.stderr, flush=True)

    return progress


def _short(line: str, width: int = 60) -> str:
    """The head of ``line`` up to its first ':' or ';' (at most ``width`` characters)."""
    for sep in (";", ":"):
        head = line.split(sep, 1)[0]
        if len(head) < len(line):
            line = head
    return line if len(line) <= width else line[: width - 3] + "..."


class Ticker:
    """A :data:`Progress` (and context manager) that reports the running step at least every ``interval`` s.

    ``with Ticker("reward eval") as progress: progress("planning under the reward"); ...``; a
    caller that announces a result and starts a step names the step: ``progress("taught 1/3", "teaching 2/3")``.
    """

    def __init__(self, name: str, interval: float = TICK_S, stream: TextIO | None = None) -> None:
        self.name = name
        self.interval = float(interval)
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.perf_counter()
        self._step = ""
        self._step_t = self._t0
        self._last_print = self._t0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._open_line = False

    def _write(self, text: str, *, transient: bool) -> None:
        if self.tty:
            self.stream.write(("\r\x1b[2K" if self._open_line else "") + text + ("" if transient else "\n"))
            self._open_line = transient
        elif not transient or text:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._last_print = time.perf_counter()

    def _prefix(self) -> str:
        return f"[{self.name} {time.perf_counter() - self._t0:6.1f} s]"

    def __call__(self, line: str, status: str | None = None) -> None:
        """Print ``line``; until the next call, repeat ``status`` (default: ``line``) with its time."""
        with self._lock:
            self._step = status or _short(line)
            self._step_t = time.perf_counter()
            self._write(f"{self._prefix()} {line}", transient=False)

    def _tick(self) -> None:
        while not self._stop.wait(0.25):
            with self._lock:
                now = time.perf_counter()
                if self._step and now - self._last_print >= (0.5 if self.tty else self.interval):
                    self._write(f"{self._prefix()}   ... {self._step} ({now - self._step_t:.0f} s)", transient=True)

    def __enter__(self) -> "Ticker":
        self._thread = threading.Thread(target=self._tick, name=f"ticker {self.name}", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            if self._open_line:
                self.stream.write("\n")
                self.stream.flush()
                self._open_line = False
