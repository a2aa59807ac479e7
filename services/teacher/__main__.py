"""``ferl serve teacher``: a scripted person teaches features through the bus, then exits.

Waits for sim and capture (``--wait-for``, liveliness), teaches ``--traces`` traces of each
``--feature`` by teleoperating the arm (:mod:`services.teacher.teleop`) and pressing capture's
record/stop buttons; with ``--train`` it then asks the feature learner to train each feature
(``.../feature/<name>/cmd``) and waits for the learned model. Exits 0 when done, or early on
SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

from ..common.keys import BadName, check_name
from ..common.service import ConfigError, ServiceContext, run_service
from ..common.testing import Collector


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--feature", action="append", default=[], metavar="NAME",
                   help="feature to teach (repeatable; default: laptop and table)")
    p.add_argument("--n-traces", type=int, default=10, dest="traces", help="traces per feature")
    p.add_argument("--traces", type=int, dest="traces", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old spelling of --n-traces
    p.add_argument("--seed", type=int, default=0, help="seed of the expert's motions")
    p.add_argument("--pace", type=float, default=1.5, help="speed of the person relative to the simulated expert")
    p.add_argument("--train", action="store_true", help="ask the feature learner to train each feature afterwards")
    p.add_argument("--train-timeout", type=float, default=300.0, help="seconds to wait for each learned feature")


def configure(args: argparse.Namespace) -> dict:
    try:
        features = tuple(check_name("--feature", f) for f in args.feature) or ("laptop", "table")
    except BadName as exc:
        raise ConfigError(str(exc)) from None
    if args.traces < 1:
        raise ConfigError(f"--n-traces: expected a positive integer, got {args.traces}")
    if not args.pace > 0:
        raise ConfigError(f"--pace: expected a positive number, got {args.pace}")
    return {"features": features, "traces": args.traces, "seed": args.seed, "pace": args.pace, "train": args.train,
            "train_timeout": args.train_timeout}


def body(ctx: ServiceContext) -> int:
    from .teleop import Teacher, TeachingError, TeleopConfig

    cfg = ctx.config
    bus = ctx.bus
    teacher = Teacher(bus, TeleopConfig(pace=cfg["pace"]), log=ctx.log, viz=ctx.viz, stop=ctx.stop)
    models = {f: Collector() for f in cfg["features"]}
    for f in cfg["features"]:
        bus.subscribe(bus.keys.feature_model(f), "learned-feature", models[f])
    ctx.ready()
    try:
        queued = {f: teacher.motions(f, cfg["traces"], cfg["seed"]) for f in cfg["features"]}
        for f in cfg["features"]:
            if ctx.stop.is_set():
                return 0
            ctx.info["teaching"] = f
            taught = teacher.teach(f, cfg["traces"], cfg["seed"], motions=queued[f])
            ctx.info.setdefault("taught", {})[f] = [t.trace_id for t in taught]
        if cfg["train"]:
            for f in cfg["features"]:
                bus.put(bus.keys.feature_cmd(f), "feature-command", {"action": "train"})
            for f in cfg["features"]:
                if not models[f].wait(1, cfg["train_timeout"]):
                    ctx.log.error("no-model", feature=f, timeout=cfg["train_timeout"])
                    return 1
                m = models[f].messages[-1].fields
                ctx.log.info("learned", feature=f, version=m["version"], n_traces=m["n_traces"],
                             mse_norm=m.get("mse_norm"), path=m["path"])
    except TeachingError as exc:
        if ctx.stop.is_set():
            return 0
        ctx.log.error("teaching-failed", error=str(exc))
        return 1
    finally:
        teacher.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_service("teacher", argv, description="teach features by teleoperating the simulated arm",
                       add_arguments=add_arguments, configure=configure, body=body)


if __name__ == "__main__":
    sys.exit(main())
