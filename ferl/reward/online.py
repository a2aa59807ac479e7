"""Online FERL from physical corrections (Sec. 5.2, Alg. 3; App. C.2), transport-free.

Driver API (what a live service calls; everything else here is the maths behind it)::

    ferl = OnlineFERL([("coffee", GroundTruthFeature("coffee")), ("table", GroundTruthFeature("table"))],
                      weights=[0.0, 10.0], objects=scene.objects, start=q_start, goal=q_goal,
                      learn_missing=lambda: ("laptop", learn_feature(traces, "laptop")))
    q = ferl.plan()                                   # (T, 7) trajectory to execute
    d = ferl.observe_correction(q, index, u_h)        # Decision: confidence per feature, missing?
    if d.missing:
        ferl.add_feature(name, learned_feature)       # appended with weight 0
    ferl.apply_correction()                           # Eq. 10 + Eq. 11 with the stored push
    q = ferl.replan()                                 # optimal under the new weights
    # or all four in one (learning through the hook): d = ferl.correct(q, index, u_h)
    # more samples of the same push, recorded against the new plan (no new confidence):
    ferl.observe_correction(q, index2, u_h2, estimate=False); ferl.apply_correction(); q = ferl.replan()
    ferl.history                                      # list of dicts, one per step (jsonable())
    ferl.reward                                       # LinearReward of the current features/weights

Conventions: trajectories are (T, 7) joint angles equally spaced in time (the planner's 41
waypoints, dt = 0.5 s); a push ``u_h`` is joint torques (7,) - e.g. J(q)^T F for a force F at the
end effector (:func:`ee_push`) - or a sequence (m, 7) recorded at 100 Hz with the waypoint index
of each sample. Weights are *cost* weights (the planner minimises theta . phi plus its efficiency
term; see :mod:`ferl.reward.linear`). A feature is a :class:`~ferl.reward.linear.Feature`, any
object with ``forward(states (..., 97)) -> (...)`` (differentiable torch): a
:class:`~ferl.reward.linear.GroundTruthFeature` or a :class:`~ferl.features.learned.LearnedFeature`.

The method:

* Deformation (Eq. 10): tau_H = tau + mu A^-1 u_H over the ``n`` waypoints after the push, A from
  the second-difference (acceleration) operator, shape scaled to norm sqrt(n) as in the reference.
* Confidence (Eq. 12), by default jointly over the known features (Bobu et al. 2020, Eq. 21, the
  joint form; :func:`joint_confidence`): u* = argmin_u ||u||^2 + penalty ||Phi(tau_u) - Phi(tau_H)||^2
  (the most efficient push achieving the same change of every known feature; L-BFGS with autograd
  gradients through the forward kinematics) and beta = c_F ||u*||^2 / | ||u_H||^2 - ||u*||^2 |
  with c_F = (7 - F) / (6 F) the degrees-of-freedom scaling of :func:`beta_hat` (1 for one
  feature); a feature is missing when beta < epsilon. The reference's per-feature form (u*_i and
  beta_i for each feature alone, missing when max_i beta_i < epsilon; :func:`confidence`) is
  computed in the same batched solve, recorded, and used with ``OnlineConfig.confidence =
  "per_feature"``.
* Update (Eq. 11): theta_i -= alpha (Phi_i(tau_H) - Phi_i(tau)) only for the feature that changed
  most - or, right after a feature was learned for this push, for the new feature - clipped >= 0.
  Phi(tau) = sum of the feature over the trajectory's waypoints. A push recorded as several
  samples (100 Hz) is used as in App. C.2 and the reference: the first sample for the
  confidence, then one Eq. 11 step per sample, each against the trajectory that was being
  tracked. The reference replans after every sample; a driver that receives the samples as the
  push goes on replans between them (``replan(quick=True)``: warm-started, ``replan_iterations``)
  so that the push limits itself (the experiment: every 5 samples), and fully once it is over.

Calibration (``OnlineConfig`` defaults): on pushes of 10-40 N at the end effector (u_H = J^T F)
along plans of the Laptop Missing task, with mu = 0.01 and the reference's penalty 5000 about half
of the pushes away from the laptop looked explained by table or coffee (beta > 0.1); with 500,
about 80-90 % are detected as missing while pushes down to the table keep beta_table > 0.1 (see
``OnlineConfig.penalty`` and tests/reward/test_online.py). In the linear regime beta does not depend on
the push's magnitude; it depends on penalty * mu^2 (the shrinkage of u*) and on the angle in joint
space between the push and each feature's gradient.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ferl.errors import FerlError
from ferl.jsonable import jsonable
from ferl.planning import Plan, PlannerConfig, plan
from ferl.planning.optim import lbfgs
from ferl.reward.linear import Feature, LinearReward, feature_counts
from ferl.robot.fk_torch import fk_torch
from ferl.state_torch import make_states_torch

LearnMissing = Callable[[], "tuple[str, Feature] | None"]
"""Hook called when a feature is missing: returns (name, feature) of a newly learned feature, or
None when the person does not teach one (the push then updates the known features only)."""


CONFIDENCE_MODES = ("joint", "per_feature")


class InvalidCorrection(FerlError, ValueError):
    """A push, trajectory or driver call that cannot be used (the message names the field)."""


@dataclass(frozen=True)
class OnlineConfig:
    """Hyper-parameters of online FERL (reference values, REFERENCE_NOTES §4, unless noted)."""

    n: int = 5
    """Length of the deformation window (waypoints after the interaction)."""
    mu: float = 0.01
    """Deformation magnitude (rad per N m of push; the reference's |alpha| = 0.01, whose sign
    there undoes the sign of its measured torque; here u_H is the human's own torque)."""
    alpha: float = 1.0
    """Step of the weight update, Eq. 11, per recorded sample of a push."""
    epsilon: float = 0.1
    """Confidence threshold below which a feature is missing (paper: 0.1)."""
    penalty: float = 500.0
    """Weight of the feature-matching term when solving for u* (Eq. 12). The reference's 5000
    (with mu = 0.01) makes every push look explained by the table or coffee feature about half
    the time: a push of the hand moves it in every direction a little (joint space is not
    Cartesian), and with a large penalty u* matches even those side effects. 500 keeps u* a
    shrunk projection of the push on each feature's gradient (see the module docstring)."""
    solver_iters: int = 60
    """L-BFGS iterations for u*."""
    confidence: str = "joint"
    """``joint`` (default): one u* that achieves the change of *all* known features at once and one
    beta for the feature set (Bobu et al. 2020, Eq. 21, the joint form; :func:`joint_confidence`);
    ``per_feature``: the reference's one u*_i and beta_i per feature, missing when max_i beta_i <
    epsilon (:func:`confidence`). Both are always computed and recorded; this picks the decision."""
    replan_iterations: int = 15
    """Planner iterations of the warm-started replans *during* a push (the reference replans after
    every 100 Hz sample; a warm start from the last plan needs few iterations because a few samples
    change the weights a little). The replan after the push uses the full planner."""

    def __post_init__(self) -> None:
        if not isinstance(self.n, (int, np.integer)) or self.n < 1:
            raise InvalidCorrection(f"expected a positive integer, got {self.n!r}", field="OnlineConfig.n")
        for name in ("mu", "alpha", "epsilon", "penalty"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating)) or not np.isfinite(v) or v < 0 or (name in ("mu", "penalty") and v == 0):
                raise InvalidCorrection(f"expected a finite {'positive' if name in ('mu', 'penalty') else 'non-negative'} "
                                        f"number, got {v!r}", field=f"OnlineConfig.{name}")
        for name in ("solver_iters", "replan_iterations"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise InvalidCorrection(f"expected a positive integer, got {v!r}", field=f"OnlineConfig.{name}")
        if self.confidence not in CONFIDENCE_MODES:
            raise InvalidCorrection(f"expected one of {CONFIDENCE_MODES}, got {self.confidence!r}",
                                    field="OnlineConfig.confidence")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# Eq. 10: deformation


def deformation_shape(n: int) -> np.ndarray:
    """A^-1 e_1 scaled to norm sqrt(n), A = K^T K with K the second-difference operator."""
    if n < 1:
        raise ValueError(f"n: deformation window must be >= 1, got {n}")
    k = np.zeros((n + 2, n))
    for i in range(n):
        k[i, i], k[i + 1, i], k[i + 2, i] = 1.0, -2.0, 1.0
    a = k.T @ k
    h = np.linalg.solve(a, np.eye(n)[:, 0])
    return h * np.sqrt(n) / np.linalg.norm(h)


def window(index: int, length: int, n: int) -> tuple[int, int]:
    """[start, stop) of the waypoints a push at ``index`` moves: the ``n`` after it, never the goal."""
    return index + 1, min(index + 1 + n, length - 1)


def _check(q: np.ndarray, index: int, u_h: np.ndarray) -> None:
    if q.ndim != 2 or q.shape[1] != 7 or len(q) < 3:
        raise InvalidCorrection(f"trajectory: expected shape (T >= 3, 7), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InvalidCorrection("trajectory: contains non-finite joint angles")
    if np.asarray(u_h).shape != (7,) or not np.all(np.isfinite(u_h)):
        raise InvalidCorrection(f"u_h: expected 7 finite joint torques, got {np.asarray(u_h)!r}")
    if not isinstance(index, (int, np.integer)) or not 0 <= index < len(q):
        raise InvalidCorrection(f"index: interaction waypoint {index} outside the trajectory (0..{len(q) - 1})")


def deform(q: np.ndarray | torch.Tensor, index: int, u_h: np.ndarray | torch.Tensor, config: OnlineConfig = OnlineConfig()):
    """tau_H = tau + mu A^-1 u_H: the push propagated over the ``n`` waypoints after ``index``.  # Eq. 10

    Works on numpy arrays or (differentiably in ``u_h``) torch tensors; the window is clipped at
    the end of the trajectory, and the goal waypoint is never moved.
    """
    is_t = isinstance(q, torch.Tensor)
    _check(q.detach().numpy() if is_t else np.asarray(q), index,
           (u_h.detach().numpy() if isinstance(u_h, torch.Tensor) else u_h))
    start, stop = window(int(index), len(q), config.n)
    h = deformation_shape(config.n)[: max(stop - start, 0)]
    if is_t:
        u = torch.as_tensor(u_h, dtype=q.dtype)
        delta = config.mu * torch.as_tensor(h, dtype=q.dtype)[:, None] * u[None, :]
        pad = (torch.zeros(start, 7, dtype=q.dtype), delta, torch.zeros(len(q) - max(stop, start), 7, dtype=q.dtype))
        return q + torch.cat(pad)
    out = np.array(q, dtype=np.float64, copy=True)
    out[start:stop] += config.mu * h[:, None] * np.asarray(u_h, dtype=np.float64)[None, :]
    return out


# ---------------------------------------------------------------------------------------------
# Feature counts and the push of a force at the end effector


def _call(feature: Feature, states: torch.Tensor) -> torch.Tensor:
    return feature.forward(states).to(states.dtype)


def trajectory_features(q: torch.Tensor, features: Sequence[Feature], objects: np.ndarray) -> torch.Tensor:
    """Phi(tau): each state feature summed over the waypoints of (..., T, 7) trajectories -> (..., F)."""
    q = torch.as_tensor(q, dtype=torch.float64) if not isinstance(q, torch.Tensor) else q
    states = make_states_torch(q, torch.as_tensor(np.asarray(objects, dtype=np.float64), dtype=q.dtype))
    return feature_counts(features, states)


def ee_jacobian(q: np.ndarray) -> np.ndarray:
    """(3, 7) Jacobian of the end-effector position (link 7 origin) at one configuration (7,)."""
    qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
    return torch.autograd.functional.jacobian(lambda x: fk_torch(x)[1][-1], qt).numpy()


def ee_push(q: np.ndarray, force: np.ndarray) -> np.ndarray:
    """u_H = J(q)^T F: the joint torques of a force F (3,) (N, world frame) at the end effector."""
    f = np.asarray(force, dtype=np.float64)
    if f.shape != (3,) or not np.all(np.isfinite(f)):
        raise InvalidCorrection(f"force: expected 3 finite components (N), got {f!r}")
    return ee_jacobian(q).T @ f


# ---------------------------------------------------------------------------------------------
# Eq. 12: confidence


def input_objective(u: torch.Tensor, q: torch.Tensor, index: int, target: float, feature: Feature,
                    objects: np.ndarray, config: OnlineConfig) -> torch.Tensor:
    """||u||^2 + penalty (Phi_i(deform(tau, u)) - target)^2 (the problem whose minimiser is u*_i).

    Only the deformed window enters Phi_i (the rest of the trajectory is a constant), so
    ``target`` is the *window* sum of feature i over tau_H.
    """
    start, stop = window(index, len(q), config.n)
    qh = deform(q, index, u, config)[start:stop]
    phi = trajectory_features(qh, [feature], objects)[0]
    return (u**2).sum() + config.penalty * (phi - target) ** 2


def optimal_inputs(q: np.ndarray, index: int, targets: np.ndarray, features: Sequence[Feature], objects: np.ndarray,
                   config: OnlineConfig, init: np.ndarray, joint: bool = False) -> np.ndarray:
    """u*_i = argmin ||u||^2 + penalty (Phi_i(deform(u)) - Phi_i(tau_H))^2 for every feature i at once.

    ``joint``: one more row, the joint problem's u* = argmin ||u||^2 + penalty ||Phi(deform(u)) -
    Phi(tau_H)||^2 over all features together (:func:`joint_confidence`), solved in the same batch.

    ``targets`` (F,) are the window sums of the features over tau_H (see :func:`input_objective`).
    One batched L-BFGS (:func:`ferl.planning.optim.lbfgs`, one problem per feature) from ``init``
    (the push), in units of ``|init|`` so that its step limits fit any push magnitude; the
    gradients are exact (autograd through the deformation, the kinematics and each feature).
    Returns (F, 7), or (F + 1, 7) with the joint u* last.
    """
    qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
    u0 = np.asarray(init, dtype=np.float64)
    scale = max(float(np.linalg.norm(u0)), 1e-9)
    start, stop = window(int(index), len(qt), config.n)
    h = torch.as_tensor(deformation_shape(config.n)[: stop - start])
    base = qt[start:stop]
    tgt = torch.as_tensor(np.asarray(targets, dtype=np.float64))
    obj = torch.as_tensor(np.asarray(objects, dtype=np.float64))

    n = len(features)

    def fun(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        u = x * scale  # (k, 7)
        qh = base[None] + config.mu * h[None, :, None] * u[:, None, :]  # (k, window, 7)  Eq. 10
        states = make_states_torch(qh, obj)
        out = []
        for row, i in enumerate(idx.tolist()):
            if i < n:  # feature i alone
                phi = _call(features[i], states[row]).sum()
                out.append((u[row] ** 2).sum() + config.penalty * (phi - tgt[i]) ** 2)
            else:  # every feature at once (the joint form)
                phi = torch.stack([_call(f, states[row]).sum() for f in features])
                out.append((u[row] ** 2).sum() + config.penalty * ((phi - tgt) ** 2).sum())
        return torch.stack(out) / scale**2

    rows = n + 1 if joint else n
    x0 = torch.as_tensor(np.tile(u0 / scale, (rows, 1)))
    inf = torch.full((7,), float("inf"), dtype=torch.float64)
    res = lbfgs(fun, x0, -inf, inf, config.solver_iters, max_step=0.5, first_step=0.05, tol=1e-12)
    return res.x.numpy() * scale


def optimal_input(q: np.ndarray, index: int, target: float, feature: Feature, objects: np.ndarray,
                  config: OnlineConfig, init: np.ndarray) -> np.ndarray:
    """u*_i for one feature (see :func:`optimal_inputs`): (7,)."""
    return optimal_inputs(q, index, np.array([target]), [feature], objects, config, init)[0]


def beta_hat(norm_h: float | np.ndarray, norm_star: float | np.ndarray, k: int = 1, dim: int = 7) -> np.ndarray:
    """beta = c_k ||u*||^2 / | ||u_H||^2 - ||u*||^2 |, c_k = (dim - k) / ((dim - 1) k), from the squared
    norms, u* explaining the change of ``k`` features with a ``dim``-D input.  # Eq. 12

    (Bobu et al. 2020: beta-hat = k / (2 (||u_H||^2 - ||u*||^2)); the reference's scale-free form
    puts ||u*||^2 in place of k / 2, so that beta does not depend on the units of the push.)
    c_k is 1 for one feature (the reference's per-feature beta, unchanged). For k features, u* is
    (in the linear regime) the push's projection on a k-dimensional subspace of the 7-D input, so
    a push about none of them still keeps k/7 of its square norm on average and the unscaled ratio
    grows with k; c_k is the ratio of degrees of freedom (an F statistic) that makes beta of such a
    push the same for any k, so that epsilon keeps the meaning it has per feature (paper: 0.1).
    """
    c = (dim - k) / ((dim - 1) * k)
    norm_star = np.asarray(norm_star, dtype=np.float64)
    return c * norm_star / np.maximum(np.abs(norm_h - norm_star), 1e-12)


def _confidences(q: np.ndarray, index: int, u_h: np.ndarray, features: Sequence[Feature], objects: np.ndarray,
                 config: OnlineConfig, joint: bool) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    u_h = np.asarray(u_h, dtype=np.float64)
    _check(q, index, u_h)
    start, stop = window(int(index), len(q), config.n)
    if stop <= start:
        raise InvalidCorrection(f"index: a push at waypoint {index} of {len(q)} leaves no waypoint to deform")
    if not features:
        return np.zeros(1 if joint else 0)
    with torch.no_grad():
        q_h = torch.as_tensor(deform(q, int(index), u_h, config)[start:stop])
        targets = trajectory_features(q_h, features, objects).numpy()
    u_star = optimal_inputs(q, int(index), targets, features, objects, config, init=u_h, joint=joint)
    norms = (u_star**2).sum(1)
    per = beta_hat(float(u_h @ u_h), norms[: len(features)], 1, len(u_h))
    if not joint:
        return per
    return np.append(per, beta_hat(float(u_h @ u_h), norms[-1], min(len(features), len(u_h) - 1), len(u_h)))


def confidence(q: np.ndarray, index: int, u_h: np.ndarray, features: Sequence[Feature], objects: np.ndarray,
               config: OnlineConfig = OnlineConfig()) -> np.ndarray:
    """beta_i = ||u*_i||^2 / | ||u_H||^2 - ||u*_i||^2 | per feature (the reference's form).  # Eq. 12

    High when the push is (nearly) the most efficient way to change feature i as much as it did;
    low when a much smaller push would have done the same, i.e. the push was about something else.
    """
    return _confidences(q, index, u_h, features, objects, config, joint=False)


def joint_confidence(q: np.ndarray, index: int, u_h: np.ndarray, features: Sequence[Feature], objects: np.ndarray,
                     config: OnlineConfig = OnlineConfig()) -> tuple[float, np.ndarray]:
    """(beta, beta_i): the confidence in the known feature *set*, Bobu et al. 2020 Eq. 21 (joint form)
    in Eq. 12, and the per-feature ones (from the same batched solve).  # Eq. 12 with Bobu 2020 Eq. 21

    u* = argmin_u ||u||^2 + penalty ||Phi(tau + mu A^-1 u) - Phi(tau_H)||^2 over the vector of all
    known features: the most efficient push that changes every known feature as the person's push
    did, and beta with k = F degrees of freedom (:func:`beta_hat`). A push about the known features
    is that push (beta large); a push about something else
    moves the known features only as a side effect, which a much smaller push achieves (beta small).
    Judged per feature, a side effect on one feature (a push down tilting the hand: coffee) can look
    like a deliberate correction of it; jointly, the other features' changes must be matched too.
    """
    betas = _confidences(q, index, u_h, features, objects, config, joint=True)
    return float(betas[-1]), betas[:-1]


def feature_missing(beta: np.ndarray, epsilon: float = 0.1) -> bool:
    """The robot's features cannot explain the push: every confidence is below epsilon."""
    return bool(np.max(beta) < epsilon) if len(beta) else True


# ---------------------------------------------------------------------------------------------
# Eq. 11: one-feature update


def update_weights(theta: np.ndarray, phi_h: np.ndarray, phi: np.ndarray, alpha: float = 1.0,
                   index: int | None = None) -> np.ndarray:
    """theta' = theta - alpha (Phi(tau_H) - Phi(tau)) on one feature, clipped >= 0.  # Eq. 11

    The feature is the one that changed most, or ``index`` when given (the newly learned one).
    """
    theta, diff = np.asarray(theta, dtype=np.float64), np.asarray(phi_h, dtype=np.float64) - np.asarray(phi, dtype=np.float64)
    if theta.shape != diff.shape:
        raise ValueError(f"theta: shape {theta.shape} does not match the feature difference {diff.shape}")
    i = int(np.argmax(np.abs(diff))) if index is None else int(index)
    if not 0 <= i < len(theta):
        raise ValueError(f"index: feature {i} outside 0..{len(theta) - 1}")
    out = theta.copy()
    out[i] = max(0.0, out[i] - alpha * diff[i])
    return out


def warm_waypoints(q: np.ndarray, start: np.ndarray, k: int) -> np.ndarray:
    """(k, 7) waypoints to warm-start a replan from ``start`` with: the rest of trajectory ``q``
    (T, 7) from its configuration closest to ``start`` to its end, resampled to ``k`` waypoints
    equally spaced in time, its first row replaced by ``start``."""
    q = np.asarray(q, dtype=np.float64)
    s = np.asarray(start, dtype=np.float64)
    i = int(np.argmin(np.linalg.norm(q - s, axis=1)))
    i = min(i, len(q) - 2)
    t = np.linspace(i, len(q) - 1, k)
    lo = np.minimum(np.floor(t).astype(int), len(q) - 2)
    w = (t - lo)[:, None]
    out = (1.0 - w) * q[lo] + w * q[lo + 1]
    out[0] = s
    return out


# ---------------------------------------------------------------------------------------------
# Corrections and decisions


@dataclass(frozen=True)
class Correction:
    """One physical correction: the trajectory being tracked and the recorded deviations."""

    q: np.ndarray
    """(T, 7) the trajectory the robot was tracking when pushed."""
    indices: np.ndarray
    """(m,) waypoint of each recorded sample (the waypoint just passed at the sample's time)."""
    u_h: np.ndarray
    """(m, 7) joint torques of each sample (100 Hz); the first is used for the confidence."""
    objects: np.ndarray
    """(6,) object centres."""

    @classmethod
    def of(cls, q: np.ndarray, index: int | Sequence[int], u_h: np.ndarray, objects: np.ndarray) -> "Correction":
        """Validated correction from one sample (index int, u_h (7,)) or several ((m,), (m, 7))."""
        q = np.array(q, dtype=np.float64)
        u = np.atleast_2d(np.array(u_h, dtype=np.float64))
        idx = np.atleast_1d(np.asarray(index))
        if u.ndim != 2 or u.shape[1] != 7 or len(u) == 0:
            raise InvalidCorrection(f"u_h: expected joint torques (7,) or (m, 7), got shape {np.shape(u_h)}")
        if idx.shape == (1,) and len(u) > 1:
            idx = np.full(len(u), idx[0])
        if idx.shape != (len(u),) or not np.issubdtype(idx.dtype, np.integer):
            raise InvalidCorrection(f"index: expected an integer waypoint or one per sample ({len(u)}), got {index!r}")
        for i, ui in zip(idx, u):
            _check(q, int(i), ui)
        if idx[0] >= len(q) - 2:
            raise InvalidCorrection(f"index: a push at waypoint {int(idx[0])} of {len(q)} leaves no waypoint to deform")
        obj = np.array(objects, dtype=np.float64)
        if obj.shape != (6,) or not np.all(np.isfinite(obj)):
            raise InvalidCorrection(f"objects: expected 6 finite numbers, got {obj!r}")
        return cls(q, idx.astype(np.int64), u, obj)

    def deformed(self, config: OnlineConfig) -> np.ndarray:
        """(m, T, 7) the trajectory deformed by each sample (Eq. 10)."""
        return np.stack([deform(self.q, int(i), u, config) for i, u in zip(self.indices, self.u_h)])


@dataclass(frozen=True)
class Decision:
    """What the robot concluded about a push."""

    names: tuple[str, ...]
    """The features known when the push arrived."""
    confidence: np.ndarray
    """(F,) beta per known feature (Eq. 12, the reference's per-feature form)."""
    epsilon: float
    missing: bool
    """The known features cannot explain the push: ``joint`` < epsilon (mode ``joint``) or every
    per-feature beta < epsilon (mode ``per_feature``)."""
    joint: float = float("nan")
    """beta of the known feature set (Eq. 12 with Bobu et al. 2020 Eq. 21, the joint form)."""
    mode: str = "joint"

    @property
    def best(self) -> str | None:
        """The feature that explains the push best (None without features)."""
        return self.names[int(np.argmax(self.confidence))] if len(self.names) else None

    def to_dict(self) -> dict[str, Any]:
        return {"confidence": dict(zip(self.names, map(float, self.confidence))), "joint_confidence": float(self.joint),
                "confidence_mode": self.mode, "epsilon": self.epsilon, "missing": self.missing, "best": self.best}


# ---------------------------------------------------------------------------------------------
# Alg. 3


@dataclass
class OnlineFERL:
    """Alg. 3 as a small state machine: features, weights, current trajectory, a pending push.

    Frozen settings (``config``, ``planner``, the task's ``start``/``goal``/``objects``) and
    mutable state (``names``, ``features``, ``weights``, ``trajectory``, ``history``). See the
    module docstring for the call sequence. ``learn_missing`` is only used by :meth:`correct`.
    """

    features: list[tuple[str, Feature]]
    """Initial (name, feature) pairs; becomes the list of features (see :attr:`names`)."""
    weights: np.ndarray
    """(F,) cost weights theta."""
    objects: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    config: OnlineConfig = field(default_factory=OnlineConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    learn_missing: LearnMissing | None = None
    trajectory: np.ndarray | None = None
    """(T, 7) the last planned trajectory."""
    history: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        pairs = list(self.features)
        for i, p in enumerate(pairs):
            if not (isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str)):
                raise InvalidCorrection(f"features[{i}]: expected a (name, feature) pair, got {p!r}")
            if not callable(getattr(p[1], "forward", None)):
                raise InvalidCorrection(f"features[{i}]: {type(p[1]).__name__} has no forward(states)")
        self.features = pairs
        w = np.array(self.weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(pairs),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InvalidCorrection(f"weights: expected {len(pairs)} finite non-negative cost weights, got {self.weights!r}")
        self.weights = w
        for name, n in (("objects", 6), ("start", 7), ("goal", 7)):
            v = np.array(getattr(self, name), dtype=np.float64)
            if v.shape != (n,) or not np.all(np.isfinite(v)):
                raise InvalidCorrection(f"{name}: expected {n} finite numbers, got {getattr(self, name)!r}")
            setattr(self, name, v)
        self._pending: Correction | None = None
        self._push_features: int | None = None  # number of features when the current push began

    # ---- state -----------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.features)

    @property
    def reward(self) -> LinearReward:
        """The current linear reward (cost weights over the current features)."""
        if not self.features:
            raise InvalidCorrection("reward: no features yet")
        return LinearReward(tuple(f for _, f in self.features), self.weights, self.objects,
                            {"learner": "online_ferl", "names": list(self.names)})

    def _cost(self) -> Callable[[torch.Tensor], torch.Tensor]:
        if not self.features or not np.any(self.weights):
            return lambda states: states.new_zeros(states.shape[:-1])
        return self.reward.cost

    def _log(self, event: str, **data: Any) -> None:
        self.history.append({"step": len(self.history), "event": event, **data})

    # ---- Alg. 3 steps ----------------------------------------------------------------------
    def plan(self, start: np.ndarray | None = None, goal: np.ndarray | None = None, warm: bool = False,
             quick: bool = False) -> np.ndarray:
        """Plan the trajectory optimal under the current weights (from ``start``, default the task's).

        ``warm``: also start the optimiser from the last plan (from where it is closest to
        ``start`` on; see :func:`warm_waypoints`): the straight line is still tried, and the best
        is kept, so a warm plan is never worse than either. ``quick``: only
        ``config.replan_iterations`` iterations, from the straight line and the warm start only
        (no detours; the replans during and right after a push).
        """
        s = self.start if start is None else np.asarray(start, dtype=np.float64)
        g = self.goal if goal is None else np.asarray(goal, dtype=np.float64)
        init = None
        if warm and self.trajectory is not None:
            init = warm_waypoints(self.trajectory, s, self.planner.n_waypoints)[None]
        cfg = replace(self.planner, iterations=self.config.replan_iterations, n_inits=1) if quick else self.planner
        p: Plan = plan(s, g, self._cost(), self.objects, cfg, init=init)
        self.trajectory = p.q[0].copy()
        self._log("plan", q=self.trajectory.copy(), weights=self.weights.copy(), names=list(self.names),
                  cost=float(p.cost[0]), warm=init is not None, iterations=cfg.iterations)
        return self.trajectory.copy()

    def observe_correction(self, q: np.ndarray, index: int | Sequence[int], u_h: np.ndarray,
                           estimate: bool = True) -> Decision | None:
        """Store a push on trajectory ``q``; estimate the confidence of each feature (Eq. 12).

        ``estimate=False``: the samples continue the push observed last (recorded after the robot
        replanned during it, as the reference does at every sample); no confidence is estimated
        and the update goes to the same feature if one was learned for this push.
        """
        c = Correction.of(q, index, u_h, self.objects)
        if not estimate:
            if self._push_features is None:
                raise InvalidCorrection("observe_correction: estimate=False continues a push, but none was observed")
            self._pending = c
            self._log("correction", index=c.indices.copy(), u_h=c.u_h.copy(), q=c.q.copy(), continued=True)
            return None
        joint, beta = joint_confidence(c.q, int(c.indices[0]), c.u_h[0], [f for _, f in self.features], self.objects,
                                       self.config)
        eps = float(self.config.epsilon)
        missing = joint < eps if self.config.confidence == "joint" else feature_missing(beta, eps)
        d = Decision(self.names, beta, eps, bool(missing), joint, self.config.confidence)
        self._pending, self._push_features = c, len(self.features)
        self._log("correction", index=c.indices.copy(), u_h=c.u_h.copy(), q=c.q.copy(), continued=False, **d.to_dict())
        return d

    def add_feature(self, name: str, feature: Feature) -> None:
        """Append a (learned) feature with weight 0."""
        if not isinstance(name, str) or not name:
            raise InvalidCorrection(f"name: expected a non-empty string, got {name!r}")
        if name in self.names:
            raise InvalidCorrection(f"name: a feature called {name!r} is already known")
        if not callable(getattr(feature, "forward", None)):
            raise InvalidCorrection(f"feature: {type(feature).__name__} has no forward(states)")
        self.features.append((name, feature))
        self.weights = np.append(self.weights, 0.0)
        self._log("feature_added", name=name, names=list(self.names), weights=self.weights.copy())

    def apply_correction(self) -> np.ndarray:
        """Eq. 10 + Eq. 11 with the stored push, one step per recorded sample; returns the new weights.

        If features were added since the push was observed, the newest one is updated (the push
        was about it); otherwise, per sample, the feature whose count changed most.
        """
        c = self._pending
        if c is None:
            raise InvalidCorrection("apply_correction: no correction observed (call observe_correction first)")
        feats = [f for _, f in self.features]
        with torch.no_grad():
            phi = trajectory_features(torch.as_tensor(c.q), feats, c.objects).numpy()
            deformed = c.deformed(self.config)
            phi_h = trajectory_features(torch.as_tensor(deformed), feats, c.objects).numpy()  # (m, F)
        forced = len(self.features) - 1 if len(self.features) > (self._push_features or 0) else None
        before = self.weights.copy()
        theta = before
        updated = []
        for sample in phi_h:
            theta = update_weights(theta, sample, phi, self.config.alpha, forced)
            updated.append(int(np.argmax(np.abs(sample - phi))) if forced is None else forced)
        self.weights = theta
        self._pending = None
        counts = np.bincount(updated, minlength=len(self.features))
        self._log("update", names=list(self.names), delta_phi=(phi_h - phi).mean(0), feature=self.names[int(np.argmax(counts))],
                  samples_per_feature=counts, weights_before=before, weights=self.weights.copy(),
                  q_deformed=deformed[0])
        return self.weights.copy()

    def replan(self, start: np.ndarray | None = None, quick: bool = False) -> np.ndarray:
        """Replan under the new weights (from ``start``, default the task's start), warm-started
        from the last plan; ``quick``: the few iterations of a replan during a push."""
        return self.plan(start, warm=True, quick=quick)

    def correct(self, q: np.ndarray, index: int | Sequence[int], u_h: np.ndarray,
                start: np.ndarray | None = None) -> Decision:
        """The body of Alg. 3 for one push: confidence; if no feature explains it and a
        ``learn_missing`` hook is set, learn a feature and add it; update; replan."""
        d = self.observe_correction(q, index, u_h)
        if d.missing and self.learn_missing is not None:
            taught = self.learn_missing()
            if taught is not None:
                self.add_feature(*taught)
        self.apply_correction()
        self.replan(start)
        return d


__all__ = [
    "CONFIDENCE_MODES", "Correction", "Decision", "InvalidCorrection", "OnlineConfig", "OnlineFERL", "beta_hat",
    "confidence", "deform", "deformation_shape", "ee_jacobian", "ee_push", "feature_missing", "input_objective",
    "joint_confidence", "jsonable", "optimal_input", "trajectory_features", "update_weights", "warm_waypoints",
    "window",
]
