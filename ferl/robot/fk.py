"""Forward kinematics of the JACO2 chain, vectorised numpy (the torch backend: :mod:`ferl.robot.fk_torch`).

Both return, per configuration, the rotations (7, 3, 3) and origins (7, 3) of links 1..7 in the
robot base frame. The MuJoCo model (``ferl.world.mjcf``) is a third, independent implementation.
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


def fk_single(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint axes (7, 3), link origins (7, 3) and EE rotation (3, 3) of one configuration (7,).

    The chain of :func:`fk` for one configuration, for the IK loops of :mod:`ferl.teach.ik`: about 9
    times faster than :func:`fk` on a single configuration (no batch broadcasting). Its rounding differs
    from :func:`fk`'s (matrix products instead of column mixing, ~1e-16), and the expert's traces
    (``TEACHER_VERSION``) depend on it bit for bit, so the two are kept as they are.
    """
    c, s = np.cos(q), np.sin(q)
    r = np.eye(3)
    p = np.zeros(3)
    axes = np.empty((N_JOINTS, 3))
    pos = np.empty((N_JOINTS, 3))
    for k in range(N_JOINTS):
        p = p + r @ _TRANS[k]
        r = r @ _ROT[k]
        axes[k] = r[:, 2]
        pos[k] = p
        r = r @ np.array([[c[k], -s[k], 0.0], [s[k], c[k], 0.0], [0.0, 0.0, 1.0]])
    return axes, pos, r
