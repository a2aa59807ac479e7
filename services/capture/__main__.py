"""``ferl serve capture``: segments the state stream into feature traces and stores them durably.

Subscribes to ``ferl/<session>/sim/state`` and ``ferl/<session>/capture/cmd`` (record / stop /
discard / configure / delete, in arrival order with the states). Traces are cut explicitly between record
and stop, or automatically from rest to rest (``--no-auto`` turns that off), trimmed and resampled
(:mod:`ferl.capture`), written with ``ferl.io.format.save_trace`` (fsync + atomic rename) to
``<recordings>/<session>/traces/<id>.npz`` and only then announced on
``ferl/<session>/capture/trace/<id>`` and acknowledged on ``.../capture/ack``. The queryable
``ferl/<session>/capture/traces`` replies with every stored trace (``?feature=NAME``, ``?id=ID``)
or a ``trace-index`` (``?index``), so late joiners catch up, also across restarts. ``delete`` withdraws
a stored trace: its file moves to ``<session>/deleted/traces/``, it is no longer served, and the ack
``deleted`` names it. Sequence-number
gaps are counted, logged durably to ``logs/capture.jsonl`` and kept in each trace's provenance;
one sim stream is followed at a time (:mod:`.stream`).

Nothing a sender or a file does stops it: every command and state is handled on its own (an
exception is counted as ``errors.<kind>``, logged and survived; a trace that cannot be stored is
acknowledged ``rejected``), names are checked before any file is written, and at start-up a stored
file that cannot be served is moved to ``<session>/quarantine/traces/`` (counted as ``quarantined``).
"""

from __future__ import annotations

import argparse
import os
import queue
import re
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ferl.capture import SPACES, CaptureConfig, CaptureError, Segment, Segmenter, make_trace
from ferl.features.traces import FeatureTrace
from ferl.io.format import BadFile, load_trace, save_trace
from ..common import codec, messages
from ..common.codec import Message
from ..common.keys import MAX_NAME, MAX_TRACE_ID, BadName, check_name
from ..common.options import ConfigError, add_options, from_args, option
from ..common.service import ServiceContext, run_service
from .stream import ACCEPT, OTHER, StreamTracker

_ID = re.compile(r"^(\d{4,})-")


CAPTURE_OPTIONS = {"n_states": option(), "space": option(choices=SPACES), "rest_speed": option(),
                   "move_speed": option(), "rest_time": option(), "min_path": option()}
"""The fields of :class:`CaptureConfig` that are options (``--n-states``, ``--space``, ...)."""


@dataclass(frozen=True)
class CaptureServiceConfig:
    """Options of the capture service (and those of :class:`CaptureConfig` in ``CAPTURE_OPTIONS``)."""

    capture: CaptureConfig = field(default_factory=CaptureConfig, metadata=option(cli=False))
    feature: str = ""
    """Feature of automatic traces until a record/configure names one."""
    auto: bool = field(default=True, metadata=option("only explicit record/stop traces", flag="--no-auto"))
    """Cut traces automatically from rest to rest (besides explicit record/stop)."""

    def __post_init__(self) -> None:
        if self.feature:
            check_name("feature", self.feature)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, CaptureServiceConfig)
    add_options(p, CaptureConfig, only=CAPTURE_OPTIONS, meta=CAPTURE_OPTIONS)


def configure(args: argparse.Namespace) -> CaptureServiceConfig:
    cap = from_args(CaptureConfig, args, only=CAPTURE_OPTIONS, meta=CAPTURE_OPTIONS)
    if not 2 <= cap.n_states <= messages.MAX_TRACE_STATES:
        raise ConfigError(f"expected 2-{messages.MAX_TRACE_STATES}, got {cap.n_states}", field="--n-states")
    return from_args(CaptureServiceConfig, args, capture=cap)


