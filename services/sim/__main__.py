"""``ferl serve sim``: the MuJoCo JACO2 scene on the bus.

Steps physics at ``--physics-rate`` (500 Hz), publishes the full raw state on
``ferl/<session>/sim/state`` every ``physics-rate / rate`` steps (``--rate``, default 100 Hz, up to
1 kHz; physics runs at 1 kHz when the state rate asks for it), in real time or ``--fast`` (as fast
as possible), and applies commands from ``ferl/<session>/sim/cmd`` between steps (invalid ones are
rejected and counted). With a display (``DISPLAY``) and ``--viewer auto|on`` it opens the MuJoCo
passive viewer, where a double-click selects a link and Ctrl + right-drag pushes it (the arm yields
and stays where it is left), with teaching keys for capture (record, save, discard, feature: see
:mod:`.keyboard`) and a status line over the scene. Logs the arm, objects and EE path to Rerun at ``--rerun-rate``.

Pushes are detected here, where the torques are (:mod:`ferl.sim.interaction`): an interaction
begins when any joint's external torque exceeds its threshold (``--interaction-thresholds``) and
is recorded at ``--interaction-rate`` (100 Hz of sim time, also when the state rate is lower)
until the torques have stayed below the thresholds for ``--interaction-release`` s; each sample
holds the torques, the configuration, the tracked trajectory's reference configuration and
waypoint, the EE position and force. Published on ``ferl/<session>/sim/interaction``
(``phase: start`` at once, ``phase: end`` with the whole record); while it lasts, its samples so
far on ``.../sim/interaction/progress`` (``phase: progress``, ``--interaction-progress`` Hz, 20).

Stream identity: every start draws a fresh ``boot`` id; ``(instance, boot)`` names the stream and
its ``seq`` starts at 0, so a restart with the same ``--instance`` is a new stream. A sim refuses to
start (exit 2) while another sim is alive in the session. States are published with
``CongestionControl.DROP``: a stalled subscriber loses states (and sees the gap in ``seq``); the
real-time loop never waits for it. Commands are reliable (BLOCK on the sender's side).
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ferl.sim import Command, CommandError, SimConfig, Simulator
from ferl.sim.interaction import InteractionConfig, InteractionDetector, InteractionEvent
from ferl.world.scene import BETWEEN_OBJECTS_SCENE, DEFAULT_SCENE
from ..common import messages
from ..common.options import ConfigError, add_options, from_args, option
from ..common.service import ServiceContext, run_service
from .interaction import encode_interaction, interaction_key, progress_key

SCENES = {"default": DEFAULT_SCENE, "between-objects": BETWEEN_OBJECTS_SCENE}
MAX_RATE = 1000.0
INTERACTION_OPTIONS = {"thresholds": option(metavar="T1,..,T7"), "rate": option(), "release": option()}
"""The fields of :class:`InteractionConfig` that are options (``--interaction-<field>``)."""


@dataclass(frozen=True)
class SimServiceConfig:
    """Options of the sim service (each field is a ``ferl serve sim`` option unless noted)."""

    rate: float = 100.0
    """State messages per simulated second (Hz, <= 1000)."""
    physics_rate: float | None = None
    """Physics steps per simulated second (Hz), a multiple of the rate; None: 500, or the state rate
    when above 500."""
    realtime: bool = field(default=True, metadata=option("as fast as possible instead of real time", flag="--fast"))
    """Pace simulated time to wall time; False: as fast as possible."""
    viewer: Literal["auto", "on", "off"] = "auto"
    """MuJoCo passive viewer: on, off, or auto (on when DISPLAY is set and real time)."""
    scene: Literal["between-objects", "default"] = "default"
    """Objects at start."""
    rerun_rate: float = 30.0
    """Arm/object/EE-path logs to Rerun per simulated second."""
    max_time: float = 0.0
    """Stop after this much simulated time (s); 0: run until stopped."""
    ee_path: int = field(default=300, metadata=option(cli=False))
    """EE path points kept for Rerun."""
    ee_path_step: float = field(default=0.002, metadata=option(cli=False))
    """A new EE path point only after the EE moved this far (m): a resting arm adds nothing."""
    ee_path_rate: float = field(default=5.0, metadata=option(cli=False))
    """EE path strips logged per simulated second at most. Each holds the whole path (up to
    ``ee_path`` points), so at the arm's 30 Hz the path was 90 % of sim.rrd (15 MB per 150 s)."""
    interactions: InteractionConfig | None = field(default=InteractionConfig(), metadata=option(cli=False))
    """Push detection (None: off; options ``--interaction-*``, ``--no-interactions``)."""
    interaction_progress: float = 20.0
    """An interaction in progress is published (its samples so far, phase ``progress``, on
    ``sim/interaction/progress``) this many times per simulated second while it lasts, so that
    the reward learner updates and replans while the push goes on (0: never)."""
    viewer_features: tuple[str, ...] = field(default=("laptop", "table"), metadata=option(metavar="F1,F2"))
    """Features the desktop viewer's teaching keys step through (:mod:`.keyboard`)."""
    state_congestion: Literal["drop", "block"] = "drop"
    """State stream under congestion: ``drop`` (states lost for a stalled subscriber, the real-time
    loop goes on) or ``block`` (the naive policy, only for the back-pressure benchmark: a stalled
    subscriber stalls the sim)."""

    def __post_init__(self) -> None:
        if not 0 < self.rate <= MAX_RATE:
            raise ConfigError(f"expected 0 < rate <= {MAX_RATE:g} Hz, got {self.rate:g}", field="rate")
        if self.physics_rate is None:
            object.__setattr__(self, "physics_rate", max(500.0, self.rate))
        physics = self.physics_rate
        if not 50 <= physics <= 10000:
            raise ConfigError(f"expected 50-10000 Hz, got {physics:g}", field="physics_rate")
        k = physics / self.rate
        if abs(k - round(k)) > 1e-9 or round(k) < 1:
            raise ConfigError(f"{self.rate:g} Hz must divide the physics rate {physics:g} Hz "
                              f"(e.g. 50, 100, 250, 500; 1000 with --physics-rate 1000)", field="rate")
        if not self.rerun_rate > 0:
            raise ConfigError(f"expected a positive rate, got {self.rerun_rate}", field="rerun_rate")
        if self.max_time < 0:
            raise ConfigError(f"expected seconds >= 0, got {self.max_time}", field="max_time")
        if not (isinstance(self.interaction_progress, (int, float)) and np.isfinite(self.interaction_progress)
                and self.interaction_progress >= 0):
            raise ConfigError(f"expected a rate >= 0 Hz, got {self.interaction_progress!r}", field="interaction_progress")

    @property
    def steps_per_state(self) -> int:
        return int(round(self.physics_rate / self.rate))


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, SimServiceConfig)
    add_options(p, InteractionConfig, prefix="interaction-", only=INTERACTION_OPTIONS, meta=INTERACTION_OPTIONS)
    p.add_argument("--no-interactions", action="store_true", help="do not detect or publish interactions")


