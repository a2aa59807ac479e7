"""The three reward-learning metrics of Sec. 6.1.1 (used again in Sec. 7): exactly as the paper.

All models are compared through their **state costs** c(s) (the planner's convention, reward
r = -c; see :mod:`ferl.reward.linear`).

* **Reward Accuracy**: the model's rewards on the test states S_test, normalised to [0, 1], against
  the ground truth's, normalised likewise: MSE. (Min-max normalising r = -c equals 1 - the
  normalised c, so the MSE is the same whether computed on rewards or costs.)
* **Behavior Accuracy**: plan under the model for random start/goal pairs, evaluate the plans under
  the ground-truth reward and divide by the reward of the ground-truth optimum (both negative:
  ratio >= 1, closer to 1 is better). The ground-truth trajectory reward here is what the planner
  optimises under the ground truth: its feature costs *and* its efficiency term.
* **Test Probability**: the likelihood of ground-truth-optimal trajectories under the Boltzmann
  model of Eq. 7 with the model's reward, the integral replaced by a set of sampled trajectories
  for each start/goal pair (trajectories optimised for random objectives, the paper's footnote),
  rewards normalised as for Reward Accuracy (state costs mapped to [0, 1] by their min/max on
  S_test, R(tau) = -sum_t c_norm(s_t)), and the maximum-likelihood beta fitted per model.
  The optimal trajectory itself is part of the normalising set, so probabilities are in (0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

CostFn = Callable[[np.ndarray], np.ndarray]
"""A model's state cost in numpy: states (n, 97) -> (n,)."""

BETA_MAX = 100.0
"""Upper end of the beta search: a model that ranks every optimum first has its likelihood growing without
bound in beta; 100 (per unit of normalised trajectory reward) is far beyond every fitted value otherwise."""


