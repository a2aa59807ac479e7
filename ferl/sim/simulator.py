"""The MuJoCo JACO2 scene stepping at 500 Hz under position servos, driven by :mod:`ferl.sim.commands`.

Control model: every arm joint has a position servo (``ferl.world.mjcf``); commands move the
servo *targets*. Velocity teleoperation integrates the targets (EE velocity through the damped
pseudo-inverse of ``mj_jacBody`` at the targets), a trajectory interpolates them, a push applies a
force at the EE (``mj_applyFT`` into ``qfrc_applied``). Velocity commands ramp under an acceleration
limit, and the controller adds feed-forward torques for the targets' motion (joint damping times
their velocity, ``M(q)`` times their acceleration via ``mj_mulM``), so the arm tracks teleoperation
without lag and stops without overshoot; trajectories get the damping term only. While any external force acts on the arm —
a ``yield`` push or a mouse perturbation in the viewer (``xfrc_applied``) — the targets follow
the arm, so it stays where it was moved (a compliant, gravity-compensated arm, like the JACO2 in
the paper's kinesthetic teaching).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ferl.robot.jaco import LIMITED, LOWER, N_JOINTS, UPPER
from ferl.sim.commands import (
    Command,
    CommandError,
    EEVelocity,
    ExecuteTrajectory,
    JointTarget,
    JointVelocity,
    Push,
    Reset,
    SetObjects,
    Stop,
)
from ferl.sim.interaction import Tracking
from ferl.state import assemble_states
from ferl.world.mjcf import ARM_BODIES, JacoModel
from ferl.world.scene import DEFAULT_SCENE, Scene

HOME = (2.89, 1.77, 4.27, 2.43, 3.31, 3.47, 2.15)
"""Rest posture at start and after ``Reset``: EE about 0.3 m above the table, over the laptop."""
PHYSICS_RATE = 500.0
"""Physics steps per simulated second (the JACO2 control rate)."""


@dataclass(frozen=True)
class SimConfig:
    """Settings of the simulator."""

    scene: Scene = DEFAULT_SCENE
    """Objects at start (moved at run time by ``SetObjects``)."""
    home: tuple[float, ...] = HOME
    """Posture at start and after ``Reset`` (rad)."""
    physics_rate: float = PHYSICS_RATE
    """Physics steps per second (Hz); the MuJoCo timestep is its inverse."""
    max_joint_speed: float = 1.5
    """Teleoperation joint speed limit (rad/s, infinity norm; commands above it are scaled down)."""
    max_ee_speed: float = 0.5
    """EE teleoperation linear speed limit (m/s)."""
    max_joint_accel: float = 3.0
    """Teleoperation acceleration limit of the targets (rad/s^2): velocity commands ramp up and down."""
    ik_damping: float = 0.02
    """Damping of the Jacobian pseudo-inverse for EE teleoperation."""
    yield_to_external: bool = True
    """Servo targets follow the arm while external forces act on it (see the module docstring)."""

    def __post_init__(self) -> None:
        h = np.asarray(self.home, dtype=float)
        if h.shape != (N_JOINTS,) or not np.all(np.isfinite(h)):
            raise ValueError(f"SimConfig.home: expected 7 finite joint angles, got {self.home!r}")
        object.__setattr__(self, "home", tuple(float(x) for x in h))
        if not isinstance(self.scene, Scene):
            raise ValueError(f"SimConfig.scene: expected a Scene, got {type(self.scene).__name__}")
        for name in ("physics_rate", "max_joint_speed", "max_ee_speed", "max_joint_accel", "ik_damping"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"SimConfig.{name}: expected a positive number, got {v!r}")
        if not 50 <= self.physics_rate <= 10000:
            raise ValueError(f"SimConfig.physics_rate: expected 50-10000 Hz, got {self.physics_rate}")


@dataclass(frozen=True)
class SimState:
    """The full raw state of the arm at one instant."""

    step: int
    """Physics steps since the simulator was created."""
    time: float
    """Simulation time (s)."""
    q: np.ndarray
    """(7,) joint angles (rad, unwrapped)."""
    dq: np.ndarray
    """(7,) joint velocities (rad/s)."""
    tau: np.ndarray
    """(7,) actuator torques (Nm, ``qfrc_actuator``)."""
    tau_ext: np.ndarray
    """(7,) joint torques of external forces (pushes and mouse perturbations, Nm)."""
    fingers: np.ndarray
    """(3,) finger angles (rad)."""
    rot: np.ndarray
    """(7, 3, 3) link rotations (world frame)."""
    pos: np.ndarray
    """(7, 3) link origins (m)."""
    objects: np.ndarray
    """(6,) object centres (slot a, slot b) as stored in the raw state."""
    object_labels: tuple[str, str] = ("human", "laptop")
    cmd_id: int = -1
    """Id of the last command applied (-1: none)."""
    cmd_kind: str = "hold"
    """Kind of the motion command in progress ("hold" when idle)."""
    cmd_active: bool = False
    """A timed command (velocity, trajectory, push) is running."""

    @property
    def ee(self) -> np.ndarray:
        """(3,) EE position (link 7 origin, the raw state's 88:91)."""
        return self.pos[-1]

    def vector(self) -> np.ndarray:
        """The (97,) raw state (angles, row-major rotations, origins, objects)."""
        return assemble_states(self.q, self.rot, self.pos, self.objects)


@dataclass
class _Motion:
    """The command moving the servo targets."""

    kind: str = "hold"
    start: float = 0.0
    end: float = 0.0
    dq: np.ndarray | None = None
    v: np.ndarray | None = None
    waypoints: np.ndarray | None = None
    times: np.ndarray | None = None


@dataclass
class _Tracked:
    """The last trajectory command, as given (for :meth:`Simulator.tracking`)."""

    cmd_id: int
    waypoints: np.ndarray
    times: np.ndarray
    start: float
    stopped: float | None = None
    """Sim time it was interrupted (another motion command, a yield push, stop), else None."""


@dataclass
class _PushState:
    force: np.ndarray
    torque: np.ndarray
    end: float
    mode: str


class Simulator:
    """The arm + scene; ``apply`` commands, ``step`` physics, read ``state()``."""

    def __init__(self, config: SimConfig = SimConfig()):
        self.config = config
        self.jaco = JacoModel.create(config.scene)
        self.model = self.jaco.model
        self.model.opt.timestep = 1.0 / config.physics_rate
        self.data = self.jaco.make_data()
        self._scratch = mujoco.MjData(self.model)
        self.scene = config.scene
        self.ee_body = int(self.jaco.link_body_ids[-1])
        self.arm_body_ids = np.array([mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in ARM_BODIES])
        self.dof = self.jaco.dof_adr
        self.steps = 0
        self.cmd_id = -1
        self.applied: dict[str, int] = {}
        """Commands applied, by kind."""
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self._damping = self.model.dof_damping[self.dof].copy()
        self._ff = np.zeros(N_JOINTS)
        self._acc = np.zeros(N_JOINTS)
        self._accv = np.zeros(self.model.nv)
        self._mv = np.zeros(self.model.nv)
        self._tracked: _Tracked | None = None
        self._reset(np.asarray(config.home))

    # --- properties ----------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def target(self) -> np.ndarray:
        """(7,) current servo targets."""
        return self.data.ctrl[:N_JOINTS].copy()

    @property
    def busy(self) -> bool:
        """A timed command is still running."""
        return self._motion.kind != "hold" or self._push is not None or bool(np.any(self._vel))

    # --- commands ------------------------------------------------------------------------------
    def apply(self, command: Command, cmd_id: int = -1) -> None:
        """Apply ``command`` now (at the current sim time); raises CommandError if it cannot run."""
        now = self.time
        running = self._motion.kind == "trajectory"
        before = self._motion
        if isinstance(command, JointTarget):
            self._hold()
            self._set_target(command.q)
        elif isinstance(command, JointVelocity):
            self._motion = _Motion("joint_velocity", now, now + command.duration, dq=self._clip_speed(command.dq))
        elif isinstance(command, EEVelocity):
            v = np.asarray(command.v, dtype=float)
            speed = float(np.linalg.norm(v))
            if speed > self.config.max_ee_speed:
                v = v * (self.config.max_ee_speed / speed)
            w = np.zeros(3) if command.w is None else np.asarray(command.w, dtype=float)
            twist = np.concatenate([v, w]) if command.w is not None else v
            self._motion = _Motion("ee_velocity", now, now + command.duration, v=twist)
        elif isinstance(command, ExecuteTrajectory):
            w, t = np.asarray(command.waypoints), np.asarray(command.times)
            if t[0] > 0:
                w = np.vstack([self.target, w])
                t = np.concatenate([[0.0], t])
            if np.any(LIMITED & ((w < LOWER) | (w > UPPER)).any(axis=0)):
                raise CommandError("trajectory.waypoints: outside the joint limits of joints 2, 4, 6")
            self._motion = _Motion("trajectory", now, now + float(t[-1]), waypoints=w, times=t)
            if running:
                self._tracked.stopped = now
            running = False
            self._tracked = _Tracked(int(cmd_id), np.asarray(command.waypoints), np.asarray(command.times), now)
        elif isinstance(command, Push):
            torque = np.zeros(3) if command.torque is None else np.asarray(command.torque, dtype=float)
            self._push = _PushState(np.asarray(command.force, dtype=float), torque, now + command.duration, command.mode)
            if command.mode == "yield":
                self._hold()
        elif isinstance(command, SetObjects):
            o = np.asarray(command.objects)
            self.scene = Scene(tuple(o[:3]), tuple(o[3:]), command.labels or self.scene.labels)
            self.jaco.set_objects(self.data, self.scene)
            mujoco.mj_forward(self.model, self.data)
        elif isinstance(command, Reset):
            self._reset(np.asarray(self.config.home) if command.q is None else np.asarray(command.q))
        elif isinstance(command, Stop):
            self._hold()
            self._push = None
            self.data.qfrc_applied[:] = 0.0
            self._set_target(self.jaco.configuration(self.data))
        else:
            raise CommandError(f"command: unsupported type {type(command).__name__}")
        if running and self._motion is not before and self._tracked is not None:
            self._tracked.stopped = now
        if isinstance(command, Reset):
            self._tracked = None
        self.cmd_id = int(cmd_id)
        self.applied[command.kind] = self.applied.get(command.kind, 0) + 1

    def _reset(self, q: np.ndarray) -> None:
        self._hold()
        self._push = None
        self.data.qfrc_applied[:] = 0.0
        self.data.xfrc_applied[:] = 0.0
        self.jaco.set_configuration(self.data, self._clip_limits(q), hold=True)
        self.jaco.set_objects(self.data, self.scene)
        mujoco.mj_forward(self.model, self.data)

    def _clip_limits(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float).copy()
        q[LIMITED] = np.clip(q[LIMITED], LOWER[LIMITED], UPPER[LIMITED])
        return q

    def _hold(self) -> None:
        """No motion command; the targets stop at once."""
        self._motion = _Motion()
        self._vel = np.zeros(N_JOINTS)

    def _set_target(self, q: np.ndarray) -> None:
        self.data.ctrl[:N_JOINTS] = self._clip_limits(q)

    def _clip_speed(self, dq: np.ndarray) -> np.ndarray:
        dq = np.asarray(dq, dtype=float)
        m = float(np.max(np.abs(dq))) if dq.size else 0.0
        return dq * (self.config.max_joint_speed / m) if m > self.config.max_joint_speed else dq

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 7) world-frame Jacobian [linear; angular] of the EE (link 7 origin) at ``q``."""
        d = self._scratch
        d.qpos[self.jaco.qpos_adr] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_jacBody(self.model, d, self._jacp, self._jacr, self.ee_body)
        return np.vstack([self._jacp[:, self.dof], self._jacr[:, self.dof]])

    def _ee_joint_velocity(self, q: np.ndarray, twist: np.ndarray) -> np.ndarray:
        j = self.ee_jacobian(q)[: len(twist)]
        lam2 = self.config.ik_damping ** 2
        dq = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(len(twist)), twist)
        return self._clip_speed(dq)

    # --- physics -------------------------------------------------------------------------------
    def _external_on_arm(self) -> bool:
        return bool(np.any(self.data.xfrc_applied[self.arm_body_ids] != 0.0))

    def _control(self) -> None:
        now, dt, m = self.time, self.dt, self._motion
        self._ff = np.zeros(N_JOINTS)
        self._acc = np.zeros(N_JOINTS)
        if m.kind == "trajectory":
            self._vel[:] = 0.0
            t = min(now + dt - m.start, float(m.times[-1]))
            before = self.data.ctrl[:N_JOINTS].copy()
            self._set_target(np.array([np.interp(t, m.times, m.waypoints[:, k]) for k in range(N_JOINTS)]))
            self._ff = (self.data.ctrl[:N_JOINTS] - before) / dt
        elif m.kind != "hold" or np.any(self._vel):
            # Teleoperation: the targets' velocity approaches the commanded one under an acceleration
            # limit (ramps up and down smoothly; the servos do not overshoot a sudden stop).
            tgt = self.data.ctrl[:N_JOINTS].copy()
            if m.kind == "joint_velocity":
                desired = m.dq
            elif m.kind == "ee_velocity":
                desired = self._ee_joint_velocity(tgt, m.v)
            else:
                desired = np.zeros(N_JOINTS)
            a = self.config.max_joint_accel * dt
            acc = np.clip(desired - self._vel, -a, a)
            self._vel = self._vel + acc
            self._set_target(tgt + self._vel * dt)
            self._ff = self._vel
            self._acc = acc / dt
        if m.kind != "hold" and now + dt >= m.end - 1e-12:
            self._motion = _Motion()
        self.data.qfrc_applied[:] = 0.0
        # Velocity feed-forward: cancel the joint damping at the targets' velocity, so the arm tracks
        # moving targets without lag (and without overshoot when they stop).
        self.data.qfrc_applied[self.dof] = self._damping * self._ff
        if np.any(self._acc):  # and the inertia at the targets' acceleration (ramps of teleoperation)
            self._accv[:] = 0.0
            self._accv[self.dof] = self._acc
            mujoco.mj_mulM(self.model, self.data, self._mv, self._accv)
            self.data.qfrc_applied[self.dof] += self._mv[self.dof]
        p = self._push
        if p is not None:
            mujoco.mj_applyFT(self.model, self.data, p.force, p.torque, self.data.xpos[self.ee_body].copy(),
                              self.ee_body, self.data.qfrc_applied)
            if now + dt >= p.end - 1e-12:
                self._push = None
        yielding = (p is not None and p.mode == "yield") or (self.config.yield_to_external and self._external_on_arm())
        if yielding:
            self._vel[:] = 0.0
            self._set_target(self.jaco.configuration(self.data))

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps."""
        for _ in range(int(n)):
            self._control()
            mujoco.mj_step(self.model, self.data)
            self.steps += 1
        if self._push is None:
            self.data.qfrc_applied[:] = 0.0
        mujoco.mj_kinematics(self.model, self.data)  # link poses of the new qpos (mj_step leaves them one step old)
        mujoco.mj_comPos(self.model, self.data)  # and the Jacobians used for external torques

    def tracking(self) -> Tracking | None:
        """Progress on the last trajectory command (None: none since the start or the last reset).

        The waypoint index counts the command's own waypoints (not the current target the sim
        prepends when ``times[0] > 0``); once the trajectory was interrupted (a yield push, stop,
        another motion command) or finished, its time stays where it ended.
        """
        tr = self._tracked
        if tr is None:
            return None
        end = tr.start + float(tr.times[-1])
        running = tr.stopped is None and self._motion.kind == "trajectory" and self.time < end
        t = min(self.time if tr.stopped is None else tr.stopped, end) - tr.start
        index = int(np.clip(np.searchsorted(tr.times, t + 1e-9, side="right") - 1, 0, len(tr.times) - 1))
        if t <= tr.times[0] and tr.times[0] > 0:
            q_ref = self.data.ctrl[:N_JOINTS].copy() if running else tr.waypoints[0].copy()
        else:
            q_ref = np.array([np.interp(t, tr.times, tr.waypoints[:, k]) for k in range(N_JOINTS)])
        return Tracking(tr.cmd_id, index, q_ref, float(t), len(tr.times), running)

    def external_torques(self) -> np.ndarray:
        """(7,) joint torques, at the current pose, of the push and of ``xfrc_applied`` forces on the arm (at each body's COM)."""
        q = np.zeros(self.model.nv)
        p = self._push
        if p is not None:
            mujoco.mj_applyFT(self.model, self.data, p.force, p.torque, self.data.xpos[self.ee_body].copy(),
                              self.ee_body, q)
        for b in self.arm_body_ids:
            f = self.data.xfrc_applied[b]
            if np.any(f != 0.0):
                mujoco.mj_applyFT(self.model, self.data, f[:3].copy(), f[3:].copy(), self.data.xipos[b].copy(), int(b), q)
        return q[self.dof]

    def state(self) -> SimState:
        """The current raw state (after the last step's kinematics)."""
        d = self.data
        rot, pos = self.jaco.link_poses(d)
        return SimState(
            step=self.steps, time=self.time,
            q=d.qpos[self.jaco.qpos_adr].copy(), dq=d.qvel[self.dof].copy(),
            tau=d.qfrc_actuator[self.dof].copy(), tau_ext=self.external_torques(),
            fingers=d.qpos[self.jaco.finger_qpos_adr].copy(), rot=rot, pos=pos,
            objects=self.scene.objects, object_labels=tuple(self.scene.labels),
            cmd_id=self.cmd_id, cmd_kind=self._motion.kind if self._push is None else "push", cmd_active=self.busy,
        )
