"""``ferl serve sim``: the MuJoCo JACO2 scene on the bus.

Steps physics at ``--physics-rate`` (500 Hz), publishes the full raw state on
``ferl/<session>/sim/state`` every ``physics-rate / rate`` steps (``--rate``, default 100 Hz, up to
1 kHz; physics runs at 1 kHz when the state rate asks for it), in real time or ``--fast`` (as fast
as possible), and applies commands from ``ferl/<session>/sim/cmd`` between steps (invalid ones are
rejected and counted). With a display (``DISPLAY``) and ``--viewer auto|on`` it opens the MuJoCo
passive viewer, where a double-click selects a link and Ctrl + right-drag pushes it (the arm yields
and stays where it is left). Logs the arm, objects and EE path to Rerun at ``--rerun-rate``.

Pushes are detected here, where the torques are (:mod:`ferl.sim.interaction`): an interaction
begins when any joint's external torque exceeds its threshold (``--interaction-thresholds``) and
is recorded at ``--interaction-rate`` (100 Hz of sim time, also when the state rate is lower)
until the torques have stayed below the thresholds for ``--interaction-release`` s; each sample
holds the torques, the configuration, the tracked trajectory's reference configuration and
waypoint, the EE position and force. Published on ``ferl/<session>/sim/interaction``
(``phase: start`` at once, ``phase: end`` with the whole record).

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
from dataclasses import dataclass

import numpy as np

from ferl.sim import CommandError, SimConfig, Simulator
from ferl.sim.interaction import DEFAULT_THRESHOLDS, InteractionConfig, InteractionDetector, InteractionError
from ferl.world.scene import BETWEEN_OBJECTS_SCENE, DEFAULT_SCENE
from ..common import messages
from ..common.service import ConfigError, ServiceContext, run_service
from .interaction import encode_interaction, interaction_key

SCENES = {"default": DEFAULT_SCENE, "between-objects": BETWEEN_OBJECTS_SCENE}
MAX_RATE = 1000.0


@dataclass(frozen=True)
class SimServiceConfig:
    """Options of the sim service."""

    rate: float = 100.0
    """State messages per simulated second (Hz)."""
    physics_rate: float = 500.0
    """Physics steps per simulated second (Hz); a multiple of ``rate``."""
    realtime: bool = True
    """Pace simulated time to wall time; False: as fast as possible."""
    viewer: str = "auto"
    """MuJoCo viewer: on, off, or auto (on when DISPLAY is set and real time)."""
    scene: str = "default"
    rerun_rate: float = 30.0
    """Arm/object/EE-path logs to Rerun per simulated second."""
    max_time: float = 0.0
    """Stop after this much simulated time (s); 0 = run until stopped."""
    ee_path: int = 300
    """EE path points kept for Rerun."""
    ee_path_step: float = 0.002
    """A new EE path point only after the EE moved this far (m): a resting arm adds nothing."""
    ee_path_rate: float = 5.0
    """EE path strips logged per simulated second at most. Each holds the whole path (up to
    ``ee_path`` points), so at the arm's 30 Hz the path was 90 % of sim.rrd (15 MB per 150 s)."""
    interactions: InteractionConfig | None = InteractionConfig()
    """Push detection (None: off)."""
    state_congestion: str = "drop"
    """``drop`` (states lost for a stalled subscriber, the real-time loop goes on) or ``block``
    (the naive policy, only for the back-pressure benchmark: a stalled subscriber stalls the sim)."""

    @property
    def steps_per_state(self) -> int:
        return int(round(self.physics_rate / self.rate))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=100.0, help="state messages per simulated second (Hz, <= 1000)")
    p.add_argument("--physics-rate", type=float, default=None,
                   help="physics steps per second (default 500, or the state rate when above 500)")
    p.add_argument("--fast", action="store_true", help="as fast as possible instead of real time")
    p.add_argument("--viewer", default="auto", choices=("auto", "on", "off"), help="MuJoCo passive viewer")
    p.add_argument("--scene", default="default", choices=sorted(SCENES), help="objects at start")
    p.add_argument("--rerun-rate", type=float, default=30.0, help="Rerun logs per simulated second")
    p.add_argument("--max-time", type=float, default=0.0, help="stop after this much simulated time (s); 0: never")
    d = InteractionConfig()
    p.add_argument("--interaction-thresholds", default=",".join(f"{x:g}" for x in DEFAULT_THRESHOLDS), metavar="T1,..,T7",
                   help="per-joint |external torque| (N m) above which the arm is being pushed")
    p.add_argument("--interaction-rate", type=float, default=d.rate, help="samples per second recorded during a push")
    p.add_argument("--interaction-release", type=float, default=d.release,
                   help="seconds below every threshold that end an interaction")
    p.add_argument("--no-interactions", action="store_true", help="do not detect or publish interactions")
    p.add_argument("--state-congestion", default="drop", choices=("drop", "block"),
                   help="state stream under congestion: drop for the slow subscriber (default) or block (naive)")


