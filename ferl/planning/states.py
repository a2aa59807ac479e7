"""Raw 97-D states of planned trajectories, in torch, with an analytic backward pass.

The planner builds the states of every upsampled waypoint of every problem and initialisation at
every iteration and back-propagates a cost through them, so this is its hot path.

Forward (:func:`fk_fast`): the same link poses as :func:`ferl.robot.fk.fk_torch` (to ~1e-15) with
far less work, by two facts of the JACO2 chain: every fixed joint rotation ``Rot(rpy_k)`` is a
signed permutation (the rpy angles are multiples of pi/2), so ``R @ Rot(rpy_k)`` only reorders and
negates columns, and every joint offset has at most two non-zero coordinates; with the pose held
as 9 + 3 separate (...,) tensors each joint costs a dozen element-wise operations.

Backward (:class:`_States`): the gradient of a loss L with respect to q_j from the gradients G_R_k,
G_p_k with respect to every link's rotation and origin, by the kinematic chain's geometric Jacobian
(joint j turns links k >= j about the axis z_j = R_j e_z through p_j):

    dL/dq_j = z_j . ( sum_{k>=j} m_k  -  p_j x sum_{k>=j} G_p_k ),
    m_k = sum_l R_k[:, l] x G_R_k[:, l]  +  p_k x G_p_k,

a handful of (..., 7, 3) operations instead of back-propagating through the chain.
"""

from __future__ import annotations

import numpy as np
import torch

from ferl.robot.jaco import N_JOINTS, joint_origins

__all__ = ["make_states", "fk_fast", "link_heights"]


def _signed_permutations() -> tuple[tuple[tuple[int, float], ...], ...]:
    """Per joint, per column j of Rot(rpy_k): (row index of its non-zero entry, its sign)."""
    rot, _ = joint_origins()
    out = []
    for k, a in enumerate(rot):
        cols = []
        for j in range(3):
            i = int(np.argmax(np.abs(a[:, j])))
            if not (abs(abs(a[i, j]) - 1.0) < 1e-12 and np.sum(np.abs(a[:, j])) - 1.0 < 1e-12):
                raise AssertionError(f"joint {k + 1}: fixed rotation is not a signed permutation")
            cols.append((i, float(np.sign(a[i, j]))))
        out.append(tuple(cols))
    return tuple(out)


_PERM = _signed_permutations()
_OFFSETS = tuple(tuple((j, float(v)) for j, v in enumerate(t) if v != 0.0) for t in joint_origins()[1])

def _pose(q: torch.Tensor) -> torch.Tensor:
    """Component-major pose (84, M) of the M = prod(q.shape[:-1]) configurations: row
    9(k-1) + 3i + j holds R_k[i, j] (row-major, as in the raw state), row 63 + 3(k-1) + i p_k[i].

    The chain keeps the rotation as three columns, each a (3, M) tensor, so that ``R @ Rot(rpy_k)``
    is a reordering with sign flips and ``R @ Rz(q_k)`` six (3, M) operations.
    """
    qt = q.reshape(-1, N_JOINTS).T.contiguous()  # (7, M): each joint's angles contiguous
    m = qt.shape[1]
    cos, sin = torch.cos(qt), torch.sin(qt)
    eye = torch.eye(3, dtype=q.dtype, device=q.device)[:, :, None].expand(3, 3, m)
    cols = [eye[:, 0], eye[:, 1], eye[:, 2]]  # cols[j] = R[:, j], (3, M)
    p = torch.zeros((3, m), dtype=q.dtype, device=q.device)
    rot_cols, positions = [], []
    for k in range(N_JOINTS):
        for j, t in _OFFSETS[k]:  # p_k = p_{k-1} + R_{k-1} t_k
            p = p + cols[j] * t
        c0, c1, c2 = (cols[i] if sign > 0 else -cols[i] for (i, sign) in _PERM[k])  # R_{k-1} Rot(rpy_k)
        c, s = cos[k], sin[k]
        cols = [c0 * c + c1 * s, c1 * c - c0 * s, c2]  # right-multiply by Rz(q_k)
        rot_cols.append(torch.stack(cols, dim=1))  # (3 i, 3 j, M)
        positions.append(p)
    return torch.cat([torch.stack(rot_cols).reshape(63, m), torch.stack(positions).reshape(21, m)])


def fk_fast(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Link rotations (..., 7, 3, 3) and origins (..., 7, 3) of joint angles q (..., 7).

    Differentiable by autograd (through the element-wise chain); :func:`make_states` uses the
    analytic backward instead.
    """
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension {N_JOINTS}, got shape {tuple(q.shape)}")
    pose = _pose(q).T
    batch = q.shape[:-1]
    return pose[:, :63].reshape(batch + (N_JOINTS, 3, 3)), pose[:, 63:].reshape(batch + (N_JOINTS, 3))


class _States(torch.autograd.Function):
    """q (..., 7), objects (..., 6) -> states (..., 97) with the geometric-Jacobian backward.

    The pose is computed and kept component-major, (84, M) for M configurations, so that every
    operation of the backward pass runs on contiguous rows.
    """

    @staticmethod
    def forward(ctx, q: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        batch = q.shape[:-1]
        pose = _pose(q)  # (84, M)
        states = torch.empty(batch + (97,), dtype=q.dtype, device=q.device)
        states[..., 0:7] = q
        states[..., 7:91] = pose.T.reshape(batch + (84,))
        states[..., 91:97] = objects
        ctx.save_for_backward(pose)
        ctx.batch = batch
        return states

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        (pose,) = ctx.saved_tensors
        m_count = pose.shape[1]
        g = grad.reshape(m_count, 97)
        gpose = g[:, 7:91].T.contiguous()  # (84, M)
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
        g_q = g[:, 0:7] + g_joint.T
        g_obj = grad[..., 91:97] if ctx.needs_input_grad[1] else None
        return g_q.reshape(ctx.batch + (N_JOINTS,)), g_obj


def make_states(q: torch.Tensor, objects) -> torch.Tensor:
    """States (..., 97) from joint angles ``q`` (..., 7) and object centres (6,) or (..., 6).

    The torch twin of :func:`ferl.state.make_states`. ``objects`` is broadcast against ``q``'s leading
    dimensions (e.g. (B, 1, 6) for q (B, T, 7)). Differentiable in ``q`` (first order, analytic
    backward); dtype and device of ``q``.
    """
    if not isinstance(q, torch.Tensor):
        raise ValueError(f"q: expected a torch.Tensor, got {type(q).__name__}")
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension {N_JOINTS}, got shape {tuple(q.shape)}")
    objects = torch.as_tensor(objects, dtype=q.dtype, device=q.device)
    if objects.shape[-1] != 6:
        raise ValueError(f"objects: expected last dimension 6, got shape {tuple(objects.shape)}")
    return _States.apply(q, objects.expand(q.shape[:-1] + (6,)))


def link_heights(states: torch.Tensor) -> torch.Tensor:
    """z of the 7 link origins (EE = link 7 last) of states (..., 97) -> (..., 7)."""
    return states[..., 72:91:3]
