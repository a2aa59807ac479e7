"""Demonstrations for reward learning: simulated experts and the published real ones.

* Simulated expert (the reference's ME-IRL protocol, REFERENCE_NOTES §4): random start/goal
  configurations (realistic: within the limits, clear of the furniture, no self-collision) whose
  EE positions are more than 0.7 m apart, and for each the planner's optimum under the
  ground-truth reward. By default the pairs are *focused* (App. B.2: the paper's demonstrations
  focus on each feature in turn): pair i is kept only if going straight would incur feature
  i % F; purely random pairs almost never come near the laptop or the human, which leaves those
  weights uninformed. ``noise`` > 0 makes a noisy expert: each demonstration is optimal for its
  own perturbed weights theta_gt * (1 + noise * eps), eps ~ N(0, 1) per feature (the reference's
  "cost perturbation" generator, which keeps every demonstration dynamically feasible).
* Real: the published ``demos_*.p`` (via :func:`ferl.io.dataset.read_dataset_demos`), resampled
  uniformly in time to the planner's 41 waypoints (the reference does the same before IRL).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ferl.planning import PlannerConfig, plan
from ferl.reward.linear import InvalidReward, LinearReward
from ferl.robot.fk import fk
from ferl.trajectory import Trajectory
from ferl.world.sampling import sample_realistic_configs
from ferl.world.scene import DEFAULT_SCENE, Scene

MIN_EE_DISTANCE = 0.7
"""Minimum distance (m) between the start and goal EE positions of a demonstration."""
FOCUS_THRESHOLD = 0.3
"""A focused pair's straight line reaches this (normalised) value of its feature."""


def straight_line_states(starts: np.ndarray, goals: np.ndarray, objects: np.ndarray, n: int = 41) -> np.ndarray:
    """(B, n, 97) states of the joint-space straight lines from ``starts`` to ``goals`` (B, 7)."""
    from ferl.state import make_states

    a = np.linspace(0.0, 1.0, n)[None, :, None]
    q = starts[:, None, :] + a * (goals - starts)[:, None, :]
    return make_states(q, objects)


