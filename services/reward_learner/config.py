"""Configuration of the reward-learner service: the task, the initial features and weights, Alg. 3's settings."""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ferl.planning import PlannerConfig
from ferl.reward.online import OnlineConfig
from ferl.sim.simulator import HOME
from ..common.keys import BadName, check_name
from ..common.service import ConfigError


def _turned(q1: float) -> tuple[float, ...]:
    q = np.array(HOME, dtype=float)
    q[0] += q1
    return tuple(float(x) for x in q)


TASKS: dict[str, tuple[tuple[float, ...], tuple[float, ...], str]] = {
    "across-laptop": (_turned(0.6), _turned(-0.6),
                      "from the left of the laptop to its right, the home posture turned by +-0.6 rad about joint 1: "
                      "the plan under (coffee, table) passes about 6 cm from the laptop's centre"),
}
"""Built-in tasks: name -> (start, goal, description)."""


@dataclass(frozen=True)
class FeatureSpec:
    """One initial feature: a ground-truth feature by name, or a learned one from a model file."""

    name: str
    path: Path | None = None
    """A ``.safetensors`` file written by the feature learner (None: the normalised ground truth)."""

    @classmethod
    def parse(cls, text: str) -> "FeatureSpec":
        name, _, path = str(text).partition("=")
        try:
            check_name("--feature", name)
        except BadName as exc:
            raise ConfigError(str(exc)) from None
        if path:
            p = Path(path)
            if not p.is_file():
                raise ConfigError(f"--feature {name}={path}: no such model file")
            return cls(name, p)
        from ferl.features.ground_truth import canonical_name

        try:
            canonical_name(name)
        except KeyError:
            raise ConfigError(f"--feature {name}: no ground truth of that name; give a model file as NAME=PATH") from None
        return cls(name)

    def load(self) -> Any:
        if self.path is None:
            from ferl.reward.linear import GroundTruthFeature

            return GroundTruthFeature(self.name)
        from ferl.features.learned import LearnedFeature

        return LearnedFeature.load(self.path)


