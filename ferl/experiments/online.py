"""``ferl experiment online``: online FERL from simulated physical corrections vs deep ME-IRL (Sec. 6.1).

Tasks (true cost weights (0, 10, 10) over (coffee, known, unknown), normalised ground-truth
features, cost convention of :mod:`ferl.reward.linear`; default scene):

* *Laptop Missing*: known table, unknown laptop;
* *Table Missing*: known laptop, unknown table;
* *Proxemics Missing*: known table, unknown proxemics.

**Online FERL** (Alg. 3, :class:`ferl.reward.online.OnlineFERL`) per (task, seed, N): the robot
starts with (coffee, known) at their true weights (0, 10) and a start/goal pair where its plan is
clearly worse under the true reward than the true optimum (picked per seed from candidates focused
on the unknown feature). A simulated person (:class:`SimulatedHuman`) pushes the end effector
during execution while the plan's true cost exceeds the optimum's by more than ``tolerance``:
near where the plan shows the unknown feature most in excess of the optimum, a spring force of
10-40 N along minus the unknown feature's gradient at the end effector (away from the laptop, down
to the table, away from the person) - or, where the robot over-avoids (shows less of the feature
than the optimum), along plus the gradient, back towards it - for U(0.5, 1) s or until the plan
is where the person wants it, recorded at 100 Hz as joint torques J^T F; the robot updates and
replans during the push (every ``chunk_s``). If the
confidence (Eq. 12) says no known feature explains the push, the person teaches the unknown
feature with N traces (once): learned by Alg. 1 and appended with weight 0; then the push updates
the weights (Eq. 11) and the robot replans; at most ``max_corrections`` pushes.

**Deep ME-IRL** (:mod:`ferl.reward.deep_maxent`, 2 x 128 on the 27-D raw state with the known
features (coffee, known) concatenated before the last linear + softplus layer) per (task, seed, N)
from N demonstrations optimal under the true reward, for random start/goal pairs focused on the
three features in turn.

Traces: a pool of ``trace_pool`` (20, as the published data) simulated expert traces per unknown
feature (:func:`ferl.teach.expert.expert_traces`), cached on disk (``--cache``); run (seed, N) uses
the first N of a seeded permutation of the pool. Metrics (:mod:`ferl.metrics`): Reward Accuracy
for every run; Behavior Accuracy and Test Probability at N = ``n_full`` on test start/goal pairs
shared by all tasks. Output (``--out``): ``results.json`` (config, seeds, every number per run,
every push and confidence, summaries, timings), PNG figures and the learned rewards at N =
``n_full`` under ``rewards/`` (``ferl plan --reward``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import hashlib
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ferl.experiments import common
from ferl.experiments.common import DEMONSTRATORS, TEACHERS
from ferl.experiments.executor import ExecutorConfig, add_executor_options, executor_from_args, make_executor
from ferl.experiments.evaluation import TestSet, evaluate_probability, full_metrics, mean_se, save_tagged_reward
from ferl.experiments.plotting import (
    BLUE, GREY, ORANGE, YELLOW, method_bars_figure, panel_grid, reward_accuracy_figure, save_figure, style_panel,
)
from ferl.features.traces import FeatureTrace
from ferl.features.training import TrainConfig, learn_feature
from ferl.fileio import write_atomic
from ferl.jsonable import jsonable
from ferl.metrics import reward_accuracy, sample_trajectories
from ferl.planning import PlannerConfig, plan, trajectory_cost
from ferl.progress import Progress, progress_printer
from ferl.reward.deep_maxent import DeepMaxEntConfig, DeepMaxEntProblem, deep_maxent_many
from ferl.reward.demos import HumanDemoConfig, sample_start_goal
from ferl.reward.linear import GroundTruthFeature, LinearReward
from ferl.reward.online import Decision, OnlineConfig, OnlineFERL, ee_push
from ferl.seeding import seed32
from ferl.seeding import Online as Seed
from ferl.state import EE_POSITION, make_states
from ferl.world.sampling import test_states
from ferl.world.scene import DEFAULT_SCENE

TASKS: dict[str, tuple[str, str]] = {
    "laptop": ("table", "laptop"),
    "table": ("laptop", "table"),
    "proxemics": ("table", "proxemics"),
}
"""task -> (known feature, unknown feature)."""
TITLES = {"laptop": "Laptop Missing", "table": "Table Missing", "proxemics": "Proxemics Missing"}
METHODS = ("ferl", "meirl")
stderr_progress = progress_printer("online")


# ---------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class HumanConfig:
    """The simulated person who corrects the robot (one feature at a time, as people do)."""

    stiffness: float = 150.0
    """Push force per metre of the gap to the true optimum along the push direction (N/m)."""
    force: tuple[float, float] = (10.0, 40.0)
    """A push starts when the force would reach the first value (N); the force is capped at the second."""
    stop_force: float = 5.0
    """The push ends when the force would fall below this (N): the plan is where the person wants it."""
    duration: tuple[float, float] = (0.5, 1.0)
    """Range of the push duration (s), drawn uniformly per push."""
    rate: float = 100.0
    """Recording rate of the deviations (Hz)."""
    chunk_s: float = 0.05
    """The robot updates (every sample, Eq. 11) and replans every ``chunk_s`` of a push, warm-started
    with ``OnlineConfig.replan_iterations`` iterations, and with the full planner once the push is
    over. The reference replans after every 100 Hz sample; 20 Hz with 15 iterations tracked the
    weights better than 100 Hz with 5 (bench/online_method.py, docs/results.md). It was 0.25 s:
    25 samples applied against one plan overshot the learned weight 2-4x."""
    max_corrections: int = 3
    """Pushes per task at most."""
    tolerance: float = 0.05
    """The person stops correcting when the plan's true cost is within this fraction of the optimum's."""
    lead: int = 2
    """The push starts this many waypoints before where the plan deviates most (the deformation is
    largest on the second waypoint after the push)."""

    def __post_init__(self) -> None:
        for name in ("force", "duration"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi and math.isfinite(hi)):
                raise ValueError(f"HumanConfig.{name}: expected 0 < low <= high, got {getattr(self, name)!r}")
        for name in ("stiffness", "rate", "chunk_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HumanConfig.{name}: expected a positive number, got {getattr(self, name)!r}")
        if not (self.max_corrections >= 1 and self.tolerance >= 0 and self.lead >= 0 and self.stop_force >= 0):
            raise ValueError(f"HumanConfig: expected max_corrections >= 1, tolerance, lead, stop_force >= 0, got {self!r}")


@dataclass(frozen=True)
class OnlineExperimentConfig:
    """Settings of the online experiment (defaults: the full run)."""

    tasks: tuple[str, ...] = ("laptop", "table", "proxemics")
    true_weights: tuple[float, float, float] = (0.0, 10.0, 10.0)
    """Cost weights over (coffee, known, unknown), the paper's r_true."""
    n_values: tuple[int, ...] = (1, 2, 4, 6, 8, 10)
    """N: traces (FERL) / demonstrations (ME-IRL) of the Reward Accuracy sweep (``--n-values
    1,2,3,4,5,6,7,8,9,10`` for every N; the default keeps the full run within an hour on 2 cores)."""
    n_full: int = 10
    """N of the Behavior Accuracy / Test Probability runs (must be in ``n_values``)."""
    seeds: tuple[int, ...] = tuple(range(10))
    seed_base: int = 2022
    teacher: str = "expert"
    """``expert``: simulated expert traces (:mod:`ferl.teach.expert`); ``oracle``: states of random
    configurations in decreasing order of the true feature (perfect labels, no motion; tests)."""
    trace_pool: int = 20
    """Traces per unknown feature that the runs draw from."""
    demonstrator: str = "exact"
    """ME-IRL's demonstrations: ``exact`` (planner optima under the true reward), ``human`` (the
    human-like demonstrator of :func:`ferl.reward.demos.human_demos`, a person on the physical robot as
    in the paper) or ``both`` (ME-IRL once with each; the human-demo one is ``meirl_human``).
    Online FERL learns from corrections and traces, not demonstrations."""
    human_demo: HumanDemoConfig = field(default_factory=HumanDemoConfig)
    pair_candidates: int = 12
    """Start/goal candidates per (task, seed) for the online task."""
    n_test_states: int = 10000
    n_test_pairs: int = 100
    n_test_samples: int = 100
    planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(n_inits=1))
    """One planner for the robot, demonstrations, D^w and evaluation (TrajOpt-like: one
    straight-line initialisation, 50 iterations)."""
    online: OnlineConfig = field(default_factory=OnlineConfig)
    human: HumanConfig = field(default_factory=HumanConfig)
    deep: DeepMaxEntConfig = field(default_factory=DeepMaxEntConfig)
    """Deep ME-IRL settings; its planner is replaced by ``planner``."""
    features: TrainConfig = field(default_factory=TrainConfig)
    """Feature learning (App. C.1); its input space chosen per feature by held-out traces (``cv``, the
    library's default; the paper's runs: ``27d``, ``--space 27d``)."""
    quick: bool = False

    def __post_init__(self) -> None:
        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"OnlineExperimentConfig.tasks: unknown task {t!r}; known: {sorted(TASKS)}")
        if not self.tasks:
            raise ValueError("OnlineExperimentConfig.tasks: expected at least one task")
        if not self.n_values or any(int(n) < 1 for n in self.n_values):
            raise ValueError(f"OnlineExperimentConfig.n_values: expected positive integers, got {self.n_values!r}")
        if self.n_full not in self.n_values:
            raise ValueError(f"OnlineExperimentConfig.n_full: must be one of n_values {self.n_values}, got {self.n_full}")
        if max(self.n_values) > self.trace_pool:
            raise ValueError(f"OnlineExperimentConfig.trace_pool: {self.trace_pool} traces cannot give N = {max(self.n_values)}")
        if not self.seeds:
            raise ValueError("OnlineExperimentConfig.seeds: expected at least one seed")
        if self.teacher not in TEACHERS:
            raise ValueError(f"OnlineExperimentConfig.teacher: expected one of {TEACHERS}, got {self.teacher!r}")
        if self.demonstrator not in DEMONSTRATORS + ("both",):
            raise ValueError(f"OnlineExperimentConfig.demonstrator: expected one of {DEMONSTRATORS + ('both',)}, "
                             f"got {self.demonstrator!r}")
        for name in ("n_test_states", "n_test_pairs", "n_test_samples", "pair_candidates"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"OnlineExperimentConfig.{name}: expected a positive integer, got {getattr(self, name)!r}")
        if len(self.true_weights) != 3 or any(w < 0 for w in self.true_weights):
            raise ValueError(f"OnlineExperimentConfig.true_weights: expected 3 non-negative weights, got {self.true_weights!r}")
        object.__setattr__(self, "deep", dataclasses.replace(self.deep, planner=self.planner))

    @classmethod
    def quick_config(cls) -> "OnlineExperimentConfig":
        """A smoke version (well under a minute): one task, two seeds, oracle traces, tiny settings."""
        planner = PlannerConfig(n_inits=1, iterations=15)
        return cls(tasks=("laptop",), n_values=(1, 3), n_full=3, seeds=(0, 1), teacher="oracle", trace_pool=4,
                   pair_candidates=4, n_test_states=500, n_test_pairs=3, n_test_samples=3, planner=planner,
                   online=OnlineConfig(solver_iters=20), human=HumanConfig(max_corrections=2),
                   deep=DeepMaxEntConfig(iterations=3), features=TrainConfig(space="27d", epochs=5), quick=True)

    def to_dict(self) -> dict[str, Any]:
        return jsonable(asdict(self))

    def seed(self, purpose: Seed, *key: int) -> int:
        """The seed of ``purpose`` for one run (keys: task, seed, N, ...), from ``seed_base``."""
        return seed32(self.seed_base, purpose, *key)


