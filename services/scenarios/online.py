"""The online scenario (``ferl up --scenario online``): a scripted person corrects the robot live (Alg. 3).

The person cares about the laptop, which the robot does not know about (its features: coffee and
table). This process is the session's hub (it listens on a free loopback port); sim, capture,
feature-learner and reward-learner run as separate processes that connect to it.

1. It asks the reward learner to start: the robot plans the task (across the table, past the
   laptop) under (coffee, table) and executes it on the sim.
2. The person watches the arm: when the hand comes within ``push_distance`` of the laptop (in
   the horizontal plane) they push it away from the laptop, horizontally (``force`` N for
   ``push_duration`` s, the arm yields). The sim detects the push from the joint torques and
   records it at 100 Hz; the reward learner's confidence in coffee and table is low, so it pauses
   and asks (``reward/query``) for traces of the feature the person meant.
3. The person answers: they teach ``laptop`` with the requested number of traces, teleoperating
   the arm and pressing capture's record/stop (:class:`services.teacher.teleop.Teacher`, the same
   scripted teacher as ``ferl up``). The reward learner asks the feature learner to train once the
   traces are in, appends the learned feature with weight 0, re-applies the push, replans and
   executes the rest of the task; the person pushes again if the new plan still comes too close
   (at most ``max_pushes``), else watches it finish.
4. It prints what happened (confidences, weights, distances to the laptop of the plans, timings),
   writes ``recordings/<session>/online_scenario.json`` (configuration, seed and results), stops
   the services and checks that each exited cleanly.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ferl.features.spaces import DEFAULT_SPACE

from ferl.errors import FerlError
from ferl.sim.commands import Push
from ..common.bus import Bus, BusConfig
from ..common.codec import Message
from ..common.supervisor import Collector, LocalSession, ServiceFailed, ServiceGroup, wait_up
from ..reward_learner.keys import OnlineKeys


class ScenarioError(FerlError, RuntimeError):
    """A step of the scenario did not happen in time (the message says which and where to look)."""


@dataclass(frozen=True)
class PersonConfig:
    """How the scripted person corrects the robot."""

    feature: str = "laptop"
    """What they care about (and teach when asked); the robot does not know it."""
    push_distance: float = 0.15
    """They push when the hand comes this close to the laptop's centre, horizontally (m)."""
    force: float = 15.0
    """Push force (N), horizontal, away from the laptop."""
    push_duration: float = 0.5
    max_pushes: int = 2
    pace: float = 1.5
    """Teleoperation speed-up over the simulated expert's motions (as ``ferl up``)."""

    def __post_init__(self) -> None:
        for name in ("push_distance", "force", "push_duration", "pace"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"PersonConfig.{name}: expected a positive number, got {v!r}")
        if not 0 < self.force <= 200:
            raise ValueError(f"PersonConfig.force: expected 0 < force <= 200 N, got {self.force!r}")
        if not isinstance(self.max_pushes, int) or self.max_pushes < 1:
            raise ValueError(f"PersonConfig.max_pushes: expected a positive integer, got {self.max_pushes!r}")


@dataclass(frozen=True)
class OnlineScenarioConfig:
    """Options of ``ferl up --scenario online``."""

    session: str = ""
    """Session name (default ``online-<date>-<time>-<random>``)."""
    rerun: str = "save"
    rerun_url: str | None = None
    recordings: Path = Path("recordings")
    zenoh_config: Path | None = None
    """Zenoh's json5 configuration for this process and every service (``--zenoh-config``)."""
    traces: int = 10
    """Traces the robot asks for (and the person teaches)."""
    epochs: int = 100
    space: str = DEFAULT_SPACE
    """Input space of the new feature (default ``cv``: cross-validated on the person's held-out traces,
    ``ferl.features.selection``; App. C used the 27-D Euclidean space: ``27d``)."""
    duration: float = 20.0
    """Sim seconds the robot takes for the whole task."""
    seed: int = 0
    person: PersonConfig = field(default_factory=PersonConfig)
    solver_iters: int = 60
    planner_iterations: int = 50
    field_points: int = 10_000
    test_states: int = 10_000
    viewer: str = "auto"
    start_timeout: float = 60.0
    step_timeout: float = 300.0
    """Wall seconds any one step (a plan, a query being answered, the training) may take."""
    quick: bool = False

    def __post_init__(self) -> None:
        from ..common.keys import check_run_options

        check_run_options(self.session, self.rerun, traces=self.traces, epochs=self.epochs)
        if not self.duration > 0:
            raise ValueError(f"--duration: expected a positive number of seconds, got {self.duration!r}")
        if self.viewer not in ("auto", "on", "off"):
            raise ValueError(f"viewer: expected auto, on or off, got {self.viewer!r}")

    @classmethod
    def quick_config(cls, **kw: Any) -> "OnlineScenarioConfig":
        """A short run (about a minute): 4 traces, 40 epochs, a 10 s task, smaller evaluations."""
        base = dict(traces=4, epochs=40, duration=10.0, solver_iters=30, planner_iterations=30, field_points=2000,
                    test_states=2000, viewer="off", quick=True)
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["recordings"] = str(self.recordings)
        return d


