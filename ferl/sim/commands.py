"""Commands the simulator accepts (transport-free, validated at construction).

Each command converts to and from plain ``(fields, arrays)`` dictionaries (:meth:`Command.parts`,
:func:`command_from_parts`), which is what the ``command`` bus message carries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields as dc_fields
from typing import Any, ClassVar, Mapping

import numpy as np

from ferl.errors import FerlError
from ferl.robot.jaco import N_JOINTS


class CommandError(FerlError, ValueError):
    """A command is malformed; the message names the command kind and the field."""


def _vec(kind: str, name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CommandError(f"{kind}.{name}: expected numbers of shape {shape}, got {value!r}") from None
    if a.shape != shape:
        raise CommandError(f"{kind}.{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CommandError(f"{kind}.{name}: contains NaN or infinite values")
    a.setflags(write=False)
    return a


def _duration(kind: str, value: Any, maximum: float = 3600.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) \
            or not math.isfinite(value) or not 0.0 < value <= maximum:
        raise CommandError(f"{kind}.duration: expected seconds in (0, {maximum}], got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Command:
    """Base class: ``kind`` names the command on the wire."""

    kind: ClassVar[str] = ""
    _arrays: ClassVar[tuple[str, ...]] = ()

    def parts(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(fields, arrays) of the ``command`` message (kind included in fields)."""
        f: dict[str, Any] = {"kind": self.kind}
        a: dict[str, np.ndarray] = {}
        for fld in dc_fields(self):
            v = getattr(self, fld.name)
            if v is None:
                continue
            if fld.name in self._arrays:
                a[fld.name] = np.asarray(v)
            else:
                f[fld.name] = list(v) if isinstance(v, tuple) else v
        return f, a


@dataclass(frozen=True)
class JointTarget(Command):
    """Move the position servos' targets to ``q`` (7,) at once (the servos then track it)."""

    kind: ClassVar[str] = "joint_target"
    _arrays: ClassVar[tuple[str, ...]] = ("q",)
    q: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "q", _vec(self.kind, "q", self.q, (N_JOINTS,)))


@dataclass(frozen=True)
class JointVelocity(Command):
    """Teleoperation in joint space: move the targets at ``dq`` (7,) rad/s for ``duration`` s."""

    kind: ClassVar[str] = "joint_velocity"
    _arrays: ClassVar[tuple[str, ...]] = ("dq",)
    dq: np.ndarray
    duration: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "dq", _vec(self.kind, "dq", self.dq, (N_JOINTS,)))
        object.__setattr__(self, "duration", _duration(self.kind, self.duration))


@dataclass(frozen=True)
class EEVelocity(Command):
    """Teleoperation of the EE (link 7 origin): linear ``v`` (3,) m/s and optional angular ``w`` (3,) rad/s.

    World frame; turned into joint velocities by the damped pseudo-inverse of the body Jacobian
    (``mujoco.mj_jacBody``) at the current targets, for ``duration`` s.
    """

    kind: ClassVar[str] = "ee_velocity"
    _arrays: ClassVar[tuple[str, ...]] = ("v", "w")
    v: np.ndarray
    w: np.ndarray | None = None
    duration: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "v", _vec(self.kind, "v", self.v, (3,)))
        if self.w is not None:
            object.__setattr__(self, "w", _vec(self.kind, "w", self.w, (3,)))
        object.__setattr__(self, "duration", _duration(self.kind, self.duration))


@dataclass(frozen=True)
class ExecuteTrajectory(Command):
    """Follow joint ``waypoints`` (n, 7) reached at ``times`` (n,) s after the command (linear in between).

    When ``times[0] > 0`` the arm moves from its current targets to ``waypoints[0]`` first.
    """

    kind: ClassVar[str] = "trajectory"
    _arrays: ClassVar[tuple[str, ...]] = ("waypoints", "times")
    waypoints: np.ndarray
    times: np.ndarray

    def __post_init__(self) -> None:
        w = np.array(self.waypoints, dtype=np.float64) if self.waypoints is not None else None
        if w is None or w.ndim != 2 or w.shape[1] != N_JOINTS or len(w) < 1:
            raise CommandError(f"{self.kind}.waypoints: expected shape (n, 7) with n >= 1, got {getattr(w, 'shape', None)}")
        object.__setattr__(self, "waypoints", _vec(self.kind, "waypoints", w, w.shape))
        t = _vec(self.kind, "times", self.times, (len(w),))
        if t[0] < 0 or np.any(np.diff(t) <= 0):
            raise CommandError(f"{self.kind}.times: expected non-negative, strictly increasing seconds, got {t.tolist()}")
        if t[-1] > 3600:
            raise CommandError(f"{self.kind}.times: longer than an hour ({t[-1]} s)")
        object.__setattr__(self, "times", t)


