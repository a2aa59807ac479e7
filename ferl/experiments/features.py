"""``ferl experiment features``: feature learning quality vs data (Sec. 5.1, Fig. 7, App. B.3) and a
generalisation study of input spaces.

Study ``mse`` (the paper's Fig. 7 / Fig. B.3 on the 36-D raw state): for every feature (table,
coffee, laptop, proxemics, between objects, test laptop location), every N in 1..10 and 10 random
subsets of N traces from a pool (20 traces per feature, 40 for between objects and test laptop
location, as in the paper), learn the feature (Alg. 1, :func:`ferl.features.training.learn_feature`)
on 36d without (``36d``) and with (``auto``) the subspace heuristic of App. B.3, and measure
MSE_norm (:mod:`ferl.features.evaluation`) on 10,000 test states (joints uniform in [0, 2pi), the
feature's scene; test laptop location: the laptop at a position no training trace used).
Sources: ``sim`` = the simulated expert (:mod:`ferl.teach`), ``real`` = the published traces
(laptop, coffee, proxemics), ``novice`` (``--teacher novice``) = the simulated non-experts of the user
study (:mod:`ferl.teach.novice`; table, laptop, proxemics, human): subset k of every N is the first N
traces of novice k (one person gives all traces of a feature, as in Sec. 5.1.2), and the tables give
the verdict on H4 beside the expert.

Study ``generalisation``: at N = 10 (``study_subsets`` subsets), input spaces compared: the
paper's 36d, its heuristic (``auto``), the hand-picked small subspace of each feature
(``oracle``: 27d table, 9d coffee, 6d-laptop, 6d-human, 9d-objects), object-relative spaces of
:mod:`ferl.features.spaces` (``rel-objects``, ``ee-rel``, ``36d+rel``) and ``cv``: a space chosen
by cross-validation over held-out traces (:mod:`ferl.features.selection`, the library's default). Measured: MSE_norm on the
test states, ranking accuracy on the pool's held-out traces (against trace order and against the
ground truth) and, for test laptop location, MSE_norm at laptop positions seen in training vs
positions no trace used.

Study ``default``: the generalisation study's jobs on 36d, 27d and ``cv`` only (``cv`` is what
``ferl feature learn`` uses by default, :mod:`ferl.features.selection`), with the all-zero
predictor's MSE_norm beside them: mean, s.e. and held-out ranking accuracy per feature and source,
and MSE_norm at laptop positions never seen in training.

Everything stochastic derives from ``--seed``: trace pools, subsets, network seeds, test states.
Output (``--out``, default ``results/features/<UTC time>``): ``results.json`` (config with seed,
every run, summaries, timings), ``results.md`` (tables), PNG figures. Simulated trace pools are
cached under ``--cache``. Runs are spread over ``--jobs`` processes (one torch thread each).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ferl.experiments import common
from ferl.experiments.executor import ExecutorConfig, add_executor_options, executor_from_args, make_executor
from ferl.experiments import plotting as P
from ferl.features.evaluation import mse_norm, normalise01, normalise_truth, random_predictions, spearman
from ferl.features.ground_truth import NORMALISERS, canonical_name, ground_truth
from ferl.features.learned import LearnedFeature
from ferl.features.lockstep import run_lockstep
from ferl.features.network import make_net
from ferl.features.pairs import NoTuples
from ferl.features.spaces import input_space, space_names
from ferl.features.selection import ranking_accuracy  # noqa: F401 - the experiment's metric, re-exported
from ferl.features.traces import FeatureTrace
from ferl.features.training import CV_CANDIDATES, TrainConfig, learn_feature
from ferl.fileio import write_atomic
from ferl.io.dataset import read_dataset_traces
from ferl.jsonable import jsonable
from ferl.progress import Progress, progress_printer
from ferl.seeding import Learning, derive_seed, seed31
from ferl.seeding import Features as Seed
from ferl.teach import HELD_OUT_LAPTOP
from ferl.teach.expert import TEACHER_VERSION, expert_traces
from ferl.teach.motion import monotone_fraction
from ferl.teach.novice import NOVICE_FEATURES, NOVICE_VERSION, novice_traces
from ferl.world.sampling import test_states
from ferl.world.scene import BETWEEN_OBJECTS_SCENE, DEFAULT_SCENE, LAPTOP_MOVING, Scene

FEATURES = ("table", "coffee", "laptop", "proxemics", "between_objects", "test_laptop_location")
TITLES = {"table": "table", "coffee": "coffee", "laptop": "laptop", "proxemics": "proxemics",
          "between_objects": "between objects", "test_laptop_location": "test laptop location", "human": "human"}
ORDER = FEATURES + ("human",)
"""Display order of every feature the experiment accepts."""
REAL_FEATURES = ("laptop", "coffee", "proxemics")
"""Features with published traces (``traces_<feature>.p``)."""
SOURCES = ("sim", "real")
"""The default sources; ``novice`` is added by ``--teacher novice``."""
ALL_SOURCES = SOURCES + ("novice",)
VARIANTS = ("36d", "auto", "cv")
"""Input spaces the mse study can sweep N with: the paper's 36d and App. B.3 heuristic, and the
library's default cv (``--variants 36d,auto,cv``)."""
PAPER_VARIANTS = ("36d", "auto")
STUDIES = ("mse", "generalisation", "default", "all")
ORACLE = {"table": "27d", "coffee": "9d", "laptop": "6d-laptop", "test_laptop_location": "6d-laptop",
          "proxemics": "6d-human", "human": "6d-human", "between_objects": "9d-objects"}
"""The hand-picked subspace per feature (the paper's separate subspaces, App. B.3 / D.1)."""
STUDY_SPACES = ("36d", "auto", "oracle", "rel-objects", "ee-rel", "36d+rel", "cv")
DEFAULT_STUDY_SPACES = ("36d", "27d", "cv")
"""Study ``default``: the default space (``cv``) against the paper's 36d and 27d (the generalisation
study's jobs, these spaces only)."""
UNSEEN_LAPTOPS = (2, 8, 13, 16, 19, 27)
"""Indices into LAPTOP_MOVING never used for training in the unseen-position study (plus the held-out
L26 of :data:`ferl.teach.HELD_OUT_LAPTOP`): spread over the table area."""
stderr_progress = progress_printer("features")


