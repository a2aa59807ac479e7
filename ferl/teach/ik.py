"""Damped-least-squares inverse kinematics of the JACO2 EE (link 7 origin and frame).

The geometric Jacobian is analytic: joint k turns about the z axis of link k's frame, located at
link k's origin, so ``J_pos[:, k] = z_k x (p_ee - p_k)`` and ``J_rot[:, k] = z_k`` (world frame).
An IK step solves ``dq = W J^T (J W J^T + lambda^2 I)^-1 e`` for the weighted pose error
``e = [p* - p, w_rot log(R* R^T)]``, adds a null-space pull towards a rest posture, limits the step
and keeps the limited joints inside their hardware range (with a margin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ferl.robot.fk import fk_single
from ferl.robot.jaco import LIMITED, LOWER, N_JOINTS, UPPER


@dataclass(frozen=True)
class IKConfig:
    """Settings of the damped-least-squares solver."""

    damping: float = 0.03
    """lambda of the damped pseudo-inverse (m)."""
    rot_weight: float = 0.3
    """Metres of position error worth one radian of orientation error."""
    max_step: float = 0.15
    """Largest joint change per iteration (rad, infinity norm)."""
    limit_margin: float = 0.05
    """Distance kept from the hardware limits of joints 2, 4, 6 (rad)."""
    null_gain: float = 0.05
    """Fraction of the (wrapped) distance to the rest posture removed per iteration in the null space."""
    tol_pos: float = 1e-3
    """Position tolerance for convergence (m)."""
    tol_rot: float = 1e-2
    """Orientation tolerance for convergence (rad)."""
    max_iters: int = 400


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def so3_log(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix (3, 3)."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-6:
        return 0.5 * v
    if np.pi - angle < 1e-4:  # near pi: axis from the symmetric part
        m = (r + np.eye(3)) / 2.0
        axis = m[int(np.argmax(np.diag(m)))]
        axis = axis / np.linalg.norm(axis)
        if v @ axis < 0:
            axis = -axis
        return axis * angle
    return v * (angle / (2.0 * np.sin(angle)))


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` (rad) about ``axis`` (3,)."""
    a = np.asarray(axis, dtype=float)
    n = np.linalg.norm(a)
    if n < 1e-12:
        return np.eye(3)
    x, y, z = a / n
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def jacobian(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EE position (3,), EE rotation (3, 3) and geometric Jacobian (6, 7) [linear; angular] at ``q`` (7,)."""
    axes, pos, r_ee = fk_single(np.asarray(q, dtype=np.float64))
    p_ee = pos[-1]
    d = p_ee - pos  # (7, 3) lever arms
    j = np.empty((6, N_JOINTS))
    # z_k x d_k, written out (np.cross is slow on small arrays)
    j[0] = axes[:, 1] * d[:, 2] - axes[:, 2] * d[:, 1]
    j[1] = axes[:, 2] * d[:, 0] - axes[:, 0] * d[:, 2]
    j[2] = axes[:, 0] * d[:, 1] - axes[:, 1] * d[:, 0]
    j[3:] = axes.T
    return p_ee, r_ee, j


_LO = np.where(LIMITED, LOWER, -np.inf)
_HI = np.where(LIMITED, UPPER, np.inf)
_EYE7 = np.eye(N_JOINTS)


def clamp_limits(q: np.ndarray, margin: float) -> np.ndarray:
    """``q`` with the limited joints clipped into [lower + margin, upper - margin]."""
    return np.minimum(np.maximum(q, _LO + margin), _HI - margin)


def pose_error(q: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray | None) -> tuple[float, float]:
    """Position (m) and orientation (rad) error of the EE at ``q`` against a target pose."""
    p, r, _ = jacobian(q)
    e_rot = 0.0 if target_rot is None else float(np.linalg.norm(so3_log(target_rot @ r.T)))
    return float(np.linalg.norm(target_pos - p)), e_rot


def ik_step(q: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray | None,
            q_rest: np.ndarray | None = None, config: IKConfig = IKConfig()) -> np.ndarray:
    """One damped-least-squares iteration towards the target pose (orientation optional)."""
    p, r, j = jacobian(q)
    if target_rot is None:
        e, jj = target_pos - p, j[:3]
    else:
        w = config.rot_weight
        e = np.concatenate([target_pos - p, w * so3_log(target_rot @ r.T)])
        jj = np.concatenate([j[:3], w * j[3:]])
    inv = np.linalg.inv(jj @ jj.T + config.damping**2 * np.eye(len(e)))
    pinv = jj.T @ inv
    dq = pinv @ e
    if q_rest is not None and config.null_gain > 0:
        dq = dq + (_EYE7 - pinv @ jj) @ (config.null_gain * wrap(q_rest - q))
    big = np.abs(dq).max()
    if big > config.max_step:
        dq *= config.max_step / big
    return clamp_limits(q + dq, config.limit_margin)


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`solve_ik`."""

    q: np.ndarray
    pos_error: float
    rot_error: float
    converged: bool
    iterations: int


def solve_ik(target_pos: np.ndarray, target_rot: np.ndarray | None, q_init: np.ndarray,
             q_rest: np.ndarray | None = None, config: IKConfig = IKConfig()) -> IKResult:
    """Iterate :func:`ik_step` from ``q_init`` until the pose error is within tolerance."""
    target_pos = np.asarray(target_pos, dtype=float)
    if target_pos.shape != (3,):
        raise ValueError(f"target_pos: expected shape (3,), got {target_pos.shape}")
    if target_rot is not None and np.shape(target_rot) != (3, 3):
        raise ValueError(f"target_rot: expected shape (3, 3), got {np.shape(target_rot)}")
    q = clamp_limits(np.asarray(q_init, dtype=float).copy(), config.limit_margin)
    for it in range(1, config.max_iters + 1):
        q = ik_step(q, target_pos, target_rot, q_rest, config)
        ep, er = pose_error(q, target_pos, target_rot)
        if ep < config.tol_pos and er < config.tol_rot:
            return IKResult(q, ep, er, True, it)
    return IKResult(q, ep, er, False, config.max_iters)


def track(q_start: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray | None,
          q_rest: np.ndarray | None = None, config: IKConfig = IKConfig(), iters: int = 1) -> np.ndarray:
    """Joint path (T, 7) following EE targets (T, 3) [and rotations (T, 3, 3)] from ``q_start``.

    Each target is reached with ``iters`` IK iterations warm-started from the previous
    configuration, so a densely sampled EE path gives a continuous joint path.
    """
    target_pos = np.asarray(target_pos, dtype=float)
    out = np.empty((len(target_pos), N_JOINTS))
    q = np.asarray(q_start, dtype=float).copy()
    for k in range(len(target_pos)):
        rk = None if target_rot is None else target_rot[k]
        for _ in range(iters):
            q = ik_step(q, target_pos[k], rk, q_rest, config)
        out[k] = q
    return out
