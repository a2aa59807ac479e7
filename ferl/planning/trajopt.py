"""Batched, differentiable trajectory optimisation: the project's replacement for TrajOpt.

The reference plans with TrajOpt (REFERENCE_NOTES §4): ``K = 5`` waypoints from the start to the
goal over ``T = 20 s``, a joint-velocity cost with weight 0.22, every feature cost integrated along
each segment and weighted by the segment's joint-space length, the table as a constraint, 50
iterations from a straight-line seed, and the result upsampled to 41 waypoints (dt = 0.5 s).

Here the same problem is solved by projected L-BFGS (or Adam) on the free waypoints, for many
start/goal pairs and several initialisations at once (one batch of ``B * n_inits`` independent
problems), with gradients through the torch forward kinematics (:mod:`ferl.state_torch`).
The objective of a trajectory ``q_0 .. q_{T-1}`` is

    J(q) = w_e (T-1)/(K-1) sum_t ||q_{t+1} - q_t||^2                      (efficiency)
         + sum_t ||q_{t+1} - q_t|| (c(s_t) + c(s_{t+1})) / 2               (feature line integral)
         + w_table sum_{t, links} (s softplus((z_min - z_link(s_t)) / s))^2  (table barrier)
         [+ w_goal ||EE(q_{T-1}) - goal_xyz||                             (goal position, optional)]

with ``c`` the per-state cost of the reward (``state_cost``), ``z_min = TABLE_Z + margin`` and
s = 2 mm (``table="constraint"``: the squared hinge ``max(0, z_min - z)^2`` instead); the
feature term runs over every ``feature_stride``-th state (and the last; 21 of 41 by default).
The ``(T-1)/(K-1)`` factor makes the efficiency term the same number on the ``K`` waypoints
(where it is exactly TrajOpt's ``joint_vel`` cost) and on any piecewise-linear upsampling of them;
the feature term is a line integral and so is likewise (up to quadrature) resolution independent.
The planner evaluates ``J`` on the upsampled trajectory, i.e. each feature cost is integrated with
``(n_upsampled - 1)/((K - 1) feature_stride) = 5`` trapezoid steps per segment (the reference: 4
right-endpoint samples), and the table constraint is imposed at all 41 states.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from typing import Callable, Literal

import numpy as np
import torch

from ferl.errors import FerlError
from ferl.planning.optim import adam, lbfgs
from ferl.robot.jaco import LIMITED, LOWER, N_JOINTS, UPPER
from ferl.state import EE_POSITION, make_states
from ferl.state_torch import link_heights, make_states_torch
from ferl.world.scene import TABLE_Z

StateCost = Callable[[torch.Tensor], torch.Tensor]
"""Raw states (..., T, 97) -> per-waypoint cost (..., T); differentiable (torch).

The planner calls it on whole trajectories of any subset of its problems (every
``feature_stride``-th state: T = 21 by default), in the optimisation dtype; the first and last rows
are always exactly the problem's start and goal configurations."""

TABLE_MODES = ("constraint", "barrier", "none")
_INTEGERS = ("n_waypoints", "n_upsampled", "feature_stride", "iterations", "memory", "n_inits", "seed", "stall_window")
_FINITE = ("horizon_s", "lr", "lr_final", "max_step", "tol", "stall_tol", "prune_at", "init_std", "efficiency_weight",
           "table_margin", "table_weight", "feasibility_tol", "goal_weight", "limit_tolerance")
_POSITIVE = ("horizon_s", "lr", "max_step")


