"""Online FERL from physical corrections (Sec. 5.2, Alg. 3; App. C.2).

A push ``u_H`` (joint torques, 7-D) at waypoint ``k`` of the current trajectory deforms it
(Eq. 10); the robot estimates per feature how efficiently the push achieves the features of the
deformed trajectory (confidence, Eq. 12); when no known feature explains the push (max confidence
below epsilon) it asks for a new feature; then it updates the one weight whose feature changed
most (Eq. 11) and replans. Weights are *cost* weights: the planner minimises ``theta . Phi``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from ferl.state import make_states_torch

TorchFeature = Callable[[torch.Tensor], torch.Tensor]
"""A state feature on raw states (..., 97) -> (...), differentiable."""


@dataclass(frozen=True)
class OnlineConfig:
    """Hyper-parameters of online FERL (reference values, REFERENCE_NOTES §4)."""

    n: int = 5
    """Length of the deformation window (waypoints after the interaction)."""
    mu: float = 0.01
    """Deformation magnitude (rad per N m of push)."""
    alpha: float = 1.0
    """Step of the weight update, Eq. 11."""
    epsilon: float = 0.1
    """Confidence threshold below which a feature is missing."""
    penalty: float = 5000.0
    """Weight of the feature-matching term when solving for u* (Eq. 12)."""
    solver_iters: int = 60
    """L-BFGS iterations for u*."""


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


def _check(q: np.ndarray, index: int, u_h: np.ndarray, n: int) -> None:
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"trajectory: expected shape (T, 7), got {q.shape}")
    if np.asarray(u_h).shape != (7,) or not np.all(np.isfinite(u_h)):
        raise ValueError(f"u_h: expected 7 finite joint torques, got {np.asarray(u_h)!r}")
    if not 0 <= index < len(q):
        raise ValueError(f"index: interaction waypoint {index} outside the trajectory (0..{len(q) - 1})")


def deform(q: np.ndarray | torch.Tensor, index: int, u_h: np.ndarray | torch.Tensor, config: OnlineConfig = OnlineConfig()):
    """tau_H = tau + mu A^-1 u_H: the push propagated over the ``n`` waypoints after ``index``.  # Eq. 10

    Works on numpy arrays or (differentiably in ``u_h``) torch tensors; the window is clipped at
    the end of the trajectory, and the goal waypoint is never moved.
    """
    is_t = isinstance(q, torch.Tensor)
    _check(q.detach().numpy() if is_t else np.asarray(q), index, (u_h.detach().numpy() if isinstance(u_h, torch.Tensor) else u_h), config.n)
    start, stop = index + 1, min(index + 1 + config.n, len(q) - 1)
    h = deformation_shape(config.n)[: max(stop - start, 0)]
    if is_t:
        u = torch.as_tensor(u_h, dtype=q.dtype)
        delta = config.mu * torch.as_tensor(h, dtype=q.dtype)[:, None] * u[None, :]
        pad = (torch.zeros(start, 7, dtype=q.dtype), delta, torch.zeros(len(q) - stop, 7, dtype=q.dtype))
        return q + torch.cat(pad)
    out = np.array(q, dtype=np.float64, copy=True)
    out[start:stop] += config.mu * h[:, None] * np.asarray(u_h, dtype=np.float64)[None, :]
    return out


def trajectory_features(q: torch.Tensor, features: Sequence[TorchFeature], objects: np.ndarray) -> torch.Tensor:
    """Phi(tau): each state feature summed over the waypoints of (..., T, 7) trajectories -> (..., F)."""
    states = make_states_torch(q, torch.as_tensor(objects, dtype=q.dtype))
    return torch.stack([f(states).sum(-1) for f in features], dim=-1)


def optimal_input(
    q: np.ndarray, index: int, target: float, feature: TorchFeature, objects: np.ndarray, config: OnlineConfig, init: np.ndarray
) -> np.ndarray:
    """u*_i = argmin ||u||^2 + penalty (Phi_i(deform(u)) - Phi_i(tau_H))^2, by L-BFGS from ``init``."""
    qt = torch.as_tensor(q, dtype=torch.float64)
    u = torch.tensor(init, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([u], lr=1.0, max_iter=config.solver_iters, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        phi = trajectory_features(deform(qt, index, u, config), [feature], objects)[0]
        loss = (u**2).sum() + config.penalty * (phi - target) ** 2
        loss.backward()
        return loss

    opt.step(closure)
    return u.detach().numpy()


def confidence(
    q: np.ndarray, index: int, u_h: np.ndarray, features: Sequence[TorchFeature], objects: np.ndarray,
    config: OnlineConfig = OnlineConfig(),
) -> np.ndarray:
    """beta_i = ||u*_i||^2 / | ||u_H||^2 - ||u*_i||^2 | per feature.  # Eq. 12

    High when the push is (nearly) the most efficient way to change feature i as much as it did;
    low when a much smaller push would have done the same, i.e. the push was about something else.
    """
    q = np.asarray(q, dtype=np.float64)
    u_h = np.asarray(u_h, dtype=np.float64)
    q_h = torch.as_tensor(deform(q, index, u_h, config))
    targets = trajectory_features(q_h, features, objects).detach().numpy()
    norm_h = float(u_h @ u_h)
    betas = []
    for feature, target in zip(features, targets):
        u_star = optimal_input(q, index, float(target), feature, objects, config, init=u_h)
        norm_star = float(u_star @ u_star)
        betas.append(norm_star / max(abs(norm_h - norm_star), 1e-12))
    return np.array(betas)


def feature_missing(beta: np.ndarray, epsilon: float = 0.1) -> bool:
    """The robot's features cannot explain the push: every confidence is below epsilon."""
    return bool(np.max(beta) < epsilon) if len(beta) else True


def update_weights(theta: np.ndarray, phi_h: np.ndarray, phi: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    """theta' = theta - alpha (Phi(tau_H) - Phi(tau)) on the feature that changed most, clipped >= 0.  # Eq. 11"""
    theta, diff = np.asarray(theta, dtype=np.float64), np.asarray(phi_h, dtype=np.float64) - np.asarray(phi, dtype=np.float64)
    if theta.shape != diff.shape:
        raise ValueError(f"theta: shape {theta.shape} does not match the feature difference {diff.shape}")
    i = int(np.argmax(np.abs(diff)))
    out = theta.copy()
    out[i] = max(0.0, out[i] - alpha * diff[i])
    return out
