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
            assert p["missing"] == (max(p["confidence"].values()) < 0.1)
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
    assert len(indices) == 25 and u_h.shape == (25, 7) and config.human.force[0] <= force <= config.human.force[1]
    assert abs(push.direction[2]) < 1e-9  # the laptop feature is horizontal: so is the push
    assert human.begin(task.optimum_q) is None  # nothing to correct on the optimum


def test_bad_configs_name_the_field():
    with pytest.raises(ValueError, match="tasks"):
        OnlineExperimentConfig(tasks=("coffee",))
    with pytest.raises(ValueError, match="n_full"):
        OnlineExperimentConfig(n_values=(1, 2), n_full=3)
    with pytest.raises(ValueError, match="trace_pool"):
        OnlineExperimentConfig(trace_pool=5)
    with pytest.raises(ValueError, match="HumanConfig.force"):
        online.HumanConfig(force=(20.0, 10.0))
