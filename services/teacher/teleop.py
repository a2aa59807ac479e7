"""A scripted person at the controls: teaches feature traces by teleoperating the simulated arm.

For each trace the teacher takes a simulated expert's motion (:func:`ferl.teach.expert_motion`:
a dense joint path a person would follow, with its relative values v0/vn and scene), then does
what a person at a joystick does:

1. puts the objects where the motion expects them (``set_objects``) and the arm at the start
   (``reset`` to the first configuration: the person places the arm before recording);
2. presses *record* on capture (``record`` with the feature, v0, vn) and waits for the ack;
3. streams joint-velocity commands at ``control_rate`` Hz of simulated time, paced by the state
   stream: the path's velocity plus a proportional correction of the measured joint error
   (:func:`teleop_velocity`), each command valid for a short ``command_duration`` so that the arm
   stops by itself if the operator goes quiet;
4. stops, waits for the arm to come to rest, presses *stop* and waits until capture has stored
   and announced the trace.

Every wait has a timeout on the wall clock and fails with :class:`TeachingError` naming what did
not happen.
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ferl.errors import FerlError
from ferl.robot.jaco import LIMITED
from ferl.sim.commands import Command, JointVelocity, Reset, SetObjects, Stop
from ..common.codec import Message
from ..common.messages import encode_command


class TeachingError(FerlError, RuntimeError):
    """The teacher could not complete a trace (a service did not answer in time)."""


@dataclass(frozen=True)
class TeleopConfig:
    """How the scripted person operates the arm."""

    control_rate: float = 50.0
    """Joint-velocity commands per simulated second."""
    gain: float = 4.0
    """Proportional correction of the joint error (1/s)."""
    command_duration: float = 0.1
    """Simulated seconds each velocity command stays valid."""
    rest_speed: float = 0.02
    """Largest joint speed (rad/s) at which the arm counts as at rest."""
    settle: float = 0.3
    """Simulated seconds the arm must be at rest before *stop* is pressed."""
    timeout: float = 30.0
    """Wall-clock seconds any single wait may take."""
    pace: float = 1.0
    """How much faster than the simulated expert the person moves (the path is the same)."""
    max_joint_speed: float = 1.2
    """Joint speed (rad/s) the paced path may not exceed (the sim's teleoperation limit is 1.5)."""

    def __post_init__(self) -> None:
        for name in ("control_rate", "gain", "command_duration", "rest_speed", "settle", "timeout", "pace",
                     "max_joint_speed"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"TeleopConfig.{name}: expected a positive number, got {v!r}")


def expert_motion_retrying(feature: str, seed: int, index: int, attempts: int = 3):
    """``ferl.teach.expert_motion`` of trace ``index``, with fresh draws if the expert finds no plan."""
    from ferl.teach.expert import TeachingFailed, expert_motion

    for attempt in range(attempts):
        try:
            return expert_motion(feature, np.random.default_rng([seed, index, attempt]), None, index)
        except TeachingFailed:
            if attempt == attempts - 1:
                raise


def paced(t: np.ndarray, q: np.ndarray, pace: float, max_speed: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(t', qd') of the path ``q`` (T, 7) at ``t`` sped up by ``pace``, slowed so no joint exceeds ``max_speed``."""
    t = np.asarray(t, dtype=float) - float(t[0])
    peak = float(np.max(np.abs(np.gradient(q, t, axis=0)))) if len(t) > 1 else 0.0
    pace = min(pace, max_speed / peak) if peak > 0 else pace
    tp = t / pace
    return tp, np.gradient(q, tp, axis=0), pace


def joint_error(q_ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """q_ref - q, wrapped to (-pi, pi] on the continuous joints."""
    e = np.asarray(q_ref, dtype=float) - np.asarray(q, dtype=float)
    wrapped = (e + np.pi) % (2 * np.pi) - np.pi
    return np.where(LIMITED, e, wrapped)


def teleop_velocity(t: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: float, q_measured: np.ndarray,
                    gain: float) -> np.ndarray:
    """Joint velocity (7,) at path time ``tau``: the path's velocity + ``gain`` x the joint error."""
    tau = float(np.clip(tau, t[0], t[-1]))
    q_ref = np.array([np.interp(tau, t, q[:, j]) for j in range(q.shape[1])])
    qd_ref = np.array([np.interp(tau, t, qd[:, j]) for j in range(q.shape[1])])
    return qd_ref + gain * joint_error(q_ref, q_measured)


class StateWatch:
    """The latest ``state`` message of the sim and a way to wait for a condition on it."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.latest: Message | None = None
        self.count = 0

    def __call__(self, msg: Message, key: str) -> None:
        with self._cond:
            self.latest = msg
            self.count += 1
            self._cond.notify_all()

    def next(self, after: int, timeout: float) -> tuple[Message, int]:
        """The first state newer than message number ``after``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.count <= after:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TeachingError(f"no state from the sim for {timeout:.0f} s")
                self._cond.wait(left)
            return self.latest, self.count  # type: ignore[return-value]

    def wait(self, condition: Callable[[Message], bool], timeout: float, what: str) -> Message:
        deadline = time.monotonic() + timeout
        n = 0
        while True:
            msg, n = self.next(n, max(deadline - time.monotonic(), 0.001))
            if condition(msg):
                return msg
            if time.monotonic() > deadline:
                raise TeachingError(f"timed out after {timeout:.0f} s waiting for {what}")


class AckWatch:
    """Capture's acknowledgements, looked up by command id."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.acks: list[dict[str, Any]] = []

    def __call__(self, msg: Message, key: str) -> None:
        with self._cond:
            self.acks.append(dict(msg.fields))
            self._cond.notify_all()

    def wait(self, cmd_id: int, events: tuple[str, ...], timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for a in self.acks:
                    if a.get("cmd_id") == cmd_id and a.get("event") in events + ("rejected",):
                        return a
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TeachingError(f"capture did not acknowledge command {cmd_id} ({'/'.join(events)}) "
                                        f"within {timeout:.0f} s")
                self._cond.wait(left)


@dataclass(frozen=True)
class TaughtTrace:
    """What one taught trace produced."""

    feature: str
    trace_id: str
    v0: float
    vn: float
    duration: float
    """Simulated seconds of teleoperation."""
    commands: int
    """Joint-velocity commands streamed."""


class Teacher:
    """Teaches features through a :class:`services.common.bus.Bus` (sim commands + capture buttons)."""

    def __init__(self, bus, config: TeleopConfig = TeleopConfig(), log=None, viz=None,
                 executor: Executor | None = None, stop: threading.Event | None = None):
        self.bus, self.keys, self.config = bus, bus.keys, config
        self.stop = stop
        self.log = log or bus.log
        self.viz = viz
        self.states = StateWatch()
        self.acks = AckWatch()
        bus.subscribe(self.keys.sim_state, "state", self.states)
        bus.subscribe(self.keys.capture_ack, "trace-ack", self.acks)
        self._cmd_id = 0
        # The expert's IK runs in its own process (spawned: no fork of this process's zenoh threads),
        # so computing the next motion never delays the command stream of the current one.
        self._pool = executor or ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    # --- sending -----------------------------------------------------------------------------------
    def _next_id(self) -> int:
        self._cmd_id += 1
        return self._cmd_id

    def send(self, cmd: Command) -> int:
        cmd_id = self._next_id()
        self.bus.put_encoded(self.keys.sim_cmd, "command", encode_command(cmd, cmd_id))
        return cmd_id

    def press(self, action: str, **fields: Any) -> int:
        cmd_id = self._next_id()
        self.bus.put(self.keys.capture_cmd, "capture-command", {"action": action, "id": cmd_id, **fields})
        return cmd_id

    def _applied(self, cmd_id: int, what: str) -> Message:
        return self.states.wait(lambda m: int(m.fields["cmd_id"]) >= cmd_id, self.config.timeout, what)

    def _at_rest(self, what: str) -> Message:
        """Wait until the arm has been still for ``settle`` simulated seconds."""
        still_since: list[float] = []

        def still(m: Message) -> bool:
            if float(np.max(np.abs(m.arrays["dq"]))) > self.config.rest_speed:
                still_since.clear()
                return False
            if not still_since:
                still_since.append(float(m.fields["sim_time"]))
            return float(m.fields["sim_time"]) - still_since[0] >= self.config.settle

        return self.states.wait(still, self.config.timeout, what)

    # --- teaching ----------------------------------------------------------------------------------
    def motions(self, feature: str, n: int, seed: int) -> list[Future]:
        """The ``n`` expert motions of ``feature``, computed in the background in order."""
        return [self._pool.submit(expert_motion_retrying, feature, seed, i) for i in range(n)]

    def teach(self, feature: str, n: int, seed: int = 0, on_trace: Callable[[TaughtTrace], None] | None = None,
              motions: list[Future] | None = None) -> list[TaughtTrace]:
        """Teach ``n`` traces of ``feature``; returns what capture stored for each."""
        self.press("configure", feature=feature, auto=False)
        motions = motions if motions is not None else self.motions(feature, n, seed)
        out = []
        for i, fut in enumerate(motions):
            motion = fut.result(timeout=600)
            taught = self.teach_motion(feature, motion)
            out.append(taught)
            self.log.info("taught", feature=feature, index=i, id=taught.trace_id, v0=taught.v0, vn=taught.vn,
                          seconds=round(taught.duration, 2), commands=taught.commands)
            if on_trace is not None:
                on_trace(taught)
        return out

    def teach_motion(self, feature: str, motion) -> TaughtTrace:
        """One trace: place, record, teleoperate along ``motion`` (t, q, v0, vn, scene), stop."""
        cfg = self.config
        q = np.asarray(motion.q, dtype=float)
        t, qd, _ = paced(motion.t, q, cfg.pace, cfg.max_joint_speed)
        scene = motion.scene
        self.send(SetObjects(objects=scene.objects, labels=tuple(scene.labels)))
        self._applied(self.send(Reset(q=q[0])), "the sim to reset the arm to the start")
        self._at_rest("the arm at rest at the start")
        rec = self.press("record", feature=feature, v0=float(motion.v0), vn=float(motion.vn))
        ack = self.acks.wait(rec, ("recording",), cfg.timeout)
        if ack["event"] == "rejected":
            raise TeachingError(f"capture rejected record: {ack.get('reason')}")
        period = 1.0 / cfg.control_rate
        duration = float(t[-1])
        msg, n = self.states.next(0, cfg.timeout)
        t_start = float(msg.fields["sim_time"])
        next_tick, commands = 0.0, 0
        while True:
            tau = float(msg.fields["sim_time"]) - t_start
            if tau >= duration:
                break
            if self.stop is not None and self.stop.is_set():
                self.send(Stop())
                self.press("discard")
                raise TeachingError("stopped while teaching")
            if tau >= next_tick:
                dq = teleop_velocity(t, q, qd, tau + period, msg.arrays["q"], cfg.gain)
                self.send(JointVelocity(dq=dq, duration=cfg.command_duration))
                commands += 1
                next_tick += period
            msg, n = self.states.next(n, cfg.timeout)
        self.send(Stop())
        self._at_rest("the arm to come to rest at the end")
        stop = self.press("stop", v0=float(motion.v0), vn=float(motion.vn))
        ack = self.acks.wait(stop, ("stored",), cfg.timeout)
        if ack["event"] != "stored":
            raise TeachingError(f"capture did not store the {feature} trace: {ack.get('reason')}")
        return TaughtTrace(feature, str(ack["id"]), float(motion.v0), float(motion.vn), duration, commands)
