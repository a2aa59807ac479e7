"""``ferl experiment <name>``: runs one of the paper's experiments.

Extension pattern: every module ``ferl/experiments/<name>.py`` that defines

    def register_experiment(sub: argparse._SubParsersAction) -> None:
        p = sub.add_parser("<name>", help="...")
        p.add_argument(...)
        p.set_defaults(func=_cli)   # _cli(args) -> exit code

joins ``ferl experiment`` automatically (no edit here). Like ``ferl/cli/main.py``, when the command
line names an experiment only that module is imported, so one experiment's imports never slow
down or break another; ``ferl experiment --help`` imports them all. A module that fails to import
still gets a sub-command, which reports the import error when run.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import ferl.experiments
from ferl.cli.main import COMMANDS


def experiment_modules() -> list[str]:
    """Names of the modules under ``ferl/experiments`` (without importing them)."""
    return sorted(m.name for m in pkgutil.iter_modules(ferl.experiments.__path__) if not m.name.startswith("_"))


def _failed(name: str, exc: BaseException):
    def func(args: argparse.Namespace) -> int:
        raise ValueError(f"experiment {name!r} could not be imported: {type(exc).__name__}: {exc}")

    return func


def _requested(argv: list[str]) -> str | None:
    """The experiment named on the command line (``ferl experiment NAME ...``), if any."""
    try:
        i = argv.index("experiment")
    except ValueError:
        return None
    rest = [a for a in argv[i + 1:] if not a.startswith("-")]
    return rest[0] if rest else None


def register(sub: argparse._SubParsersAction, argv: list[str] | None = None) -> None:
    p = sub.add_parser("experiment", help=COMMANDS["experiment"][1],
                       description=__doc__.split("\n\n")[0])
    esub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    names = experiment_modules()
    wanted = _requested(sys.argv[1:] if argv is None else argv)
    for name in [wanted] if wanted in names else names:
        try:
            module = importlib.import_module(f"ferl.experiments.{name}")
        except Exception as exc:  # report it when this experiment is run, keep the others usable
            q = esub.add_parser(name, help=f"(import failed: {type(exc).__name__})")
            q.set_defaults(func=_failed(name, exc))
            continue
        hook = getattr(module, "register_experiment", None)
        if callable(hook):
            hook(esub)
