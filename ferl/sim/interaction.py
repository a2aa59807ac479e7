"""Physical interactions detected from joint torques, transport-free (App. C.2: "records the
instantaneous deviation at 100 Hz until the interaction concludes").

An interaction begins when the external joint torque of any joint exceeds its threshold
(``|tau_ext[j]| > thresholds[j]``, the reference's per-joint test) and ends once every joint has
stayed below its threshold for ``release`` seconds. While it lasts, one :class:`InteractionSample`
is recorded every ``1 / rate`` seconds of the source's own clock (100 Hz): the time, the torques
(u_H, the person's input in joint space), the configuration, the reference configuration of the
trajectory being tracked and the waypoint just passed (so the deviation q - q_ref is known), the
EE position and the EE force that explains the torques (least squares on J^T F = tau).

    det = InteractionDetector(InteractionConfig())
    for each state:                                 # at the state rate (>= 100 Hz)
        for event in det.update(t, tau_ext, q, ee, tracking, jacobian):
            event.phase            # "start" (first sample) or "end" (the whole record)
            event.interaction      # Interaction: t, index, tau, q, q_ref, ee, force (m samples)

The torques are the *external* joint torques: what a torque-sensing arm (the JACO2) reports after
gravity compensation; the simulator computes them exactly (:meth:`Simulator.external_torques`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ferl.errors import FerlError
from ferl.robot.jaco import N_JOINTS

DEFAULT_THRESHOLDS: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.25)
"""Per-joint thresholds on |external torque| (N m). A 1.5 N push at a stretched-out hand gives about
1 N m at the shoulder; the wrist joints see much smaller torques (shorter lever arms)."""


class InteractionError(FerlError, ValueError):
    """Invalid detector settings or samples (the message names the field)."""


@dataclass(frozen=True)
class InteractionConfig:
    """How interactions are detected and recorded."""

    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS
    """Per-joint |external torque| (N m) above which the arm is being pushed."""
    rate: float = 100.0
    """Samples per second recorded while an interaction lasts (App. C.2: 100 Hz)."""
    release: float = 0.05
    """Seconds every joint must stay below its threshold before the interaction is over."""
    max_duration: float = 30.0
    """An interaction longer than this is closed (and a new one begins if the push goes on)."""

    def __post_init__(self) -> None:
        t = np.asarray(self.thresholds, dtype=float)
        if t.shape != (N_JOINTS,) or not np.all(np.isfinite(t)) or np.any(t <= 0):
            raise InteractionError(f"expected {N_JOINTS} positive torques (N m), got {self.thresholds!r}",
                                   field="InteractionConfig.thresholds")
        object.__setattr__(self, "thresholds", tuple(float(x) for x in t))
        for name in ("rate", "release", "max_duration"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise InteractionError(f"expected a positive number, got {v!r}", field=f"InteractionConfig.{name}")


@dataclass(frozen=True)
class Tracking:
    """Where the arm is on the trajectory it is executing (see :meth:`Simulator.tracking`)."""

    cmd_id: int
    """Id of the trajectory command."""
    index: int
    """Waypoint of the command just passed (0 .. n_waypoints - 1)."""
    q_ref: np.ndarray
    """(7,) the trajectory's configuration now."""
    time: float
    """Seconds since the trajectory began (frozen once it was interrupted or finished)."""
    n_waypoints: int
    running: bool
    """Still executing (neither finished nor interrupted)."""


@dataclass(frozen=True)
class InteractionSample:
    """One recorded instant of an interaction."""

    t: float
    tau: np.ndarray
    q: np.ndarray
    q_ref: np.ndarray
    index: int
    ee: np.ndarray
    force: np.ndarray


