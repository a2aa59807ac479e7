"""``ferl serve teacher``: a scripted person teaches features through the bus, then exits.

Waits for sim and capture (``--wait-for``, liveliness), teaches ``--n-traces`` traces of each
``--feature`` by teleoperating the arm (:mod:`services.teacher.teleop`) and pressing capture's
record/stop buttons; with ``--train`` it then asks the feature learner to train each feature
(``.../feature/<name>/cmd``) and waits for the learned model. Exits 0 when done, or early on
SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

from ..common.keys import check_name
from ..common.options import ConfigError, add_options, from_args, option
from ..common.service import ServiceContext, run_service
from ..common.supervisor import Collector


@dataclass(frozen=True)
class TeacherServiceConfig:
    """Options of the teacher service (each field is a ``ferl serve teacher`` option)."""

    features: tuple[str, ...] = field(default=("laptop", "table"), metadata=option(
        "feature to teach (repeatable; default: laptop and table)", flag="--feature", metavar="NAME", repeat=True))
    traces: int = field(default=10, metadata=option("traces per feature", flag="--n-traces"))
    seed: int = 0
    """Seed of the expert's motions."""
    pace: float = 1.5
    """Speed of the person relative to the simulated expert."""
    train: bool = False
    """Ask the feature learner to train each feature afterwards."""
    train_timeout: float = 300.0
    """Seconds to wait for each learned feature."""

    def __post_init__(self) -> None:
        for name in self.features:
            check_name("features", name)
        if self.traces < 1:
            raise ConfigError(f"expected a positive integer, got {self.traces}", field="traces")
        if not self.pace > 0:
            raise ConfigError(f"expected a positive number, got {self.pace}", field="pace")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, TeacherServiceConfig)
    p.add_argument("--traces", type=int, dest="n_traces", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old spelling


def configure(args: argparse.Namespace) -> TeacherServiceConfig:
    return from_args(TeacherServiceConfig, args)


def body(ctx: ServiceContext) -> int:
    from .teleop import Teacher, TeachingError, TeleopConfig

    cfg: TeacherServiceConfig = ctx.config
    bus = ctx.bus
    teacher = Teacher(bus, TeleopConfig(pace=cfg.pace), log=ctx.log, viz=ctx.viz, stop=ctx.stop)
    models = {f: Collector() for f in cfg.features}
    for f in cfg.features:
        bus.subscribe(bus.keys.feature_model(f), "learned-feature", models[f])
    ctx.ready()
    try:
        queued = {f: teacher.motions(f, cfg.traces, cfg.seed) for f in cfg.features}
        for f in cfg.features:
            if ctx.stop.is_set():
                return 0
            ctx.info["teaching"] = f
            taught = teacher.teach(f, cfg.traces, cfg.seed, motions=queued[f])
            ctx.info.setdefault("taught", {})[f] = [t.trace_id for t in taught]
        if cfg.train:
            for f in cfg.features:
                bus.put(bus.keys.feature_cmd(f), "feature-command", {"action": "train"})
            for f in cfg.features:
                if not models[f].wait(1, cfg.train_timeout):
                    ctx.log.error("no-model", feature=f, timeout=cfg.train_timeout)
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
