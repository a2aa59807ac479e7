"""The reward-learner service (Alg. 3 live) with a real sim, both real processes on loopback zenoh.

The test process is the session's hub and plays the person (pushes through sim commands), capture
(announces traces) and the feature learner (publishes a learned feature it trained itself)."""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest

from ferl.features.training import TrainConfig, learn_feature
from ferl.sim import Push
from ferl.state import make_states
from ferl.teach.expert import expert_traces
from services.common import messages
from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.messages import encode_command
from services.common.rrd import read_rrd
from services.common.supervisor import Collector, ServiceGroup, wait_until
from services.reward_learner.keys import OnlineKeys

pytestmark = pytest.mark.slow  # live sim + reward learner, pushes and replans

DURATION = 5.0
LAPTOP = np.array([-0.8, 0.0, 0.0])


class Live:
    """sim + reward-learner processes; the test process listens and stands in for everyone else."""

    def __init__(self, recordings):
        self.endpoint = loopback_endpoint()
        self.session = f"t{uuid.uuid4().hex[:8]}"
        self.bus = Bus(BusConfig(listen=(self.endpoint,)), self.session, "tester")
        self.bus.announce()
        self.ok = OnlineKeys(self.bus.keys)
        self.session_dir = recordings / self.session
        self.states, self.reward, self.queries, self.interactions, self.train = (Collector() for _ in range(5))
        self.bus.subscribe(self.bus.keys.sim_state, "state", self.states)
        self.bus.subscribe(self.ok.state, "reward-state", self.reward)
        self.bus.subscribe(self.ok.query, "feature-query", self.queries)
        self.bus.subscribe(self.ok.interaction, "interaction", self.interactions)
        self.bus.subscribe(f"{self.bus.keys.prefix}/feature/*/cmd", "feature-command",
                           lambda m, k: self.train((k.split("/")[-2], m), k))
        common = ["--session", self.session, "--connect", self.endpoint, "--recordings", str(recordings),
                  "--status-period", "0.5"]
        self.group = ServiceGroup()
        self.group.start("sim", *common, "--rerun", "off", "--viewer", "off", "--wait-for", "tester")
        self.learner = self.group.start(
            "reward-learner", *common, "--rerun", "save", "--wait-for", "sim", "--duration", str(DURATION),
            "--n-traces", "2", "--solver-iters", "30", "--planner-iterations", "30", "--field-points", "500")
        assert self.bus.wait_for("sim", 60) and self.bus.wait_for("reward-learner", 60), self.learner.stderr()
        self.n = 0

    def command(self, action: str) -> None:
        self.bus.put(self.ok.cmd, "reward-command", {"action": action})

    def push(self, force, duration: float = 0.5) -> None:
        self.n += 1
        cmd = Push(force=np.asarray(force, dtype=float), duration=duration)
        self.bus.put_encoded(self.bus.keys.sim_cmd, "command", encode_command(cmd, self.n))

    def phase(self, condition, timeout: float = 60.0, what: str = ""):
        """The first reward-state message after the current ones that satisfies ``condition``."""
        seen = len(self.reward)

        def found():
            return next((m for m in self.reward.messages[seen:] if condition(m.fields)), None)

        assert wait_until(lambda: found() is not None, timeout), (what, self.reward.messages[-1].fields, self.learner.stderr()[-3000:])
        return found()

    def reached(self, condition, timeout: float = 60.0, what: str = ""):
        """The first reward-state message so far or to come that satisfies ``condition``."""
        def found():
            return next((m for m in self.reward.messages if condition(m.fields)), None)

        assert wait_until(lambda: found() is not None, timeout), (what, self.reward.messages[-1].fields, self.learner.stderr()[-3000:])
        return found()

    def latest_state(self):
        return self.states.messages[-1]

    def arm_after_push(self) -> np.ndarray:
        """The arm's configuration at the last sample of the last push."""
        return [m for m in self.interactions.messages if m.fields["phase"] == "end"][-1].arrays["q"][-1]

    def arm_before(self, cmd_id: int) -> np.ndarray:
        """The arm's configuration in the last state before the trajectory command ``cmd_id`` began."""
        msgs = self.states.messages
        i = next(i for i, m in enumerate(msgs) if m.fields["cmd_id"] == cmd_id)
        return msgs[i - 1].arrays["q"]

    def close(self) -> None:
        self.group.close()
        self.bus.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    lv = Live(tmp_path_factory.mktemp("reward"))
    yield lv
    lv.close()
    assert not any(p.running for p in lv.group.processes)


