"""ferl/progress.py: the progress printer and the Ticker that never stays silent."""

from __future__ import annotations

import io
import time

from ferl.progress import Ticker


def test_ticker_repeats_the_running_step_while_it_runs_and_stops_on_exit():
    out = io.StringIO()
    with Ticker("job", interval=0.3, stream=out) as progress:
        progress("taught laptop 1/3: trace 0001, 3.6 s", "teaching laptop 2/3")
        time.sleep(1.0)
        progress("done")
    text = out.getvalue()
    lines = text.splitlines()
    assert lines[0].startswith("[job") and lines[0].endswith("taught laptop 1/3: trace 0001, 3.6 s")
    ticks = [line for line in lines if "... teaching laptop 2/3" in line]
    assert 1 <= len(ticks) <= 5  # about every 0.3 s for 1 s (fewer on a loaded machine), plain lines
    assert lines[-1].endswith("done")
    n = len(text)
    time.sleep(0.5)
    assert len(out.getvalue()) == n  # silent after the with block


def test_without_a_status_the_tick_names_the_head_of_the_line():
    out = io.StringIO()
    with Ticker("job", interval=0.2, stream=out) as progress:
        progress("session s1: the robot knows coffee; zenoh on tcp/127.0.0.1:1")
        time.sleep(0.5)
    assert "... session s1 (" in out.getvalue()


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_on_a_terminal_ticks_rewrite_one_line_in_place():
    out = _Terminal()
    with Ticker("job", interval=0.2, stream=out) as progress:
        progress("step", "working")
        time.sleep(1.2)
        progress("next")
    text = out.getvalue()
    assert "\r\x1b[2K" in text and text.count("\n") == 2  # two real lines; the ticks overwrote each other
