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

Feature counts Phi(tau) (``counts``): ``"states"`` (default) is the linear reward's definition literally, the sum of
phi over the states of tau (all trajectories have the planner's 41 waypoints; real
demonstrations are resampled to them); with it the paper's lr 1.0 converges in a few tens of
iterations. ``"path"`` is the planner's own quadrature of the feature along the path (sum_t
||q_{t+1} - q_t|| (phi_t + phi_{t+1}) / 2, the feature term of
:func:`ferl.planning.trajectory_cost`): resolution independent, but about ten times smaller, so
lr 1.0 then needs several hundred iterations. Either way the ground truth's weights are a fixed
point when the demonstrations come from the same planner.

Many independent runs (seeds, data sizes) can be learned in lockstep by
:func:`offline_ferl_many`: every iteration plans the pairs of all runs in one call, each run's
trajectories costed by its own reward: a trajectory's run is found from its fixed start and goal
(:class:`ProblemIndex`, as the planner evaluates any subset of its problems), and the runs'
learned features are evaluated together (:class:`StackedLinearCost`, :class:`StackedMLP`, one per input space; a
per-run loop, :class:`SegmentedCost`, when the features differ in structure).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Literal, Sequence

import numpy as np
import torch

from ferl.features.learned import LearnedFeature
from ferl.features.network import LEAKY_SLOPE, FeatureNet
from ferl.planning import PlannerConfig, plan
from ferl.planning.trajopt import feature_cost
from ferl.progress import Progress, progress_printer
from ferl.reward.linear import GroundTruthFeature, InvalidReward, LinearReward, feature_counts, feature_values
from ferl.state import STATE_DIM

COUNTS = ("path", "states")
stderr_progress = progress_printer()
"""Progress lines as they are, on stderr (``ferl reward``)."""


# ---------------------------------------------------------------------------------------------
# Eq. 8, Eq. 9 and the feature counts


def maxent_gradient(demo_counts: np.ndarray, sample_counts: np.ndarray) -> np.ndarray:  # Eq. 8
    """mean_{D*} Phi - mean_{D^theta} Phi: (n*, F), (n_theta, F) -> (F,)."""
    d = np.asarray(demo_counts, dtype=np.float64)
    s = np.asarray(sample_counts, dtype=np.float64)
    if d.ndim != 2 or s.ndim != 2 or d.shape[1] != s.shape[1] or len(d) == 0 or len(s) == 0:
        raise InvalidReward(f"maxent_gradient: expected demo (n*, F) and sample (n, F) counts with n*, n >= 1, "
                            f"got {d.shape} and {s.shape}")
    return d.mean(axis=0) - s.mean(axis=0)


def sferl_update(theta: np.ndarray, gradient: np.ndarray, lr: float) -> np.ndarray:  # Eq. 9
    """theta' = theta - alpha * gradient (gradient of Eq. 8)."""
    return np.asarray(theta, dtype=np.float64) - lr * np.asarray(gradient, dtype=np.float64)


def trajectory_integral(states: torch.Tensor, per_state: torch.Tensor, counts: str = "states") -> torch.Tensor:
    """Sum of per-state values (..., T) along trajectories (..., T, 97) -> (...) (Phi of the linear reward)."""
    if counts == "path":
        return feature_cost(states[..., 0:7], per_state)
    if counts == "states":
        return per_state.sum(-1)
    raise InvalidReward(f"counts: expected one of {COUNTS}, got {counts!r}")


