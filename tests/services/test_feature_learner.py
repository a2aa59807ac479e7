"""The feature-learner service as a real process on real zenoh (127.0.0.1, a free port), real files."""

from __future__ import annotations

import signal
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from ferl.features.ground_truth import ground_truth
from ferl.features.engine import CV_CANDIDATES
from ferl.features.learned import LearnedFeature
from ferl.features.traces import FeatureTrace
from ferl.io.format import save_trace
from ferl.state import make_states
from ferl.world.sampling import sample_realistic_configs
from ferl.world.scene import DEFAULT_SCENE
from services.common import messages
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.rrd import read_rrd
from services.common.supervisor import Collector, ServiceGroup, wait_until

POOL = make_states(sample_realistic_configs(3000, 7), DEFAULT_SCENE.objects)


def ordered_traces(feature: str, n: int, seed: int, length: int = 25) -> list[FeatureTrace]:
    """Traces of real reachable states ordered high -> low by the ground truth (what a teacher shows)."""
    rng = np.random.default_rng(seed)
    values = ground_truth(feature, POOL)
    candidates = np.flatnonzero(values > 0) if feature in ("laptop", "human") else np.arange(len(POOL))
    out = []
    for i in range(n):
        pick = rng.choice(candidates, size=length - 3, replace=False)
        pick = np.concatenate([pick, rng.choice(np.flatnonzero(values == values.min()), 3)])
        order = pick[np.argsort(-values[pick], kind="stable")]
        out.append(FeatureTrace(POOL[order], feature=feature, name=f"{feature}-{seed}-{i}"))
    return out


class Hub:
    """The test process: the listening peer of one session, standing in for capture and the teacher."""

    def __init__(self, recordings: Path):
        self.endpoint = loopback_endpoint()
        self.session = f"t{uuid.uuid4().hex[:8]}"
        self.bus = Bus(BusConfig(listen=(self.endpoint,)), self.session, "tester")
        self.keys = self.bus.keys
        self.recordings = recordings
        self.session_dir = recordings / self.session
        self.group = ServiceGroup()
        self.common = ["--session", self.session, "--connect", self.endpoint, "--recordings", str(recordings),
                       "--status-period", "0.2"]
        self.n = 0

    def collect(self, key: str, schema: str) -> Collector:
        c = Collector()
        self.bus.subscribe(key, schema, c)
        return c

    def start(self, name: str, *args: str):
        instance = f"{name}-{uuid.uuid4().hex[:6]}"
        p = self.group.start(name, *self.common, "--instance", instance, *args)
        assert self.bus.wait_for(name, 60, instance=instance), p.stderr()
        return p

    def announce(self, trace: FeatureTrace) -> str:
        self.n += 1
        trace_id = f"{self.n:04d}-{trace.feature}"
        self.bus.put_encoded(self.keys.trace(trace_id), "trace",
                             messages.encode_trace(trace, trace_id, f"traces/{trace_id}.npz", source="explicit"))
        return trace_id

    def status(self, service: str = "feature-learner") -> dict:
        fields = self.bus.status(service)
        assert fields
        return fields

    def close(self) -> None:
        self.group.close()
        self.bus.close()


@pytest.fixture
def hub(tmp_path):
    h = Hub(tmp_path)
    yield h
    h.close()


