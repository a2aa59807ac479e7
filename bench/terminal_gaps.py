"""The longest silence of a command's terminal output: runs it piped, stamps every line, reports gaps.

    python bench/terminal_gaps.py -- ferl up --quick

Prints each line with the seconds since the start, then the number of lines, the longest gap
between two lines (and the line that ended it) and every gap over ``--limit`` seconds.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--limit", type=float, default=2.0, help="report gaps longer than this (s)")
    p.add_argument("command", nargs=argparse.REMAINDER, help="the command (after --)")
    args = p.parse_args(argv)
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        p.error("command: expected a command after --")
    t0 = last = time.perf_counter()
    gaps: list[tuple[float, float, str]] = []
    n = 0
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1) as proc:
        for line in proc.stdout:
            now = time.perf_counter()
            gaps.append((now - last, now - t0, line.rstrip()))
            last, n = now, n + 1
            print(f"{now - t0:7.1f} s | {line.rstrip()}", flush=True)
    end = time.perf_counter()
    gaps.append((end - last, end - t0, "(exit)"))
    worst = max(gaps)
    print(f"\n{n} lines in {end - t0:.1f} s, exit {proc.returncode}; longest silence {worst[0]:.1f} s "
          f"(ended at {worst[1]:.1f} s by: {worst[2][:100]})")
    for gap, at, line in gaps:
        if gap > args.limit:
            print(f"  {gap:5.1f} s silent before {at:7.1f} s: {line[:100]}")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