def _ee(q):
    return make_states(np.asarray(q), np.r_[-0.2, -0.5, 0.6, LAPTOP])[:, 88:91]


def asked_index(live: Live) -> int:
    """Waypoint of the last push on the plan it interrupted."""
    return [m for m in live.interactions.messages if m.fields["phase"] == "end"][-1].fields["index"]


def _start(live: Live):
    live.command("reset")
    live.command("start")
    return live.phase(lambda f: f["phase"] == "executing", 60, "the first plan executing")


def test_a_push_a_known_feature_explains_updates_it_and_replans_without_a_query(live):
    first = _start(live)
    assert first.fields["features"] == ["coffee", "table"] and first.fields["weights"] == [0.0, 10.0]
    plan_id = first.fields["plan_id"]
    t0 = first.fields["start_time"]
    # where the plan hugs the table, the person lifts the hand (15 N up): the table feature explains that
    assert wait_until(lambda: live.latest_state().fields["sim_time"] >= t0 + 0.35 * DURATION, 20)
    queries_before = len(live.queries)
    live.push((0.0, 0.0, 15.0))
    nxt = live.phase(lambda f: f["phase"] == "executing" and f["plan_id"] > plan_id, 60, "the replanned rest of the task")
    f = nxt.fields
    assert f["confidence"]["table"] > f["epsilon"] and not f["missing"]
    assert len(live.queries) == queries_before  # nothing to ask
    assert f["features"] == ["coffee", "table"] and f["weights"][0] == 0.0
    assert f["weights"][1] < 10.0  # lifting the hand lowers the cost of being high above the table
    # under the new weights the task's plan (replanned once the rest of the task executes) flies higher
    new_id = f["plan_id"]
    task = live.reached(lambda x: x["task_plan_of"] >= new_id, 30, "the whole task replanned under the new weights")
    assert _ee(task.arrays["task_plan"])[:, 2].mean() > _ee(first.arrays["plan"])[:, 2].mean() + 0.01
    # the replan starts where the push left the arm (held there meanwhile), and runs to the goal
    left = live.arm_after_push()
    np.testing.assert_allclose(nxt.arrays["plan"][0], left, atol=1e-6)
    assert np.abs(left - first.arrays["plan"][asked_index(live)]).max() > 0.05  # the push did move the arm
    np.testing.assert_allclose(nxt.arrays["plan"][-1], first.arrays["plan"][-1], atol=1e-6)
    done = live.phase(lambda x: x["phase"] == "done", 30, "the task to finish")
    np.testing.assert_allclose(live.latest_state().arrays["q"], first.arrays["plan"][-1], atol=0.02)
    assert done.fields["interactions"] >= 1
    # the state is also a queryable (late joiners)
    replies = live.bus.query(live.ok.state, "reward-state", timeout=5)
    assert replies and replies[0].fields["phase"] == "done"