def _vector(x: Any, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or len(a) == 0:
        raise ValueError(f"{what}: expected a non-empty 1-D array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: contains non-finite values")
    return a


def normalise01(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(v - lo) / (hi - lo), by default with the values' own min and max; a constant maps to 0."""
    v = np.asarray(values, dtype=np.float64)
    lo = float(np.min(v)) if lo is None else float(lo)
    hi = float(np.max(v)) if hi is None else float(hi)
    if not hi > lo:
        return np.zeros_like(v)
    return (v - lo) / (hi - lo)


# ---------------------------------------------------------------------------------------------
# Reward Accuracy
# ---------------------------------------------------------------------------------------------

def reward_accuracy(model_cost: np.ndarray, gt_cost: np.ndarray) -> float:
    """MSE between the model's and the ground truth's rewards on S_test, each normalised to [0, 1]."""
    m = _vector(model_cost, "model_cost")
    g = _vector(gt_cost, "gt_cost")
    if m.shape != g.shape:
        raise ValueError(f"model_cost: expected {g.shape} values (one per test state), got {m.shape}")
    return float(np.mean((normalise01(m) - normalise01(g)) ** 2))


# ---------------------------------------------------------------------------------------------
# Behavior Accuracy
# ---------------------------------------------------------------------------------------------

def behavior_ratios(model_plan_gt_cost: np.ndarray, gt_plan_gt_cost: np.ndarray) -> np.ndarray:
    """R_gt(tau_model) / R_gt(tau_gt) per start/goal pair (both rewards negative: ratio of costs)."""
    m = _vector(model_plan_gt_cost, "model_plan_gt_cost")
    g = _vector(gt_plan_gt_cost, "gt_plan_gt_cost")
    if m.shape != g.shape:
        raise ValueError(f"model_plan_gt_cost: expected {g.shape} values (one per pair), got {m.shape}")
    if np.any(g <= 0):
        raise ValueError("gt_plan_gt_cost: ground-truth costs must be positive (rewards negative) for a ratio")
    return m / g


@dataclass(frozen=True)
class BehaviorAccuracy:
    ratios: np.ndarray
    """(P,) reward ratio to the ground-truth optimum per start/goal pair."""

    @property
    def mean(self) -> float:
        return float(np.mean(self.ratios))


def behavior_accuracy(model_state_cost: Callable[[torch.Tensor], torch.Tensor], gt_state_cost: Callable,
                      starts: np.ndarray, goals: np.ndarray, objects: np.ndarray, config: Any,
                      gt_plan_cost: np.ndarray | None = None) -> BehaviorAccuracy:
    """Plan under the model for each (start, goal), evaluate under the ground truth, divide by the GT optimum.

    ``gt_plan_cost`` (P,): the ground-truth cost of the ground-truth optimum per pair, if already known
    (it does not depend on the model); planned here otherwise.
    """
    from ferl.planning import plan, trajectory_cost

    starts_t = torch.as_tensor(np.asarray(starts, dtype=np.float64))
    goals_t = torch.as_tensor(np.asarray(goals, dtype=np.float64))
    obj = torch.as_tensor(np.asarray(objects, dtype=np.float64))
    model_plan = plan(starts_t, goals_t, model_state_cost, obj, config)
    with torch.no_grad():
        model_gt = trajectory_cost(torch.as_tensor(model_plan.q), gt_state_cost, obj, config).numpy()
    if gt_plan_cost is None:
        gt_plan_cost = plan(starts_t, goals_t, gt_state_cost, obj, config).cost
    return BehaviorAccuracy(behavior_ratios(model_gt, gt_plan_cost))


# ---------------------------------------------------------------------------------------------
# Test Probability
# ---------------------------------------------------------------------------------------------

def boltzmann_log_prob(r_opt: np.ndarray, r_samples: np.ndarray, beta: float) -> np.ndarray:  # Eq. 7
    """log P(tau* | theta, beta) of Eq. 7 per pair, the integral over {tau*} + the pair's samples.

    ``r_opt`` (P,): R(tau*) per pair; ``r_samples`` (P, S): R of the pair's sampled trajectories.
    """
    r_opt = np.asarray(r_opt, dtype=np.float64)
    r_all = np.concatenate([r_opt[:, None], np.asarray(r_samples, dtype=np.float64)], axis=1)
    z = beta * r_all
    zmax = z.max(axis=1, keepdims=True)
    log_norm = zmax[:, 0] + np.log(np.exp(z - zmax).sum(axis=1))
    return beta * r_opt - log_norm


def fit_beta(r_opt: np.ndarray, r_samples: np.ndarray, beta_max: float = BETA_MAX, tol: float = 1e-6) -> float:
    """Maximum-likelihood beta in [0, beta_max] of the optima under Eq. 7.

    The negative log-likelihood is convex in beta (a log-sum-exp minus a linear term); its
    derivative sum_p (E_{softmax(beta R_p)}[R] - R*_p) is increasing, so bisection on it is exact.
    """
    r_opt = np.asarray(r_opt, dtype=np.float64)
    r_all = np.concatenate([r_opt[:, None], np.asarray(r_samples, dtype=np.float64)], axis=1)

    def dnll(beta: float) -> float:
        z = beta * r_all
        w = np.exp(z - z.max(axis=1, keepdims=True))
        w /= w.sum(axis=1, keepdims=True)
        return float(np.sum((w * r_all).sum(axis=1) - r_opt))

    if dnll(0.0) >= 0.0:
        return 0.0
    if dnll(beta_max) <= 0.0:
        return float(beta_max)
    lo, hi = 0.0, float(beta_max)
    while hi - lo > tol * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        if dnll(mid) < 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class TestProbability:
    __test__ = False  # not a pytest class

    beta: float
    """Maximum-likelihood rationality coefficient of this model."""
    log_probs: np.ndarray
    """(P,) log P(tau* | model, beta) per start/goal pair."""

    @property
    def probs(self) -> np.ndarray:
        return np.exp(self.log_probs)

    @property
    def mean(self) -> float:
        """Mean probability of the ground-truth-optimal trajectories (the paper's plotted value)."""
        return float(np.mean(self.probs))

    @property
    def mean_log(self) -> float:
        return float(np.mean(self.log_probs))


def test_probability(r_opt: np.ndarray, r_samples: np.ndarray, beta_max: float = BETA_MAX) -> TestProbability:
    """Test Probability from trajectory rewards: ML beta, then Eq. 7 per pair."""
    r_opt = _vector(r_opt, "r_opt")
    r_samples = np.asarray(r_samples, dtype=np.float64)
    if r_samples.ndim != 2 or r_samples.shape[0] != len(r_opt) or r_samples.shape[1] < 1:
        raise ValueError(f"r_samples: expected shape ({len(r_opt)}, S >= 1), got {r_samples.shape}")
    if not np.all(np.isfinite(r_samples)):
        raise ValueError("r_samples: contains non-finite values")
    beta = fit_beta(r_opt, r_samples, beta_max)
    return TestProbability(beta, boltzmann_log_prob(r_opt, r_samples, beta))


test_probability.__test__ = False  # type: ignore[attr-defined]


def normalised_trajectory_rewards(model_cost: CostFn, trajectories: np.ndarray, test_states: np.ndarray) -> np.ndarray:
    """R(tau) = -sum_t c_norm(s_t), c_norm = the model's state cost min-max normalised on S_test.

    ``trajectories`` (..., T, 97) -> (...).
    """
    lo_hi = model_cost(np.asarray(test_states, dtype=np.float64))
    lo, hi = float(np.min(lo_hi)), float(np.max(lo_hi))
    traj = np.asarray(trajectories, dtype=np.float64)
    c = np.asarray(model_cost(traj.reshape(-1, traj.shape[-1])), dtype=np.float64).reshape(traj.shape[:-1])
    return -normalise01(c, lo, hi).sum(axis=-1)


RANDOM_OBJECTIVE_FEATURES = ("table", "coffee", "laptop", "human", "proxemics")
"""Features of the random objectives that produce the Test Probability samples."""


def sample_trajectories(starts: np.ndarray, goals: np.ndarray, objects: np.ndarray, n_samples: int, config: Any,
                        seed: int = 0, weight_range: float = 10.0,
                        features: tuple[str, ...] = RANDOM_OBJECTIVE_FEATURES,
                        progress: Callable[[str], None] | None = None,
                        objectives: Sequence[int] | None = None) -> np.ndarray:
    """(P, S, T, 97) trajectories per start/goal pair, each optimal for a random objective.

    ``objectives``: only these of the ``n_samples`` objectives (the same trajectories as in the full
    set: the pieces of a set split over workers concatenate to it).

    The paper's footnote: "we sampled random objectives given by linear combinations of various
    features, and optimized them with TrajOpt". Here objective (p, j) has cost weights
    U(-weight_range, weight_range) on each normalised ground-truth feature of ``features``
    (negative weights seek a feature, so the set is diverse); sample j of every pair is planned in
    one call.
    """
    from ferl.planning import plan
    from ferl.reward.linear import GroundTruthFeature
    from ferl.reward.maxent import RowLinearCost

    starts, goals = np.atleast_2d(starts), np.atleast_2d(goals)
    if not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples: expected a positive integer, got {n_samples!r}")
    feats = tuple(GroundTruthFeature(f) for f in features)
    rng = np.random.default_rng(seed)
    weights = rng.uniform(-weight_range, weight_range, size=(n_samples, len(starts), len(feats)))
    out = []
    todo = range(n_samples) if objectives is None else [int(j) for j in objectives]
    if any(not 0 <= j < n_samples for j in todo):
        raise ValueError(f"objectives: expected indices in [0, {n_samples}), got {list(todo)!r}")
    for k, j in enumerate(todo):
        cost = RowLinearCost(feats, weights[j], starts, goals)
        out.append(plan(starts, goals, cost, np.array(objects, dtype=np.float64), config).states)
        if progress is not None and (k + 1) % max(1, len(todo) // 10) == 0:
            progress(f"test-probability samples: {k + 1}/{len(todo)} objectives x {len(starts)} pairs")
    return np.stack(out, axis=1)
