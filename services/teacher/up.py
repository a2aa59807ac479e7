"""``ferl up``: the whole live system on this machine, taught by a scripted person, then shut down.

1. This process opens the session's embedded Zenoh network: it is the peer that listens on a free
   loopback port; sim, capture and feature-learner start as separate processes that connect to it
   (no router). It waits for each through its liveliness token.
2. The scripted teacher (:mod:`services.teacher.teleop`) teaches each feature of the scenario by
   teleoperating the simulated arm and pressing capture's record/stop buttons; the learner trains
   each feature once its traces are in (``--n-traces`` = traces per feature).
3. It prints what was learned (MSE_norm against the ground truth on the paper's test set), where
   the recordings are and how to open them, stops the services with SIGINT and checks that each
   exited cleanly.
"""

from __future__ import annotations

import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..common.bus import Bus, BusConfig, loopback_endpoint
from ..common.supervisor import Collector, ServiceGroup, wait_up


@dataclass(frozen=True)
class Scenario:
    """What ``ferl up`` teaches."""

    name: str
    features: tuple[str, ...]
    sim_scene: str
    description: str


SCENARIOS = {
    "default": Scenario("default", ("laptop", "table"), "default",
                        "teach 'laptop' (stay away from the laptop) and 'table' (height above the table)"),
}


@dataclass(frozen=True)
class UpConfig:
    """Options of ``ferl up``."""

    scenario: str = "default"
    session: str = ""
    """Session name (default: ``up-<date>-<time>``)."""
    rerun: str = "save"
    rerun_url: str | None = None
    recordings: Path = Path("recordings")
    traces: int = 10
    """Traces per feature."""
    epochs: int = 100
    seed: int = 0
    space: str = "36d"
    pace: float = 1.5
    """The scripted person moves this much faster than the simulated expert (same paths)."""
    start_timeout: float = 60.0
    train_timeout: float = 300.0
    features: tuple[str, ...] = field(default=())
    """Override the scenario's features."""
    zenoh_config: Path | None = None
    """Zenoh's json5 configuration for this process and every service (``--zenoh-config``: TLS,
    authentication, ACLs); the session still listens on a free loopback port."""

    def __post_init__(self) -> None:
        from ..common.keys import check_name, check_run_options

        if self.scenario not in SCENARIOS:
            raise ValueError(f"--scenario: unknown {self.scenario!r}; known: {sorted(SCENARIOS) + ['online']}")
        check_run_options(self.session, self.rerun, traces=self.traces, epochs=self.epochs)
        for f in self.features:
            check_name("--feature", f)
        if self.zenoh_config is not None:
            BusConfig(config_file=self.zenoh_config)  # a file zenoh cannot read fails here, naming the option

    @property
    def feature_list(self) -> tuple[str, ...]:
        return self.features or SCENARIOS[self.scenario].features


def _say(text: str) -> None:
    print(f"ferl up: {text}", file=sys.stderr, flush=True)


