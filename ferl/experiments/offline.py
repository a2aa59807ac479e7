"""``ferl experiment offline``: offline FERL vs deep ME-IRL (Sec. 7.1) and the shallow baseline (App. D.2).

Tasks (equal weights ``gt_weight`` = 10 on normalised ground-truth features, cost convention of
:mod:`ferl.reward.linear`): *One Feature* (table), *Two Features* (table + laptop), *Three
Features* (table + laptop + proxemics), in the default scene (human (-0.2, -0.5, 0.6), laptop
(-0.8, 0, 0)).

For every task with k features, seed and N in ``n_values``:

* FERL: each feature learned (Alg. 1, :func:`ferl.features.training.learn_feature`) from N traces
  (the first N of a seeded permutation of a pool of 20 simulated expert traces per feature,
  :func:`ferl.teach.expert.expert_traces`, cached on disk), then offline FERL (Alg. 2) from k
  demonstrations;
* deep ME-IRL from N * k demonstrations (10, 20, 30 at N = 10) on the 27-D raw state.

The N * k demonstrations of (task, seed, N) are optimal under the ground truth for random start/goal
pairs focused on the task's features in turn (:mod:`ferl.reward.demos`); FERL uses the first k.
Metrics (:mod:`ferl.metrics`): Reward Accuracy for every run; Behavior Accuracy and Test Probability
at N = ``n_full`` (FERL: 10 traces per feature and k demos; ME-IRL: 10 k demos), on test start/goal
pairs shared by all tasks and methods. The shallow baseline (linear MaxEnt over K frozen random 2 x
256 networks, K in ``shallow_k``) gets the same demonstrations as ME-IRL for ``shallow_seeds`` x
``shallow_n_values``.

All runs of one (task, method) are learned in lockstep: one planner call per IRL iteration plans
the start/goal pairs of every seed and N together (each with its own reward). Everything
stochastic derives from ``seed_base`` and the run's (task, seed, N). Output (``--out``):
``results.json`` (config, every number per run with its seed, summaries, timings), PNG figures,
and the learned rewards at N = ``n_full`` under ``rewards/`` (``ferl plan --reward``).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ferl.experiments import common
from ferl.experiments.executor import ExecutorConfig, add_executor_options, executor_from_args, make_executor
from ferl.experiments.common import DEMONSTRATORS, TEACHERS
from ferl.experiments.evaluation import TestSet, evaluate_probability, full_metrics, save_tagged_reward
from ferl.experiments.plotting import (
    BLUE, GREY, ORANGE, YELLOW, method_bars_figure, panel_grid, plot_bars, plot_curve, reward_accuracy_figure,
    save_figure, style_panel,
)
from ferl.features.traces import FeatureTrace
from ferl.features.training import SPACES, TrainConfig, learn_feature
from ferl.fileio import write_atomic
from ferl.jsonable import jsonable
from ferl.metrics import reward_accuracy, sample_trajectories
from ferl.planning import PlannerConfig, plan
from ferl.progress import Progress, progress_printer
from ferl.reward.deep_maxent import DeepMaxEntConfig, DeepMaxEntProblem, deep_maxent_many
from ferl.reward.demos import HumanDemoConfig, sample_start_goal
from ferl.reward.io import load_reward
from ferl.reward.linear import GroundTruthFeature, LinearReward
from ferl.reward.maxent import MaxEntConfig, MaxEntProblem, offline_ferl_many
from ferl.reward.shallow import shallow_problem
from ferl.seeding import Offline as Seed
from ferl.seeding import seed32
from ferl.world.sampling import test_states
from ferl.world.scene import DEFAULT_SCENE

TASKS: dict[str, tuple[str, ...]] = {
    "table": ("table",),
    "table+laptop": ("table", "laptop"),
    "table+laptop+proxemics": ("table", "laptop", "proxemics"),
}
"""Tasks of Sec. 7.1, named by their features (as the online experiment's tasks are)."""
OLD_TASK_NAMES = {"one": "table", "two": "table+laptop", "three": "table+laptop+proxemics"}
"""The old spellings, still accepted by ``--tasks``."""
TITLES = {"table": "One Feature", "table+laptop": "Two Features", "table+laptop+proxemics": "Three Features"}
FEATURE_ORDER = ("table", "laptop", "proxemics")
stderr_progress = progress_printer("offline")


@dataclass(frozen=True)
class OfflineConfig:
    """Settings of the offline experiment (defaults: the full run)."""

    tasks: tuple[str, ...] = tuple(TASKS)
    gt_weight: float = 10.0
    """Cost weight of every ground-truth feature of a task (the paper's 10)."""
    n_values: tuple[int, ...] = tuple(range(2, 11))
    """N: traces per feature (FERL) and demonstrations per feature (ME-IRL) of the Reward Accuracy sweep
    (2..10: the paper skips N = 1)."""
    n_full: int = 10
    """N of the Behavior Accuracy / Test Probability runs (must be in ``n_values``)."""
    seeds: tuple[int, ...] = tuple(range(10))
    seed_base: int = 2022
    teacher: str = "expert"
    """``expert``: simulated expert traces (:func:`ferl.teach.expert.expert_traces`); ``oracle``: random
    states in exactly decreasing order of the true feature (:func:`oracle_traces`; smoke runs, tests)."""
    trace_pool: int = 20
    """Traces per feature (as in the published data) that the runs draw from: run (seed, N) uses the
    first N of a seeded permutation of the pool."""
    n_test_states: int = 10000
    """|S_test|: the paper's test states (joints uniform in [0, 2 pi), REFERENCE_NOTES §3)."""
    n_test_pairs: int = 100
    """Start/goal pairs of Behavior Accuracy and Test Probability."""
    n_test_samples: int = 100
    """Trajectories per pair approximating the integral of Eq. 7 (Test Probability)."""
    demo_noise: float = 0.0
    """Noisy experts: relative std of per-demonstration weight perturbations (0: optimal demos)."""
    demonstrator: str = "exact"
    """Who gives the demonstrations of both FERL and ME-IRL: ``exact`` (planner optima under the ground
    truth), ``human`` (the human-like demonstrator, :func:`ferl.reward.demos.human_demos`: a person on the
    physical robot, as the paper's were) or ``both`` (every method with each; the human-demo methods are
    named ``<method>_human`` and their parts stored under ``<out>/human-demos``)."""
    human_demo: HumanDemoConfig = field(default_factory=HumanDemoConfig)
    """The human-like demonstrator's settings (measured on the published demonstrations)."""
    planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(n_inits=1))
    """One planner for demonstrations, D^theta and evaluation (the reference's TrajOpt: one
    straight-line initialisation, 50 iterations)."""
    maxent: MaxEntConfig = field(default_factory=MaxEntConfig)
    """Offline FERL (and shallow) settings; its planner is replaced by ``planner``."""
    deep: DeepMaxEntConfig = field(default_factory=DeepMaxEntConfig)
    """Deep ME-IRL settings; its planner is replaced by ``planner``."""
    features: TrainConfig = field(default_factory=TrainConfig)
    """Feature learning (App. C.1 defaults); input space chosen per feature and run by held-out traces
    (``cv``, the library's default). The paper's runs used the 27-D position subspace (``--space
    27d``), where the App. B.3 heuristic puts table, laptop and proxemics (9 of 10 times in the
    features experiment); on the full 36-D raw state the planner exploits the learned features'
    dependence on the EE orientation and FERL's behaviour gets much worse (README: 36-D variant)."""
    feature_spaces: tuple[tuple[str, str], ...] = ()
    """Per-feature input space overriding ``features.space``, e.g. ``(("laptop", "rel-objects"),)``:
    the object-relative spaces of :mod:`ferl.features.spaces` (beyond the paper). Empty: the paper's."""
    shallow_k: tuple[int, ...] = (1, 2, 3, 5, 10)
    shallow_seeds: tuple[int, ...] = (0, 1)
    shallow_n_values: tuple[int, ...] = (2,)
    """The shallow baseline is costly (K = 10 random 2 x 256 networks are ~36 times the work of ME-IRL's
    network per planned state), so it runs at one data size and two seeds."""
    quick: bool = False

    def __post_init__(self) -> None:
        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"OfflineConfig.tasks: unknown task {t!r}; known: {sorted(TASKS)}")
        if not self.n_values or any(int(n) < 1 for n in self.n_values):
            raise ValueError(f"OfflineConfig.n_values: expected positive integers, got {self.n_values!r}")
        if self.n_full not in self.n_values:
            raise ValueError(f"OfflineConfig.n_full: must be one of n_values {self.n_values}, got {self.n_full}")
        if not self.seeds:
            raise ValueError("OfflineConfig.seeds: expected at least one seed")
        if self.teacher not in TEACHERS:
            raise ValueError(f"OfflineConfig.teacher: expected one of {TEACHERS}, got {self.teacher!r}")
        if self.demonstrator not in DEMONSTRATORS + ("both",):
            raise ValueError(f"OfflineConfig.demonstrator: expected one of {DEMONSTRATORS + ('both',)}, "
                             f"got {self.demonstrator!r}")
        if max(self.n_values) > self.trace_pool:
            raise ValueError(f"OfflineConfig.trace_pool: must hold max(n_values) = {max(self.n_values)} traces, "
                             f"got {self.trace_pool}")
        for name in ("n_test_states", "n_test_pairs", "n_test_samples"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"OfflineConfig.{name}: expected a positive integer, got {getattr(self, name)!r}")
        object.__setattr__(self, "feature_spaces", tuple((str(f), str(s)) for f, s in self.feature_spaces))
        for f, s in self.feature_spaces:
            if f not in FEATURE_ORDER or s not in SPACES:
                raise ValueError(f"OfflineConfig.feature_spaces: expected (feature in {FEATURE_ORDER}, space in "
                                 f"{SPACES}), got {(f, s)!r}")
        object.__setattr__(self, "maxent", dataclasses.replace(self.maxent, planner=self.planner))
        object.__setattr__(self, "deep", dataclasses.replace(self.deep, planner=self.planner))

    @classmethod
    def quick_config(cls) -> "OfflineConfig":
        """A few-minute smoke version: one task, two seeds, tiny settings (not for conclusions)."""
        planner = PlannerConfig(n_inits=1, iterations=15)
        return cls(tasks=("table+laptop",), n_values=(2,), n_full=2, seeds=(0, 1), teacher="oracle", trace_pool=3,
                   n_test_states=500, n_test_pairs=4,
                   n_test_samples=3, planner=planner, maxent=MaxEntConfig(iterations=4),
                   deep=DeepMaxEntConfig(iterations=4), features=TrainConfig(space="27d", epochs=3),
                   shallow_k=(1, 2), shallow_seeds=(0,), shallow_n_values=(2,), quick=True)

    def to_dict(self) -> dict[str, Any]:
        return jsonable(asdict(self))

    def seed(self, purpose: Seed, *key: int) -> int:
        """The seed of ``purpose`` for one run (keys: task, seed, N, ...), from ``seed_base``."""
        return seed32(self.seed_base, purpose, *key)


