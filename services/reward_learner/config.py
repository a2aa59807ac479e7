"""Configuration of the reward-learner service: the task, the initial features and weights, Alg. 3's settings."""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ferl.features.ground_truth import canonical_name
from ferl.features.learned import LearnedFeature
from ferl.planning import PlannerConfig
from ferl.reward.linear import GroundTruthFeature
from ferl.reward.online import OnlineConfig
from ferl.sim.simulator import HOME
from ..common.keys import check_name
from ..common.options import ConfigError, add_options, from_args, option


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
        """``NAME`` (a ground truth) or ``NAME=PATH`` (a model file), as ``--feature`` takes it."""
        name, _, path = str(text).partition("=")
        check_name("--feature", name)
        if path:
            p = Path(path)
            if not p.is_file():
                raise ConfigError("no such model file", field=f"--feature {name}={path}")
            return cls(name, p)
        try:
            canonical_name(name)
        except KeyError:
            raise ConfigError("no ground truth of that name; give a model file as NAME=PATH",
                              field=f"--feature {name}") from None
        return cls(name)

    def load(self) -> Any:
        if self.path is None:
            return GroundTruthFeature(self.name)
        return LearnedFeature.load(self.path)


DEFAULT_FEATURES = (FeatureSpec("coffee"), FeatureSpec("table"))
DEFAULT_WEIGHTS = (0.0, 10.0)
"""The paper's initial weights (0, 10) over (coffee, known)."""