@dataclass
class ScenarioResult:
    """What happened in one run of the scenario (also written as ``online_scenario.json``)."""

    session: str
    session_dir: Path
    states: list[dict[str, Any]]
    """Every reward-state message's fields (phase, features, weights, confidence, info)."""
    plans: dict[int, dict[str, Any]]
    """plan_id -> {features, weights, distance (xy, per object), task_plan_distance, duration}."""
    pushes: list[dict[str, Any]]
    """Each push: sim time, waypoint, force, EE, distance to the laptop when pushed."""
    queries: list[dict[str, Any]]
    """Every feature-query message's fields."""
    interactions: list[dict[str, Any]]
    """The sim's interaction messages (end phase): samples, duration, peak torque."""
    models: list[dict[str, Any]]
    timings: dict[str, float]
    """Wall seconds from the start of the run to each milestone."""
    executed: dict[int, float] = field(default_factory=dict)
    """plan_id -> closest horizontal distance of the executed EE path to the laptop (m)."""
    exit_codes: dict[str, int] = field(default_factory=dict)
    pids: dict[str, int] = field(default_factory=dict)
    """Process id of each service (all have exited when the result is returned)."""
    confidence: list[dict[str, Any]] = field(default_factory=list)
    """Per push the reward learner interpreted: waypoint, samples, confidence per known feature, missing."""

    @property
    def final(self) -> dict[str, Any]:
        return self.states[-1] if self.states else {}

    def summary(self) -> str:
        lines = [f"Online FERL in session {self.session} ({self.timings.get('total', float('nan')):.0f} s):"]
        for c in self.confidence:
            conf = ", ".join(f"{k} {v:.3f}" for k, v in c["confidence"].items())
            lines.append(f"  push {c['id']} at waypoint {c['index']} ({c['samples']} samples at 100 Hz): confidence {conf}"
                         + (" -> no feature explains it" if c["missing"] else ""))
        for q in self.queries:
            if q["action"] == "teach":
                lines.append(f"  the robot asked for {q['n_traces']} traces of a new feature")
            elif q["action"] == "answered":
                lines.append(f"  {q.get('message', '')}")
        for pid, p in sorted(self.plans.items()):
            w = ", ".join(f"{n} {x:.2f}" for n, x in zip(p["features"], p["weights"]))
            d = p.get("distance", {}).get("laptop")
            t = p.get("task_plan_distance", {}).get("laptop")
            ex = self.executed.get(pid)
            lines.append(f"  plan {pid}: weights ({w}); closest to the laptop: plan {d:.3f} m"
                         + (f", executed {ex:.3f} m" if ex is not None else "")
                         + (f", from the task's start {t:.3f} m" if t is not None else ""))
        keys = ("services_up", "first_push", "query", "taught", "feature_added", "replanned", "done", "total")
        lines.append("  timings (s from the start): " + ", ".join(f"{k} {self.timings[k]:.1f}" for k in keys if k in self.timings))
        rrds = sorted(p.name for p in self.session_dir.glob("*.rrd"))
        lines.append(f"Recordings in {self.session_dir}/: session.mcap (every message), {', '.join(rrds) or '(Rerun off)'}; "
                     f"online_scenario.json, reward-learner/online.json, logs/")
        if rrds:
            lines.append(f"Open them with: rerun {self.session_dir}/*.rrd")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"session": self.session, "plans": {str(k): v for k, v in self.plans.items()}, "pushes": self.pushes,
                "queries": self.queries, "interactions": self.interactions, "models": self.models,
                "timings": self.timings, "executed": {str(k): v for k, v in self.executed.items()},
                "confidence": self.confidence,
                "exit_codes": self.exit_codes, "final": self.final}