def gt_reward(task: str, config: OfflineConfig) -> LinearReward:
    feats = TASKS[task]
    return LinearReward.ground_truth(feats, [config.gt_weight] * len(feats), objects=DEFAULT_SCENE.objects,
                                     info={"learner": "ground_truth", "task": task})


# ---------------------------------------------------------------------------------------------
# The pieces


def make_demos(task: str, config: OfflineConfig, progress: Progress) -> dict[tuple[int, int], np.ndarray]:
    """(seed, N) -> (N k, T, 97) ground-truth-optimal demonstrations; one planner call for all."""
    gt = gt_reward(task, config)
    k = len(TASKS[task])
    t_idx = list(TASKS).index(task)
    requests = [((s, n), n * k, config.seed(Seed.DEMO_PAIRS, t_idx, s, n)) for s in config.seeds
                for n in sorted(set(config.n_values) | set(config.shallow_n_values))]
    return common.make_demos(gt, requests, gt.features, config.planner, TITLES[task], progress, config.demo_noise,
                             config.seed(Seed.DEMO_NOISE, t_idx), demonstrator=config.demonstrator,
                             human=config.human_demo)


ORACLE = common.OracleTeacher(salt=29, pool_size=4000)
"""This experiment's oracle teacher (its historic salt and pool of candidate states)."""
oracle_traces = ORACLE.traces