def trajectory_counts(features: Sequence[Any], states: torch.Tensor | np.ndarray, counts: str = "states") -> np.ndarray:
    """Phi(tau) of trajectories (n, T, 97) over ``features`` -> (n, F) numpy."""
    s = torch.as_tensor(np.asarray(states, dtype=np.float64)) if not isinstance(states, torch.Tensor) else states
    if s.ndim != 3 or s.shape[-1] != STATE_DIM or s.shape[1] < 2:
        raise InvalidReward(f"trajectories: expected shape (n, T >= 2, {STATE_DIM}), got {tuple(s.shape)}")
    with torch.no_grad():
        if counts == "states":  # the linear reward's Phi(tau) itself
            return feature_counts(features, s).numpy()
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

    _MIX = np.random.default_rng(12345).uniform(0.5, 1.5, size=14)

    def __init__(self, starts: np.ndarray, goals: np.ndarray) -> None:
        s, g = np.atleast_2d(np.asarray(starts, dtype=np.float64)), np.atleast_2d(np.asarray(goals, dtype=np.float64))
        if s.shape != g.shape or s.ndim != 2 or s.shape[1] != 7:
            raise InvalidReward(f"ProblemIndex: expected starts and goals of equal shape (B, 7), got {s.shape} and {g.shape}")
        self.keys = np.concatenate([s, g], axis=1).astype(np.float32)
        # a scalar fingerprint per key for vectorised lookup (rows are compared in full afterwards)
        self._code = self._fingerprint(self.keys)
        self._order = np.argsort(self._code, kind="stable")
        self._sorted = self._code[self._order]

    def __len__(self) -> int:
        return len(self.keys)

    @classmethod
    def _fingerprint(cls, rows: np.ndarray) -> np.ndarray:
        """sum_j MIX_j rows[:, j] accumulated column by column (the same bits whatever the number of rows)."""
        r = rows.astype(np.float64)
        code = r[:, 0] * cls._MIX[0]
        for j in range(1, r.shape[1]):
            code = code + r[:, j] * cls._MIX[j]
        return code

    def _find(self, rows: np.ndarray) -> np.ndarray:
        code = self._fingerprint(rows)
        pos = np.searchsorted(self._sorted, code)
        pos = np.minimum(pos, len(self._sorted) - 1)
        ids = self._order[pos]
        if not np.array_equal(self.keys[ids], rows):
            raise InvalidReward("ProblemIndex: a costed trajectory starts/ends at a configuration pair that is none of "
                                "the problems (the planner must cost whole trajectories with fixed start and goal)")
        return ids

    def first_of(self) -> np.ndarray:
        """(B,) for each problem the first problem with the same key."""
        return self._find(self.keys)

    def lookup(self, states: torch.Tensor) -> np.ndarray:
        """(N,) problem index of each trajectory of states (..., T, 97), leading dimensions flattened."""
        if states.ndim < 3 or states.shape[-1] != STATE_DIM:
            raise InvalidReward(f"ProblemIndex: expected trajectories (..., T, {STATE_DIM}), got {tuple(states.shape)}")
        ends = torch.cat([states[..., 0, 0:7], states[..., -1, 0:7]], dim=-1).detach().reshape(-1, 14)
        return self._find(ends.cpu().numpy().astype(np.float32))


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


