"""Forward kinematics of the JACO2 chain in torch: batched, differentiable, and fast.

The same link poses as :func:`ferl.robot.fk.fk` (the numpy backend; to ~1e-15) with far less work,
by two facts of the JACO2 chain: every fixed joint rotation ``Rot(rpy_k)`` is a signed permutation
(the rpy angles are multiples of pi/2), so ``R @ Rot(rpy_k)`` only reorders and negates columns,
and every joint offset has at most two non-zero coordinates; with the pose held as 9 + 3 separate
(...,) tensors each joint costs a dozen element-wise operations. :func:`pose` is the chain
component-major (what :mod:`ferl.state_torch` builds states and its analytic backward from);
:func:`fk_torch` the same poses as (..., 7, 3, 3) rotations and (..., 7, 3) origins.
"""

from __future__ import annotations

import numpy as np
import torch

from ferl.robot.jaco import N_JOINTS, joint_origins

__all__ = ["fk_torch", "pose"]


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


def pose(q: torch.Tensor) -> torch.Tensor:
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


def fk_torch(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Link rotations (..., 7, 3, 3) and origins (..., 7, 3) of joint angles q (..., 7).

    Differentiable by autograd (through the element-wise chain);
    :func:`ferl.state_torch.make_states_torch` uses an analytic backward instead.
    """
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension {N_JOINTS}, got shape {tuple(q.shape)}")
    p = pose(q).T
    batch = q.shape[:-1]
    return p[:, :63].reshape(batch + (N_JOINTS, 3, 3)), p[:, 63:].reshape(batch + (N_JOINTS, 3))