def trace_pool(feature: str, config: OfflineConfig, progress: Progress, cache: Path | None) -> list[FeatureTrace]:
    """The ``trace_pool`` traces of ``feature`` the runs draw from (read from ``cache`` when it has them)."""
    seed = config.seed(Seed.TRACE_POOL, FEATURE_ORDER.index(feature))
    return common.trace_pool(feature, config.teacher, seed, config.trace_pool, ORACLE, cache, progress)


def make_features(config: OfflineConfig, progress: Progress, out: Path | None, cache: Path | None = None,
                  names: Sequence[str] | None = None) -> dict[tuple[str, int, int], Any]:
    """(feature, seed, N) -> feature learned from the first N traces of the seed's permutation of the pool."""
    if names is None:
        names = [f for f in FEATURE_ORDER if any(f in TASKS[t] for t in config.tasks)]
    learned: dict[tuple[str, int, int], Any] = {}
    spaces = dict(config.feature_spaces)
    for name in names:
        f_idx = FEATURE_ORDER.index(name)
        pool = trace_pool(name, config, progress, cache)
        for s in config.seeds:
            order = np.random.default_rng(config.seed(Seed.TRACE_ORDER, f_idx, s)).permutation(len(pool))
            t0 = time.perf_counter()
            for n in config.n_values:
                traces = [pool[i] for i in order[:n]]
                lf = learn_feature(traces, name, config.features, seed=config.seed(Seed.FEATURE_TRAINING, f_idx, s, n),
                                   space=spaces.get(name))
                learned[(name, s, n)] = lf
                if out is not None and n == config.n_full:
                    lf.save(out / "features" / f"{name}_seed{s}_N{n}.safetensors")
            progress(f"features: {name} seed {s}: {len(config.n_values)} networks in {time.perf_counter() - t0:.1f} s")
    return learned


