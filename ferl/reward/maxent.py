"""Sample-based Maximum Entropy IRL and offline FERL (Sec. 5.1, Eq. 7-9, Alg. 2, App. C.3).

Offline FERL learns cost weights theta of a :class:`~ferl.reward.linear.LinearReward` over a
feature set from demonstrations D*: for K iterations, plan one optimal trajectory per demonstration
start/goal pair under the current reward (D^theta, |D^theta| = |D*|, all pairs in ONE batched
planner call), estimate the gradient of Eq. 8 from the full batch and take an SGD step (Eq. 9,
lr 1.0, K = 50, theta initialised randomly).

Signs (see :mod:`ferl.reward.linear`): R_theta(tau) = -theta^T Phi(tau) with cost weights theta.
The paper's Eq. 8, mean Phi(D*) - mean Phi(D^theta), is then the gradient of the *negative*
log-likelihood with respect to theta (equivalently the log-likelihood's gradient with respect to
the reward weights -theta), and Eq. 9, theta' = theta - alpha * (that), ascends the likelihood:
features the demonstrations show less of than the current optimum get a higher cost weight.

Feature counts Phi(tau) (``counts``): ``"states"`` (default) is Eq. 9 literally, the sum of
phi over the states of tau (all trajectories have the planner's 41 waypoints; real
demonstrations are resampled to them); with it the paper's lr 1.0 converges in a few tens of
iterations. ``"path"`` is the planner's own quadrature of the feature along the path (sum_t
||q_{t+1} - q_t|| (phi_t + phi_{t+1}) / 2, the feature term of
:func:`ferl.planning.trajectory_cost`): resolution independent, but about ten times smaller, so
lr 1.0 then needs several hundred iterations. Either way the ground truth's weights are a fixed
point when the demonstrations come from the same planner.

Many independent runs (seeds, data sizes) can be learned in lockstep by
:func:`offline_ferl_many`: every iteration plans the pairs of all runs in one call, each run's
trajectories costed by its own reward (:class:`SegmentedCost`).
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Literal, Sequence

import numpy as np
import torch

from ferl.planning import PlannerConfig, plan
from ferl.planning.trajopt import feature_cost
from ferl.reward.linear import InvalidReward, LinearReward, feature_values
from ferl.state import STATE_DIM

Progress = Callable[[str], None]
COUNTS = ("path", "states")


def stderr_progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Eq. 8, Eq. 9 and the feature counts


def maxent_gradient(demo_counts: np.ndarray, sample_counts: np.ndarray) -> np.ndarray:
    """mean_{D*} Phi - mean_{D^theta} Phi: (n*, F), (n_theta, F) -> (F,)."""  # Eq. 8
    d = np.asarray(demo_counts, dtype=np.float64)
    s = np.asarray(sample_counts, dtype=np.float64)
    if d.ndim != 2 or s.ndim != 2 or d.shape[1] != s.shape[1] or len(d) == 0 or len(s) == 0:
        raise InvalidReward(f"maxent_gradient: expected demo (n*, F) and sample (n, F) counts with n*, n >= 1, "
                            f"got {d.shape} and {s.shape}")
    return d.mean(axis=0) - s.mean(axis=0)


def sferl_update(theta: np.ndarray, gradient: np.ndarray, lr: float) -> np.ndarray:
    """theta' = theta - alpha * gradient (gradient of Eq. 8)."""  # Eq. 9
    return np.asarray(theta, dtype=np.float64) - lr * np.asarray(gradient, dtype=np.float64)


def trajectory_integral(states: torch.Tensor, per_state: torch.Tensor, counts: str = "states") -> torch.Tensor:
    """Sum of per-state values (..., T) along trajectories (..., T, 97) -> (...) (the Phi of Eq. 9)."""
    if counts == "path":
        return feature_cost(states[..., 0:7], per_state)
    if counts == "states":
        return per_state.sum(-1)
    raise InvalidReward(f"counts: expected one of {COUNTS}, got {counts!r}")


def trajectory_counts(features: Sequence[Any], states: torch.Tensor | np.ndarray, counts: str = "states") -> np.ndarray:
    """Phi(tau) of trajectories (n, T, 97) over ``features`` -> (n, F) numpy (Eq. 9)."""
    s = torch.as_tensor(np.asarray(states, dtype=np.float64)) if not isinstance(states, torch.Tensor) else states
    if s.ndim != 3 or s.shape[-1] != STATE_DIM or s.shape[1] < 2:
        raise InvalidReward(f"trajectories: expected shape (n, T >= 2, {STATE_DIM}), got {tuple(s.shape)}")
    with torch.no_grad():
        phi = feature_values(features, s)  # (n, T, F)
        return torch.stack([trajectory_integral(s, phi[..., i], counts) for i in range(phi.shape[-1])], -1).numpy()