def task_features(task: str) -> tuple[str, str, str]:
    known, unknown = TASKS[task]
    return ("coffee", known, unknown)


def true_reward(task: str, config: OnlineExperimentConfig) -> LinearReward:
    return LinearReward.ground_truth(task_features(task), config.true_weights, objects=DEFAULT_SCENE.objects,
                                     info={"learner": "ground_truth", "task": task})


# ---------------------------------------------------------------------------------------------
# Teachers: trace pools


ORACLE = common.OracleTeacher(salt=17, pool_size=6000)
"""This experiment's oracle teacher (its historic salt and pool of candidate states)."""
oracle_traces = ORACLE.traces


def trace_pool(feature: str, config: OnlineExperimentConfig, progress: Progress,
               cache: Path | None) -> list[FeatureTrace]:
    """The pool of traces of ``feature`` (from the cache when it holds them)."""
    seed = config.seed(Seed.TRACE_POOL, ["table", "laptop", "proxemics"].index(feature))
    return common.trace_pool(feature, config.teacher, seed, config.trace_pool, ORACLE, cache, progress)


# ---------------------------------------------------------------------------------------------
# The simulated person


@dataclass(frozen=True)
class Push:
    """A push in progress: where it started, its direction and duration."""

    waypoint: int
    """Waypoint just passed when the push starts."""
    direction: np.ndarray
    """(3,) unit force direction: minus (``sign`` +1) or plus (-1) the unknown feature's gradient
    at the end effector."""
    duration_s: float
    sign: float = 1.0
    """+1: the plan shows too much of the unknown feature; -1: too little (the robot over-avoids)."""