@dataclass(frozen=True)
class FeatureExperimentConfig:
    """Settings of ``ferl experiment features`` (defaults: the full run)."""

    features: tuple[str, ...] = FEATURES
    sources: tuple[str, ...] = SOURCES
    study: str = "mse"
    """``mse`` (Fig. 7 / B.3), ``generalisation``, ``default`` (the generalisation study on
    :data:`DEFAULT_STUDY_SPACES`: what ``ferl feature learn`` gives by default) or ``all``."""
    n_values: tuple[int, ...] = tuple(range(1, 11))
    subsets: int = 10
    """Random trace subsets per N (the paper's 10 'seeds')."""
    variants: tuple[str, ...] = PAPER_VARIANTS
    pool: int = 20
    pool_large: int = 40
    """Pool size of between objects and test laptop location."""
    n_test: int = 10000
    test_kind: str = "paper"
    """``paper``: joints uniform in [0, 2pi) (REFERENCE_NOTES §3); ``realistic``: limits + collisions."""
    n_random: int = 10
    """Untrained networks of the MSE_norm baseline."""
    train: TrainConfig = field(default_factory=TrainConfig)
    seed: int = 0
    study_n: int = 10
    study_subsets: int = 5
    study_spaces: tuple[str, ...] = STUDY_SPACES
    cv_candidates: tuple[str, ...] = CV_CANDIDATES
    rank_margin: float = 0.05
    """Ground-truth ranking accuracy counts pairs whose normalised truth differs by more than this."""
    workers: int = 2
    lockstep: int = 1
    """Trainings run together by the lockstep trainer (:mod:`ferl.features.lockstep`) per batch of
    jobs (same steps as one at a time, up to float rounding); 1: one at a time (default: on the 2-core
    CPU the compiled single trainer is 2.2x the lockstep one, docs/results.md; use it with
    ``--device cuda``)."""
    device: str = "cpu"
    """Device of the lockstep trainer (``cpu``, ``cuda``)."""
    quick: bool = False

    def __post_init__(self) -> None:
        for f in self.features:
            if f not in ORDER:
                raise ValueError(f"features: unknown feature {f!r}; known: {list(ORDER)}")
        for s in self.sources:
            if s not in ALL_SOURCES:
                raise ValueError(f"sources: expected names from {ALL_SOURCES}, got {s!r}")
        if self.study not in STUDIES:
            raise ValueError(f"study: expected one of {STUDIES}, got {self.study!r}")
        for v in self.variants:
            if v not in VARIANTS:
                raise ValueError(f"variants: expected names from {VARIANTS}, got {v!r}")
        if not self.n_values or any(int(n) < 1 for n in self.n_values):
            raise ValueError(f"n_values: expected positive integers, got {self.n_values!r}")
        for name in ("subsets", "pool", "pool_large", "n_test", "n_random", "study_n", "study_subsets", "workers",
                     "lockstep"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        if max(self.n_values) > self.pool or self.study_n >= self.pool:
            raise ValueError(f"pool: {self.pool} traces cannot give N = {max(self.n_values)} (study N = "
                             f"{self.study_n} needs held-out traces too)")
        known = set(space_names()) | {"auto", "oracle", "cv"}
        for s in self.study_spaces + self.cv_candidates:
            if s not in known:
                raise ValueError(f"study_spaces / cv_candidates: unknown space {s!r}; known: {sorted(known)}")

    @classmethod
    def quick_config(cls, **changes: Any) -> "FeatureExperimentConfig":
        """Tiny smoke settings (about a minute; not for conclusions)."""
        base = dict(features=("table", "test_laptop_location"), sources=("sim",), n_values=(1, 4), subsets=2,
                    pool=6, pool_large=8, n_test=2000, n_random=3, study_n=4, study_subsets=1,
                    study_spaces=("36d", "auto", "rel-objects", "cv"), cv_candidates=("27d", "rel-objects"),
                    train=TrainConfig(epochs=8, heuristic_epochs=2, cv_epochs=2), workers=1, quick=True)
        base.update(changes)
        return cls(**base)

    def to_dict(self) -> dict[str, Any]:
        return jsonable(dataclasses.asdict(self))


_FEATURE_ID = {f: i for i, f in enumerate(FEATURES + ("human",))}
_SOURCE_ID = {s: i for i, s in enumerate(ALL_SOURCES)}


# ---------------------------------------------------------------------------------------------
# Data: trace pools and test sets
# ---------------------------------------------------------------------------------------------


def default_dataset_dir() -> Path:
    """The published dataset: ``$FERL_SHARED/data/ferl-dataset``, else ``<repo>/../shared/data/ferl-dataset``."""
    shared = Path(os.environ.get("FERL_SHARED", Path(__file__).resolve().parents[2].parent / "shared"))
    return shared / "data" / "ferl-dataset"


def pool_size(feature: str, config: FeatureExperimentConfig) -> int:
    return config.pool_large if feature in ("between_objects", "test_laptop_location") else config.pool


def sim_pool(feature: str, config: FeatureExperimentConfig, cache: Path | None, progress: Progress) -> list[FeatureTrace]:
    """The simulated expert's pool of traces for ``feature`` (from the cache when it has them)."""
    n = pool_size(feature, config)
    seed = seed31(config.seed, Seed.SIM_POOL, _FEATURE_ID[feature])
    folder = common.cache_folder(cache, f"features_sim_{feature}", ["features", TEACHER_VERSION, feature, seed, n])
    return common.cached_traces(folder, n, lambda: expert_traces(feature, n, seed=seed), f"simulated {feature}",
                                progress)


def novice_per_person(config: FeatureExperimentConfig) -> int:
    """Traces each simulated novice gives (enough for the largest N of either study)."""
    return max(max(config.n_values), config.study_n)


def novice_pool(feature: str, config: FeatureExperimentConfig, cache: Path | None, progress: Progress) -> list[FeatureTrace]:
    """The traces of ``max(subsets, study_subsets)`` simulated novices, person after person
    (:func:`novice_per_person` each; from the cache when it has them)."""
    n = novice_per_person(config)
    pool: list[FeatureTrace] = []
    for person in range(max(config.subsets, config.study_subsets)):
        seed = seed31(config.seed, Seed.SIM_POOL, 100 + _FEATURE_ID[feature], person)
        folder = common.cache_folder(cache, f"features_novice_{feature}", ["features", NOVICE_VERSION, feature, seed, n])
        pool += common.cached_traces(folder, n, lambda: novice_traces(feature, n, seed=seed),
                                     f"novice {person} {feature}", progress)
    return pool


def real_pool(feature: str, dataset: Path) -> list[FeatureTrace]:
    """The published traces of ``feature`` (reversed to high -> low by the importer)."""
    path = Path(dataset) / f"traces_{feature}.p"
    if not path.exists():
        raise FileNotFoundError(f"published traces not found: {path} (set --dataset or FERL_SHARED)")
    return read_dataset_traces(path, feature)


def test_scene(feature: str, laptop: tuple[float, float, float] | None = None) -> Scene:
    """The scene of a feature's test states (test laptop location: the held-out laptop L26)."""
    if feature == "between_objects":
        return BETWEEN_OBJECTS_SCENE
    if feature == "test_laptop_location":
        return DEFAULT_SCENE.with_laptop(laptop or LAPTOP_MOVING[HELD_OUT_LAPTOP])
    return DEFAULT_SCENE


@dataclass
class TestSet:
    """Test states of one feature and scene, the truth and the random baselines per space."""

    __test__ = False
    feature: str
    states: np.ndarray
    truth: np.ndarray
    n_random: int
    hidden: tuple[int, ...]
    _random: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def random(self, space: str) -> np.ndarray:
        """(n_random, n) outputs of untrained networks on ``space`` (cached)."""
        if space not in self._random:
            self._random[space] = random_predictions(space, self.states, self.hidden, self.n_random)
        return self._random[space]

    def mse_norm(self, predicted: np.ndarray, space: str) -> float:
        return mse_norm(predicted, self.truth, self.random(space))

    def random_mse_norms(self, space: str = "36d") -> list[float]:
        """MSE_norm of each untrained network (the grey baseline; mean 1 by construction)."""
        t = normalise_truth(self.truth)
        mses = np.array([np.mean((normalise01(r) - t) ** 2) for r in self.random(space)])
        return (mses / mses.mean()).tolist()


def make_test_set(feature: str, config: FeatureExperimentConfig, laptop=None) -> TestSet:
    scene = test_scene(feature, laptop)
    states = test_states(config.n_test, seed=seed31(config.seed, Seed.TEST_STATES), scene=scene, kind=config.test_kind)
    return TestSet(feature, states, ground_truth(feature, states), config.n_random, tuple(config.train.hidden))


# ---------------------------------------------------------------------------------------------
# Metrics on held-out traces
# ---------------------------------------------------------------------------------------------


def gt_ranking_accuracy(values: np.ndarray, truth: np.ndarray, margin: float) -> tuple[float, int]:
    """Fraction of in-trace pairs whose truth differs by more than ``margin`` that ``values`` order
    like the truth, and the number of such pairs."""
    v, t = np.asarray(values, float), np.asarray(truth, float)
    i, j = np.triu_indices(len(v), k=1)
    keep = np.abs(t[i] - t[j]) > margin
    if not keep.any():
        return float("nan"), 0
    agree = np.sign(v[i] - v[j])[keep] == np.sign(t[i] - t[j])[keep]
    return float(agree.mean()), int(keep.sum())


def held_out_scores(model: Any, traces: Sequence[FeatureTrace], feature: str, margin: float) -> dict[str, float]:
    """Mean trace-order and ground-truth ranking accuracy of ``model`` on ``traces``."""
    key = canonical_name(feature)
    order, gt, pairs = [], [], []
    for t in traces:
        v = model.predict(t.states)
        if t.v0 > t.vn:
            order.append(ranking_accuracy(v))
        acc, n = gt_ranking_accuracy(v, ground_truth(key, t.states) / NORMALISERS[key], margin)
        if n:
            gt.append(acc)
            pairs.append(n)
    return {"rank_order": float(np.mean(order)) if order else float("nan"),
            "rank_gt": float(np.average(gt, weights=pairs)) if gt else float("nan")}


def learn(traces: list[FeatureTrace], feature: str, space: str, config: FeatureExperimentConfig,
          seed: int) -> tuple[Any, str, dict[str, Any]]:
    """(model, input space used, record) for one training on ``space`` (any study space).

    Traces that imply no tuple (one level trace of *between objects*, N = 1) teach nothing: the
    result is the untrained network (chance level), recorded as ``untrained``.
    """
    try:
        return _learn(traces, feature, space, config, seed)
    except NoTuples as exc:
        used = ORACLE[feature] if space == "oracle" else "36d" if space in ("auto", "cv") else space
        return untrained_feature(traces, feature, used, config.train, seed), used, {"untrained": str(exc)}


def untrained_feature(traces: Sequence[FeatureTrace], feature: str, space: str, config: TrainConfig,
                      seed: int) -> Any:
    """The network ``learn_feature`` would start from, normalised on the traces' states."""
    sp = input_space(space)
    net = make_net(sp.dim, tuple(config.hidden), derive_seed(seed, Learning.INIT))
    states = np.concatenate([t.states for t in traces])
    lf = LearnedFeature(net=net, space=space, indices=sp.indices or (), normaliser=(0.0, 1.0), feature=feature, seed=seed)
    raw = lf.predict(states)
    lf.normaliser = (float(raw.min()), float(raw.max()))
    return lf


def _learn(traces: list[FeatureTrace], feature: str, space: str, config: FeatureExperimentConfig,
           seed: int) -> tuple[Any, str, dict[str, Any]]:
    name = traces[0].feature or feature
    record: dict[str, Any] = {}
    if space == "oracle":
        space = ORACLE[feature]
    train = dataclasses.replace(config.train, cv_candidates=config.cv_candidates)
    lf = learn_feature(traces, name, train, seed=seed, space=space)
    if lf.selection is not None:
        record["cv"] = {"chosen": lf.selection["chosen"], "scores": lf.selection["scores"],
                        "seconds": lf.selection["seconds"]}
    if lf.heuristic is not None:
        h = lf.heuristic
        record["heuristic"] = {k: h[k] for k in ("chosen", "losses", "ordered_losses", "equivalence_losses")}
    return lf, lf.space, record


# ---------------------------------------------------------------------------------------------
# Jobs (one training + evaluation each), run in worker processes
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    kind: str
    """``mse``, ``gen`` or ``unseen``."""
    source: str
    feature: str
    space: str
    n: int
    subset: int
    traces: tuple[int, ...]
    """Indices into the pool."""
    seed: int


_WORKER: dict[str, Any] = {}
"""Per-process state of the worker: config, pools and cached test sets (set by :func:`_init_worker`)."""


def _init_worker(config: FeatureExperimentConfig, pools: dict[tuple[str, str], list[FeatureTrace]]) -> None:
    torch.set_num_threads(1)
    _WORKER.clear()
    _WORKER.update(config=config, pools=pools, tests={})


def _test_set(feature: str, laptop=None) -> TestSet:
    key = (feature, laptop)
    tests = _WORKER["tests"]
    if key not in tests:
        tests[key] = make_test_set(feature, _WORKER["config"], laptop)
    return tests[key]


def _run_job(job: Job, trained: tuple[tuple[Any, str, dict[str, Any]], float] | None = None) -> dict[str, Any]:
    """Train (unless ``trained`` = (learn's result, seconds) is given) and evaluate one job."""
    config: FeatureExperimentConfig = _WORKER["config"]
    pool = _WORKER["pools"][(job.source, job.feature)]
    traces = [pool[i] for i in job.traces]
    t0 = time.perf_counter()
    if trained is None:
        model, used, record = learn(traces, job.feature, job.space, config, job.seed)
        t_train = time.perf_counter() - t0
    else:
        (model, used, record), t_train = trained
        t0 -= t_train
    out: dict[str, Any] = {**dataclasses.asdict(job), "space_used": used, "train_s": t_train, **record}
    if job.kind == "unseen":
        seen = sorted({tuple(t.states[0, 94:97]) for t in traces})
        unseen = [LAPTOP_MOVING[i] for i in UNSEEN_LAPTOPS + (HELD_OUT_LAPTOP,)]
        for label, positions in (("seen", seen), ("unseen", unseen)):
            vals, vals36, zero = [], [], []
            for p in positions:
                ts = _test_set(job.feature, tuple(float(v) for v in p))
                pred = model.predict(ts.states)
                vals.append(ts.mse_norm(pred, used))
                vals36.append(ts.mse_norm(pred, "36d"))
                zero.append(ts.mse_norm(np.zeros(len(pred)), "36d"))
            out[f"mse_norm_{label}"] = float(np.mean(vals))
            out[f"mse_norm_36d_{label}"] = float(np.mean(vals36))
            out[f"mse_norm_zero_{label}"] = float(np.mean(zero))
        out["seen_laptops"] = [list(p) for p in seen]
    else:
        ts = _test_set(job.feature)
        pred = model.predict(ts.states)
        out["mse_norm"] = ts.mse_norm(pred, used)
        if job.kind == "gen":
            out["mse_norm_36d"] = ts.mse_norm(pred, "36d")
            out["mse_norm_zero"] = ts.mse_norm(np.zeros(len(pred)), "36d")
            held = [t for i, t in enumerate(pool) if i not in set(job.traces)]
            out.update(held_out_scores(model, held, job.feature, config.rank_margin))
    out["total_s"] = time.perf_counter() - t0
    return out


def _subsets(config: FeatureExperimentConfig, source: str, feature: str, n: int, count: int, pool: int,
             purpose: Seed, allowed: Sequence[int] | None = None) -> list[tuple[int, ...]]:
    if source == "novice":  # subset k: the first n traces novice k gave (see novice_pool)
        per = novice_per_person(config)
        return [tuple(range(k * per, k * per + n)) for k in range(count)]
    rng = np.random.default_rng(seed31(config.seed, purpose, _SOURCE_ID[source], _FEATURE_ID[feature], n))
    idx = np.arange(pool) if allowed is None else np.asarray(allowed)
    return [tuple(sorted(rng.choice(idx, size=n, replace=False).tolist())) for _ in range(count)]


def make_jobs(config: FeatureExperimentConfig, pools: dict[tuple[str, str], list[FeatureTrace]]) -> list[Job]:
    """Every training of the requested studies; the same trace subsets for every variant / space."""
    jobs: list[Job] = []
    for (source, feature), pool in pools.items():
        if config.study in ("mse", "all"):
            for n in config.n_values:
                subsets = _subsets(config, source, feature, n, config.subsets, len(pool), Seed.MSE_SUBSETS)
                for k, subset in enumerate(subsets):
                    for variant in config.variants:
                        seed = seed31(config.seed, Seed.MSE_TRAINING, _SOURCE_ID[source], _FEATURE_ID[feature], n, k)
                        jobs.append(Job("mse", source, feature, variant, n, k, subset, seed))
        if config.study in ("generalisation", "default", "all"):
            n = config.study_n
            spaces = DEFAULT_STUDY_SPACES if config.study == "default" else config.study_spaces
            for k, subset in enumerate(_subsets(config, source, feature, n, config.study_subsets, len(pool),
                                                  Seed.GENERALISATION_SUBSETS)):
                for space in spaces:
                    seed = seed31(config.seed, Seed.GENERALISATION_TRAINING, _SOURCE_ID[source], _FEATURE_ID[feature], k)
                    jobs.append(Job("gen", source, feature, space, n, k, subset, seed))
            if feature == "test_laptop_location" and source == "sim":
                banned = {LAPTOP_MOVING[i] for i in UNSEEN_LAPTOPS}
                allowed = [i for i, t in enumerate(pool) if tuple(t.states[0, 94:97]) not in banned]
                if len(allowed) >= n:
                    for k, subset in enumerate(_subsets(config, source, feature, n, config.study_subsets,
                                                        len(pool), Seed.UNSEEN_SUBSETS, allowed)):
                        for space in spaces:
                            seed = seed31(config.seed, Seed.UNSEEN_TRAINING, k)
                            jobs.append(Job("unseen", source, feature, space, n, k, subset, seed))
    return jobs


def _run_batch(batch: list[Job]) -> list[dict[str, Any]]:
    """Train a batch of jobs together (lockstep, ``config.lockstep`` > 1) or one at a time, then evaluate each."""
    config: FeatureExperimentConfig = _WORKER["config"]
    if config.lockstep == 1 or len(batch) == 1:
        return [_run_job(job) for job in batch]
    pools = _WORKER["pools"]
    t0 = time.perf_counter()
    fns = [lambda job=job: learn([pools[(job.source, job.feature)][i] for i in job.traces], job.feature, job.space,
                                 config, job.seed) for job in batch]
    trained = run_lockstep(fns, device=config.device, max_networks=config.lockstep)
    t_train = (time.perf_counter() - t0) / len(batch)
    return [_run_job(job, trained=(t, t_train)) for job, t in zip(batch, trained)]


def batches(jobs: list[Job], size: int) -> list[list[int]]:
    """Job indices cut into lockstep batches of up to ``size``, jobs of similar size (source, feature,
    N) together, so that few networks wait for the others; the batches in decreasing order of work."""
    order = sorted(range(len(jobs)), key=lambda i: (jobs[i].source, jobs[i].feature, jobs[i].n, jobs[i].kind, i))
    groups = [order[k : k + size] for k in range(0, len(order), size)]
    # the largest first (work grows about as N^2: tuples within and between traces), so that the
    # workers finish together
    return sorted(groups, key=lambda g: -sum(jobs[i].n ** 2 for i in g))


def run_jobs(jobs: list[Job], config: FeatureExperimentConfig, pools, progress: Progress,
             executor: ExecutorConfig | None = None) -> list[dict[str, Any]]:
    """Run every job (batches of ``config.lockstep`` over ``executor``, default ``config.workers`` local
    processes), reporting one line per finished job."""
    executor = executor or ExecutorConfig(workers=config.workers)
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    t0 = time.perf_counter()

    def report(i: int, r: dict[str, Any], done: int) -> None:
        results[i] = r
        el = time.perf_counter() - t0
        eta = el / done * (len(jobs) - done)
        metric = r.get("mse_norm", r.get("mse_norm_unseen"))
        progress(f"[{done:4d}/{len(jobs)}] {r['kind']} {r['source']} {r['feature']} {r['space']}"
                 f"{'->' + r['space_used'] if r['space_used'] != r['space'] else ''} N={r['n']} #{r['subset']}: "
                 f"MSE_norm {metric:.3f} ({r['train_s']:.1f} s), eta {eta / 60:.1f} min")

    groups = batches(jobs, config.lockstep)  # the same batches for every executor and number of workers
    with make_executor(executor, init=(_init_worker, (config, pools))) as ex:
        futures = {ex.submit(_run_batch, [jobs[i] for i in g]): g for g in groups}
        done = 0
        for fut in ex.as_completed(futures):
            for i, r in zip(futures[fut], fut.result()):
                done += 1
                report(i, r, done)
    return [r for r in results if r is not None]


# ---------------------------------------------------------------------------------------------
# The experiment
# ---------------------------------------------------------------------------------------------


def pool_stats(traces: Sequence[FeatureTrace], feature: str) -> dict[str, Any]:
    """Lengths, ground-truth monotonicity and start / end values of a pool."""
    key = canonical_name(feature)
    g = [ground_truth(key, t.states) / NORMALISERS[key] for t in traces]
    mono = [monotone_fraction(v) for v, t in zip(g, traces) if t.v0 > t.vn]
    return {"n": len(traces), "lengths": [len(t) for t in traces],
            "monotone_fraction": float(np.mean(mono)) if mono else None,
            "start_truth_mean": float(np.mean([v[0] for v in g])), "end_truth_mean": float(np.mean([v[-1] for v in g])),
            "relative_values": [[t.v0, t.vn] for t in traces]}


def summarise(runs: list[dict[str, Any]], config: FeatureExperimentConfig) -> dict[str, Any]:
    """Means and standard errors per (study, source, feature, space, N)."""
    def entry(vals: list[float]) -> dict[str, Any]:
        m, se = P.mean_se(vals)
        return {"mean": m, "se": se, "values": vals}

    out: dict[str, Any] = {"mse": {}, "generalisation": {}, "unseen": {}}
    for r in runs:
        if r["kind"] == "mse":
            d = out["mse"].setdefault(r["source"], {}).setdefault(r["space"], {}).setdefault(r["feature"], {})
            d.setdefault(str(r["n"]), []).append(r)
        elif r["kind"] == "gen":
            out["generalisation"].setdefault(r["source"], {}).setdefault(r["feature"], {}).setdefault(r["space"], []).append(r)
        else:
            out["unseen"].setdefault(r["feature"], {}).setdefault(r["space"], []).append(r)
    for src in out["mse"].values():
        for var, feats in src.items():
            for f, by_n in feats.items():
                for n, rs in by_n.items():
                    e = entry([x["mse_norm"] for x in rs])
                    if var == "auto":
                        used = [x["space_used"] for x in rs]
                        e["chosen"] = {s: used.count(s) for s in sorted(set(used))}
                    by_n[n] = e
    for src in out["generalisation"].values():
        for f, spaces in src.items():
            for s, rs in spaces.items():
                used = [x["space_used"] for x in rs]
                spaces[s] = {m: entry([x[m] for x in rs]) for m in ("mse_norm", "mse_norm_36d", "rank_order", "rank_gt",
                                                                     "mse_norm_zero") if all(m in x for x in rs)}
                spaces[s]["chosen"] = {u: used.count(u) for u in sorted(set(used))}
    for f, spaces in out["unseen"].items():
        for s, rs in spaces.items():
            spaces[s] = {m: entry([x[m] for x in rs]) for m in
                         ("mse_norm_seen", "mse_norm_unseen", "mse_norm_36d_seen", "mse_norm_36d_unseen",
                          "mse_norm_zero_seen", "mse_norm_zero_unseen") if all(m in x for x in rs)}
    return out


def run(config: FeatureExperimentConfig = FeatureExperimentConfig(), out: str | Path | None = None,
        cache: str | Path | None = "results/cache/traces", dataset: str | Path | None = None,
        progress: Progress = stderr_progress, executor: ExecutorConfig | None = None) -> dict[str, Any]:
    """Run the experiment; writes ``results.json``, ``results.md`` and figures to ``out``; returns the results.

    ``executor``: where the trainings run (default: ``config.workers`` local processes; the results
    do not depend on it)."""
    executor = executor or ExecutorConfig(workers=config.workers)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    out = Path(out) if out is not None else Path("results/features") / time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache) if cache else None
    dataset = Path(dataset) if dataset else default_dataset_dir()
    progress(f"output {out}; study {config.study}; sources {','.join(config.sources)}; seed {config.seed}")
    pools: dict[tuple[str, str], list[FeatureTrace]] = {}
    skipped: list[str] = []
    for source in config.sources:
        for f in config.features:
            if source == "sim":
                pools[(source, f)] = sim_pool(f, config, cache, progress)
            elif source == "novice":
                if f not in NOVICE_FEATURES:
                    skipped.append(f"novice {f}: not a feature of the user study")
                    progress(f"skipping novice {f}: the simulated novice teaches only {list(NOVICE_FEATURES)}")
                    continue
                pools[(source, f)] = novice_pool(f, config, cache, progress)
            elif f in REAL_FEATURES:
                if not (dataset / f"traces_{f}.p").exists():
                    if "sim" in config.sources:
                        skipped.append(f"real {f}: no {dataset / f'traces_{f}.p'}")
                        progress(f"skipping real {f}: published traces not found in {dataset}")
                        continue
                    raise FileNotFoundError(f"published traces not found: {dataset / f'traces_{f}.p'} "
                                            f"(use --dataset DIR or FERL_SHARED)")
                pools[(source, f)] = real_pool(f, dataset)
                progress(f"traces: {len(pools[(source, f)])} published {f} traces from {dataset}")
    for (source, f), pool in pools.items():
        needed = max(max(config.n_values), config.study_n + 1)
        if len(pool) < needed:
            raise ValueError(f"{source} {f}: the pool has {len(pool)} traces, the experiment needs {needed}")
    t_data = time.perf_counter() - t_start
    jobs = make_jobs(config, pools)
    progress(f"{len(jobs)} trainings on {executor.workers} {executor.kind} worker(s), lockstep batches of up to "
             f"{config.lockstep}")
    t1 = time.perf_counter()
    runs = run_jobs(jobs, config, pools, progress, executor)
    t_runs = time.perf_counter() - t1
    random = {f: make_test_set(f, config).random_mse_norms("36d") for f in config.features}
    results = {
        "experiment": "features",
        "config": config.to_dict(),
        "seed": config.seed,
        "environment": {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__,
                        "cpus": os.cpu_count(), "platform": platform.platform()},
        "dataset": str(dataset) if any(s == "real" for s, _ in pools) else None,
        "skipped": skipped,
        "pools": {f"{s}/{f}": pool_stats(p, f) for (s, f), p in pools.items()},
        "random_baseline": {f: {"values": v, "mean": float(np.mean(v))} for f, v in random.items()},
        "summary": summarise(runs, config),
        "runs": runs,
        "executor": executor.to_dict(),
        "timing": {"data_s": t_data, "runs_s": t_runs, "total_s": time.perf_counter() - t_start,
                   "train_s_sum": float(sum(r["train_s"] for r in runs)), "jobs": len(runs)},
    }
    results = jsonable(results)
    common.write_results(out, results, lambda r: make_figures(r, out))
    write_atomic(out / "results.md", format_tables(results).encode())
    progress(f"done in {time.perf_counter() - t_start:.0f} s: {out / 'results.json'}, {len(results['figures'])} figures")
    return results