class StackedMLP:
    """R small MLPs of one shape evaluated together on rows assigned to them, in a constant number of ops.

    ``layers``: per layer (W (R, out, in), b (R, out)); hidden layers use ``activation``, the last
    layer's single output ``output`` (softplus; None: none). Rows of a call are grouped by model and padded to the largest
    group, so one batched matmul per layer serves every model (the planner evaluates many runs'
    trajectories together; a loop over runs would cost a few torch calls per run per evaluation).
    Models with very different row counts go into separate buckets (:meth:`bucket_models`), each one
    padded batched matmul per layer, so that little of the work is spent on padding.
    ``inputs``: the raw-state indices every model reads, or a function states -> inputs (e.g. an
    object-relative input space, :meth:`ferl.features.learned.LearnedFeature.inputs`).
    """

    BUCKET_RATIO = 0.8
    """Models whose row count is below this fraction of the largest in their bucket start a new bucket."""
    MAX_BUCKETS = 8

    def __init__(self, layers: Sequence[tuple[torch.Tensor, torch.Tensor]], activation: Callable,
                 inputs: Sequence[int] | Callable[[torch.Tensor], torch.Tensor], mean: torch.Tensor | None = None,
                 std: torch.Tensor | None = None, output: Callable | None = torch.nn.functional.softplus,
                 buckets: bool = True) -> None:
        self.layers = [(w.detach().transpose(1, 2).contiguous(), b.detach()[:, None, :]) for w, b in layers]
        self.activation, self.output = activation, output
        if callable(inputs):
            self.inputs = inputs
        else:
            index = torch.as_tensor(list(inputs), dtype=torch.long)
            self.inputs = lambda states: states.index_select(-1, index)
        self.mean, self.std = mean, std  # (R, in) input standardisation, or None
        self.buckets = buckets

    def bucket_models(self, counts: np.ndarray) -> list[np.ndarray]:
        """Models with rows (``counts`` (R,) > 0) in groups of similar counts, largest first.

        One padded batched matmul per group: padding every model to the largest count costs up to
        ~1.7x the work when runs of N = 2 .. 10 demonstrations are planned together (deep ME-IRL);
        ``buckets=False``: one group of all R models (absent ones padded too), the original layout."""
        r = len(counts)
        if not self.buckets:
            return [np.arange(r)]
        order = np.argsort(-counts, kind="stable")
        order = order[counts[order] > 0]
        groups, begin, top = [], 0, counts[order[0]]
        for i in range(1, len(order)):
            c = counts[order[i]]
            if c < self.BUCKET_RATIO * top and len(groups) < self.MAX_BUCKETS - 1:
                groups.append(np.sort(order[begin:i]))
                begin, top = i, c
        groups.append(np.sort(order[begin:]))
        return groups

    def _group(self, x: torch.Tensor, model: np.ndarray, rows: np.ndarray, members: np.ndarray) -> torch.Tensor:
        """Outputs (len(rows), T) of inputs x[rows] (model ids ``model[rows]`` among ``members``)."""
        r = self.layers[0][0].shape[0]
        whole = len(members) == r
        local = np.empty(r, dtype=np.int64)
        local[members] = np.arange(len(members))
        lm = local[model[rows]]
        counts = np.bincount(lm, minlength=len(members))
        m = int(counts.max())
        t = x.shape[1]
        order = np.argsort(lm, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.empty(len(rows), dtype=np.int64)
        slot[order] = np.arange(len(rows)) - np.repeat(starts, counts)
        flat = torch.as_tensor(lm * m + slot)  # position of each row in the padded (G, M) layout
        xr = x if len(rows) == x.shape[0] else x.index_select(0, torch.as_tensor(rows))
        padded = xr.new_zeros((len(members) * m, t, x.shape[-1])).index_copy(0, flat, xr)
        padded = padded.reshape(len(members), m * t, -1)
        sel = None if whole else torch.as_tensor(members)
        pick = (lambda v: v) if whole else (lambda v: v.index_select(0, sel))  # noqa: E731
        if self.mean is not None:
            padded = (padded - pick(self.mean)[:, None, :]) / pick(self.std)[:, None, :]
        h = padded
        for i, (w, b) in enumerate(self.layers):
            h = torch.baddbmm(pick(b), h, pick(w))
            if i < len(self.layers) - 1:
                h = self.activation(h)
            elif self.output is not None:
                h = self.output(h)
        return h.reshape(len(members) * m, t).index_select(0, flat)

    def __call__(self, states: torch.Tensor, model: np.ndarray) -> torch.Tensor:
        """states (N, T, 97), model (N,) in [0, R) -> (N, T) outputs (before any normalisation)."""
        model = np.asarray(model, dtype=np.int64)
        r = self.layers[0][0].shape[0]
        dtype = self.layers[0][0].dtype
        x = self.inputs(states).to(dtype)  # (N, T, d)
        groups = self.bucket_models(np.bincount(model, minlength=r))
        if len(groups) == 1:
            return self._group(x, model, np.arange(len(model)), groups[0])
        group_of = np.empty(r, dtype=np.int64)
        for g, members in enumerate(groups):
            group_of[members] = g
        gm = group_of[model]
        order = np.argsort(gm, kind="stable")
        bounds = np.searchsorted(gm[order], np.arange(len(groups) + 1))
        parts = [self._group(x, model, order[bounds[g]:bounds[g + 1]], members) for g, members in enumerate(groups)]
        inverse = torch.as_tensor(np.argsort(order, kind="stable"))
        return torch.cat(parts, dim=0).index_select(0, inverse)


class PartitionedMLP:
    """R models in several :class:`StackedMLP` (one per architecture and input space, e.g. learned
    features whose space cross-validation chose per run): each part evaluates its own models' rows."""

    def __init__(self, parts: Sequence[tuple[StackedMLP, np.ndarray]], n_models: int) -> None:
        self.parts = [(mlp, np.asarray(members, dtype=np.int64)) for mlp, members in parts]
        self.part_of = np.empty(n_models, dtype=np.int64)
        self.local = np.empty(n_models, dtype=np.int64)
        for p, (_, members) in enumerate(self.parts):
            self.part_of[members] = p
            self.local[members] = np.arange(len(members))

    def __call__(self, states: torch.Tensor, model: np.ndarray) -> torch.Tensor:
        """states (N, T, 97), model (N,) in [0, R) -> (N, T) outputs (before any normalisation)."""
        if len(self.parts) == 1:
            return self.parts[0][0](states, self.local[model])
        part = self.part_of[model]
        out = None
        for p, (mlp, _) in enumerate(self.parts):
            rows = np.flatnonzero(part == p)
            if len(rows) == 0:
                continue
            index = torch.as_tensor(rows)
            y = mlp(states.index_select(0, index), self.local[model[rows]])
            if out is None:
                out = y.new_zeros((len(model), states.shape[1]))
            out = out.index_copy(0, index, y)
        return out


def stack_learned_features(features: Sequence[Any]) -> tuple[PartitionedMLP, np.ndarray] | None:
    """The learned features of R runs evaluated together: one StackedMLP per architecture and input
    space (:class:`PartitionedMLP`), and their (R, 2) normalisers; None when they are not all
    :class:`LearnedFeature` of a :class:`FeatureNet` (callers fall back to one call per run)."""
    if not all(isinstance(f, LearnedFeature) and type(f.net) is FeatureNet for f in features):
        return None
    groups: dict[tuple, list[int]] = {}
    for i, f in enumerate(features):
        key = (f.space, tuple(f.indices), tuple(f.net.hidden), bool(f.net.standardise))
        groups.setdefault(key, []).append(i)
    act = lambda h: torch.nn.functional.leaky_relu(h, LEAKY_SLOPE)  # noqa: E731
    parts = []
    for members in groups.values():
        column = [features[i] for i in members]
        first = column[0]
        layers = [(torch.stack([f.net.layers[i].weight for f in column]),
                   torch.stack([f.net.layers[i].bias for f in column])) for i in range(len(first.net.layers))]
        mean = std = None
        if first.net.standardise:
            mean = torch.stack([f.net.input_mean for f in column])
            std = torch.stack([f.net.input_std for f in column])
        parts.append((StackedMLP(layers, act, first.inputs, mean, std), np.array(members)))
    return PartitionedMLP(parts, len(features)), np.array([f.normaliser for f in features])


class StackedLinearCost:
    """The state costs of R linear rewards over features of identical structure, evaluated together.

    Problem groups are as in :class:`SegmentedCost` (group i costed by ``rewards[i]``). Feature slot j
    of every reward must be either the same ground-truth feature (evaluated once for all rows) or a
    learned feature (stacked per architecture and space, :func:`stack_learned_features`); :meth:`build` returns None
    otherwise.
    """

    def __init__(self, slots: list[Any], weights: np.ndarray, group: np.ndarray, starts: np.ndarray,
                 goals: np.ndarray) -> None:
        self.slots, self.weights = slots, np.asarray(weights, dtype=np.float64)  # (R, F)
        self.group = np.asarray(group, dtype=np.int64)
        self.index = ProblemIndex(starts, goals)
        clash = self.group[self.index.first_of()] != self.group
        if clash.any():
            raise InvalidReward("StackedLinearCost: two problems of different groups have the same start and goal")

    @classmethod
    def build(cls, rewards: Sequence[LinearReward], starts: Sequence[np.ndarray],
              goals: Sequence[np.ndarray]) -> "StackedLinearCost | None":
        n_features = {len(r.features) for r in rewards}
        if len(n_features) != 1:
            return None
        slots: list[Any] = []
        for j in range(n_features.pop()):
            column = [r.features[j] for r in rewards]
            if all(isinstance(f, GroundTruthFeature) and f.name == column[0].name for f in column):
                slots.append(column[0])
                continue
            stacked = stack_learned_features(column)
            if stacked is None:
                return None
            slots.append(stacked)
        group = np.concatenate([np.full(len(s), i) for i, s in enumerate(starts)])
        return cls(slots, np.stack([r.weights for r in rewards]), group, np.concatenate(starts), np.concatenate(goals))

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        lead, tail = states.shape[:-2], states.shape[-2:]
        flat = states.reshape((-1,) + tuple(tail))
        model = self.group[self.index.lookup(flat)]
        total = None
        for j, slot in enumerate(self.slots):
            if isinstance(slot, tuple):
                mlp, norm = slot
                lo = torch.as_tensor(norm[model, 0], dtype=flat.dtype)[:, None]
                span = torch.as_tensor(np.maximum(norm[model, 1] - norm[model, 0], 1e-12), dtype=flat.dtype)[:, None]
                phi = (mlp(flat, model).to(flat.dtype) - lo) / span
            else:
                phi = slot.forward(flat)
            term = phi * torch.as_tensor(self.weights[model, j], dtype=flat.dtype)[:, None]
            total = term if total is None else total + term
        return total.reshape(tuple(lead) + (tail[0],))


def plan_many(costs: Sequence[Callable], starts: Sequence[np.ndarray], goals: Sequence[np.ndarray],
              objects: Sequence[np.ndarray], config: PlannerConfig, init: np.ndarray | None = None):
    """One planner call for several groups of problems, group i planned under ``costs[i]``.

    Returns the Plan of all problems (groups in order) and the group sizes.
    """
    sizes = [len(s) for s in starts]
    cost = costs[0] if len(costs) == 1 else SegmentedCost.of(costs, starts, goals)
    return plan_with(cost, starts, goals, objects, config, init), sizes


def planner_calls(starts: Sequence[np.ndarray], goals: Sequence[np.ndarray]) -> list[list[int]]:
    """Runs (run i: problems ``starts[i], goals[i]``) grouped into planner calls, usually one for all.

    :class:`ProblemIndex` identifies a problem by its start and goal, so two runs that share a
    start/goal pair cannot be planned in one call under their different costs; such runs go into
    different calls (greedily, in order). Pairs repeated within one run are fine.
    """
    calls: list[tuple[list[int], set[bytes]]] = []
    for i, (s, g) in enumerate(zip(starts, goals)):
        rows = np.concatenate([np.atleast_2d(s), np.atleast_2d(g)], axis=1).astype(np.float32)
        keys = {r.tobytes() for r in rows}
        for members, taken in calls:
            if not keys & taken:
                members.append(i)
                taken |= keys
                break
        else:
            calls.append(([i], set(keys)))
    return [members for members, _ in calls]


def plan_with(cost: Callable, starts: Sequence[np.ndarray], goals: Sequence[np.ndarray],
              objects: Sequence[np.ndarray], config: PlannerConfig, init: np.ndarray | None = None):
    """One planner call for the concatenated groups under one (multi-run) state cost
    (``init``: optional extra initial waypoints of every problem, :func:`ferl.planning.plan`)."""
    return plan(np.concatenate(starts), np.concatenate(goals), cost, np.concatenate(objects), config, init=init)


class WarmPlanner:
    """The planner of an IRL loop, which plans the same start/goal pairs at every iteration under a
    reward that changed by one gradient step: the first iteration plans cold with ``config``, each
    later one also starts from the previous iteration's plan of the same call and runs only
    ``warm_iterations`` iterations (0: every iteration cold, as the reference's TrajOpt calls).
    The straight-line initialisation stays in every call, and the planner returns the best iterate,
    so a plan is never worse than the previous plan under the new reward."""

    def __init__(self, config: PlannerConfig, warm_iterations: int) -> None:
        self.cold = config
        self.warm = replace(config, iterations=min(warm_iterations, config.iterations)) if warm_iterations else None
        self.previous: dict[int, np.ndarray] = {}

    def __call__(self, call: int, cost: Callable | Sequence[Callable], starts: Sequence[np.ndarray],
                 goals: Sequence[np.ndarray], objects: Sequence[np.ndarray]):
        """Plan of the concatenated groups of planner call ``call`` (``cost``: one state cost, or one
        per group) and the group sizes."""
        init = self.previous.get(call) if self.warm is not None else None
        config = self.cold if init is None else self.warm
        if callable(cost):
            result, sizes = plan_with(cost, starts, goals, objects, config, init), [len(v) for v in starts]
        else:
            result, sizes = plan_many(cost, starts, goals, objects, config, init)
        self.previous[call] = result.waypoints
        return result, sizes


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
    min_weight: float | None = None
    """If set, theta is clipped at this value after every step (e.g. 0: every feature a cost, as the
    reference's online FERL does); None: Alg. 2 as written."""
    average_last: int = 0
    """If > 0, the learned theta is the mean of the last ``average_last`` iterates (Polyak averaging,
    for an SGD that ends in a cycle); 0: the final iterate (Alg. 2 as written)."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    warm_iterations: int = 15
    """Planner iterations of every IRL iteration after the first, warm-started from the previous
    iteration's plans (:class:`WarmPlanner`); 0: every iteration plans cold (``planner.iterations``)."""

    def __post_init__(self) -> None:
        if not isinstance(self.warm_iterations, int) or self.warm_iterations < 0:
            raise InvalidReward(f"MaxEntConfig.warm_iterations: expected a non-negative integer, got {self.warm_iterations!r}")
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise InvalidReward(f"MaxEntConfig.iterations: expected a non-negative integer, got {self.iterations!r}")
        if not np.isfinite(self.lr) or self.lr <= 0:
            raise InvalidReward(f"MaxEntConfig.lr: expected a positive number, got {self.lr!r}")
        if not self.init_low <= self.init_high:
            raise InvalidReward(f"MaxEntConfig.init_low: must not exceed init_high, got {self.init_low} > {self.init_high}")
        if self.counts not in COUNTS:
            raise InvalidReward(f"MaxEntConfig.counts: expected one of {COUNTS}, got {self.counts!r}")
        if self.min_weight is not None and not np.isfinite(self.min_weight):
            raise InvalidReward(f"MaxEntConfig.min_weight: expected a finite number or None, got {self.min_weight!r}")
        if not isinstance(self.average_last, int) or not 0 <= self.average_last <= max(self.iterations, 0):
            raise InvalidReward(f"MaxEntConfig.average_last: expected an integer in [0, iterations], "
                                f"got {self.average_last!r}")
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
    scenes = [p.demos[0, 0, 91:97].copy() for p in problems]
    weights = [[t.copy()] for t in theta]
    grads: list[list[np.ndarray]] = [[] for _ in problems]
    samples: list[list[np.ndarray]] = [[] for _ in problems]
    starts, goals, objs = [s for s, _, _ in pairs], [g for _, g, _ in pairs], [o for _, _, o in pairs]
    calls = planner_calls(starts, goals)
    n_plans = sum(len(s) for s in starts)
    planner = WarmPlanner(config.planner, config.warm_iterations)
    for k in range(config.iterations):
        rewards = [LinearReward(p.features, t, o) for p, t, o in zip(problems, theta, scenes)]
        # D^theta: one optimal trajectory per demonstration start/goal pair, every run in one call
        d_thetas: list[np.ndarray] = [np.empty(0)] * len(problems)
        for c, call in enumerate(calls):
            rs, st, gl, ob = ([x[i] for i in call] for x in (rewards, starts, goals, objs))
            stacked = StackedLinearCost.build(rs, st, gl) if len(rs) > 1 else None
            result, sizes = planner(c, stacked if stacked is not None else [r.cost for r in rs], st, gl, ob)
            offsets = np.concatenate([[0], np.cumsum(sizes)])
            for j, i in enumerate(call):
                d_thetas[i] = result.states[offsets[j]:offsets[j + 1]]
        for i, p in enumerate(problems):
            counts = trajectory_counts(p.features, d_thetas[i], config.counts)
            g = maxent_gradient(demo_counts[i], counts)
            theta[i] = sferl_update(theta[i], g, config.lr)
            if config.min_weight is not None:
                theta[i] = np.maximum(theta[i], config.min_weight)
            grads[i].append(g)
            samples[i].append(counts)
            weights[i].append(theta[i].copy())
        if progress is not None:
            gn = float(np.mean([np.linalg.norm(gs[-1]) for gs in grads]))
            progress(f"{label}: iteration {k + 1}/{config.iterations}, {len(problems)} runs, "
                     f"{n_plans} plans, mean |grad| {gn:.3g}")
    out = []
    for i, p in enumerate(problems):
        info = {"learner": "offline_ferl", "seed": int(p.seed), "name": p.name, "n_demos": int(len(p.demos)),
                "config": config.to_dict()}
        final = np.mean(weights[i][-config.average_last:], axis=0) if config.average_last else theta[i]
        reward = LinearReward(p.features, final, scenes[i], info)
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
