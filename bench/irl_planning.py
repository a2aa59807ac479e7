"""Benchmark: the IRL loops' planning, cold at every iteration (the reference's way) vs warm-started.

The offline experiment's Two Features task at N = 10 (its demonstrations, seeds and test states;
10 seeds in lockstep, as the experiment runs them):

* ``ferl_gt``: offline FERL (Alg. 2) on the exact features from 2 demonstrations per run;
* ``meirl``: deep ME-IRL from 20 demonstrations per run (``--meirl-iterations``, default 10 of the
  experiment's 50, to keep the benchmark short; the ratio is per iteration).

Each method runs with ``warm_iterations = 0`` (every iteration plans cold, 50 planner iterations)
and with the default 15, in the same process one after the other. Reported: wall and CPU time,
and Reward Accuracy (mean ± s.e. over the seeds). Writes ``results/bench_irl_planning.json``.

    python bench/irl_planning.py [--seeds 10] [--meirl-iterations 10] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ferl.experiments.offline import OfflineConfig, TASKS, gt_reward, make_demos, make_test_states_and_pairs  # noqa: E402
from ferl.metrics import reward_accuracy  # noqa: E402
from ferl.reward.deep_maxent import DeepMaxEntProblem, deep_maxent_many  # noqa: E402
from ferl.reward.linear import GroundTruthFeature  # noqa: E402
from ferl.reward.maxent import MaxEntProblem, offline_ferl_many  # noqa: E402
from ferl.seeding import Offline as Seed  # noqa: E402

TASK = "table+laptop"


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--meirl-iterations", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="2 seeds, 3 iterations (smoke test)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_irl_planning.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    seeds = 2 if args.quick else args.seeds
    iters = 3 if args.quick else args.meirl_iterations
    config = dataclasses.replace(OfflineConfig(), seeds=tuple(range(seeds)), n_values=(10,), shallow_n_values=(10,))
    if args.quick:
        config = dataclasses.replace(config, maxent=dataclasses.replace(config.maxent, iterations=3))
    t_idx = list(TASKS).index(TASK)
    demos = make_demos(TASK, config, lambda line: None)
    states, _, _ = make_test_states_and_pairs(config)
    gt_cost = gt_reward(TASK, config).predict_cost(states)
    feats = tuple(GroundTruthFeature(f) for f in TASKS[TASK])
    k = len(feats)
    deep = dataclasses.replace(config.deep, iterations=iters)
    rows: dict[str, dict[str, float]] = {}
    for method in ("ferl_gt", "meirl"):
        for warm in (0, config.maxent.warm_iterations):
            if method == "ferl_gt":
                problems = [MaxEntProblem(feats, demos[(s, 10)][:k], config.seed(Seed.FERL, t_idx, s, 10), f"s{s}")
                            for s in config.seeds]
                res, wall, cpu = timed(lambda: offline_ferl_many(
                    problems, dataclasses.replace(config.maxent, warm_iterations=warm)))
            else:
                problems = [DeepMaxEntProblem(demos[(s, 10)], config.seed(Seed.MEIRL, t_idx, s, 10), name=f"s{s}")
                            for s in config.seeds]
                res, wall, cpu = timed(lambda: deep_maxent_many(
                    problems, dataclasses.replace(deep, warm_iterations=warm)))
            ra = np.array([reward_accuracy(r.reward.predict_cost(states), gt_cost) for r in res])
            name = f"{method} {'cold' if warm == 0 else f'warm {warm}'}"
            rows[name] = {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3), "ra_mean": float(ra.mean()),
                          "ra_se": float(ra.std(ddof=1) / np.sqrt(len(ra))) if len(ra) > 1 else 0.0}
            print(f"{name}: {wall:.2f} s wall, {cpu:.2f} s CPU, RA {ra.mean():.4f} ± {rows[name]['ra_se']:.4f}",
                  file=sys.stderr, flush=True)
    result = {"benchmark": "irl_planning", "task": TASK, "n": 10, "seeds": seeds,
              "maxent_iterations": config.maxent.iterations, "meirl_iterations": iters,
              "warm_iterations": config.maxent.warm_iterations, "load_average_1m": round(os.getloadavg()[0], 2),
              "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
