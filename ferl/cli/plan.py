"""``ferl plan``: an optimal trajectory from a start to a goal configuration under a reward."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from ferl.cli.main import COMMANDS

SCENES = ("default", "between-objects")
"""Scene names (as ``ferl serve sim --scene``); ``between`` is the old spelling of ``between-objects``."""
PLANNER_ITERATIONS = 50
PLANNER_INITS = 1
"""= ``PlannerConfig.iterations`` / ``.n_inits``, without importing torch for --help."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help=COMMANDS["plan"][1],
                       description="Trajectory optimisation (the project's TrajOpt). Prints JSON with the "
                                   "upsampled joint-angle waypoints, their times, the cost and the config.")
    p.add_argument("--reward", required=True,
                   help="a reward file (ferl.reward.io.load_reward) or a ground-truth spec such as "
                        "'gt:table=1,laptop=1' (normalised ground-truth features, weight 1 by default)")
    p.add_argument("--start", required=True, help="7 comma-separated joint angles (rad, or deg with --degrees)")
    p.add_argument("--goal", required=True, help="7 comma-separated joint angles (rad, or deg with --degrees)")
    p.add_argument("--degrees", action="store_true", help="--start/--goal are in degrees")
    p.add_argument("--objects", help="6 comma-separated object centres (slot a xyz, slot b xyz); default: the "
                                     "reward's objects, else the scene's")
    p.add_argument("--scene", choices=SCENES, default="default", type=_scene_name,
                   help="scene of the objects (when neither --objects nor the reward gives them)")
    p.add_argument("--iterations", type=int, default=PLANNER_ITERATIONS, help="optimiser iterations")
    p.add_argument("--inits", type=int, default=PLANNER_INITS, help="initialisations per problem")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbed initialisations")
    p.add_argument("--out", help="write the JSON to this file instead of stdout (a one-line summary is printed)")
    p.set_defaults(func=_plan)


def _scene_name(text: str) -> str:
    return "between-objects" if text == "between" else text


def _vector(text: str, n: int, name: str, degrees: bool = False) -> np.ndarray:
    from ferl.planning import PlannerInputError

    try:
        values = [float(v) for v in text.replace(" ", ",").split(",") if v]
    except ValueError:
        raise PlannerInputError(f"{name}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n:
        raise PlannerInputError(f"{name}: expected {n} comma-separated numbers, got {len(values)}")
    a = np.array(values)
    return np.radians(a) if degrees else a


def load_state_cost(spec: str):
    """(state_cost, objects or None) of a ground-truth spec or a reward file."""
    from ferl.planning import parse_gt_spec

    if spec.startswith("gt:"):
        return parse_gt_spec(spec), None
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"reward: no such file {spec!r} (or use a spec like 'gt:table=1,laptop=1')")
    try:
        from ferl.reward.io import load_reward
    except ImportError as exc:  # the reward package is another area of the project
        raise ValueError(f"reward: cannot load reward files ({exc}); use a spec like 'gt:table=1'") from None
    reward = load_reward(path)
    objects = getattr(reward, "objects", None)
    return reward.state_cost, None if objects is None else np.asarray(objects, dtype=float)


def _plan(args: argparse.Namespace) -> int:
    from ferl.jsonable import jsonable
    from ferl.planning import PlannerConfig, plan
    from ferl.world.scene import BETWEEN_OBJECTS_SCENE, DEFAULT_SCENE

    state_cost, reward_objects = load_state_cost(args.reward)
    start = _vector(args.start, 7, "start", args.degrees)
    goal = _vector(args.goal, 7, "goal", args.degrees)
    if args.objects:
        objects = _vector(args.objects, 6, "objects")
    elif reward_objects is not None:
        objects = reward_objects
    else:
        objects = (DEFAULT_SCENE if args.scene == "default" else BETWEEN_OBJECTS_SCENE).objects
    config = PlannerConfig(iterations=args.iterations, n_inits=args.inits, seed=args.seed)
    result = plan(start, goal, state_cost, objects, config)
    out = {
        "q": result.q[0].tolist(),
        "times": result.times.tolist(),
        "waypoints": result.waypoints[0].tolist(),
        "cost": float(result.cost[0]),
        "initial_cost": float(result.initial_cost[0]),
        "feasible": bool(result.feasible[0]),
        "ee_xyz": result.states[0, :, 88:91].tolist(),
        "reward": args.reward,
        "objects": np.asarray(objects).tolist(),
        "config": jsonable(dataclasses.asdict(config)),
    }
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
        print(f"wrote {args.out}: cost {out['cost']:.4g} (initial {out['initial_cost']:.4g}), "
              f"{'feasible' if out['feasible'] else 'INFEASIBLE'}, {len(out['waypoints'])} waypoints")
    else:
        sys.stdout.write(text + "\n")
    return 0