def configure(args: argparse.Namespace) -> SimServiceConfig:
    if not 0 < args.rate <= MAX_RATE:
        raise ConfigError(f"--rate: expected 0 < rate <= {MAX_RATE:g} Hz, got {args.rate:g}")
    physics = args.physics_rate if args.physics_rate is not None else max(500.0, args.rate)
    if not 50 <= physics <= 10000:
        raise ConfigError(f"--physics-rate: expected 50-10000 Hz, got {physics:g}")
    k = physics / args.rate
    if abs(k - round(k)) > 1e-9 or round(k) < 1:
        raise ConfigError(f"--rate: {args.rate:g} Hz must divide the physics rate {physics:g} Hz "
                          f"(e.g. 50, 100, 250, 500; 1000 with --physics-rate 1000)")
    if not args.rerun_rate > 0:
        raise ConfigError(f"--rerun-rate: expected a positive rate, got {args.rerun_rate}")
    if args.max_time < 0:
        raise ConfigError(f"--max-time: expected seconds >= 0, got {args.max_time}")
    if args.viewer == "on" and not os.environ.get("DISPLAY"):
        raise ConfigError("--viewer on: no display (DISPLAY is not set); use --viewer off or auto")
    interactions = None
    if not args.no_interactions:
        try:
            thresholds = tuple(float(x) for x in str(args.interaction_thresholds).split(","))
        except ValueError:
            raise ConfigError(f"--interaction-thresholds: expected 7 comma-separated torques, "
                              f"got {args.interaction_thresholds!r}") from None
        try:
            interactions = InteractionConfig(thresholds=thresholds, rate=args.interaction_rate,
                                             release=args.interaction_release)
        except InteractionError as exc:
            raise ConfigError(str(exc).replace("InteractionConfig.", "--interaction-").replace("_", "-")) from None
        if interactions.rate > physics:
            raise ConfigError(f"--interaction-rate: at most the physics rate {physics:g} Hz, got {interactions.rate:g}")
    return SimServiceConfig(rate=args.rate, physics_rate=physics, realtime=not args.fast, viewer=args.viewer,
                            scene=args.scene, rerun_rate=args.rerun_rate, max_time=args.max_time,
                            interactions=interactions, state_congestion=args.state_congestion)


def _open_viewer(cfg: SimServiceConfig, sim: Simulator, ctx: ServiceContext):
    want = cfg.viewer == "on" or (cfg.viewer == "auto" and bool(os.environ.get("DISPLAY")) and cfg.realtime)
    if not want:
        return None
    try:
        import mujoco.viewer

        v = mujoco.viewer.launch_passive(sim.model, sim.data, show_left_ui=False, show_right_ui=False)
        ctx.log.info("viewer", status="open")
        return v
    except Exception as exc:  # no GL, no GLFW: keep simulating without it
        ctx.log.warning("viewer", status="unavailable", error=f"{type(exc).__name__}: {exc}")
        if cfg.viewer == "on":
            raise ConfigError(f"--viewer on: cannot open the MuJoCo viewer ({exc})") from None
        return None


