"""Trajectory optimisation (the project's TrajOpt): ``plan`` start/goal pairs under a state cost."""

from ferl.planning.costs import GroundTruthCost, parse_gt_spec
from ferl.planning.trajopt import (
    Plan,
    PlannerConfig,
    PlannerInputError,
    StateCost,
    plan,
    random_shooting,
    straight_line,
    trajectory_cost,
    upsample,
)

__all__ = [
    "GroundTruthCost", "Plan", "PlannerConfig", "PlannerInputError", "StateCost",
    "parse_gt_spec", "plan", "random_shooting", "straight_line", "trajectory_cost", "upsample",
]
