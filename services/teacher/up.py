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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ferl.features.spaces import DEFAULT_SPACE

from ..common.bus import Bus, BusConfig
from ..common.supervisor import Collector, LocalSession, ServiceGroup, wait_up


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
    space: str = DEFAULT_SPACE
    pace: float = 1.5
    """The scripted person moves this much faster than the simulated expert (same paths)."""
    start_timeout: float = 60.0
    train_timeout: float = 300.0
    features: tuple[str, ...] = field(default=())
    """Override the scenario's features."""
    log_format: str = "text"
    """``text``: one human line per event on stderr (JSON only in ``logs/up.jsonl``); ``json``: the
    JSON event lines on stderr instead."""
    quiet: bool = False
    """Only errors and the final summary on the terminal."""
    zenoh_config: Path | None = None
    """Zenoh's json5 configuration for this process and every service (``--zenoh-config``: TLS,
    authentication, ACLs); the session still listens on a free loopback port."""

    def __post_init__(self) -> None:
        from ..common.keys import check_name, check_run_options

        if self.log_format not in LOG_FORMATS:
            raise ValueError(f"--log-format: expected one of {LOG_FORMATS}, got {self.log_format!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"--scenario: unknown {self.scenario!r}; known: {sorted(SCENARIOS) + ['online']}")
        check_run_options(self.session, self.rerun, traces=self.traces, epochs=self.epochs)
        from ferl.features.spaces import SELECTORS, space_names

        if self.space not in space_names() + SELECTORS:
            raise ValueError(f"--space: expected one of {space_names() + SELECTORS}, got {self.space!r}")
        for f in self.features:
            check_name("--feature", f)
        if self.zenoh_config is not None:
            BusConfig(config_file=self.zenoh_config)  # a file zenoh cannot read fails here, naming the option

    @property
    def feature_list(self) -> tuple[str, ...]:
        return self.features or SCENARIOS[self.scenario].features


LOG_FORMATS = ("text", "json")


def _say(text: str) -> None:
    print(f"ferl up: {text}", file=sys.stderr, flush=True)


def terminal(name: str, log_format: str, quiet: bool):
    """The human progress line printer of ``ferl up`` (a :class:`ferl.progress.Ticker`: never silent
    for more than 2 s), or a no-op with ``--quiet`` / ``--log-format json``."""
    from ferl.progress import Ticker

    if quiet or log_format == "json":
        return _Silent()
    return Ticker(name)


class _Silent:
    def __call__(self, line: str, status: str | None = None) -> None:
        pass

    def __enter__(self) -> "_Silent":
        return self

    def __exit__(self, *exc) -> None:
        pass


def up_logger(service: str, session: str, path: Path, log_format: str):
    """The structured log of this process: always ``path``; on stderr too with ``--log-format json``."""
    from ..common.log import Logger

    return Logger(service, session, service, stream=sys.stderr if log_format == "json" else None, path=path)


def run_up(config: UpConfig) -> int:
    """Run the live system once (see the module docstring); returns the exit code."""
    from ..common import viz as V
    from ..common.service import ServiceOptions
    from .teleop import Teacher, TeleopConfig

    t_start = time.perf_counter()
    local = LocalSession.create("up", config.session, config.recordings)
    session, recordings, session_dir, logs, endpoint = local.name, local.recordings, local.dir, local.logs, local.endpoint
    scenario = SCENARIOS[config.scenario]
    features = config.feature_list
    say = terminal("ferl up", config.log_format, config.quiet)
    log = up_logger("up", session, logs / "up.jsonl", config.log_format)
    say.__enter__()
    say(f"session {session}: {scenario.description}; zenoh on {endpoint} (this process listens, services connect)")
    bus = Bus(BusConfig(listen=(endpoint,), config_file=config.zenoh_config), session, "up", log=log)
    viz = V.init_rerun("teacher", session, config.rerun, recordings,  # split like every service's .rrd
                       **({"url": config.rerun_url} if config.rerun_url else {}), features=features,
                       split_bytes=ServiceOptions.rerun_split_bytes)
    common = local.service_args(config.rerun, config.rerun_url, config.zenoh_config)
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
        say(f"starting {', '.join(procs)} (logs in {logs})", "starting the services")
        wait_up(bus, procs, config.start_timeout)
        say(f"{', '.join(procs)} are up ({time.perf_counter() - t_start:.1f} s)")
        counts = dict.fromkeys(features, 0)
        for f in features:
            say(f"teaching {f} 1/{config.traces}")

            def on_trace(tt, f=f):
                counts[f] += 1
                i, n = counts[f], config.traces
                say(f"taught {f} {i}/{n}: trace {tt.trace_id}, {tt.duration:.1f} s, {tt.commands} joint-velocity "
                    f"commands", f"teaching {f} {i + 1}/{n}" if i < n else f"finishing {f}")
                viz.log_event(f"taught {f} {i}/{n}: trace {tt.trace_id} ({tt.duration:.1f} s)")

            teacher.teach(f, config.traces, config.seed, on_trace=on_trace, motions=queued[f])
        learned: dict[str, dict[str, Any]] = {}
        for f in features:
            say(f"waiting for the learner to train {f} ({config.epochs} epochs)")
            if not models[f].wait(1, config.train_timeout):
                raise RuntimeError(f"no learned {f!r} feature within {config.train_timeout:.0f} s; "
                                   f"see {procs['feature-learner'].stderr_path}")
            learned[f] = dict(models[f].messages[-1].fields)
            say(f"learned {f}: {short_quality(learned[f])}")
        say("stopping the services")
        rc = 0
    except KeyboardInterrupt:
        say("interrupted; stopping the services")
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
        say.__exit__(None, None, None)
        log.close()
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad and rc == 0:
        _say(f"services did not exit cleanly: {bad}")
        rc = 1
    if rc == 0:
        print(summary(session_dir, learned, time.perf_counter() - t_start, config))
    return rc


def _quality(m: dict[str, Any]) -> dict[str, Any]:
    return dict((m.get("info") or {}).get("quality") or {})


def _num(v: Any, fmt: str = ".2f") -> str:
    if fmt == "mse" and isinstance(v, (int, float)):
        fmt = ".3f" if abs(v) >= 0.01 else ".5f"  # 0.0004 is not 0.000
    return format(v, fmt) if isinstance(v, (int, float)) else "n/a"


def short_quality(m: dict[str, Any]) -> str:
    """One line: held-out ranking accuracy (own traces) and MSE_norm with its all-zero reference."""
    q = _quality(m)
    parts = []
    if q.get("held_out_ranking") is not None:
        parts.append(f"held-out ranking {_num(q['held_out_ranking'])} (untrained {_num(q.get('untrained_ranking'))})")
    if m.get("mse_norm") is not None:
        parts.append(f"MSE_norm {_num(m['mse_norm'], 'mse')} (untrained 1, all-zero {_num(q.get('mse_norm_zero'), 'mse')})")
    return ", ".join(parts) or "trained"


def quality_lines(m: dict[str, Any]) -> list[str]:
    """What was learned for one feature, each number next to what it means."""
    q = _quality(m)
    lines = []
    cv = q.get("cv_scores")
    chose = f" (chosen by cross-validation: {', '.join(f'{k} {_num(v)}' for k, v in cv.items())})" if cv else ""
    lines.append(f"from {m['n_traces']} traces, {m['subspace']} input{chose}")
    if q.get("held_out_ranking") is not None:
        lines.append(f"held-out ranking accuracy {_num(q['held_out_ranking'])} on your own traces "
                     f"(pairs of states in traces it did not see, ordered as you did; untrained network "
                     f"{_num(q.get('untrained_ranking'))}, chance 0.50, perfect 1)")
    mse = m.get("mse_norm")
    if mse is not None:
        zero = q.get("mse_norm_zero")
        verdict = ""
        if isinstance(zero, (int, float)):
            verdict = ("; far better than" if mse < 0.5 * zero else "; better than" if mse < zero
                       else "; no better than") + " predicting 0 everywhere"
            if mse >= zero and zero < 0.2:
                verdict += " (the truth is 0 on most of these states: judge it by the held-out ranking)"
        lines.append(f"MSE_norm {_num(mse, 'mse')} vs ground truth on 10,000 paper test states (joints uniform, "
                     f"most far from any trace): 0 perfect, untrained network 1.000, all-zero predictor "
                     f"{_num(zero, 'mse')}{verdict}")
    else:
        lines.append("no ground truth for this feature: judge it by the held-out ranking accuracy")
    return lines


def summary(session_dir: Path, learned: dict[str, dict[str, Any]], seconds: float, config: UpConfig) -> str:
    """What was learned (each number next to what it means), where the recordings are, how to open them."""
    lines = [f"Learned in session {session_dir.name} ({seconds:.0f} s):"]
    for f, m in learned.items():
        q = quality_lines(m)
        lines.append(f"  {f:<8} {q[0]} -> {session_dir / m['path']}")
        lines += [f"  {'':<8} {x}" for x in q[1:]]
    rrds = sorted(p.name for p in session_dir.glob("*.rrd"))
    traces = len(list((session_dir / "traces").glob("*.npz")))
    lines.append(f"Recordings in {session_dir}/: session.mcap (every message), {', '.join(rrds) or '(Rerun off)'}; "
                 f"{traces} traces in traces/; logs/ and config.json")
    lines.append(f"Inspect the session with: ferl session info {session_dir.name} --recordings {session_dir.parent}")
    if rrds:
        lines.append(f"Open them with: rerun {session_dir}/*.rrd")
    return "\n".join(lines)
