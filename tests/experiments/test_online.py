"""``ferl experiment online --quick``: the whole online experiment end to end with tiny settings."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest

from ferl.experiments import online
from ferl.experiments.online import OnlineExperimentConfig, format_table
from ferl.reward.io import load_reward


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("online")
    parser = argparse.ArgumentParser(prog="ferl experiment")
    online.register_experiment(parser.add_subparsers(dest="experiment", required=True))
    args = parser.parse_args(["online", "--quick", "--out", str(out), "--cache", str(out / "cache")])
    assert args.func(args) == 0
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_quick_run_writes_config_results_and_figures(quick):
    out, saved = quick
    config = saved["config"]
    assert config["quick"] is True and config["seeds"] == [0, 1] and config["seed_base"] == 2022
    assert config["true_weights"] == [0.0, 10.0, 10.0] and config["online"]["epsilon"] == 0.1
    for name in ("reward_accuracy.png", "behavior_accuracy.png", "test_probability.png", "confidence.png", "weights.png"):
        assert (out / name).stat().st_size > 1000, name
    runs = saved["runs"]
    assert {(r["method"], r["seed"], r["N"]) for r in runs} == {(m, s, n) for m in ("ferl", "meirl") for s in (0, 1)
                                                                for n in config["n_values"]}
    for r in runs:
        assert 0.0 <= r["reward_accuracy"] <= 1.0
        if r["N"] == config["n_full"]:
            assert len(r["behavior_ratios"]) == config["n_test_pairs"] and 0 < r["test_probability"] <= 1
    for r in (r for r in runs if r["method"] == "ferl"):
        # every push is on record with its confidence, and the feature set grows only by the learned feature
        assert r["names"][:2] == ["coffee", "table"] and len(r["names"]) == 2 + r["learned_feature"]
        assert len(r["weights"]) == len(r["names"]) and min(r["weights"]) >= 0
        for p in r["pushes"]:
            assert set(p["confidence"]) <= {"coffee", "table", "laptop (learned)"} and p["forces_n"]
            assert p["confidence_mode"] == "joint" and p["missing"] == (p["joint_confidence"] < 0.1)
        assert r["pushes"], f"seed {r['seed']}: the simulated person never corrected the robot"
        assert r["detected_first_push"] == r["pushes"][0]["missing"]
        assert r["learned_feature"] == any(p["missing"] for p in r["pushes"])
    # the laptop push is unexplained in some seed, the robot learns the laptop and weighs it
    # (measured: seed 1 asks, with confidences 0.0 / 0.0, and learns a weight of 15-18)
    learned = [r for r in runs if r["method"] == "ferl" and r["learned_feature"]]
    assert learned and all(r["weights"][2] > 1.0 for r in learned)
    assert saved["summary"]["laptop"]["ferl"]["reward_accuracy"][str(config["n_full"])]["n"] == 2
    assert "Laptop Missing" in format_table(saved)
    reward = load_reward(out / "rewards" / "laptop_ferl_seed0.reward")
    assert reward.names[:2] == ("coffee", "table") and reward.info["task"] == "laptop"


@pytest.mark.slow
def test_the_online_runs_are_deterministic():
    config = dataclasses.replace(OnlineExperimentConfig.quick_config(), n_values=(2,), n_full=2, seeds=(1,))
    pool = online.oracle_traces("laptop", config.trace_pool, seed=0, pool_size=2000)
    tasks = online.make_online_tasks("laptop", config)
    a = online.run_online("laptop", 1, tasks[1], pool, config, lambda _: None)[2]
    b = online.run_online("laptop", 1, tasks[1], pool, config, lambda _: None)[2]
    assert json.dumps(a["record"]) == json.dumps(b["record"])
    assert np.array_equal(a["reward"].weights, b["reward"].weights)


@pytest.mark.slow
def test_the_simulated_person_pushes_away_from_the_laptop_until_satisfied():
    config = OnlineExperimentConfig.quick_config()
    task = online.make_online_tasks("laptop", config)[0]
    truth = online.true_reward("laptop", config)
    human = online.SimulatedHuman(truth, truth.features[2], task.optimum_q, task.optimum_cost, truth.objects,
                                  config.planner, config.human, np.random.default_rng(0))
    assert human.satisfied(task.optimum_q) and not human.excess(task.optimum_q) > 1e-9
    from ferl.planning import plan

    initial = plan(task.start, task.goal, online.LinearReward(truth.features[:2], np.array([0.0, 10.0])).cost,
                   truth.objects, config.planner).q[0]
    assert human.excess(initial) == pytest.approx(task.initial_excess, rel=1e-6) and not human.satisfied(initial)
    push = human.begin(initial)
    indices, u_h, force = human.samples(initial, push, 0.0, config.planner.dt)
    chunk = round(config.human.chunk_s * config.human.rate)  # the samples between two replans (5 at 20 Hz)
    assert len(indices) == chunk and u_h.shape == (chunk, 7) and config.human.force[0] <= force <= config.human.force[1]
    assert abs(push.direction[2]) < 1e-9  # the laptop feature is horizontal: so is the push
    assert push.sign == 1.0  # the plan comes too close: pushed away
    assert human.begin(task.optimum_q) is None  # nothing to correct on the optimum


@pytest.mark.slow
def test_the_simulated_person_pushes_back_towards_the_laptop_when_the_robot_over_avoids_it():
    config = OnlineExperimentConfig.quick_config()
    task = online.make_online_tasks("laptop", config)[0]
    truth = online.true_reward("laptop", config)
    human = online.SimulatedHuman(truth, truth.features[2], task.optimum_q, task.optimum_cost, truth.objects,
                                  config.planner, config.human, np.random.default_rng(0))
    from ferl.planning import plan

    # a robot that weighs the laptop 20x too much keeps farther from it than the optimum does
    over = plan(task.start, task.goal, online.LinearReward(truth.features, np.array([0.0, 10.0, 200.0])).cost,
                truth.objects, config.planner).q[0]
    push = human.begin(over)  # (the person's loop only asks when the plan is not satisfying)
    assert push is not None and push.sign == -1.0
    i = min(push.waypoint + 2, len(over) - 2)
    _, grad = human._value_grad(over, i)
    assert push.direction @ grad > 0  # up the laptop feature's gradient: back towards the laptop
    indices, u_h, force = human.samples(over, push, 0.0, config.planner.dt)
    assert force >= config.human.stop_force


def test_bad_configs_name_the_field():
    with pytest.raises(ValueError, match="tasks"):
        OnlineExperimentConfig(tasks=("coffee",))
    with pytest.raises(ValueError, match="n_full"):
        OnlineExperimentConfig(n_values=(1, 2), n_full=3)
    with pytest.raises(ValueError, match="trace_pool"):
        OnlineExperimentConfig(trace_pool=5)
    with pytest.raises(ValueError, match="HumanConfig.force"):
        online.HumanConfig(force=(20.0, 10.0))


def test_expert_traces_cached_by_another_teacher_version_are_not_reused(tmp_path):
    """The trace cache is keyed by the simulated expert's TEACHER_VERSION: traces stored under the key
    without it (as before a teacher change) are not returned; the current teacher's are."""
    import hashlib

    from ferl.io.format import save_trace
    from ferl.seeding import Online, seed32
    from ferl.teach.expert import expert_traces

    config = dataclasses.replace(OnlineExperimentConfig.quick_config(), teacher="expert", n_values=(1,), n_full=1,
                                 trace_pool=1)
    seed = seed32(config.seed_base, Online.TRACE_POOL, 1)  # the laptop pool's seed
    stale = online.oracle_traces("laptop", 1, seed=0, pool_size=500)
    key = hashlib.sha1(json.dumps(["expert", "laptop", seed, 1]).encode()).hexdigest()[:10]
    save_trace(tmp_path / f"expert_laptop_{key}" / "000.npz", stale[0])
    pool = online.trace_pool("laptop", config, lambda line: None, tmp_path)
    fresh = expert_traces("laptop", 1, seed=seed)
    assert len(pool) == 1 and pool[0].provenance.get("teacher") != "oracle"
    np.testing.assert_array_equal(pool[0].states, fresh[0].states)


