"""The ``ferl`` command.

Each built-in area is a module ``ferl/cli/<name>.py`` with a ``register(subparsers)`` function
(listed in ``COMMANDS``). Commands of other installed packages are registered through the
``ferl.commands`` entry points: the live system's ``up`` and ``serve`` come from ``ferl_services``
(``services/cli.py``), so this library never imports the transport layer. ``ferl CMD ...`` imports
only the module of CMD, which keeps start-up fast; ``ferl --help`` imports them all.

Exit codes: 0 done, 1 ``ferl CMD: error: ...`` (a :class:`~ferl.errors.FerlError`, bad input or a
missing file), 2 a usage error (argparse).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import EntryPoint, entry_points
from typing import Callable

from ferl.errors import FerlError

COMMANDS = {
    "dataset": "ferl.cli.dataset",
    "experiment": "ferl.cli.experiment",
    "feature": "ferl.cli.feature",
    "plan": "ferl.cli.plan",
    "reward": "ferl.cli.reward",
}
"""Built-in commands -> the module whose ``register`` adds them."""

Register = Callable[[argparse._SubParsersAction], None]


def plugin_commands() -> dict[str, EntryPoint]:
    """Commands that installed packages add (entry point group ``ferl.commands``), by name."""
    return {ep.name: ep for ep in entry_points(group="ferl.commands") if ep.name not in COMMANDS}


def _register(name: str, plugins: dict[str, EntryPoint]) -> Register | None:
    if name in COMMANDS:
        return importlib.import_module(COMMANDS[name]).register
    try:
        return plugins[name].load()
    except ImportError as exc:  # e.g. `ferl up` without the live extra installed
        missing = getattr(exc, "name", None) or exc
        print(f"ferl {name}: unavailable, {missing} is not installed (pip install 'ferl[live]')",
              file=sys.stderr)
        return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ferl", description="Feature Expansive Reward Learning on a JACO2 arm")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    plugins = plugin_commands()
    names = sorted([*COMMANDS, *plugins])
    for name in [only] if only in names else names:
        register = _register(name, plugins)
        if register is not None:
            register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (FerlError, ValueError, KeyError, FileNotFoundError) as exc:  # usage errors: 2, by argparse
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"ferl {args.command}: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
