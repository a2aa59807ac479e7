"""The reward-learner service's logic: Alg. 3 (:class:`ferl.reward.online.OnlineFERL`) driven by the bus.

One main thread handles everything in order (bus callbacks only queue): commands, the sim's
interactions, traces announced by capture, learned features. The state stream is only watched
(latest state, the executed EE path). The steps:

1. ``start``: plan from the task's start under the current weights, place the arm there
   (``reset``), execute the plan (``trajectory``, ``duration`` s for the whole task);
2. a push on that trajectory (an ``interaction`` ending, with its 100 Hz samples): confidence of
   every known feature from the first sample (Eq. 12);
3. confident: update the weights with the push's samples (Eq. 10-11), replan from where the arm
   is, execute the rest of the task;
4. not confident (max beta < epsilon): pause (``stop``), publish a query asking for
   ``n_traces`` traces of the feature the person meant; count the traces capture announces for
   a feature it does not know and, when they are in, ask the feature learner to train it; load the
   learned feature when it is published, append it with weight 0, answer the query, re-apply the
   stored push (which now updates the new feature), put the arm back where it was paused (App.
   C.2) and replan and execute from there.

Every change is published on ``ferl/<session>/reward/state`` (also a queryable), logged, written
to ``<session>/reward-learner/online.json`` and shown in Rerun (:mod:`viz_online`).
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ferl.errors import FerlError
from ferl.fileio import write_atomic
from ferl.planning import plan as plan_trajectories
from ferl.reward.online import InvalidCorrection, OnlineFERL, deform, jsonable, warm_waypoints
from ferl.sim.commands import Command, ExecuteTrajectory, JointTarget, Reset, Stop
from ferl.state import make_states
from ..common import codec
from ..common.codec import Message
from ..common.viz import format_values
from ..common.messages import encode_command
from ..common.service import ServiceContext
from . import viz_online as V
from .config import RewardLearnerConfig
from .keys import OnlineKeys
from ..sim.interaction import interaction as interaction_of

SERVICE = "reward-learner"
BETA_CAP = 1e12
"""Confidences are capped here on the wire (JSON has no infinity)."""


class RewardLearnerError(FerlError, RuntimeError):
    """The sim did not answer in time or refused a command."""


class _PushOver(Exception):
    """Raised inside a plan made during a push once the push has ended (the plan is dropped)."""


def ee_path(q: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """(T, 3) EE positions of a (T, 7) trajectory."""
    return make_states(np.asarray(q, dtype=np.float64), np.asarray(objects, dtype=np.float64))[:, 88:91]


def xy_distances(ee: np.ndarray, objects: np.ndarray, labels: tuple[str, ...]) -> dict[str, float]:
    """Smallest horizontal distance (m) of an EE path (n, 3) to each object centre."""
    o = np.asarray(objects, dtype=np.float64).reshape(2, 3)
    return {label: float(np.min(np.linalg.norm(np.asarray(ee)[:, :2] - o[i, :2], axis=1))) for i, label in enumerate(labels)}


def _beta(v: float) -> float:
    return float(v) if np.isfinite(v) and v < BETA_CAP else BETA_CAP


class NonNegative:
    """A learned feature floored at 0 (the value where the feature is absent), for planning with it.

    A learned feature is normalised by its network's min / max over the training states; elsewhere
    (most of the workspace, for a feature taught near the laptop) it goes below 0, down to about -1.
    A cost weight times such values rewards being anywhere far away, and since the planner weights
    feature costs by path length, it would make long detours to collect them. Flooring keeps the
    ordering where the feature is present and makes it 0 where it is not, as the ground truth is.
    """

    def __init__(self, feature: Any):
        self.feature = feature
        self.name = getattr(feature, "feature", "") or getattr(feature, "name", "")

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.feature.forward(states).clamp_min(0.0)

    __call__ = forward

    def predict(self, states: np.ndarray) -> np.ndarray:
        return np.maximum(self.feature.predict(states), 0.0)


class StateWatch:
    """The sim's latest state, waits on it, and the EE path recorded while a plan executes."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.latest: Message | None = None
        self.count = 0
        self.path: list[np.ndarray] = []
        self.recording = False

    def __call__(self, msg: Message, key: str) -> None:
        with self._cond:
            self.latest = msg
            self.count += 1
            if self.recording:
                self.path.append(np.array(msg.arrays["pos"][-1]))
            self._cond.notify_all()

    def wait(self, condition: Callable[[Message], bool], timeout: float, what: str) -> Message:
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                if self.latest is not None and self.count > seen:
                    seen = self.count
                    if condition(self.latest):
                        return self.latest
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RewardLearnerError(f"timed out after {timeout:.0f} s waiting for {what}")
                self._cond.wait(left)

    def record(self, on: bool) -> np.ndarray:
        """Start (clear) or stop recording the EE path; returns what was recorded."""
        with self._cond:
            out = np.array(self.path).reshape(-1, 3)
            if on:
                self.path = []
            self.recording = on
            return out

    def executed(self) -> np.ndarray:
        with self._cond:
            return np.array(self.path).reshape(-1, 3)