def test_the_oracle_pools_of_the_offline_and_online_experiments_do_not_share_a_cache(tmp_path):
    """The two experiments' oracle teachers differ (salt, candidate states): with the same seed and
    pool size in one cache, each experiment still gets its own teacher's traces."""
    from ferl.experiments import offline

    off = dataclasses.replace(offline.OfflineConfig.quick_config(), trace_pool=4)
    on = OnlineExperimentConfig.quick_config()
    assert (off.seed_base, off.trace_pool, off.teacher) == (on.seed_base, on.trace_pool, on.teacher)
    a = offline.trace_pool("laptop", off, lambda line: None, tmp_path)
    b = online.trace_pool("laptop", on, lambda line: None, tmp_path)
    assert not np.array_equal(a[0].states, b[0].states)
    np.testing.assert_array_equal(b[0].states, online.oracle_traces("laptop", 1, seed=b[0].provenance["seed"])[0].states)


@pytest.mark.slow
def test_novice_teacher_and_both_demonstrators_give_meirl_twice_and_an_h8_table(tmp_path):
    parser = argparse.ArgumentParser(prog="ferl experiment")
    online.register_experiment(parser.add_subparsers(dest="experiment", required=True))
    out = tmp_path / "run"
    args = parser.parse_args(["online", "--quick", "--seeds", "1", "--teacher", "novice", "--demonstrator", "both",
                              "--out", str(out), "--cache", str(tmp_path / "cache")])
    assert args.func(args) == 0
    saved = json.loads((out / "results.json").read_text())
    assert saved["config"]["teacher"] == "novice" and saved["config"]["demonstrator"] == "both"
    methods = {r["method"] for r in saved["runs"]}
    assert methods == {"ferl", "meirl", "meirl_human"}
    assert {r["demonstrator"] for r in saved["runs"] if r["method"] == "meirl_human"} == {"human"}
    ra = {(r["method"], r["N"]): r["reward_accuracy"] for r in saved["runs"]}
    assert ra[("meirl", 3)] != ra[("meirl_human", 3)]  # same pairs and seeds, other demonstrations
    md = (out / "results.md").read_text()
    assert "## H8" in md and "| Laptop Missing | exact demos |" in md and "| Laptop Missing | human-like demos |" in md
    with pytest.raises(ValueError, match="OnlineExperimentConfig.demonstrator"):
        dataclasses.replace(OnlineExperimentConfig.quick_config(), demonstrator="robot")
