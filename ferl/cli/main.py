"""The ``ferl`` command.

Each built-in area is a module ``ferl/cli/<name>.py`` with a ``register(subparsers)`` function
(listed in ``COMMANDS`` with its one-line summary). Commands of other installed packages are
registered through the ``ferl.commands`` entry points: the live system's ``up``, ``serve`` and
``session`` come from ``ferl_services`` (``services/cli.py``), so this library never imports the
transport layer. ``ferl CMD ...`` imports only the module of CMD; ``ferl --help`` imports none of
them (it lists the summaries: a plugin's register function carries its own as ``.help``), so it
answers without loading torch.

Exit codes: 0 done, 1 ``ferl CMD: error: ...`` (a :class:`~ferl.errors.FerlError`, bad input or a
missing file), 2 a usage error (argparse).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import sys
from importlib.metadata import EntryPoint, PackageNotFoundError, entry_points, version
from typing import Callable

from ferl.errors import FerlError

COMMANDS = {
    "dataset": ("ferl.cli.dataset", "import the published FERL dataset"),
    "experiment": ("ferl.cli.experiment", "run a paper experiment (features, offline, online, ...)"),
    "feature": ("ferl.cli.feature", "learn a feature from feature traces; evaluate a learned feature"),
    "plan": ("ferl.cli.plan", "plan a trajectory from --start to --goal under a reward"),
    "reward": ("ferl.cli.reward", "learn rewards from demonstrations and evaluate them"),
}
"""Built-in commands -> (the module whose ``register`` adds them, the summary ``ferl --help`` shows)."""

EXIT_USAGE = 2
"""Exit status of a usage error (argparse's)."""
EXIT_ERROR = 1
"""Exit status of a runtime error (bad input file, failed run)."""

Register = Callable[[argparse._SubParsersAction], None]


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help unless the default is None/False or already named."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "default" in text or default is None or default is False or default in ([], ()) or default == argparse.SUPPRESS \
                or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help shows defaults; sub-parsers inherit the class (argparse does)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)


def package_version() -> str:
    try:
        return version("ferl")
    except PackageNotFoundError:  # a checkout on PYTHONPATH that was never installed
        return "unknown (not installed)"


@functools.cache
def plugin_commands() -> dict[str, EntryPoint]:
    """Commands that installed packages add (entry point group ``ferl.commands``), by name."""
    return {ep.name: ep for ep in entry_points(group="ferl.commands") if ep.name not in COMMANDS}


def _load_plugin(name: str, plugins: dict[str, EntryPoint]) -> Register | None:
    try:
        return plugins[name].load()
    except ImportError as exc:  # e.g. `ferl up` without the live extra installed
        missing = getattr(exc, "name", None) or exc
        print(f"ferl {name}: unavailable, {missing} is not installed (pip install 'ferl[live]')",
              file=sys.stderr)
        return None


def _register(name: str, plugins: dict[str, EntryPoint]) -> Register | None:
    if name in COMMANDS:
        return importlib.import_module(COMMANDS[name][0]).register
    return _load_plugin(name, plugins)


def _top_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    parser = Parser(prog="ferl", description="Feature Expansive Reward Learning on a JACO2 arm")
    parser.add_argument("--version", action="version", version=f"ferl {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser, sub


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser (every command's module imported), or only ``only``'s when it is a command."""
    parser, sub = _top_parser()
    plugins = plugin_commands()
    names = sorted([*COMMANDS, *plugins])
    for name in [only] if only in names else names:
        register = _register(name, plugins)
        if register is not None:
            register(sub)
    return parser


def summary_parser() -> argparse.ArgumentParser:
    """The parser of ``ferl --help``: every command with its summary, no command module imported."""
    parser, sub = _top_parser()
    plugins = plugin_commands()
    for name in sorted([*COMMANDS, *plugins]):
        if name in COMMANDS:
            sub.add_parser(name, help=COMMANDS[name][1])
            continue
        register = _load_plugin(name, plugins)
        if register is not None:
            sub.add_parser(name, help=getattr(register, "help", None) or f"(from {plugins[name].value})")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    names = {*COMMANDS, *plugin_commands()}
    parser = build_parser(argv[0]) if argv and argv[0] in names else summary_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except (FerlError, ValueError, KeyError, FileNotFoundError) as exc:  # usage errors: 2, by argparse
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"ferl {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