@dataclass(frozen=True)
class Interaction:
    """A physical interaction: its samples at ``rate`` Hz, in order."""

    id: int
    """Number of the interaction in this detector (1, 2, ...)."""
    cmd_id: int
    """Trajectory command being tracked when it began (-1: none)."""
    n_waypoints: int
    """Waypoints of that trajectory (0: none)."""
    t: np.ndarray
    """(m,) sample times (s, the source's clock)."""
    index: np.ndarray
    """(m,) int64 waypoint just passed at each sample (-1: no trajectory)."""
    tau: np.ndarray
    """(m, 7) external joint torques (N m): u_H of each sample."""
    q: np.ndarray
    """(m, 7) configurations."""
    q_ref: np.ndarray
    """(m, 7) reference configurations of the tracked trajectory (= q without one)."""
    ee: np.ndarray
    """(m, 3) EE positions."""
    force: np.ndarray
    """(m, 3) EE forces explaining the torques (least squares J^T F = tau; zeros without a Jacobian)."""
    end_time: float | None = None
    """When the interaction was over (None while it lasts)."""

    def __post_init__(self) -> None:
        m = len(self.t)
        for name, shape in (("index", (m,)), ("tau", (m, 7)), ("q", (m, 7)), ("q_ref", (m, 7)), ("ee", (m, 3)),
                            ("force", (m, 3))):
            if np.shape(getattr(self, name)) != shape:
                raise InteractionError(f"Interaction.{name}: expected shape {shape}, got {np.shape(getattr(self, name))}")

    @property
    def start_time(self) -> float:
        return float(self.t[0])

    @property
    def duration(self) -> float:
        """Seconds from the first sample to the end (or the last sample while it lasts)."""
        end = self.end_time if self.end_time is not None else float(self.t[-1])
        return end - float(self.t[0])

    @property
    def first_index(self) -> int:
        return int(self.index[0])

    @property
    def deviation(self) -> np.ndarray:
        """(m, 7) q - q_ref: how far the person moved the arm off the trajectory."""
        return self.q - self.q_ref

    @property
    def peak_torque(self) -> float:
        return float(np.max(np.abs(self.tau))) if len(self.tau) else 0.0

    @classmethod
    def from_samples(cls, id: int, cmd_id: int, n_waypoints: int, samples: list[InteractionSample],
                     end_time: float | None = None) -> "Interaction":
        return cls(id, int(cmd_id), int(n_waypoints),
                   np.array([s.t for s in samples], dtype=np.float64),
                   np.array([s.index for s in samples], dtype=np.int64),
                   np.array([s.tau for s in samples], dtype=np.float64).reshape(-1, 7),
                   np.array([s.q for s in samples], dtype=np.float64).reshape(-1, 7),
                   np.array([s.q_ref for s in samples], dtype=np.float64).reshape(-1, 7),
                   np.array([s.ee for s in samples], dtype=np.float64).reshape(-1, 3),
                   np.array([s.force for s in samples], dtype=np.float64).reshape(-1, 3),
                   end_time)


@dataclass(frozen=True)
class InteractionEvent:
    """``phase`` "start" (the interaction holds its first sample) or "end" (all of it)."""

    phase: str
    interaction: Interaction


def ee_force(tau: np.ndarray, jacobian: np.ndarray) -> np.ndarray:
    """F (3,) minimising ||J^T F - tau||: the force at the EE that explains joint torques (7,)."""
    j = np.asarray(jacobian, dtype=np.float64)
    if j.shape != (3, N_JOINTS):
        raise InteractionError(f"jacobian: expected shape (3, 7), got {j.shape}")
    return np.linalg.lstsq(j.T, np.asarray(tau, dtype=np.float64), rcond=None)[0]


def exceeds(tau: np.ndarray, thresholds: np.ndarray) -> bool:
    """Any joint's |torque| above its threshold."""
    return bool(np.any(np.abs(tau) > thresholds))