@dataclass(frozen=True)
class RewardLearnerConfig:
    """Options of the reward-learner service."""

    task: str = "across-laptop"
    start: tuple[float, ...] = TASKS["across-laptop"][0]
    """(7,) start configuration of the task (the arm is placed there on ``start``)."""
    goal: tuple[float, ...] = TASKS["across-laptop"][1]
    features: tuple[FeatureSpec, ...] = (FeatureSpec("coffee"), FeatureSpec("table"))
    weights: tuple[float, ...] = (0.0, 10.0)
    """Initial cost weights (the paper's (0, 10) over (coffee, known))."""
    duration: float = 20.0
    """Seconds of sim time a whole plan takes to execute (the paper: 20 s)."""
    min_fraction: float = 0.3
    """A replanned rest of the task gets its share of ``duration`` (remaining waypoints), at least this fraction."""
    max_joint_speed: float = 1.0
    """A plan is executed more slowly than its share of ``duration`` when a joint would move faster (rad/s)."""
    online: OnlineConfig = field(default_factory=OnlineConfig)
    planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(table_margin=0.15))
    """The planner; the table margin keeps the hand (8.5 cm below the wrist) and fingers off the table,
    so the sim's arm can follow the plan (with the default 3 cm it drags along the table)."""
    n_traces: int = 10
    """Feature traces asked for per query (App. C.2 / the reference: ten)."""
    train_on_query: bool = True
    """Ask the feature learner to train once the query's traces are in (``feature/<name>/cmd`` train)."""
    query_timeout: float = 600.0
    """Wall seconds to wait for the taught feature before giving up (the push then updates the known features)."""
    autostart: bool = False
    """Plan and execute as soon as the sim is alive (else on a ``start`` command)."""
    repeat: bool = False
    """Start the task again when it is done (a demo loop)."""
    field_points: int = 4000
    """Reachable EE positions of the new feature's field logged to Rerun (0: none)."""
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("start", "goal"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (7,) or not np.all(np.isfinite(v)):
                raise ConfigError(f"--{name}: expected 7 finite joint angles, got {getattr(self, name)!r}")
        if not self.features:
            raise ConfigError("expected at least one initial feature", field="--feature")
        names = [f.name for f in self.features]
        if len(set(names)) != len(names):
            raise ConfigError(f"names must be distinct, got {names}", field="--feature")
        w = np.asarray(self.weights, dtype=float)
        if w.shape != (len(self.features),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ConfigError(f"expected {len(self.features)} non-negative numbers (one per feature), "
                              f"got {list(self.weights)}", field="--weights")
        if not self.duration > 0:
            raise ConfigError(f"expected a positive number of seconds, got {self.duration}", field="--duration")
        if not self.max_joint_speed > 0:
            raise ConfigError(f"expected a positive speed (rad/s), got {self.max_joint_speed}", field="--max-joint-speed")
        if not 0 < self.min_fraction <= 1:
            raise ConfigError(f"expected 0 < fraction <= 1, got {self.min_fraction}", field="--min-fraction")
        if not isinstance(self.n_traces, int) or self.n_traces < 1:
            raise ConfigError(f"expected a positive integer, got {self.n_traces!r}", field="--n-traces")
        if not self.query_timeout > 0:
            raise ConfigError(f"expected a positive number of seconds, got {self.query_timeout}", field="--query-timeout")
        if not isinstance(self.field_points, int) or self.field_points < 0:
            raise ConfigError(f"expected an integer >= 0, got {self.field_points!r}", field="--field-points")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["features"] = [{"name": f.name, "path": str(f.path) if f.path else None} for f in self.features]
        return d


def _floats(option: str, text: str, n: int | None = None) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"{option}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(v) != n:
        raise ConfigError(f"{option}: expected {n} numbers, got {len(v)} ({text!r})")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = RewardLearnerConfig()
    o = OnlineConfig()
    p.add_argument("--task", default=d.task, choices=sorted(TASKS), help="built-in start/goal pair")
    p.add_argument("--start", default=None, metavar="Q1,..,Q7", help="start configuration (overrides the task's)")
    p.add_argument("--goal", default=None, metavar="Q1,..,Q7", help="goal configuration (overrides the task's)")
    p.add_argument("--feature", action="append", default=[], metavar="NAME[=PATH]",
                   help="initial feature: a ground-truth name, or NAME=model.safetensors (repeatable; default coffee, table)")
    p.add_argument("--weights", default=None, metavar="W1,..", help="initial cost weights (default 0,10)")
    p.add_argument("--duration", type=float, default=d.duration, help="sim seconds to execute a whole plan")
    p.add_argument("--min-fraction", type=float, default=d.min_fraction,
                   help="a replanned rest of the task takes at least this fraction of --duration")
    p.add_argument("--max-joint-speed", type=float, default=d.max_joint_speed,
                   help="slow a plan's execution down so that no joint moves faster (rad/s)")
    p.add_argument("--epsilon", type=float, default=o.epsilon, help="confidence threshold of a missing feature")
    p.add_argument("--mu", type=float, default=o.mu, help="deformation magnitude (Eq. 10)")
    p.add_argument("--alpha", type=float, default=o.alpha, help="weight update step (Eq. 11)")
    p.add_argument("--window", type=int, default=o.n, help="waypoints a push deforms")
    p.add_argument("--solver-iters", type=int, default=o.solver_iters, help="L-BFGS iterations for u* (Eq. 12)")
    p.add_argument("--planner-iterations", type=int, default=d.planner.iterations, help="trajectory optimiser iterations")
    p.add_argument("--planner-inits", type=int, default=d.planner.n_inits, help="trajectory optimiser initialisations")
    p.add_argument("--table-margin", type=float, default=d.planner.table_margin,
                   help="height of the wrist above the table the planner keeps (m)")
    p.add_argument("--n-traces", type=int, default=d.n_traces, help="feature traces asked for per query")
    p.add_argument("--no-train-on-query", action="store_true",
                   help="do not ask the feature learner to train once the traces are in")
    p.add_argument("--query-timeout", type=float, default=d.query_timeout, help="seconds to wait for the taught feature")
    p.add_argument("--autostart", action="store_true", help="plan and execute as soon as the sim is alive")
    p.add_argument("--repeat", action="store_true", help="start the task again each time it is done")
    p.add_argument("--field-points", type=int, default=d.field_points, help="points of the new feature's field in Rerun")
    p.add_argument("--seed", type=int, default=d.seed, help="planner seed")


def configure(args: argparse.Namespace) -> RewardLearnerConfig:
    start, goal, _ = TASKS[args.task]
    if args.start is not None:
        start = _floats("--start", args.start, 7)
    if args.goal is not None:
        goal = _floats("--goal", args.goal, 7)
    specs = tuple(FeatureSpec.parse(f) for f in args.feature) or RewardLearnerConfig().features
    if args.weights is not None:
        weights = _floats("--weights", args.weights)
    elif not args.feature:
        weights = RewardLearnerConfig().weights
    else:
        raise ConfigError("give one initial weight per --feature", field="--weights")
    try:
        online = OnlineConfig(n=args.window, mu=args.mu, alpha=args.alpha, epsilon=args.epsilon,
                              solver_iters=args.solver_iters)
        planner = PlannerConfig(iterations=args.planner_iterations, n_inits=args.planner_inits,
                                table_margin=args.table_margin, seed=args.seed)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return RewardLearnerConfig(task=args.task, start=tuple(start), goal=tuple(goal), features=specs,
                               weights=tuple(weights), duration=args.duration, min_fraction=args.min_fraction,
                               max_joint_speed=args.max_joint_speed,
                               online=online, planner=planner, n_traces=args.n_traces,
                               train_on_query=not args.no_train_on_query, query_timeout=args.query_timeout,
                               autostart=args.autostart, repeat=args.repeat, field_points=args.field_points,
                               seed=args.seed)