@dataclass
class Query:
    """An open question to the person: teach the feature that explains push ``interaction``."""

    id: int
    interaction: int
    known: tuple[str, ...]
    confidence: dict[str, float]
    q_pause: np.ndarray
    """Where the arm was paused (it is put back there before the replanned trajectory)."""
    index: int
    """Waypoint of the push on the plan (the rest of the task starts there)."""
    opened: float = field(default_factory=time.monotonic)
    traces: dict[str, list[str]] = field(default_factory=dict)
    """Traces of unknown features announced since the query, by feature."""
    train_asked: set[str] = field(default_factory=set)


class RewardLearner:
    """The service (see the module docstring)."""

    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.cfg: RewardLearnerConfig = ctx.config
        self.bus, self.keys, self.log = ctx.bus, ctx.bus.keys, ctx.log
        self.ok = OnlineKeys(self.keys)
        self.viz = ctx.viz
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.states = StateWatch()
        self.out_dir = ctx.session_dir / SERVICE
        self.driver: OnlineFERL | None = None
        self.phase = "idle"
        self.message = ""
        self.seq = 0
        self.plan_id = 0
        self.plan: np.ndarray | None = None
        self.times: np.ndarray | None = None
        self.traj_cmd = -1
        self.start_time: float | None = None
        self.task_plan: np.ndarray | None = None
        self.task_plan_of = 0
        """plan_id under whose weights ``task_plan`` (the whole task from its start) was planned; it
        is replanned after each replanned rest of the task has started executing."""
        self.deformed: np.ndarray | None = None
        self.confidence: dict[str, float] = {}
        self.missing = False
        self.interactions = 0
        self.queries = 0
        self.query: Query | None = None
        self._early: dict[int, tuple[Any, float]] = {}
        """Interaction id -> (Decision, seconds) estimated from the first sample, at the push's start."""
        self._progress: dict[int, Message] = {}
        """Interaction id -> its latest ``progress`` message (set on the bus's thread; older ones are skipped)."""
        self._ended: set[int] = set()
        """Interactions whose ``end`` has arrived (their progress messages still queued are skipped)."""
        self._planned_with: dict[int, int] = {}
        """Interaction id -> samples of the last update and replan made while it went on."""
        self._push_planned = False
        """The push being handled was planned during (the driver's last plan is from then)."""
        self._prefix: tuple[int, int, np.ndarray] | None = None
        """(interaction id, k, weights after Eq. 11 with its first k samples) from the last update during it."""
        self._from_prefix: tuple[int, np.ndarray] | None = None
        """(k, weights) the update of the push being finished starts from (its samples after k are pending)."""
        self._pushes_begun = 0
        """Pushes the sim has reported beginning (counted on the bus's thread: a plan for the viewer stops)."""
        self._take_over_seconds = 0.0
        """Planning seconds of the last plan that took over from a provisional one (sets the next lead)."""
        self.provisional = False
        """The executing plan is a push's provisional plan (the one under its updated weights takes over)."""
        self.takes_over_at: float | None = None
        """Sim time the executing plan reaches its first waypoint (later than ``start_time`` when it takes over)."""
        self.ahead_at: float | None = None
        """A plan that took over: the sim time at which the provisional plan was at its first waypoint."""
        self.records: list[dict[str, Any]] = []
        """One entry per step (plans, pushes, queries, updates): what online.json holds."""
        self._cmd_ids = iter(range(1_000_000 * (1 + os.getpid() % 2000), 1 << 52))
        self._last_path_log = 0.0
        self._state_payload: bytes | None = None
        self._state_pub = self.bus.publisher(self.ok.state, "reward-state")
        self._query_pub = self.bus.publisher(self.ok.query, "feature-query")

    # --- time and sending -------------------------------------------------------------------------
    @property
    def sim_time(self) -> float | None:
        m = self.states.latest
        return float(m.fields["sim_time"]) if m is not None else None

    def send(self, cmd: Command) -> int:
        cmd_id = next(self._cmd_ids)
        self.bus.put_encoded(self.keys.sim_cmd, "command", encode_command(cmd, cmd_id))
        return cmd_id

    def _applied(self, cmd_id: int, what: str, timeout: float = 20.0) -> Message:
        return self.states.wait(lambda m: int(m.fields["cmd_id"]) == cmd_id, timeout, what)

    # --- publishing -------------------------------------------------------------------------------
    def set_phase(self, phase: str, message: str = "") -> None:
        self.phase, self.message = phase, message
        self.publish()

    def publish(self) -> None:
        d = self.driver
        info: dict[str, Any] = {"task": self.cfg.task, "records": len(self.records), "provisional": self.provisional,
                                "takes_over_at": self.takes_over_at, "ahead_at": self.ahead_at}
        if d is not None and self.plan is not None:
            labels = tuple(self.states.latest.fields["object_labels"]) if self.states.latest is not None else ("human", "laptop")
            info["plan_distance"] = xy_distances(ee_path(self.plan, d.objects), d.objects, labels)
            if self.task_plan is not None:
                info["task_plan_distance"] = xy_distances(ee_path(self.task_plan, d.objects), d.objects, labels)
        fields = {
            "seq": self.seq, "phase": self.phase, "features": list(d.names) if d else list(self.cfg.names),
            "weights": [float(w) for w in (d.weights if d else self.cfg.weights)],
            "confidence": self.confidence or None, "missing": self.missing if self.confidence else None,
            "epsilon": float(self.cfg.online.epsilon), "plan_id": self.plan_id, "cmd_id": self.traj_cmd,
            "start_time": self.start_time, "interactions": self.interactions, "task_plan_of": self.task_plan_of,
            "query": self.query.id if self.query is not None else None, "message": self.message or None,
            "sim_time": self.sim_time, "wall_time": time.time(), "info": info,
        }
        arrays = {"plan": self.plan, "times": self.times, "deformed": self.deformed, "task_plan": self.task_plan}
        payload = codec.encode("reward-state", fields, arrays)
        self._state_payload = payload
        self._state_pub.put_bytes(payload)
        self.seq += 1
        self.ctx.info.update({"phase": self.phase, "features": fields["features"], "weights": fields["weights"],
                              "plan_id": self.plan_id, "interactions": self.interactions, "queries": self.queries})

    def record(self, event: str, flush: bool = True, **data: Any) -> None:
        """Append a step to the history and rewrite ``online.json`` (config + history, atomic); ``flush=False``
        (between a push's end and the new trajectory): the file is rewritten with the next record."""
        self.records.append({"event": event, "sim_time": self.sim_time, "wall_time": time.time(), **jsonable(data)})
        if not flush:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        doc = {"service": SERVICE, "session": self.ctx.options.session, "config": jsonable(self.cfg.to_dict()),
               "records": self.records}
        write_atomic(self.out_dir / "online.json", json.dumps(doc, indent=1, default=str).encode())

    # --- Alg. 3 -----------------------------------------------------------------------------------
    def _new_driver(self, objects: np.ndarray) -> OnlineFERL:
        feats = [(s.name, s.load() if s.path is None else NonNegative(s.load())) for s in self.cfg.features]
        return OnlineFERL(feats, np.asarray(self.cfg.weights, dtype=float), np.asarray(objects, dtype=float),
                          np.asarray(self.cfg.start), np.asarray(self.cfg.goal), self.cfg.online, self.cfg.planner)

    def start(self) -> None:
        """Plan the task from its start, place the arm there and execute the plan."""
        if not self.bus.wait_for("sim", 30.0):
            raise RewardLearnerError("no sim alive within 30 s")
        st = self.states.wait(lambda m: True, 20.0, "a state from the sim")
        objects = np.array(st.arrays["objects"], dtype=float)
        if self.driver is None:
            self.driver = self._new_driver(objects)
        else:
            self.driver.objects = objects
        self.query = None
        self.confidence, self.missing, self.deformed = {}, False, None
        self.set_phase("planning", "planning the task")
        t0 = time.perf_counter()
        q = self.driver.plan()
        self.task_plan = q.copy()
        self.task_plan_of = self.plan_id + 1  # the plan about to be executed
        self.log.info("planned", start="task", seconds=round(time.perf_counter() - t0, 3))
        self._applied(self.send(Reset(q=np.asarray(self.cfg.start))), "the sim to place the arm at the start")
        V.log_weights(self.viz, self.driver.names, self.driver.weights, sim_time=self.sim_time)
        self.execute(q, self.cfg.duration, plan_seconds=time.perf_counter() - t0)

    def execute(self, q: np.ndarray, duration: float, plan_seconds: float | None = None, delay: float = 0.0,
                provisional: bool = False, ahead_at: float | None = None) -> None:
        """Send plan ``q`` to the sim as a trajectory lasting ``duration`` s (longer if a joint would exceed
        ``max_joint_speed``), reaching its first waypoint ``delay`` s after the sim starts it (the arm moves
        there from its current target first: a plan taking over ahead on the one executing)."""
        steps = np.abs(np.diff(np.asarray(q), axis=0)).max() if len(q) > 1 else 0.0
        duration = max(float(duration), float(steps) * (len(q) - 1) / self.cfg.max_joint_speed)
        times = float(delay) + np.linspace(0.0, duration, len(q))
        self.states.record(True)
        cmd_id = self.send(ExecuteTrajectory(waypoints=q, times=times))
        msg = self._applied(cmd_id, "the sim to start the trajectory")
        self.plan_id += 1
        self.plan, self.times, self.traj_cmd = np.array(q), times, cmd_id
        self.start_time = float(msg.fields["sim_time"])
        self.provisional, self.takes_over_at, self.ahead_at = provisional, self.start_time + float(times[0]), ahead_at
        d = self.driver
        ee = ee_path(q, d.objects)
        labels = tuple(msg.fields["object_labels"])
        dist = xy_distances(ee, d.objects, labels)
        new = d.names[-1] if len(d.names) > len(self.cfg.features) else None
        values = None
        if new is not None:
            with torch.no_grad():
                values = d.features[-1][1].forward(torch.as_tensor(make_states(q, d.objects))).numpy()
        V.log_plan(self.viz, self.plan_id, ee, sim_time=self.start_time, values=values)
        if self.task_plan is not None:
            V.log_task_plan(self.viz, ee_path(self.task_plan, d.objects), sim_time=self.start_time)
        self.record("plan", flush=not provisional, plan_id=self.plan_id, cmd_id=cmd_id, duration=float(duration),
                    features=list(d.names), weights=d.weights, distance=dist, plan_seconds=plan_seconds, q=q,
                    provisional=provisional, delay=float(delay),
                    task_plan_distance=xy_distances(ee_path(self.task_plan, d.objects), d.objects, labels)
                    if self.task_plan is not None else None)
        self.log.info("executing", plan_id=self.plan_id, cmd_id=cmd_id, duration=round(float(duration), 3),
                      weights=[round(float(w), 4) for w in d.weights], distance={k: round(v, 4) for k, v in dist.items()})
        V.log_event(self.viz, f"plan {self.plan_id}: weights {format_values(dict(zip(d.names, d.weights)))}, "
                    f"closest to {', '.join(f'{k} {v:.3f} m' for k, v in dist.items())}", sim_time=self.start_time)
        self.set_phase("executing", f"executing plan {self.plan_id}")

    def on_interaction(self, msg: Message) -> None:
        it = interaction_of(msg)
        phase = msg.fields["phase"]
        ours = self.plan is not None and it.cmd_id == self.traj_cmd and self.phase in ("executing", "interacting")
        if phase == "start":
            if ours:
                self.set_phase("interacting", f"being pushed (interaction {it.id})")
                self._early_confidence(it)
            return
        self._progress.pop(it.id, None)
        if not ours:
            self.ctx.counters.inc("interactions.ignored")
            self.log.info("interaction-ignored", id=it.id, cmd_id=it.cmd_id, phase=self.phase, reason="not on the current plan")
            return
        self.interactions += 1
        self.ctx.counters.inc("interactions.handled")
        T = len(self.plan)
        V.log_push(self.viz, it.id, it.ee, it.force, sim_time=it.start_time)
        V.log_executed(self.viz, self.plan_id, self.states.executed(), sim_time=self.sim_time)
        # Hold the arm where the push left it (its last sample) while the push is interpreted and the
        # rest replanned: after a spring push the trajectory would otherwise run on meanwhile.
        # Not waited for: the sim applies commands in order, so the trajectory sent next replaces it.
        q_now = np.array(it.q[-1])
        self.send(JointTarget(q=q_now))
        if it.first_index < 0 or it.first_index >= T - 2:
            self.log.info("interaction-ignored", id=it.id, index=it.first_index, reason="no waypoint left to deform")
            self.record("interaction", id=it.id, index=it.first_index, samples=len(it.t), ignored="too late")
            self._resume(q_now, it.first_index)
            return
        self.set_phase("interpreting", f"interpreting push {it.id}")
        t0 = time.perf_counter()
        d = self.driver
        indices = np.clip(it.index, 0, T - 1)
        early = self._early.pop(it.id, None) if self._early else None
        prefix, self._prefix, self._from_prefix = self._prefix, None, None
        if early is not None:  # the confidence of the first sample, estimated while the push went on
            decision, seconds = early
            k = prefix[1] if prefix is not None and prefix[0] == it.id and not decision.missing else 0
            if 0 < k < len(it.t):  # Eq. 11 went through its first k samples during the push: the rest
                d.observe_correction(self.plan, indices[k:], it.tau[k:], estimate=False)
                self._from_prefix = (k, prefix[2])
            else:
                d.observe_correction(self.plan, indices, it.tau, estimate=False)
        else:
            decision = d.observe_correction(self.plan, indices, it.tau)
            seconds = time.perf_counter() - t0
        self.confidence = {n: _beta(b) for n, b in zip(decision.names, decision.confidence)}
        self.missing = bool(decision.missing)
        self.deformed = deform(self.plan, int(indices[0]), it.tau[0], self.cfg.online)
        V.log_confidence(self.viz, self.confidence, self.cfg.online.epsilon, sim_time=it.start_time)
        V.log_deformed(self.viz, it.id, ee_path(self.deformed, d.objects), sim_time=it.start_time)
        self.record("interaction", flush=False, id=it.id, index=int(indices[0]), samples=len(it.t), duration=it.duration,
                    peak_torque=it.peak_torque, mean_force=it.force.mean(0), confidence=self.confidence,
                    missing=self.missing, confidence_seconds=seconds, known=list(decision.names),
                    planned_during_push=self._planned_with.get(it.id, 0))
        self._push_planned = self._planned_with.pop(it.id, 0) > 0
        self.log.info("confidence", id=it.id, index=int(indices[0]), samples=len(it.t),
                      confidence={k: round(v, 4) for k, v in self.confidence.items()}, missing=self.missing,
                      seconds=round(seconds, 3))
        text = (f"push {it.id} at waypoint {int(indices[0])} ({len(it.t)} samples, {it.duration:.2f} s): confidence "
                + ", ".join(f"{k} {v:.3f}" for k, v in self.confidence.items()) + f" (epsilon {self.cfg.online.epsilon})")
        V.log_event(self.viz, text, sim_time=it.start_time)
        if self.missing:
            self.ask(it.id, q_now, int(indices[0]))
        else:
            self.finish(q_now, int(indices[0]), reset=False)

    def on_progress(self, iid: int) -> None:
        """A push the known features explain, still going on: update the weights with its samples so
        far (Eq. 10-11, from the weights before the push) and warm-replan the rest of the task from
        where the arm is (``replan_iterations``), not executed: the arm yields to the person. The
        plan is the warm start of the replan once the push is over; the weights go back to those
        before the push, which is then applied whole, as without this step."""
        msg = self._progress.get(iid)
        early = self._early.get(iid)
        if (msg is None or iid in self._ended or early is None or early[0].missing or self.phase != "interacting"
                or self.plan is None or self.driver is None):
            return
        it = interaction_of(msg)
        if it.cmd_id != self.traj_cmd or len(it.t) <= self._planned_with.get(iid, 1):
            return
        d = self.driver
        indices = np.clip(it.index, 0, len(self.plan) - 1)
        before = d.weights.copy()
        t0 = time.perf_counter()
        try:
            d.observe_correction(self.plan, indices, it.tau, estimate=False)
            w = d.apply_correction()
            self._prefix = (iid, len(it.t), w.copy())
            base = d.reward.cost if np.any(w) else (lambda states: states.new_zeros(states.shape[:-1]))

            def cost(states: torch.Tensor) -> torch.Tensor:
                if iid in self._ended:  # the push is over: its end goes first (this plan is dropped)
                    raise _PushOver
                return base(states)

            # as d.plan(start, warm=True, quick=True), with a cost that stops when the push ends
            start = np.array(it.q[-1], dtype=np.float64)
            init = warm_waypoints(d.trajectory, start, d.planner.n_waypoints)[None] if d.trajectory is not None else None
            cfg = replace(d.planner, iterations=d.config.replan_iterations, n_inits=1)
            d.trajectory = plan_trajectories(start, d.goal, cost, d.objects, cfg, init=init).q[0].copy()
        except _PushOver:
            self.log.info("push-plan-dropped", id=iid, samples=len(it.t), seconds=round(time.perf_counter() - t0, 3))
            return
        finally:
            d.weights = before
        self._planned_with[iid] = len(it.t)
        self.record("push-plan", flush=False, id=iid, samples=len(it.t), weights=w, seconds=time.perf_counter() - t0)

    def _early_confidence(self, it: Any) -> None:
        """Estimate the confidence (Eq. 12) from the push's first sample while the push goes on (App.
        C.2: the first recorded deviation is the one the confidence uses), so that its end only
        needs the update and the replan."""
        T = len(self.plan)
        if it.first_index < 0 or it.first_index >= T - 2:
            return
        t0 = time.perf_counter()
        try:
            decision = self.driver.observe_correction(self.plan, np.clip(it.index[:1], 0, T - 1), it.tau[:1])
        except InvalidCorrection as exc:
            self.log.info("early-confidence-skipped", id=it.id, reason=str(exc))
            return
        self._early = {it.id: (decision, time.perf_counter() - t0)}

    def _resume(self, q_from: np.ndarray, index: int) -> None:
        """After an unusable push: replan the rest of the task from where the arm is (weights unchanged)."""
        if index >= len(self.plan) - 1 or index < 0:
            self.set_phase("done", "the push came at the end of the task")
            return
        self._replan(q_from, index)

    def finish(self, q_from: np.ndarray, index: int, reset: bool) -> None:
        """Eq. 10-11 with the stored push, then replan from ``q_from`` (placing the arm there if ``reset``)."""
        d = self.driver
        self.set_phase("updating", "updating the weights")
        before = d.weights.copy()
        t0 = time.perf_counter()
        k, prefix = self._from_prefix or (0, None)
        self._from_prefix = None
        if prefix is not None and not reset:  # one Eq. 11 step per sample, in order: the first k were taken
            d.weights = prefix.copy()
        w = d.apply_correction()
        seconds = time.perf_counter() - t0
        update = next((h for h in reversed(d.history) if h.get("event") == "update"), {})
        self.record("update", flush=False, names=list(d.names), weights_before=before, weights=w, feature=update.get("feature"),
                    delta_phi=update.get("delta_phi"), seconds=seconds, samples_during_push=k)
        self.log.info("update", names=list(d.names), weights_before=[round(float(x), 4) for x in before],
                      weights=[round(float(x), 4) for x in w], feature=update.get("feature"))
        V.log_weights(self.viz, d.names, w, sim_time=self.sim_time)
        V.log_event(self.viz, f"weights {format_values(dict(zip(d.names, w)))} (updated {update.get('feature')})",
                    sim_time=self.sim_time)
        if reset:
            self._applied(self.send(Reset(q=q_from)), "the sim to put the arm back where it paused")
        self._replan(q_from, index, quick=not reset)

    def _replan(self, q_from: np.ndarray, index: int, quick: bool = False) -> None:
        """Replan the rest of the task from ``q_from``, warm-started from the plan being replaced, and
        execute it; then (for the viewer and the record, after the arm is moving again) the whole
        task under the new weights, warm-started from the last such plan.

        ``quick`` (right after a push the known features explained, while the person waits for the
        arm to go on): ``online.replan_iterations`` iterations from the warm start, which is the
        optimum under weights that one push changed a little."""
        d = self.driver
        T = len(self.plan)
        fraction = max(self.cfg.min_fraction, (T - 1 - index) / (T - 1))
        t0 = time.perf_counter()
        if quick and self.cfg.provisional and self._push_planned and d.trajectory is not None:
            # the last plan made during the push, from where the arm is, at once; then the plan under
            # the updated weights, taking over ahead on it
            q0 = warm_waypoints(d.trajectory, q_from, d.planner.n_waypoints)
            self.execute(q0, self.cfg.duration * fraction, plan_seconds=time.perf_counter() - t0, provisional=True)
            self._take_over(q0)
        else:
            self.set_phase("planning", "replanning")
            q = d.plan(start=q_from, warm=True, quick=quick)
            self.execute(q, self.cfg.duration * fraction, plan_seconds=time.perf_counter() - t0)
        self._push_planned = False
        cost = d.reward.cost if np.any(d.weights) else (lambda states: states.new_zeros(states.shape[:-1]))
        init = None
        if self.task_plan is not None:
            init = warm_waypoints(self.task_plan, d.start, d.planner.n_waypoints)[None]
        t1 = time.perf_counter()
        cfg = d.planner
        if quick:  # as quick as the replan (the whole task is for the viewer and the record)
            cfg = replace(cfg, iterations=d.config.replan_iterations, n_inits=1)
        pushes = self._pushes_begun
        base = cost

        def cost(states: torch.Tensor) -> torch.Tensor:
            if self._pushes_begun != pushes:  # a push began: it goes first (this plan is for the viewer)
                raise _PushOver
            return base(states)

        try:
            self.task_plan = plan_trajectories(d.start, d.goal, cost, d.objects, cfg, init=init).q[0].copy()
        except _PushOver:
            self.log.info("task-plan-dropped", plan_id=self.plan_id, reason="a push began")
            self.publish()
            return
        self.task_plan_of = self.plan_id
        labels = tuple(self.states.latest.fields["object_labels"]) if self.states.latest is not None else ("human", "laptop")
        self.record("task_plan", plan_id=self.plan_id, seconds=time.perf_counter() - t1,
                    task_plan_distance=xy_distances(ee_path(self.task_plan, d.objects), d.objects, labels))
        V.log_task_plan(self.viz, ee_path(self.task_plan, d.objects), sim_time=self.sim_time)
        self.publish()

    def _take_over(self, q0: np.ndarray) -> None:
        """Plan the rest of the task under the current weights (warm-started, ``replan_iterations``) from
        the point ``switch_lead`` s ahead on the executing provisional plan ``q0``, and send it to take
        over there; when planning took longer than the lead, again from further ahead (twice the
        planning time); near the provisional plan's end, it finishes the task."""
        d = self.driver
        times, begun, cmd = self.times.copy(), float(self.start_time), self.traj_cmd
        lead = max(float(self.cfg.switch_lead), 1.5 * self._take_over_seconds + 0.05)
        for attempt in range(3):
            at = self.sim_time - begun + lead
            if at >= times[-1] - lead:
                break
            q_at = np.array([np.interp(at, times, q0[:, k]) for k in range(q0.shape[1])])
            t1 = time.perf_counter()
            q = d.plan(start=q_at, warm=True, quick=True)
            seconds = time.perf_counter() - t1
            self._take_over_seconds = seconds
            m = self.states.latest
            if int(m.fields["cmd_id"]) != cmd or not m.fields["cmd_active"]:
                self.log.info("take-over-skipped", reason="the provisional plan is no longer executing")
                return
            now = float(m.fields["sim_time"]) - begun
            if now < at - 0.02:  # ahead of the arm, with room for the command's way to the sim
                self.execute(q, times[-1] - at, plan_seconds=seconds, delay=at - now, ahead_at=begun + at)
                return
            self.log.info("take-over-late", attempt=attempt + 1, lead=round(lead, 3), seconds=round(seconds, 3))
            lead = 2 * seconds + 0.05
        self.log.info("take-over-skipped", reason="near the end of the provisional plan")

    # --- the query --------------------------------------------------------------------------------
    def ask(self, interaction: int, q_pause: np.ndarray, index: int) -> None:
        """Pause (the arm is held at ``q_pause`` since the push) and ask the person to teach the feature the push was about."""
        self.queries += 1
        d = self.driver
        self.query = Query(self.queries, interaction, d.names, dict(self.confidence), np.array(q_pause), index)
        best = max(self.confidence.values()) if self.confidence else 0.0
        text = (f"I cannot explain your push with what I know ({', '.join(d.names)}: best confidence {best:.3f} < "
                f"{self.cfg.online.epsilon}). Please teach me the feature you meant: {self.cfg.n_traces} traces, "
                f"each from where it is high to where it is low.")
        self._put_query("teach", text)
        self.record("query", id=self.query.id, interaction=interaction, confidence=self.confidence,
                    n_traces=self.cfg.n_traces, q_pause=q_pause)
        self.log.info("query", id=self.query.id, interaction=interaction, n_traces=self.cfg.n_traces)
        V.log_query(self.viz, f"query {self.query.id}: {text}", sim_time=self.sim_time)
        self.set_phase("querying", text)

    def _put_query(self, action: str, message: str, feature: str | None = None) -> None:
        q = self.query
        self._query_pub.put({"id": q.id, "action": action, "interaction": q.interaction, "known": list(q.known),
                             "confidence": q.confidence, "epsilon": float(self.cfg.online.epsilon),
                             "n_traces": self.cfg.n_traces, "feature": feature, "message": message,
                             "sim_time": self.sim_time, "wall_time": time.time()})

    def on_trace(self, msg: Message) -> None:
        q, d = self.query, self.driver
        feature = str(msg.fields.get("feature") or "")
        if q is None or d is None or not feature or feature in d.names:
            return
        ids = q.traces.setdefault(feature, [])
        trace_id = str(msg.fields["id"])
        if trace_id in ids:
            return
        ids.append(trace_id)
        self.log.info("query-trace", query=q.id, feature=feature, id=trace_id, n=len(ids), needed=self.cfg.n_traces)
        self.set_phase("querying", f"query {q.id}: {len(ids)} of {self.cfg.n_traces} {feature} traces")
        if self.cfg.train_on_query and len(ids) >= self.cfg.n_traces and feature not in q.train_asked:
            q.train_asked.add(feature)
            self.bus.put(self.keys.feature_cmd(feature), "feature-command",
                         {"action": "train", "id": q.id, "trace_ids": list(ids)})
            self.log.info("train-asked", query=q.id, feature=feature, traces=len(ids))
            V.log_query(self.viz, f"query {q.id}: {len(ids)} {feature} traces in; asked the feature learner to train",
                        sim_time=self.sim_time, level="INFO")

    def on_model(self, msg: Message) -> None:
        q, d = self.query, self.driver
        name = str(msg.fields["name"])
        if q is None or d is None or name in d.names:
            self.ctx.counters.inc("models.ignored")
            self.log.info("model-ignored", feature=name, version=msg.fields.get("version"),
                          reason="no open query" if q is None else "already known")
            return
        from ferl.features.learned import LearnedFeature

        path = self.out_dir / "features" / f"{name}-v{int(msg.fields['version'])}.safetensors"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(np.asarray(msg.arrays["model"], dtype=np.uint8).tobytes())
        feature = NonNegative(LearnedFeature.load(path))
        d.add_feature(name, feature)
        waited = time.monotonic() - q.opened
        self.record("feature", name=name, version=msg.fields["version"], n_traces=msg.fields["n_traces"],
                    mse_norm=msg.fields.get("mse_norm"), subspace=msg.fields["subspace"], path=str(path),
                    query=q.id, query_seconds=waited, train_seconds=msg.fields.get("train_seconds"))
        self.log.info("feature-added", feature=name, version=msg.fields["version"], query=q.id,
                      mse_norm=msg.fields.get("mse_norm"), waited=round(waited, 2))
        text = (f"query {q.id} answered: learned {name!r} from {msg.fields['n_traces']} traces"
                + (f" (MSE_norm {msg.fields['mse_norm']:.3f})" if msg.fields.get("mse_norm") is not None else "")
                + f"; added with weight 0 after {waited:.1f} s")
        self._put_query("answered", text, feature=name)
        V.log_query(self.viz, text, sim_time=self.sim_time, level="INFO")
        V.send_blueprint(self.viz, [n for n in d.names if n not in self.cfg.names])
        if self.cfg.field_points and self.viz is not None:
            from ferl.world.sampling import sample_realistic_configs

            states = make_states(sample_realistic_configs(self.cfg.field_points, 1), d.objects)
            V.log_feature_field(self.viz, name, states[:, 88:91], feature.predict(states), sim_time=self.sim_time)
        self.query = None
        self.finish(q.q_pause, q.index, reset=True)

    def check_query_timeout(self) -> None:
        q = self.query
        if q is None or time.monotonic() - q.opened < self.cfg.query_timeout:
            return
        self.log.warning("query-timeout", query=q.id, seconds=self.cfg.query_timeout)
        self._put_query("cancelled", f"query {q.id}: no feature within {self.cfg.query_timeout:.0f} s; "
                        "the push updates the known features")
        self.record("query-cancelled", id=q.id)
        self.query = None
        self.finish(q.q_pause, q.index, reset=True)

    # --- the loop ---------------------------------------------------------------------------------
    def on_command(self, msg: Message) -> None:
        action = msg.fields["action"]
        self.log.info("reward-command", action=action, id=msg.fields.get("id"))
        if action == "start":
            if self.phase in ("idle", "done", "failed"):
                self.start()
            else:
                self.log.warning("start-ignored", phase=self.phase)
        elif action == "stop":
            self.send(Stop())
            self.states.record(False)
            self.query = None
            self.set_phase("idle", "stopped")
        elif action == "reset":
            self.driver = None
            self.query = None
            self.plan = self.times = self.task_plan = self.deformed = None
            self.task_plan_of = 0
            self.confidence, self.missing = {}, False
            self.set_phase("idle", "reset to the initial features and weights")

    def tick(self) -> None:
        """Between messages: the end of a plan's execution, the executed path, the query's deadline."""
        m = self.states.latest
        if self.phase in ("executing", "interacting") and m is not None:
            now = time.monotonic()
            if now - self._last_path_log > 0.25:
                self._last_path_log = now
                V.log_executed(self.viz, self.plan_id, self.states.executed(), sim_time=float(m.fields["sim_time"]))
            if (self.phase == "executing" and int(m.fields["cmd_id"]) == self.traj_cmd and not m.fields["cmd_active"]
                    and float(m.fields["sim_time"]) >= self.start_time + float(self.times[-1]) - 1e-6):
                path = self.states.record(False)
                V.log_executed(self.viz, self.plan_id, path, sim_time=float(m.fields["sim_time"]))
                d = self.driver
                dist = xy_distances(path, d.objects, tuple(m.fields["object_labels"])) if len(path) else {}
                self.record("done", plan_id=self.plan_id, executed_distance=dist, final_q=m.arrays["q"])
                self.log.info("done", plan_id=self.plan_id, executed_distance={k: round(v, 4) for k, v in dist.items()})
                V.log_event(self.viz, f"plan {self.plan_id} executed; closest "
                            + ", ".join(f"{k} {v:.3f} m" for k, v in dist.items()), sim_time=float(m.fields["sim_time"]))
                self.set_phase("done", f"plan {self.plan_id} executed")
                if self.cfg.repeat:
                    self.start()
        self.check_query_timeout()

    def handle(self, item: tuple[str, Any]) -> None:
        kind, msg = item
        try:
            if kind == "cmd":
                self.on_command(msg)
            elif kind == "interaction":
                self.on_interaction(msg)
            elif kind == "progress":
                self.on_progress(msg)
            elif kind == "trace":
                self.on_trace(msg)
            elif kind == "model":
                self.on_model(msg)
        except (RewardLearnerError, InvalidCorrection, ValueError) as exc:
            self.bus.error(kind, exc)
            self.set_phase("failed", f"{kind}: {exc}")
        except Exception as exc:  # any other failure of one message: counted, logged, survived
            self.bus.error(kind, exc)

    def _on_interaction_msg(self, msg: Message, key: str) -> None:
        if msg.fields["phase"] == "end":
            self._ended.add(int(msg.fields["id"]))
        elif msg.fields["phase"] == "start":
            self._pushes_begun += 1
        self.inbox.put(("interaction", msg))

    def _on_progress_msg(self, msg: Message, key: str) -> None:
        iid = int(msg.fields["id"])
        self._progress[iid] = msg
        self.inbox.put(("progress", iid))

    def run(self) -> int:
        torch.set_num_threads(1)
        k, ok = self.keys, self.ok
        self.bus.subscribe(k.sim_state, "state", self.states)
        self.bus.subscribe(ok.cmd, "reward-command", lambda msg, key: self.inbox.put(("cmd", msg)))
        self.bus.subscribe(ok.interaction, "interaction", self._on_interaction_msg)
        if self.cfg.plan_during_push:
            self.bus.subscribe(ok.progress, "interaction", self._on_progress_msg)
        self.bus.subscribe(k.traces_pattern, "trace", lambda msg, key: self.inbox.put(("trace", msg)))
        self.bus.subscribe(ok.models, "learned-feature", lambda msg, key: self.inbox.put(("model", msg)))
        self.bus.serve(ok.state, lambda key, params: [self._state_payload] if self._state_payload else [])
        V.send_blueprint(self.viz)
        self.publish()
        self.ctx.ready()
        if self.cfg.autostart:
            self.inbox.put(("cmd", codec.decode(codec.encode("reward-command", {"action": "start"}))))
        while not self.ctx.stop.is_set():
            try:
                item = self.inbox.get(timeout=0.05)
            except queue.Empty:
                item = None
            if item is not None:
                self.handle(item)
            try:
                self.tick()
            except (RewardLearnerError, ValueError) as exc:
                self.log.error("tick-error", error=f"{type(exc).__name__}: {exc}")
                self.set_phase("failed", str(exc))
            except Exception as exc:
                self.bus.error("tick", exc)
        self.states.record(False)
        return 0
