"""``ferl serve <name> [args]``: run one of the bus services (``services/<name>``) in this process."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import pkgutil


def available_services() -> list[str]:
    """Service names (``services.<pkg>`` with a ``__main__``), with ``_`` shown as ``-``."""
    try:
        import services
    except ImportError:
        return []
    names = []
    for info in pkgutil.iter_modules(services.__path__):
        if info.ispkg and info.name != "common" and importlib.util.find_spec(f"services.{info.name}.__main__"):
            names.append(info.name.replace("_", "-"))
    return sorted(names)


def register(sub: argparse._SubParsersAction) -> None:
    names = available_services()
    p = sub.add_parser(
        "serve", help="run a bus service (sim, capture, ...)",
        description=f"Run a service until SIGINT/SIGTERM. Available: {', '.join(names) or '(none found)'}. "
                    "`ferl serve NAME --help` lists its options.",
    )
    p.add_argument("name", metavar="NAME", help=f"service: {', '.join(names)}")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the service's own options")
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    names = available_services()
    if args.name not in names:
        raise ValueError(f"unknown service {args.name!r}; available: {', '.join(names)}")
    module = importlib.import_module(f"services.{args.name.replace('-', '_')}.__main__")
    return int(module.main(list(args.args)) or 0)
