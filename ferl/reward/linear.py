"""Linear rewards over a feature set (Sec. 5.1, the paper's ``eq:linear_reward``), in the planner's cost convention.

Sign convention (used throughout :mod:`ferl.reward` and :mod:`ferl.metrics`)
--------------------------------------------------------------------------
Every feature phi_i(s) is a *cost-feature*: high = undesirable (high ``table`` = far above the
table, high ``laptop`` = above the laptop). A reward stores **cost weights** theta, and

    c_theta(s) = theta^T phi(s)              (state cost, what the planner minimises)
    r_theta(s) = -c_theta(s)                 (state reward)
    R_theta(tau) = -theta^T Phi(tau),  Phi(tau) = sum_{s in tau} phi(s)     (eq:linear_reward)

so theta_i > 0 means "avoid feature i". The paper's true rewards, e.g. r_true = (0, 10, 10) over
(coffee, known, unknown), are weights in exactly this convention (the reference code hands them
to TrajOpt as cost weights). The planner adds its own efficiency term; it is not part of theta.

A feature is anything with ``name`` and ``forward(states (..., 97) torch) -> (...)``
(differentiable): a :class:`GroundTruthFeature` (the normalised ground truth) or a learned feature
(:class:`ferl.features.training.LearnedFeature`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from ferl.errors import FerlError
from ferl.features.ground_truth import NORMALISERS, canonical_name, ground_truth
from ferl.state import STATE_DIM
from ferl.world.scene import DEFAULT_SCENE


class InvalidReward(FerlError, ValueError):
    """A reward's features, weights or inputs are malformed; the message names the field."""


