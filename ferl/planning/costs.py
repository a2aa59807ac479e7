"""Per-state costs for the planner built from ground-truth features (tests, the CLI, experiments).

A :data:`~ferl.planning.trajopt.StateCost` maps raw states (..., T, 97) to costs (..., T). Learned
rewards (``ferl.reward``) provide their own; this module covers ``sum_i w_i phi_i(s) / range_i``
over the ground-truth features and the CLI's ``gt:table=1,laptop=1`` spelling of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch

from ferl.features.ground_truth import NORMALISERS, STATE_FEATURES, canonical_name
from ferl.planning.trajopt import PlannerInputError


@dataclass(frozen=True)
class GroundTruthCost:
    """c(s) = sum_i w_i phi_i(s) (/ NORMALISERS[i] when ``normalised``) over named GT features."""

    weights: tuple[tuple[str, float], ...]
    normalised: bool = True

    @classmethod
    def from_weights(cls, weights: Mapping[str, float], normalised: bool = True) -> "GroundTruthCost":
        if not weights:
            raise PlannerInputError("weights: expected at least one ground-truth feature")
        out = []
        for name, w in weights.items():
            w = float(w)
            if w != w or w in (float("inf"), float("-inf")):
                raise PlannerInputError(f"weights[{name!r}]: expected a finite number, got {w!r}")
            out.append((canonical_name(name), w))
        return cls(tuple(out), normalised)

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        total = states.new_zeros(states.shape[:-1])
        for name, w in self.weights:
            value = STATE_FEATURES[name](states)
            total = total + w * (value / NORMALISERS[name] if self.normalised else value)
        return total


def parse_gt_spec(spec: str) -> GroundTruthCost:
    """``"gt:table=1,laptop=0.5"`` -> GroundTruthCost (normalised features); weights default to 1."""
    if not spec.startswith("gt:"):
        raise PlannerInputError(f"reward: a ground-truth spec starts with 'gt:', got {spec!r}")
    weights: dict[str, float] = {}
    for item in filter(None, (p.strip() for p in spec[3:].split(","))):
        name, _, value = item.partition("=")
        try:
            weights[name.strip()] = float(value) if value else 1.0
        except ValueError:
            raise PlannerInputError(f"reward: weight of {name.strip()!r} is not a number: {value!r}") from None
    return GroundTruthCost.from_weights(weights)