def make_test_states_and_pairs(config: OfflineConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S_test and the evaluation start/goal pairs (focused in turn on table, laptop, proxemics)."""
    states = test_states(config.n_test_states, seed=config.seed(Seed.TEST_STATES) % 2**31, scene=DEFAULT_SCENE)
    focus = [GroundTruthFeature(f) for f in FEATURE_ORDER]
    starts, goals = sample_start_goal(config.n_test_pairs, np.random.default_rng(config.seed(Seed.TEST_PAIRS)),
                                      DEFAULT_SCENE, focus=focus)
    return states, starts, goals


def make_samples(config: OfflineConfig, objectives: Sequence[int], seed: int, progress: Progress) -> np.ndarray:
    """(P, len(objectives), T, 97) Test Probability samples: objective j of every pair has its own seed."""
    _, starts, goals = make_test_states_and_pairs(config)
    t0 = time.perf_counter()
    parts = [sample_trajectories(starts, goals, DEFAULT_SCENE.objects, 1, config.planner,
                                 seed=seed32(seed, Seed.SAMPLE_OBJECTIVE, int(j))) for j in objectives]
    progress(f"test set: {len(parts)} sampled trajectories for each of {len(starts)} pairs "
             f"({time.perf_counter() - t0:.1f} s)")
    return np.concatenate(parts, axis=1).astype(np.float32)


COMMON_FIELDS = ("gt_weight", "n_values", "n_full", "seeds", "seed_base", "n_test_states", "n_test_pairs",
                 "n_test_samples", "demo_noise", "planner")
PARTS: dict[str, tuple[str, ...]] = {
    "ground_truth": (),
    "ferl": ("teacher", "trace_pool", "features", "feature_spaces", "maxent"),
    "ferl_gt": ("maxent",),
    "meirl": ("deep",),
    "shallow": ("shallow_k", "shallow_seeds", "shallow_n_values", "maxent"),
}
"""The separately stored (and resumable) parts of a task, with the config fields each depends on
besides ``COMMON_FIELDS`` (test set, demonstrations and planner)."""


def fingerprint(config: OfflineConfig, part: str | None = None, task: str | None = None) -> str:
    """A short hash of the configuration (all of it, or what one part of one task depends on)."""
    d = config.to_dict()
    if part is not None:
        extra = ("demonstrator", "human_demo") if config.demonstrator != "exact" else ()  # exact: as before
        d = {"part": part, "task": task, **{k: d[k] for k in COMMON_FIELDS + extra + PARTS[part]}}
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def samples_key(config: OfflineConfig) -> str:
    """A hash of the config fields the test samples depend on (their cache file name): not the seeds,
    N or methods of the runs, so every run of the same test set reuses them."""
    d = config.to_dict()
    keep = {k: d[k] for k in ("seed_base", "n_test_states", "n_test_pairs", "n_test_samples", "planner")}
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16]


def part_file(out: Path, task: str, part: str) -> Path:
    return out / "tasks" / f"{task}_{part}.json"


def load_part(out: Path | None, task: str, part: str, config: OfflineConfig) -> dict[str, Any] | None:
    """A stored part of a task whose fingerprint matches ``config``, else None."""
    if out is None or not part_file(out, task, part).exists():
        return None
    saved = json.loads(part_file(out, task, part).read_text())
    return saved if saved.get("fingerprint") == fingerprint(config, part, task) else None


def _save_part(out: Path | None, task: str, part: str, config: OfflineConfig, content: dict[str, Any]) -> dict[str, Any]:
    content = jsonable({"task": task, "part": part, "fingerprint": fingerprint(config, part, task), **content})
    if out is not None:
        common.write_json(part_file(out, task, part), content, indent=None)
    return content


def prepare_task(task: str, config: OfflineConfig, test: TestSet, progress: Progress) -> dict[str, Any]:
    """What every part of a task needs: its demonstrations and the ground truth's plan of the test pairs."""
    torch.set_num_threads(1)
    gt = gt_reward(task, config)
    t0 = time.perf_counter()
    demos = make_demos(task, config, progress)
    gt_plan = plan(test.starts, test.goals, gt.cost, DEFAULT_SCENE.objects.copy(), config.planner)
    ground_truth = {"weights": gt.weights.tolist(), "features": list(TASKS[task]),
                    "gt_plan_cost_mean": float(gt_plan.cost.mean()), **evaluate_probability(gt, gt_plan.states, test)}
    return {"demos": demos, "gt_plan": gt_plan, "ground_truth": ground_truth, "seconds": time.perf_counter() - t0}


def run_task(task: str, config: OfflineConfig, test: TestSet, features: dict[tuple[str, int, int], Any],
             out: Path | None, progress: Progress, resume: bool = False, only: Sequence[str] | None = None,
             prepared: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything of one task: demonstrations, FERL, ME-IRL, metrics, shallow baseline.

    Returns ``{"task", "ground_truth", "runs", "timings_s"}``. With ``out`` each part (ground truth,
    ferl, meirl, shallow) is also written to ``out/tasks/<task>_<part>.json`` with the fingerprint of
    the config fields it depends on; with ``resume`` such stored parts are reused. ``only``: just
    these parts (the others are another job's); ``prepared``: :func:`prepare_task`'s result.
    """
    torch.set_num_threads(1)
    t_idx = list(TASKS).index(task)
    wanted = set(PARTS) if only is None else set(only) | {"ground_truth"}
    skipped = {"runs": [], "seconds": 0.0}
    parts = {p: (load_part(out, task, p, config) if resume else None) if p in wanted else skipped for p in PARTS}
    for p, saved in parts.items():
        if saved is not None and saved is not skipped:
            progress(f"{TITLES[task]} {p}: reused from {part_file(out, task, p)}")
    if all(v is not None for v in parts.values()):
        return {"task": task, "ground_truth": parts["ground_truth"]["ground_truth"],
                "runs": [r for p in PARTS if p != "ground_truth" for r in parts[p]["runs"]],
                "timings_s": {p: parts[p]["seconds"] for p in PARTS if p in wanted}}

    gt = gt_reward(task, config)
    k = len(TASKS[task])
    gt_test_cost = gt.predict_cost(test.states)
    prepared = prepared or prepare_task(task, config, test, progress)
    demos, gt_plan = prepared["demos"], prepared["gt_plan"]
    if parts["ground_truth"] is None or only is None:
        parts["ground_truth"] = _save_part(out, task, "ground_truth", config,
                                           {"ground_truth": prepared["ground_truth"], "seconds": prepared["seconds"]})
    keys = [(s, n) for s in config.seeds for n in config.n_values]

    def evaluate(method: str, results: list, k_demos: Callable[[int], int]) -> list[dict[str, Any]]:
        rows = []
        for (s, n), res in zip(keys, results):
            model = res.reward
            row: dict[str, Any] = {
                "task": task, "method": method, "seed": s, "N": n,
                "n_traces_per_feature": n if method == "ferl" else 0, "n_demos": k_demos(n),
                "reward_accuracy": reward_accuracy(model.predict_cost(test.states), gt_test_cost),
            }
            if method.startswith("ferl"):
                row["weights"] = model.weights.tolist()
                row["weight_history"] = res.weights.tolist()
            else:
                row["loss_history"] = res.losses.tolist()
            if n == config.n_full:
                row.update(full_metrics(model, gt, test, gt_plan, config.planner))
                if out is not None:
                    save_tagged_reward(out / "rewards" / f"{task}_{method}_seed{s}.reward", model, task=task, N=n)
            rows.append(row)
        progress(f"{TITLES[task]} {method}: metrics done")
        return rows

    if parts["ferl"] is None:  # FERL: learned features + k demonstrations, all (seed, N) in lockstep
        t0 = time.perf_counter()
        problems = [MaxEntProblem(tuple(features[(f, s, n)] for f in TASKS[task]), demos[(s, n)][:k],
                                  config.seed(Seed.FERL, t_idx, s, n), f"ferl {task} s{s} N{n}") for s, n in keys]
        ferl = offline_ferl_many(problems, config.maxent, progress, label=f"{TITLES[task]} FERL")
        rows = evaluate("ferl", ferl, lambda n: k)
        parts["ferl"] = _save_part(out, task, "ferl", config, {"runs": rows, "seconds": time.perf_counter() - t0})
    if parts["ferl_gt"] is None:  # FERL's reward learning on the ground-truth features (perfect features)
        t0 = time.perf_counter()
        feats = tuple(GroundTruthFeature(f) for f in TASKS[task])
        problems = [MaxEntProblem(feats, demos[(s, n)][:k], config.seed(Seed.FERL, t_idx, s, n),
                                  f"ferl_gt {task} s{s} N{n}") for s, n in keys]
        ferl_gt = offline_ferl_many(problems, config.maxent, progress, label=f"{TITLES[task]} FERL (GT features)")
        rows = evaluate("ferl_gt", ferl_gt, lambda n: k)
        parts["ferl_gt"] = _save_part(out, task, "ferl_gt", config, {"runs": rows, "seconds": time.perf_counter() - t0})
    if parts["meirl"] is None:  # deep ME-IRL: N k demonstrations
        t0 = time.perf_counter()
        dproblems = [DeepMaxEntProblem(demos[(s, n)], config.seed(Seed.MEIRL, t_idx, s, n),
                                       name=f"meirl {task} s{s} N{n}") for s, n in keys]
        meirl = deep_maxent_many(dproblems, config.deep, progress, label=f"{TITLES[task]} ME-IRL")
        rows = evaluate("meirl", meirl, lambda n: n * k)
        parts["meirl"] = _save_part(out, task, "meirl", config, {"runs": rows, "seconds": time.perf_counter() - t0})
    if parts["shallow"] is None:  # shallow baseline (App. D.2)
        t0 = time.perf_counter()
        skeys = [(s, n) for s in config.shallow_seeds for n in config.shallow_n_values]
        rows = []
        for kk in config.shallow_k:
            sproblems = [shallow_problem(demos[(s, n)], kk, config.seed(Seed.SHALLOW, t_idx, s, n, kk),
                                         f"shallow{kk} s{s} N{n}") for s, n in skeys]
            shallow = offline_ferl_many(sproblems, config.maxent, progress, label=f"{TITLES[task]} shallow K={kk}")
            for (s, n), res in zip(skeys, shallow):
                rows.append({"task": task, "method": f"shallow{kk}", "seed": s, "N": n, "K": kk, "n_demos": n * k,
                             "reward_accuracy": reward_accuracy(res.reward.predict_cost(test.states), gt_test_cost),
                             "weights": res.reward.weights.tolist()})
        parts["shallow"] = _save_part(out, task, "shallow", config, {"runs": rows, "seconds": time.perf_counter() - t0})
    timings = {p: parts[p]["seconds"] for p in PARTS if p in wanted}
    progress(f"{TITLES[task]} {'done' if only is None else ', '.join(sorted(wanted - {'ground_truth'}))} "
             f"({sum(timings.values()):.0f} s)")
    return {"task": task, "ground_truth": parts["ground_truth"]["ground_truth"],
            "runs": [r for p in PARTS if p != "ground_truth" for r in parts[p]["runs"]], "timings_s": timings}


def task_groups(tasks: Sequence[str], jobs: int) -> list[list[str]]:
    """Tasks split over ``jobs`` workers, balancing the work (about proportional to the number of features)."""
    groups: list[list[str]] = [[] for _ in range(max(1, min(jobs, len(tasks))))]
    load = [0] * len(groups)
    for t in sorted(tasks, key=lambda t: -len(TASKS[t])):
        i = int(np.argmin(load))
        groups[i].append(t)
        load[i] += len(TASKS[t])
    return [g for g in groups if g]


def _part_of(method: str) -> str:
    """The task part whose runs have this method name (shallow1, shallow2, ... -> shallow)."""
    return "shallow" if method.startswith("shallow") else method


def _worker(kind: str, payload: tuple) -> Any:
    """Entry point of the worker processes (``jobs`` > 1)."""
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    if kind == "samples":
        config, objectives = payload
        test_seed = config.seed(Seed.TEST_SAMPLES)
        return make_samples(config, objectives, test_seed, stderr_progress)
    if kind == "features":
        config, names, out, cache = payload
        return make_features(config, stderr_progress, out, cache, names)
    if kind == "prepare":
        config, task, test = payload
        return prepare_task(task, config, test, stderr_progress)
    if kind == "part":
        config, task, part, test, features, out, resume, prepared = payload
        return run_task(task, config, test, features, out, stderr_progress, resume, only=(part,), prepared=prepared)
    config, tasks, test, features, out, resume = payload
    return [run_task(t, config, test, features, out, stderr_progress, resume) for t in tasks]


def run(config: OfflineConfig = OfflineConfig(), out: str | Path | None = None,
        progress: Progress = stderr_progress, cache: str | Path | None = None, jobs: int = 1,
        resume: bool = False, executor: ExecutorConfig | None = None) -> dict[str, Any]:
    """Run the whole experiment; returns (and writes to ``out``) the results dictionary.

    ``cache``: a directory holding the trace pools between runs (the simulated teacher is slow).
    ``jobs`` > 1: test samples, features and tasks in that many worker processes (one thread each).
    ``resume``: reuse the parts of tasks already in ``out/tasks`` whose config fields are unchanged
    (e.g. rerun only FERL after changing the feature-learning settings). The Test Probability samples
    are kept in ``cache`` too. ``executor``: where the jobs run (default: ``jobs`` local processes;
    :mod:`ferl.experiments.executor`, e.g. Ray); the results do not depend on it.
    """
    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs: expected a positive integer, got {jobs!r}")
    executor = executor or ExecutorConfig(workers=jobs)
    torch.set_num_threads(1)
    flush = torch.set_flush_denormal(True)  # denormal floats in the planner's gradients cost ~25 % of its time
    try:
        return _run(config, out, progress, cache, executor, resume)
    finally:
        if flush:
            torch.set_flush_denormal(False)


def _run(config: OfflineConfig, out: str | Path | None, progress: Progress, cache: str | Path | None,
         executor: ExecutorConfig, resume: bool) -> dict[str, Any]:
    jobs = executor.workers
    out = Path(out) if out is not None else None
    cache = None if cache is None else Path(cache)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    progress(f"config: tasks {config.tasks}, N {config.n_values}, {len(config.seeds)} seeds, {jobs} job(s)"
             f"{' (quick)' if config.quick else ''}")
    variants = demo_variants(config, out)
    keys = [(v, t) for v in range(len(variants)) for t in config.tasks]
    stored = {(v, t): {p: load_part(variants[v][1], t, p, variants[v][0]) is not None for p in PARTS} if resume else {}
              for v, t in keys}
    todo = [k for k in keys if not all(stored[k].get(p, False) for p in PARTS)]
    need_features = [t for v, t in todo if not stored[(v, t)].get("ferl", False)]
    done: dict[tuple[int, str], dict[str, Any]] = {}
    pool = None
    if (jobs > 1 or executor.kind != "local") and todo:
        pool = make_executor(executor)
    try:
        t0 = time.perf_counter()
        states, starts, goals = make_test_states_and_pairs(config)
        test = TestSet(states, starts, goals, np.zeros((len(starts), 0, 2, 97), dtype=np.float32))
        names = [f for f in FEATURE_ORDER if any(f in TASKS[t] for t in need_features)]
        cached = None if cache is None else cache / f"offline_test_samples_{samples_key(config)}.npy"
        have_samples = cached is not None and cached.exists()
        if todo and have_samples:
            test.samples = np.load(cached)
            progress(f"test set: samples from the cache {cached}")
        features: dict[tuple[str, int, int], Any] = {}
        if pool is None:
            if todo and not have_samples:
                test.samples = make_samples(config, range(config.n_test_samples), config.seed(Seed.TEST_SAMPLES),
                                            progress)
            features = make_features(config, progress, out, cache, names) if names else {}
        else:
            chunks = [list(c) for c in np.array_split(np.arange(config.n_test_samples), jobs) if len(c)]
            sample_jobs = [] if have_samples else [pool.submit(_worker, "samples", (config, c)) for c in chunks]
            # with a trace cache, one job per (feature, seed): 30 even pieces keep both workers busy
            # to the end (three per-feature jobs left one idle for a third of the time); without
            # one, per feature (every job would make its feature's trace pool again)
            pieces = [(dataclasses.replace(config, seeds=(s,)), n) for s in config.seeds for n in names] \
                if cache is not None else [(config, n) for n in names]
            feature_jobs = [pool.submit(_worker, "features", (c, [n], out, cache)) for c, n in pieces]
            if sample_jobs:
                test.samples = np.concatenate([j.result() for j in sample_jobs], axis=1)
            for j in feature_jobs:
                features.update(j.result())
        if todo and cached is not None and not have_samples:
            cached.parent.mkdir(parents=True, exist_ok=True)
            np.save(cached, test.samples)
        timings["test_set_and_features"] = time.perf_counter() - t0
        progress(f"test set ({test.samples.shape[1]} samples per pair) and {len(features)} features ready")

        t0 = time.perf_counter()
        for v, t in keys:
            if (v, t) not in todo:
                done[(v, t)] = run_task(t, variants[v][0], test, features, variants[v][1], progress, resume=True)
        if pool is None:
            for v, task in todo:
                done[(v, task)] = run_task(task, variants[v][0], test, features, variants[v][1], progress, resume)
        else:  # per (demonstrator, task): prepare (demonstrations, ground truth), then its parts as separate jobs, longest first
            prep = {(v, t): pool.submit(_worker, "prepare", (variants[v][0], t, test)) for v, t in todo}
            order = ("meirl", "shallow", "ferl", "ferl_gt")
            part_jobs = []
            for part in order:
                for v, t in sorted(todo, key=lambda k: -len(TASKS[k[1]])):
                    feats = {k: f for k, f in features.items() if k[0] in TASKS[t]} if part == "ferl" else {}
                    part_jobs.append(((v, t), part, feats))
            prepared = {k: f.result() for k, f in prep.items()}
            futures = [(k, pool.submit(_worker, "part", (variants[k[0]][0], k[1], part, test, feats, variants[k[0]][1],
                                                         resume, prepared[k])))
                       for k, part, feats in part_jobs]
            pieces: dict[tuple[int, str], list[dict[str, Any]]] = {k: [] for k in todo}
            for k, f in futures:
                pieces[k].append(f.result())
            for k in todo:
                runs_by_part = {}
                timing: dict[str, float] = {}
                for piece in pieces[k]:
                    timing.update(piece["timings_s"])
                    for r in piece["runs"]:
                        runs_by_part.setdefault(_part_of(r["method"]), []).append(r)
                done[k] = {"task": k[1], "ground_truth": pieces[k][0]["ground_truth"],
                           "runs": [r for p in PARTS if p != "ground_truth" for r in runs_by_part.get(p, [])],
                           "timings_s": timing}
        timings["tasks"] = time.perf_counter() - t0
    finally:
        if pool is not None:
            pool.shutdown()

    runs = [{**r, "method": r["method"] + variants[v][2], "demonstrator": variants[v][0].demonstrator}
            for v, t in keys for r in done[(v, t)]["runs"]]
    timings["total"] = time.perf_counter() - t_start
    results = {
        "experiment": "offline",
        "description": "Offline FERL vs deep ME-IRL (Sec. 7.1) and shallow random-feature ME-IRL (App. D.2)",
        "config": config.to_dict(),
        "fingerprint": fingerprint(config),
        "jobs": jobs,
        "executor": executor.to_dict(),
        "ground_truth": {t: done[(0, t)]["ground_truth"] for t in config.tasks},
        "runs": runs,
        "summary": summarise(runs, config),
        "timings_s": {**timings, "per_task": {f"{t}{variants[v][2]}": done[(v, t)]["timings_s"] for v, t in keys}},
    }
    results = jsonable(results)
    if out is not None:
        common.write_results(out, results, lambda r: make_figures(r, out, test))
        write_atomic(out / "results.md", (format_table(results) + "\n\n" + "\n".join(hypotheses(results)) + "\n").encode())
        progress(f"wrote {out / 'results.json'} and {len(results['figures'])} figures ({timings['total']:.0f} s in all)")
    return results


def demo_variants(config: OfflineConfig, out: Path | None) -> list[tuple[OfflineConfig, Path | None, str]]:
    """(config, output folder, method suffix) per demonstrator of the run: ``both`` -> exact in ``out``,
    human in ``out/human-demos`` (its methods ``<method>_human``)."""
    sub = None if out is None else out / "human-demos"
    if config.demonstrator == "both":  # the shallow baseline (App. D.2) with the exact demonstrations only
        return [(dataclasses.replace(config, demonstrator="exact"), out, ""),
                (dataclasses.replace(config, demonstrator="human", shallow_k=()), sub, "_human")]
    return [(config, out if config.demonstrator == "exact" else sub, "" if config.demonstrator == "exact" else "_human")]


def summarise(runs: list[dict[str, Any]], config: OfflineConfig) -> dict[str, Any]:
    """task -> method -> metric -> N -> {mean, se, n} over seeds."""
    out: dict[str, Any] = {}
    for task in config.tasks:
        mine = [r for r in runs if r["task"] == task]
        out[task] = {m: common.metric_summary([r for r in mine if r["method"] == m])
                     for m in sorted({r["method"] for r in mine})}
    return out


# ---------------------------------------------------------------------------------------------
# Figures (the paper's style, :mod:`ferl.experiments.plotting`: FERL orange, ME-IRL grey; App. D.2:
# shallow variants in shades of grey, deep ME-IRL blue; mean and standard error over seeds)


def _values(runs: list[dict[str, Any]], task: str, method: str, metric: str, n: int) -> list[float]:
    return [r[metric] for r in runs if r["task"] == task and r["method"] == method and r["N"] == n and metric in r]


def make_figures(results: dict[str, Any], out: Path, test: TestSet | None = None) -> list[str]:
    tasks, runs, cfg = results["config"]["tasks"], results["runs"], results["config"]
    files: list[str] = []
    main = [(m, label, color) for m, label, color in
            (("ferl", "FERL", ORANGE), ("ferl_gt", "FERL, GT features", YELLOW), ("meirl", "ME-IRL", GREY),
             ("ferl_human", "FERL, human-like demos", "#b35806"), ("meirl_human", "ME-IRL, human-like demos", BLUE))
            if any(r["method"] == m for r in runs)]

    def values(task: str, method: str, metric: str, n: int) -> list[float]:
        return _values(runs, task, method, metric, n)

    # Reward Accuracy vs N (Fig. offline_FERL_Cost_MSE)
    reward_accuracy_figure(out / "reward_accuracy.png", tasks, TITLES, main, values,
                           lambda task, m: sorted({r["N"] for r in runs if r["task"] == task and r["method"] == m}),
                           "N (traces per feature / demos per feature)")
    files.append("reward_accuracy.png")

    # Behavior Accuracy and Test Probability at N = n_full (Figs. offline_InducedTrajectories, offlineFERL_Probabilities)
    n_full = cfg["n_full"]
    method_bars_figure(out / "behavior_accuracy.png", tasks, TITLES, main, values, "behavior_accuracy", n_full,
                       "Behavior Accuracy", "reward ratio to GT (1 = GT)", reference=1.0, fit_ylim=True)
    method_bars_figure(out / "test_probability.png", tasks, TITLES, main, values, "test_probability", n_full,
                       "Test Probability", "P(GT-optimal trajectory)")
    files += ["behavior_accuracy.png", "test_probability.png"]

    # Shallow vs deep ME-IRL (App. D.2, Fig. random_vs_MEIRL_MSE)
    ks = cfg["shallow_k"]
    if ks:
        from matplotlib import cm  # matplotlib (an optional dependency) only when drawing

        shades = [cm.Greys(v) for v in np.linspace(0.35, 0.9, len(ks))]
        fig, axes = panel_grid(len(tasks), ncols=3, panel_size=(3.4, 2.8), title="Shallow (random features) vs deep ME-IRL")
        shallow_ns = sorted({r["N"] for r in runs if r["method"].startswith("shallow")})
        for ax, task in zip(axes, tasks):
            if len(shallow_ns) == 1:  # one data size: bars per variant
                n = shallow_ns[0]
                plot_bars(ax, [f"{kk} random" for kk in ks] + ["deep"],
                          [_values(runs, task, f"shallow{kk}", "reward_accuracy", n) for kk in ks]
                          + [_values(runs, task, "meirl", "reward_accuracy", n)], colors=shades + [BLUE])
                style_panel(ax, f"{TITLES[task]} (N = {n})", ylabel="MSE", integer_x=False)
                continue
            for kk, color in zip(ks, shades):
                m = f"shallow{kk}"
                ns = sorted({r["N"] for r in runs if r["task"] == task and r["method"] == m})
                plot_curve(ax, ns, [_values(runs, task, m, "reward_accuracy", n) for n in ns],
                           label=f"shallow, {kk} random", color=color, marker="s")
            ns = sorted({r["N"] for r in runs if r["task"] == task and r["method"] == "meirl"})
            plot_curve(ax, ns, [_values(runs, task, "meirl", "reward_accuracy", n) for n in ns], label="deep ME-IRL",
                       color=BLUE)
            style_panel(ax, TITLES[task], xlabel="N (demos per feature)", ylabel="MSE")
            ax.legend(fontsize=6)
        save_figure(fig, out / "shallow_vs_deep.png")
        files.append("shallow_vs_deep.png")

    # Qualitative comparison (Fig. OfflineVisualComparison): rewards of GT, FERL, ME-IRL at test states
    if test is not None and (out / "rewards").exists():
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # optional dependency: only when drawing
        from matplotlib.figure import Figure

        seed0 = cfg["seeds"][0]
        pts = test.states[test.states[:, 90] > -0.1016][:3000]  # states above the table
        fig = Figure(figsize=(10.5, 3.2 * len(tasks)))
        sc = None
        for i, task in enumerate(tasks):
            models = [("GT", gt_reward(task, OfflineConfig()))]
            for m, label in (("ferl", "FERL"), ("meirl", "ME-IRL")):
                path = out / "rewards" / f"{task}_{m}_seed{seed0}.reward"
                if path.exists():
                    models.append((label, load_reward(path)))
            for j, (label, model) in enumerate(models):
                ax = fig.add_subplot(len(tasks), 3, 3 * i + j + 1, projection="3d")
                c = model.predict_cost(pts)
                r = 1.0 - (c - c.min()) / max(c.max() - c.min(), 1e-12)  # normalised reward
                sc = ax.scatter(pts[:, 88], pts[:, 89], pts[:, 90], c=r, s=2, cmap="viridis", vmin=0, vmax=1)
                ax.set_title(f"{TITLES[task]}: {label}", fontsize=9)
                ax.tick_params(labelsize=6)
        if sc is not None:
            fig.colorbar(sc, ax=fig.axes, shrink=0.5, label="normalised reward")
        FigureCanvasAgg(fig)
        fig.savefig(out / "reward_visual.png", dpi=110)
        files.append("reward_visual.png")
    return files


# ---------------------------------------------------------------------------------------------
# Command line (discovered by ``ferl experiment``)


def register_experiment(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("offline", help="offline FERL vs deep ME-IRL (Sec. 7.1) + shallow baseline (App. D.2)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny smoke settings (about a minute; not for conclusions)")
    p.add_argument("--out", default="results/offline", help="output directory (default: results/offline)")
    p.add_argument("--seeds", type=int, help="number of seeds (default: 10, quick: 2)")
    p.add_argument("--tasks", help=f"comma-separated subset of {','.join(TASKS)}")
    p.add_argument("--n-values", help="comma-separated N of the sweep (default 2,3,...,10; must contain 10)")
    p.add_argument("--teacher", choices=TEACHERS, help="trace teacher (default: expert, quick: oracle; novice: the "
                   "user study's non-experts, H10)")
    p.add_argument("--demonstrator", choices=DEMONSTRATORS + ("both",),
                   help="demonstrations of FERL and ME-IRL: exact planner optima (default), human-like (a person on "
                        "the robot), or both side by side")
    common.add_cache_option(p)
    p.add_argument("--feature-spaces", metavar="F=SPACE,...",
                   help="per-feature input spaces of FERL's features, e.g. laptop=rel-objects,proxemics=rel-objects "
                        "(default: --space for all)")
    common.add_method_options(p)
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2, as features and online; 1: in this process)")
    add_executor_options(p)
    p.add_argument("--resume", action="store_true", help="reuse finished tasks in --out/tasks of the same config")
    p.add_argument("--replot", action="store_true", help="only redraw the figures of --out from its results.json")
    p.set_defaults(func=_cli)


def replot(out: str | Path) -> list[str]:
    """Redraw the figures of a finished run from its ``results.json`` (and saved rewards)."""
    out = Path(out)
    path = out / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"--replot: no results.json in {out}")
    results = json.loads(path.read_text())
    cfg = results["config"]
    seed = seed32(int(cfg["seed_base"]), Seed.TEST_STATES) % 2**31
    states = test_states(cfg["n_test_states"], seed=seed, scene=DEFAULT_SCENE)
    empty = np.zeros((0, 7))
    files = make_figures(results, out, TestSet(states, empty, empty, np.zeros((0, 0, 2, 97))))
    results["figures"] = files
    common.write_json(path, results)
    return files


def _cli(args: argparse.Namespace) -> int:
    if args.replot:
        print("\n".join(replot(args.out)))
        return 0
    config = OfflineConfig.quick_config() if args.quick else OfflineConfig()
    changes: dict[str, Any] = {}
    seeds = common.seed_count(args)
    if seeds is not None:
        changes["seeds"] = seeds
        changes["shallow_seeds"] = tuple(s for s in config.shallow_seeds if s < args.seeds) or (0,)
    if args.tasks:
        changes["tasks"] = tuple(OLD_TASK_NAMES.get(n, n) for n in common.comma_names(args.tasks))
    if args.n_values:
        changes["n_values"] = common.comma_ints(args.n_values, "--n-values")
    if args.teacher:
        changes["teacher"] = args.teacher
    if args.demonstrator:
        changes["demonstrator"] = args.demonstrator
    if args.feature_spaces:
        pairs = [item.split("=", 1) for item in args.feature_spaces.split(",") if item.strip()]
        if any(len(p) != 2 for p in pairs):
            raise ValueError(f"--feature-spaces: expected F=SPACE,..., got {args.feature_spaces!r}")
        changes["feature_spaces"] = tuple((f.strip(), s.strip()) for f, s in pairs)
    changes.update(common.method_changes(args, config))
    if changes:
        config = dataclasses.replace(config, **changes)
    results = run(config, args.out, cache=common.cache_option(args.cache), jobs=args.jobs, resume=args.resume,
                  executor=executor_from_args(args, args.jobs))
    print(format_table(results))
    print("\n".join(hypotheses(results)))
    return 0


def hypotheses(results: dict[str, Any]) -> list[str]:
    """H9 (expert or oracle features) or H10 (simulated novice features) on these runs, with each
    demonstrator: FERL and ME-IRL always learn from the same demonstrator."""
    teacher = results["config"]["teacher"]
    h, who = ("H10", "non-expert (simulated novice)") if teacher == "novice" else ("H9", f"{teacher}")
    return common.comparison_lines(results, h, f"offline FERL with {who} features vs deep ME-IRL", TITLES,
                                   (("ferl", "meirl", "exact demos"), ("ferl_human", "meirl_human", "human-like demos")))


def format_table(results: dict[str, Any]) -> str:
    """A plain-text table of the summary (means over seeds)."""
    return common.summary_table(results, TITLES, (16, 15, 44))