class TraceStore:
    """The session's stored traces: durable files + the encoded announcement of each (thread-safe)."""

    def __init__(self, session_dir: Path, log: Any):
        self.session_dir = session_dir
        self.dir = session_dir / "traces"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.quarantine = session_dir / "quarantine" / "traces"
        self.log = log
        self._lock = threading.Lock()
        self._messages: dict[str, bytes] = {}
        self._index: dict[str, dict[str, Any]] = {}
        self._next = 1
        self.bad_files = 0
        self.removed_tmp = 0
        for p in sorted(self.dir.glob(".*.tmp")):  # a write interrupted by SIGKILL
            p.unlink(missing_ok=True)
            self.removed_tmp += 1
        for p in sorted(self.dir.iterdir()):
            if p.name.startswith(".") or p.is_dir():
                continue
            m = _ID.match(p.stem)
            if m and p.suffix == ".npz":
                self._next = max(self._next, int(m.group(1)) + 1)
            try:
                if p.suffix != ".npz":
                    raise BadFile(f"{p}: not a trace file (*.npz)")
                check_name("trace id", p.stem, MAX_TRACE_ID)
                tr = load_trace(p)
                self._add(p.stem, tr, tr.provenance.get("stored_at"))
            except Exception as exc:  # whatever is wrong with one file, the others are served
                self._quarantine(p, exc)

    def _quarantine(self, path: Path, exc: Exception) -> None:
        self.bad_files += 1
        self.quarantine.mkdir(parents=True, exist_ok=True)
        dest = self.quarantine / path.name
        n = 1
        while dest.exists():
            dest = self.quarantine / f"{path.name}.{n}"
            n += 1
        try:
            os.replace(path, dest)
        except OSError as move_error:
            dest = path
            self.log.warning("quarantine-failed", path=str(path), error=str(move_error))
        self.log.event("quarantined", "warning", durable=True, path=str(path), moved_to=str(dest),
                       error=f"{type(exc).__name__}: {str(exc)[:300]}")

    def _add(self, trace_id: str, trace: FeatureTrace, stored_at: float | None) -> bytes:
        rel = f"traces/{trace_id}.npz"
        prov = {k: v for k, v in trace.provenance.items() if k != "file"}
        tr = FeatureTrace(states=trace.states, v0=trace.v0, vn=trace.vn, feature=trace.feature, name=trace.name,
                          timestamps=trace.timestamps, provenance=prov)
        payload = messages.encode_trace(tr, trace_id, rel, stored_at=stored_at)
        with self._lock:
            self._messages[trace_id] = payload
            self._index[trace_id] = {"id": trace_id, "feature": tr.feature, "source": prov.get("source", "file"),
                                     "n": len(tr), "path": rel, "v0": tr.v0, "vn": tr.vn,
                                     "stored_at": stored_at if stored_at is not None else 0.0}
        return payload

    def new_id(self, feature: str) -> str:
        with self._lock:
            n = self._next
            self._next += 1
        return f"{n:04d}-{feature or 'trace'}"

    def store(self, trace_id: str, trace: FeatureTrace) -> tuple[bytes, Path]:
        """Write durably, then return the announcement payload (call this BEFORE announcing)."""
        path = self.dir / f"{trace_id}.npz"
        stored_at = time.time()
        trace = FeatureTrace(states=trace.states, v0=trace.v0, vn=trace.vn, feature=trace.feature, name=trace_id,
                             timestamps=trace.timestamps, provenance=dict(trace.provenance, stored_at=stored_at))
        save_trace(path, trace)
        return self._add(trace_id, trace, stored_at), path

    def delete(self, trace_id: str) -> Path:
        """Withdraw a stored trace: its file moves (atomically) to ``<session>/deleted/traces/``, kept
        for the record but no longer served, announced or loaded at start-up; returns where it went."""
        check_name("trace", trace_id, MAX_TRACE_ID)
        with self._lock:
            if trace_id not in self._index:
                raise KeyError(trace_id)
            deleted = self.session_dir / "deleted" / "traces"
            deleted.mkdir(parents=True, exist_ok=True)
            dest = deleted / f"{trace_id}.npz"
            n = 1
            while dest.exists():
                dest = deleted / f"{trace_id}.{n}.npz"
                n += 1
            os.replace(self.dir / f"{trace_id}.npz", dest)
            del self._index[trace_id], self._messages[trace_id]
        return dest

    def __len__(self) -> int:
        with self._lock:
            return len(self._index)

    def reply(self, params: dict[str, str]) -> Iterable[bytes]:
        """Replies of the capture/traces queryable for the query ``params``."""
        with self._lock:
            ids = sorted(self._index)
            if "id" in params:
                ids = [i for i in ids if i == params["id"]]
            if "feature" in params:
                ids = [i for i in ids if self._index[i]["feature"] == params["feature"]]
            if "index" in params:
                return [codec.encode("trace-index", {"traces": [self._index[i] for i in ids]})]
            return [self._messages[i] for i in ids]


class Latency:
    """Publish -> receive latency of state messages (a window of the last 100,000)."""

    def __init__(self) -> None:
        self.values: deque = deque(maxlen=100_000)
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        with self._lock:
            self.values.append(seconds)

    def summary(self) -> dict[str, Any]:
        with self._lock:
            v = np.array(self.values)
        if v.size == 0:
            return {"n": 0}
        return {"n": int(v.size), "median_ms": float(np.median(v) * 1e3), "p99_ms": float(np.percentile(v, 99) * 1e3),
                "max_ms": float(v.max() * 1e3)}


