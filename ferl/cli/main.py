"""The ``ferl`` command. Each module ``ferl/cli/<area>.py`` adds its subcommands via ``register``.

A module is named after the command it registers, so ``ferl serve ...`` imports only
``ferl.cli.serve`` (start-up stays fast); ``ferl --help`` imports them all.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import ferl.cli


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ferl", description="Feature Expansive Reward Learning on a JACO2 arm")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    names = sorted(m.name for m in pkgutil.iter_modules(ferl.cli.__path__) if m.name != "main")
    for name in [only] if only in names else names:
        importlib.import_module(f"ferl.cli.{name}").register(sub)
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
    except (ValueError, KeyError, FileNotFoundError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"ferl {args.command}: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