PUSH_MODES = ("yield", "spring")


@dataclass(frozen=True)
class Push(Command):
    """An external push: ``force`` (3,) N (and ``torque`` (3,) Nm) at the EE, world frame, for ``duration`` s.

    ``mode="yield"``: the servos give way (targets follow the arm) so the arm stays where it was
    pushed, like a person guiding a compliant arm; ``"spring"``: the servos hold their targets and
    the arm springs back afterwards.
    """

    kind: ClassVar[str] = "push"
    _arrays: ClassVar[tuple[str, ...]] = ("force", "torque")
    force: np.ndarray
    duration: float = 0.5
    torque: np.ndarray | None = None
    mode: str = "yield"
    max_force: ClassVar[float] = 500.0

    def __post_init__(self) -> None:
        f = _vec(self.kind, "force", self.force, (3,))
        if np.linalg.norm(f) > self.max_force:
            raise CommandError(f"{self.kind}.force: at most {self.max_force} N, got {np.linalg.norm(f):.1f} N")
        object.__setattr__(self, "force", f)
        if self.torque is not None:
            object.__setattr__(self, "torque", _vec(self.kind, "torque", self.torque, (3,)))
        object.__setattr__(self, "duration", _duration(self.kind, self.duration))
        if self.mode not in PUSH_MODES:
            raise CommandError(f"{self.kind}.mode: expected one of {PUSH_MODES}, got {self.mode!r}")


@dataclass(frozen=True)
class SetObjects(Command):
    """Move the objects: centres (6,) = slot a xyz + slot b xyz as stored in the raw state; optional labels."""

    kind: ClassVar[str] = "set_objects"
    _arrays: ClassVar[tuple[str, ...]] = ("objects",)
    objects: np.ndarray
    labels: tuple[str, str] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", _vec(self.kind, "objects", self.objects, (6,)))
        if self.labels is not None:
            labels = tuple(self.labels)
            if len(labels) != 2 or not all(isinstance(x, str) and x for x in labels):
                raise CommandError(f"{self.kind}.labels: expected two object names, got {self.labels!r}")
            object.__setattr__(self, "labels", labels)


@dataclass(frozen=True)
class Reset(Command):
    """Put the arm at rest at ``q`` (default: the home posture); cancels every running command."""

    kind: ClassVar[str] = "reset"
    _arrays: ClassVar[tuple[str, ...]] = ("q",)
    q: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.q is not None:
            object.__setattr__(self, "q", _vec(self.kind, "q", self.q, (N_JOINTS,)))


@dataclass(frozen=True)
class Stop(Command):
    """Cancel running commands and hold the arm where it is."""

    kind: ClassVar[str] = "stop"


COMMANDS: dict[str, type[Command]] = {
    c.kind: c for c in (JointTarget, JointVelocity, EEVelocity, ExecuteTrajectory, Push, SetObjects, Reset, Stop)
}


def command_from_parts(fields: Mapping[str, Any], arrays: Mapping[str, Any] | None = None) -> Command:
    """The command described by message ``fields`` (with ``kind``) and ``arrays``; CommandError if invalid."""
    kind = fields.get("kind")
    cls = COMMANDS.get(kind)  # type: ignore[arg-type]
    if cls is None:
        raise CommandError(f"command.kind: expected one of {sorted(COMMANDS)}, got {kind!r}")
    values = {**{k: v for k, v in fields.items() if k not in ("kind", "id")}, **dict(arrays or {})}
    names = {f.name for f in dc_fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise CommandError(f"{kind}: unexpected field(s) {unknown}; expected {sorted(names)}")
    try:
        return cls(**values)
    except TypeError as exc:
        raise CommandError(f"{kind}: {exc}") from None
