"""``ferl serve sim``: the MuJoCo JACO2 scene on the bus.

Steps physics at ``--physics-rate`` (500 Hz), publishes the full raw state on
``ferl/<session>/sim/state`` every ``physics-rate / rate`` steps (``--rate``, default 100 Hz, up to
1 kHz; physics runs at 1 kHz when the state rate asks for it), in real time or ``--fast`` (as fast
as possible), and applies commands from ``ferl/<session>/sim/cmd`` between steps (invalid ones are
rejected and counted). With a display (``DISPLAY``) and ``--viewer auto|on`` it opens the MuJoCo
passive viewer, where a double-click selects a link and Ctrl + right-drag pushes it (the arm yields
and stays where it is left). Logs the arm, objects and EE path to Rerun at ``--rerun-rate``.
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from ferl.sim import CommandError, SimConfig, Simulator
from ferl.world.scene import BETWEEN_OBJECTS_SCENE, DEFAULT_SCENE
from services.common import messages
from services.common.service import ConfigError, ServiceContext, run_service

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
    return SimServiceConfig(rate=args.rate, physics_rate=physics, realtime=not args.fast, viewer=args.viewer,
                            scene=args.scene, rerun_rate=args.rerun_rate, max_time=args.max_time)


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
    sim = Simulator(SimConfig(scene=SCENES[cfg.scene], physics_rate=cfg.physics_rate))
    bus, keys = ctx.bus, ctx.bus.keys
    state_pub = bus.publisher(keys.sim_state, "state")
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_command(msg, key: str) -> None:
        try:
            inbox.put(messages.command(msg))
        except CommandError as exc:
            bus.reject(key, exc, reason="invalid-command")

    bus.subscribe(keys.sim_cmd, "command", on_command)
    viz = ctx.viz
    if viz is not None:
        viz.log_static_scene(sim.scene)
    viewer = _open_viewer(cfg, sim, ctx)
    k = cfg.steps_per_state
    period = 1.0 / cfg.rate
    rerun_every = max(1, int(round(cfg.rate / cfg.rerun_rate)))
    ee_path: deque = deque(maxlen=cfg.ee_path)
    ctx.info.update({"rate": cfg.rate, "physics_rate": cfg.physics_rate, "realtime": cfg.realtime})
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
            ctx.counters.inc(f"commands.{cmd.kind}")
            level = "debug" if cmd.kind in ("joint_velocity", "ee_velocity") else "info"
            ctx.log.event("command", level, kind=cmd.kind, id=cmd_id, sim_time=round(sim.time, 4))
        if viewer is not None:
            with viewer.lock():
                sim.step(k)
        else:
            sim.step(k)
        st = sim.state()
        state_pub.put_bytes(messages.encode_state(st, seq, bus.instance, rate=cfg.rate, physics_rate=cfg.physics_rate))
        if viz is not None and seq % rerun_every == 0:
            ee_path.append(st.ee.copy())
            viz.log_arm(st.rot, st.pos, sim_time=st.time, step=seq)
            if len(ee_path) >= 2:
                viz.log_ee_path(np.array(ee_path), sim_time=st.time, step=seq)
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
