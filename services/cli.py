"""The ``ferl up`` and ``ferl serve`` commands: registered with the ``ferl`` CLI through the
``ferl.commands`` entry points (pyproject.toml), so the library never imports the services."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

SERVICES = {
    "sim": "sim",
    "capture": "capture",
    "feature-learner": "feature_learner",
    "reward-learner": "reward_learner",
    "teacher": "teacher",
    "recorder": "recorder",
    "bridge": "bridge",
}
"""``ferl serve NAME``: service name -> sub-package of this package with a ``__main__``."""

_ROOT = __name__.rsplit(".", 1)[0]


def register_up(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "up", help=register_up.help,
        description="Starts the services as separate processes on an embedded Zenoh network on loopback, "
                    "teaches the scenario's features by teleoperation, prints MSE_norm of what was learned "
                    "and where the recordings are, then stops everything (what `make demo` runs).",
    )
    p.add_argument("--scenario", default="default",
                   help="default: teach laptop and table; online: Alg. 3 end to end (a push the robot cannot "
                        "explain, a query for traces, the new feature learned, weights updated, replanned)")
    p.add_argument("--session", default="", help="session name (default: up-<date>-<time>-<random>)")
    p.add_argument("--rerun", default="save", choices=("save", "connect", "off"),
                   help="save recordings/<session>/*.rrd, stream to a viewer (--rerun-url), or off")
    p.add_argument("--rerun-url", default=None, help="viewer URL for --rerun connect (rerun+http://HOST:PORT/proxy)")
    p.add_argument("--recordings", default="recordings", help="root folder of session recordings")
    p.add_argument("--n-traces", type=int, default=None, dest="traces",
                   help="traces per feature (default 10; --quick: 3)")
    p.add_argument("--traces", type=int, dest="traces", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old spelling of --n-traces
    p.add_argument("--epochs", type=int, default=None, help="training epochs (default 100; --quick: 30)")
    p.add_argument("--feature", action="append", default=[], help="teach this feature instead (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="seed of the teacher's motions and of training")
    p.add_argument("--quick", action="store_true", help="a short run: 3 traces per feature, 30 epochs")
    p.add_argument("--space", default="cv", help="input space of the learned features (default cv: chosen by "
                   "cross-validation on held-out traces; the paper: 36d; see ferl feature learn --help)")
    p.add_argument("--log-format", choices=("text", "json"), default="text",
                   help="text: one human line per event on stderr (JSON lines in <session>/logs/up.jsonl); "
                        "json: the JSON lines on stderr instead")
    p.add_argument("--quiet", action="store_true", help="only errors and the final summary")
    p.add_argument("--zenoh-config", default=None, type=Path, metavar="FILE",
                   help="Zenoh's json5 configuration for every process (TLS, authentication, ACLs)")
    p.set_defaults(func=_up)


register_up.help = "run the live system: sim, capture, feature-learner, taught by a scripted person"  # type: ignore[attr-defined]


def _up(args: argparse.Namespace) -> int:
    if args.scenario == "online":
        from .scenarios.online import config_from_up_args, run_online_scenario

        return run_online_scenario(config_from_up_args(args), log_format=args.log_format, quiet=args.quiet)
    from .teacher.up import UpConfig, run_up

    config = UpConfig(
        scenario=args.scenario, session=args.session, rerun=args.rerun, rerun_url=args.rerun_url,
        recordings=Path(args.recordings), traces=args.traces or (3 if args.quick else 10),
        epochs=args.epochs or (30 if args.quick else 100), seed=args.seed, features=tuple(args.feature),
        zenoh_config=args.zenoh_config, log_format=args.log_format, quiet=args.quiet, space=args.space,
    )
    return run_up(config)


def register_teach(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "teach", help=register_teach.help,
        description="Starts the live system as `ferl up` does, without the scripted person, and serves the teaching "
                    "page (Rerun's viewer beside record/stop/save/discard, jogging, traces, training and the learned "
                    "field) on 127.0.0.1; prints its URL; runs until Ctrl-C.",
    )
    p.add_argument("--scenario", default="default", choices=("default", "online"),
                   help="default: teach features; online: the robot runs its task, push it, answer its query on the page")
    p.add_argument("--session", default="", help="session name (default: teach-<date>-<time>-<random>)")
    p.add_argument("--recordings", default="recordings", help="root folder of session recordings")
    p.add_argument("--host", default="127.0.0.1", help="address of the page (not loopback: needs --allow-remote and --token)")
    p.add_argument("--port", type=int, default=8765, help="port of the page (0: a free one)")
    p.add_argument("--allow-remote", action="store_true", help="allow a --host other than loopback")
    p.add_argument("--token", default="", help="secret every request must carry (at least 16 characters; 'auto': random)")
    p.add_argument("--feature", action="append", default=[], help="feature offered on the page (repeatable; "
                                                                   "default laptop, table)")
    p.add_argument("--rerun", default="viewer", choices=("viewer", "save", "off"),
                   help="viewer: a local Rerun web viewer embedded in the page; save: .rrd files; off")
    p.add_argument("--viewer", default="off", choices=("on", "off", "auto"),
                   help="the sim's MuJoCo desktop viewer, with its teaching keys (needs a display)")
    p.add_argument("--epochs", type=int, default=100, help="training epochs (default 100; --quick: 30)")
    p.add_argument("--seed", type=int, default=0, help="seed of training")
    p.add_argument("--quick", action="store_true", help="shorter trainings, smaller evaluations")
    p.add_argument("--max-time", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    p.add_argument("--zenoh-config", default=None, type=Path, metavar="FILE", help="Zenoh's json5 configuration")
    p.set_defaults(func=_teach)


register_teach.help = "teach the live system yourself, in a web page (record, save, discard, train, see the field)"  # type: ignore[attr-defined]


def _teach(args: argparse.Namespace) -> int:
    from ferl.errors import FerlError

    from .bridge.teach import TeachConfig, run_teach

    try:
        config = TeachConfig(
            scenario=args.scenario, session=args.session, recordings=Path(args.recordings), host=args.host,
            port=args.port, allow_remote=args.allow_remote, token=args.token,
            features=tuple(args.feature) or ("laptop", "table"), rerun=args.rerun, viewer=args.viewer,
            epochs=args.epochs, seed=args.seed, quick=args.quick, max_time=args.max_time, zenoh_config=args.zenoh_config)
    except FerlError as exc:
        print(f"ferl teach: error: {exc}", file=sys.stderr)
        return 2
    return run_teach(config)


def register_serve(sub: argparse._SubParsersAction) -> None:
    names = ", ".join(SERVICES)
    p = sub.add_parser(
        "serve", help=register_serve.help,
        description=f"Run a service until SIGINT/SIGTERM. Available: {names}. "
                    "`ferl serve NAME --help` lists its options.",
    )
    p.add_argument("name", metavar="NAME", choices=list(SERVICES), help=f"service: {names}")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the service's own options")
    p.set_defaults(func=_serve)


register_serve.help = "run a bus service (sim, capture, ...)"  # type: ignore[attr-defined]


def register_session(sub: argparse._SubParsersAction) -> None:
    """``ferl session``: imported only when the command line names it (``ferl --help`` reads ``.help``)."""
    from .session.cli import register

    register(sub)


register_session.help = "list, inspect, play, export, view and recover recorded sessions"  # type: ignore[attr-defined]


def _serve(args: argparse.Namespace) -> int:
    module = importlib.import_module(f"{_ROOT}.{SERVICES[args.name]}.__main__")
    return int(module.main(list(args.args)) or 0)
