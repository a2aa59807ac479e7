"""``ferl reward``: simulated demonstrations, reward learning (offline FERL / deep ME-IRL), evaluation.

* ``ferl reward demos --gt gt:table=10,laptop=10 --n-demos 6 --out DIR``: simulated expert demonstrations.
* ``ferl reward learn --features MODEL... --demos PATH --out REWARD``: offline FERL (Alg. 2) over the
  given features (learned-feature files, or ``gt:NAME`` for a normalised ground-truth feature);
  ``--method meirl`` learns a deep ME-IRL reward instead (the features, if any, are its known features).
* ``ferl reward eval REWARD --metric reward-accuracy|behavior-accuracy|test-probability --gt SPEC``:
  the metrics of Sec. 6.1.1 against a ground-truth reward; prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ferl.cli.main import COMMANDS

METRICS = ("reward-accuracy", "behavior-accuracy", "test-probability")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reward", help=COMMANDS["reward"][1])
    rsub = p.add_subparsers(dest="reward_command", metavar="ACTION", required=True)

    d = rsub.add_parser("demos", help="simulated expert demonstrations (optimal under a ground-truth reward)")
    d.add_argument("--gt", required=True, help="ground-truth reward, e.g. 'gt:table=10,laptop=10'")
    d.add_argument("--n-demos", type=int, default=6, dest="n", help="number of demonstrations")
    d.add_argument("--n", type=int, dest="n", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # the old spelling of --n-demos
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--noise", type=float, default=0.0, help="relative weight noise of a noisy expert")
    d.add_argument("--no-focus", action="store_true", help="purely random start/goal pairs (no feature focus)")
    _planner_args(d)
    d.add_argument("--out", required=True, help="output directory of trajectory files")
    d.set_defaults(func=_demos)

    lp = rsub.add_parser("learn", help="offline FERL (Alg. 2) or deep ME-IRL from demonstrations")
    lp.add_argument("--features", nargs="*", default=[], metavar="MODEL",
                    help="learned-feature files (ferl feature learn) or gt:NAME ground-truth features")
    lp.add_argument("--demos", required=True,
                    help="trajectory file or directory (ferl reward demos, ferl dataset import), or a demos_*.p pickle")
    lp.add_argument("--out", required=True, help="reward file to write")
    lp.add_argument("--method", choices=("ferl", "meirl"), default="ferl", help="learner (default: ferl)")
    lp.add_argument("--iterations", type=int, default=50, help="IRL iterations K")
    lp.add_argument("--lr", type=float, help="learning rate (default: 1.0 for ferl, 1e-3 for meirl)")
    lp.add_argument("--seed", type=int, default=0)
    _planner_args(lp)
    lp.set_defaults(func=_learn)

    e = rsub.add_parser("eval", help="Reward Accuracy, Behavior Accuracy or Test Probability (Sec. 6.1.1)")
    e.add_argument("reward", help="reward file")
    e.add_argument("--metric", choices=METRICS, required=True)
    e.add_argument("--gt", required=True, help="ground-truth reward, e.g. 'gt:table=10,laptop=10'")
    e.add_argument("--states", type=int, default=10000, help="test states")
    e.add_argument("--pairs", type=int, default=100, help="start/goal pairs")
    e.add_argument("--samples", type=int, default=100, help="sampled trajectories per pair")
    e.add_argument("--seed", type=int, default=0)
    _planner_args(e)
    e.set_defaults(func=_eval)


def _planner_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planner-iterations", type=int, default=50, help="planner iterations")
    p.add_argument("--inits", type=int, default=1, help="planner initialisations per problem")


def _planner(args: argparse.Namespace):
    from ferl.planning import PlannerConfig

    return PlannerConfig(iterations=args.planner_iterations, n_inits=args.inits)


def _positive(value: int, name: str) -> int:
    if value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value}")
    return value


def gt_reward(spec: str):
    """A LinearReward from 'gt:table=10,laptop=10' (normalised ground-truth features)."""
    from ferl.planning import parse_gt_spec
    from ferl.reward.linear import LinearReward

    cost = parse_gt_spec(spec)
    names, weights = zip(*cost.weights)
    return LinearReward.ground_truth(names, weights)


def load_feature(spec: str) -> Any:
    from ferl.features.learned import LearnedFeature
    from ferl.reward.linear import GroundTruthFeature

    if spec.startswith("gt:"):
        return GroundTruthFeature(spec[3:])
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"--features: no such file {spec!r} (or use gt:NAME for a ground-truth feature)")
    return LearnedFeature.load(path)


def _demos(args: argparse.Namespace) -> int:
    from ferl.io.format import save_trajectory
    from ferl.reward.demos import simulated_demos

    gt = gt_reward(args.gt)
    demos = simulated_demos(gt, _positive(args.n, "--n-demos"), args.seed, config=_planner(args), noise=args.noise,
                            focus=not args.no_focus)
    out = Path(args.out)
    files = [save_trajectory(out / f"{t.name}.npz", t) for t in demos.trajectories()]
    print(f"wrote {len(files)} demonstrations to {out}")
    return 0


def _learn(args: argparse.Namespace) -> int:
    from ferl.reward.deep_maxent import DeepMaxEntConfig, deep_maxent
    from ferl.reward.demos import load_demos
    from ferl.reward.io import save_reward
    from ferl.progress import Ticker
    from ferl.reward.maxent import MaxEntConfig, demo_array, offline_ferl

    features = [load_feature(f) for f in args.features]
    demos = demo_array(load_demos(args.demos), "--demos")
    planner = _planner(args)
    if args.method == "ferl":
        if not features:
            raise ValueError("--features: offline FERL needs at least one feature (MODEL file or gt:NAME)")
        config = MaxEntConfig(iterations=args.iterations, lr=1.0 if args.lr is None else args.lr, planner=planner)
        with Ticker("reward learn") as progress:
            progress(f"offline FERL: {len(demos)} demonstrations, {len(features)} features, {config.iterations} iterations")
            result = offline_ferl(features, demos, config, args.seed, progress)
        reward = result.reward.with_weights(result.reward.weights, demos=str(args.demos),
                                            features=[str(f) for f in args.features])
        summary = {"weights": dict(zip(reward.names, reward.weights.tolist()))}
    else:
        config = DeepMaxEntConfig(iterations=args.iterations, lr=1e-3 if args.lr is None else args.lr, planner=planner)
        with Ticker("reward learn") as progress:
            progress(f"deep ME-IRL: {len(demos)} demonstrations, {config.iterations} iterations")
            result = deep_maxent(demos, config, args.seed, features, progress)
        reward = result.reward
        reward.info = {**reward.info, "demos": str(args.demos)}
        summary = {"final_loss": float(result.losses[-1]) if len(result.losses) else None}
    path = save_reward(args.out, reward)
    print(json.dumps({"reward": str(path), "method": args.method, "n_demos": int(len(demos)), **summary}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from ferl.metrics import behavior_accuracy, normalised_trajectory_rewards, reward_accuracy, \
        sample_trajectories, test_probability
    from ferl.planning import plan
    from ferl.progress import Ticker
    from ferl.reward.demos import sample_start_goal
    from ferl.reward.io import load_reward
    from ferl.world.sampling import test_states

    reward = load_reward(args.reward)
    gt = gt_reward(args.gt)
    objects = np.array(reward.objects, dtype=np.float64)
    gt = type(gt)(gt.features, gt.weights, objects)  # the reward's scene
    planner = _planner(args)
    out: dict[str, Any] = {"reward": args.reward, "metric": args.metric, "gt": args.gt}
    states = test_states(_positive(args.states, "--states"), seed=args.seed)
    states[:, 91:97] = objects
    with Ticker(f"reward eval {args.metric}") as progress:
        if args.metric == "reward-accuracy":
            out["mse"] = reward_accuracy(reward.predict_cost(states), gt.predict_cost(states))
            out["n_states"] = len(states)
        else:
            starts, goals = sample_start_goal(_positive(args.pairs, "--pairs"), args.seed, focus=gt.features)
            if args.metric == "behavior-accuracy":
                progress(f"planning {len(starts)} start/goal pairs under the ground truth")
                gt_cost = plan(starts, goals, gt.cost, objects, planner).cost
                progress(f"planning {len(starts)} start/goal pairs under the learned reward")
                result = behavior_accuracy(reward.cost, gt.cost, starts, goals, objects, planner, gt_plan_cost=gt_cost)
                out.update(ratio_mean=result.mean, ratios=result.ratios.tolist())
            else:
                progress(f"planning {len(starts)} start/goal pairs under the ground truth")
                with torch.no_grad():
                    gt_plans = plan(starts, goals, gt.cost, objects, planner).states
                progress(f"sampling {args.samples} trajectories per pair")
                samples = sample_trajectories(starts, goals, objects, _positive(args.samples, "--samples"), planner,
                                              seed=args.seed, progress=progress)
                progress("scoring the optimal and sampled trajectories")
                tp = test_probability(normalised_trajectory_rewards(reward.predict_cost, gt_plans, states),
                                      normalised_trajectory_rewards(reward.predict_cost, samples, states))
                out.update(probability_mean=tp.mean, log_probability_mean=tp.mean_log, beta=tp.beta)
            out["n_pairs"] = len(starts)
    sys.stdout.write(json.dumps(out, indent=1) + "\n")
    return 0