@pytest.mark.slow
def test_learns_stores_and_publishes_a_feature_after_n_traces(hub):
    models = hub.collect(hub.keys.feature_model("table"), "learned-feature")
    progress = hub.collect(hub.keys.feature_progress("table"), "training-progress")
    acks = hub.collect(hub.keys.feature_ack("table"), "trace-ack")
    learner = hub.start("feature-learner", "--feature", "table", "--n-traces", "3", "--epochs", "15",
                        "--rerun", "save", "--field-points", "10000")
    traces = ordered_traces("table", 3, seed=0)
    ids = [hub.announce(t) for t in traces[:2]]
    assert acks.wait(2, 20), learner.stderr()
    assert len(models) == 0  # 2 of 3 traces: still collecting
    ids.append(hub.announce(traces[2]))
    hub.announce(ordered_traces("laptop", 1, seed=1)[0])  # another feature: ignored
    assert models.wait(1, 90), learner.stderr()

    model = models.messages[0]
    f = model.fields
    assert (f["name"], f["version"], f["n_traces"], f["trace_ids"]) == ("table", 1, 3, ids)
    path = hub.session_dir / f["path"]
    assert f["path"] == "features/table.safetensors" and path.exists()
    assert path.read_bytes() == model.arrays["model"].tobytes()  # stored before published, same bytes
    assert 0.0 <= f["mse_norm"] < 1.0  # better than an untrained network on the paper's test set
    q = f["info"]["quality"]  # what the number means, and a score that needs no ground truth
    assert q["mse_norm"] == f["mse_norm"] and q["mse_norm_untrained"] == 1.0 and q["mse_norm_zero"] > 0
    assert 0.5 < q["held_out_ranking"] <= 1.0 and 0.0 <= q["untrained_ranking"] <= 1.0
    assert f["subspace"] == f["info"]["selection"]["chosen"] and set(q["cv_scores"]) == set(CV_CANDIDATES)
    learned = LearnedFeature.load(path)
    values = learned.predict(traces[0].states)
    assert np.corrcoef(values, np.arange(len(values))[::-1])[0, 1] > 0.5  # high -> low, as taught
    assert sorted(m.fields["id"] for m in acks.messages) == sorted(ids)

    training = [m.fields for m in progress.messages if m.fields["phase"] == "training" and "loss" in m.fields]
    assert [p["epoch"] for p in training] == list(range(1, 16))
    assert progress.messages[-1].fields["phase"] == "done"
    assert hub.status()["counters"]["traces.ignored"] >= 1

    learner.signal(signal.SIGINT)
    assert learner.wait(30) == 0
    rec = read_rrd(hub.session_dir / "feature-learner.rrd")
    assert rec.count("training/table/loss", "Scalars:scalars") == 15
    assert rec.points("features/table/learned") == 10_000
    assert rec.points("features/table/ground_truth") == 10_000


@pytest.mark.slow
def test_trains_when_asked_and_keeps_running_after_bad_messages(hub):
    models = hub.collect(hub.keys.feature_model("laptop"), "learned-feature")
    progress = hub.collect(hub.keys.feature_progress("laptop"), "training-progress")
    learner = hub.start("feature-learner", "--feature", "laptop", "--n-traces", "0", "--epochs", "5",
                        "--rerun", "off", "--field-points", "0", "--test-states", "0")
    hub.bus.zenoh.put(hub.keys.trace("0001-laptop"), b"not a ferl message")
    hub.bus.put(hub.keys.feature_cmd("laptop"), "feature-command", {"action": "train"})
    assert wait_until(lambda: any(m.fields["phase"] == "failed" for m in progress.messages), 20), learner.stderr()
    for t in ordered_traces("laptop", 2, seed=2):
        hub.announce(t)
    assert wait_until(lambda: hub.status()["info"]["features"]["laptop"]["traces"] == 2, 20)
    assert len(models) == 0  # --n-traces 0: only on command
    hub.bus.put(hub.keys.feature_cmd("laptop"), "feature-command", {"action": "train", "id": 7})
    assert models.wait(1, 60), learner.stderr()
    assert models.messages[0].fields["n_traces"] == 2 and models.messages[0].fields.get("mse_norm") is None
    counters = hub.status()["counters"]
    assert counters["rejected.malformed"] == 1 and counters["trainings"] == 1
    learner.signal(signal.SIGTERM)
    assert learner.wait(30) == 0


def test_a_train_command_that_overtakes_its_last_trace_waits_for_it(hub):
    """zenoh delivers each key on its own thread: the command naming its traces may arrive first."""
    models = hub.collect(hub.keys.feature_model("laptop"), "learned-feature")
    learner = hub.start("feature-learner", "--feature", "laptop", "--n-traces", "0", "--epochs", "3",
                        "--rerun", "off", "--field-points", "0", "--test-states", "0")
    first, second = ordered_traces("laptop", 2, seed=4)
    ids = hub.announce(first), "0002-laptop"
    assert wait_until(lambda: hub.status()["info"]["features"]["laptop"]["traces"] == 1, 20)
    hub.bus.put(hub.keys.feature_cmd("laptop"), "feature-command", {"action": "train", "id": 3, "trace_ids": list(ids)})
    assert not models.wait(1, 2)  # not yet: the second trace is missing
    hub.announce(second)
    assert models.wait(1, 60), learner.stderr()
    assert models.messages[0].fields["n_traces"] == 2 and hub.status()["counters"]["trainings"] == 1