def configure(args: argparse.Namespace) -> SimServiceConfig:
    interactions = None if args.no_interactions else \
        from_args(InteractionConfig, args, prefix="interaction-", only=INTERACTION_OPTIONS, meta=INTERACTION_OPTIONS)
    cfg = from_args(SimServiceConfig, args, interactions=interactions)
    if interactions is not None and interactions.rate > cfg.physics_rate:
        raise ConfigError(f"at most the physics rate {cfg.physics_rate:g} Hz, got {interactions.rate:g}",
                          field="--interaction-rate")
    if cfg.viewer == "on" and not os.environ.get("DISPLAY"):
        raise ConfigError("on needs a display (DISPLAY is not set); use --viewer off or auto", field="--viewer")
    return cfg


class SimService:
    """The sim on the bus, one method per concern: commands, physics, push detection, state
    publishing, Rerun, the MuJoCo viewer and real-time pacing (all on the main thread; the command
    subscription only queues)."""

    def __init__(self, ctx: ServiceContext):
        self.ctx, self.cfg = ctx, ctx.config
        cfg: SimServiceConfig = self.cfg
        self.bus, self.keys = ctx.bus, ctx.bus.keys
        self.refuse_second_sim()
        self.sim = Simulator(SimConfig(scene=SCENES[cfg.scene], physics_rate=cfg.physics_rate))
        self.boot = uuid.uuid4().hex[:16]
        self.state_pub = self.bus.publisher(self.keys.sim_state, "state", congestion=cfg.state_congestion)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.bus.subscribe(self.keys.sim_cmd, "command", self.on_command)
        self.viz = ctx.viz
        if self.viz is not None:
            self.viz.log_static_scene(self.sim.scene)
        self.teach_keys = None
        self.viewer = self.open_viewer()
        self.k = cfg.steps_per_state
        self.detector = InteractionDetector(cfg.interactions) if cfg.interactions is not None else None
        self.inter_pub = self.bus.publisher(interaction_key(self.keys), "interaction") if self.detector else None
        self.progress_pub = self.bus.publisher(progress_key(self.keys), "interaction") \
            if self.detector is not None and cfg.interaction_progress > 0 else None
        self.progress_every = max(1, int(round(cfg.interactions.rate / cfg.interaction_progress))) \
            if self.progress_pub is not None else 0
        """Samples between two progress messages of an interaction in progress."""
        self.progress_sent = 0
        self.sub = self.k
        """Physics steps between detector updates: every state, or more often when states are rarer
        than the recording rate (the chunks must divide the steps per state)."""
        if self.detector is not None:
            per_sample = max(1, int(cfg.physics_rate / cfg.interactions.rate))
            self.sub = next(d for d in range(min(per_sample, self.k), 0, -1) if self.k % d == 0)
        self.period = 1.0 / cfg.rate
        self.rerun_every = max(1, int(round(cfg.rate / cfg.rerun_rate)))
        self.ee_path: deque = deque(maxlen=cfg.ee_path)
        self.path_changed, self.path_logged = False, -np.inf
        self.objects_logged: Any = None
        self.seq = 0
        self.next_tick = self.next_view = 0.0
        self.t_wall0 = self.t_sim0 = 0.0

    # --- start-up ---------------------------------------------------------------------------------
    def refuse_second_sim(self) -> None:
        others = [i for s, i in self.bus.alive("sim", timeout=1.0) if i != self.bus.instance]
        if others:
            raise ConfigError(f"sim {others[0]!r} is already running in session {self.ctx.options.session!r}; "
                              "one sim per session (stop it, or use another --session)", field="--session")

    def open_viewer(self) -> Any:
        cfg = self.cfg
        want = cfg.viewer == "on" or (cfg.viewer == "auto" and bool(os.environ.get("DISPLAY")) and cfg.realtime)
        if not want:
            return None
        try:
            import mujoco.viewer  # only with a display: it loads GLFW

            from .keyboard import ViewerKeys

            self.teach_keys = ViewerKeys(cfg.viewer_features, lambda f: self.bus.put(self.keys.capture_cmd, "capture-command", f))
            self.bus.subscribe(self.keys.capture_ack, "trace-ack", lambda msg, key: self.teach_keys.on_ack(msg.fields))
            v = mujoco.viewer.launch_passive(self.sim.model, self.sim.data, show_left_ui=False, show_right_ui=False,
                                             key_callback=self.on_key)
            self.ctx.log.info("viewer", status="open")
            return v
        except Exception as exc:  # no GL, no GLFW: keep simulating without it
            self.ctx.log.warning("viewer", status="unavailable", error=f"{type(exc).__name__}: {exc}")
            if cfg.viewer == "on":
                raise ConfigError(f"on, but the MuJoCo viewer cannot open ({exc})", field="--viewer") from None
            return None

    def on_key(self, keycode: int) -> None:
        """The viewer's key callback (its thread): teaching keys; an error is counted, never raised into GLFW."""
        try:
            self.teach_keys.press(keycode)
        except Exception as exc:
            self.bus.error("viewer-key", exc)

    # --- commands ---------------------------------------------------------------------------------
    def on_command(self, msg, key: str) -> None:
        """Subscription callback: decode and queue (applied between physics steps)."""
        try:
            self.inbox.put(messages.command(msg))
        except (CommandError, ValueError, TypeError, KeyError) as exc:
            self.bus.reject(key, exc, reason="invalid-command")

    def apply_commands(self) -> None:
        while True:
            try:
                cmd, cmd_id = self.inbox.get_nowait()
            except queue.Empty:
                return
            self.apply(cmd, cmd_id)

    def apply(self, cmd: Command, cmd_id: int) -> None:
        try:
            self.locked(self.sim.apply, cmd, cmd_id)
        except CommandError as exc:
            self.bus.reject(self.keys.sim_cmd, exc, reason="invalid-command")
            return
        except Exception as exc:  # one command must never stop the sim
            self.bus.error("command", exc, kind=cmd.kind, id=cmd_id)
            return
        self.ctx.counters.inc(f"commands.{cmd.kind}")
        level = "debug" if cmd.kind in ("joint_velocity", "ee_velocity") else "info"
        self.ctx.log.event("command", level, kind=cmd.kind, id=cmd_id, sim_time=round(self.sim.time, 4))

    # --- physics ----------------------------------------------------------------------------------
    def locked(self, fn, *args: Any) -> Any:
        """``fn(*args)`` under the viewer's lock when it is open (it reads the same MjData)."""
        if self.viewer is None:
            return fn(*args)
        with self.viewer.lock():
            return fn(*args)

    def step_physics(self) -> None:
        """One state period: ``steps_per_state`` physics steps, with push detection in between."""
        if self.detector is None:
            self.sim.step(self.k)
            return
        for _ in range(self.k // self.sub):
            self.sim.step(self.sub)
            self.detect()

    def detect(self) -> None:
        sim, cfg = self.sim, self.cfg
        q = sim.data.qpos[sim.jaco.qpos_adr]
        for event in self.detector.update(sim.time, sim.external_torques(), q, sim.data.xpos[sim.ee_body],
                                          sim.tracking, lambda q: sim.ee_jacobian(q)[:3]):
            self.inter_pub.put_bytes(encode_interaction(event, self.bus.instance, cfg.interactions))
            it = event.interaction
            self.ctx.counters.inc(f"interactions.{event.phase}")
            self.ctx.log.info("interaction", phase=event.phase, id=it.id, cmd_id=it.cmd_id, index=it.first_index,
                              samples=len(it.t), start_time=round(it.start_time, 4),
                              duration=round(it.duration, 4), peak_torque=round(it.peak_torque, 3))
            if self.viz is not None and event.phase == "end":
                self.viz.log_event(f"interaction {it.id}: {it.duration:.2f} s, {len(it.t)} samples, peak "
                                   f"{it.peak_torque:.1f} N m, waypoint {it.first_index} of trajectory {it.cmd_id}",
                                   sim_time=sim.time)
        if self.progress_pub is not None:
            self.publish_progress()

    def publish_progress(self) -> None:
        """The interaction in progress, every ``progress_every`` samples (its first is the ``start`` message)."""
        n = self.detector.recorded
        if n == 0:
            self.progress_sent = 0
        elif n - max(self.progress_sent, 1) >= self.progress_every:
            self.progress_sent = n
            event = InteractionEvent("progress", self.detector.current())
            self.progress_pub.put_bytes(encode_interaction(event, self.bus.instance, self.cfg.interactions))
            self.ctx.counters.inc("interactions.progress")

    # --- outputs ----------------------------------------------------------------------------------
    def publish_state(self, st) -> None:
        cfg = self.cfg
        self.state_pub.put_bytes(messages.encode_state(st, self.seq, self.bus.instance, rate=cfg.rate,
                                                       physics_rate=cfg.physics_rate, boot=self.boot))

    def log_rerun(self, st) -> None:
        """Arm every ``rerun_every`` states; the EE path when it moved (at most ``ee_path_rate``);
        the objects when they changed."""
        viz, cfg, seq = self.viz, self.cfg, self.seq
        if viz is None or seq % self.rerun_every:
            return
        viz.log_arm(st.rot, st.pos, sim_time=st.time, step=seq)
        viz.log_arm_series(st.q, st.dq, st.tau, st.tau_ext, self.sim.ee_jacobian(st.q)[:3] @ st.dq,
                           sim_time=st.time, step=seq)
        if not self.ee_path or np.linalg.norm(st.ee - self.ee_path[-1]) >= cfg.ee_path_step:
            self.ee_path.append(st.ee.copy())
            self.path_changed = True
        if self.path_changed and len(self.ee_path) >= 2 and st.time - self.path_logged >= 1.0 / cfg.ee_path_rate:
            viz.log_ee_path(np.array(self.ee_path), sim_time=st.time, step=seq)
            self.path_changed, self.path_logged = False, st.time
        obj = (tuple(st.objects), st.object_labels)
        if obj != self.objects_logged:
            viz.log_objects(dict(zip(st.object_labels, (st.objects[:3], st.objects[3:]))), sim_time=st.time, step=seq)
            self.objects_logged = obj

    def update_viewer(self) -> None:
        """Sync the MuJoCo viewer at 60 Hz of wall time; forget it once its window is closed."""
        if self.viewer is None:
            return
        now = time.perf_counter()
        if now < self.next_view:
            return
        if not self.viewer.is_running():
            self.ctx.log.info("viewer", status="closed")
            self.viewer = None
        else:
            if self.teach_keys is not None:
                import mujoco
                from .keyboard import HELP

                self.viewer.set_texts([(None, mujoco.mjtGridPos.mjGRID_TOPLEFT, self.teach_keys.status, ""),
                                       (None, mujoco.mjtGridPos.mjGRID_BOTTOMLEFT, HELP, "")])
            self.viewer.sync()
        self.next_view = now + 1 / 60

    def pace(self) -> None:
        """Real time: wait for the next state period; after a stall, start again from now."""
        if not self.cfg.realtime:
            return
        self.next_tick += self.period
        delay = self.next_tick - time.perf_counter()
        if delay > 0:
            self.ctx.stop.wait(delay)
        elif delay < -0.25:  # far behind (a stall): do not race to catch up
            self.ctx.counters.inc("overruns")
            self.next_tick = time.perf_counter()

    def update_info(self, st) -> None:
        if self.seq % 100:
            return
        wall = time.perf_counter() - self.t_wall0
        self.ctx.info.update({"seq": self.seq, "sim_time": round(st.time, 4),
                              "speed": round((st.time - self.t_sim0) / wall, 3) if wall > 0 else None})

    # --- loop -------------------------------------------------------------------------------------
    def run(self) -> int:
        ctx, cfg = self.ctx, self.cfg
        ctx.info.update({"rate": cfg.rate, "physics_rate": cfg.physics_rate, "realtime": cfg.realtime,
                         "boot": self.boot})
        if ctx.options.wait_for and not self.state_pub.wait_matching(ctx.options.wait_timeout):
            ctx.log.warning("no-subscriber", key=self.keys.sim_state, timeout=ctx.options.wait_timeout)
        ctx.ready()
        self.next_tick = time.perf_counter()
        self.t_wall0, self.t_sim0 = time.perf_counter(), self.sim.time
        while not ctx.stop.is_set():
            self.apply_commands()
            self.locked(self.step_physics)
            st = self.sim.state()
            self.publish_state(st)
            self.log_rerun(st)
            self.seq += 1
            self.update_viewer()
            if cfg.max_time and st.time >= cfg.max_time:
                ctx.log.info("max-time", sim_time=st.time)
                break
            self.pace()
            self.update_info(st)
        ctx.info.update({"seq": self.seq, "sim_time": self.sim.time})
        ctx.counters.set("published.last_seq", self.seq - 1)
        if self.viewer is not None:
            self.viewer.close()
        return 0


def main(argv: list[str] | None = None) -> int:
    return run_service("sim", argv, description=__doc__.split("\n\n")[0].split(": ", 1)[-1],
                       add_arguments=add_arguments, configure=configure, body=lambda ctx: SimService(ctx).run())


if __name__ == "__main__":
    sys.exit(main())