# ---------------------------------------------------------------------------------------------
# Figures and tables
# ---------------------------------------------------------------------------------------------


def make_figures(results: dict[str, Any], out: Path) -> list[str]:
    """PNG figures in the paper's style; returns their file names."""
    files: list[str] = []
    summary, random = results["summary"], results["random_baseline"]
    for source, variants in summary["mse"].items():
        feats = [f for f in ORDER if any(f in v for v in variants.values())]
        rows = [v for v in VARIANTS if v in variants]
        fig, axes = P.panel_grid(len(feats) * len(rows), ncols=len(feats),
                                 title=f"MSE_norm vs N ({source} traces)")
        for r, variant in enumerate(rows):
            for c, f in enumerate(feats):
                ax = axes[r * len(feats) + c]
                by_n = variants[variant].get(f, {})
                ns = sorted(int(n) for n in by_n)
                P.plot_curve(ax, ns, [by_n[str(n)]["values"] for n in ns], label="FERL")
                P.plot_random(ax, ns, random.get(f, {}).get("values", []))
                P.style_panel(ax, f"{TITLES[f]} ({'heuristic' if variant == 'auto' else '36D'})",
                              xlabel="N" if r == len(rows) - 1 else None, ylabel="MSE_norm" if c == 0 else None)
                ax.set_ylim(bottom=0.0)
        files.append(P.save_figure(fig, out / f"mse_{source}.png").name)
    gen = summary["generalisation"]
    for source, feats in gen.items():
        names = [f for f in ORDER if f in feats]
        for metric, ylabel in (("mse_norm_36d", "MSE_norm (36d random)"), ("rank_gt", "held-out rank acc. (GT)")):
            fig, axes = P.panel_grid(len(names), ncols=min(6, len(names)),
                                     title=f"N = {results['config']['study_n']}, {source}: {ylabel}")
            for ax, f in zip(axes, names):
                spaces = list(feats[f])
                P.plot_bars(ax, spaces, [feats[f][s][metric]["values"] for s in spaces])
                P.style_panel(ax, TITLES[f], ylabel=ylabel, integer_x=False)
            files.append(P.save_figure(fig, out / f"generalisation_{metric}_{source}.png").name)
    for f, spaces in summary["unseen"].items():
        names = list(spaces)
        fig, axes = P.panel_grid(2, ncols=2, title=f"{TITLES[f]}: seen vs unseen laptops")
        for ax, part in zip(axes, ("seen", "unseen")):
            P.plot_bars(ax, names, [spaces[s][f"mse_norm_36d_{part}"]["values"] for s in names])
            P.style_panel(ax, f"{part} laptop positions", ylabel="MSE_norm (36d random)", integer_x=False)
        files.append(P.save_figure(fig, out / f"unseen_positions_{f}.png").name)
    return files