@pytest.mark.slow
def test_a_late_learner_catches_up_with_the_traces_capture_stored(hub):
    traces = ordered_traces("table", 2, seed=3)
    for i, t in enumerate(traces, start=1):  # stored by an earlier capture run of this session
        save_trace(hub.session_dir / "traces" / f"{i:04d}-table.npz", t)
    capture = hub.start("capture", "--rerun", "off")
    models = hub.collect(hub.keys.feature_model("table"), "learned-feature")
    learner = hub.start("feature-learner", "--feature", "table", "--n-traces", "2", "--epochs", "3",
                        "--rerun", "off", "--field-points", "0", "--test-states", "0")
    assert models.wait(1, 60), learner.stderr() + capture.stderr()
    assert models.messages[0].fields["trace_ids"] == ["0001-table", "0002-table"]


@pytest.mark.slow
def test_bad_configuration_exits_2_naming_the_option(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.feature_learner", "--space", "7d", "--recordings", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--space" in r.stderr


# --- hardening -------------------------------------------------------------------------------------
def test_an_absurd_epoch_count_is_refused_and_the_learner_stays_responsive(hub):
    """Defect 4: configure epochs=1e9 used to be accepted and block the learner."""
    from services.common import codec

    progress = hub.collect(hub.keys.feature_progress("table"), "training-progress")
    p = hub.start("feature-learner", "--feature", "table", "--n-traces", "0", "--epochs", "3", "--field-points", "0",
                  "--test-states", "0", "--rerun", "off")
    cmd = hub.keys.feature_cmd("table")
    absurd = codec.encode("feature-command", {"action": "configure", "options": {"epochs": 10**9}}, validate=False)
    hub.bus.put_encoded(cmd, "feature-command", absurd)
    hub.bus.put(cmd, "feature-command", {"action": "configure", "options": {"epochs": 2}})
    for t in ordered_traces("table", 2, seed=5):
        hub.announce(t)
    assert wait_until(lambda: hub.status()["counters"].get("traces.collected") == 2, 20)
    hub.bus.put(cmd, "feature-command", {"action": "train", "id": 1})
    assert wait_until(lambda: any(m.fields["phase"] == "done" for m in progress.messages), 60)
    done = [m.fields for m in progress.messages if m.fields["phase"] == "done"][0]
    assert done["epochs"] == 2 and p.running
    assert hub.status()["counters"]["rejected.schema"] == 1


def test_training_uses_at_most_max_tuples_subsampling_long_traces_evenly():
    from services.feature_learner.learner import MAX_TUPLES, fit_tuples, ordered_tuples

    long = FeatureTrace(np.repeat(POOL[:1], 67_000, axis=0) + np.arange(67_000)[:, None] * 1e-6, feature="table")
    short = ordered_traces("table", 3, seed=1)
    fitted = fit_tuples([long, *short])
    assert ordered_tuples([len(t) for t in fitted]) <= MAX_TUPLES < ordered_tuples([67_000, 25, 25, 25])
    assert fitted[1:] == short  # short traces untouched
    f = fitted[0]
    assert np.array_equal(f.states[[0, -1]], long.states[[0, -1]]) and f.provenance["subsampled_from"] == 67_000
    assert np.all(np.diff(f.states[:, 0]) > 0)  # order kept
    bigger = fit_tuples([long, *short], MAX_TUPLES + 10_000)
    assert len(bigger[0]) >= len(f)  # the largest length that fits


def test_after_a_sigkill_temp_files_are_removed_and_versions_go_on(hub):
    """Defect 7: .<name>.safetensors.*.tmp files were never cleaned up and version restarted at 1."""
    models = hub.collect(hub.keys.feature_model("table"), "learned-feature")
    args = ("--feature", "table", "--n-traces", "2", "--epochs", "2", "--field-points", "0", "--test-states", "0",
            "--rerun", "off")
    p = hub.start("feature-learner", *args)
    for t in ordered_traces("table", 2, seed=3):
        hub.announce(t)
    assert models.wait(1, 60) and models.messages[0].fields["version"] == 1
    p.kill()
    features = hub.session_dir / "features"
    (features / ".table.safetensors.abc123.tmp").write_bytes(b"half a model")
    (features / "laptop.safetensors").write_bytes(b"not a model")
    hub.start("feature-learner", *args)
    c = hub.status()["counters"]
    assert (c["removed_tmp"], c["quarantined"]) == (1, 1)
    assert not list(features.glob(".*.tmp")) and list((hub.session_dir / "quarantine" / "features").iterdir())
    for t in ordered_traces("table", 2, seed=4):
        hub.announce(t)
    assert models.wait(2, 60)
    assert models.messages[1].fields["version"] == 2  # not 1 again
    assert LearnedFeature.load(features / "table.safetensors").provenance["version"] == 2
