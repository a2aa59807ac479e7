"""The teaching session as the page sees it, kept from the bus, and the page's requests sent to the bus.

:class:`Teaching` subscribes to the sim's state, capture's acks and traces, the learners' progress and
models and (online) the reward learner's state and queries, and keeps one JSON-able snapshot of what
matters to a person teaching (:meth:`Teaching.snapshot`): where the arm is, which feature and labels
are chosen, whether a trace is being recorded and its EE path so far, the stored traces, training
progress, the learned models, the robot's open query. The page draws only this snapshot (the state is
server-driven); every change bumps :attr:`Teaching.version` and calls ``on_change``.

:meth:`Teaching.handle` turns one checked request (:mod:`.requests`) into bus messages, all through
the services' own commands (never files): sim commands (``ee_velocity`` jogs, ``trajectory`` moves
from the IK of :mod:`ferl.teach.ik`, ``push``), capture commands (record / stop / discard / delete),
feature-learner commands (train on the stored traces) and the reward learner's ``start``. Publishers
are reliable with ``CongestionControl.BLOCK`` (the bus's default for everything but the state stream).
"""

from __future__ import annotations

import itertools
import tempfile
import threading
import time
from collections import deque
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ferl.sim.commands import EEVelocity, ExecuteTrajectory, Push
from ferl.state import EE_POSITION
from ferl.teach.ik import solve_ik
from ..common import messages
from ..common.bus import Bus
from ..common.codec import Message
from ..reward_learner.keys import OnlineKeys
from .requests import BadRequest

JOG_SPEED = 0.10
"""EE speed of a full jog (m/s); ``fine``: 30 % of it."""
JOG_TURN = 0.6
"""EE turn rate of a full rotational jog (rad/s)."""
JOG_DURATION = 0.2
"""Seconds one jog request moves for: the page repeats it every 0.1 s while a key is held."""
MOVE_SPEED = 0.15
"""EE speed of a drag or slider move (m/s, at least 0.5 s a move)."""
UNDO_GAP = 0.6
"""A jog after this many seconds without one starts a new move (a new undo step)."""
UNDO_DEPTH = 50
LIVE_RATE = 20.0
"""EE points per simulated second drawn for the trace being recorded."""
FIELD_POINTS = 1500
"""EE positions of the field the page draws (the learner's own field in Rerun has 10,000)."""
EVENTS = 12
"""Lines of the page's event log."""


@lru_cache(maxsize=2)
def field_configs(n: int = FIELD_POINTS, seed: int = 0) -> np.ndarray:
    """(n, 7) realistic configurations whose EE positions carry the drawn field."""
    from ferl.world.sampling import sample_realistic_configs

    return sample_realistic_configs(n, seed)


def _unit(values: np.ndarray) -> list[float]:
    """Values scaled to [0, 1] (rounded for the page), a constant field as 0.5."""
    v = np.asarray(values, dtype=float).reshape(-1)
    lo, hi = float(v.min()), float(v.max())
    u = (v - lo) / (hi - lo) if hi - lo > 1e-12 else np.full_like(v, 0.5)
    return np.round(u, 3).tolist()


def field_of(feature: str, objects: np.ndarray, model_bytes: bytes | None) -> dict[str, Any]:
    """The learned field (from a model file's bytes) and the ground truth, where one exists, on
    :data:`FIELD_POINTS` EE positions; values scaled to [0, 1] each."""
    from ferl.features.learned import LearnedFeature
    from ferl.state import EE_POSITION, make_states
    from ..feature_learner.learner import known_feature

    states = make_states(field_configs(), np.asarray(objects, dtype=float))
    out: dict[str, Any] = {"feature": feature, "points": np.round(states[:, EE_POSITION], 3).tolist(),
                           "learned": None, "truth": None}
    truth_name = known_feature(feature)
    if truth_name is not None:
        from ferl.features.ground_truth import ground_truth

        out["truth"] = _unit(ground_truth(truth_name, states))
    if model_bytes is not None:
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / f"{feature}.safetensors"
            path.write_bytes(model_bytes)
            model = LearnedFeature.load(path)
        out["learned"] = _unit(model.predict(states))
    return out