@dataclass
class InteractionDetector:
    """Turns a stream of (time, external torques, ...) into interactions (see the module docstring)."""

    config: InteractionConfig = field(default_factory=InteractionConfig)
    count: int = 0
    """Interactions begun so far."""

    def __post_init__(self) -> None:
        self._thr = np.asarray(self.config.thresholds, dtype=np.float64)
        self._period = 1.0 / self.config.rate
        self._samples: list[InteractionSample] = []
        self._next = 0.0
        self._quiet_since: float | None = None
        self._cmd = (-1, 0)

    @property
    def active(self) -> bool:
        return bool(self._samples)

    @property
    def recorded(self) -> int:
        """Samples of the interaction in progress so far (0: none)."""
        return len(self._samples)

    def current(self) -> Interaction | None:
        """The interaction in progress, with its samples so far (no ``end_time``); None without one."""
        return Interaction.from_samples(self.count, *self._cmd, self._samples) if self._samples else None

    def update(self, t: float, tau: np.ndarray, q: np.ndarray, ee: np.ndarray,
               tracking: Tracking | Callable[[], Tracking | None] | None = None,
               jacobian: Callable[[np.ndarray], np.ndarray] | np.ndarray | None = None) -> list[InteractionEvent]:
        """Feed one instant; returns the events it completes (usually none).

        ``tracking``: progress on the trajectory being executed, or a function giving it (called
        only for recorded samples); ``jacobian``: the (3, 7) EE position Jacobian, or a function of
        ``q`` giving it (likewise); without one the forces are zeros.
        """
        tau = np.asarray(tau, dtype=np.float64)
        if tau.shape != (N_JOINTS,) or not np.all(np.isfinite(tau)):
            raise InteractionError(f"tau: expected {N_JOINTS} finite joint torques, got {tau!r}")
        t = float(t)
        events: list[InteractionEvent] = []
        pushing = exceeds(tau, self._thr)
        if self._samples:
            too_long = t - self._samples[0].t >= self.config.max_duration
            if pushing:
                self._quiet_since = None
            elif self._quiet_since is None:
                self._quiet_since = t
            if too_long or (self._quiet_since is not None and t - self._quiet_since >= self.config.release - 1e-9):
                events.append(InteractionEvent("end", Interaction.from_samples(
                    self.count, *self._cmd, self._samples, end_time=self._quiet_since if not too_long else t)))
                self._samples = []
                self._quiet_since = None
        if pushing and callable(tracking):
            tracking = tracking()
        if pushing and not self._samples:
            self.count += 1
            self._cmd = (tracking.cmd_id, tracking.n_waypoints) if tracking is not None else (-1, 0)
            self._next = t
            self._record(t, tau, q, ee, tracking, jacobian)
            events.append(InteractionEvent("start", Interaction.from_samples(self.count, *self._cmd, self._samples)))
        elif pushing and t >= self._next - 1e-9:
            self._record(t, tau, q, ee, tracking, jacobian)
        return events

    def _record(self, t, tau, q, ee, tracking, jacobian) -> None:
        q = np.array(q, dtype=np.float64)
        if jacobian is None:
            force = np.zeros(3)
        else:
            force = ee_force(tau, jacobian(q) if callable(jacobian) else jacobian)
        same = tracking is not None and tracking.cmd_id == self._cmd[0]
        self._samples.append(InteractionSample(
            t, tau.copy(), q, np.array(tracking.q_ref, dtype=np.float64) if same else q.copy(),
            int(tracking.index) if same else -1, np.array(ee, dtype=np.float64), force))
        self._next += self._period
        if self._next <= t + 1e-9:  # after a gap (torques dipped below the thresholds): no burst of catch-up samples
            self._next = t + self._period

    def flush(self, t: float) -> list[InteractionEvent]:
        """End the interaction in progress now (e.g. when the source stops)."""
        if not self._samples:
            return []
        out = [InteractionEvent("end", Interaction.from_samples(self.count, *self._cmd, self._samples, end_time=float(t)))]
        self._samples = []
        self._quiet_since = None
        return out


__all__ = [
    "DEFAULT_THRESHOLDS", "Interaction", "InteractionConfig", "InteractionDetector", "InteractionError",
    "InteractionEvent", "InteractionSample", "Tracking", "ee_force", "exceeds",
]