class PlannerInputError(FerlError, ValueError):
    """A planning problem or configuration that cannot be planned (names the field and the problem)."""


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of the trajectory optimiser (defaults: the reference's TrajOpt problem)."""

    horizon_s: float = 20.0
    """Duration of the trajectory (s); waypoints are equally spaced in time."""
    n_waypoints: int = 5
    """Waypoints K of the optimised trajectory, *including* the fixed start and goal (the reference's
    TrajOpt ``n_steps = 5``): K - 2 = 3 free waypoints (K - 1 when ``goal_xyz`` frees the goal)."""
    n_upsampled: int = 41
    """Waypoints of the returned trajectory (linear interpolation in joint space; dt = 0.5 s)."""
    feature_stride: int = 2
    """The state cost is evaluated on every ``feature_stride``-th state of a trajectory (and its last
    one) for the feature line integral: 21 of the 41 upsampled states by default (the reference's
    TrajOpt: 17 per trajectory). Planning time with learned features is about proportional to the
    number of such states; efficiency and table terms always use every state."""
    iterations: int = 50
    """Optimiser iterations (L-BFGS: one line search, usually one cost + gradient evaluation)."""
    optimizer: Literal["lbfgs", "adam"] = "lbfgs"
    """``lbfgs``: projected L-BFGS with Armijo backtracking (:func:`ferl.planning.optim.lbfgs`);
    ``adam``: projected Adam with cosine decay (slower to converge; kept for comparison)."""
    memory: int = 8
    """L-BFGS curvature pairs."""
    tol: float = 1e-9
    """L-BFGS: a problem whose cost decreased by less than ``tol * (1 + |cost|)`` in a quasi-Newton
    step is converged (no longer evaluated)."""
    stall_window: int = 5
    """L-BFGS: a problem whose cost decreased by at most ``stall_tol * (1 + |cost|)`` over its last
    ``stall_window`` iterations is converged (no longer evaluated; 0: never). Measured on the
    planner benchmark, such problems would have gained about 1e-6 (relative) in the remaining
    iterations."""
    stall_tol: float = 1e-5
    prune_at: float = 0.2
    """After this fraction of the iterations only the better half of each problem's initialisations
    is optimised further (1.0: never prune)."""
    max_step: float = 0.5
    """L-BFGS: largest change of any joint angle in one step (rad)."""
    lr: float = 0.1
    """Adam step size (rad), decayed by a cosine schedule to ``lr * lr_final``."""
    lr_final: float = 0.02
    """Adam: final step size as a fraction of ``lr``."""
    n_inits: int = 4
    """Initialisations per problem: the straight line plus ``n_inits - 1`` smooth detours."""
    init_std: float = 0.6
    """Standard deviation (rad) of the detours' mid-trajectory joint offsets (also random shooting's)."""
    efficiency_weight: float = 0.22
    """Weight of the joint-velocity (efficiency) cost, TrajOpt's ``joint_vel`` coefficient."""
    table_margin: float = 0.03
    """Every link origin stays ``table_margin`` m above the table surface (``TABLE_Z``). The lowest
    link origin of the published demonstrations is 4.5 cm above the table, so 3 cm admits them all."""
    table: Literal["constraint", "barrier", "none"] = "barrier"
    """``constraint``: exterior quadratic penalty ``table_weight * sum max(0, z_min - z)^2`` (smooth
    enough for L-BFGS; at convergence the violation is of the order of micrometres);
    ``barrier``: its infinitely smooth version ``table_weight * sum (s softplus((z_min - z) / s))^2``,
    s = 2 mm, which already pushes a little within a few mm above the limit; ``none``: no table term.
    (TrajOpt's exact l1 penalty ``max(0, z_min - z)`` stalls gradient methods on the boundary.)
    The barrier is the default: being smooth, L-BFGS converges better with it, so that its plans
    are better even when judged by the ``constraint`` objective (see the README)."""
    table_weight: float = 1e4
    """Penalty weight (per m^2 of violation), per state and link."""
    feasibility_tol: float = 0.002
    """A plan is ``feasible`` when no link origin is more than this (m) below ``z_min`` (the quadratic
    penalty leaves violations of micrometres at convergence, up to ~1 mm after 50 iterations under a
    strong pull towards the table)."""
    goal_weight: float = 35.0
    """Weight of ``||EE - goal_xyz||`` when a goal position is given (TrajOpt's ``pos_coeffs``)."""
    limit_tolerance: float = math.radians(1.0)
    """Start/goal may exceed the hardware limits of joints 2, 4, 6 by this much (rad); some recorded
    demonstrations end up to 0.33 deg outside. Free waypoints are always projected into the limits."""
    device: str = "cpu"
    """Torch device of the optimisation (``cpu``, ``cuda``, ``cuda:1``); the state cost is called
    on states of that device (ground-truth costs run anywhere; a learned reward's networks must be
    on it). Results are numpy either way."""
    dtype: Literal["float64", "float32"] = "float32"
    """Precision of the optimisation (FK, features, gradients); returned costs are float64."""
    seed: int = 0
    """Seed of the perturbed initialisations (the same offsets for every problem)."""

    def __post_init__(self) -> None:
        def bad(name: str, msg: str) -> PlannerInputError:
            return PlannerInputError(f"{msg}, got {getattr(self, name)!r}", field=f"PlannerConfig.{name}")

        for name in _INTEGERS:
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
                raise bad(name, "expected an integer")
        if self.n_waypoints < 2:
            raise bad("n_waypoints", "expected at least 2 (start and goal)")
        if self.n_upsampled < self.n_waypoints:
            raise bad("n_upsampled", f"expected at least n_waypoints = {self.n_waypoints}")
        if self.feature_stride < 1:
            raise bad("feature_stride", "expected >= 1")
        if self.iterations < 0:
            raise bad("iterations", "expected >= 0")
        if self.n_inits < 1:
            raise bad("n_inits", "expected >= 1")
        for name in _FINITE:
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating)) or isinstance(v, bool) or not math.isfinite(v):
                raise bad(name, "expected a finite number")
            if name in _POSITIVE and v <= 0:
                raise bad(name, "expected > 0")
            if name != "table_margin" and v < 0:
                raise bad(name, "expected >= 0")
        if self.memory < 1:
            raise bad("memory", "expected >= 1")
        if self.stall_window < 0:
            raise bad("stall_window", "expected >= 0")
        if self.optimizer not in ("lbfgs", "adam"):
            raise bad("optimizer", "expected 'lbfgs' or 'adam'")
        if self.table not in TABLE_MODES:
            raise bad("table", f"expected one of {TABLE_MODES}")
        if self.dtype not in ("float64", "float32"):
            raise bad("dtype", "expected 'float64' or 'float32'")
        if not isinstance(self.device, str) or not (self.device == "cpu" or re.fullmatch(r"cuda(:\d+)?", self.device)):
            raise bad("device", "expected 'cpu', 'cuda' or 'cuda:N'")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise bad("device", "CUDA is not available on this machine (torch.cuda.is_available() is False)")

    @property
    def dt(self) -> float:
        """Time between upsampled waypoints (s)."""
        return self.horizon_s / (self.n_upsampled - 1)

    @property
    def z_min(self) -> float:
        """Lowest allowed height of a link origin (m)."""
        return TABLE_Z + self.table_margin

    @property
    def torch_dtype(self) -> torch.dtype:
        return torch.float64 if self.dtype == "float64" else torch.float32

    @property
    def torch_device(self) -> torch.device:
        return torch.device(self.device)