class Teaching:
    """The teaching session on the bus (see the module docstring). Thread-safe: bus callbacks and
    requests may come from any thread."""

    def __init__(self, bus: Bus, *, features: tuple[str, ...] = ("laptop", "table"), online: bool = False,
                 on_change: Callable[[], None] | None = None, log: Any = None):
        self.bus, self.keys, self.online = bus, bus.keys, online
        self.ok = OnlineKeys(bus.keys)
        self.log = log
        self.on_change = on_change or (lambda: None)
        self._lock = threading.RLock()
        self._ids = itertools.count(1)
        self.version = 0
        self.features = list(features)
        self.feature = features[0] if features else "laptop"
        self.v0, self.vn = 1.0, 0.0
        self.arm: dict[str, Any] | None = None
        self.q: np.ndarray | None = None
        self.rot: np.ndarray | None = None
        self.objects = np.zeros(6)
        self.recording = False
        self.live: list[list[float]] = []
        self._live_t = -np.inf
        self.traces: dict[str, dict[str, Any]] = {}
        self.progress: dict[str, dict[str, Any]] = {}
        self.models: dict[str, dict[str, Any]] = {}
        self._model_bytes: dict[str, bytes] = {}
        self.fields: dict[str, dict[str, Any]] = {}
        self.field_version: dict[str, int] = {}
        self.deleted_since_train: set[str] = set()
        self.reward: dict[str, Any] | None = None
        self.query: dict[str, Any] | None = None
        self.events: deque = deque(maxlen=EVENTS)
        self.undo_stack: deque = deque(maxlen=UNDO_DEPTH)
        self._last_jog = -np.inf
        self.sim_cmd = bus.publisher(self.keys.sim_cmd, "command")
        self.capture_cmd = bus.publisher(self.keys.capture_cmd, "capture-command")
        self.subs = [
            bus.subscribe(self.keys.sim_state, "state", self._on_state),
            bus.subscribe(self.keys.capture_ack, "trace-ack", self._on_ack),
            bus.subscribe(self.keys.traces_pattern, "trace", self._on_trace),
            bus.subscribe(f"{self.keys.prefix}/feature/*/progress", "training-progress", self._on_progress),
            bus.subscribe(self.ok.models, "learned-feature", self._on_model),
        ]
        if online:
            self.subs += [bus.subscribe(self.ok.state, "reward-state", self._on_reward),
                          bus.subscribe(self.ok.query, "feature-query", self._on_query)]

    # --- bookkeeping ------------------------------------------------------------------------------
    def _changed(self) -> None:
        self.version += 1
        self.on_change()

    def event(self, text: str, level: str = "info") -> None:
        with self._lock:
            self.events.append({"t": round(time.time(), 3), "level": level, "text": text})
            self._changed()

    def catch_up(self, timeout: float = 10.0) -> None:
        """Fetch what capture stored before this bridge joined (traces) and the reward learner's state."""
        for m in self.bus.query(self.keys.capture_traces, "trace", timeout=timeout) if self.bus.wait_for("capture", timeout) else []:
            self._on_trace(m, "")
        if self.online:
            for m in self.bus.query(self.ok.state, "reward-state", timeout=timeout):
                self._on_reward(m, "")

    # --- bus inputs (zenoh threads) ---------------------------------------------------------------
    def _on_state(self, msg: Message, key: str) -> None:
        f, a = msg.fields, msg.arrays
        ee = np.asarray(a["pos"][-1], dtype=float)
        with self._lock:
            self.q = np.array(a["q"], dtype=float)
            self.rot = np.array(a["rot"][-1], dtype=float)
            self.objects = np.array(a["objects"], dtype=float)
            self.arm = {"q": np.round(self.q, 4).tolist(), "ee": np.round(ee, 4).tolist(),
                        "links": np.round(np.asarray(a["pos"], dtype=float), 3).tolist(),
                        "sim_time": round(float(f["sim_time"]), 3), "cmd_kind": f["cmd_kind"],
                        "cmd_active": bool(f["cmd_active"]),
                        "objects": {lab: np.round(self.objects[3 * i:3 * i + 3], 3).tolist()
                                    for i, lab in enumerate(f["object_labels"][:2])}}
            if self.recording and float(f["sim_time"]) - self._live_t >= 1.0 / LIVE_RATE:
                self.live.append(np.round(ee, 4).tolist())
                self._live_t = float(f["sim_time"])
            self.version += 1  # no on_change: the page's loop picks up the arm at its own rate

    def _on_ack(self, msg: Message, key: str) -> None:
        f = msg.fields
        ev = f["event"]
        with self._lock:
            if ev == "recording":
                self.recording, self.live, self._live_t = True, [], -np.inf
                self.event(f"recording a trace of {f.get('feature', self.feature)}")
            elif ev == "stored":
                self.recording = False
                self.event(f"stored trace {f['id']} ({f.get('feature')})")
            elif ev == "discarded":
                self.recording, self.live = False, []
                self.event(f"discarded the trace being recorded ({f.get('reason', '')})")
            elif ev == "deleted":
                gone = self.traces.pop(f["id"], None)
                if gone is not None:
                    self.deleted_since_train.add(gone["feature"])
                self.event(f"deleted trace {f['id']}")
            elif ev == "rejected":
                # a refused stop ends the recording too (capture drops it); only a second record leaves it running
                self.recording = self.recording and "already running" in f.get("reason", "")
                self.event(f"capture refused: {f.get('reason', '')}", "error")
            elif ev == "configured":
                self._changed()

    def _on_trace(self, msg: Message, key: str) -> None:
        f = msg.fields
        ee = np.asarray(msg.arrays["states"], dtype=float)[:, EE_POSITION]
        with self._lock:
            self.traces[f["id"]] = {"id": f["id"], "feature": f["feature"], "v0": f["v0"], "vn": f["vn"], "n": f["n"],
                                    "source": f["source"], "ee": np.round(ee, 4).tolist()}
            if f["source"] == "explicit":
                self.live = []
            self._changed()

    def _on_progress(self, msg: Message, key: str) -> None:
        f = dict(msg.fields)
        with self._lock:
            self.progress[f["name"]] = {k: f.get(k) for k in ("phase", "epoch", "epochs", "loss", "n_traces", "message")}
            if f["phase"] == "failed":
                self.event(f"training {f['name']} failed: {f.get('message', '')}", "error")
            self._changed()

    def _on_model(self, msg: Message, key: str) -> None:
        f = msg.fields
        name = f["name"]
        with self._lock:
            self.models[name] = {k: f.get(k) for k in ("version", "n_traces", "mse_norm", "subspace", "trace_ids")}
            self._model_bytes[name] = bytes(np.asarray(msg.arrays["model"], dtype=np.uint8).tobytes())
            objects = self.objects.copy()
            mse = f.get("mse_norm")
            self.event(f"learned {name} v{f['version']} from {f['n_traces']} traces"
                       + (f": MSE_norm {mse:.3f} (0 perfect, 1 untrained)" if mse is not None else ""))
        threading.Thread(target=self._compute_field, args=(name, objects), name=f"field-{name}", daemon=True).start()

    def _compute_field(self, name: str, objects: np.ndarray) -> None:
        try:
            with self._lock:
                model = self._model_bytes.get(name)
            fld = field_of(name, objects, model)
        except Exception as exc:  # a model the bridge cannot read: said on the page, the bridge goes on
            self.event(f"cannot draw the field of {name}: {type(exc).__name__}: {exc}", "error")
            return
        with self._lock:
            self.fields[name] = fld
            self.field_version[name] = self.field_version.get(name, 0) + 1
            self._changed()

    def _on_reward(self, msg: Message, key: str) -> None:
        f = msg.fields
        with self._lock:
            self.reward = {"phase": f["phase"], "features": list(f.get("features", [])),
                           "weights": [round(float(w), 3) for w in f.get("weights", [])],
                           "plan_id": f.get("plan_id"), "message": f.get("message")}
            if f["phase"] != "querying" and self.query is not None and self.query.get("action") == "teach" \
                    and f["phase"] in ("executing", "done", "failed"):
                self.query = dict(self.query, open=False)
            self._changed()

    def _on_query(self, msg: Message, key: str) -> None:
        f = dict(msg.fields)
        with self._lock:
            self.query = {"action": f["action"], "message": f.get("message", ""), "n_traces": f.get("n_traces"),
                          "confidence": f.get("confidence", {}), "feature": f.get("feature"),
                          "open": f["action"] == "teach"}
            if f["action"] == "teach":
                self.event(f"the robot asks: {f.get('message', '')}", "query")
            else:
                self.event(f"query {f['action']}" + (f": {f['feature']}" if f.get("feature") else ""))

    # --- the page's view --------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            mine = [t for t in self.traces.values() if t["feature"] == self.feature]
            return {
                "version": self.version, "online": self.online, "features": sorted(set(self.features) | {t["feature"] for t in self.traces.values()} | set(self.models)),
                "feature": self.feature, "v0": self.v0, "vn": self.vn, "arm": self.arm, "recording": self.recording,
                "live": list(self.live), "traces": sorted(self.traces.values(), key=lambda t: t["id"]),
                "count": len(mine), "progress": dict(self.progress), "models": dict(self.models),
                "field_version": dict(self.field_version), "reward": self.reward, "query": self.query,
                "events": list(self.events), "undo": len(self.undo_stack),
            }

    def field(self, feature: str) -> dict[str, Any]:
        """The drawn field of ``feature``: the learned one once trained, else the ground truth alone
        (the familiarisation view), or no values when neither exists."""
        with self._lock:
            if feature in self.fields:
                return dict(self.fields[feature], version=self.field_version[feature])
            objects = self.objects.copy()
        return dict(field_of(feature, objects, None), version=0)

    # --- requests ---------------------------------------------------------------------------------
    def handle(self, action: str, f: dict[str, Any]) -> dict[str, Any]:
        """Carry out one checked request; returns what the page is told (``{"ok": True, ...}``)."""
        return getattr(self, f"do_{action}")(**f) or {"ok": True}

    def _send(self, cmd) -> int:
        cmd_id = next(self._ids)
        self.sim_cmd.put_bytes(messages.encode_command(cmd, cmd_id))
        return cmd_id

    def _capture(self, action: str, **fields: Any) -> int:
        cmd_id = next(self._ids)
        self.capture_cmd.put({"action": action, "id": cmd_id, **fields})
        return cmd_id

    def _need_arm(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if self.q is None:
                raise BadRequest("no state from the sim yet: is the sim running?", field="arm")
            return self.q.copy(), self.rot.copy()

    def _remember(self, q: np.ndarray) -> None:
        with self._lock:
            self.undo_stack.append(q.copy())

    def _move(self, q: np.ndarray, q_to: np.ndarray) -> int:
        from ferl.robot.fk import fk_single

        dist = float(np.linalg.norm(fk_single(q_to)[1][-1] - fk_single(q)[1][-1]))
        dt = max(0.5, dist / MOVE_SPEED, float(np.max(np.abs(q_to - q))) / 0.8)
        return self._send(ExecuteTrajectory(waypoints=q_to[None], times=np.array([dt])))

    def do_jog(self, v: list[float] | None = None, w: list[float] | None = None, fine: bool = False) -> dict[str, Any]:
        q, _ = self._need_arm()
        now = time.monotonic()
        if now - self._last_jog > UNDO_GAP:
            self._remember(q)
        self._last_jog = now
        scale = 0.3 if fine else 1.0
        cmd = EEVelocity(v=np.array(v or [0, 0, 0]) * JOG_SPEED * scale,
                         w=None if w is None else np.array(w) * JOG_TURN * scale, duration=JOG_DURATION)
        return {"ok": True, "cmd_id": self._send(cmd)}

    def do_joint(self, index: int, value: float) -> dict[str, Any]:
        q, _ = self._need_arm()
        self._remember(q)
        q_to = q.copy()
        q_to[index] = value
        return {"ok": True, "cmd_id": self._move(q, q_to)}

    def do_move_to(self, x: float, y: float, z: float) -> dict[str, Any]:
        q, rot = self._need_arm()
        res = solve_ik(np.array([x, y, z]), rot, q)
        if res.pos_error > 0.01:
            res = solve_ik(np.array([x, y, z]), None, q)  # keep the position, give up the orientation
        if res.pos_error > 0.02:
            raise BadRequest(f"cannot reach ({x:.2f}, {y:.2f}, {z:.2f}): {res.pos_error * 100:.0f} cm off", field="x")
        self._remember(q)
        return {"ok": True, "cmd_id": self._move(q, res.q)}

    def do_undo(self) -> dict[str, Any]:
        q, _ = self._need_arm()
        with self._lock:
            if not self.undo_stack:
                raise BadRequest("nothing to undo", field="action")
            q_to = self.undo_stack.pop()
            self._changed()
        return {"ok": True, "cmd_id": self._move(q, q_to)}

    def do_feature(self, name: str) -> None:
        with self._lock:
            if self.recording:
                raise BadRequest("stop or discard the trace being recorded first", field="name")
            self.feature = name
            if name not in self.features:
                self.features.append(name)
            self._changed()
        self._capture("configure", feature=name)

    def do_labels(self, v0: float | None = None, vn: float | None = None) -> None:
        with self._lock:
            self.v0 = self.v0 if v0 is None else v0
            self.vn = self.vn if vn is None else vn
            self._changed()

    def do_record(self) -> dict[str, Any]:
        with self._lock:
            if self.recording:
                raise BadRequest("already recording", field="action")
            self.live, self._live_t = [], -np.inf
            feature, v0, vn = self.feature, self.v0, self.vn
        return {"ok": True, "cmd_id": self._capture("record", feature=feature, v0=v0, vn=vn)}

    def do_stop(self) -> dict[str, Any]:
        with self._lock:
            if not self.recording:
                raise BadRequest("not recording", field="action")
            v0, vn = self.v0, self.vn
        return {"ok": True, "cmd_id": self._capture("stop", v0=v0, vn=vn)}

    def do_discard(self) -> dict[str, Any]:
        return {"ok": True, "cmd_id": self._capture("discard")}

    def do_delete(self, trace: str) -> dict[str, Any]:
        with self._lock:
            if trace not in self.traces:
                raise BadRequest(f"no stored trace {trace!r}", field="trace")
        return {"ok": True, "cmd_id": self._capture("delete", trace=trace)}

    def do_train(self, feature: str | None = None) -> dict[str, Any]:
        with self._lock:
            feature = feature or self.feature
            ids = sorted(t["id"] for t in self.traces.values() if t["feature"] == feature)
            if not ids:
                raise BadRequest(f"no stored traces of {feature!r} to train on", field="feature")
            forget = feature in self.deleted_since_train
            self.deleted_since_train.discard(feature)
        key = self.keys.feature_cmd(feature)
        if forget:  # the learner still holds the deleted traces: it forgets them and fetches the stored ones
            self.bus.put(key, "feature-command", {"action": "reset", "id": next(self._ids)})
        self.bus.put(key, "feature-command", {"action": "train", "id": next(self._ids), "trace_ids": ids})
        self.event(f"training {feature} on {len(ids)} traces")
        return {"ok": True, "traces": ids}

    def do_start_task(self) -> dict[str, Any]:
        if not self.online:
            raise BadRequest("only in the online scenario (ferl teach --scenario online)", field="action")
        self.bus.put(self.ok.cmd, "reward-command", {"action": "start", "id": next(self._ids)})
        self.event("asked the robot to start its task")
        return {"ok": True}

    def do_push(self, direction: list[float], force: float = 15.0) -> dict[str, Any]:
        self._need_arm()
        d = np.array([direction[0], direction[1], 0.0])
        n = float(np.linalg.norm(d))
        if n < 1e-6:
            raise BadRequest("expected a non-zero horizontal direction", field="direction")
        cmd_id = self._send(Push(force=d / n * force, duration=0.5, mode="yield"))
        self.event(f"pushed the hand with {force:.0f} N towards ({d[0] / n:+.2f}, {d[1] / n:+.2f})")
        return {"ok": True, "cmd_id": cmd_id}

    def close(self) -> None:
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.sim_cmd.undeclare()
        self.capture_cmd.undeclare()
