"""The torch backend of the 97-D raw state (:mod:`ferl.state`), with an analytic backward pass.

The planner builds the states of every upsampled waypoint of every problem and initialisation at
every iteration and back-propagates a cost through them, so this is its hot path. The forward is
the torch FK of :mod:`ferl.robot.fk_torch`; the backward (:class:`_States`) computes the gradient
of a loss L with respect to q_j from the gradients G_R_k, G_p_k with respect to every link's
rotation and origin, by the kinematic chain's geometric Jacobian (joint j turns links k >= j about
the axis z_j = R_j e_z through p_j):

    dL/dq_j = z_j . ( sum_{k>=j} m_k  -  p_j x sum_{k>=j} G_p_k ),
    m_k = sum_l R_k[:, l] x G_R_k[:, l]  +  p_k x G_p_k,

a handful of (..., 7, 3) operations instead of back-propagating through the chain.
"""

from __future__ import annotations

import torch

from ferl.robot.fk_torch import pose as fk_pose
from ferl.robot.jaco import N_JOINTS
from ferl.state import ANGLES, OBJECTS, STATE_DIM

LINKS = slice(ANGLES.stop, OBJECTS.start)
"""Rotations and origins of the links: the 84 values of the component-major pose, in its order."""

__all__ = ["make_states_torch", "link_heights"]


def _assemble(q: torch.Tensor, pose: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """The raw-state layout of :mod:`ferl.state` from angles (..., 7), the component-major pose (84, M)
    and object centres (..., 6)."""
    batch = q.shape[:-1]
    states = torch.empty(batch + (STATE_DIM,), dtype=q.dtype, device=q.device)
    states[..., ANGLES] = q
    states[..., LINKS] = pose.T.reshape(batch + (84,))
    states[..., OBJECTS] = objects
    return states


class _States(torch.autograd.Function):
    """q (..., 7), objects (..., 6) -> states (..., 97) with the geometric-Jacobian backward.

    The pose is computed and kept component-major, (84, M) for M configurations, so that every
    operation of the backward pass runs on contiguous rows.
    """

    @staticmethod
    def forward(ctx, q: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        pose = fk_pose(q)  # (84, M)
        ctx.save_for_backward(pose)
        ctx.batch = q.shape[:-1]
        return _assemble(q, pose, objects)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        (pose,) = ctx.saved_tensors
        m_count = pose.shape[1]
        g = grad.reshape(m_count, STATE_DIM)
        gpose = g[:, LINKS].T.contiguous()  # (84, M)
        rot = pose[:63].view(N_JOINTS, 3, 3, m_count)  # [k, i, l] = R_k[i, l]; rot[:, i] is (7, 3 l, M)
        pos = pose[63:].view(N_JOINTS, 3, m_count)
        g_rot = gpose[:63].view(N_JOINTS, 3, 3, m_count)
        g_pos = gpose[63:].view(N_JOINTS, 3, m_count)
        r0, r1, r2 = rot.unbind(1)
        h0, h1, h2 = g_rot.unbind(1)
        p0, p1, p2 = pos.unbind(1)
        f0, f1, f2 = g_pos.unbind(1)
        # m_k = sum_l R_k[:, l] x G_R_k[:, l] + p_k x G_p_k, component by component, (7, M) each
        m = [(r1 * h2 - r2 * h1).sum(1) + p1 * f2 - p2 * f1,
             (r2 * h0 - r0 * h2).sum(1) + p2 * f0 - p0 * f2,
             (r0 * h1 - r1 * h0).sum(1) + p0 * f1 - p1 * f0]
        suffix = lambda x: x.sum(0, keepdim=True) - x.cumsum(0) + x  # noqa: E731  sum over links >= k
        ms = [suffix(v) for v in m]
        fs = [suffix(v) for v in (f0, f1, f2)]
        # torque_j = sum_{k>=j} m_k - p_j x sum_{k>=j} G_p_k; dL/dq_j = z_j . torque_j, z_j = R_j[:, 2]
        t0 = ms[0] - (p1 * fs[2] - p2 * fs[1])
        t1 = ms[1] - (p2 * fs[0] - p0 * fs[2])
        t2 = ms[2] - (p0 * fs[1] - p1 * fs[0])
        g_joint = r0[:, 2] * t0 + r1[:, 2] * t1 + r2[:, 2] * t2  # (7, M)
        g_q = g[:, ANGLES] + g_joint.T
        g_obj = grad[..., OBJECTS] if ctx.needs_input_grad[1] else None
        return g_q.reshape(ctx.batch + (N_JOINTS,)), g_obj


def make_states_torch(q: torch.Tensor, objects, analytic_backward: bool = True) -> torch.Tensor:
    """States (..., 97) from joint angles ``q`` (..., 7) and object centres (6,) or (..., 6).

    The torch backend of :func:`ferl.state.make_states`. ``objects`` is broadcast against ``q``'s
    leading dimensions (e.g. (B, 1, 6) for q (B, T, 7)). Differentiable in ``q`` (first order, by
    the analytic backward; ``analytic_backward=False``: by autograd through the FK chain, the
    baseline of ``bench/planner.py``); dtype and device of ``q``.
    """
    if not isinstance(q, torch.Tensor):
        raise ValueError(f"q: expected a torch.Tensor, got {type(q).__name__}")
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension {N_JOINTS}, got shape {tuple(q.shape)}")
    objects = torch.as_tensor(objects, dtype=q.dtype, device=q.device)
    if objects.shape[-1] != 6:
        raise ValueError(f"objects: expected last dimension 6, got shape {tuple(objects.shape)}")
    objects = objects.expand(q.shape[:-1] + (6,))
    if not analytic_backward:
        return _assemble(q, fk_pose(q), objects)
    return _States.apply(q, objects)


def link_heights(states: torch.Tensor) -> torch.Tensor:
    """z of the 7 link origins (EE = link 7 last) of states (..., 97) -> (..., 7)."""
    return states[..., 72:91:3]