class CaptureService:
    """Capture on the bus, one method per concern: state and command inputs (queued in arrival
    order), segmentation, storing and announcing a trace, acknowledgements, status (all on the main
    thread; the subscription callbacks only queue)."""

    def __init__(self, ctx: ServiceContext):
        self.ctx, self.cfg = ctx, ctx.config
        self.bus, self.keys, self.log = ctx.bus, ctx.bus.keys, ctx.log
        self.store = TraceStore(ctx.session_dir, self.log)
        ctx.counters.set("quarantined", self.store.bad_files)
        ctx.counters.set("removed_tmp", self.store.removed_tmp)
        self.seg = Segmenter(self.cfg.capture, auto=self.cfg.auto, feature=self.cfg.feature)
        self.gaps = StreamTracker()
        self.latency = Latency()
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.ack_pub = self.bus.publisher(self.keys.capture_ack, "trace-ack")
        self.last_info = 0.0

    # --- inputs (zenoh threads: queue only) -------------------------------------------------------
    def on_state(self, msg: Message, key: str) -> None:
        self.latency.add(time.time() - float(msg.fields["wall_time"]))
        self.inbox.put(("state", msg))

    def on_command(self, msg: Message, key: str) -> None:
        self.inbox.put(("cmd", msg))

    # --- outputs ----------------------------------------------------------------------------------
    def ack(self, event: str, trace_id: str = "", cmd_id: int = -1, **extra: Any) -> None:
        self.ack_pub.put({"event": event, "id": trace_id, "cmd_id": cmd_id, "by": self.ctx.service,
                          "instance": self.bus.instance, **{k: v for k, v in extra.items() if v is not None}})

    def finish(self, segment: Segment, cmd_id: int = -1) -> None:
        """Make the trace of ``segment``, store it durably, then announce and acknowledge it."""
        ctx, log = self.ctx, self.log
        trace_id = self.store.new_id(segment.feature)
        try:
            key = self.keys.trace(trace_id)  # a valid name before anything is written
            trace = make_trace(segment, self.cfg.capture, trace_id, {"session": ctx.options.session,
                                                                     "sim": self.gaps.source, "boot": self.gaps.boot})
            payload, path = self.store.store(trace_id, trace)  # durable first ...
        except (CaptureError, BadName, codec.CodecError, OSError) as exc:
            ctx.counters.inc("traces.rejected")
            log.warning("trace-rejected", source=segment.source, samples=len(segment),
                        reason=f"{type(exc).__name__}: {exc}")
            self.ack("rejected", "", cmd_id, reason=f"{type(exc).__name__}: {str(exc)[:300]}",
                     feature=segment.feature if len(segment.feature) <= MAX_NAME else None)
            return
        log.event("trace-stored", durable=True, id=trace_id, feature=trace.feature, source=segment.source,
                  n=len(trace), path=str(path), gaps=len(segment.gaps))
        self.bus.put_encoded(key, "trace", payload)  # ... then announced
        ctx.counters.inc("traces.stored")
        self.ack("stored", trace_id, cmd_id, feature=trace.feature, path=f"traces/{trace_id}.npz")
        if ctx.viz is not None:
            ctx.viz.log_trace(trace_id, trace.states, feature=trace.feature or "unknown",
                              sim_time=float(trace.timestamps[-1]) if trace.timestamps is not None else None)

    # --- handling (main thread) -------------------------------------------------------------------
    def handle_command(self, msg: Message) -> None:
        f, seg = msg.fields, self.seg
        action, cmd_id = f["action"], int(f.get("id", -1))
        try:
            if f.get("feature") is not None:
                check_name("feature", f["feature"])
            if action == "record":
                seg.record(f.get("feature"), f.get("v0"), f.get("vn"))
                self.ack("recording", "", cmd_id, feature=seg.recording_feature)
            elif action == "stop":
                self.finish(seg.stop(f.get("v0"), f.get("vn")), cmd_id)
            elif action == "discard":
                n = seg.discard()
                self.ack("discarded", "", cmd_id, reason=f"{n} samples dropped")
            elif action == "delete":
                self.delete(f["trace"], cmd_id)
            elif action == "configure":
                if "feature" in f:
                    seg.feature = f["feature"]
                if "auto" in f:
                    seg.auto = bool(f["auto"])
                self.ack("configured", "", cmd_id, feature=seg.feature)
            self.log.info("capture-command", action=action, id=cmd_id)
        except (CaptureError, BadName) as exc:
            self.bus.reject(self.keys.capture_cmd, exc, reason="invalid-command")
            self.ack("rejected", "", cmd_id, reason=str(exc))

    def delete(self, trace_id: str, cmd_id: int) -> None:
        """Withdraw a stored trace (a person's "delete" in ``ferl teach``); unknown ids are rejected."""
        try:
            dest = self.store.delete(trace_id)
        except KeyError:
            raise CaptureError(f"trace: no stored trace {trace_id!r} in this session") from None
        self.ctx.counters.inc("traces.deleted")
        self.log.event("trace-deleted", durable=True, id=trace_id, moved_to=str(dest))
        self.ack("deleted", trace_id, cmd_id, path=dest.relative_to(self.ctx.session_dir).as_posix())

    def handle_state(self, msg: Message) -> None:
        """Follow one sim stream (gaps counted and noted), segment its states."""
        f, gaps, log = msg.fields, self.gaps, self.log
        verdict, gap = gaps.push(int(f["seq"]), str(f["instance"]), str(f.get("boot", "")), float(f["sim_time"]),
                                 time.monotonic())
        if verdict != ACCEPT or gap is not None:
            for name, n in gaps.counts.items():
                if n:
                    self.ctx.counters.set(name, n)
        if gap is not None:
            log.event("gap", "warning", durable=True, **gap.to_dict(), sim=f["instance"], boot=f.get("boot"))
            self.seg.note_gap(gap)
        if verdict == OTHER and gaps.counts["other_sim"] <= 1:
            log.event("other-sim", "warning", durable=True, sim=f["instance"], boot=f.get("boot"),
                      following=gaps.source, error="a second sim publishes in this session; its states are ignored")
        if verdict != ACCEPT:
            return
        for segment in self.seg.push(messages.sample(msg)):
            self.finish(segment)

    def handle(self, item: tuple[str, Message]) -> None:
        kind, msg = item
        try:
            if kind == "state":
                self.handle_state(msg)
            else:
                self.handle_command(msg)
        except Exception as exc:  # one message must never stop capture (a full disk included)
            self.bus.error(kind, exc)

    def drain(self) -> None:
        """Handle what arrived before the stop."""
        while True:
            try:
                self.handle(self.inbox.get_nowait())
            except queue.Empty:
                return

    # --- status -----------------------------------------------------------------------------------
    def update_info(self) -> None:
        now = time.monotonic()
        if now - self.last_info <= 0.5:
            return
        seg, gaps = self.seg, self.gaps
        self.ctx.info.update({"traces": len(self.store), "recording": seg.recording, "tracking": seg.tracking,
                              "auto": seg.auto, "feature": seg.feature, "last_seq": gaps.last_seq,
                              "stream": {"sim": gaps.source, "boot": gaps.boot},
                              "latency": self.latency.summary(), "ignored": seg.ignored})
        self.last_info = now

    # --- loop -------------------------------------------------------------------------------------
    def run(self) -> int:
        ctx, keys, store = self.ctx, self.keys, self.store
        # one subscription for both, so a button press never overtakes states still queued (and replays
        # of a recording, which send them faster than real time, give the same traces)
        self.bus.subscribe_in_order(f"{keys.prefix}/*/*", {keys.sim_state: ("state", self.on_state),
                                                             keys.capture_cmd: ("capture-command", self.on_command)})
        self.bus.serve(keys.capture_traces, lambda key, params: store.reply(params))
        ctx.info.update({"traces": len(store), "dir": str(store.dir)})
        self.log.info("store", traces=len(store), dir=str(store.dir))
        ctx.ready()
        while not ctx.stop.is_set():
            try:
                self.handle(self.inbox.get(timeout=0.1))
            except queue.Empty:
                pass
            self.update_info()
        self.drain()
        if self.seg.recording:
            self.log.warning("recording-abandoned", samples=self.seg.recording_samples)
        ctx.info.update({"traces": len(store), "last_seq": self.gaps.last_seq, "latency": self.latency.summary(),
                         "config": asdict(self.cfg.capture)})
        return 0


def main(argv: list[str] | None = None) -> int:
    return run_service("capture", argv, description="segment the state stream into durably stored feature traces",
                       add_arguments=add_arguments, configure=configure,
                       body=lambda ctx: CaptureService(ctx).run())


if __name__ == "__main__":
    sys.exit(main())