def _say(text: str, status: str | None = None) -> None:
    print(f"ferl up --scenario online: {text}", file=sys.stderr, flush=True)


class Watch:
    """The latest message of a subscription plus every one of them, with a wait on a condition."""

    def __init__(self, check: Callable[[], None] | None = None) -> None:
        self.check = check
        """Called about twice a second while waiting (raises when a service has died)."""
        self._cond = threading.Condition()
        self.all: list[Message] = []

    def __call__(self, msg: Message, key: str) -> None:
        with self._cond:
            self.all.append(msg)
            self._cond.notify_all()

    def mark(self) -> int:
        """How many messages have arrived so far (for :meth:`wait`'s ``since``)."""
        with self._cond:
            return len(self.all)

    def wait(self, condition: Callable[[Message], bool], timeout: float, what: str, since: int | None = None) -> Message:
        """The first message from number ``since`` on (default: arriving from now on) that satisfies ``condition``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            seen = len(self.all) if since is None else since
            while True:
                for m in self.all[seen:]:
                    if condition(m):
                        return m
                seen = len(self.all)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ScenarioError(f"timed out after {timeout:.0f} s waiting for {what}")
                self._cond.wait(min(left, 0.5))
                if self.check is not None:
                    self.check()


def push_direction(ee: np.ndarray, laptop: np.ndarray) -> np.ndarray:
    """Unit horizontal vector from the laptop's centre to the hand (towards the base if right above it)."""
    d = np.asarray(ee, dtype=float)[:2] - np.asarray(laptop, dtype=float)[:2]
    n = float(np.linalg.norm(d))
    if n < 1e-3:
        d, n = -np.asarray(laptop, dtype=float)[:2], float(np.linalg.norm(laptop[:2])) or 1.0
    return np.array([d[0] / n, d[1] / n, 0.0])