@dataclass(frozen=True)
class Plan:
    """Optimised trajectories of B planning problems (numpy, float64)."""

    q: np.ndarray
    """(B, n_upsampled, 7) joint angles, equally spaced in time over ``horizon_s``."""
    states: np.ndarray
    """(B, n_upsampled, 97) raw states of ``q`` with each problem's objects."""
    cost: np.ndarray
    """(B,) objective ``trajectory_cost`` of ``q`` (float64)."""
    waypoints: np.ndarray
    """(B, K, 7) the optimised waypoints (``q`` = ``upsample(waypoints)``)."""
    history: np.ndarray
    """(B, iterations) best cost found so far after each iteration (non-increasing)."""
    initial_cost: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(B,) best cost among the initialisations, before the first step."""
    feasible: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """(B,) every link origin of every non-endpoint state at least ``z_min - feasibility_tol`` high."""
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(n_upsampled,) time of each waypoint of ``q`` (s)."""

    def __len__(self) -> int:
        return len(self.q)


# ---------------------------------------------------------------------------------------------
# Upsampling and the objective


def interpolation_weights(k: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Upsampling of k waypoints to n, linear in time: (n,) index ``i0`` and weight ``frac`` with
    sample t = (1 - frac_t) w[i0_t] + frac_t w[i0_t + 1] (i0 + 1 is clipped for k = 1)."""
    t = np.linspace(0.0, k - 1, n)
    i0 = np.minimum(np.floor(t).astype(int), k - 2) if k > 1 else np.zeros(n, int)
    return i0, t - i0


def interpolation_matrix(k: int, n: int) -> np.ndarray:
    """(n, k) matrix M with ``M @ waypoints`` the linear-in-time upsampling of k waypoints to n."""
    i0, frac = interpolation_weights(k, n)
    m = np.zeros((n, k))
    m[np.arange(n), i0] = 1.0 - frac
    if k > 1:
        m[np.arange(n), i0 + 1] += frac
    return m


class _Upsample:
    """Torch upsampling of waypoints (..., k, 7) to (..., n, 7) by gathering the two neighbours of
    each sample, element-wise: unlike a matmul (whose GEMM kernels round a row differently with the
    shape of the batch), forward and backward give every problem the same bits in any batch."""

    def __init__(self, k: int, n: int, dtype: torch.dtype, device: torch.device | str = "cpu") -> None:
        i0, frac = interpolation_weights(k, n)
        self.i0 = torch.as_tensor(i0, device=device)
        self.i1 = torch.as_tensor(np.minimum(i0 + 1, k - 1), device=device)
        self.w1 = torch.as_tensor(frac, dtype=dtype, device=device)[:, None]
        self.w0 = torch.as_tensor(1.0 - frac, dtype=dtype, device=device)[:, None]

    def __call__(self, waypoints: torch.Tensor) -> torch.Tensor:
        return waypoints[..., self.i0, :] * self.w0 + waypoints[..., self.i1, :] * self.w1


def upsample(waypoints, n_upsampled: int = 41):
    """Linear interpolation in joint space of waypoints (..., K, 7), equally spaced in time, to
    (..., n_upsampled, 7); numpy in, numpy out; torch in, torch out (differentiable).

    When ``(n_upsampled - 1)`` is a multiple of ``(K - 1)`` the waypoints are among the results.
    """
    if isinstance(waypoints, torch.Tensor):
        if waypoints.ndim < 2 or waypoints.shape[-1] != N_JOINTS:
            raise PlannerInputError(f"waypoints: expected shape (..., K, 7), got {tuple(waypoints.shape)}")
        return _Upsample(waypoints.shape[-2], n_upsampled, waypoints.dtype, waypoints.device)(waypoints)
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim < 2 or w.shape[-1] != N_JOINTS:
        raise PlannerInputError(f"waypoints: expected shape (..., K, 7), got {w.shape}")
    return np.matmul(interpolation_matrix(w.shape[-2], n_upsampled), w)


def efficiency_cost(q: torch.Tensor, config: PlannerConfig) -> torch.Tensor:
    """w_e (T-1)/(K-1) sum_t ||q_{t+1} - q_t||^2 of q (..., T, 7) -> (...): TrajOpt's joint_vel cost."""
    steps = q.shape[-2] - 1
    scale = config.efficiency_weight * steps / (config.n_waypoints - 1)
    return scale * ((q[..., 1:, :] - q[..., :-1, :]) ** 2).sum((-1, -2))


def feature_cost(q: torch.Tensor, per_state: torch.Tensor) -> torch.Tensor:
    """sum_t ||q_{t+1} - q_t|| (c_t + c_{t+1}) / 2: state costs (..., T) integrated along q (..., T, 7)."""
    seg = torch.sqrt(((q[..., 1:, :] - q[..., :-1, :]) ** 2).sum(-1) + 1e-12)
    return (seg * 0.5 * (per_state[..., 1:] + per_state[..., :-1])).sum(-1)


def table_cost(states: torch.Tensor, config: PlannerConfig) -> torch.Tensor:
    """Penalty of link origins below ``z_min`` over states (..., T, 97) -> (...)."""
    if config.table == "none":
        return states.new_zeros(states.shape[:-2])
    violation = config.z_min - link_heights(states)
    if config.table == "constraint":
        pen = violation.clamp(min=0.0) ** 2
    else:
        s = 0.002
        pen = (s * torch.nn.functional.softplus(violation / s)) ** 2
    return config.table_weight * pen.sum((-1, -2))


def goal_cost(states: torch.Tensor, goal_xyz: torch.Tensor, config: PlannerConfig) -> torch.Tensor:
    """w_goal ||EE(q_{T-1}) - goal_xyz|| of states (..., T, 97) and targets (..., 3) -> (...)."""
    d = states[..., -1, EE_POSITION] - goal_xyz
    return config.goal_weight * torch.sqrt((d**2).sum(-1) + 1e-12)


def _call_state_cost(state_cost: StateCost, states: torch.Tensor) -> torch.Tensor:
    c = state_cost(states)
    if not isinstance(c, torch.Tensor):
        raise PlannerInputError(f"state_cost: expected a torch.Tensor, got {type(c).__name__}")
    if c.shape != states.shape[:-1]:
        raise PlannerInputError(
            f"state_cost: states of shape {tuple(states.shape)} must give costs of shape "
            f"{tuple(states.shape[:-1])}, got {tuple(c.shape)}")
    return c.to(states.dtype)


def feature_rows(t: int, stride: int) -> list[int]:
    """Indices of the states of a T-state trajectory at which the state cost is evaluated."""
    rows = list(range(0, t, stride))
    return rows if rows[-1] == t - 1 else rows + [t - 1]


def cost_terms(q: torch.Tensor, states: torch.Tensor, state_cost: StateCost, config: PlannerConfig,
               goal_xyz: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The objective's terms (each (...,)) of trajectories q (..., T, 7) with their states (..., T, 97)."""
    t, stride = q.shape[-2], config.feature_stride
    if stride > 1 and (t - 1) % stride == 0:
        q_f, states_f = q[..., ::stride, :], states[..., ::stride, :]
    elif stride > 1 and t > 2:
        rows = feature_rows(t, stride)
        q_f, states_f = q[..., rows, :], states[..., rows, :]
    else:
        q_f, states_f = q, states
    terms = {
        "efficiency": efficiency_cost(q, config),
        "features": feature_cost(q_f, _call_state_cost(state_cost, states_f)),
        "table": table_cost(states, config),
    }
    if goal_xyz is not None:
        terms["goal"] = goal_cost(states, goal_xyz, config)
    return terms


def trajectory_cost(q: torch.Tensor, state_cost: StateCost, objects, config: PlannerConfig = PlannerConfig(),
                    goal_xyz=None) -> torch.Tensor:
    """Objective J (see the module docstring) of trajectories q (B, T, 7) -> (B,); differentiable.

    ``objects``: (6,) or (B, 6) object centres; ``goal_xyz``: optional (3,) or (B, 3) EE target.
    """
    if not isinstance(q, torch.Tensor):
        raise PlannerInputError(f"q: expected a torch.Tensor, got {type(q).__name__}")
    if q.ndim != 3 or q.shape[-1] != N_JOINTS or q.shape[1] < 2:
        raise PlannerInputError(f"q: expected shape (B, T >= 2, 7), got {tuple(q.shape)}")
    b = q.shape[0]
    obj = _as_batch(objects, b, 6, "objects", q.dtype)[:, None, :]
    states = make_states_torch(q, obj)
    gx = None if goal_xyz is None else _as_batch(goal_xyz, b, 3, "goal_xyz", q.dtype)
    return sum(cost_terms(q, states, state_cost, config, gx).values())


def _as_batch(x, b: int, width: int, name: str, dtype: torch.dtype) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().to(dtype)
    else:
        try:
            t = torch.tensor(np.array(x, dtype=np.float64), dtype=dtype)
        except (TypeError, ValueError):
            raise PlannerInputError(f"{name}: expected numbers of shape ({width},) or ({b}, {width})") from None
    if t.ndim == 1:
        t = t.expand(b, width) if t.shape[0] == width else t
    if t.shape != (b, width):
        raise PlannerInputError(f"{name}: expected shape ({width},) or ({b}, {width}), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise PlannerInputError(f"{name}: contains non-finite values")
    return t


# ---------------------------------------------------------------------------------------------
# Problems, initialisations


@dataclass(frozen=True)
class _Problem:
    start: np.ndarray  # (B, 7)
    goal: np.ndarray  # (B, 7)
    objects: np.ndarray  # (B, 6)
    goal_xyz: np.ndarray | None  # (B, 3)


def _check_configs(x, name: str, config: PlannerConfig) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise PlannerInputError(f"{name}: expected joint angles (7,) or (B, 7), got {type(x).__name__}") from None
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != N_JOINTS or a.shape[0] < 1:
        raise PlannerInputError(f"{name}: expected shape (7,) or (B, 7), got {np.shape(x)}")
    bad = ~np.isfinite(a)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise PlannerInputError(f"{name}: non-finite joint angle at problem {row}, joint {col + 1}")
    tol = config.limit_tolerance
    out = (a < LOWER - tol) | (a > UPPER + tol)
    out[:, ~LIMITED] = False
    if out.any():
        row, col = np.argwhere(out)[0]
        raise PlannerInputError(
            f"{name}: joint {col + 1} of problem {row} is {math.degrees(a[row, col]):.2f} deg, outside its "
            f"hardware limits [{math.degrees(LOWER[col]):.1f}, {math.degrees(UPPER[col]):.1f}] deg")
    return a


def _problem(start, goal, objects, goal_xyz, config: PlannerConfig) -> _Problem:
    s = _check_configs(start, "start", config)
    g = _check_configs(goal, "goal", config)
    b = max(len(s), len(g))
    if len(s) != len(g) and 1 not in (len(s), len(g)):
        raise PlannerInputError(f"start and goal: different numbers of problems ({len(s)} and {len(g)})")
    s, g = np.broadcast_to(s, (b, 7)).copy(), np.broadcast_to(g, (b, 7)).copy()
    obj = _as_batch(objects, b, 6, "objects", torch.float64).numpy().copy()
    gx = None if goal_xyz is None else _as_batch(goal_xyz, b, 3, "goal_xyz", torch.float64).numpy().copy()
    return _Problem(s, g, obj, gx)


def straight_line(start, goal, config: PlannerConfig = PlannerConfig()) -> np.ndarray:
    """(B, K, 7) waypoints equally spaced on the joint-space segment from start to goal."""
    p = _problem(start, goal, np.zeros(6), None, config)
    a = np.linspace(0.0, 1.0, config.n_waypoints)[None, :, None]
    return p.start[:, None, :] + a * (p.goal - p.start)[:, None, :]


def detour_offsets(config: PlannerConfig) -> np.ndarray:
    """(n_inits, K, 7) offsets added to the straight line: zero, then smooth bumps sin(pi t) d,
    d ~ N(0, init_std^2 I) from ``config.seed``; the same for every problem (so a problem's plan does
    not depend on the batch it is planned in)."""
    rng = np.random.default_rng(config.seed)
    d = rng.normal(0.0, config.init_std, size=(config.n_inits - 1, N_JOINTS))
    bump = np.sin(np.pi * np.linspace(0.0, 1.0, config.n_waypoints))
    bump[[0, -1]] = 0.0
    offsets = bump[None, :, None] * d[:, None, :]
    return np.concatenate([np.zeros((1, config.n_waypoints, N_JOINTS)), offsets])


def _limits(dtype: torch.dtype, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(7,) lower and upper bounds: hardware limits of joints 2, 4, 6, infinite for the others."""
    lo = np.where(LIMITED, LOWER, -np.inf)
    hi = np.where(LIMITED, UPPER, np.inf)
    return torch.as_tensor(lo, dtype=dtype, device=device), torch.as_tensor(hi, dtype=dtype, device=device)


class _Evaluator:
    """J of the free variables (n, D) of problems ``idx`` of the flattened (B * n_inits) batch."""

    def __init__(self, problem: _Problem, n_inits: int, state_cost: StateCost, config: PlannerConfig):
        dt, dev = config.torch_dtype, config.torch_device
        self.config, self.state_cost = config, state_cost
        k = config.n_waypoints
        self.free_goal = problem.goal_xyz is not None
        rep = lambda a: torch.as_tensor(np.repeat(a, n_inits, axis=0), dtype=dt, device=dev)  # noqa: E731
        self.start = rep(problem.start)[:, None, :]
        self.goal = rep(problem.goal)[:, None, :]
        self.objects = rep(problem.objects)[:, None, :]
        self.goal_xyz = None if problem.goal_xyz is None else rep(problem.goal_xyz)
        self.n_free = k - 1 if self.free_goal else k - 2
        self.upsample = _Upsample(k, config.n_upsampled, dt, dev)

    def waypoints(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """(n, K, 7) waypoints of free variables x (n, n_free * 7)."""
        parts = [self.start[idx], x.reshape(len(idx), self.n_free, N_JOINTS)]
        if not self.free_goal:
            parts.append(self.goal[idx])
        return torch.cat(parts, dim=1)

    def __call__(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        q = self.upsample(self.waypoints(x, idx))  # (n, T, 7)
        states = make_states_torch(q, self.objects[idx])
        gx = None if self.goal_xyz is None else self.goal_xyz[idx]
        return sum(cost_terms(q, states, self.state_cost, self.config, gx).values())


def _finish(problem: _Problem, waypoints: np.ndarray, history: np.ndarray, initial: np.ndarray,
            state_cost: StateCost, config: PlannerConfig) -> Plan:
    """Plan of the chosen (B, K, 7) waypoints, with states and cost in float64."""
    q = upsample(waypoints, config.n_upsampled)
    states = make_states(q, problem.objects[:, None, :])
    c64 = replace(config, dtype="float64")
    dev = config.torch_device
    with torch.no_grad():
        qt, st = torch.as_tensor(q, device=dev), torch.as_tensor(states, device=dev)
        heights = link_heights(st[:, 1:-1]).cpu().numpy()
        gx = None if problem.goal_xyz is None else torch.as_tensor(problem.goal_xyz, device=dev)
        cost = sum(cost_terms(qt, st, state_cost, c64, gx).values()).cpu().numpy()
    feasible = np.all(heights >= config.z_min - config.feasibility_tol, axis=(-1, -2))
    if config.table == "none":
        feasible = np.ones(len(q), bool)
    return Plan(q=q, states=states, cost=cost, waypoints=waypoints, history=history, initial_cost=initial,
                feasible=feasible, times=np.linspace(0.0, config.horizon_s, config.n_upsampled))


# ---------------------------------------------------------------------------------------------
# The planner and a random-shooting baseline


def _pruner(b: int, n_inits: int, config: PlannerConfig):
    """After ``prune_at * iterations`` iterations keep optimising only each problem's best
    ``ceil(n_inits / 2)`` initialisations (the others keep their best point so far)."""
    at = int(config.prune_at * config.iterations)
    keep = -(-n_inits // 2)
    if n_inits == 1 or config.prune_at >= 1.0:
        return None

    def prune(it: int, f: torch.Tensor, running: torch.Tensor) -> torch.Tensor:
        if it != at:
            return running
        rank = f.reshape(b, n_inits).argsort(1).argsort(1).reshape(-1)
        return running & (rank < keep)

    return prune


def _warm_starts(init, b: int, config: PlannerConfig) -> np.ndarray:
    """(B, J, K, 7) extra initial waypoints from ``init`` (B, K, 7) or (B, J, K, 7)."""
    a = np.asarray(init, dtype=np.float64)
    k = config.n_waypoints
    if a.ndim == 3:
        a = a[:, None]
    if a.ndim != 4 or a.shape[0] != b or a.shape[2:] != (k, N_JOINTS):
        raise PlannerInputError(f"init: expected shape ({b}, {k}, 7) or ({b}, J, {k}, 7), got {np.shape(init)}")
    if not np.all(np.isfinite(a)):
        raise PlannerInputError("init: contains non-finite values")
    return a


def plan(start, goal, state_cost: StateCost, objects, config: PlannerConfig = PlannerConfig(),
         goal_xyz=None, init=None) -> Plan:
    """Optimal trajectories from ``start`` to ``goal`` ((7,) or (B, 7) each) under ``state_cost``.

    ``objects``: (6,) or (B, 6) object centres written into the states; ``goal_xyz``: optional EE
    target (3,) or (B, 3), which frees the goal waypoint (initialised at ``goal``) and adds
    ``goal_weight * ||EE - goal_xyz||``; ``init``: optional extra initial waypoints (B, K, 7) or
    (B, J, K, 7), e.g. the previous plan's ``waypoints`` when the reward changed a little (their
    start and goal rows are ignored). All problems and their ``n_inits`` (+ J) initialisations are
    optimised together (one batch of independent problems); per problem the best iterate of the
    best initialisation is returned, so a warm start is never worse than its ``init``.
    """
    if not callable(state_cost):
        raise PlannerInputError(f"state_cost: expected a callable, got {type(state_cost).__name__}")
    problem = _problem(start, goal, objects, goal_xyz, config)
    dt = config.torch_dtype
    b = len(problem.start)
    init_w = straight_line(problem.start, problem.goal, config)[:, None] + detour_offsets(config)[None]
    if init is not None:
        init_w = np.concatenate([init_w, _warm_starts(init, b, config)], axis=1)
    n_i = init_w.shape[1]
    evaluate = _Evaluator(problem, n_i, state_cost, config)
    free = slice(1, 1 + evaluate.n_free)
    x0 = torch.as_tensor(init_w[:, :, free].reshape(b * n_i, -1), dtype=dt, device=config.torch_device)
    lo, hi = (v.repeat(evaluate.n_free) for v in _limits(dt, config.torch_device))
    if config.optimizer == "lbfgs":
        res = lbfgs(evaluate, x0, lo, hi, config.iterations, memory=config.memory, max_step=config.max_step,
                    tol=config.tol, stall_window=config.stall_window, stall_tol=config.stall_tol,
                    prune=_pruner(b, n_i, config))
    else:
        res = adam(evaluate, x0, lo, hi, config.iterations, lr=config.lr, lr_final=config.lr_final)
    best = res.f.reshape(b, n_i)
    broken = ~torch.isfinite(best).any(1)
    if broken.any():
        first = int(broken.nonzero()[0])
        raise PlannerInputError(f"state_cost: non-finite cost of every trajectory of problem {first}")
    pick = torch.nan_to_num(best, nan=math.inf).argmin(1)
    flat = torch.arange(b, device=pick.device) * n_i + pick
    with torch.no_grad():
        chosen = evaluate.waypoints(res.x[flat], flat).cpu().numpy().astype(np.float64)
    history = res.history.reshape(b, n_i, -1).amin(1).cpu().numpy().astype(np.float64)
    initial = res.initial.reshape(b, n_i).amin(1).cpu().numpy().astype(np.float64)
    return _finish(problem, chosen, history, initial, state_cost, config)


def random_shooting(start, goal, state_cost: StateCost, objects, config: PlannerConfig = PlannerConfig(),
                    n_samples: int = 256, seed: int = 0, goal_xyz=None, std: float = 0.3) -> Plan:
    """Baseline: per problem, the best of ``n_samples`` random trajectories: the straight line's free
    waypoints plus independent N(0, std^2) offsets (rad), projected into the joint limits.

    ``history`` (B, n_samples) holds the best cost after each sample; ``iterations`` is not used.
    """
    if not isinstance(n_samples, (int, np.integer)) or isinstance(n_samples, bool) or n_samples < 1:
        raise PlannerInputError(f"n_samples: expected a positive integer, got {n_samples!r}")
    if not (isinstance(std, (int, float)) and math.isfinite(std) and std >= 0):
        raise PlannerInputError(f"std: expected a finite number >= 0, got {std!r}")
    if not callable(state_cost):
        raise PlannerInputError(f"state_cost: expected a callable, got {type(state_cost).__name__}")
    problem = _problem(start, goal, objects, goal_xyz, config)
    dt = config.torch_dtype
    b = len(problem.start)
    evaluate = _Evaluator(problem, n_samples, state_cost, config)
    free = slice(1, 1 + evaluate.n_free)
    noise = np.random.default_rng(seed).normal(0.0, std, size=(n_samples, evaluate.n_free, N_JOINTS))
    base = straight_line(problem.start, problem.goal, config)[:, None, free]
    dev = config.torch_device
    x = torch.as_tensor((base + noise[None]).reshape(b * n_samples, -1), dtype=dt, device=dev)
    lo, hi = (v.repeat(evaluate.n_free) for v in _limits(dt, dev))
    x = torch.maximum(torch.minimum(x, hi), lo)
    cost = torch.empty(b * n_samples, dtype=dt, device=dev)
    chunk = 2048
    with torch.no_grad():
        for i in range(0, b * n_samples, chunk):
            idx = torch.arange(i, min(i + chunk, b * n_samples), device=dev)
            cost[idx] = evaluate(x[idx], idx)
    cost = cost.reshape(b, n_samples)
    history = np.minimum.accumulate(cost.cpu().numpy().astype(np.float64), axis=1)
    flat = torch.arange(b, device=dev) * n_samples + cost.argmin(1)
    chosen = evaluate.waypoints(x[flat], flat).cpu().numpy().astype(np.float64)
    return _finish(problem, chosen, history, history[:, 0].copy(), state_cost, config)