RIGHT_SPACE = {"coffee": "9d"}
"""The half of 36d the heuristic should pick (App. B.3): 9d for coffee, 27d for the others."""


def _spearman(x: Sequence[float], y: Sequence[float]) -> float:
    return spearman(np.asarray(x, float), np.asarray(y, float))


def hypotheses(results: dict[str, Any]) -> list[str]:
    """Markdown lines testing H1-H3 of Sec. 5.1 and the App. B.3 heuristic claim on the runs."""
    s = results["summary"]["mse"]
    if not s:
        return []
    lines = ["## Hypotheses (Sec. 5.1.1) on these runs", "",
             "| source | variant | feature | H1: MSE_norm at max N (< 1?) | H2: Spearman(N, MSE_norm) | "
             "H3: s.e. N=1 -> max N | heuristic right subspace |", "|---|---|---|---|---|---|---|"]
    runs = [r for r in results["runs"] if r["kind"] == "mse"]
    for source, variants in s.items():
        for var, feats in variants.items():
            for f in ORDER:
                if f not in feats:
                    continue
                ns = sorted(int(n) for n in feats[f])
                lo, hi = feats[f][str(ns[0])], feats[f][str(ns[-1])]
                mine = [r for r in runs if (r["source"], r["space"], r["feature"]) == (source, var, f)]
                rho = _spearman([r["n"] for r in mine], [r["mse_norm"] for r in mine])
                h1 = f"{hi['mean']:.3f} ({'yes' if hi['mean'] + 2 * hi['se'] < 1 else 'no'})"
                right = "-"
                if var == "auto":
                    want = RIGHT_SPACE.get(f, "27d")
                    right = f"{np.mean([r['space_used'] == want for r in mine]) * 100:.0f} %"
                lines.append(f"| {source} | {var} | {TITLES[f]} | {h1} | {rho:+.2f} | {lo['se']:.3f} -> {hi['se']:.3f} | {right} |")
    return lines + [""]


