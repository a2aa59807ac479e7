"""ferl.experiments.common: the skeleton the experiments share (trace pools and their cache, the
oracle teacher, summaries, the summary table, command-line parsing)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ferl.experiments import common
from ferl.features.ground_truth import ground_truth

ORACLE = common.OracleTeacher(salt=5, pool_size=600)


def test_oracle_traces_run_exactly_from_high_to_low_of_the_true_feature():
    traces = ORACLE.traces("table", 3, seed=1)
    assert [t.name for t in traces] == [f"oracle_table_s1_{i:03d}" for i in range(3)]
    for t in traces:
        v = ground_truth("table", t.states, normalised=True)
        assert 20 <= len(t) <= 30 and np.all(np.diff(v) <= 0) and t.provenance["teacher"] == "oracle"
    again = common.OracleTeacher(salt=5, pool_size=600).traces("table", 3, seed=1)
    assert all(np.array_equal(a.states, b.states) for a, b in zip(traces, again))
    other = common.OracleTeacher(salt=6, pool_size=600).traces("table", 1, seed=1)
    assert not np.array_equal(other[0].states, traces[0].states)


def test_a_pool_is_made_once_then_read_from_the_cache(tmp_path):
    lines: list[str] = []
    a = common.trace_pool("laptop", "oracle", 3, 2, ORACLE, tmp_path, lines.append)
    b = common.trace_pool("laptop", "oracle", 3, 2, ORACLE, tmp_path, lines.append)
    assert "from the cache" not in lines[0] and "from the cache" in lines[1]
    assert [np.array_equal(x.states, y.states) for x, y in zip(a, b)] == [True, True]
    (folder,) = tmp_path.iterdir()  # complete folders only: no temporary folder is left behind
    assert folder.name.startswith("oracle_laptop_") and len(list(folder.iterdir())) == 2


def test_a_cache_folder_with_the_wrong_number_of_traces_is_remade(tmp_path):
    common.trace_pool("laptop", "oracle", 3, 2, ORACLE, tmp_path, lambda line: None)
    (folder,) = tmp_path.iterdir()
    (folder / "001.npz").unlink()
    lines: list[str] = []
    pool = common.trace_pool("laptop", "oracle", 3, 2, ORACLE, tmp_path, lines.append)
    assert len(pool) == 2 and "from the cache" not in lines[0] and len(list(folder.iterdir())) == 2


def test_an_unknown_teacher_is_named():
    with pytest.raises(ValueError, match="teacher: expected one of"):
        common.trace_pool("laptop", "person", 3, 2, ORACLE, None, print)


def test_metric_summary_over_seeds_per_n():
    runs = [{"N": 2, "reward_accuracy": 0.1}, {"N": 2, "reward_accuracy": 0.3}, {"N": 1, "reward_accuracy": 0.5,
                                                                                "behavior_accuracy": 1.2}]
    s = common.metric_summary(runs)
    assert list(s["reward_accuracy"]) == ["1", "2"] and s["reward_accuracy"]["2"]["n"] == 2
    assert math.isclose(s["reward_accuracy"]["2"]["mean"], 0.2) and s["behavior_accuracy"]["1"]["mean"] == 1.2
    assert list(common.metric_summary(runs, n_values=(2,))) == ["reward_accuracy"]


def test_summary_table_lists_every_task_and_method():
    results = {"config": {"n_full": 2}, "summary": {"t": {"ferl": common.metric_summary(
        [{"N": 2, "reward_accuracy": 0.25, "behavior_accuracy": 1.5, "test_probability": 0.5}])}}}
    lines = common.summary_table(results, {"t": "Task T"}, (8, 6, 10), lambda methods: ["extra"]).splitlines()
    assert lines[1].split() == ["Task", "T", "ferl", "2:0.250", "1.500", "0.500"] and lines[2] == "extra"


def test_command_line_lists_are_parsed_or_named():
    assert common.comma_names(" a, b,,c ") == ("a", "b", "c")
    assert common.comma_ints("1, 2,4", "--n-values") == (1, 2, 4)
    with pytest.raises(ValueError, match="--n-values: expected comma-separated integers, got '1,x'"):
        common.comma_ints("1,x", "--n-values")
    assert common.cache_option("none") is None and common.cache_option("c") == "c"


def test_space_and_warm_iterations_options_change_the_method_configs():
    import argparse

    from ferl.experiments.offline import OfflineConfig
    from ferl.experiments.online import OnlineExperimentConfig

    p = argparse.ArgumentParser()
    common.add_method_options(p)
    offline, online = OfflineConfig(), OnlineExperimentConfig()
    assert offline.features.space == online.features.space == "cv"  # the library's default
    assert offline.maxent.warm_iterations == offline.deep.warm_iterations == online.deep.warm_iterations == 15
    assert common.method_changes(p.parse_args([]), offline) == {}
    changes = common.method_changes(p.parse_args(["--space", "27d", "--warm-iterations", "0"]), offline)
    assert changes["features"].space == "27d" and changes["features"].epochs == offline.features.epochs
    assert changes["maxent"].warm_iterations == changes["deep"].warm_iterations == 0
    assert set(common.method_changes(p.parse_args(["--warm-iterations", "5"]), online)) == {"deep"}
    with pytest.raises(ValueError, match="--warm-iterations"):
        common.method_changes(p.parse_args(["--warm-iterations", "-1"]), online)
    with pytest.raises(SystemExit):
        p.parse_args(["--space", "37d"])