class OnlinePerson:
    """The scripted person: pushes the arm away from the laptop and answers the robot's queries."""

    def __init__(self, bus: Bus, config: OnlineScenarioConfig, viz=None, log: Callable[..., None] = _say,
                 check: Callable[[], None] | None = None):
        from ..teacher.teleop import Teacher, TeleopConfig

        self.bus, self.config, self.p, self.say = bus, config, config.person, log
        self.ok = OnlineKeys(bus.keys)
        self.reward = Watch(check=check)
        self.queries = Watch(check=check)
        self.interactions = Watch()
        self.models = Watch(check=check)
        bus.subscribe(self.ok.state, "reward-state", self.reward)
        bus.subscribe(self.ok.query, "feature-query", self.queries)
        bus.subscribe(self.ok.interaction, "interaction", self.interactions)
        bus.subscribe(self.ok.models, "learned-feature", self.models)
        self.teacher = Teacher(bus, TeleopConfig(pace=self.p.pace), viz=viz)
        self.t0 = time.perf_counter()
        self.timings: dict[str, float] = {}
        self.pushes: list[dict[str, Any]] = []
        self._motions: list | None = None

    def mark(self, name: str) -> None:
        self.timings.setdefault(name, round(time.perf_counter() - self.t0, 3))

    def close(self) -> None:
        self.teacher.close()

    def _plan_state(self, after: int, timeout: float, since: int) -> Message:
        return self.reward.wait(lambda m: m.fields["phase"] in ("executing", "failed") and m.fields["plan_id"] > after,
                                timeout, f"plan {after + 1} to be executed", since=since)

    def _too_close(self, m: Message) -> bool:
        d = m.fields.get("info", {}).get("plan_distance", {}).get(self.p.feature)
        return d is not None and d < self.p.push_distance

    def push_when_close(self, plan_id: int, laptop: np.ndarray) -> dict[str, Any] | None:
        """Wait until the hand is within ``push_distance`` of the laptop during plan ``plan_id``; push."""
        timeout = self.config.duration * 2 + 30

        def close(m: Message) -> bool:
            ee = m.arrays["pos"][-1]
            return m.fields["cmd_kind"] == "trajectory" and float(np.linalg.norm(ee[:2] - laptop[:2])) < self.p.push_distance

        try:
            st = self.teacher.states.wait(close, timeout, "the hand to come close to the laptop")
        except Exception:
            return None
        ee = np.array(st.arrays["pos"][-1])
        force = self.p.force * push_direction(ee, laptop)
        self.teacher.send(Push(force=force, duration=self.p.push_duration, mode="yield"))
        rec = {"plan_id": plan_id, "sim_time": float(st.fields["sim_time"]), "force": force.tolist(), "ee": ee.tolist(),
               "distance": float(np.linalg.norm(ee[:2] - laptop[:2]))}
        self.pushes.append(rec)
        self.mark("first_push")
        self.say(f"pushed the hand away from the laptop ({self.p.force:.0f} N for {self.p.push_duration} s) at "
                 f"{rec['distance']:.3f} m from it, sim time {rec['sim_time']:.2f} s")
        return rec

    def answer(self, query: Message) -> None:
        """Teach the feature the robot asked for."""
        n = int(query.fields["n_traces"])
        self.mark("query")
        self.say(f"the robot asks: {query.fields.get('message')}")
        self.say(f"teaching {self.p.feature} 1/{n}")
        taught = [0]

        def on_trace(tt) -> None:
            taught[0] += 1
            i = taught[0]
            self.say(f"taught {self.p.feature} {i}/{n}: trace {tt.trace_id}, {tt.duration:.1f} s",
                     *([f"teaching {self.p.feature} {i + 1}/{n}"] if i < n else []))

        motions = (self._motions or [])[:n]
        if len(motions) < n:
            motions += self.teacher.motions(self.p.feature, n, self.config.seed)[len(motions):]
        self.teacher.teach(self.p.feature, n, self.config.seed, on_trace=on_trace, motions=motions)
        self.mark("taught")

    def prepare(self) -> None:
        """Think ahead: the teacher's motions for the traces the robot will likely ask for (in the background)."""
        self._motions = self.teacher.motions(self.p.feature, self.config.traces, self.config.seed)

    def play(self) -> None:
        """Start the robot and correct it until it is done or the pushes are used up."""
        cfg = self.config
        since = self.reward.mark()
        self.bus.put(self.ok.cmd, "reward-command", {"action": "start", "id": 1})
        m = self._plan_state(0, cfg.step_timeout, since)
        pushes = 0
        while True:
            if m.fields["phase"] == "failed":
                raise ScenarioError(f"the reward learner failed: {m.fields.get('message')}")
            plan_id = int(m.fields["plan_id"])
            if plan_id > 1:
                self.mark("replanned")
            st = self.teacher.states.wait(lambda s: True, 30, "a state from the sim")
            objects = np.array(st.arrays["objects"])
            labels = list(st.fields["object_labels"])
            laptop = objects[3 * labels.index(self.p.feature):][:3] if self.p.feature in labels else objects[3:]
            marks = (self.reward.mark(), self.queries.mark(), self.models.mark())
            if pushes < self.p.max_pushes and self._too_close(m) and self.push_when_close(plan_id, laptop) is not None:
                pushes += 1
                m = self.reward.wait(lambda r: (r.fields["phase"] in ("querying", "failed", "done")
                                                or (r.fields["phase"] == "executing" and r.fields["plan_id"] > plan_id)),
                                     cfg.step_timeout, "the robot's answer to the push", since=marks[0])
                if m.fields["phase"] == "querying":
                    q = self.queries.wait(lambda x: x.fields["action"] == "teach", 30, "the robot's query", since=marks[1])
                    self.answer(q)
                    self.models.wait(lambda x: True, cfg.step_timeout, "the learned feature", since=marks[2])
                    self.mark("feature_added")
                    m = self._plan_state(plan_id, cfg.step_timeout, marks[0])
                continue
            self.reward.wait(lambda r: r.fields["phase"] in ("done", "failed") and r.fields["plan_id"] >= plan_id,
                             cfg.duration * 3 + 60, f"plan {plan_id} to finish", since=marks[0])
            self.mark("done")
            return


