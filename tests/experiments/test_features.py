"""``ferl experiment features --quick`` end to end, and its pieces. Budget: about 40 s."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ferl.experiments.features import (
    FeatureExperimentConfig,
    gt_ranking_accuracy,
    make_jobs,
    ranking_accuracy,
)
from ferl.experiments.plotting import mean_se, panel_grid, plot_curve, plot_random, save_figure

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("features")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "ferl.cli.main", "experiment", "features", "--quick", "--study", "all",
           "--seed", "3", "--out", str(out / "run"), "--cache", str(out / "cache")]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out / "run", proc


@pytest.mark.slow
def test_quick_run_writes_results_with_config_and_seed(quick_run):
    out, proc = quick_run
    r = json.loads((out / "results.json").read_text())
    assert r["seed"] == 3 and r["config"]["seed"] == 3 and r["config"]["quick"] is True
    cfg = FeatureExperimentConfig.quick_config()
    assert {(x["kind"], x["feature"]) for x in r["runs"]} >= {("mse", "table"), ("gen", "test_laptop_location"),
                                                               ("unseen", "test_laptop_location")}
    mse = [x for x in r["runs"] if x["kind"] == "mse"]
    assert len(mse) == len(cfg.features) * len(cfg.n_values) * cfg.subsets * len(cfg.variants)
    for x in mse:
        assert x["mse_norm"] >= 0.0 and len(x["traces"]) == x["n"] and "seed" in x
    # learning works: at the largest N every feature and variant is far from the untrained network
    # (MSE_norm 1; measured 0.16-0.53), and more traces help (measured: mean 0.97 at N = 1, 0.29 at N = 4)
    by: dict[tuple, list[float]] = {}
    for x in mse:
        by.setdefault((x["space"], x["feature"], x["n"]), []).append(x["mse_norm"])
    lo, hi = min(cfg.n_values), max(cfg.n_values)
    for (space, feature, n), values in by.items():
        if n == hi:
            assert np.mean(values) < 0.75, (space, feature, values)
    mean_at = lambda n: np.mean([v for (_, _, m), vs in by.items() if m == n for v in vs])  # noqa: E731
    assert mean_at(hi) < 0.6 * mean_at(lo)
    # object-relative inputs generalise to a moved laptop, the 36-D state does not (measured 0.015 vs 0.56)
    gen = {x["space"]: x["mse_norm"] for x in r["runs"] if x["kind"] == "gen" and x["feature"] == "test_laptop_location"}
    assert gen["rel-objects"] < 0.5 * gen["36d"] and gen["cv"] < 0.5 * gen["36d"]
    table = r["summary"]["mse"]["sim"]["36d"]["table"]["4"]
    assert len(table["values"]) == cfg.subsets and table["mean"] == pytest.approx(np.mean(table["values"]))
    assert r["pools"]["sim/table"]["n"] == cfg.pool
    assert (out / "results.md").read_text().startswith("# ferl experiment features")
    assert "MSE_norm" in proc.stdout  # the table is printed
    assert "[features" in proc.stderr  # progress lines


@pytest.mark.slow
def test_quick_run_writes_figures(quick_run):
    out, _ = quick_run
    r = json.loads((out / "results.json").read_text())
    assert "mse_sim.png" in r["figures"] and any(f.startswith("unseen_positions") for f in r["figures"])
    for name in r["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_same_subsets_for_every_variant_and_deterministic_jobs():
    cfg = FeatureExperimentConfig.quick_config()
    pools = {("sim", "table"): list(range(cfg.pool))}
    jobs = make_jobs(cfg, pools)
    assert make_jobs(cfg, pools) == jobs
    by_key = {}
    for j in jobs:
        if j.kind == "mse":
            by_key.setdefault((j.n, j.subset), set()).add(j.traces)
    assert all(len(v) == 1 for v in by_key.values())  # 36d and auto see the same traces
    other = make_jobs(FeatureExperimentConfig.quick_config(seed=1), pools)
    assert [j.traces for j in other] != [j.traces for j in jobs]
    # the default cv can be swept over N beside the paper's variants, on the same subsets and seeds
    with_cv = make_jobs(FeatureExperimentConfig.quick_config(variants=("36d", "auto", "cv")), pools)
    cv = [j for j in with_cv if j.space == "cv"]
    assert [(j.n, j.subset, j.traces, j.seed) for j in cv] == [(j.n, j.subset, j.traces, j.seed) for j in jobs
                                                               if j.kind == "mse" and j.space == "36d"]


def test_ranking_accuracies():
    assert ranking_accuracy(np.array([3.0, 2.0, 1.0])) == 1.0
    assert ranking_accuracy(np.array([1.0, 2.0, 3.0])) == 0.0
    acc, n = gt_ranking_accuracy(np.array([1.0, 2.0, 0.0]), np.array([1.0, 0.5, 0.0]), margin=0.1)
    assert n == 3 and acc == pytest.approx(2 / 3)


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="features"):
        FeatureExperimentConfig(features=("teapot",))
    with pytest.raises(ValueError, match="pool"):
        FeatureExperimentConfig(pool=5)
    with pytest.raises(ValueError, match="variants"):
        FeatureExperimentConfig(variants=("rel-objects",))
    assert FeatureExperimentConfig().variants == ("36d", "auto")  # the paper's Fig. 7 by default


@pytest.mark.slow
def test_plotting_helpers(tmp_path):
    assert mean_se([1.0, 3.0]) == (2.0, 1.0)
    assert mean_se([2.0]) == (2.0, 0.0)
    fig, axes = panel_grid(3, ncols=2, title="t")
    assert len(axes) == 3
    plot_curve(axes[0], [1, 2], [[0.5, 0.7], [0.2, 0.3]], label="FERL")
    plot_random(axes[0], [1, 2], [1.0, 0.9, 1.1])
    p = save_figure(fig, tmp_path / "f.png")
    assert p.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_replot_redraws_from_results_json(quick_run, tmp_path):
    import shutil

    from ferl.experiments.features import replot

    out, _ = quick_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "results.md").unlink()
    (copy / "mse_sim.png").unlink()
    r = replot(copy)
    assert (copy / "mse_sim.png").exists() and "Hypotheses" in (copy / "results.md").read_text()
    assert r["seed"] == 3
    with pytest.raises(FileNotFoundError, match="results.json"):
        replot(tmp_path / "missing")


def _between_traces():
    from ferl.features.traces import FeatureTrace
    from ferl.state import make_states
    from ferl.world.sampling import sample_realistic_configs
    from ferl.world.scene import BETWEEN_OBJECTS_SCENE

    states = make_states(sample_realistic_configs(40, 3), BETWEEN_OBJECTS_SCENE.objects)
    level = FeatureTrace(states[:20], v0=1.0, vn=1.0, feature="between_objects", name="level")
    falling = FeatureTrace(states[20:], feature="between_objects", name="falling")
    return level, falling


def test_one_level_trace_teaches_nothing_and_gives_the_untrained_network():
    from ferl.experiments.features import FeatureExperimentConfig, learn
    from ferl.features.training import TrainConfig

    level, falling = _between_traces()
    config = FeatureExperimentConfig(train=TrainConfig(epochs=2, heuristic_epochs=1))
    model, used, record = learn([level], "between_objects", "auto", config, seed=0)
    assert used == "36d" and "level" in record["untrained"]
    assert model.predict(level.states).shape == (20,)
    # with a second, falling trace the heuristic and cv train on the informative one
    for space in ("auto", "cv"):
        model, used, record = learn([level, falling], "between_objects", space, config, seed=0)
        assert "untrained" not in record


def test_the_heuristic_split_never_trains_on_a_single_level_trace():
    from ferl.features.subspace import informative_split

    level, falling = _between_traces()
    assert informative_split([level, falling], [1]) == [0]  # swapped: train on the falling trace
    assert informative_split([level, falling], [0]) == [0]
    assert informative_split([level, level, falling], [2]) == [2]  # two level traces still give equivalences


def test_the_default_study_compares_cv_with_the_papers_spaces_on_the_same_subsets():
    cfg = FeatureExperimentConfig.quick_config(study="default", sources=("sim",))
    pools = {("sim", f): [None] * cfg.pool for f in ("laptop", "coffee")}
    jobs = make_jobs(cfg, pools)
    gen = [j for j in jobs if j.kind == "gen"]
    assert {j.space for j in gen} == {"36d", "27d", "cv"} and not [j for j in jobs if j.kind == "mse"]
    for feature in ("laptop", "coffee"):
        subsets = {j.space: j.traces for j in gen if j.feature == feature and j.subset == 0}
        assert len(set(subsets.values())) == 1  # every space learns from the same traces


@pytest.mark.slow
def test_teacher_novice_runs_beside_the_expert_with_one_person_per_subset_and_an_h4_verdict(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "ferl.cli.main", "experiment", "features", "--quick", "--teacher", "novice",
           "--features", "laptop,test_laptop_location", "--seed", "2", "--out", str(out), "--cache", str(tmp_path / "c")]
    proc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads((out / "results.json").read_text())
    assert r["config"]["sources"] == ["sim", "novice"]
    assert "novice/laptop" in r["pools"] and "novice/test_laptop_location" not in r["pools"]
    assert any("novice test_laptop_location" in s for s in r["skipped"])
    novice = [x for x in r["runs"] if x["source"] == "novice"]
    assert novice and {x["feature"] for x in novice} == {"laptop"}
    per = max(r["config"]["n_values"] + [r["config"]["study_n"]])
    for x in novice:  # subset k is the first N traces of novice k
        assert x["traces"] == list(range(x["subset"] * per, x["subset"] * per + x["n"]))
    assert r["pools"]["novice/laptop"]["monotone_fraction"] < r["pools"]["sim/laptop"]["monotone_fraction"]
    md = (out / "results.md").read_text()
    assert "## H4" in md and "| 36d | laptop |" in md.split("## H4")[1]
