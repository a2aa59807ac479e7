"""What the experiments (features, offline, online) share: trace pools and their
cache, the oracle teacher, demonstrations, summaries over seeds, the summary table, writing the
results and the command-line parsing that repeats.

Every experiment keeps its own numbers (seeds, the oracle's salt and pool size, ...) as named
parameters; the functions here take them as arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Hashable, Sequence

import numpy as np

from ferl.experiments.evaluation import mean_se
from ferl.features.engine import SPACES
from ferl.features.ground_truth import ground_truth
from ferl.features.traces import FeatureTrace
from ferl.fileio import fsync_dir, write_atomic
from ferl.io.format import load_traces, save_trace
from ferl.progress import Progress
from ferl.reward.demos import HumanDemoConfig, expert_demos, human_demos, sample_start_goal
from ferl.reward.linear import LinearReward
from ferl.state import make_states
from ferl.teach.expert import TEACHER_VERSION, expert_traces
from ferl.teach.novice import NOVICE_VERSION, novice_traces
from ferl.world.sampling import sample_realistic_configs
from ferl.world.scene import DEFAULT_SCENE, Scene

TEACHERS = ("expert", "oracle", "novice")
"""Trace teachers of the reward experiments: the simulated expert, the idealised :class:`OracleTeacher`,
or the simulated novice of the user study (:mod:`ferl.teach.novice`; H4, H8, H10)."""
DEMONSTRATORS = ("exact", "human")
"""Demonstrators of the reward experiments: planner optima under the truth, or the human-like one of
:func:`ferl.reward.demos.human_demos` (a person on the physical robot, App. B.2 / D)."""
METRICS = ("reward_accuracy", "behavior_accuracy", "test_probability", "test_log_probability")
"""The per-run metrics of the reward experiments (Sec. 6.1.1) that are summarised over seeds."""

__all__ = [
    "DEMONSTRATORS", "METRICS", "OracleTeacher", "TEACHERS", "add_cache_option", "cache_folder", "cache_option", "cached_traces",
    "comma_ints", "comma_names", "make_demos", "metric_summary", "seed_count", "summary_table", "trace_pool",
    "write_json", "write_results",
]


# ---------------------------------------------------------------------------------------------
# Traces: the oracle teacher, the pools and their cache


@dataclass(frozen=True)
class OracleTeacher:
    """An idealised teacher for smoke runs and tests: traces of random realistic states in exactly
    decreasing order of the true (normalised) feature, each from one of the highest 2 % down to
    one of the lowest 10 % (no motion).

    ``salt`` and ``pool_size`` (the candidate states) are each experiment's own historic values.
    """

    salt: int
    """Mixed into the trace seed: ``default_rng([seed, salt])``."""
    pool_size: int
    """Random realistic states the traces are drawn from."""
    states_per_trace: tuple[int, int] = (20, 30)

    def traces(self, feature: str, n: int, seed: int, scene: Scene = DEFAULT_SCENE,
               pool_size: int | None = None) -> list[FeatureTrace]:
        """``n`` traces of ``feature`` (``pool_size`` overrides the teacher's)."""
        rng = np.random.default_rng([int(seed), self.salt])
        size = self.pool_size if pool_size is None else pool_size
        states = make_states(sample_realistic_configs(size, rng, scene), scene.objects)
        v = ground_truth(feature, states, normalised=True)
        order = np.argsort(-v, kind="stable")
        top, bottom = order[: max(1, len(v) // 50)], order[-max(1, len(v) // 10):]
        lo_n, hi_n = self.states_per_trace
        out = []
        for i in range(int(n)):
            m = int(rng.integers(lo_n, hi_n + 1))
            hi, lo = int(rng.choice(top)), int(rng.choice(bottom))
            between = np.flatnonzero((v < v[hi]) & (v > v[lo]))
            idx = np.r_[hi, rng.choice(between, size=min(m - 2, len(between)), replace=False), lo]
            idx = idx[np.argsort(-v[idx], kind="stable")]
            out.append(FeatureTrace(states[idx], feature=feature, name=f"oracle_{feature}_s{seed}_{i:03d}",
                                    provenance={"teacher": "oracle", "seed": int(seed), "index": i}))
        return out


def cache_folder(cache: Path | None, prefix: str, key: Sequence[Any]) -> Path | None:
    """``cache/<prefix>_<hash of key>`` (None without a cache)."""
    if cache is None:
        return None
    return Path(cache) / f"{prefix}_{hashlib.sha1(json.dumps(list(key)).encode()).hexdigest()[:10]}"


def cached_traces(folder: Path | None, n: int, make: Callable[[], list[FeatureTrace]], label: str,
                  progress: Progress) -> list[FeatureTrace]:
    """The ``n`` traces in ``folder`` (sorted by name) when it holds exactly ``n``, else ``make()``'s,
    then stored in ``folder``: written to a temporary sibling folder that is renamed into place, so
    a folder is complete or absent (of two runs filling it at once, the first rename wins)."""
    if folder is not None and folder.is_dir():
        traces = sorted(load_traces(folder), key=lambda t: t.name)
        if len(traces) == n:
            progress(f"traces: {n} {label} traces from the cache {folder}")
            return traces
    t0 = time.perf_counter()
    traces = make()
    progress(f"traces: {len(traces)} {label} traces in {time.perf_counter() - t0:.1f} s")
    if folder is not None:
        tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        for i, t in enumerate(traces):
            save_trace(tmp / f"{i:03d}.npz", t)
        if folder.is_dir():  # an incomplete folder of an earlier version of this function
            shutil.rmtree(folder, ignore_errors=True)
        try:
            tmp.rename(folder)
            fsync_dir(folder.parent)
        except OSError:  # another run filled the cache meanwhile
            shutil.rmtree(tmp, ignore_errors=True)
    return traces


def trace_pool(feature: str, teacher: str, seed: int, size: int, oracle: OracleTeacher, cache: Path | None,
               progress: Progress, scene: Scene = DEFAULT_SCENE) -> list[FeatureTrace]:
    """The ``size`` traces of ``feature`` a reward experiment draws from (read from ``cache`` when it
    has them). The cache key holds everything the traces depend on: the expert's
    ``TEACHER_VERSION`` or the novice's ``NOVICE_VERSION`` (a changed teacher invalidates its traces)
    or the oracle's salt and pool."""
    if teacher not in TEACHERS:
        raise ValueError(f"teacher: expected one of {TEACHERS}, got {teacher!r}")
    version = {"expert": [TEACHER_VERSION], "novice": [NOVICE_VERSION]}.get(teacher, [oracle.salt, oracle.pool_size])
    folder = cache_folder(cache, f"{teacher}_{feature}", [teacher, *version, feature, seed, size])

    def make() -> list[FeatureTrace]:
        if teacher == "expert":
            return expert_traces(feature, size, seed=seed, scene=scene)
        if teacher == "novice":
            return novice_traces(feature, size, seed=seed, scene=scene)
        return oracle.traces(feature, size, seed, scene)

    return cached_traces(folder, size, make, f"{teacher} {feature}", progress)


# ---------------------------------------------------------------------------------------------
# Demonstrations


def make_demos(truth: LinearReward, requests: Sequence[tuple[Hashable, int, int]], focus: Sequence[Any],
               planner: Any, title: str, progress: Progress, noise: float = 0.0,
               noise_seed: int = 0, demonstrator: str = "exact",
               human: HumanDemoConfig | None = None) -> dict[Hashable, np.ndarray]:
    """key -> (n, T, 97) demonstrations under ``truth``, for ``requests`` of (key, n, seed of the
    start/goal pairs); pairs focused on ``focus`` in turn; one planner call for all.
    ``demonstrator``: ``exact`` (optimal, or noisy-optimal with ``noise``) or ``human``
    (:func:`ferl.reward.demos.human_demos` with ``human``, seeded by ``noise_seed``)."""
    if demonstrator not in DEMONSTRATORS:
        raise ValueError(f"demonstrator: expected one of {DEMONSTRATORS}, got {demonstrator!r}")
    keys, starts, goals = [], [], []
    for key, n, pair_seed in requests:
        a, b = sample_start_goal(n, np.random.default_rng(pair_seed), DEFAULT_SCENE, focus=focus)
        keys.append(key)
        starts.append(a)
        goals.append(b)
    t0 = time.perf_counter()
    if demonstrator == "human":
        demos = human_demos(truth, np.concatenate(starts), np.concatenate(goals), planner,
                            human or HumanDemoConfig(), noise_seed)
    else:
        demos = expert_demos(truth, np.concatenate(starts), np.concatenate(goals), planner, noise, noise_seed)
    progress(f"{title}: {len(demos)} {demonstrator} demonstrations in {time.perf_counter() - t0:.1f} s")
    out, i = {}, 0
    for key, a in zip(keys, starts):
        out[key] = demos.states[i:i + len(a)]
        i += len(a)
    return out


# ---------------------------------------------------------------------------------------------
# Summaries, tables, results


def metric_summary(runs: Sequence[dict[str, Any]], n_values: Sequence[int] | None = None) -> dict[str, Any]:
    """metric -> N -> {mean, se, n} over the ``runs`` of one (task, method), for every N of
    ``n_values`` (default: the runs' N, sorted) with at least one value."""
    if n_values is None:
        n_values = sorted({r["N"] for r in runs})
    entry: dict[str, Any] = {}
    for metric in METRICS:
        by_n = {}
        for n in n_values:
            vals = [r[metric] for r in runs if r["N"] == n and metric in r]
            if vals:
                by_n[str(n)] = mean_se(vals)
        if by_n:
            entry[metric] = by_n
    return entry


def summary_table(results: dict[str, Any], titles: dict[str, str], widths: tuple[int, int, int],
                  extra: Callable[[dict[str, Any]], list[str]] | None = None) -> str:
    """A plain-text table of a reward experiment's summary (means over seeds): per task and method
    the Reward Accuracy by N, Behavior Accuracy and Test Probability at ``n_full``; ``widths`` of the
    task, method and RA columns; ``extra(methods)``: more lines per task."""
    n_full = str(results["config"]["n_full"])
    w_task, w_method, w_ra = widths
    lines = [f"{'task':<{w_task}}{'method':<{w_method}}{'RA (MSE) by N':<{w_ra}}{'BA ratio':>10}{'TestProb':>10}"]
    for task, methods in results["summary"].items():
        for m, entry in methods.items():
            ra = entry.get("reward_accuracy", {})
            ra_txt = " ".join(f"{n}:{v['mean']:.3f}" for n, v in ra.items() if v["mean"] is not None)
            ba = entry.get("behavior_accuracy", {}).get(n_full, {}).get("mean")
            tp = entry.get("test_probability", {}).get(n_full, {}).get("mean")
            lines.append(f"{titles[task]:<{w_task}}{m:<{w_method}}{ra_txt:<{w_ra}}"
                         f"{'' if ba is None else f'{ba:.3f}':>10}{'' if tp is None else f'{tp:.3f}':>10}")
        if extra is not None:
            lines += extra(methods)
    return "\n".join(lines)


def comparison_lines(results: dict[str, Any], hypothesis: str, claim: str, titles: dict[str, str],
                     pairs: Sequence[tuple[str, str, str]]) -> list[str]:
    """Markdown lines testing ``hypothesis`` (FERL beats ME-IRL) on a reward experiment's summary:
    per task and ``pairs`` of (FERL method, ME-IRL method, label of the data), Reward Accuracy,
    Behavior Accuracy and Test Probability at ``n_full`` (mean ± s.e.) and the N at which FERL's Reward
    Accuracy is lower. FERL "better" on a metric: its mean is better; "*": by more than 2 s.e. of
    the difference. Verdict: better on all three metrics (yes), on some (partly), on none (no)."""
    n_full = str(results["config"]["n_full"])
    metrics = (("reward_accuracy", "RA", True), ("behavior_accuracy", "BA", True), ("test_probability", "TP", False))

    def fmt(e: dict[str, Any] | None) -> str:
        return "-" if not e or e.get("mean") is None else f"{e['mean']:.3f} ± {(e.get('se') or 0.0):.3f}"

    lines = [f"## {hypothesis}: {claim}", "",
             "| task | data | " + " | ".join(f"{m} FERL | {m} ME-IRL" for _, m, _ in metrics) +
             f" | RA: FERL lower at | FERL better on (N = {n_full}) | {hypothesis} |",
             "|" + "---|" * (5 + 2 * len(metrics))]
    for task, methods in results["summary"].items():
        for ferl, meirl, label in pairs:
            f, m = methods.get(ferl), methods.get(meirl)
            if not f or not m:
                continue
            cells, wins = [], []
            for metric, short, lower in metrics:
                a, b = f.get(metric, {}).get(n_full), m.get(metric, {}).get(n_full)
                cells += [fmt(a), fmt(b)]
                if a and b and a.get("mean") is not None and b.get("mean") is not None:
                    diff = (b["mean"] - a["mean"]) if lower else (a["mean"] - b["mean"])
                    se = float(np.hypot(a.get("se") or 0.0, b.get("se") or 0.0))
                    if diff > 0:
                        wins.append(short + ("*" if diff > 2 * se else ""))
            ra_f, ra_m = f.get("reward_accuracy", {}), m.get("reward_accuracy", {})
            ns = [n for n in ra_f if n in ra_m and ra_f[n]["mean"] is not None and ra_m[n]["mean"] is not None]
            lower_at = sum(ra_f[n]["mean"] < ra_m[n]["mean"] for n in ns)
            verdict = "yes" if len(wins) == len(metrics) else ("partly" if wins else "no")
            lines.append(f"| {titles.get(task, task)} | {label} | " + " | ".join(cells) +
                         f" | {lower_at}/{len(ns)} N | {', '.join(wins) or '-'} | {verdict} |")
    return lines + [""]


def write_results(out: Path, results: dict[str, Any], make_figures: Callable[[dict[str, Any]], list[str]]) -> None:
    """Write ``results.json``, draw the figures (``make_figures(results)`` -> file names), record them
    in ``results["figures"]`` and write ``results.json`` again (so a failing figure loses no result)."""
    write_json(out / "results.json", results)
    results["figures"] = make_figures(results)
    write_json(out / "results.json", results)


def write_json(path: Path, doc: Any, indent: int | None = 1) -> None:
    """``doc`` as JSON (one line per item at ``indent`` 1), durably."""
    write_atomic(path, (json.dumps(doc, indent=indent) + "\n").encode())


# ---------------------------------------------------------------------------------------------
# Command line


def comma_names(text: str) -> tuple[str, ...]:
    """``"a, b,c"`` -> ``("a", "b", "c")``."""
    return tuple(t.strip() for t in text.split(",") if t.strip())


def comma_ints(text: str, option: str) -> tuple[int, ...]:
    """``"1,2, 4"`` -> ``(1, 2, 4)``; a clear error naming ``option`` otherwise."""
    try:
        return tuple(int(n) for n in text.split(",") if n.strip())
    except ValueError:
        raise ValueError(f"{option}: expected comma-separated integers, got {text!r}") from None


def seed_count(args: argparse.Namespace) -> tuple[int, ...] | None:
    """``--seeds K`` -> seeds (0, ..., K - 1), None when not given."""
    if args.seeds is None:
        return None
    if args.seeds < 1:
        raise ValueError(f"--seeds: expected a positive integer, got {args.seeds}")
    return tuple(range(args.seeds))


def cache_option(value: str | None) -> str | None:
    """``--cache``: a folder, or None for ``none`` / empty."""
    return None if value in (None, "", "none") else value


def add_cache_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", default="results/cache/traces",
                   help="trace cache directory (default: results/cache/traces; 'none' to disable)")


def add_method_options(p: argparse.ArgumentParser) -> None:
    """``--space`` (FERL's learned features) and ``--warm-iterations`` (the IRL loops' planner)."""
    p.add_argument("--space", choices=SPACES,
                   help="input space of FERL's learned features (default: cv, chosen per feature by held-out "
                        "traces as `ferl feature learn` does; the paper's runs used 27d)")
    p.add_argument("--warm-iterations", type=int,
                   help="planner iterations of every ME-IRL / FERL iteration after the first, warm-started from "
                        "the previous iteration's plans (default 15; 0: plan cold at every iteration, as the "
                        "reference's TrajOpt calls did)")


def method_changes(args: argparse.Namespace, config: Any) -> dict[str, Any]:
    """Config changes of :func:`add_method_options` for a config with ``features`` and ``deep`` (and
    optionally ``maxent``)."""
    changes: dict[str, Any] = {}
    if args.space:
        changes["features"] = dataclasses.replace(config.features, space=args.space)
    if args.warm_iterations is not None:
        if args.warm_iterations < 0:
            raise ValueError(f"--warm-iterations: expected a non-negative integer, got {args.warm_iterations}")
        changes["deep"] = dataclasses.replace(config.deep, warm_iterations=args.warm_iterations)
        if hasattr(config, "maxent"):
            changes["maxent"] = dataclasses.replace(config.maxent, warm_iterations=args.warm_iterations)
    return changes
