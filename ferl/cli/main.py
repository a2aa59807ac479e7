"""The ``ferl`` command. Each module ``ferl/cli/<area>.py`` adds its subcommands via ``register``."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import ferl.cli


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ferl", description="Feature Expansive Reward Learning on a JACO2 arm")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(ferl.cli.__path__), key=lambda m: m.name):
        if info.name == "main":
            continue
        module = importlib.import_module(f"ferl.cli.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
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