def test_a_push_is_planned_while_it_goes_on_and_its_plan_runs_at_once_until_the_updated_one_takes_over(live):
    first = _start(live)
    plan_id, t0 = first.fields["plan_id"], first.fields["start_time"]
    assert wait_until(lambda: live.latest_state().fields["sim_time"] >= t0 + 0.35 * DURATION, 20)
    seen = len(live.states)
    live.push((0.0, 0.0, 15.0), duration=1.0)  # a long lift: plans made during it have time to finish
    nxt = live.phase(lambda f: f["phase"] == "executing" and f["plan_id"] > plan_id, 60, "the provisional plan")
    over = live.phase(lambda f: f["phase"] == "executing" and f["plan_id"] > nxt.fields["plan_id"], 30,
                      "the plan under the updated weights")
    # executed at once: the last plan made during the push, from where the push left the arm, to the goal
    assert nxt.fields["info"]["provisional"] and not over.fields["info"]["provisional"]
    np.testing.assert_allclose(nxt.arrays["plan"][0], live.arm_after_push(), atol=1e-6)
    np.testing.assert_allclose(nxt.arrays["plan"][-1], first.arrays["plan"][-1], atol=1e-6)
    # the weights are those of the whole push, as if it had been read only once it was over (Eq. 11 per sample)
    end = [m for m in live.interactions.messages if m.fields["phase"] == "end"][-1]
    from ferl.reward.linear import GroundTruthFeature
    from ferl.reward.online import OnlineFERL

    objects = live.latest_state().arrays["objects"]
    whole = OnlineFERL([(n, GroundTruthFeature(n)) for n in ("coffee", "table")], [0.0, 10.0], objects,
                       first.arrays["plan"][0], first.arrays["plan"][-1])
    T = len(first.arrays["plan"])
    whole.observe_correction(first.arrays["plan"], np.clip(end.arrays["index"], 0, T - 1), end.arrays["tau"])
    np.testing.assert_allclose(nxt.fields["weights"], whole.apply_correction(), rtol=1e-9, atol=1e-9)
    assert over.fields["weights"] == nxt.fields["weights"]
    # the updated plan takes over ahead on the provisional one, where the arm will be then (no jump)
    at, ahead = over.fields["info"]["takes_over_at"], over.fields["info"]["ahead_at"]
    assert at > over.fields["start_time"] and ahead > over.fields["start_time"]
    q_at = [np.interp(ahead - nxt.fields["start_time"], nxt.arrays["times"], nxt.arrays["plan"][:, j]) for j in range(7)]
    np.testing.assert_allclose(over.arrays["plan"][0], q_at, atol=1e-6)
    np.testing.assert_allclose(over.arrays["plan"][-1], first.arrays["plan"][-1], atol=1e-6)
    assert wait_until(lambda: live.latest_state().fields["sim_time"] >= at + 0.5, 20)
    q = np.array([m.arrays["q"] for m in live.states.messages[seen:]
                  if nxt.fields["start_time"] <= m.fields["sim_time"] <= at + 0.5])
    assert len(q) > 20 and np.abs(np.diff(q, axis=0)).max() < 0.02  # rad per 10 ms state
    history = json.loads((live.session_dir / "reward-learner" / "online.json").read_text())["records"]
    assert any(r["event"] == "push-plan" for r in history)
    assert [r for r in history if r["event"] == "update"][-1]["samples_during_push"] > 0
    live.phase(lambda x: x["phase"] == "done", 30, "the task to finish")


