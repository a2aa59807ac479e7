"""``ferl teach``: the live system of ``ferl up`` without the scripted person, taught from a web page.

1. This process opens the session's embedded Zenoh network on a free loopback port (as ``ferl up``)
   and, with ``--rerun viewer`` (the default), starts the Rerun binary of the installed rerun-sdk
   serving its web viewer on loopback; every service streams to it and the page embeds it.
2. It starts recorder, sim, capture (explicit record/stop only), feature-learner (trains when the
   page asks) and the bridge (:mod:`services.bridge`, the page), plus the reward learner with
   ``--scenario online``, and prints the page's URL.
3. A person teaches on the page until Ctrl-C; then it stops the services, checks that each exited
   cleanly and prints what was stored and learned.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from ..common.bus import Bus, BusConfig
from ..common.supervisor import LocalSession, ServiceFailed, ServiceGroup, wait_up

RERUN_MODES = ("viewer", "save", "off")


@dataclass(frozen=True)
class TeachConfig:
    """Options of ``ferl teach``."""

    scenario: str = "default"
    """default: teach features from scratch; online: the robot runs its task, a push it cannot explain
    raises its query, the person answers it on the page."""
    session: str = ""
    recordings: Path = Path("recordings")
    host: str = "127.0.0.1"
    port: int = 8765
    allow_remote: bool = False
    token: str = ""
    features: tuple[str, ...] = ("laptop", "table")
    rerun: str = "viewer"
    """viewer: a local Rerun web viewer, embedded in the page; save: .rrd files; off."""
    viewer: str = "off"
    """The MuJoCo desktop viewer of the sim (on, off, auto), with its teaching keys."""
    epochs: int = 100
    seed: int = 0
    quick: bool = False
    """Shorter trainings (30 epochs) and smaller evaluations (2,000 field and test states)."""
    start_timeout: float = 90.0
    zenoh_config: Path | None = None
    max_time: float = 0.0
    """Stop after this many wall seconds (0: until Ctrl-C)."""

    def __post_init__(self) -> None:
        from ..common.keys import check_name
        from ..common.options import ConfigError
        from .__main__ import BridgeConfig

        if self.scenario not in ("default", "online"):
            raise ConfigError(f"expected default or online, got {self.scenario!r}", field="--scenario")
        if self.session:
            check_name("--session", self.session)
        if self.rerun not in RERUN_MODES:
            raise ConfigError(f"expected one of {RERUN_MODES}, got {self.rerun!r}", field="--rerun")
        if self.viewer not in ("on", "off", "auto"):
            raise ConfigError(f"expected on, off or auto, got {self.viewer!r}", field="--viewer")
        if not isinstance(self.epochs, int) or self.epochs < 1:
            raise ConfigError(f"expected a positive integer, got {self.epochs!r}", field="--epochs")
        for f in self.features:
            check_name("--feature", f)
        BridgeConfig(host=self.host, port=self.port, allow_remote=self.allow_remote,
                     token="x" * 16 if self.token == "auto" else self.token)  # the bridge's checks, before anything starts


def _say(text: str) -> None:
    print(f"ferl teach: {text}", file=sys.stderr, flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_rerun_viewer(log_path: Path) -> tuple[subprocess.Popen, str, str] | None:
    """The rerun-sdk's own binary serving its web viewer on loopback: (process, gRPC URL for the
    services, web viewer URL for the page), or None when the wheel has no binary."""
    try:
        import rerun_cli
    except ImportError:
        return None
    binary = Path(rerun_cli.__file__).parent / "rerun"
    if not binary.is_file():
        return None
    grpc, web = _free_port(), _free_port()
    err = open(log_path, "ab")
    proc = subprocess.Popen([str(binary), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
                             "--web-viewer-port", str(web), "--hide-welcome-screen"],
                            stdout=err, stderr=err, start_new_session=True)
    err.close()
    url = f"rerun+http://127.0.0.1:{grpc}/proxy"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", grpc)) == 0:
                break
        time.sleep(0.2)
    return proc, url, f"http://127.0.0.1:{web}/?url={quote(url, safe='')}"


def run_teach(config: TeachConfig) -> int:
    """Run ``ferl teach`` until Ctrl-C, SIGTERM or ``max_time``; returns the exit code."""
    from ..scenarios.online import OnlineScenarioConfig

    local = LocalSession.create("teach", config.session, config.recordings)
    session, recordings, session_dir, logs, endpoint = local.name, local.recordings, local.dir, local.logs, local.endpoint
    bus = Bus(BusConfig(listen=(endpoint,), config_file=config.zenoh_config), session, "teach")
    group = ServiceGroup()
    viewer = None
    rerun_mode, rerun_args, viewer_url = config.rerun, [], ""
    if config.rerun == "viewer":
        viewer = start_rerun_viewer(logs / "rerun-viewer.stderr")
        if viewer is None or viewer[0].poll() is not None:
            _say("the Rerun web viewer cannot start (no rerun binary); going on without it")
            rerun_mode, viewer = "off", None
        else:
            rerun_mode, rerun_args, viewer_url = "connect", ["--rerun-url", viewer[1]], viewer[2]
    base = local.service_args(zenoh_config=config.zenoh_config)
    common = [*base, "--rerun", rerun_mode, *rerun_args]
    quick = ["--field-points", "2000", "--test-states", "2000"] if config.quick else []
    epochs = 30 if config.quick and config.epochs == 100 else config.epochs
    online = config.scenario == "online"
    features = config.features if not online else tuple(dict.fromkeys(("laptop", *config.features)))
    bridge_args = ["--host", config.host, "--port", str(config.port), "--features", ",".join(features)]
    if config.allow_remote:
        bridge_args.append("--allow-remote")
    if config.token:
        bridge_args += ["--token", config.token]
    if viewer_url:
        bridge_args += ["--viewer-url", viewer_url]
    if online:
        bridge_args.append("--online")

    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    rc = 0
    try:
        procs = {
            "recorder": group.start("recorder", *base, "--rerun", "off", "--scenario", "online" if online else "default",
                                    stderr_path=logs / "recorder.stderr"),
            "sim": group.start("sim", *common, "--viewer", config.viewer, "--viewer-features", ",".join(features),
                               "--wait-for", "recorder",
                               stderr_path=logs / "sim.stderr"),
            "capture": group.start("capture", *common, "--no-auto", stderr_path=logs / "capture.stderr"),
            "feature-learner": group.start("feature-learner", *common, "--n-traces", "0", "--epochs", str(epochs),
                                           "--seed", str(config.seed), *(["--space", "27d"] if online else []), *quick,
                                           stderr_path=logs / "feature-learner.stderr"),
            "bridge": group.start("bridge", *base, "--rerun", "off", *bridge_args, stderr_path=logs / "bridge.stderr"),
        }
        if online:
            oc = OnlineScenarioConfig.quick_config() if config.quick else OnlineScenarioConfig()
            procs["reward-learner"] = group.start(
                "reward-learner", *common, "--wait-for", "sim", "--n-traces", str(oc.traces),
                "--duration", str(oc.duration), "--solver-iters", str(oc.solver_iters),
                "--planner-iterations", str(oc.planner_iterations), "--seed", str(config.seed),
                "--field-points", str(min(oc.field_points, 4000)), "--query-timeout", "3600",
                stderr_path=logs / "reward-learner.stderr")
        _say(f"session {session}: zenoh on {endpoint} (this process listens, services connect); "
             f"starting {', '.join(procs)} (logs in {logs})")
        wait_up(bus, procs, config.start_timeout)
        url = bus.status("bridge").get("info", {}).get("url")
        _say(f"{', '.join(procs)} are up")
        print(f"ferl teach: open {url}", flush=True)
        if viewer_url:
            _say(f"the Rerun web viewer is embedded in the page (also at {viewer_url})")
        _say("teach on the page; Ctrl-C stops everything")
        t0 = time.monotonic()
        while stop["signal"] is None:
            for p in group.processes:
                if not p.running:
                    raise ServiceFailed(f"{p.name} exited with code {p.popen.poll()}; see {p.stderr_path}")
            if config.max_time and time.monotonic() - t0 > config.max_time:
                break
            time.sleep(0.2)
        _say("stopping the services")
    except ServiceFailed as exc:
        _say(f"error: {exc}")
        rc = 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        codes = group.interrupt(30)
        group.close()
        if viewer is not None:
            viewer[0].terminate()
            try:
                viewer[0].wait(10)
            except subprocess.TimeoutExpired:
                viewer[0].kill()
        bus.close()
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad and rc == 0:
        _say(f"services did not exit cleanly: {bad}")
        rc = 1
    traces = sorted(p.stem for p in (session_dir / "traces").glob("*.npz"))
    models = sorted(p.stem for p in (session_dir / "features").glob("*.safetensors"))
    print(f"Taught in session {session}: {len(traces)} traces in {session_dir / 'traces'}"
          + (f"; learned {', '.join(models)} in {session_dir / 'features'}" if models else "")
          + f". Inspect it with: ferl session info {session} --recordings {recordings}")
    return rc