def body(ctx: ServiceContext) -> int:
    cfg: SimServiceConfig = ctx.config
    bus, keys = ctx.bus, ctx.bus.keys
    others = [i for s, i in bus.alive("sim", timeout=1.0) if i != bus.instance]
    if others:
        raise ConfigError(f"--session: sim {others[0]!r} is already running in session {ctx.options.session!r}; "
                          "one sim per session (stop it, or use another --session)")
    sim = Simulator(SimConfig(scene=SCENES[cfg.scene], physics_rate=cfg.physics_rate))
    boot = uuid.uuid4().hex[:16]
    state_pub = bus.publisher(keys.sim_state, "state", congestion=cfg.state_congestion)
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_command(msg, key: str) -> None:
        try:
            inbox.put(messages.command(msg))
        except (CommandError, ValueError, TypeError, KeyError) as exc:
            bus.reject(key, exc, reason="invalid-command")

    bus.subscribe(keys.sim_cmd, "command", on_command)
    viz = ctx.viz
    if viz is not None:
        viz.log_static_scene(sim.scene)
    viewer = _open_viewer(cfg, sim, ctx)
    k = cfg.steps_per_state
    detector = InteractionDetector(cfg.interactions) if cfg.interactions is not None else None
    inter_pub = bus.publisher(interaction_key(keys), "interaction") if detector is not None else None
    # Physics steps between detector updates: every state, or more often when states are rarer
    # than the recording rate (the chunks must divide the steps per state).
    sub = k
    if detector is not None:
        per_sample = max(1, int(cfg.physics_rate / cfg.interactions.rate))
        sub = next(d for d in range(min(per_sample, k), 0, -1) if k % d == 0)

    def detect() -> None:
        st_q = sim.data.qpos[sim.jaco.qpos_adr]
        for event in detector.update(sim.time, sim.external_torques(), st_q, sim.data.xpos[sim.ee_body],
                                     sim.tracking, lambda q: sim.ee_jacobian(q)[:3]):
            inter_pub.put_bytes(encode_interaction(event, bus.instance, cfg.interactions))
            it = event.interaction
            ctx.counters.inc(f"interactions.{event.phase}")
            ctx.log.info("interaction", phase=event.phase, id=it.id, cmd_id=it.cmd_id, index=it.first_index,
                         samples=len(it.t), start_time=round(it.start_time, 4),
                         duration=round(it.duration, 4), peak_torque=round(it.peak_torque, 3))
            if viz is not None and event.phase == "end":
                viz.log_event(f"interaction {it.id}: {it.duration:.2f} s, {len(it.t)} samples, peak "
                              f"{it.peak_torque:.1f} N m, waypoint {it.first_index} of trajectory {it.cmd_id}",
                              sim_time=sim.time)

    def advance() -> None:
        if detector is None:
            sim.step(k)
            return
        for _ in range(k // sub):
            sim.step(sub)
            detect()
    period = 1.0 / cfg.rate
    rerun_every = max(1, int(round(cfg.rate / cfg.rerun_rate)))
    ee_path: deque = deque(maxlen=cfg.ee_path)
    path_changed, path_logged = False, -np.inf
    ctx.info.update({"rate": cfg.rate, "physics_rate": cfg.physics_rate, "realtime": cfg.realtime, "boot": boot})
    if ctx.options.wait_for and not state_pub.wait_matching(ctx.options.wait_timeout):
        ctx.log.warning("no-subscriber", key=keys.sim_state, timeout=ctx.options.wait_timeout)
    ctx.ready()
    seq = 0
    objects_logged = None
    next_tick = time.perf_counter()
    next_view = 0.0
    t_wall0, t_sim0 = time.perf_counter(), sim.time
    while not ctx.stop.is_set():
        while True:
            try:
                cmd, cmd_id = inbox.get_nowait()
            except queue.Empty:
                break
            try:
                if viewer is not None:
                    with viewer.lock():
                        sim.apply(cmd, cmd_id)
                else:
                    sim.apply(cmd, cmd_id)
            except CommandError as exc:
                bus.reject(keys.sim_cmd, exc, reason="invalid-command")
                continue
            except Exception as exc:  # one command must never stop the sim
                bus.error("command", exc, kind=cmd.kind, id=cmd_id)
                continue
            ctx.counters.inc(f"commands.{cmd.kind}")
            level = "debug" if cmd.kind in ("joint_velocity", "ee_velocity") else "info"
            ctx.log.event("command", level, kind=cmd.kind, id=cmd_id, sim_time=round(sim.time, 4))
        if viewer is not None:
            with viewer.lock():
                advance()
        else:
            advance()
        st = sim.state()
        state_pub.put_bytes(messages.encode_state(st, seq, bus.instance, rate=cfg.rate, physics_rate=cfg.physics_rate,
                                                   boot=boot))
        if viz is not None and seq % rerun_every == 0:
            viz.log_arm(st.rot, st.pos, sim_time=st.time, step=seq)
            viz.log_arm_series(st.q, st.dq, st.tau, st.tau_ext, sim.ee_jacobian(st.q)[:3] @ st.dq, sim_time=st.time, step=seq)
            if not ee_path or np.linalg.norm(st.ee - ee_path[-1]) >= cfg.ee_path_step:
                ee_path.append(st.ee.copy())
                path_changed = True
            if path_changed and len(ee_path) >= 2 and st.time - path_logged >= 1.0 / cfg.ee_path_rate:
                viz.log_ee_path(np.array(ee_path), sim_time=st.time, step=seq)
                path_changed, path_logged = False, st.time
            obj = (tuple(st.objects), st.object_labels)
            if obj != objects_logged:
                viz.log_objects(dict(zip(st.object_labels, (st.objects[:3], st.objects[3:]))), sim_time=st.time, step=seq)
                objects_logged = obj
        seq += 1
        if viewer is not None:
            now = time.perf_counter()
            if now >= next_view:
                if not viewer.is_running():
                    ctx.log.info("viewer", status="closed")
                    viewer = None
                else:
                    viewer.sync()
                next_view = now + 1 / 60
        if cfg.max_time and st.time >= cfg.max_time:
            ctx.log.info("max-time", sim_time=st.time)
            break
        if cfg.realtime:
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay > 0:
                ctx.stop.wait(delay)
            elif delay < -0.25:  # far behind (a stall): do not race to catch up
                ctx.counters.inc("overruns")
                next_tick = time.perf_counter()
        if seq % 100 == 0:
            wall = time.perf_counter() - t_wall0
            ctx.info.update({"seq": seq, "sim_time": round(st.time, 4),
                             "speed": round((st.time - t_sim0) / wall, 3) if wall > 0 else None})
    ctx.info.update({"seq": seq, "sim_time": sim.time})
    ctx.counters.set("published.last_seq", seq - 1)
    if viewer is not None:
        viewer.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_service("sim", argv, description=__doc__.split("\n\n")[0].split(": ", 1)[-1],
                       add_arguments=add_arguments, configure=configure, body=body)


if __name__ == "__main__":
    sys.exit(main())
