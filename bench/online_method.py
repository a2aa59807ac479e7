"""Online FERL's method alone (no ME-IRL, no test trajectories): the numbers behind issue 13.4.

Per task and seed at one N: the first push's confidence (detected as missing or not), the weights
after the pushes (the learned feature's against the true 10, coffee's against the true 0), the
excess true cost before -> after, the pushes made, Reward Accuracy on the experiment's test states,
and the wall time of the online runs. The same code path as ``ferl experiment online``
(:func:`ferl.experiments.online.run_online`), with its default method settings.

    python bench/online_method.py [--seeds 4] [--n 10] [--tasks laptop,table,proxemics]
        [--cache results/cache] [--out results/bench_online_method.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ferl.experiments import online as X  # noqa: E402
from ferl.metrics import reward_accuracy  # noqa: E402
from ferl.seeding import Online as Seed  # noqa: E402
from ferl.world.sampling import test_states  # noqa: E402
from ferl.world.scene import DEFAULT_SCENE  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--tasks", default="laptop,table,proxemics")
    ap.add_argument("--teacher", default="expert")
    ap.add_argument("--chunk-s", type=float, help="HumanConfig.chunk_s (default: the experiment's)")
    ap.add_argument("--replan-iterations", type=int, help="OnlineConfig.replan_iterations")
    ap.add_argument("--confidence", choices=("joint", "per_feature"), help="OnlineConfig.confidence")
    ap.add_argument("--cache", type=Path, default=ROOT / "results" / "cache")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_online_method.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    config = dataclasses.replace(X.OnlineExperimentConfig(), tasks=tuple(args.tasks.split(",")), n_values=(args.n,),
                                 n_full=args.n, seeds=tuple(range(args.seeds)), teacher=args.teacher)
    if args.chunk_s:
        config = dataclasses.replace(config, human=dataclasses.replace(config.human, chunk_s=args.chunk_s))
    for name in ("replan_iterations", "confidence"):
        if getattr(args, name):
            config = dataclasses.replace(config, online=dataclasses.replace(config.online, **{name: getattr(args, name)}))
    quiet = lambda msg: None  # noqa: E731
    states = test_states(config.n_test_states, seed=config.seed(Seed.TEST_STATES) % 2**31, scene=DEFAULT_SCENE)
    rows, t_all = [], time.perf_counter()
    for task in config.tasks:
        truth = X.true_reward(task, config)
        gt = truth.predict_cost(states)
        pool = X.trace_pool(X.TASKS[task][1], config, quiet, args.cache)
        tasks = X.make_online_tasks(task, config)
        for s in config.seeds:
            t0 = time.perf_counter()
            res = X.run_online(task, s, tasks[s], pool, config, quiet)[args.n]
            rec = res["record"]
            first = rec["pushes"][0] if rec["pushes"] else {}
            row = {"task": task, "seed": s, "seconds": round(time.perf_counter() - t0, 2),
                   "detected_first_push": rec["detected_first_push"], "learned": rec["learned_feature"],
                   "first_confidence": first.get("confidence"), "first_joint": first.get("joint_confidence"),
                   "push_signs": [p.get("sign") for p in rec["pushes"]], "push_weights": [[round(w, 2) for w in p["weights_after"]] for p in rec["pushes"]],
                   "push_features": [p.get("best") for p in rec["pushes"]], "push_missing": [p.get("missing") for p in rec["pushes"]], "weights": [round(w, 3) for w in rec["weights"]],
                   "names": rec["names"], "pushes": rec["n_pushes"],
                   "excess": [round(rec["initial_excess"], 3), round(rec["final_excess"], 3)],
                   "satisfied": rec["satisfied"],
                   "reward_accuracy": round(float(reward_accuracy(res["reward"].predict_cost(states), gt)), 4)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for task in config.tasks:
        r = [x for x in rows if x["task"] == task]
        learned = [x["weights"][-1] for x in r if x["learned"]]
        summary[task] = {"detected": float(np.mean([x["detected_first_push"] for x in r])),
                         "learned": float(np.mean([x["learned"] for x in r])),
                         "unknown_weight_mean": float(np.mean(learned)) if learned else None,
                         "coffee_weight_mean": float(np.mean([x["weights"][0] for x in r])),
                         "pushes_mean": float(np.mean([x["pushes"] for x in r])),
                         "final_excess_mean": float(np.mean([x["excess"][1] for x in r])),
                         "satisfied": float(np.mean([x["satisfied"] for x in r])),
                         "reward_accuracy_mean": float(np.mean([x["reward_accuracy"] for x in r])),
                         "reward_accuracy_se": float(np.std([x["reward_accuracy"] for x in r], ddof=1) / np.sqrt(len(r)))
                         if len(r) > 1 else None,
                         "seconds_mean": float(np.mean([x["seconds"] for x in r]))}
    out = {"benchmark": "online_method", "config": config.to_dict(), "rows": rows, "summary": summary,
           "total_s": round(time.perf_counter() - t_all, 1), "load_average_1m": round(os.getloadavg()[0], 2)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1, default=str) + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
