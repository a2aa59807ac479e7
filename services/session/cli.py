"""``ferl session ls|info|play|export|view|recover``, in the style of ``ros2 bag`` and the ``mcap`` CLI.

:func:`register` adds the ``session`` command to an argparse subparsers object (``ferl``'s plugin
hook); ``python -m services.session ...`` runs it alone. A missing, cut, foreign or damaged
recording is one line on stderr naming the file and the problem, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..common import recording as R
from .reader import RecordingError, open_session

EXIT_BAD_INPUT = 2


def _dir(args: argparse.Namespace) -> Path:
    return Path(args.recordings) / args.name


def _open(args: argparse.Namespace, **kw):
    return open_session(_dir(args), recordings=args.recordings, **kw)


def _ls(args: argparse.Namespace) -> int:
    from .summary import format_ls, list_sessions

    print(format_ls(list_sessions(Path(args.recordings))))
    return 0


def _info(args: argparse.Namespace) -> int:
    from .summary import channel_infos, format_info

    rec = _open(args, allow_cut=True)
    if not rec.complete and rec.recording is None:
        _open(args)  # a cut file: the one-line error that says so and how to recover it
    print(format_info(rec, channel_infos(rec, check=not args.no_check)))
    return 0


def _recover(args: argparse.Namespace) -> int:
    from .reader import recover

    rec = _open(args, allow_cut=True)
    cut_files = [f.path for f in rec.files if not f.complete]
    if not cut_files:
        raise RecordingError("complete", f"{_dir(args)}: nothing to recover: every file is complete")
    for path in cut_files:
        cut, n = recover(path)
        print(f"recovered {n} messages into {path} (the cut original is kept as {cut})")
    return 0


def _export(args: argparse.Namespace) -> int:
    from .export import export

    rows = export(_open(args), Path(args.out), args.format)
    for name, n in rows.items():
        if n:
            print(f"{Path(args.out) / f'{name}.{args.format}'}: {n} rows")
    return 0


def _view(args: argparse.Namespace) -> int:
    from .view import view

    return view(_open(args), dry_run=args.dry_run)


def _play(args: argparse.Namespace) -> int:
    from ..common.bus import Bus, BusConfig, BusError
    from ..common.keys import BadName, check_name
    from ..common.service import write_session_config
    from .play import DEFAULT_KEYS, PlayConfig, play, recorded_session, selected

    try:
        config = PlayConfig(keys=tuple(args.keys or DEFAULT_KEYS), rate=args.rate, switch_gap=args.switch_gap,
                            window=args.window)
        new = check_name("--as", args.as_ or f"{args.name}-replay-{time.strftime('%H%M%S')}")
        bus_config = BusConfig(mode=args.mode, listen=tuple(args.listen), connect=tuple(args.connect))
    except (ValueError, BadName, BusError) as exc:
        print(f"ferl session play: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    rec = _open(args)
    if new == recorded_session(rec):
        print(f"ferl session play: error: --as: the replay needs a new session name, not {new!r}", file=sys.stderr)
        return EXIT_BAD_INPUT
    topics = selected(rec, config.keys)
    if not topics:
        print(f"ferl session play: error: --keys: nothing recorded matches {list(config.keys)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    with Bus(bus_config, new, "session-play") as bus:
        for service in args.wait_for:
            if not bus.wait_for(service, args.wait_timeout):
                print(f"ferl session play: error: --wait-for: {service!r} did not appear in session {new!r} "
                      f"within {args.wait_timeout:g} s", file=sys.stderr)
                return 1
        write_session_config(Path(args.recordings) / new, "session-play", {
            "source": args.name, "source_path": str(_dir(args)), "keys": list(config.keys), "rate": config.rate,
            "switch_gap": config.switch_gap, "window": config.window, "topics": topics})
        print(f"playing {args.name} as {new}: {', '.join(topics)} at rate {config.rate:g}", file=sys.stderr)
        t = time.perf_counter()
        counts = play(rec, bus, config)
    print(f"played {sum(counts.values())} messages into session {new} in {time.perf_counter() - t:.1f} s: "
          + ", ".join(f"{k} {n}" for k, n in sorted(counts.items())))
    return 0


def build(p: argparse.ArgumentParser) -> None:
    """The ``session`` command's subcommands on parser ``p``."""
    sub = p.add_subparsers(dest="session_command", required=True, metavar="{ls,info,play,export,view,recover}")

    def cmd(name: str, help: str, func) -> argparse.ArgumentParser:
        q = sub.add_parser(name, help=help, description=help)
        q.add_argument("--recordings", default="recordings", metavar="DIR", help="root folder of session recordings")
        q.set_defaults(session_func=func)
        return q

    cmd("ls", "list sessions: start, duration, scenario, traces per feature, models, size", _ls)
    q = cmd("info", "channels with message counts, rates, gaps, messages a receiver would reject; duration, "
                    "schema versions, services' configs", _info)
    q.add_argument("name", help="session name (folder under --recordings)")
    q.add_argument("--no-check", action="store_true",
                   help="do not validate every message (about 3x faster on long sessions; 'invalid' then counts "
                        "only messages that do not parse)")
    q = cmd("play", "republish a recording onto a live bus under a new session name, paced in time", _play)
    q.add_argument("name")
    q.add_argument("--as", dest="as_", default="", metavar="NEW", help="session name to play into (default NAME-replay-HHMMSS)")
    q.add_argument("--rate", type=float, default=1.0, help="speed factor over the recorded timing (0: as fast as possible)")
    q.add_argument("--window", type=float, default=2.0, metavar="S",
                   help="seconds of stream held to replay in publish-time order (the largest receive lag undone)")
    q.add_argument("--switch-gap", type=float, default=0.1, metavar="S",
                   help="seconds of quiet before a message on another key than the previous one, so that "
                        "receivers see keys in order (zenoh runs each subscription on its own thread)")
    q.add_argument("--keys", action="append", default=[], metavar="PATTERN",
                   help="key expression relative to ferl/<session>/ to play (repeatable; default: "
                        "sim/state, sim/interaction, capture/cmd, feature/*/cmd, reward/cmd)")
    q.add_argument("--mode", default="peer", choices=("peer", "client"))
    q.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    q.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    q.add_argument("--wait-for", action="append", default=[], metavar="SERVICE",
                   help="wait until SERVICE is alive in the new session before playing (repeatable)")
    q.add_argument("--wait-timeout", type=float, default=30.0, metavar="S")
    q = cmd("export", "write the state stream, traces and events as tables (parquet or csv)", _export)
    q.add_argument("name")
    q.add_argument("--format", default="parquet", choices=("parquet", "csv"))
    q.add_argument("--out", required=True, metavar="DIR")
    q = cmd("view", "open the session's Rerun files and its MCAP data in the Rerun viewer", _view)
    q.add_argument("name")
    q.add_argument("--dry-run", action="store_true", help="write the states file and print the viewer command only")
    q = cmd("recover", "rewrite a cut session.mcap (recorder killed, disk full) with everything before the cut", _recover)
    q.add_argument("name")


def register(sub: "argparse._SubParsersAction") -> None:
    """Add ``session`` to ``ferl``'s subcommands (sets ``func``)."""
    p = sub.add_parser("session", help="list, inspect, replay and export recorded sessions",
                       description=__doc__.split("\n\n")[0])
    build(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run a parsed ``session`` command; bad recordings exit 2 with one line."""
    try:
        return int(args.session_func(args) or 0)
    except (RecordingError, R.FrameMismatch) as exc:
        print(f"ferl session {args.session_command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ferl session", description=__doc__.split("\n\n")[0])
    build(p)
    return run(p.parse_args(argv))
