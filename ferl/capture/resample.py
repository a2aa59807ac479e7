"""From a recorded segment of states to a feature trace: trim the still ends, resample along the path.

Trimming keeps the samples from the last still one before the motion to the first still one after
it (still = ``max |dq_i| < rest_speed``). Resampling places ``n`` states at equal arc length along
the path, measured in joint space (``||dq||_2`` of consecutive angles, rad: the default, it also
sees pure rotations of the hand, as in the coffee feature) or in EE space (``||dp_EE||_2``, m).
Joint angles and times are interpolated linearly in arc length and each state is rebuilt by forward
kinematics (:func:`ferl.state.make_states`), so rotations stay orthonormal.
"""

from __future__ import annotations

import numpy as np

from ferl.errors import FerlError
from ferl.state import make_states

SPACES = ("joint", "ee")


class CaptureError(FerlError, ValueError):
    """A segment cannot become a trace (no motion, too short) or a capture action is invalid now."""


def moving_mask(dq: np.ndarray, rest_speed: float) -> np.ndarray:
    """(m,) True where the arm moves (``max_i |dq_i| >= rest_speed``)."""
    return np.max(np.abs(np.asarray(dq, dtype=float)), axis=-1) >= rest_speed


def trim_still(dq: np.ndarray, rest_speed: float) -> slice:
    """Slice of the samples from the last still one before the first motion to the first still one after the last."""
    moving = moving_mask(dq, rest_speed)
    idx = np.flatnonzero(moving)
    if idx.size == 0:
        raise CaptureError(f"no motion: every sample is still (max |dq| < {rest_speed} rad/s)")
    return slice(max(int(idx[0]) - 1, 0), min(int(idx[-1]) + 2, len(moving)))


def arc_length(q: np.ndarray, ee: np.ndarray | None = None, space: str = "joint") -> np.ndarray:
    """(m,) cumulative path length of the samples, in joint space (rad) or EE space (m)."""
    if space not in SPACES:
        raise CaptureError(f"space: expected one of {SPACES}, got {space!r}")
    x = np.asarray(q if space == "joint" else ee, dtype=float)
    if x is None or x.ndim != 2:
        raise CaptureError(f"arc_length: {space} coordinates must be (m, d)")
    step = np.linalg.norm(np.diff(x, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


def resample_path(q: np.ndarray, times: np.ndarray, objects: np.ndarray, n: int, *,
                  ee: np.ndarray | None = None, space: str = "joint") -> tuple[np.ndarray, np.ndarray]:
    """``n`` raw states (n, 97) and their times at equal arc length along the path of ``q`` (m, 7)."""
    q = np.asarray(q, dtype=float)
    times = np.asarray(times, dtype=float)
    if n < 2:
        raise CaptureError(f"n_states: expected at least 2, got {n}")
    if len(q) < 2:
        raise CaptureError(f"a trace needs at least 2 samples, got {len(q)}")
    s = arc_length(q, ee, space)
    if s[-1] <= 0.0:
        raise CaptureError("no motion: the path has zero length")
    # Drop zero-length steps so arc length is strictly increasing (interp needs it).
    keep = np.concatenate([[True], np.diff(s) > 0])
    s, qk, tk = s[keep], q[keep], times[keep]
    objk = np.asarray(objects, dtype=float)[keep]
    target = np.linspace(0.0, s[-1], n)
    q_new = np.stack([np.interp(target, s, qk[:, j]) for j in range(q.shape[1])], axis=1)
    t_new = np.interp(target, s, tk)
    nearest = np.clip(np.searchsorted(s, target), 0, len(s) - 1)
    return make_states(q_new, objk[nearest]), t_new