def run_up(config: UpConfig) -> int:
    """Run the live system once (see the module docstring); returns the exit code."""
    from ..common import viz as V
    from .teleop import Teacher, TeleopConfig

    t_start = time.perf_counter()
    session = config.session or time.strftime("up-%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:4]
    scenario = SCENARIOS[config.scenario]
    features = config.feature_list
    recordings = Path(config.recordings)
    session_dir = recordings / session
    logs = session_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    endpoint = loopback_endpoint()
    _say(f"session {session}: {scenario.description}; zenoh on {endpoint} (this process listens, services connect)")
    bus = Bus(BusConfig(listen=(endpoint,), config_file=config.zenoh_config), session, "up")
    viz = V.init_rerun("teacher", session, config.rerun, recordings,
                       **({"url": config.rerun_url} if config.rerun_url else {}), features=features)
    common = ["--session", session, "--connect", endpoint, "--recordings", str(recordings), "--rerun", config.rerun]
    if config.rerun_url:
        common += ["--rerun-url", config.rerun_url]
    if config.zenoh_config is not None:
        common += ["--zenoh-config", str(config.zenoh_config)]
    group = ServiceGroup()
    teacher = Teacher(bus, TeleopConfig(pace=config.pace), viz=viz)
    queued = {f: teacher.motions(f, config.traces, config.seed) for f in features}  # computed meanwhile
    rc = 1
    try:
        models = {f: Collector() for f in features}
        for f in features:
            bus.subscribe(bus.keys.feature_model(f), "learned-feature", models[f])
        learner_args = [a for f in features for a in ("--feature", f)] + [
            "--n-traces", str(config.traces), "--epochs", str(config.epochs), "--seed", str(config.seed),
            "--space", config.space]
        procs = {
            "recorder": group.start("recorder", *common, "--rerun", "off", "--scenario", scenario.name,
                                    stderr_path=logs / "recorder.stderr"),
            "sim": group.start("sim", *common, "--scene", scenario.sim_scene, "--viewer", "auto",
                               "--wait-for", "recorder", stderr_path=logs / "sim.stderr"),
            "capture": group.start("capture", *common, "--no-auto", stderr_path=logs / "capture.stderr"),
            "feature-learner": group.start("feature-learner", *common, *learner_args,
                                           stderr_path=logs / "feature-learner.stderr"),
        }
        wait_up(bus, procs, config.start_timeout)
        _say(f"recorder, sim, capture and feature-learner are up ({time.perf_counter() - t_start:.1f} s)")
        for f in features:
            def on_trace(tt, f=f):
                _say(f"taught {f} trace {tt.trace_id} (v0 {tt.v0:.2f}, vn {tt.vn:.2f}, "
                     f"{tt.duration:.1f} s, {tt.commands} joint-velocity commands)")
                viz.log_event(f"taught {tt.trace_id}")

            teacher.teach(f, config.traces, config.seed, on_trace=on_trace, motions=queued[f])
        _say("teaching done; waiting for the learner")
        learned: dict[str, dict[str, Any]] = {}
        for f in features:
            if not models[f].wait(1, config.train_timeout):
                raise RuntimeError(f"no learned {f!r} feature within {config.train_timeout:.0f} s; "
                                   f"see {procs['feature-learner'].stderr_path}")
            learned[f] = dict(models[f].messages[-1].fields)
        rc = 0
    except KeyboardInterrupt:
        _say("interrupted; stopping the services")
        rc = 130
        learned = {}
    except Exception as exc:
        _say(f"error: {type(exc).__name__}: {exc}")
        rc = 1
        learned = {}
    finally:
        teacher.close()
        codes = group.interrupt(30)
        group.close()
        viz.close()
        bus.close()
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad and rc == 0:
        _say(f"services did not exit cleanly: {bad}")
        rc = 1
    if rc == 0:
        print(summary(session_dir, learned, time.perf_counter() - t_start, config))
    return rc


def summary(session_dir: Path, learned: dict[str, dict[str, Any]], seconds: float, config: UpConfig) -> str:
    """What was learned, where the recordings are, how to open them."""
    lines = [f"Learned in session {session_dir.name} ({seconds:.0f} s):"]
    for f, m in learned.items():
        mse = m.get("mse_norm")
        q = f"MSE_norm {mse:.3f}" if mse is not None else "no ground truth"
        lines.append(f"  {f:<8} from {m['n_traces']} traces, {m['subspace']} input: {q} "
                     f"(vs ground truth on 10,000 paper test states; 0 perfect, 1 = untrained network) "
                     f"-> {session_dir / m['path']}")
    rrds = sorted(p.name for p in session_dir.glob("*.rrd"))
    traces = len(list((session_dir / "traces").glob("*.npz")))
    lines.append(f"Recordings in {session_dir}/: session.mcap (every message), {', '.join(rrds) or '(Rerun off)'}; "
                 f"{traces} traces in traces/; logs/ and config.json")
    lines.append(f"Inspect the session with: ferl session info {session_dir.name} --recordings {session_dir.parent}")
    if rrds:
        lines.append(f"Open them with: rerun {session_dir}/*.rrd")
    return "\n".join(lines)
