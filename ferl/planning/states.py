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

Entry = "torch.Tensor | float"


def _times(x, sign: float):
    return (x if sign > 0 else -x) if isinstance(x, torch.Tensor) else x * sign


def _chain(q: torch.Tensor) -> tuple[list, list]:
    """Per link k: rotation columns cols[k][j][i] = R_k[i, j] and origin p[k][i], (M,) tensors for
    the M = prod(q.shape[:-1]) configurations."""
    qt = q.reshape(-1, N_JOINTS).T.contiguous()  # rows of one joint: contiguous operands below
    cos, sin = torch.cos(qt).unbind(0), torch.sin(qt).unbind(0)
    cols: list[list] = [[1.0 if i == j else 0.0 for i in range(3)] for j in range(3)]
    p: list = [0.0, 0.0, 0.0]
    rots, poss = [], []
    for k in range(N_JOINTS):
        for j, t in _OFFSETS[k]:  # p_k = p_{k-1} + R_{k-1} t_k
            p = [p[i] + cols[j][i] * t for i in range(3)]
        perm = [[_times(cols[i][r], s) for r in range(3)] for (i, s) in _PERM[k]]  # R_{k-1} Rot(rpy_k)
        c, s = cos[k], sin[k]
        c0, c1 = perm[0], perm[1]
        new0 = [c0[i] * c + c1[i] * s for i in range(3)]  # right-multiply by Rz(q_k)
        new1 = [c1[i] * c - c0[i] * s for i in range(3)]
        cols = [new0, new1, perm[2]]
        rots.append(cols)
        poss.append(p)
    return rots, poss


def _pose_columns(q: torch.Tensor) -> list[torch.Tensor]:
    """The 63 rotation entries (row-major per link) and 21 origin coordinates, each (M,)."""
    rots, poss = _chain(q)
    like = rots[0][0][0]
    full = lambda x: x if isinstance(x, torch.Tensor) else torch.full_like(like, float(x))  # noqa: E731
    return ([full(cols[j][i]) for cols in rots for i in range(3) for j in range(3)]
            + [full(v) for p in poss for v in p])


def fk_fast(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Link rotations (..., 7, 3, 3) and origins (..., 7, 3) of joint angles q (..., 7).

    Differentiable by autograd (through the element-wise chain); :func:`make_states` uses the
    analytic backward instead.
    """
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension {N_JOINTS}, got shape {tuple(q.shape)}")
    cols = _pose_columns(q)
    batch = q.shape[:-1]
    return (torch.stack(cols[:63], dim=-1).reshape(batch + (N_JOINTS, 3, 3)),
            torch.stack(cols[63:], dim=-1).reshape(batch + (N_JOINTS, 3)))


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along dimension -2 (the xyz components) of (..., 3, M) tensors."""
    a0, a1, a2 = a.unbind(-2)
    b0, b1, b2 = b.unbind(-2)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-2)


class _States(torch.autograd.Function):
    """q (..., 7), objects (..., 6) -> states (..., 97) with the geometric-Jacobian backward.

    The pose is computed and kept component-major, (84, M) for M configurations, so that every
    operation of the backward pass runs on contiguous rows.
    """

    @staticmethod
    def forward(ctx, q: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        batch = q.shape[:-1]
        pose = torch.stack(_pose_columns(q.reshape(-1, N_JOINTS)), dim=0)  # (84, M)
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
        rot = pose[:63].view(N_JOINTS, 3, 3, m_count)  # [k, i, l, M] = R_k[i, l]
        pos = pose[63:].view(N_JOINTS, 3, m_count)
        g_rot = gpose[:63].view(N_JOINTS, 3, 3, m_count)
        g_pos = gpose[63:].view(N_JOINTS, 3, m_count)
        # m_k = sum_l R_k[:, l] x G_R_k[:, l] + p_k x G_p_k   (columns l moved before the components)
        m = _cross(rot.transpose(1, 2), g_rot.transpose(1, 2)).sum(1) + _cross(pos, g_pos)
        m_suffix = m.flip(0).cumsum(0).flip(0)
        f_suffix = g_pos.flip(0).cumsum(0).flip(0)
        torque = m_suffix - _cross(pos, f_suffix)
        axis = rot[:, :, 2]  # z_j = third column of R_j, (7, 3, M)
        g_q = g[:, 0:7] + (axis * torque).sum(1).T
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
