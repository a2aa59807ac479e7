"""Benchmark: the batched trajectory optimiser (ferl.planning) vs the same optimiser in a loop.

Reward: two features learned quickly from the real traces (laptop and proxemics, 10 traces each,
``--epochs`` epochs, ferl.features.training.learn_feature) plus the ground-truth table feature,
c(s) = phi_laptop(s) + phi_proxemics(s) + table(s) / 0.98. Without the dataset or the feature
learner it falls back to the ground-truth laptop and proxemics features (and says so).

Problems: start/goal pairs of realistic configurations (within limits, clear of the furniture, no
self-collision, every link origin 5 cm above the planner's table limit) with end effectors more
than 0.7 m apart (the paper's rule for random pairs).

Measured in one run, side by side:

* ``one``: one problem (``plan`` with B = 1), median of 3;
* ``batch``: 100 problems in one ``plan`` call;
* ``loop``: the same 100 problems, one ``plan`` call each (a Python loop of the same optimiser);
* ``maxent``: 30 problems in one call (the size of one MaxEnt IRL iteration) in float32 and float64,
  and, after a small change of the reward weights, replanning cold vs warm-started from the
  previous plan (``init=``, 1 initialisation, half the iterations);
* baselines on the 100 problems: straight line, random shooting (256 samples), projected Adam;
* ``states``: states + backward of 120 x 41 configurations, ferl.state_torch.make_states_torch (analytic
  Jacobian) vs the same states with autograd through the FK chain (``analytic_backward=False``).

Wall and CPU (process) time are reported, with the load average (the machine may be shared).
Writes ``results/bench_planner.json`` with its config.

* ``devices`` (``--device cuda``): the 100 problems with ground-truth features on the CPU and on
  each named device, in the same run (skipped, and said so, where the device is absent).

    python bench/planner.py [--dataset DIR] [--epochs 20] [--problems 100] [--quick] [--device cuda] [--skip-loop]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ferl.features.ground_truth import NORMALISERS, ground_truth, table  # noqa: E402
from ferl.planning import (  # noqa: E402
    PlannerConfig, plan, random_shooting, straight_line, trajectory_cost, upsample,
)
from ferl.robot.fk import fk  # noqa: E402
from ferl.state_torch import make_states_torch  # noqa: E402
from ferl.world.sampling import sample_realistic_configs  # noqa: E402
from ferl.world.scene import DEFAULT_SCENE  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = ROOT.parent / "shared" / "data" / "ferl-dataset"


def log(msg: str) -> None:
    print(f"[bench_planner] {msg}", file=sys.stderr, flush=True)


class Reward:
    """c(s) = sum_i w_i phi_i(s) + table(s) / 0.98 over features (callables states -> values)."""

    def __init__(self, features: dict, weights: dict | None = None):
        self.features = features
        self.weights = weights or {}

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        total = table(states) / NORMALISERS["table"]
        for name, f in self.features.items():
            total = total + self.weights.get(name, 1.0) * f(states)
        return total


def learned_features(dataset: Path, epochs: int, seed: int) -> tuple[dict, dict]:
    """Laptop and proxemics features from 10 real traces each, or GT stand-ins (with the reason)."""
    try:
        from ferl.features.training import TrainConfig, learn_feature
        from ferl.io.dataset import read_dataset_traces
    except ImportError as exc:
        return _gt_features(f"feature learner unavailable: {exc}")
    if not (dataset / "traces_laptop.p").exists():
        return _gt_features(f"dataset not found at {dataset}")
    out, info = {}, {"kind": "learned", "epochs": epochs, "traces_per_feature": 10}
    for name in ("laptop", "proxemics"):
        traces = read_dataset_traces(dataset / f"traces_{name}.p", name)[:10]
        t = time.perf_counter()
        feature = learn_feature(traces, name, TrainConfig(epochs=epochs, space="36d"), seed=seed)
        info[f"{name}_train_s"] = round(time.perf_counter() - t, 2)
        log(f"learned {name} from {len(traces)} traces in {info[f'{name}_train_s']} s")
        out[name] = feature.forward
    return out, info


def _gt_features(reason: str) -> tuple[dict, dict]:
    log(f"FALLBACK to ground-truth features: {reason}")
    return ({n: (lambda s, n=n: ground_truth(n, s, normalised=True)) for n in ("laptop", "proxemics")},
            {"kind": "ground_truth_fallback", "reason": reason})


def problems(n: int, seed: int, config: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    q = sample_realistic_configs(max(8 * n, 400), np.random.default_rng(seed))
    _, pos = fk(q)
    q = q[np.all(pos[..., 2] > config.z_min + 0.05, axis=-1)]
    ee = fk(q)[1][:, -1]
    rng = np.random.default_rng(seed + 1)
    starts, goals = [], []
    while len(starts) < n:
        i, j = rng.choice(len(q), 2, replace=False)
        if np.linalg.norm(ee[i] - ee[j]) > 0.7:
            starts.append(q[i])
            goals.append(q[j])
    return np.array(starts), np.array(goals)


def timed(fn, repeat: int = 1):
    """(result of the last call, median wall s, median CPU s)."""
    walls, cpus, out = [], [], None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, float(np.median(walls)), float(np.median(cpus))


def states_microbench(n_configs: int, repeat: int) -> dict:
    q = torch.tensor(np.random.default_rng(0).uniform(0, 6, (n_configs, 7)), requires_grad=True)
    obj = torch.tensor(DEFAULT_SCENE.objects)
    w = torch.randn(n_configs, 97, dtype=torch.float64)
    res = {}
    for dtype in (torch.float64, torch.float32):
        qd, od, wd = q.detach().to(dtype).requires_grad_(True), obj.to(dtype), w.to(dtype)
        for name, analytic in (("analytic backward", True), ("autograd backward", False)):
            times = []
            for _ in range(repeat):
                t = time.perf_counter()
                (make_states_torch(qd, od, analytic) * wd).sum().backward()
                times.append(time.perf_counter() - t)
            res[f"{name} {str(dtype).split('.')[-1]}"] = round(1e3 * min(times), 3)
    return {"configs": n_configs, "forward_backward_ms_min": res}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    ap.add_argument("--epochs", type=int, default=20, help="epochs of the two quick learned features")
    ap.add_argument("--problems", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="tiny settings (smoke test)")
    ap.add_argument("--device", action="append", default=[],
                    help="also plan the batch on this torch device (e.g. cuda), beside the CPU, with ground-truth "
                         "features (device-agnostic; repeatable)")
    ap.add_argument("--skip-loop", action="store_true", help="leave out the Python-loop baseline (about 10x the batch)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_planner.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    n = 6 if args.quick else args.problems
    epochs = 2 if args.quick else args.epochs
    config = PlannerConfig(seed=args.seed)
    if args.quick:
        config = dataclasses.replace(config, iterations=10)
    features, feature_info = learned_features(args.dataset, epochs, args.seed)
    cost = Reward(features)
    objects = DEFAULT_SCENE.objects
    start, goal = problems(n, args.seed, config)
    log(f"{n} problems; planner {config.optimizer}, {config.iterations} iterations, "
        f"{config.n_inits} inits, {config.dtype}")
    plan(start[:2], goal[:2], cost, objects, config)  # warm-up

    one, one_wall, one_cpu = timed(lambda: plan(start[0], goal[0], cost, objects, config), repeat=3)
    log(f"one problem: {one_wall:.3f} s wall, cost {one.cost[0]:.4f}")
    batch, batch_wall, batch_cpu = timed(lambda: plan(start, goal, cost, objects, config))
    log(f"{n} problems batched: {batch_wall:.3f} s wall, mean cost {batch.cost.mean():.4f}")

    def loop():
        return [plan(start[i], goal[i], cost, objects, config) for i in range(n)]

    if args.skip_loop:
        looped, loop_wall, loop_cpu = [batch], float("nan"), float("nan")
        loop_cost = batch.cost
    else:
        looped, loop_wall, loop_cpu = timed(loop)
        loop_cost = np.array([p.cost[0] for p in looped])
    log(f"{n} problems in a loop: {loop_wall:.3f} s wall, mean cost {loop_cost.mean():.4f}")

    devices = {}
    if args.device:
        gt_cost = Reward(_gt_features("device comparison")[0])
        for dev in ["cpu", *args.device]:
            if dev != "cpu" and not (dev.startswith("cuda") and torch.cuda.is_available()):
                devices[dev] = {"skipped": "not available on this machine"}
                log(f"device {dev}: not available, skipped")
                continue
            cfg = dataclasses.replace(config, device=dev)
            plan(start[:2], goal[:2], gt_cost, objects, cfg)  # warm-up (CUDA context, kernels)
            p, wall, cpu = timed(lambda: plan(start, goal, gt_cost, objects, cfg), repeat=1 if args.quick else 3)
            devices[dev] = {"wall_s": round(wall, 4), "cpu_s": round(cpu, 4), "mean_cost": float(p.cost.mean())}
            log(f"device {dev}: {n} problems, GT features, {wall:.3f} s wall, mean cost {p.cost.mean():.4f}")

    m = min(30, n)
    maxent = {}
    for dtype in ("float32", "float64"):
        cfg = dataclasses.replace(config, dtype=dtype)
        p, wall, cpu = timed(lambda: plan(start[:m], goal[:m], cost, objects, cfg), repeat=1 if args.quick else 3)
        maxent[dtype] = {"wall_s": round(wall, 4), "cpu_s": round(cpu, 4), "mean_cost": float(p.cost.mean())}
        log(f"{m} problems batched, {dtype}: {wall:.3f} s wall, mean cost {p.cost.mean():.4f}")

    # MaxEnt-like step: the reward changes a little; replan cold vs warm-started from the last plan
    nudged = Reward(features, {"laptop": 1.15, "proxemics": 0.85})
    previous = plan(start[:m], goal[:m], cost, objects, config)
    warm_cfg = dataclasses.replace(config, n_inits=1, iterations=max(config.iterations // 2, 1))
    cold, cold_wall, cold_cpu = timed(lambda: plan(start[:m], goal[:m], nudged, objects, config))
    warm, warm_wall, warm_cpu = timed(
        lambda: plan(start[:m], goal[:m], nudged, objects, warm_cfg, init=previous.waypoints))
    warm_start = {
        "cold": {"wall_s": round(cold_wall, 4), "cpu_s": round(cold_cpu, 4), "mean_cost": float(cold.cost.mean())},
        "warm": {"wall_s": round(warm_wall, 4), "cpu_s": round(warm_cpu, 4), "mean_cost": float(warm.cost.mean()),
                 "n_inits": 1, "iterations": warm_cfg.iterations},
    }
    log(f"nudged reward, {m} problems: cold {cold_cpu:.3f} s CPU cost {cold.cost.mean():.4f}; "
        f"warm {warm_cpu:.3f} s CPU cost {warm.cost.mean():.4f}")

    line = trajectory_cost(torch.tensor(upsample(straight_line(start, goal, config), config.n_upsampled)),
                           cost, objects, dataclasses.replace(config, dtype="float64")).detach().numpy()
    shoot, shoot_wall, _ = timed(
        lambda: random_shooting(start, goal, cost, objects, config, n_samples=256, seed=args.seed))
    adam_cfg = dataclasses.replace(config, optimizer="adam")
    adam, adam_wall, _ = timed(lambda: plan(start, goal, cost, objects, adam_cfg))
    long_cfg = dataclasses.replace(config, iterations=4 * config.iterations, n_inits=8, prune_at=1.0)
    best, best_wall, _ = timed(lambda: plan(start, goal, cost, objects, long_cfg))
    log(f"baselines: straight {line.mean():.4f}, random shooting {shoot.cost.mean():.4f}, adam {adam.cost.mean():.4f}, "
        f"long run {best.cost.mean():.4f}")
    micro = states_microbench(120 * 41, 3 if args.quick else 10)
    log(f"states fwd+bwd (ms): {micro['forward_backward_ms_min']}")

    result = {
        "benchmark": "planner",
        "config": {"planner": dataclasses.asdict(config), "problems": n, "seed": args.seed, "quick": args.quick,
                   "reward": "phi_laptop + phi_proxemics + table/0.98", "features": feature_info,
                   "objects": objects.tolist()},
        "machine": {"python": platform.python_version(), "torch": torch.__version__, "threads": torch.get_num_threads(),
                    "cpus": os.cpu_count(), "load_average_1m": round(os.getloadavg()[0], 2)},
        "one": {"wall_s": round(one_wall, 4), "cpu_s": round(one_cpu, 4), "cost": float(one.cost[0])},
        "batch": {"wall_s": round(batch_wall, 4), "cpu_s": round(batch_cpu, 4), "mean_cost": float(batch.cost.mean()),
                  "feasible": int(batch.feasible.sum())},
        "loop": {"wall_s": round(loop_wall, 4), "cpu_s": round(loop_cpu, 4), "mean_cost": float(loop_cost.mean())},
        "speedup_batch_vs_loop": round(loop_wall / batch_wall, 2) if loop_wall == loop_wall else None,
        "speedup_batch_vs_loop_cpu": round(loop_cpu / batch_cpu, 2) if loop_cpu == loop_cpu else None,
        "batch_vs_loop_max_cost_difference": float(np.abs(batch.cost - loop_cost).max()),
        "maxent_batch_30": maxent,
        "maxent_warm_start_30": warm_start,
        "baselines_mean_cost": {"straight_line": float(line.mean()), "random_shooting_256": float(shoot.cost.mean()),
                                "adam": float(adam.cost.mean()), "ours": float(batch.cost.mean()),
                                "long_run_4x_iterations_8_inits": float(best.cost.mean())},
        "baselines_wall_s": {"random_shooting_256": round(shoot_wall, 4), "adam": round(adam_wall, 4),
                             "long_run": round(best_wall, 4)},
        "ours_beats": {"straight_line": int(np.sum(batch.cost <= line + 1e-9)),
                       "random_shooting_256": int(np.sum(batch.cost <= shoot.cost + 1e-9)),
                       "adam": int(np.sum(batch.cost <= adam.cost + 1e-9))},
        "relative_gap_to_long_run": float(np.mean((batch.cost - best.cost) / np.abs(best.cost))),
        "states": micro,
        "devices_ground_truth_features": devices,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    log(f"wrote {args.out}")
    summary = ("one", "batch", "loop", "speedup_batch_vs_loop", "speedup_batch_vs_loop_cpu", "maxent_batch_30",
               "maxent_warm_start_30", "baselines_mean_cost", "ours_beats", "relative_gap_to_long_run")
    print(json.dumps({k: result[k] for k in summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