@dataclass(frozen=True)
class RewardLearnerConfig:
    """Options of the reward-learner service (each field is a ``ferl serve reward-learner`` option
    unless noted; with those of :class:`OnlineConfig` and :class:`PlannerConfig` in ``ONLINE_OPTIONS``
    and ``PLANNER_OPTIONS``)."""

    task: str = field(default="across-laptop", metadata=option(choices=sorted(TASKS)))
    """Built-in start/goal pair."""
    start: tuple[float, ...] | None = field(default=None, metadata=option(metavar="Q1,..,Q7"))
    """(7,) start configuration of the task (the arm is placed there on ``start``); None: the task's."""
    goal: tuple[float, ...] | None = field(default=None, metadata=option(metavar="Q1,..,Q7"))
    """(7,) goal configuration; None: the task's."""
    features: tuple[FeatureSpec, ...] = field(default=DEFAULT_FEATURES, metadata=option(
        "initial feature: a ground-truth name, or NAME=model.safetensors (repeatable; default coffee, table)",
        flag="--feature", metavar="NAME[=PATH]", repeat=True, parse=FeatureSpec.parse))
    weights: tuple[float, ...] | None = field(default=None, metadata=option(metavar="W1,.."))
    """Initial cost weights, one per feature; None: (0, 10) for the default features."""
    duration: float = 20.0
    """Seconds of sim time a whole plan takes to execute (the paper: 20 s)."""
    min_fraction: float = 0.3
    """A replanned rest of the task gets its share of ``duration`` (remaining waypoints), at least this fraction."""
    max_joint_speed: float = 1.0
    """A plan is executed more slowly than its share of ``duration`` when a joint would move faster (rad/s)."""
    online: OnlineConfig = field(default_factory=OnlineConfig, metadata=option(cli=False))
    planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(table_margin=0.15),
                                   metadata=option(cli=False))
    """The planner; the table margin keeps the hand (8.5 cm below the wrist) and fingers off the table,
    so the sim's arm can follow the plan (with the default 3 cm it drags along the table)."""
    n_traces: int = 10
    """Feature traces asked for per query (App. C.2 / the reference: ten)."""
    train_on_query: bool = field(default=True, metadata=option(
        "do not ask the feature learner to train once the traces are in", flag="--no-train-on-query"))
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
    """Planner seed."""
    plan_during_push: bool = field(default=True, metadata=option(
        "do not update and replan while a push goes on (only once it is over)", flag="--no-plan-during-push"))
    """While an explained push goes on (the sim's ``progress`` messages, 20 Hz), update the weights
    with its samples so far and warm-replan from where the arm is, so that the replan once it is over
    starts from a plan under nearly its weights (the weights and the final plan's meaning are
    unchanged: it is still the warm-started optimum under the weights of the whole push)."""
    provisional: bool = field(default=True, metadata=option(
        "after a push, plan under the updated weights before moving (do not execute the plan made during the push first)",
        flag="--no-provisional"))
    """Once a push planned during it is over: update the weights and execute at once the last plan
    made during the push (from where the arm is; weights nearly the updated ones), then plan the rest
    of the task under the updated weights from the point ``switch_lead`` s ahead on it, which takes
    over there (the arm moves on along the provisional plan until it reaches that point: no jump)."""
    switch_lead: float = 0.3
    """Seconds ahead on the provisional plan where the plan under the updated weights takes over
    (longer, up to twice, when planning took longer than that)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.switch_lead, (int, float)) and 0 < self.switch_lead <= 5):
            raise ConfigError(f"expected 0 < seconds <= 5, got {self.switch_lead!r}", field="switch_lead")
        if self.task not in TASKS:
            raise ConfigError(f"expected one of {sorted(TASKS)}, got {self.task!r}", field="task")
        start, goal, _ = TASKS[self.task]
        object.__setattr__(self, "start", start if self.start is None else tuple(self.start))
        object.__setattr__(self, "goal", goal if self.goal is None else tuple(self.goal))
        if self.weights is None:
            if self.features != DEFAULT_FEATURES:
                raise ConfigError("give one initial weight per --feature", field="weights")
            object.__setattr__(self, "weights", DEFAULT_WEIGHTS)
        for name in ("start", "goal"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (7,) or not np.all(np.isfinite(v)):
                raise ConfigError(f"expected 7 numbers (finite joint angles), got {getattr(self, name)!r}", field=name)
        if not self.features:
            raise ConfigError("expected at least one initial feature", field="features")
        names = [f.name for f in self.features]
        if len(set(names)) != len(names):
            raise ConfigError(f"names must be distinct, got {names}", field="features")
        w = np.asarray(self.weights, dtype=float)
        if w.shape != (len(self.features),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ConfigError(f"expected {len(self.features)} non-negative numbers (one per feature), "
                              f"got {list(self.weights)}", field="weights")
        if not self.duration > 0:
            raise ConfigError(f"expected a positive number of seconds, got {self.duration}", field="duration")
        if not self.max_joint_speed > 0:
            raise ConfigError(f"expected a positive speed (rad/s), got {self.max_joint_speed}", field="max_joint_speed")
        if not 0 < self.min_fraction <= 1:
            raise ConfigError(f"expected 0 < fraction <= 1, got {self.min_fraction}", field="min_fraction")
        if not isinstance(self.n_traces, int) or self.n_traces < 1:
            raise ConfigError(f"expected a positive integer, got {self.n_traces!r}", field="n_traces")
        if not self.query_timeout > 0:
            raise ConfigError(f"expected a positive number of seconds, got {self.query_timeout}", field="query_timeout")
        if not isinstance(self.field_points, int) or self.field_points < 0:
            raise ConfigError(f"expected an integer >= 0, got {self.field_points!r}", field="field_points")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["features"] = [{"name": f.name, "path": str(f.path) if f.path else None} for f in self.features]
        return d


ONLINE_OPTIONS = {"epsilon": option("confidence threshold of a missing feature"),
                  "mu": option("deformation magnitude (Eq. 10)"), "alpha": option("weight update step (Eq. 11)"),
                  "n": option("waypoints a push deforms", flag="--window"),
                  "solver_iters": option("L-BFGS iterations for u* (Eq. 12)"),
                  "confidence": option("joint (the known feature set, Bobu et al. 2020) or per_feature (the reference's)"),
                  "replan_iterations": option("planner iterations of the warm replan right after an explained push")}
"""The fields of :class:`OnlineConfig` that are options."""
PLANNER_OPTIONS = {"iterations": option("trajectory optimiser iterations", flag="--planner-iterations"),
                   "n_inits": option("trajectory optimiser initialisations", flag="--planner-inits"),
                   "table_margin": option("height of the wrist above the table the planner keeps (m)"),
                   "device": option("torch device of the trajectory optimiser (cpu, cuda, cuda:N)", flag="--planner-device")}
"""The fields of :class:`PlannerConfig` that are options (its seed is ``--seed``)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = RewardLearnerConfig()
    add_options(p, RewardLearnerConfig)
    add_options(p, OnlineConfig, only=ONLINE_OPTIONS, meta=ONLINE_OPTIONS, defaults=d.online)
    add_options(p, PlannerConfig, only=PLANNER_OPTIONS, meta=PLANNER_OPTIONS, defaults=d.planner)


def configure(args: argparse.Namespace) -> RewardLearnerConfig:
    d = RewardLearnerConfig()
    online = from_args(OnlineConfig, args, only=ONLINE_OPTIONS, meta=ONLINE_OPTIONS, defaults=d.online)
    planner = from_args(PlannerConfig, args, only=PLANNER_OPTIONS, meta=PLANNER_OPTIONS, defaults=d.planner)
    config = from_args(RewardLearnerConfig, args, online=online, planner=planner)
    return replace(config, planner=replace(planner, seed=config.seed))  # --seed is the planner's
