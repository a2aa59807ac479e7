"""How a person moves the arm: timing, smooth jitter and hesitations of a kinesthetic motion.

A teacher's motion through key EE poses is built in three steps:

1. :func:`progress_profile` - the progress ``s(t)`` in [0, 1] of each segment follows a
   minimum-jerk speed bell (people start and stop smoothly) with optional hesitations (dips of the
   speed to nearly zero for a fraction of a second).
2. :func:`smooth_noise` - a low-frequency random wobble (a few random sinusoids) added to the EE
   position and orientation targets; it keeps moving while progress pauses, so the recorded
   feature values are not perfectly monotone, as in the published traces (85-91 % monotone steps).
3. The EE targets are tracked with IK (:func:`ferl.teach.ik.track`) and the timing stretched until
   every joint respects :attr:`HumanStyle.joint_speed_limit`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HumanStyle:
    """Parameters of a simulated person's kinesthetic motion (ranges are sampled per trace)."""

    rate: float = 50.0
    """Sampling rate of the dense joint path (Hz)."""
    ee_speed: tuple[float, float] = (0.05, 0.12)
    """Mean EE speed of a segment (m/s); the minimum-jerk peak is 1.875 times the mean."""
    rot_speed: tuple[float, float] = (0.3, 0.45)
    """Mean angular speed of the EE when re-orienting (rad/s)."""
    min_segment: float = 1.0
    """Shortest duration of a segment (s)."""
    joint_speed_limit: tuple[float, ...] = (0.65, 0.65, 0.65, 0.65, 0.85, 0.85, 0.85)
    """Largest speed per joint (rad/s) of the dense path: the JACO2's actuator limits (36 deg/s for the
    large actuators 1-4, 48 deg/s for the small ones 5-7)."""
    jitter: tuple[float, float] = (0.004, 0.009)
    """RMS of the positional wobble per axis (m)."""
    jitter_rot: float = 0.03
    """RMS of the orientation wobble per axis (rad)."""
    jitter_hz: tuple[float, float] = (0.4, 1.6)
    """Frequencies of the wobble's sinusoids (Hz)."""
    hesitation_prob: float = 0.35
    """Chance per segment of one hesitation."""
    hesitation_s: tuple[float, float] = (0.3, 0.8)
    """Duration of a hesitation (s)."""
    bow: float = 0.08
    """Largest sideways bow of a straight segment, as a fraction of its length."""
    ramp_s: float = 0.4
    """Time over which the wobble fades in at the start (the start pose is held exactly)."""


def min_jerk_speed(u: np.ndarray) -> np.ndarray:
    """Speed profile ds/du = 30 u^2 (1 - u)^2 of a minimum-jerk motion on u in [0, 1]."""
    return 30.0 * u**2 * (1.0 - u) ** 2


def progress_profile(duration: float, rate: float, rng: np.random.Generator, style: HumanStyle) -> np.ndarray:
    """Progress s (n,) from 0 to 1 at ``rate`` Hz over ``duration`` s plus any hesitation.

    A hesitation multiplies the speed by a dip close to zero around a random point of the segment
    and lengthens the segment by its duration.
    """
    hes = rng.random() < style.hesitation_prob
    h_len = rng.uniform(*style.hesitation_s) if hes else 0.0
    total = duration + h_len
    n = max(int(round(total * rate)) + 1, 3)
    t = np.linspace(0.0, total, n)
    speed = min_jerk_speed(np.clip(t / total, 0.0, 1.0))
    if hes:
        centre = rng.uniform(0.25, 0.8) * total
        dip = 1.0 - 0.95 * np.exp(-0.5 * ((t - centre) / (0.35 * h_len)) ** 2)
        speed = speed * dip
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
    return s / s[-1]


def smooth_noise(t: np.ndarray, rms: float, dim: int, rng: np.random.Generator, hz: tuple[float, float],
                 n_waves: int = 4) -> np.ndarray:
    """Smooth random wobble (len(t), dim): a sum of ``n_waves`` random sinusoids with RMS ``rms``."""
    f = rng.uniform(*hz, size=(n_waves, dim))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(n_waves, dim))
    amp = rng.normal(size=(n_waves, dim))
    amp *= rms * np.sqrt(2.0 / np.maximum((amp**2).sum(0), 1e-12))
    return (amp[None] * np.sin(2.0 * np.pi * f[None] * t[:, None, None] + phase[None])).sum(1)


def ramp(t: np.ndarray, seconds: float) -> np.ndarray:
    """Smooth fade-in from 0 at t = 0 to 1 after ``seconds``."""
    if seconds <= 0:
        return np.ones_like(t)
    u = np.clip(t / seconds, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def resample(t: np.ndarray, q: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` states uniformly in time over a dense joint path (t (T,), q (T, 7)), linearly interpolated."""
    if n < 2:
        raise ValueError(f"n: expected at least 2 states, got {n}")
    ts = np.linspace(t[0], t[-1], n)
    qs = np.stack([np.interp(ts, t, q[:, j]) for j in range(q.shape[1])], axis=1)
    return ts, qs


def monotone_fraction(values: np.ndarray, tol: float = 1e-9) -> float:
    """Fraction of steps of a high -> low sequence that do not increase (ties count as monotone)."""
    d = np.diff(np.asarray(values, dtype=float))
    return float(np.mean(d <= tol)) if len(d) else 1.0