@dataclass
class SimulatedHuman:
    """Pushes the end effector as the true reward dictates, one feature (the unknown one) at a time.

    The person compares the robot's plan with the true optimum ``optimum_q`` waypoint by waypoint:
    they push where the plan shows the unknown feature in excess of the optimum (a waypoint drawn
    with probability proportional to the excess), along minus the feature's gradient at the end
    effector (away from the laptop / the person, down to the table), with a force proportional to
    the excess in metres (a spring, ``stiffness``; capped), re-evaluated against every replanned
    trajectory during the push, until the plan is there or the push's duration is over. They stop
    correcting once the plan's true cost is within ``tolerance`` of the optimum's.
    """

    truth: LinearReward
    unknown: GroundTruthFeature
    optimum_q: np.ndarray
    """(T, 7) the true-optimal trajectory of the task."""
    optimum_cost: float
    objects: np.ndarray
    planner: PlannerConfig
    config: HumanConfig
    rng: np.random.Generator

    def __post_init__(self) -> None:
        st = torch.as_tensor(make_states(self.optimum_q, self.objects))
        self._opt_ee = st[:, EE_POSITION].numpy()
        with torch.no_grad():
            self._opt_phi = self.unknown.forward(st).numpy()

    def true_cost(self, q: np.ndarray) -> float:
        with torch.no_grad():
            return float(trajectory_cost(torch.as_tensor(q)[None], self.truth.cost, self.objects, self.planner)[0])

    def excess(self, q: np.ndarray) -> float:
        """(true cost of q - optimum) / |optimum|: how much worse the plan is than the optimum."""
        return (self.true_cost(q) - self.optimum_cost) / max(abs(self.optimum_cost), 1e-9)

    def satisfied(self, q: np.ndarray) -> bool:
        return self.excess(q) <= self.config.tolerance

    def _value_grad(self, q: np.ndarray, i: int) -> tuple[float, np.ndarray]:
        """The unknown feature at waypoint i of plan q and its gradient with respect to the EE position."""
        s = torch.as_tensor(make_states(q[i], self.objects)).requires_grad_(True)
        v = self.unknown.forward(s)
        v.backward()
        return float(v.detach()), s.grad[EE_POSITION].numpy()

    def _force(self, q: np.ndarray, waypoint: int, sign: float = 1.0) -> float:
        """Spring force (N, uncapped) at the waypoint the deformation moves most: stiffness times
        the distance (m, to first order) by which the end effector would have to move along the
        feature's gradient to show as much of it as the true optimum there. ``sign`` +1: the plan
        shows too much of the feature (pushed down the gradient: away from the laptop); -1: too
        little, the robot over-avoids (pushed up the gradient: back towards it)."""
        i = min(waypoint + 2, len(q) - 2)
        v, grad = self._value_grad(q, i)
        norm = float(np.linalg.norm(grad))
        if not norm > 0:
            return 0.0
        return self.config.stiffness * max(sign * (v - float(self._opt_phi[i])), 0.0) / norm

    def begin(self, q: np.ndarray) -> Push | None:
        """Start a push on plan ``q`` where it differs most from the optimum in the unknown feature:
        on the side (too much or too little of it) with the larger total gap, at a waypoint drawn
        with probability proportional to the gap there; or None."""
        st = torch.as_tensor(make_states(q, self.objects))
        with torch.no_grad():
            v = self.unknown.forward(st).numpy()
        last = len(q) - 3  # a push must leave a waypoint to deform before the goal
        gap = (v - self._opt_phi)[1:last + 3]  # waypoints the push would move
        excess, deficit = np.clip(gap, 0.0, None), np.clip(-gap, 0.0, None)
        sign, side = (1.0, excess) if excess.sum() >= deficit.sum() else (-1.0, deficit)
        if not side.sum() > 0:
            return None
        target = int(self.rng.choice(len(side), p=side / side.sum())) + 1
        waypoint = int(np.clip(target - self.config.lead, 0, last))
        _, grad = self._value_grad(q, min(waypoint + 2, len(q) - 2))
        if not np.linalg.norm(grad) > 0 or self._force(q, waypoint, sign) < self.config.force[0]:
            return None
        return Push(waypoint, -sign * grad / np.linalg.norm(grad), float(self.rng.uniform(*self.config.duration)), sign)

    def samples(self, q: np.ndarray, push: Push, t0: float, dt: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(waypoints (m,), joint torques (m, 7), force N) recorded from ``t0`` s into the push for one
        chunk, against the current plan ``q``; None when the push is over."""
        if t0 >= push.duration_s - 1e-9:
            return None
        t = t0 + np.arange(int(round(min(self.config.chunk_s, push.duration_s - t0) * self.config.rate))) / self.config.rate
        if len(t) == 0:
            return None
        last = len(q) - 3
        indices = np.minimum(push.waypoint + np.floor(t / dt).astype(int), last)
        f = self._force(q, int(indices[0]), push.sign)
        if f < self.config.stop_force:
            return None
        force = min(f, self.config.force[1]) * push.direction
        # a chunk's samples mostly share a waypoint: one Jacobian per distinct waypoint
        unique, where = np.unique(indices, return_inverse=True)
        torques = np.stack([ee_push(q[i], force) for i in unique])[where]
        return indices, torques, float(min(f, self.config.force[1]))


# ---------------------------------------------------------------------------------------------
# Tasks and the online runs


@dataclass(frozen=True)
class OnlineTask:
    """The start/goal pair of one (task, seed) and its reference costs."""

    start: np.ndarray
    goal: np.ndarray
    optimum_q: np.ndarray
    """(T, 7) the true-optimal trajectory."""
    optimum_cost: float
    initial_excess: float
    """How much worse (relative true cost) the plan under the known features is than the optimum."""


def make_online_tasks(task: str, config: OnlineExperimentConfig) -> dict[int, OnlineTask]:
    """Per seed: among ``pair_candidates`` pairs focused on the unknown feature, the one where the
    robot's initial plan is worst relative to the true optimum (two planner calls for all seeds)."""
    truth = true_reward(task, config)
    initial = LinearReward(truth.features[:2], np.asarray(config.true_weights[:2]), truth.objects)
    t_idx = list(TASKS).index(task)
    starts, goals = [], []
    for s in config.seeds:
        rng = np.random.default_rng(config.seed(Seed.PAIR_CANDIDATES, t_idx, s))
        a, b = sample_start_goal(config.pair_candidates, rng, DEFAULT_SCENE, focus=[truth.features[2]])
        starts.append(a)
        goals.append(b)
    a, b = np.concatenate(starts), np.concatenate(goals)
    opt = plan(a, b, truth.cost, truth.objects, config.planner)
    ini = plan(a, b, initial.cost, truth.objects, config.planner)
    with torch.no_grad():
        ini_true = trajectory_cost(torch.as_tensor(ini.q), truth.cost, truth.objects, config.planner).numpy()
    excess = (ini_true - opt.cost) / np.maximum(np.abs(opt.cost), 1e-9)
    out = {}
    for j, s in enumerate(config.seeds):
        rows = np.arange(j * config.pair_candidates, (j + 1) * config.pair_candidates)
        best = int(rows[np.argmax(excess[rows])])
        out[s] = OnlineTask(a[best], b[best], opt.q[best].copy(), float(opt.cost[best]), float(excess[best]))
    return out


def correct_once(driver: OnlineFERL, human: SimulatedHuman, q: np.ndarray, push: Push,
                 first: tuple[np.ndarray, np.ndarray, float], decision: Decision, learn: Callable[[], Any],
                 dt: float) -> tuple[np.ndarray, dict[str, Any]]:
    """Finish one push whose first chunk ``first`` was observed with ``decision``: learn a feature
    if it is missing, then per chunk update the weights and replan (later chunks are recorded
    against the new plan). Returns the final plan and a record of the push."""
    if decision.missing:
        got = learn()
        if got is not None:
            driver.add_feature(*got)
    chunk, forces, t0 = first, [], 0.0
    while chunk is not None:
        forces.append(chunk[2])
        driver.apply_correction()
        q = driver.replan(quick=True)  # during the push: warm-started, a few iterations
        t0 += human.config.chunk_s
        chunk = human.samples(q, push, t0, dt)
        if chunk is not None:
            driver.observe_correction(q, chunk[0], chunk[1], estimate=False)
    q = driver.replan()  # the push is over: the full planner (warm-started too)
    return q, {"waypoint": push.waypoint, "direction": push.direction.tolist(), "sign": push.sign,
               "duration_s": push.duration_s,
               "forces_n": forces, **decision.to_dict(), "names_after": list(driver.names),
               "weights_after": driver.weights.tolist(), "excess_after": human.excess(q)}


def run_online(task: str, seed: int, online_task: OnlineTask, pool: list[FeatureTrace],
               config: OnlineExperimentConfig, progress: Progress) -> dict[int, dict[str, Any]]:
    """Alg. 3 for every N of one (task, seed). The first push's first chunk comes before any
    learning, so the initial plan and its confidence are computed once and the driver is copied
    for each N."""
    truth = true_reward(task, config)
    known, unknown = TASKS[task]
    t_idx = list(TASKS).index(task)
    dt = config.planner.dt
    base = OnlineFERL([("coffee", truth.features[0]), (known, truth.features[1])], np.asarray(config.true_weights[:2]),
                      truth.objects, online_task.start, online_task.goal, config.online, config.planner)
    q0 = base.plan()
    human0 = SimulatedHuman(truth, truth.features[2], online_task.optimum_q, online_task.optimum_cost, truth.objects,
                            config.planner, config.human, np.random.default_rng(config.seed(Seed.HUMAN, t_idx, seed)))
    push0 = None if human0.satisfied(q0) else human0.begin(q0)
    chunk0 = None if push0 is None else human0.samples(q0, push0, 0.0, dt)
    decision0 = None if chunk0 is None else base.observe_correction(q0, chunk0[0], chunk0[1])
    order = np.random.default_rng(config.seed(Seed.TRACE_ORDER, t_idx, seed)).permutation(len(pool))
    out: dict[int, dict[str, Any]] = {}
    for n in config.n_values:
        driver, human = copy.deepcopy(base), copy.deepcopy(human0)
        taught: list[Any] = []

        def learn(n: int = n, taught: list[Any] = taught) -> tuple[str, Any] | None:
            if taught:
                return None  # the person teaches the missing feature once
            traces = [pool[i] for i in order[:n]]
            lf = learn_feature(traces, unknown, config.features, seed=config.seed(Seed.FEATURE_TRAINING, t_idx, seed, n))
            taught.append(lf)
            return (f"{unknown} (learned)", lf)

        pushes: list[dict[str, Any]] = []
        q, push, chunk, decision = q0, push0, chunk0, decision0
        while push is not None and chunk is not None and decision is not None:
            q, record = correct_once(driver, human, q, push, chunk, decision, learn, dt)
            pushes.append(record)
            push = chunk = decision = None
            if len(pushes) < config.human.max_corrections and not human.satisfied(q):
                push = human.begin(q)
                chunk = None if push is None else human.samples(q, push, 0.0, dt)
                decision = None if chunk is None else driver.observe_correction(q, chunk[0], chunk[1])
        out[n] = {
            "reward": driver.reward,
            "record": {"start": online_task.start.tolist(), "goal": online_task.goal.tolist(),
                       "initial_excess": online_task.initial_excess, "final_excess": human.excess(q),
                       "satisfied": human.satisfied(q), "detected_first_push": bool(decision0 is not None and decision0.missing),
                       "n_pushes": len(pushes), "pushes": pushes, "learned_feature": bool(taught),
                       "weights": driver.weights.tolist(), "names": list(driver.names),
                       "traces": [pool[i].name for i in order[:n]]},
        }
    first_beta = {} if decision0 is None else {k: round(v, 4) for k, v in decision0.to_dict()["confidence"].items()}
    last = out[config.n_values[-1]]["record"]
    progress(f"{TITLES[task]} seed {seed}: first push confidence {first_beta} -> "
             f"{'none' if decision0 is None else ('missing' if decision0.missing else 'explained')}; "
             f"N={config.n_values[-1]}: {last['n_pushes']} pushes, weights {np.round(last['weights'], 2).tolist()}, "
             f"excess {online_task.initial_excess:.3f} -> {last['final_excess']:.3f}")
    return out


# ---------------------------------------------------------------------------------------------
# Evaluation


def test_pairs(config: OnlineExperimentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S_test and the evaluation start/goal pairs (focused in turn on table, laptop, proxemics)."""
    states = test_states(config.n_test_states, seed=config.seed(Seed.TEST_STATES) % 2**31, scene=DEFAULT_SCENE)
    focus = [GroundTruthFeature(f) for f in ("table", "laptop", "proxemics")]
    starts, goals = sample_start_goal(config.n_test_pairs, np.random.default_rng(config.seed(Seed.TEST_PAIRS)),
                                      DEFAULT_SCENE, focus=focus)
    return states, starts, goals


def _samples_job(config: OnlineExperimentConfig, objectives: Sequence[int]) -> np.ndarray:
    """Test Probability samples of some of the objectives (all pairs): a piece of the test set."""
    _, starts, goals = test_pairs(config)
    return sample_trajectories(starts, goals, DEFAULT_SCENE.objects, config.n_test_samples, config.planner,
                               seed=config.seed(Seed.TEST_SAMPLES), objectives=objectives)


def samples_key(config: OnlineExperimentConfig) -> str:
    """A hash of the config fields the test samples depend on (their cache file name)."""
    d = config.to_dict()
    keep = {k: d[k] for k in ("seed_base", "n_test_states", "n_test_pairs", "n_test_samples", "planner")}
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16]


def make_test_set(config: OnlineExperimentConfig, progress: Progress, executor: Any = None,
                  cache: Path | None = None) -> TestSet:
    """S_test, the evaluation start/goal pairs and samples; the samples planned over ``executor``
    (pieces of the objectives; the same trajectories) and kept in ``cache``."""
    states, starts, goals = test_pairs(config)
    t0 = time.perf_counter()
    cached = None if cache is None else cache / f"online_test_samples_{samples_key(config)}.npy"
    if cached is not None and cached.exists():
        samples = np.load(cached)
        progress(f"test set: samples from the cache {cached}")
    else:
        if executor is None:
            samples = _samples_job(config, range(config.n_test_samples))
        else:
            pieces = [c.tolist() for c in np.array_split(np.arange(config.n_test_samples), 8) if len(c)]
            samples = np.concatenate(executor.map(functools.partial(_samples_job, config), pieces), axis=1)
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            np.save(cached, samples)
    progress(f"test set: {len(states)} states, {len(starts)} pairs x {config.n_test_samples} samples "
             f"({time.perf_counter() - t0:.1f} s)")
    return TestSet(states, starts, goals, samples)


def make_demos(task: str, config: OnlineExperimentConfig, progress: Progress,
               demonstrator: str = "exact") -> dict[tuple[int, int], np.ndarray]:
    """(seed, N) -> N demonstrations under the true reward, optimal (``exact``) or human-like
    (``human``), for pairs focused on the three features in turn; one planner call for all."""
    truth = true_reward(task, config)
    t_idx = list(TASKS).index(task)
    requests = [((s, n), n, config.seed(Seed.DEMO_PAIRS, t_idx, s, n)) for s in config.seeds for n in config.n_values]
    return common.make_demos(truth, requests, truth.features[::-1], config.planner, TITLES[task], progress,
                             noise_seed=config.seed(Seed.DEMO_PAIRS, t_idx, 999_999), demonstrator=demonstrator,
                             human=config.human_demo)


def meirl_methods(config: OnlineExperimentConfig) -> tuple[tuple[str, str], ...]:
    """(method, demonstrator) of the ME-IRL runs: ``meirl`` (exact demos) and/or ``meirl_human``."""
    names = {"exact": "meirl", "human": "meirl_human"}
    chosen = DEMONSTRATORS if config.demonstrator == "both" else (config.demonstrator,)
    return tuple((names[d], d) for d in chosen)


# ---------------------------------------------------------------------------------------------
# The experiment


# Jobs, each a function of its arguments only (run by any executor: ferl.experiments.executor).
MEIRL_SEEDS_PER_JOB = 10
"""Deep ME-IRL runs of a task go in lockstep (one planner call per iteration) in jobs of this many seeds
(10 seeds x 6 N in one job: 12.2-12.7 CPU s per 10 iterations against 13.6-14.5 s in two jobs of 5,
measured back to back in one process; the 30 online FERL jobs keep the other worker busy)."""


def _ground_truth_job(task: str, config: OnlineExperimentConfig, test: TestSet) -> dict[str, Any]:
    """The task's ground-truth plan of the test pairs and its metrics; the online tasks of every seed."""
    t0 = time.perf_counter()
    truth = true_reward(task, config)
    gt_plan = plan(test.starts, test.goals, truth.cost, DEFAULT_SCENE.objects.copy(), config.planner)
    ground_truth = {"features": list(task_features(task)), "weights": list(config.true_weights),
                    "gt_plan_cost_mean": float(gt_plan.cost.mean()), **evaluate_probability(truth, gt_plan.states, test)}
    t1 = time.perf_counter()
    tasks = make_online_tasks(task, config)
    return {"ground_truth": ground_truth, "gt_plan": gt_plan, "online_tasks": tasks,
            "seconds": {"ground_truth": t1 - t0, "online_ferl": time.perf_counter() - t1}}


def _row(task: str, method: str, s: int, n: int, model: Any, config: OnlineExperimentConfig,
         test: TestSet) -> dict[str, Any]:
    truth = true_reward(task, config)
    row: dict[str, Any] = {"task": task, "method": method, "seed": s, "N": n,
                           "reward_accuracy": reward_accuracy(model.predict_cost(test.states), truth.predict_cost(test.states))}
    return row


def _online_job(task: str, seed: int, online_task: OnlineTask, pool: list[FeatureTrace], config: OnlineExperimentConfig,
                test: TestSet, gt_plan: Any) -> dict[str, Any]:
    """Online FERL for one (task, seed), every N, with its metrics; returns rows and the rewards at n_full."""
    t0 = time.perf_counter()
    res = run_online(task, seed, online_task, pool, config, stderr_progress)
    t1 = time.perf_counter()
    truth = true_reward(task, config)
    rows, rewards = {}, {}
    for n, r in res.items():
        row = _row(task, "ferl", seed, n, r["reward"], config, test)
        row.update(r["record"])
        if n == config.n_full:
            row.update(full_metrics(r["reward"], truth, test, gt_plan, config.planner))
            rewards[(task, "ferl", seed)] = r["reward"]
        rows[(task, seed, n, "ferl")] = row
    return {"rows": rows, "rewards": rewards,
            "seconds": {"online_ferl": t1 - t0, "metrics": time.perf_counter() - t1}}


def _meirl_job(task: str, seeds: tuple[int, ...], config: OnlineExperimentConfig, test: TestSet,
               gt_plan: Any, method: str = "meirl", demonstrator: str = "exact") -> dict[str, Any]:
    """Deep ME-IRL (``method``, from ``demonstrator``'s demonstrations) for the given seeds of a task
    (every N, in lockstep) with its metrics."""
    t0 = time.perf_counter()
    sub = dataclasses.replace(config, seeds=tuple(seeds))
    demos = make_demos(task, sub, stderr_progress, demonstrator)
    truth = true_reward(task, config)
    t_idx = list(TASKS).index(task)
    keys = [(s, n) for s in seeds for n in config.n_values]
    problems = [DeepMaxEntProblem(demos[k], config.seed(Seed.MEIRL, t_idx, *k), truth.features[:2],
                                  f"{method} {task} s{k[0]} N{k[1]}") for k in keys]
    meirl = dict(zip(keys, deep_maxent_many(problems, config.deep, stderr_progress,
                                            label=f"{TITLES[task]} {method}")))
    t1 = time.perf_counter()
    rows, rewards = {}, {}
    for (s, n), res in meirl.items():
        row = _row(task, method, s, n, res.reward, config, test)
        row["n_demos"] = n
        row["demonstrator"] = demonstrator
        row["loss_history"] = res.losses.tolist()
        if n == config.n_full:
            row.update(full_metrics(res.reward, truth, test, gt_plan, config.planner))
            rewards[(task, method, s)] = res.reward
        rows[(task, s, n, method)] = row
    return {"rows": rows, "rewards": rewards, "seconds": {"meirl": t1 - t0, "metrics": time.perf_counter() - t1}}


def run(config: OnlineExperimentConfig = OnlineExperimentConfig(), out: str | Path | None = None,
        progress: Progress = stderr_progress, cache: str | Path | None = None,
        executor: ExecutorConfig | None = None) -> dict[str, Any]:
    """Run the whole experiment; returns (and writes to ``out``) the results dictionary.

    ``executor``: where the jobs run (default: 2 local processes): per task the ground truth, per
    (task, seed) online FERL, per (task, 5 seeds) deep ME-IRL, each with its metrics. The results do
    not depend on it."""
    torch.set_num_threads(1)
    executor = executor or ExecutorConfig()
    out = Path(out) if out is not None else None
    cache = Path(cache) if cache is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def timed(name: str, seconds: float) -> None:
        timings[name] = timings.get(name, 0.0) + seconds

    progress(f"config: tasks {config.tasks}, N {config.n_values}, {len(config.seeds)} seeds, {config.teacher} traces"
             f"{' (quick)' if config.quick else ''}; {executor.workers} {executor.kind} worker(s)")
    t0 = time.perf_counter()
    pools = {task: trace_pool(TASKS[task][1], config, progress, cache) for task in config.tasks}
    timed("traces", time.perf_counter() - t0)
    rows: dict[tuple, dict[str, Any]] = {}
    rewards: dict[tuple, Any] = {}
    ground_truth: dict[str, Any] = {}

    def collect(res: dict[str, Any]) -> None:
        rows.update(res["rows"])
        rewards.update(res["rewards"])
        for k, v in res["seconds"].items():
            timed(k, v)

    with make_executor(executor) as ex:
        t0 = time.perf_counter()
        test = make_test_set(config, progress, ex, cache)
        timed("test_set", time.perf_counter() - t0)
        chunks = [tuple(config.seeds[i : i + MEIRL_SEEDS_PER_JOB]) for i in range(0, len(config.seeds), MEIRL_SEEDS_PER_JOB)]
        gt_jobs = {ex.submit(_ground_truth_job, task, config, test): task for task in config.tasks}
        gts: dict[str, dict[str, Any]] = {}
        later = []
        for fut in ex.as_completed(gt_jobs):
            task = gt_jobs[fut]
            gts[task] = g = fut.result()
            ground_truth[task] = g["ground_truth"]
            for k, v in g["seconds"].items():
                timed(k, v)
            # the longest jobs (ME-IRL) first, then online FERL per seed
            later += [ex.submit(_meirl_job, task, c, config, test, g["gt_plan"], method, demonstrator)
                      for method, demonstrator in meirl_methods(config) for c in chunks]
            later += [ex.submit(_online_job, task, s, g["online_tasks"][s], pools[task], config, test, g["gt_plan"])
                      for s in config.seeds]
        for fut in ex.as_completed(later):
            collect(fut.result())
    for task in config.tasks:
        progress(f"{TITLES[task]} done ({time.perf_counter() - t_start:.0f} s so far)")
    methods = ("ferl",) + tuple(m for m, _ in meirl_methods(config))
    runs = [rows[(task, s, n, method)] for task in config.tasks for s in config.seeds for n in config.n_values
            for method in methods]
    if out is not None:
        for (task, method, s), model in sorted(rewards.items(), key=lambda kv: kv[0]):
            save_tagged_reward(out / "rewards" / f"{task}_{method}_seed{s}.reward", model,
                               task=task, N=config.n_full, seed=s)

    timings["total"] = time.perf_counter() - t_start
    results = jsonable({
        "experiment": "online",
        "description": "Online FERL from simulated physical corrections vs deep ME-IRL with known features (Sec. 6.1)",
        "config": config.to_dict(),
        "executor": executor.to_dict(),
        "ground_truth": ground_truth,
        "runs": runs,
        "summary": summarise(runs, config),
        "timings_s": timings,
    })
    if out is not None:
        common.write_results(out, results, lambda r: make_figures(r, out))
        write_atomic(out / "results.md", (format_table(results) + "\n\n" + "\n".join(hypotheses(results)) + "\n").encode())
        progress(f"wrote {out / 'results.json'} and {len(results['figures'])} figures")
    return results


def summarise(runs: list[dict[str, Any]], config: OnlineExperimentConfig) -> dict[str, Any]:
    """task -> method -> metric -> N -> {mean, se, n} over seeds; plus online-FERL statistics."""
    out: dict[str, Any] = {}
    for task in config.tasks:
        out[task] = {}
        for m in [m for m in METHODS + ("meirl_human",) if any(r["method"] == m for r in runs)]:
            mine = [r for r in runs if r["task"] == task and r["method"] == m]
            entry = common.metric_summary(mine, config.n_values)
            if m == "ferl":
                full = [r for r in mine if r["N"] == config.n_full]
                first = [r["pushes"][0] for r in full if r["pushes"]]
                entry["online"] = {
                    "detected_first_push": float(np.mean([r["detected_first_push"] for r in full])) if full else None,
                    "learned_feature": float(np.mean([r["learned_feature"] for r in full])) if full else None,
                    "satisfied": float(np.mean([r["satisfied"] for r in full])) if full else None,
                    "pushes": mean_se([r["n_pushes"] for r in full]),
                    "first_push_max_confidence": mean_se([max(p["confidence"].values()) for p in first]),
                    "first_push_joint_confidence": mean_se([p["joint_confidence"] for p in first if "joint_confidence" in p]),
                    "initial_excess": mean_se([r["initial_excess"] for r in full]),
                    "final_excess": mean_se([r["final_excess"] for r in full]),
                    "unknown_weight": mean_se([r["weights"][-1] for r in full if r["learned_feature"]]),
                }
            out[task][m] = entry
    return out


# ---------------------------------------------------------------------------------------------
# Figures (the paper's style, :mod:`ferl.experiments.plotting`: FERL orange, ME-IRL grey)


def _values(runs: list[dict[str, Any]], task: str, method: str, metric: str, n: int) -> list[float]:
    return [r[metric] for r in runs if r["task"] == task and r["method"] == method and r["N"] == n
            and r.get(metric) is not None]


def make_figures(results: dict[str, Any], out: Path) -> list[str]:
    config = results["config"]
    tasks, runs, n_full = config["tasks"], results["runs"], config["n_full"]
    main = tuple(m for m in (("ferl", "online FERL", ORANGE), ("meirl", "ME-IRL", GREY),
                             ("meirl_human", "ME-IRL, human-like demos", BLUE))
                 if any(r["method"] == m[0] for r in runs))
    files: list[str] = []

    def values(task: str, method: str, metric: str, n: int) -> list[float]:
        return _values(runs, task, method, metric, n)

    reward_accuracy_figure(out / "reward_accuracy.png", tasks, TITLES, main, values, lambda task, m: config["n_values"],
                           "N (traces / demonstrations)")
    method_bars_figure(out / "behavior_accuracy.png", tasks, TITLES, main, values, "behavior_accuracy", n_full,
                       f"Behavior Accuracy (N = {n_full}): reward ratio to GT", reference=1.0)
    method_bars_figure(out / "test_probability.png", tasks, TITLES, main, values, "test_probability", n_full,
                       f"Test Probability (N = {n_full})")
    files += ["reward_accuracy.png", "behavior_accuracy.png", "test_probability.png"]

    # the confidence of each feature for the first push of every seed, against epsilon
    eps = config["online"]["epsilon"]
    fig, axes = panel_grid(len(tasks), ncols=3, panel_size=(2.6, 2.6), title=f"First-push confidence (eps {eps})")
    for ax, task in zip(axes, tasks):
        firsts = [r["pushes"][0]["confidence"] for r in runs if r["task"] == task and r["method"] == "ferl"
                  and r["N"] == n_full and r["pushes"]]
        names = list(firsts[0]) if firsts else []
        for j, name in enumerate(names):
            v = np.maximum([c[name] for c in firsts], 1e-5)
            x = j + np.linspace(-0.15, 0.15, len(v))
            ax.scatter(x, v, s=12, color=(BLUE, YELLOW, ORANGE)[j % 3])
        ax.axhline(eps, color="k", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, fontsize=7)
        style_panel(ax, TITLES[task], ylabel="beta", integer_x=False)
    save_figure(fig, out / "confidence.png")
    files.append("confidence.png")

    # weights after each push (N = n_full): the learned feature's weight against the known one
    fig, axes = panel_grid(len(tasks), ncols=3, panel_size=(3.0, 2.6), title=f"Weights after each push (N = {n_full})")
    for ax, task in zip(axes, tasks):
        for r in (r for r in runs if r["task"] == task and r["method"] == "ferl" and r["N"] == n_full):
            w = [config["true_weights"][:2] + [0.0]] + [p["weights_after"] + [0.0] * (3 - len(p["weights_after"]))
                                                       for p in r["pushes"]]
            w = np.asarray(w)
            ax.plot(range(len(w)), w[:, 2], "o-", color=ORANGE, ms=3, lw=1, alpha=0.7)
            ax.plot(range(len(w)), w[:, 0], "s:", color=BLUE, ms=2, lw=0.8, alpha=0.5)
        ax.axhline(config["true_weights"][2], color="k", lw=0.8, ls="--")
        style_panel(ax, TITLES[task], xlabel="push", ylabel="weight (orange: learned, blue: coffee)")
    save_figure(fig, out / "weights.png")
    files.append("weights.png")
    return files


def hypotheses(results: dict[str, Any]) -> list[str]:
    """H6 (expert or oracle traces) or H8 (simulated novice traces) on these runs: online FERL vs deep
    ME-IRL from exact and/or human-like demonstrations."""
    teacher = results["config"]["teacher"]
    h, who = ("H8", "non-expert (simulated novice)") if teacher == "novice" else ("H6", teacher)
    return common.comparison_lines(results, h, f"online FERL with {who} features vs deep ME-IRL", TITLES,
                                   (("ferl", "meirl", "exact demos"), ("ferl", "meirl_human", "human-like demos")))


def format_table(results: dict[str, Any]) -> str:
    """A plain-text table of the summary (means over seeds), with the online-FERL statistics."""
    def online_line(methods: dict[str, Any]) -> list[str]:
        o = methods.get("ferl", {}).get("online")
        if not o:
            return []
        return [f"{'':<19}online: first push detected {o['detected_first_push']:.0%}, feature learned "
                f"{o['learned_feature']:.0%}, pushes {o['pushes']['mean']:.1f}, satisfied {o['satisfied']:.0%}, "
                f"excess {o['initial_excess']['mean']:.3f} -> {o['final_excess']['mean']:.3f}"]

    return common.summary_table(results, TITLES, (19, 12, 60), online_line)


# ---------------------------------------------------------------------------------------------
# Command line (discovered by ``ferl experiment``)


def register_experiment(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("online", help="online FERL from corrections vs deep ME-IRL (Sec. 6.1)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny smoke settings (under a minute; not for conclusions)")
    p.add_argument("--out", default="results/online", help="output directory (default: results/online)")
    common.add_cache_option(p)
    p.add_argument("--seeds", type=int, help="number of seeds (default: 10, quick: 2)")
    p.add_argument("--tasks", help="comma-separated subset of laptop,table,proxemics")
    p.add_argument("--teacher", choices=TEACHERS, help="trace teacher (default: expert, quick: oracle; novice: the "
                   "user study's non-experts, H8)")
    p.add_argument("--demonstrator", choices=DEMONSTRATORS + ("both",),
                   help="ME-IRL's demonstrations: exact planner optima (default), human-like, or both side by side")
    p.add_argument("--n-values", help="comma-separated N of the sweep (default: 1,2,4,6,8,10; the last is n_full)")
    common.add_method_options(p)
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default 2; 1: in this process)")
    add_executor_options(p)
    p.set_defaults(func=_cli)


def _cli(args: argparse.Namespace) -> int:
    config = OnlineExperimentConfig.quick_config() if args.quick else OnlineExperimentConfig()
    changes: dict[str, Any] = {}
    seeds = common.seed_count(args)
    if seeds is not None:
        changes["seeds"] = seeds
    if args.tasks:
        changes["tasks"] = common.comma_names(args.tasks)
    if args.teacher:
        changes["teacher"] = args.teacher
    if args.demonstrator:
        changes["demonstrator"] = args.demonstrator
    if args.n_values:
        ns = tuple(sorted(set(common.comma_ints(args.n_values, "--n-values"))))
        changes["n_values"], changes["n_full"] = ns, ns[-1]
    changes.update(common.method_changes(args, config))
    if changes:
        config = dataclasses.replace(config, **changes)
    results = run(config, args.out, cache=common.cache_option(args.cache),
                  executor=executor_from_args(args, 2 if args.jobs is None else args.jobs))
    print(format_table(results))
    print("\n".join(hypotheses(results)))
    return 0


if __name__ == "__main__":  # pragma: no cover - ``python -m ferl.experiments.online``
    parser = argparse.ArgumentParser(prog="ferl experiment")
    register_experiment(parser.add_subparsers(dest="experiment", required=True))
    ns = parser.parse_args()
    sys.exit(ns.func(ns))
