"""``ferl experiment offline --quick``: the whole offline experiment end to end with tiny settings."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest

from ferl.experiments import offline
from ferl.experiments.offline import OfflineConfig, format_table, run
from ferl.reward.io import load_reward


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("offline")
    lines: list[str] = []
    results = run(OfflineConfig.quick_config(), out, progress=lines.append, cache=out / "cache")
    return out, results, lines


@pytest.mark.slow
def test_quick_run_writes_results_figures_and_rewards(quick):
    out, results, lines = quick
    saved = json.loads((out / "results.json").read_text())
    assert saved["config"]["quick"] is True and saved["config"]["seeds"] == [0, 1]
    for name in ("reward_accuracy.png", "behavior_accuracy.png", "test_probability.png", "shallow_vs_deep.png",
                 "reward_visual.png"):
        assert (out / name).stat().st_size > 1000, name
    assert set(saved["figures"]) >= {"reward_accuracy.png", "shallow_vs_deep.png"}
    runs = saved["runs"]
    methods = {r["method"] for r in runs}
    assert methods == {"ferl", "ferl_gt", "meirl", "shallow1", "shallow2"}
    for r in runs:
        assert {"task", "method", "seed", "N", "reward_accuracy"} <= set(r)
        assert 0.0 <= r["reward_accuracy"] <= 1.0
    full = [r for r in runs if r["method"] in ("ferl", "ferl_gt", "meirl")]
    assert all(len(r["behavior_ratios"]) == 4 and 0 < r["test_probability"] <= 1 for r in full)
    assert {r["n_demos"] for r in full if r["method"] == "ferl"} == {2}  # k demonstrations
    assert {r["n_demos"] for r in full if r["method"] == "meirl"} == {4}  # N * k demonstrations
    # with the exact features, 2 demonstrations recover the reward far better than deep ME-IRL from 4
    # (measured: 0.0002 vs 0.015 and 0.029): offline FERL's weight learning works
    accuracy = lambda method: [r["reward_accuracy"] for r in full if r["method"] == method]  # noqa: E731
    assert max(accuracy("ferl_gt")) < 0.2 * min(accuracy("meirl"))
    summary = saved["summary"]["table+laptop"]
    assert summary["ferl"]["reward_accuracy"]["2"]["n"] == 2
    reward = load_reward(out / "rewards" / "table+laptop_ferl_seed0.reward")
    assert reward.names == ("table", "laptop") and reward.info["task"] == "table+laptop"
    assert any("FERL: iteration" in line for line in lines)  # progress is shown
    assert "Two Features" in format_table(saved)
    assert saved["ground_truth"]["table+laptop"]["weights"] == [10.0, 10.0]


@pytest.mark.slow
def test_traces_come_from_the_cache_the_second_time(quick):
    out, _, _ = quick
    lines: list[str] = []
    pool = offline.trace_pool("table", OfflineConfig.quick_config(), lines.append, out / "cache")
    assert len(pool) == 3 and "from the cache" in lines[0]


@pytest.mark.slow
def test_offline_experiment_is_deterministic_with_any_number_of_jobs(tmp_path):
    config = dataclasses.replace(OfflineConfig.quick_config(), tasks=("table", "table+laptop"), seeds=(0,), shallow_k=(),
                                 n_test_samples=2, n_test_pairs=2)
    a = run(config, None, progress=lambda line: None)
    b = run(config, None, progress=lambda line: None, jobs=2)
    assert [r["reward_accuracy"] for r in a["runs"]] == [r["reward_accuracy"] for r in b["runs"]]
    assert [r["test_probability"] for r in a["runs"]] == [r["test_probability"] for r in b["runs"]]
    np.testing.assert_array_equal(a["runs"][0]["weights"], b["runs"][0]["weights"])


@pytest.mark.slow
def test_resume_reuses_stored_parts_and_reruns_only_what_changed(quick):
    out, results, _ = quick
    lines: list[str] = []
    again = run(OfflineConfig.quick_config(), out, progress=lines.append, cache=out / "cache", resume=True)
    assert sum("reused from" in line for line in lines) == len(offline.PARTS)  # ground truth, ferl, ferl_gt, ...
    assert not any("iteration" in line for line in lines)
    assert [r["reward_accuracy"] for r in again["runs"]] == [r["reward_accuracy"] for r in results["runs"]]
    # other feature-learning settings: only FERL is learned again
    changed = dataclasses.replace(OfflineConfig.quick_config(),
                                  features=dataclasses.replace(OfflineConfig.quick_config().features, epochs=4))
    for part in offline.PARTS:
        dst = offline.part_file(out / "changed", "table+laptop", part)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_text(offline.part_file(out, "table+laptop", part).read_text())
    lines.clear()
    third = run(changed, out / "changed", progress=lines.append, cache=out / "cache", resume=True)
    assert any("FERL: iteration" in line for line in lines)
    assert not any("ME-IRL: iteration" in line or "shallow K" in line or "GT features" in line for line in lines)
    assert any("samples from the cache" in line for line in lines)
    meirl = [r["reward_accuracy"] for r in third["runs"] if r["method"] == "meirl"]
    assert meirl == [r["reward_accuracy"] for r in results["runs"] if r["method"] == "meirl"]


def test_tasks_are_balanced_over_jobs():
    assert offline.task_groups(("table", "table+laptop", "table+laptop+proxemics"), 2) == [["table+laptop+proxemics"], ["table+laptop", "table"]]
    assert offline.task_groups(("table",), 4) == [["table"]]


def test_experiment_registers_its_command_and_rejects_bad_configs():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    offline.register_experiment(sub)
    args = parser.parse_args(["offline", "--quick", "--seeds", "1", "--tasks", "table"])
    assert args.quick and args.seeds == 1 and callable(args.func)
    with pytest.raises(ValueError, match="unknown task 'four'"):
        OfflineConfig(tasks=("four",))
    with pytest.raises(ValueError, match="n_full: must be one of n_values"):
        OfflineConfig(n_values=(2, 4), n_full=10)
    with pytest.raises(ValueError, match="trace_pool: must hold"):
        OfflineConfig(trace_pool=5)
    with pytest.raises(ValueError, match="feature_spaces: expected"):
        OfflineConfig(feature_spaces=(("laptop", "rel-nowhere"),))
    args = parser.parse_args(["offline", "--feature-spaces", "laptop=rel-objects,proxemics=rel-objects"])
    assert args.feature_spaces == "laptop=rel-objects,proxemics=rel-objects"
    args = parser.parse_args(["offline", "--n-values", "2,x"])
    with pytest.raises(ValueError, match="--n-values: expected comma-separated integers"):
        args.func(args)


def test_features_can_be_learned_in_object_relative_spaces(tmp_path):
    config = dataclasses.replace(OfflineConfig.quick_config(), seeds=(0,), feature_spaces=(("laptop", "rel-objects"),))
    learned = offline.make_features(config, lambda line: None, None, tmp_path, names=("table", "laptop"))
    assert learned[("laptop", 0, 2)].space == "rel-objects" and learned[("table", 0, 2)].space == "27d"
    # only FERL depends on the feature spaces
    base = dataclasses.replace(config, feature_spaces=())
    assert offline.fingerprint(config, "ferl", "table+laptop") != offline.fingerprint(base, "ferl", "table+laptop")
    assert offline.fingerprint(config, "meirl", "table+laptop") == offline.fingerprint(base, "meirl", "table+laptop")


@pytest.mark.slow
def test_replot_redraws_the_figures_of_a_finished_run(quick):
    out, _, _ = quick
    (out / "reward_accuracy.png").unlink()
    files = offline.replot(out)
    assert "reward_accuracy.png" in files and (out / "reward_accuracy.png").exists()
    with pytest.raises(FileNotFoundError, match="no results.json"):
        offline.replot(out / "nothing")


@pytest.mark.slow
def test_both_demonstrators_side_by_side_with_novice_features_and_an_h10_table(tmp_path):
    config = dataclasses.replace(OfflineConfig.quick_config(), tasks=("table",), seeds=(0,), shallow_k=(1,),
                                 teacher="novice", demonstrator="both")
    both = run(config, tmp_path / "both", progress=lambda line: None, cache=tmp_path / "cache")
    methods = {r["method"] for r in both["runs"]}
    assert methods == {"ferl", "ferl_gt", "meirl", "shallow1", "ferl_human", "ferl_gt_human", "meirl_human"}
    assert {r["demonstrator"] for r in both["runs"] if r["method"].endswith("_human")} == {"human"}
    assert (tmp_path / "both" / "human-demos" / "tasks" / "table_meirl.json").exists()
    # the exact half is what an exact-only run gives; the human-like demonstrations change what is learned
    exact = run(dataclasses.replace(config, demonstrator="exact"), None, progress=lambda line: None,
                cache=tmp_path / "cache")
    ra = {r["method"]: r["reward_accuracy"] for r in both["runs"]}
    for r in exact["runs"]:
        assert r["reward_accuracy"] == ra[r["method"]], r["method"]
    # (One Feature's Reward Accuracy is the same for every positive weight: compare the weights)
    weights = {r["method"]: r["weights"] for r in both["runs"] if "weights" in r}
    assert ra["meirl_human"] != ra["meirl"] and weights["ferl_human"] != weights["ferl"]
    md = (tmp_path / "both" / "results.md").read_text()
    assert "## H10" in md and "| One Feature | exact demos |" in md and "| One Feature | human-like demos |" in md
    with pytest.raises(ValueError, match="OfflineConfig.demonstrator"):
        dataclasses.replace(config, demonstrator="robot")


def test_cached_test_samples_are_shared_by_runs_of_other_seeds_n_and_methods():
    base = OfflineConfig()
    other = dataclasses.replace(base, seeds=(0, 1, 2), n_values=(2, 10), teacher="novice", demonstrator="human",
                                features=dataclasses.replace(base.features, space="27d"))
    assert offline.samples_key(other) == offline.samples_key(base)
    assert offline.samples_key(dataclasses.replace(base, n_test_samples=50)) != offline.samples_key(base)
    assert offline.samples_key(dataclasses.replace(base, seed_base=1)) != offline.samples_key(base)
