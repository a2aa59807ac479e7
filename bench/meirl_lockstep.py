"""Benchmark: deep ME-IRL's runs in lockstep, naive (PR 16 part 2's starting point) vs now, one run.

The offline experiment's deep ME-IRL baseline trains every (seed, N) run of a task together: one
planner call per IRL iteration for all of them, then one Adam step per demonstration pair. Two
things made it slower than it needs to be, and both are switched by ``DeepMaxEntConfig`` flags:

* ``bucket_runs``: the planner evaluates all runs' networks in one padded batched matmul per layer,
  every run padded to the largest run's number of trajectories; runs of N = 2 .. 10 differ
  five-fold, so ~40 % of the network work was padding. Now runs of similar size share a bucket.
* ``lockstep_updates``: the Adam steps were taken one run and one pair at a time (1620 small steps
  per iteration of the three-feature task); now step j of every run is one batched step on stacked
  weights (:class:`ferl.reward.deep_maxent.LockstepAdam`), the same update rule.

Both give the same results up to float rounding, which the IRL loop (plans jump between local
optima) turns into run-to-run noise; so Reward Accuracy is reported per N, mean ± s.e. over the
seeds, for both versions. The experiment's demonstrations, seeds and test states; the naive version
runs first, then the new one, in the same process. Writes ``results/bench_meirl_lockstep.json``.

    python bench/meirl_lockstep.py [--task table+laptop] [--seeds 5] [--n-values 2,6,10] [--iterations 50] [--quick]
    python bench/meirl_lockstep.py --experiment online --n-values 1,2,4,6,8,10   # one online ME-IRL job
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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
from ferl.seeding import Offline as Seed  # noqa: E402

VERSIONS = {"naive": {"bucket_runs": False, "lockstep_updates": False}, "now": {}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--experiment", default="offline", choices=("offline", "online"),
                    help="online: the online experiment's ME-IRL job (known features coffee and the known one, "
                         "N = 1,2,4,6,8,10, 5 seeds; --task laptop|table|proxemics)")
    ap.add_argument("--task", default=None, help="default: table+laptop (offline), laptop (online)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--n-values", default="2,6,10")
    ap.add_argument("--iterations", type=int, default=50, help="IRL iterations (the experiment: 50)")
    ap.add_argument("--quick", action="store_true", help="2 seeds, N = 2,4, 3 iterations (smoke test)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_meirl_lockstep.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the experiment's workers
    seeds, ns, iters = args.seeds, tuple(int(v) for v in args.n_values.split(",")), args.iterations
    if args.quick:
        seeds, ns, iters = 2, (2, 4), 3
    if args.experiment == "offline":
        args.task = args.task or "table+laptop"
        config = dataclasses.replace(OfflineConfig(), tasks=(args.task,), seeds=tuple(range(seeds)), n_values=ns,
                                     n_full=max(ns))
        t_idx = list(TASKS).index(args.task)
        demos = make_demos(args.task, config, lambda line: None)
        gt, known, seed_of = gt_reward(args.task, config), (), Seed.MEIRL
    else:  # the online experiment's _meirl_job
        from ferl.experiments import online

        args.task = args.task or "laptop"
        config = dataclasses.replace(online.OnlineExperimentConfig(), seeds=tuple(range(seeds)), n_values=ns,
                                     n_full=max(ns))
        t_idx = list(online.TASKS).index(args.task)
        demos = online.make_demos(args.task, config, lambda line: None)
        gt = online.true_reward(args.task, config)
        known, seed_of = gt.features[:2], online.Seed.MEIRL
    states, _, _ = make_test_states_and_pairs(OfflineConfig())  # 10000 test states (the offline recipe)
    gt_cost = gt.predict_cost(states)
    keys = [(s, n) for s in config.seeds for n in ns]
    problems = [DeepMaxEntProblem(demos[(s, n)], config.seed(seed_of, t_idx, s, n), known, name=f"s{s} N{n}")
                for s, n in keys]
    deep_maxent_many(problems[:2], dataclasses.replace(config.deep, iterations=1))  # lazy imports, allocator
    rows: dict[str, dict] = {}
    for name, flags in VERSIONS.items():
        deep = dataclasses.replace(config.deep, iterations=iters, **flags)
        w, c = time.perf_counter(), time.process_time()
        res = deep_maxent_many(problems, deep)
        wall, cpu = time.perf_counter() - w, time.process_time() - c
        ra = {k: reward_accuracy(r.reward.predict_cost(states), gt_cost) for k, r in zip(keys, res)}
        per_n = {}
        for n in ns:
            v = np.array([ra[(s, n)] for s in config.seeds])
            per_n[str(n)] = {"mean": float(v.mean()), "se": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0}
        rows[name] = {"wall_s": wall, "cpu_s": cpu, "reward_accuracy": per_n, "flags": flags}
        print(f"{name:6s} wall {wall:7.1f} s  cpu {cpu:7.1f} s  RA " +
              "  ".join(f"N={n}: {per_n[str(n)]['mean']:.3f} ± {per_n[str(n)]['se']:.3f}" for n in ns), flush=True)
    speedup = rows["naive"]["wall_s"] / rows["now"]["wall_s"]
    print(f"speed-up {speedup:.2f}x ({args.experiment} {args.task}, {len(keys)} runs, {sum(len(p.demos) for p in problems)} plans, "
          f"{iters} iterations)")
    out = {"experiment": args.experiment, "task": args.task, "seeds": seeds, "n_values": list(ns), "iterations": iters, "runs": len(keys),
           "versions": rows, "speedup_wall": speedup, "load_average": list(__import__("os").getloadavg())}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