# ---------------------------------------------------------------------------------------------
# Demonstrations as arrays


def demo_array(demos: Any, what: str = "demos") -> np.ndarray:
    """Demonstrations (list of Trajectory / (T, 97) arrays of equal T, or (n, T, 97)) -> (n, T, 97)."""
    if isinstance(demos, np.ndarray):
        arr = np.asarray(demos, dtype=np.float64)
    else:
        items = list(demos)
        if not items:
            raise InvalidReward(f"{what}: expected at least one demonstration, got none")
        mats = [np.asarray(getattr(d, "states", d), dtype=np.float64) for d in items]
        lengths = {m.shape[0] if m.ndim == 2 else -1 for m in mats}
        if len(lengths) != 1:
            raise InvalidReward(f"{what}: demonstrations must have equal numbers of states (resample them with "
                                f"ferl.reward.demos.resample); got lengths {sorted(lengths)}")
        arr = np.stack(mats)
    if arr.ndim != 3 or arr.shape[-1] != STATE_DIM or arr.shape[1] < 2 or len(arr) == 0:
        raise InvalidReward(f"{what}: expected (n >= 1, T >= 2, {STATE_DIM}) states, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidReward(f"{what}: contains non-finite values")
    return arr


def start_goal(demos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(starts (n, 7), goals (n, 7), objects (n, 6)) of demonstrations (n, T, 97)."""
    return demos[:, 0, 0:7].copy(), demos[:, -1, 0:7].copy(), demos[:, 0, 91:97].copy()


# ---------------------------------------------------------------------------------------------
# Several rewards in one planner call


class ProblemIndex:
    """Which planning problem a costed trajectory belongs to, from its start and goal configurations.

    The planner costs whole trajectories (states (..., T, 97)) of any subset of its problems, in
    any order; the first and last states of a trajectory are its problem's start and goal
    configurations (fixed waypoints), exactly up to the planner's precision. So a problem is
    identified by (start, goal) rounded to float32 (the planner optimises in float32 or float64 and
    reports float64 states of float32 waypoints). Problems with equal keys are one problem here, so
    two of them with different costs must not share a planner call (checked by the users).
    """

    def __init__(self, starts: np.ndarray, goals: np.ndarray) -> None:
        s, g = np.atleast_2d(np.asarray(starts, dtype=np.float64)), np.atleast_2d(np.asarray(goals, dtype=np.float64))
        if s.shape != g.shape or s.ndim != 2 or s.shape[1] != 7:
            raise InvalidReward(f"ProblemIndex: expected starts and goals of equal shape (B, 7), got {s.shape} and {g.shape}")
        self.keys = np.concatenate([s, g], axis=1).astype(np.float32)
        self.table: dict[bytes, int] = {}
        for i, k in enumerate(self.keys):
            self.table.setdefault(k.tobytes(), i)

    def __len__(self) -> int:
        return len(self.keys)

    def first_of(self) -> np.ndarray:
        """(B,) for each problem the first problem with the same key."""
        return np.array([self.table[k.tobytes()] for k in self.keys], dtype=np.int64)

    def lookup(self, states: torch.Tensor) -> np.ndarray:
        """(N,) problem index of each trajectory of states (..., T, 97), leading dimensions flattened."""
        if states.ndim < 3 or states.shape[-1] != STATE_DIM:
            raise InvalidReward(f"ProblemIndex: expected trajectories (..., T, {STATE_DIM}), got {tuple(states.shape)}")
        ends = torch.cat([states[..., 0, 0:7], states[..., -1, 0:7]], dim=-1).detach().reshape(-1, 14)
        ends = ends.cpu().numpy().astype(np.float32)
        uniq, inverse = np.unique(ends, axis=0, return_inverse=True)
        try:
            ids = np.array([self.table[u.tobytes()] for u in uniq], dtype=np.int64)
        except KeyError:
            raise InvalidReward("ProblemIndex: a costed trajectory starts/ends at a configuration pair that is none of "
                                "the problems (the planner must cost whole trajectories with fixed start and goal)") from None
        return ids[inverse.reshape(-1)]


class SegmentedCost:
    """A StateCost for one planner call over problems of several groups, group i costed by ``costs[i]``.

    ``group`` (B,) is the group of each problem (in the order of the planner's starts/goals). Each
    trajectory is routed to its group's cost by :class:`ProblemIndex`, so this works whatever
    subset and order of problems the planner evaluates.
    """

    def __init__(self, costs: Sequence[Callable[[torch.Tensor], torch.Tensor]], group: np.ndarray,
                 starts: np.ndarray, goals: np.ndarray) -> None:
        self.costs = tuple(costs)
        self.group = np.asarray(group, dtype=np.int64)
        self.index = ProblemIndex(starts, goals)
        if self.group.shape != (len(self.index),) or self.group.min() < 0 or self.group.max() >= len(self.costs):
            raise InvalidReward(f"SegmentedCost: expected one group in [0, {len(self.costs)}) per problem, got {self.group.shape}")
        clash = self.group[self.index.first_of()] != self.group
        if clash.any():
            i = int(np.flatnonzero(clash)[0])
            raise InvalidReward(f"SegmentedCost: problem {i} has the same start and goal as a problem of another "
                                f"group; one planner call cannot plan them under different costs")

    @classmethod
    def of(cls, costs: Sequence[Callable], starts: Sequence[np.ndarray], goals: Sequence[np.ndarray]) -> "SegmentedCost":
        """Groups given as lists: problems ``starts[i], goals[i]`` (n_i, 7) costed by ``costs[i]``."""
        group = np.concatenate([np.full(len(s), i) for i, s in enumerate(starts)])
        return cls(costs, group, np.concatenate(starts), np.concatenate(goals))

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        lead, tail = states.shape[:-2], states.shape[-2:]
        flat = states.reshape((-1,) + tuple(tail))
        groups = self.group[self.index.lookup(flat)]
        order = np.argsort(groups, kind="stable")
        bounds = np.searchsorted(groups[order], np.arange(len(self.costs) + 1))
        parts = []
        for i, cost in enumerate(self.costs):
            rows = order[bounds[i]:bounds[i + 1]]
            if len(rows):
                parts.append(cost(flat[torch.as_tensor(rows)]).to(states.dtype))
        out = torch.cat(parts, dim=0)
        inverse = torch.as_tensor(np.argsort(order, kind="stable"))
        return out[inverse].reshape(tuple(lead) + (tail[0],))


class RowLinearCost:
    """A StateCost with its own weights per planning problem: c_b(s) = W[b]^T phi(s).

    Used for noisy experts (perturbed weights per demonstration) and for random objectives (the
    Test Probability samples). Problems are identified as in :class:`ProblemIndex`.
    """

    def __init__(self, features: Sequence[Any], weights: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> None:
        self.features = tuple(features)
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != len(self.features) or not np.all(np.isfinite(w)):
            raise InvalidReward(f"RowLinearCost.weights: expected finite (B, {len(self.features)}), got {w.shape}")
        self.index = ProblemIndex(starts, goals)
        if len(w) != len(self.index):
            raise InvalidReward(f"RowLinearCost.weights: expected {len(self.index)} rows (one per problem), got {len(w)}")
        if not np.allclose(w[self.index.first_of()], w):
            raise InvalidReward("RowLinearCost: two problems with the same start and goal have different weights")
        self.weights = w

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        ids = self.index.lookup(states)
        phi = feature_values(self.features, states)  # (..., T, F)
        w = torch.as_tensor(self.weights[ids], dtype=phi.dtype).reshape(tuple(phi.shape[:-2]) + (1, -1))
        return (phi * w).sum(-1)


def plan_many(costs: Sequence[Callable], starts: Sequence[np.ndarray], goals: Sequence[np.ndarray],
              objects: Sequence[np.ndarray], config: PlannerConfig):
    """One planner call for several groups of problems, group i planned under ``costs[i]``.

    Returns the Plan of all problems (groups in order) and the group sizes.
    """
    sizes = [len(s) for s in starts]
    cost = costs[0] if len(costs) == 1 else SegmentedCost.of(costs, starts, goals)
    return plan(np.concatenate(starts), np.concatenate(goals), cost, np.concatenate(objects), config), sizes


# ---------------------------------------------------------------------------------------------
# Offline FERL (Alg. 2)


@dataclass(frozen=True)
class MaxEntConfig:
    """Offline FERL / linear MaxEnt IRL settings (App. C.3 defaults)."""

    iterations: int = 50
    """K: planner calls and SGD steps."""
    lr: float = 1.0
    """alpha of Eq. 9."""
    init_low: float = 0.0
    init_high: float = 1.0
    """theta_0 ~ U(init_low, init_high)^F ("Initialize theta randomly")."""
    counts: Literal["path", "states"] = "states"
    """How Phi(tau) sums over a trajectory (module docstring)."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise InvalidReward(f"MaxEntConfig.iterations: expected a non-negative integer, got {self.iterations!r}")
        if not np.isfinite(self.lr) or self.lr <= 0:
            raise InvalidReward(f"MaxEntConfig.lr: expected a positive number, got {self.lr!r}")
        if not self.init_low <= self.init_high:
            raise InvalidReward(f"MaxEntConfig.init_low: must not exceed init_high, got {self.init_low} > {self.init_high}")
        if self.counts not in COUNTS:
            raise InvalidReward(f"MaxEntConfig.counts: expected one of {COUNTS}, got {self.counts!r}")
        if not isinstance(self.planner, PlannerConfig):
            raise InvalidReward(f"MaxEntConfig.planner: expected a PlannerConfig, got {type(self.planner).__name__}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class MaxEntProblem:
    """One reward-learning run: a feature set, demonstrations (n, T, 97) and a seed for theta_0."""

    features: tuple[Any, ...]
    demos: np.ndarray
    seed: int = 0
    name: str = "run"

    def __post_init__(self) -> None:
        if not self.features:
            raise InvalidReward(f"{self.name}: features: expected at least one feature, got none")
        object.__setattr__(self, "features", tuple(self.features))
        object.__setattr__(self, "demos", demo_array(self.demos, f"{self.name}: demos"))
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InvalidReward(f"{self.name}: seed: expected a non-negative integer, got {self.seed!r}")


@dataclass(frozen=True)
class MaxEntResult:
    reward: LinearReward
    """The learned reward (final theta, Alg. 2)."""
    weights: np.ndarray
    """(K + 1, F) theta before each iteration and after the last."""
    gradients: np.ndarray
    """(K, F) Eq. 8 per iteration."""
    demo_counts: np.ndarray
    """(n*, F) Phi of the demonstrations."""
    sample_counts: np.ndarray
    """(K, n*, F) Phi of D^theta per iteration."""


def initial_weights(n_features: int, seed: int, config: MaxEntConfig) -> np.ndarray:
    """theta_0 ~ U(init_low, init_high)^F from ``seed``."""
    return np.random.default_rng(seed).uniform(config.init_low, config.init_high, size=n_features)


def offline_ferl_many(problems: Sequence[MaxEntProblem], config: MaxEntConfig = MaxEntConfig(),
                      progress: Progress | None = None, label: str = "offline FERL") -> list[MaxEntResult]:
    """Alg. 2 for several independent runs in lockstep: one planner call per iteration for all of them."""
    problems = list(problems)
    if not problems:
        raise InvalidReward("problems: expected at least one MaxEntProblem")
    if not isinstance(config, MaxEntConfig):
        raise InvalidReward(f"config: expected a MaxEntConfig, got {type(config).__name__}")
    pairs = [start_goal(p.demos) for p in problems]
    demo_counts = [trajectory_counts(p.features, p.demos, config.counts) for p in problems]
    theta = [initial_weights(len(p.features), p.seed, config) for p in problems]
    objects = [LinearReward(p.features, t, p.demos[0, 0, 91:97]) for p, t in zip(problems, theta)]
    weights = [[t.copy()] for t in theta]
    grads: list[list[np.ndarray]] = [[] for _ in problems]
    samples: list[list[np.ndarray]] = [[] for _ in problems]
    for k in range(config.iterations):
        rewards = [LinearReward(p.features, t, p.demos[0, 0, 91:97]) for p, t in zip(problems, theta)]
        # D^theta: one optimal trajectory per demonstration start/goal pair, every run in one call
        result, sizes = plan_many([r.cost for r in rewards], [s for s, _, _ in pairs], [g for _, g, _ in pairs],
                                  [o for _, _, o in pairs], config.planner)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        for i, p in enumerate(problems):
            d_theta = result.states[offsets[i]:offsets[i + 1]]
            counts = trajectory_counts(p.features, d_theta, config.counts)
            g = maxent_gradient(demo_counts[i], counts)
            theta[i] = sferl_update(theta[i], g, config.lr)
            grads[i].append(g)
            samples[i].append(counts)
            weights[i].append(theta[i].copy())
        if progress is not None:
            gn = float(np.mean([np.linalg.norm(gs[-1]) for gs in grads]))
            progress(f"{label}: iteration {k + 1}/{config.iterations}, {len(problems)} runs, "
                     f"{int(offsets[-1])} plans, mean |grad| {gn:.3g}")
    out = []
    for i, p in enumerate(problems):
        info = {"learner": "offline_ferl", "seed": int(p.seed), "name": p.name, "n_demos": int(len(p.demos)),
                "config": config.to_dict()}
        reward = LinearReward(p.features, theta[i], objects[i].objects, info)
        f = len(p.features)
        out.append(MaxEntResult(
            reward=reward,
            weights=np.asarray(weights[i]),
            gradients=np.asarray(grads[i]).reshape(-1, f),
            demo_counts=demo_counts[i],
            sample_counts=np.asarray(samples[i]).reshape(-1, len(p.demos), f),
        ))
    return out


def offline_ferl(features: Sequence[Any], demos: Any, config: MaxEntConfig = MaxEntConfig(), seed: int = 0,
                 progress: Progress | None = None) -> MaxEntResult:
    """Alg. 2: learn theta over ``features`` from demonstrations (list of Trajectory or (n, T, 97))."""
    return offline_ferl_many([MaxEntProblem(tuple(features), demo_array(demos), seed)], config, progress)[0]