def novice_hypothesis(results: dict[str, Any]) -> list[str]:
    """Markdown lines on H4 (Sec. 5.1.2: FERL learns good features from non-expert data): per feature
    and variant (the mse study's 36d/auto at the largest N, the other studies' input spaces at their N),
    the simulated novices' MSE_norm beside the simulated expert's and the random networks'. The paper's
    test: novice better than random (here: mean + 2 s.e. below the random mean) and closer to the expert
    than to random (the study found no significant expert-user difference)."""
    mse, gen = results["summary"]["mse"], results["summary"].get("generalisation", {})
    rows = []  # (variant, feature, N, novice, expert)
    for var, feats in mse.get("novice", {}).items():
        for f in ORDER:
            if f in feats:
                n = str(max(int(k) for k in feats[f]))
                rows.append((var, f, n, feats[f][n], mse.get("sim", {}).get(var, {}).get(f, {}).get(n)))
    n_gen = str(results.get("config", {}).get("study_n", "-"))
    for f in ORDER:
        for space, e in gen.get("novice", {}).get(f, {}).items():  # vs the 36d random nets, as the mse study
            m = "mse_norm_36d" if "mse_norm_36d" in e else "mse_norm"
            rows.append((space, f, n_gen, e.get(m), gen.get("sim", {}).get(f, {}).get(space, {}).get(m)))
    if not rows:
        return []
    lines = ["## H4 (Sec. 5.1.2): features from simulated non-experts (novice) beside the expert (sim)", "",
             "| variant | feature | N | expert | novice | random | novice < random? | closer to expert than random? | H4 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for var, f, n, nov, exp in rows:
        if not nov:
            continue
        rnd = results["random_baseline"].get(f, {}).get("mean", 1.0)
        better = nov["mean"] + 2 * nov["se"] < rnd
        closer = exp is not None and (nov["mean"] - exp["mean"]) < (rnd - nov["mean"])
        verdict = "yes" if better and closer else ("partly" if better else "no")
        lines.append(f"| {var} | {TITLES[f]} | {n} | {_fmt(exp)} | {_fmt(nov)} | {rnd:.3f} | "
                     f"{'yes' if better else 'no'} | {'-' if exp is None else ('yes' if closer else 'no')} | {verdict} |")
    pools = results.get("pools", {})
    mono = {k: v.get("monotone_fraction") for k, v in pools.items() if k.split("/")[0] in ("sim", "novice", "real")}
    if mono:
        lines += ["", "Monotone steps of the ground truth along the traces: " + ", ".join(
            f"{k} {v:.2f}" for k, v in mono.items() if v is not None) + "."]
    return lines + [""]


def _fmt(e: dict[str, Any] | None) -> str:
    if not e or e.get("mean") is None:
        return "-"
    return f"{e['mean']:.3f} ± {e['se']:.3f}"


def default_table(s: dict[str, Any]) -> list[str]:
    """The default space (``cv``) on every feature and source: MSE_norm with the 36d and all-zero
    references, held-out ranking accuracy (trace order: no ground truth needed; and vs the truth)."""
    rows = []
    for source, feats in s["generalisation"].items():
        for f in ORDER:
            e = feats.get(f, {})
            if "cv" not in e:
                continue
            cv, p36 = e["cv"], e.get("36d", {})
            zero = cv.get("mse_norm_zero") or p36.get("mse_norm_zero")
            rows.append(f"| {source} | {TITLES[f]} | {_fmt(cv['mse_norm_36d'])} | {_fmt(p36.get('mse_norm_36d'))} | "
                        f"{_fmt(zero)} | {_fmt(cv['rank_order'])} | {_fmt(p36.get('rank_order'))} | "
                        f"{_fmt(cv['rank_gt'])} | {cv.get('chosen', {})} |")
    if not rows:
        return []
    return ["## The default input space (cv) on every feature (N = study N; mean ± s.e. over subsets)", "",
            "MSE_norm vs the 36d random nets (1 = untrained; all-zero = predicting 0 everywhere); held-out "
            "ranking accuracy on the pool's other traces: against the traces' order (what a person can check) "
            "and against the ground truth.", "",
            "| source | feature | cv MSE_norm | 36d MSE_norm | all-zero MSE_norm | cv held-out rank (order) | "
            "36d held-out rank (order) | cv held-out rank (truth) | cv chose |",
            "|---|---|---|---|---|---|---|---|---|", *rows, ""]


def format_tables(results: dict[str, Any]) -> str:
    """Markdown tables: MSE_norm at N = 4 and N = 10 (largest N) per feature, variant and source;
    the generalisation study; the unseen-position study."""
    s = results["summary"]
    lines = [f"# ferl experiment features (seed {results['seed']})", ""]
    if s["mse"]:
        ns = sorted({int(n) for src in s["mse"].values() for v in src.values() for f in v.values() for n in f})
        show = sorted({n for n in (4, ns[-1]) if n in ns}) or ns[-1:]
        present = [v for v in VARIANTS if any(v in src for src in s["mse"].values())]
        label = {"36d": "36D", "auto": "heuristic", "cv": "cv"}
        head = ("| source | feature | " + " | ".join(f"{label[v]} N={n}" for n in show for v in present)
                + " | heuristic chose (N=max) |")
        lines += ["## MSE_norm (mean ± s.e. over subsets; 1 = random)", "", head,
                  "|" + "---|" * (3 + len(present) * len(show))]
        for source, variants in s["mse"].items():
            for f in ORDER:
                if not any(f in v for v in variants.values()):
                    continue
                cells = []
                for n in show:
                    for var in present:
                        cells.append(_fmt(variants.get(var, {}).get(f, {}).get(str(n))))
                chose = variants.get("auto", {}).get(f, {}).get(str(ns[-1]), {}).get("chosen", {})
                lines.append(f"| {source} | {TITLES[f]} | " + " | ".join(cells) + f" | {chose or '-'} |")
        lines.append("")
    if s["generalisation"]:
        lines += [f"## Input spaces at N = {results['config']['study_n']} "
                  "(MSE_norm vs the 36d random nets / held-out ranking accuracy vs GT)", ""]
        for source, feats in s["generalisation"].items():
            spaces = list(next(iter(feats.values())))
            lines += [f"### {source}", "", "| feature | " + " | ".join(spaces) + " |", "|" + "---|" * (1 + len(spaces))]
            for f in ORDER:
                if f in feats:
                    lines.append(f"| {TITLES[f]} MSE_norm | " + " | ".join(_fmt(feats[f][sp]["mse_norm_36d"]) for sp in spaces) + " |")
                    lines.append(f"| {TITLES[f]} rank acc. | " + " | ".join(_fmt(feats[f][sp]["rank_gt"]) for sp in spaces) + " |")
            cv = {f: feats[f].get("cv", {}).get("chosen") for f in feats if "cv" in feats[f]}
            if cv:
                lines += ["", f"cv chose: {cv}"]
            lines.append("")
    lines += default_table(s)
    if s["unseen"]:
        lines += ["## Test laptop location: laptop positions seen vs unseen in training (MSE_norm vs 36d random nets)", ""]
        for f, spaces in s["unseen"].items():
            zero = next((e for e in spaces.values() if "mse_norm_zero_unseen" in e), None)
            lines += ["| space | seen | unseen |", "|---|---|---|"]
            for sp, e in spaces.items():
                lines.append(f"| {sp} | {_fmt(e['mse_norm_36d_seen'])} | {_fmt(e['mse_norm_36d_unseen'])} |")
            if zero:
                lines.append(f"| all-zero predictor | {_fmt(zero['mse_norm_zero_seen'])} | {_fmt(zero['mse_norm_zero_unseen'])} |")
        lines.append("")
    lines += hypotheses(results)
    lines += novice_hypothesis(results)
    t = results["timing"]
    lines.append(f"{t['jobs']} trainings, {t['runs_s'] / 60:.1f} min wall ({t['train_s_sum'] / 60:.1f} min of training), "
                 f"total {t['total_s'] / 60:.1f} min.")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Command line (discovered by ``ferl experiment``)
# ---------------------------------------------------------------------------------------------


def register_experiment(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("features", help="feature learning: MSE_norm vs N (Fig. 7 / B.3), input-space generalisation",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny smoke settings (about a minute; not for conclusions)")
    p.add_argument("--out", help="output directory (default: results/features/<UTC time>)")
    p.add_argument("--seed", type=int, default=0, help="base seed of everything stochastic (default 0)")
    p.add_argument("--source", choices=("sim", "real", "both"), help="trace source (default: both; quick: sim)")
    p.add_argument("--teacher", choices=("expert", "novice"), default="expert",
                   help="novice: also the simulated non-experts of the user study (source 'novice', H4) beside the "
                        "expert (default: expert only)")
    p.add_argument("--study", choices=STUDIES, help="mse (Fig. 7/B.3, default), generalisation, default (the default "
                   "input space cv against 36d and 27d on every feature) or all")
    p.add_argument("--features", help=f"comma-separated subset of {','.join(FEATURES)}")
    p.add_argument("--variants", help=f"comma-separated input spaces of the mse study, from {','.join(VARIANTS)} "
                                      "(default: 36d,auto, the paper's)")
    p.add_argument("--subsets", type=int, help="trace subsets per N of the mse study (default 10)")
    p.add_argument("--jobs", type=int, help="worker processes (default 2; quick: 1)")
    p.add_argument("--workers", type=int, dest="jobs", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old spelling of --jobs
    add_executor_options(p)
    p.add_argument("--lockstep", type=int, help="trainings run together by the lockstep trainer (default 1: one at a time; 64 with --device cuda)")
    p.add_argument("--device", choices=("cpu", "cuda"), help="device of the lockstep trainer (default cpu)")
    common.add_cache_option(p)
    p.add_argument("--dataset", help="folder of the published traces_*.p (default: $FERL_SHARED/data/ferl-dataset)")
    p.add_argument("--replot", action="store_true", help="only redraw the figures and tables of --out from its results.json")
    p.add_argument("--render", metavar="DIR", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old spelling of --replot --out DIR
    p.set_defaults(func=_cli)


def replot(out: str | Path) -> dict[str, Any]:
    """Redraw the figures and ``results.md`` of the run in ``out`` from its ``results.json``."""
    out = Path(out)
    path = out / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"--replot: no results.json in {out}")
    results = json.loads(path.read_text())
    results["figures"] = make_figures(results, out)
    common.write_json(path, results)
    write_atomic(out / "results.md", format_tables(results).encode())
    return results


def _cli(args: argparse.Namespace) -> int:
    old_render = getattr(args, "render", None)
    if args.replot or old_render:
        out = old_render or args.out
        if not out:
            raise ValueError("--replot: give the run's folder with --out DIR")
        print(format_tables(replot(out)))
        return 0
    changes: dict[str, Any] = {"seed": int(args.seed)}
    if args.source:
        changes["sources"] = SOURCES if args.source == "both" else (args.source,)
    if args.study:
        changes["study"] = args.study
    if args.teacher == "novice":
        base = changes.get("sources", ("sim",) if args.quick else SOURCES)
        changes["sources"] = tuple(dict.fromkeys(base + ("sim", "novice")))
    if args.features:
        changes["features"] = common.comma_names(args.features)
    if args.variants:
        changes["variants"] = common.comma_names(args.variants)
    if args.subsets is not None:
        changes["subsets"] = args.subsets
    if args.jobs is not None:
        changes["workers"] = args.jobs
    if args.lockstep is not None:
        changes["lockstep"] = args.lockstep
    if args.device:
        changes["device"] = args.device
    config = FeatureExperimentConfig.quick_config(**changes) if args.quick else FeatureExperimentConfig(**changes)
    results = run(config, args.out, cache=common.cache_option(args.cache), dataset=args.dataset,
                  executor=executor_from_args(args, config.workers))
    print(format_tables(results))
    return 0