def test_an_unexplained_push_raises_a_query_and_the_taught_feature_is_added_and_used(live, tmp_path):
    first = _start(live)
    plan_id = first.fields["plan_id"]
    d0 = first.fields["info"]["plan_distance"]["laptop"]
    assert d0 < 0.1  # coffee and table take the hand right past the laptop

    def near(m):
        ee = m.arrays["pos"][-1]
        return m.fields["cmd_kind"] == "trajectory" and np.linalg.norm(ee[:2] - LAPTOP[:2]) < 0.15

    assert wait_until(lambda: near(live.latest_state()), 20)
    ee = live.latest_state().arrays["pos"][-1]
    away = (ee[:2] - LAPTOP[:2]) / np.linalg.norm(ee[:2] - LAPTOP[:2])
    live.push((15.0 * away[0], 15.0 * away[1], 0.0))
    asked = live.phase(lambda f: f["phase"] == "querying", 60, "a query")
    assert max(asked.fields["confidence"].values()) < asked.fields["epsilon"] and asked.fields["missing"]
    assert wait_until(lambda: any(q.fields["action"] == "teach" for q in live.queries.messages), 10)
    query = [q for q in live.queries.messages if q.fields["action"] == "teach"][-1].fields
    assert query["n_traces"] == 2 and set(query["known"]) == {"coffee", "table"}
    assert not live.latest_state().fields["cmd_active"]  # the arm waits while the person teaches

    # capture announces the person's traces; once both are in, the robot asks the learner to train
    traces = expert_traces("laptop", 6, seed=0)
    for i, tr in enumerate(traces[:2]):
        tid = f"{900 + i:04d}-laptop"
        live.bus.put_encoded(live.bus.keys.trace(tid), "trace",
                             messages.encode_trace(tr, tid, f"traces/{tid}.npz", source="explicit"))
    assert live.train.wait(1, 20)
    name, cmd = live.train.messages[0]
    assert name == "laptop" and cmd.fields["action"] == "train"

    # the feature learner publishes the feature (here: learned from more traces, so that it is a good one)
    model = learn_feature(traces, "laptop", TrainConfig(epochs=30, space="27d"), seed=0)
    path = model.save(tmp_path / "laptop.safetensors")
    live.bus.put(live.bus.keys.feature_model("laptop"), "learned-feature",
                 {"name": "laptop", "version": 1, "subspace": model.space, "input_indices": list(model.indices),
                  "n_traces": 2, "trace_ids": ["0900-laptop", "0901-laptop"], "path": "features/laptop.safetensors",
                  "format": "safetensors"},
                 {"model": np.frombuffer(path.read_bytes(), dtype=np.uint8)})
    nxt = live.phase(lambda f: f["phase"] == "executing" and f["plan_id"] > plan_id, 60, "the replanned task")
    f = nxt.fields
    assert f["features"] == ["coffee", "table", "laptop"]
    assert f["weights"][:2] == [0.0, 10.0] and f["weights"][2] > 1.0  # only the new feature was updated
    assert wait_until(lambda: any(q.fields["action"] == "answered" for q in live.queries.messages), 10)
    # the arm was put back where it paused, and the new plans keep away from the laptop
    np.testing.assert_allclose(nxt.arrays["plan"][0], live.arm_after_push(), atol=1e-6)
    np.testing.assert_allclose(live.arm_before(f["cmd_id"]), nxt.arrays["plan"][0], atol=1e-5)
    # Margins: the push lands wherever the live arm is when it is read, so the learned weight and the
    # plans vary from run to run and machine to machine (measured in 5 runs: d0 0.062 m; the replan
    # from the paused arm 0.309-0.314 m, once 0.177 m under torch's default (non-SIMD) kernel at
    # load 12; the whole task replanned from its start 0.145-0.157 m, and over 0.162 m on another
    # machine: local optima that the laptop weight moves by different amounts). The claim held on
    # any machine: both keep at least 5 cm farther than before, 3 cm below the smallest measured.
    assert f["info"]["plan_distance"]["laptop"] > d0 + 0.05
    new_id = f["plan_id"]
    task = live.reached(lambda x: x["task_plan_of"] >= new_id, 30, "the whole task replanned under the new weights")
    assert task.fields["info"]["task_plan_distance"]["laptop"] > d0 + 0.05
    live.phase(lambda x: x["phase"] == "done", 30, "the task to finish")

    history = json.loads((live.session_dir / "reward-learner" / "online.json").read_text())
    events = [r["event"] for r in history["records"]]
    assert {"plan", "interaction", "query", "feature", "update", "task_plan", "done"} <= set(events)
    assert history["config"]["n_traces"] == 2

    # Rerun: plans, executed paths, pushes, deformations, confidence, weights, the query, the new field
    assert live.learner.stop() == 0
    rrd = read_rrd(live.session_dir / "reward-learner.rrd")
    assert rrd.complete
    for entity in ("world/online/plans/plan_1", "world/online/executed/plan_1", "world/online/task_plan",
                   "online/confidence/table", "online/confidence/epsilon", "online/weights/table", "online/weights/laptop",
                   "online/query", "online/features/laptop"):
        assert rrd.has(entity), entity
    assert rrd.under("world/online/push") and rrd.under("world/online/deformed")
    assert rrd.points("online/features/laptop") == 500


@pytest.mark.parametrize("argv, message", [
    (["--weights", "1,2,3"], "--weights: expected 2 non-negative numbers"),
    (["--feature", "table", "--feature", "smell"], "--feature smell: no ground truth of that name"),
    (["--feature", "laptop=/no/such.safetensors", "--weights", "1"], "no such model file"),
    (["--start", "1,2,3"], "--start: expected 7 numbers"),
    (["--duration", "0"], "--duration: expected a positive number"),
])
def test_bad_options_exit_2_with_a_clear_message(tmp_path, capsys, argv, message):
    from services.reward_learner.__main__ import main

    assert main([*argv, "--recordings", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "ferl serve reward-learner: error:" in err and message in err
    assert not any(tmp_path.iterdir())  # nothing started, nothing written
