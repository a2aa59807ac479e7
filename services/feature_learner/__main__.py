"""``ferl serve feature-learner``: learns features from the traces capture announces (Alg. 1).

Collects the traces of each feature (``--feature``, repeatable; none: every feature) from
``ferl/<session>/capture/trace/*`` and acknowledges each on ``.../feature/<name>/ack``. Whenever
capture becomes alive (also when it was there first) the learner queries capture's stored traces
(``.../capture/traces?feature=NAME``), so a learner that starts late catches up; traces are
deduplicated by id. It trains when asked (``.../feature/<name>/cmd`` with ``action: train``; when the
command names ``trace_ids``, once all of them are in, fetching them from capture if needed) or
automatically when ``--n-traces`` new traces of a feature have arrived, stores the model at
``<recordings>/<session>/features/<name>.safetensors`` (durably) and only then publishes it on
``.../feature/<name>/model``; each epoch's loss goes to ``.../feature/<name>/progress`` and to
Rerun, with the learned feature field (about 10,000 reachable EE positions coloured by the learned
value) beside the ground truth when the feature has one, and MSE_norm on the paper's test set.

At start-up it removes the temporary files of a write that a SIGKILL interrupted, moves a model
file it cannot read to ``<session>/quarantine/features/`` (counted as ``quarantined``) and goes on
from the stored models' versions, so a version number never names two models. Every input is
handled on its own: an exception is counted (``errors.<kind>``), logged and survived. While it
trains, its status ``info.busy`` says what and since when. Limits: :mod:`.learner`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import queue
import sys
import time
from typing import Any

import numpy as np
import zenoh

from ferl.features.learned import BadModel, LearnedFeature
from ferl.jsonable import jsonable
from ..common.codec import Message
from ..common.keys import BadName, check_name
from ..common.options import add_options, from_args
from ..common.messages import trace as trace_of
from ..common.service import ServiceContext, run_service
from .learner import LearnerConfig, TraceBook, TrainingCancelled, train

SERVICE = "feature-learner"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, LearnerConfig)


def configure(args: argparse.Namespace) -> LearnerConfig:
    return from_args(LearnerConfig, args)


class FeatureLearnerService:
    """The service's state and handlers (all run on the main thread, fed by a queue)."""

    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.config: LearnerConfig = ctx.config
        self.bus, self.keys, self.log = ctx.bus, ctx.bus.keys, ctx.log
        self.book = TraceBook(self.config)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.features_dir = ctx.session_dir / "features"
        self._pubs: dict[tuple[str, str], Any] = {}
        self.waiting: dict[str, set[str]] = {}
        """feature -> ids of the traces a train command named that have not arrived yet: zenoh runs each
        subscription on its own thread, so a command can overtake the last trace it is about."""
        self.recover()

    def recover(self) -> None:
        """Clean up after a crash and resume the stored models' versions (see the module docstring)."""
        d = self.features_dir
        if not d.is_dir():
            return
        removed = quarantined = 0
        for p in sorted(d.glob(".*.tmp")):
            p.unlink(missing_ok=True)
            removed += 1
        for p in sorted(d.glob("*.safetensors")):
            try:
                check_name("feature", p.stem)
                model = LearnedFeature.load(p)
            except (BadName, BadModel, ValueError, OSError) as exc:
                quarantined += 1
                q = self.ctx.session_dir / "quarantine" / "features"
                q.mkdir(parents=True, exist_ok=True)
                os.replace(p, q / f"{p.name}.{int(time.time() * 1000)}")
                self.log.event("quarantined", "warning", durable=True, path=str(p), error=str(exc)[:300])
                continue
            version = model.provenance.get("version")
            b = self.book.book(p.stem) if self.book.wants(p.stem) else None
            if b is not None:
                b.version = int(version) if isinstance(version, int) and version > 0 else 1
                b.path = p
        self.ctx.counters.set("removed_tmp", removed)
        self.ctx.counters.set("quarantined", quarantined)
        if removed or quarantined:
            self.log.warning("recovered", removed_tmp=removed, quarantined=quarantined)

    # --- publishing ------------------------------------------------------------------------------
    def _pub(self, feature: str, what: str):
        if (feature, what) not in self._pubs:
            key, schema = {
                "model": (self.keys.feature_model(feature), "learned-feature"),
                "progress": (self.keys.feature_progress(feature), "training-progress"),
                "ack": (self.keys.feature_ack(feature), "trace-ack"),
            }[what]
            self._pubs[(feature, what)] = self.bus.publisher(key, schema)
        return self._pubs[(feature, what)]

    def progress(self, feature: str, phase: str, **fields: Any) -> None:
        b = self.book.book(feature)
        needed = max(self.config.n_traces - b.new_traces, 0) if self.config.n_traces else 0
        self._pub(feature, "progress").put({"name": feature, "phase": phase, "n_traces": len(b.traces),
                                            "needed": needed, **fields})

    # --- inputs ----------------------------------------------------------------------------------
    def on_trace(self, msg: Message) -> None:
        try:
            tr = trace_of(msg)
        except ValueError as exc:
            self.bus.reject(self.keys.traces_pattern, exc, reason="invalid-trace")
            return
        trace_id = str(msg.fields["id"])
        if tr.feature and self.book.wants(tr.feature):
            try:
                check_name("trace feature", tr.feature)
            except BadName as exc:
                self.bus.reject(self.keys.traces_pattern, exc, reason="invalid-trace")
                return
        try:
            added = self.book.add(trace_id, tr)
        except ValueError as exc:
            self.bus.reject(self.keys.traces_pattern, exc, reason="feature-full")
            return
        if not added:
            self.ctx.counters.inc("traces.ignored")
            return
        self.ctx.counters.inc("traces.collected")
        self._pub(tr.feature, "ack").put({"event": "received", "id": trace_id, "by": SERVICE,
                                          "instance": self.bus.instance, "feature": tr.feature})
        self.log.info("trace", id=trace_id, feature=tr.feature, n=len(tr), collected=len(self.book.book(tr.feature).traces))
        self.progress(tr.feature, "collecting")

    def catch_up(self) -> None:
        """Fetch every stored trace of the wanted features from capture's queryable."""
        base = self.keys.capture_traces
        selectors = [f"{base}?feature={f}" for f in self.config.features] or [base]
        before = self.ctx.counters.get("traces.collected")
        for sel in selectors:
            for msg in self.bus.query(sel, "trace", timeout=self.config.catch_up_timeout):
                self.on_trace(msg)
        got = int(self.ctx.counters.get("traces.collected") - before)
        self.log.info("catch-up", new=got, selectors=selectors)

    def on_command(self, feature: str, msg: Message) -> None:
        f = msg.fields
        action = f["action"]
        self.log.info("feature-command", feature=feature, action=action, id=f.get("id", -1))
        if not self.book.wants(feature):
            self.bus.reject(self.keys.feature_cmd(feature), ValueError(f"not learning {feature!r}"), reason="invalid-command")
            return
        if action == "train":
            missing = set(f.get("trace_ids", [])) - set(self.book.book(feature).traces)
            if missing:  # wait for them; fetch what capture already stored
                self.waiting[feature] = missing
                self.log.info("train-waits", feature=feature, missing=sorted(missing)[:20], n=len(missing))
                self.catch_up()
                self.train_when_complete()
            else:
                self.train(feature)
        elif action == "reset":
            self.book.reset(feature)
            self.waiting.pop(feature, None)
            self.progress(feature, "collecting", message="reset")
        elif action == "configure":
            try:
                opts = dict(f.get("options", {}))
                if "n_traces" in f:
                    opts["n_traces"] = f["n_traces"]
                allowed = {"n_traces", "epochs", "space", "seed"}
                unknown = sorted(set(opts) - allowed)
                if unknown:
                    raise ValueError(f"options: unknown {unknown}; allowed {sorted(allowed)}")
                self.config = dataclasses.replace(self.config, **opts)
                self.book.config = self.config
            except (ValueError, TypeError) as exc:
                self.bus.reject(self.keys.feature_cmd(feature), exc, reason="invalid-command")
                self.progress(feature, "failed", message=f"configure: {exc}")

    # --- training --------------------------------------------------------------------------------
    def train_when_complete(self) -> None:
        """Run the trainings whose named traces have all arrived."""
        for feature, missing in list(self.waiting.items()):
            missing -= set(self.book.book(feature).traces)
            if not missing:
                del self.waiting[feature]
                self.train(feature)

    def train(self, feature: str) -> None:
        b = self.book.book(feature)
        if not b.traces:
            self.progress(feature, "failed", message="no traces to train on")
            self.log.warning("train-without-traces", feature=feature)
            return
        t0 = time.perf_counter()
        epochs = self.config.epochs
        viz = self.ctx.viz
        self.ctx.info["busy"] = {"training": feature, "epochs": epochs, "since": time.time()}
        try:
            self._train(feature, b, t0, epochs, viz)
        finally:
            self.ctx.info.pop("busy", None)

    def _train(self, feature: str, b: Any, t0: float, epochs: int, viz: Any) -> None:
        self.progress(feature, "training", epoch=0, epochs=epochs, elapsed=0.0)
        self.log.info("training", feature=feature, traces=len(b.traces), epochs=epochs, space=self.config.space)

        def on_epoch(info: dict) -> None:
            if self.ctx.stop.is_set():
                raise TrainingCancelled(feature)
            if info.get("phase") != "train":
                return
            loss = info.get("loss")
            b.train_iter += 1
            self.ctx.info["busy"] = dict(self.ctx.info.get("busy", {}), epoch=int(info["epoch"]))
            self.progress(feature, "training", epoch=int(info["epoch"]), epochs=epochs,
                          loss=None if loss is None else float(loss), elapsed=time.perf_counter() - t0)
            if viz is not None and loss is not None:
                viz.log_training_progress(feature, b.train_iter, float(loss))

        try:
            result = train(b, self.config, self.features_dir, on_epoch)
        except TrainingCancelled:
            self.progress(feature, "failed", message="stopped while training")
            self.log.warning("training-cancelled", feature=feature)
            return
        except Exception as exc:  # bad traces, a full disk, ...: reported; retried once new traces arrive
            b.trained_on = len(b.traces)
            self.ctx.counters.inc("trainings.failed")
            self.progress(feature, "failed", message=f"{type(exc).__name__}: {str(exc)[:300]}")
            self.log.error("training-failed", feature=feature, error=f"{type(exc).__name__}: {exc}")
            return
        b.version, b.trained_on, b.mse_norm, b.path = result.version, len(result.trace_ids), result.mse_norm, result.path
        rel = result.path.relative_to(self.ctx.session_dir).as_posix()
        self.log.event("feature-stored", durable=True, feature=feature, version=b.version, path=str(result.path),
                       traces=len(result.trace_ids), mse_norm=result.mse_norm, seconds=round(result.train_seconds, 3))
        self._pub(feature, "model").put(
            {"name": feature, "version": b.version, "subspace": result.model.space,
             "input_indices": list(result.model.indices), "n_traces": len(result.trace_ids),
             "trace_ids": result.trace_ids, "path": rel, "format": "safetensors", "mse_norm": result.mse_norm,
             "train_seconds": result.train_seconds,
             "info": {"epochs": epochs, "final_loss": result.losses[-1] if result.losses else None,
                      "seed": self.config.seed, "heuristic": result.model.heuristic,
                      "selection": jsonable(result.model.selection), "quality": jsonable(result.quality)}},
            {"model": np.frombuffer(result.path.read_bytes(), dtype=np.uint8)},
        )
        self.ctx.counters.inc("trainings")
        self.progress(feature, "done", epoch=epochs, epochs=epochs, loss=result.losses[-1] if result.losses else None,
                      elapsed=time.perf_counter() - t0,
                      message=f"version {b.version}: MSE_norm {result.mse_norm}" if result.mse_norm is not None
                      else f"version {b.version}")
        if viz is not None and result.field_points is not None:
            viz.log_feature_field(feature, result.field_points, result.field_values, gt=result.field_truth,
                                  train_iter=b.train_iter)
            viz.log_event(f"learned {feature} v{b.version} from {len(result.trace_ids)} traces"
                          + (f": MSE_norm {result.mse_norm:.3f}" if result.mse_norm is not None else ""),
                          train_iter=b.train_iter)
        self.update_info()

    def update_info(self) -> None:
        self.ctx.info["features"] = {
            f: {"traces": len(b.traces), "version": b.version, "trained_on": b.trained_on, "mse_norm": b.mse_norm,
                "path": str(b.path) if b.path else None}
            for f, b in self.book.books.items()}

    # --- loop ------------------------------------------------------------------------------------
    def handle(self, item: tuple[str, Any]) -> None:
        kind, payload = item
        try:
            if kind == "trace":
                self.on_trace(payload)
            elif kind == "cmd":
                self.on_command(*payload)
            elif kind == "catch-up":
                self.catch_up()
        except Exception as exc:  # one bad input must not stop the learner
            self.bus.error(kind, exc)

    def run(self) -> int:
        k = self.keys
        self.bus.subscribe(k.traces_pattern, "trace", lambda msg, key: self.inbox.put(("trace", msg)))
        self.bus.subscribe(f"{k.prefix}/feature/*/cmd", "feature-command",
                           lambda msg, key: self.inbox.put(("cmd", (key.split("/")[-2], msg))))

        def on_capture(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self.inbox.put(("catch-up", None))

        token_sub = self.bus.zenoh.liveliness().declare_subscriber(k.alive_pattern("capture"), on_capture, history=True)
        for f in self.config.features:
            self.progress(f, "collecting")
        self.update_info()
        self.ctx.ready()
        try:
            while not self.ctx.stop.is_set():
                try:
                    item = self.inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                self.handle(item)
                while True:  # take everything that is waiting before deciding to train
                    try:
                        self.handle(self.inbox.get_nowait())
                    except queue.Empty:
                        break
                self.train_when_complete()
                for feature in self.book.due():
                    self.train(feature)
                self.update_info()
        finally:
            token_sub.undeclare()
        self.update_info()
        return 0


def main(argv: list[str] | None = None) -> int:
    return run_service(SERVICE, argv, description="learn features from captured feature traces (Alg. 1)",
                       add_arguments=add_arguments, configure=configure,
                       body=lambda ctx: FeatureLearnerService(ctx).run())


if __name__ == "__main__":
    sys.exit(main())