def _result(session: str, session_dir: Path, person: OnlinePerson) -> ScenarioResult:
    states = [dict(m.fields) for m in person.reward.all]
    plans: dict[int, dict[str, Any]] = {}
    for m in person.reward.all:
        f = m.fields
        if f["phase"] == "executing" and f["plan_id"] not in plans:
            info = f.get("info", {})
            plans[int(f["plan_id"])] = {"features": list(f["features"]), "weights": list(f["weights"]),
                                        "distance": info.get("plan_distance", {}),
                                        "task_plan_distance": info.get("task_plan_distance", {}),
                                        "duration": float(m.arrays["times"][-1]) if "times" in m.arrays else None}
        # the whole task is replanned under a plan's weights after that plan started executing
        tp = f.get("task_plan_of")
        if tp is not None and int(tp) in plans and int(tp) == int(f["plan_id"]):
            plans[int(tp)]["task_plan_distance"] = f.get("info", {}).get("task_plan_distance", {})
    executed: dict[int, float] = {}
    confidence: list[dict[str, Any]] = []
    online = session_dir / "reward-learner" / "online.json"
    if online.is_file():
        for r in json.loads(online.read_text())["records"]:
            if r["event"] == "done" and "laptop" in r.get("executed_distance", {}):
                executed[int(r["plan_id"])] = float(r["executed_distance"]["laptop"])
            if r["event"] == "interaction" and "confidence" in r:
                confidence.append({k: r[k] for k in ("id", "index", "samples", "confidence", "missing", "confidence_seconds")})
    return ScenarioResult(
        session, session_dir, states, plans, person.pushes, [dict(m.fields) for m in person.queries.all],
        [dict(m.fields) for m in person.interactions.all if m.fields["phase"] == "end"],
        [{k: v for k, v in m.fields.items() if k != "info"} for m in person.models.all], dict(person.timings), executed,
        confidence=confidence)