@runtime_checkable
class Feature(Protocol):
    """A differentiable state feature: ``forward(states (..., 97)) -> (...)``."""

    def forward(self, states: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class GroundTruthFeature:
    """A ground-truth feature divided by its range (REFERENCE_NOTES §3), e.g. table / 0.98."""

    name: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", canonical_name(self.name))

    @property
    def normaliser(self) -> float:
        return NORMALISERS[self.name]

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return ground_truth(self.name, states, normalised=True)

    __call__ = forward

    def predict(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(ground_truth(self.name, np.asarray(states, dtype=np.float64), normalised=True))


def feature_name(feature: Any) -> str:
    """A feature's display name (``name``, else ``feature``, else its class)."""
    for attr in ("name", "feature"):
        v = getattr(feature, attr, None)
        if isinstance(v, str) and v:
            return v
    return type(feature).__name__


def _check_states_tensor(states: torch.Tensor, what: str) -> torch.Tensor:
    if not isinstance(states, torch.Tensor):
        states = torch.as_tensor(np.asarray(states, dtype=np.float64))
    if states.ndim < 1 or states.shape[-1] != STATE_DIM:
        raise InvalidReward(f"{what}: expected states (..., {STATE_DIM}), got shape {tuple(states.shape)}")
    return states


def feature_values(features: Sequence[Feature], states: torch.Tensor) -> torch.Tensor:
    """phi(s): (..., 97) -> (..., F), each feature evaluated once on the whole batch."""
    states = _check_states_tensor(states, "feature_values")
    cols = []
    for f in features:
        v = f.forward(states)
        cols.append(v.to(states.dtype).reshape(states.shape[:-1]))
    return torch.stack(cols, dim=-1)


def feature_counts(features: Sequence[Feature], states: torch.Tensor) -> torch.Tensor:
    """Phi(tau) = sum_{s in tau} phi(s): trajectories (..., T, 97) -> (..., F)."""
    states = _check_states_tensor(states, "feature_counts")
    if states.ndim < 2:
        raise InvalidReward(f"feature_counts: expected trajectories (..., T, 97), got shape {tuple(states.shape)}")
    return feature_values(features, states).sum(dim=-2)


@dataclass(frozen=True)
class LinearReward:
    """r_theta(s) = -theta^T phi(s) over a feature set; ``weights`` are cost weights.

    ``objects`` (6,) are the object centres of the scene the reward was learned in: ``ferl plan``
    builds its states with them.
    """

    features: tuple[Any, ...]
    """Feature objects with ``forward(states) -> (...)``; see the module docstring."""
    weights: np.ndarray
    """(F,) cost weights theta (positive = avoid)."""
    objects: np.ndarray = field(default_factory=lambda: DEFAULT_SCENE.objects)
    """(6,) object centres (slot a, slot b) for planning with this reward."""
    info: dict[str, Any] = field(default_factory=dict)
    """How the reward was made (learner, config, seed, demos); JSON-serialisable."""

    def __post_init__(self) -> None:
        feats = tuple(self.features)
        if not feats:
            raise InvalidReward("LinearReward.features: expected at least one feature, got none")
        for i, f in enumerate(feats):
            if not callable(getattr(f, "forward", None)):
                raise InvalidReward(f"LinearReward.features[{i}]: {type(f).__name__} has no forward(states)")
        w = np.asarray(self.weights, dtype=np.float64)
        if w.shape != (len(feats),):
            raise InvalidReward(f"LinearReward.weights: expected shape ({len(feats)},) for {len(feats)} features, got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise InvalidReward(f"LinearReward.weights: non-finite value in {w.tolist()}")
        obj = np.asarray(self.objects, dtype=np.float64)
        if obj.shape != (6,) or not np.all(np.isfinite(obj)):
            raise InvalidReward(f"LinearReward.objects: expected 6 finite numbers, got {obj.tolist()}")
        w, obj = w.copy(), obj.copy()
        w.setflags(write=False)
        obj.setflags(write=False)
        object.__setattr__(self, "features", feats)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "objects", obj)

    @classmethod
    def ground_truth(cls, names: Sequence[str], weights: Sequence[float], **kw: Any) -> "LinearReward":
        """The linear reward over normalised ground-truth features, e.g. (("table", "laptop"), (10, 10))."""
        return cls(tuple(GroundTruthFeature(n) for n in names), np.asarray(weights, dtype=np.float64), **kw)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(feature_name(f) for f in self.features)

    def with_weights(self, weights: np.ndarray, **info: Any) -> "LinearReward":
        return LinearReward(self.features, weights, self.objects, {**self.info, **info})

    def feature_values(self, states: torch.Tensor) -> torch.Tensor:
        """phi(s): (..., 97) -> (..., F)."""
        return feature_values(self.features, states)

    def feature_counts(self, states: torch.Tensor) -> torch.Tensor:
        """Phi(tau): (..., T, 97) -> (..., F)."""
        return feature_counts(self.features, states)

    def cost(self, states: torch.Tensor) -> torch.Tensor:
        """c_theta(s) = theta^T phi(s): (..., 97) -> (...), differentiable in the states."""
        phi = self.feature_values(states)
        # element-wise, not a GEMV: each state's cost is rounded the same in any batch
        return (phi * torch.tensor(self.weights, dtype=phi.dtype)).sum(-1)

    state_cost = cost
    """The planner's ``StateCost``: states (..., T, 97) -> per-waypoint cost (..., T)."""

    def reward(self, states: torch.Tensor) -> torch.Tensor:
        """R_theta(tau) = -theta^T Phi(tau): trajectories (..., T, 97) -> (...)."""
        counts = self.feature_counts(states)
        return -(counts * torch.tensor(self.weights, dtype=counts.dtype)).sum(-1)

    def predict_cost(self, states: np.ndarray, batch: int = 65536) -> np.ndarray:
        """c_theta(s) in numpy, no gradient: (n, 97) -> (n,)."""
        s = np.asarray(states, dtype=np.float64)
        out = []
        with torch.no_grad():
            for i in range(0, max(len(s), 1), batch):
                out.append(self.cost(torch.as_tensor(s[i:i + batch])).numpy())
        return np.concatenate(out)[: len(s)] if len(s) else np.zeros(0)

