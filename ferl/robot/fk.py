"""Forward kinematics of the JACO2 chain: vectorised numpy and batched, differentiable torch.

Both return, per configuration, the rotations (7, 3, 3) and origins (7, 3) of links 1..7 in the
robot base frame. The MuJoCo model (``ferl.robot.mjcf``) is a third, independent implementation.
"""

from __future__ import annotations

import numpy as np

from ferl.robot.jaco import N_JOINTS, joint_origins

_ROT, _TRANS = joint_origins()


def fk(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Link rotations (..., 7, 3, 3) and origins (..., 7, 3) for joint angles ``q`` (..., 7)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension {N_JOINTS}, got shape {q.shape}")
    batch = q.shape[:-1]
    c, s = np.cos(q), np.sin(q)
    rot = np.empty(batch + (N_JOINTS, 3, 3))
    pos = np.empty(batch + (N_JOINTS, 3))
    r = np.broadcast_to(np.eye(3), batch + (3, 3))
    p = np.zeros(batch + (3,))
    for k in range(N_JOINTS):
        p = p + np.einsum("...ij,j->...i", r, _TRANS[k])
        r = r @ _ROT[k]
        ck, sk = c[..., k, None], s[..., k, None]
        # right-multiply by Rz(q_k): columns 0 and 1 mix
        col0 = r[..., :, 0] * ck + r[..., :, 1] * sk
        col1 = -r[..., :, 0] * sk + r[..., :, 1] * ck
        r = np.stack([col0, col1, r[..., :, 2]], axis=-1)
        rot[..., k, :, :] = r
        pos[..., k, :] = p
    return rot, pos


def fk_torch(q: "torch.Tensor") -> tuple["torch.Tensor", "torch.Tensor"]:
    """Differentiable batched FK: ``q`` (..., 7) -> rotations (..., 7, 3, 3), origins (..., 7, 3)."""
    import torch

    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension {N_JOINTS}, got shape {tuple(q.shape)}")
    rot0 = torch.as_tensor(_ROT, dtype=q.dtype, device=q.device)
    trans0 = torch.as_tensor(_TRANS, dtype=q.dtype, device=q.device)
    batch = q.shape[:-1]
    c, s = torch.cos(q), torch.sin(q)
    r = torch.eye(3, dtype=q.dtype, device=q.device).expand(batch + (3, 3))
    p = torch.zeros(batch + (3,), dtype=q.dtype, device=q.device)
    rots, poss = [], []
    for k in range(N_JOINTS):
        p = p + r @ trans0[k]
        r = r @ rot0[k]
        ck, sk = c[..., k, None], s[..., k, None]
        col0 = r[..., :, 0] * ck + r[..., :, 1] * sk
        col1 = -r[..., :, 0] * sk + r[..., :, 1] * ck
        r = torch.stack([col0, col1, r[..., :, 2]], dim=-1)
        rots.append(r)
        poss.append(p)
    return torch.stack(rots, dim=-3), torch.stack(poss, dim=-2)