def sample_start_goal(n: int, rng: np.random.Generator | int, scene: Scene = DEFAULT_SCENE,
                      min_ee_distance: float = MIN_EE_DISTANCE, focus: Sequence[Any] | None = None,
                      focus_threshold: float = FOCUS_THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """(starts (n, 7), goals (n, 7)): realistic configurations in pairs with EE distance > ``min_ee_distance``.

    ``focus`` (features, cycled over the pairs: pair i focuses on ``focus[i % len(focus)]``): a pair is
    kept only if its feature reaches ``focus_threshold`` somewhere on the joint-space straight line
    between start and goal, i.e. if going straight would incur it (App. B.2: demonstrations focused on
    each feature, so that each weight is informed).
    """
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise InvalidReward(f"n: expected a non-negative integer, got {n!r}")
    if not np.isfinite(min_ee_distance) or min_ee_distance < 0:
        raise InvalidReward(f"min_ee_distance: expected a non-negative number, got {min_ee_distance!r}")
    focus = list(focus) if focus else []
    for i, f in enumerate(focus):
        if not callable(getattr(f, "forward", None)):
            raise InvalidReward(f"focus[{i}]: {type(f).__name__} has no forward(states)")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    starts: list[np.ndarray] = []
    goals: list[np.ndarray] = []
    for _ in range(2000):
        if len(starts) >= n:
            break
        q = sample_realistic_configs(64, rng, scene)
        a, b = q[0::2], q[1::2]
        ee_a, ee_b = fk(a)[1][:, -1], fk(b)[1][:, -1]
        keep = np.linalg.norm(ee_a - ee_b, axis=1) > min_ee_distance
        a, b = a[keep], b[keep]
        if focus and len(a):
            import torch

            line = torch.as_tensor(straight_line_states(a, b, scene.objects))
            with torch.no_grad():
                peaks = np.stack([f.forward(line).amax(-1).numpy() for f in focus], axis=1)  # (m, F)
        for j in range(len(a)):
            if len(starts) >= n:
                break
            if focus and peaks[j, len(starts) % len(focus)] < focus_threshold:
                continue
            starts.append(a[j])
            goals.append(b[j])
    else:
        raise InvalidReward(f"sample_start_goal: found only {len(starts)} of {n} pairs (min_ee_distance "
                            f"{min_ee_distance} m, focus threshold {focus_threshold})")
    return np.asarray(starts).reshape(-1, 7), np.asarray(goals).reshape(-1, 7)


@dataclass(frozen=True)
class DemoSet:
    """Demonstrations (n, T, 97) with their start/goal configurations and how they were made."""

    states: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    weights: np.ndarray
    """(n, F) the cost weights each demonstration is optimal for."""

    def trajectories(self, prefix: str = "demo") -> list[Trajectory]:
        times = np.linspace(0.0, 20.0, self.states.shape[1])
        return [Trajectory(s, times, name=f"{prefix}_{i:03d}", provenance={"weights": w.tolist()})
                for i, (s, w) in enumerate(zip(self.states, self.weights))]

    def __len__(self) -> int:
        return len(self.states)


def expert_demos(reward: LinearReward, starts: np.ndarray, goals: np.ndarray,
                 config: PlannerConfig = PlannerConfig(), noise: float = 0.0,
                 rng: np.random.Generator | int = 0) -> DemoSet:
    """Optimal trajectories under ``reward`` (optionally noisy) for the given pairs, in one planner call."""
    if not isinstance(reward, LinearReward):
        raise InvalidReward(f"reward: expected a LinearReward (ground truth), got {type(reward).__name__}")
    if not np.isfinite(noise) or noise < 0:
        raise InvalidReward(f"noise: expected a non-negative number, got {noise!r}")
    starts, goals = np.atleast_2d(starts), np.atleast_2d(goals)
    if starts.shape != goals.shape or starts.shape[1:] != (7,) or len(starts) == 0:
        raise InvalidReward(f"starts, goals: expected equal shapes (n >= 1, 7), got {starts.shape} and {goals.shape}")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    w = np.tile(reward.weights, (len(starts), 1))
    if noise > 0:
        w = w * (1.0 + noise * rng.standard_normal(w.shape))
    from ferl.reward.maxent import RowLinearCost

    cost = reward.cost if noise == 0 else RowLinearCost(reward.features, w, starts, goals)
    p = plan(starts, goals, cost, np.array(reward.objects), config)
    return DemoSet(p.states, starts.copy(), goals.copy(), w)


def simulated_demos(reward: LinearReward, n: int, seed: int = 0, scene: Scene = DEFAULT_SCENE,
                    config: PlannerConfig = PlannerConfig(), noise: float = 0.0,
                    min_ee_distance: float = MIN_EE_DISTANCE, focus: bool = True) -> DemoSet:
    """``n`` simulated expert demonstrations under ``reward`` from random pairs (seeded); ``focus``:
    pair i focuses on the reward's feature i % F (see :func:`sample_start_goal`)."""
    rng = np.random.default_rng(seed)
    starts, goals = sample_start_goal(n, rng, scene, min_ee_distance, reward.features if focus else None)
    return expert_demos(reward, starts, goals, config, noise, rng)


def resample(traj: Trajectory, n: int = 41, objects: np.ndarray | None = None) -> Trajectory:
    """``traj`` resampled to ``n`` states uniformly in time (linear in joint space), states by FK.

    Without timestamps the states are taken as equally spaced in time. ``objects`` (6,) replaces
    the object slots (default: those of the first state).
    """
    from ferl.state import make_states

    if n < 2:
        raise InvalidReward(f"n: expected at least 2 states, got {n!r}")
    q = traj.q
    t = traj.timestamps if traj.timestamps is not None else np.linspace(0.0, 1.0, len(q))
    if np.any(np.diff(t) < 0):
        raise InvalidReward(f"trajectory {traj.name!r}: timestamps must not decrease")
    u = np.linspace(t[0], t[-1], n)
    q_new = np.stack([np.interp(u, t, q[:, j]) for j in range(7)], axis=1)
    obj = traj.states[0, 91:97] if objects is None else np.asarray(objects, dtype=np.float64)
    times = np.linspace(0.0, float(t[-1] - t[0]) if traj.timestamps is not None else 20.0, n)
    return Trajectory(make_states(q_new, obj), times, name=traj.name,
                      provenance={**traj.provenance, "resampled_to": n})


def load_real_demos(path: str | Path, scene: Scene = DEFAULT_SCENE, n: int = 41) -> list[Trajectory]:
    """The published demonstrations of a ``demos_*.p`` file, resampled to ``n`` states."""
    from ferl.io.dataset import read_dataset_demos

    return [resample(t, n, scene.objects) for t in read_dataset_demos(path, scene)]


def load_demos(path: str | Path, n: int = 41) -> list[Trajectory]:
    """Demonstrations from the project's trajectory files (a file or a directory) or an original
    ``demos_*.p`` pickle, each resampled to ``n`` states."""
    from ferl.io.dataset import is_demo_file
    from ferl.io.format import load_trajectories

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"demos: {path} does not exist")
    if path.is_file() and path.suffix == ".p" and is_demo_file(path):
        return load_real_demos(path, n=n)
    return [resample(t, n) for t in load_trajectories(path)]


__all__ = ["DemoSet", "MIN_EE_DISTANCE", "expert_demos", "load_demos", "load_real_demos", "resample",
           "sample_start_goal", "simulated_demos"]