def play_online_scenario(config: OnlineScenarioConfig, log: Callable[[str], None] = _say,
                         log_format: str = "text") -> ScenarioResult:
    """Run the scenario once (see the module docstring); raises ScenarioError when a step fails.

    ``log`` gets the human lines; the JSON event lines go to ``logs/teacher.jsonl`` (and to stderr
    with ``log_format="json"``)."""
    from ..common import viz as V
    from ..common.service import ServiceOptions
    from ..teacher.up import up_logger

    t_start = time.perf_counter()
    local = LocalSession.create("online", config.session, config.recordings)
    session, recordings, session_dir, logs, endpoint = local.name, local.recordings, local.dir, local.logs, local.endpoint
    log(f"session {session}: the robot knows coffee and table; the person cares about the {config.person.feature}; "
        f"zenoh on {endpoint}")
    bus = Bus(BusConfig(listen=(endpoint,), config_file=config.zenoh_config), session, "teacher",
              log=up_logger("teacher", session, logs / "teacher.jsonl", log_format))
    viz = V.init_rerun("teacher", session, config.rerun, recordings,  # split like every service's .rrd
                       **({"url": config.rerun_url} if config.rerun_url else {}), features=(config.person.feature,),
                       split_bytes=ServiceOptions.rerun_split_bytes)
    common = local.service_args(config.rerun, config.rerun_url, config.zenoh_config)
    group = ServiceGroup()

    def check() -> None:
        for p in group.processes:
            if not p.running:
                raise ScenarioError(f"{p.name} exited with code {p.popen.poll()}; see {p.stderr_path}")

    person = OnlinePerson(bus, config, viz=viz, log=log, check=check)
    person.t0 = t_start
    person.prepare()
    codes: dict[str, int] = {}
    error: BaseException | None = None
    try:
        log("starting recorder, sim, capture, feature-learner and reward-learner")
        procs = {
            "recorder": group.start("recorder", *common, "--rerun", "off", "--scenario", "online",
                                    stderr_path=logs / "recorder.stderr"),
            "sim": group.start("sim", *common, "--viewer", config.viewer, "--wait-for", "recorder",
                               stderr_path=logs / "sim.stderr"),
            "capture": group.start("capture", *common, "--no-auto", stderr_path=logs / "capture.stderr"),
            "feature-learner": group.start(
                "feature-learner", *common, "--n-traces", "0", "--epochs", str(config.epochs), "--space", config.space,
                "--seed", str(config.seed), "--field-points", str(config.field_points),
                "--test-states", str(config.test_states), stderr_path=logs / "feature-learner.stderr"),
            "reward-learner": group.start(
                "reward-learner", *common, "--wait-for", "sim", "--n-traces", str(config.traces),
                "--duration", str(config.duration), "--solver-iters", str(config.solver_iters),
                "--planner-iterations", str(config.planner_iterations), "--seed", str(config.seed),
                "--field-points", str(min(config.field_points, 4000)), "--query-timeout", str(config.step_timeout),
                stderr_path=logs / "reward-learner.stderr"),
        }
        wait_up(bus, procs, config.start_timeout)
        person.mark("services_up")
        log(f"recorder, sim, capture, feature-learner and reward-learner are up ({time.perf_counter() - t_start:.1f} s)")
        person.play()
    except BaseException as exc:  # noqa: BLE001 - re-raised after the services are stopped
        error = exc
    finally:
        person.close()
        codes.update(group.interrupt(30))
        group.close()
        viz.close()
        bus.close()
    person.timings["total"] = round(time.perf_counter() - t_start, 3)
    result = _result(session, session_dir, person)
    result.exit_codes = codes
    result.pids = {p.name: p.pid for p in group.processes}
    doc = {"config": config.to_dict(), "seed": config.seed, "result": result.to_dict(),
           "error": None if error is None else f"{type(error).__name__}: {error}"}
    (session_dir / "online_scenario.json").write_text(json.dumps(doc, indent=1, default=str))
    if error is not None:
        if isinstance(error, (ScenarioError, ServiceFailed)):
            raise ScenarioError(f"{error} (session {session_dir})") from None
        raise error
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        raise ScenarioError(f"services did not exit cleanly: {bad}; see {logs}")
    return result


def config_from_up_args(args: Any) -> OnlineScenarioConfig:
    """The scenario's configuration from ``ferl up``'s options (``--session --rerun --rerun-url
    --recordings --n-traces --epochs --seed --quick``; ``--feature`` is the person's feature)."""
    kw: dict[str, Any] = {"session": getattr(args, "session", "") or "", "rerun": getattr(args, "rerun", "save"),
                          "rerun_url": getattr(args, "rerun_url", None),
                          "recordings": Path(getattr(args, "recordings", "recordings")), "seed": int(getattr(args, "seed", 0)),
                          "zenoh_config": getattr(args, "zenoh_config", None)}
    if getattr(args, "traces", None):
        kw["traces"] = int(args.traces)
    if getattr(args, "epochs", None):
        kw["epochs"] = int(args.epochs)
    features = list(getattr(args, "feature", None) or [])
    if len(features) > 1:
        raise ValueError("--feature: the online scenario teaches one feature (the one the robot is missing)")
    if features:
        kw["person"] = PersonConfig(feature=features[0])
    return OnlineScenarioConfig.quick_config(**kw) if getattr(args, "quick", False) else OnlineScenarioConfig(**kw)


def run_online_scenario(config: OnlineScenarioConfig | None = None, *, log_format: str = "text", quiet: bool = False,
                        **kw: Any) -> int:
    """``ferl up --scenario online``: play the scenario, print its summary; returns the exit code."""
    from ..teacher.up import terminal

    config = config or OnlineScenarioConfig(**kw)
    try:
        with terminal("ferl up --scenario online", log_format, quiet) as say:
            result = play_online_scenario(config, say, log_format)
    except KeyboardInterrupt:
        _say("interrupted; the services were stopped")
        return 130
    except ScenarioError as exc:
        _say(f"error: {exc}")
        return 1
    print(result.summary())
    return 0
