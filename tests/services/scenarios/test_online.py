"""``ferl up --scenario online``: Alg. 3 end to end through the real services (sim, capture,
feature-learner, reward-learner as processes on loopback zenoh) with the scripted person."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from services.common.rrd import read_rrd
from services.scenarios.online import OnlineScenarioConfig, PersonConfig, play_online_scenario

pytestmark = pytest.mark.slow  # the whole online scenario, four services end to end


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    config = OnlineScenarioConfig.quick_config(recordings=tmp_path_factory.mktemp("online"), rerun="save")
    return config, play_online_scenario(config, log=lambda line, status=None: None)


def test_the_push_is_not_explained_so_the_robot_asks_for_the_missing_feature(run):
    config, r = run
    assert r.pushes and r.pushes[0]["plan_id"] == 1 and r.pushes[0]["distance"] < config.person.push_distance
    first = r.interactions[0]
    assert first["n"] >= 0.9 * config.person.push_duration * 100  # recorded at 100 Hz while it lasted
    teach = [q for q in r.queries if q["action"] == "teach"]
    assert len(teach) == 1 and set(teach[0]["known"]) == {"coffee", "table"}
    assert max(teach[0]["confidence"].values()) < teach[0]["epsilon"] == 0.1
    assert teach[0]["n_traces"] == config.traces
    assert r.confidence[0]["missing"] and r.confidence[0]["samples"] == first["n"]
    # a later push, with the laptop feature known, is explained by it
    assert all(c["confidence"]["laptop"] > 0.1 and not c["missing"] for c in r.confidence[1:])


def test_the_person_teaches_it_and_the_robot_learns_and_uses_it(run):
    config, r = run
    traces = sorted((r.session_dir / "traces").glob("*.npz"))
    assert len(traces) == config.traces  # capture stored what the person recorded
    assert [m["name"] for m in r.models] == ["laptop"] and r.models[0]["n_traces"] == config.traces
    assert r.models[0]["mse_norm"] < 0.5
    answered = [q for q in r.queries if q["action"] == "answered"]
    assert answered and answered[0]["feature"] == "laptop"
    final = r.final
    assert final["phase"] == "done" and final["features"] == ["coffee", "table", "laptop"]
    assert final["weights"][:2] == [0.0, 10.0] and final["weights"][2] > 1.0  # the new feature's weight grew


def test_the_replanned_trajectory_keeps_farther_from_the_laptop(run):
    config, r = run
    first, last = r.plans[1], r.plans[max(r.plans)]
    assert max(r.plans) >= 2
    d0 = first["distance"]["laptop"]
    assert d0 < 0.1
    # min xy distance of the EE path to the laptop: the last plan keeps as far as the person wants
    # (else they would have pushed again), also when planned from the task's start, and the arm followed it
    want = config.person.push_distance
    assert last["distance"]["laptop"] >= want > 2 * d0
    assert last["task_plan_distance"]["laptop"] > 2 * d0
    assert r.executed[max(r.plans)] >= want - 0.01
    t = r.timings
    assert t["services_up"] < t["first_push"] < t["query"] < t["taught"] < t["feature_added"] < t["done"] <= t["total"]


def test_the_session_holds_the_config_the_history_and_the_rerun_recordings(run):
    config, r = run
    doc = json.loads((r.session_dir / "online_scenario.json").read_text())
    assert doc["seed"] == config.seed and doc["config"]["traces"] == config.traces and doc["error"] is None
    history = json.loads((r.session_dir / "reward-learner" / "online.json").read_text())
    assert [e["event"] for e in history["records"]][:3] == ["plan", "interaction", "query"]
    rrd = read_rrd(r.session_dir / "reward-learner.rrd")
    for entity in ("world/online/plans/plan_1", "world/online/plans/plan_2", "world/online/executed/plan_2",
                   "world/online/push/1", "world/online/deformed/1", "online/confidence/coffee",
                   "online/weights/laptop", "online/query", "online/features/laptop"):
        assert rrd.has(entity), entity
    learner = read_rrd(r.session_dir / "feature-learner.rrd")
    assert learner.has("features/laptop/learned")


def test_the_session_mcap_holds_the_pushes_queries_and_reward_states(run):
    from services.session.reader import open_session

    _, r = run
    rec = open_session(r.session_dir)
    topics = rec.topic_counts()
    assert rec.complete and topics["/sim/interaction"] == 2 * len(r.interactions)  # start + end of each push
    assert topics["/reward/state"] == len(r.states) and topics["/reward/query"] == len(r.queries)
    assert topics["/feature/laptop/model"] == len(r.models)


def test_every_service_exited_cleanly(run):
    _, r = run
    assert r.exit_codes == {"sim": 0, "capture": 0, "feature-learner": 0, "reward-learner": 0, "recorder": 0}
    for pid in r.pids.values():
        assert not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z"


def test_bad_person_settings_name_the_field():
    with pytest.raises(ValueError, match="PersonConfig.force"):
        PersonConfig(force=0.0)
    with pytest.raises(ValueError, match="--n-traces"):
        OnlineScenarioConfig(traces=0)


def test_ferl_up_options_map_onto_the_scenario(tmp_path):
    from ferl.cli.main import build_parser
    from services.scenarios.online import config_from_up_args

    args = build_parser("up").parse_args(["up", "--scenario", "online", "--quick", "--seed", "3", "--rerun", "off",
                                          "--recordings", str(tmp_path), "--n-traces", "5"])
    c = config_from_up_args(args)
    assert c.quick and c.seed == 3 and c.rerun == "off" and c.recordings == tmp_path and c.traces == 5
    assert c.epochs == OnlineScenarioConfig.quick_config().epochs and c.person.feature == "laptop"
    full = config_from_up_args(build_parser("up").parse_args(["up", "--scenario", "online"]))
    assert not full.quick and full.traces == 10 and full.epochs == 100 and full.duration == 20.0
