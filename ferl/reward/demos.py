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
* Human-like (:func:`human_demos`, :class:`HumanDemoConfig`): what a person recording a demonstration
  on the physical robot gives (App. B.2, D: "near-optimal", about 64 states each): the optimum
  for the person's own trade-off between the features, followed with a smooth deviation of the path
  and at a person's uneven pace, recorded at a fixed rate, then resampled uniformly in time to the
  planner's waypoints as the reference does with its real demonstrations. Every parameter is
  measured on the published demonstrations (see :class:`HumanDemoConfig`).
* Real: the published ``demos_*.p`` (via :func:`ferl.io.dataset.read_dataset_demos`), resampled
  uniformly in time to the planner's 41 waypoints (the reference does the same before IRL).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ferl.planning import PlannerConfig, plan
from ferl.reward.linear import InvalidReward, LinearReward
from ferl.robot.fk import fk
from ferl.trajectory import Trajectory
from ferl.world.sampling import sample_realistic_configs
from ferl.world.scene import DEFAULT_SCENE, TABLE_Z, Scene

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
    """(n, F) the cost weights each demonstration is optimal for (human-like: the person's own)."""
    recordings: tuple[Trajectory, ...] = field(default=(), repr=False)
    """Human-like demonstrations: each as recorded (its own number of states, timestamps), before
    the resampling to the planner's waypoints that ``states`` holds; empty for exact ones."""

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


@dataclass(frozen=True)
class HumanDemoConfig:
    """A simulated person demonstrating on the physical robot. Measured on the 60 published
    demonstrations (``demos_*.p``; states taken as equally spaced in time, as the reference does;
    ``tests/reward/test_demos.py`` re-measures them when ``../shared`` is present):

    * 63.2 +- 19.0 states (28-116; the paper: "64 on average");
    * joint-space progress at each tenth of the time 0.11, 0.24, 0.36, 0.47, 0.56, 0.65, 0.75, 0.87,
      0.96: a steady pace that varies (EE speed from state to state: coefficient of variation 0.56-0.61)
      and a slow last tenth (the approach to the goal, at 0.4 of the mean speed);
    * their paths are 1.45 times as long in joint space as the planner's optima between the same
      start and goal, and their cost under the offline tasks' ground truth is 1.8-1.9 times the
      optimum's (median; 10-90 %: 1.3-3.2).

    The defaults reproduce the first two (progress within 0.05 at every tenth; the EE step's variation
    is higher, 0.65-0.7, most of it from the planned path's own geometry). The path and cost excess
    they give is much smaller (about 1.03 and 1.05 median) than the published demonstrations': those
    were recorded for tasks whose exact trade-off and scene we do not know, and wiggles of the hand
    along the path are not modelled, so we do not calibrate a larger sub-optimality to them; the
    human-like demonstrator is a *floor* of how far from exact a person's demonstrations are.
    """

    weight_noise: float = 0.3
    """Standard deviation of the log of each feature's weight in the person's own trade-off,
    theta_i exp(sigma eps - sigma^2 / 2): the person is "near-optimal" for a reward like the truth."""
    path_noise: float = 0.15
    """RMS (rad) per joint of the smooth deviation of the person's path from that optimum: sine modes
    k = 1..``path_modes`` (zero at start and goal), amplitude of mode k s.d. ``path_noise / k``."""
    path_modes: int = 3
    near_table: float = 0.1
    """Height (m) above the planner's table margin below which the deviation fades out (quadratically):
    along the table a person follows it rather than wandering through it."""
    states_mean: float = 63.2
    states_sd: float = 19.0
    states_range: tuple[int, int] = (28, 116)
    """Number of recorded states: normal(``states_mean``, ``states_sd``) clipped to ``states_range``."""
    pace_noise: float = 0.3
    """Standard deviation of the log of the speed along the path (a smooth random function of time)."""
    pace_modes: int = 4
    """Sinusoids (1-4 periods per demonstration) of the pace's log."""
    ramp_in: float = 0.02
    ramp_out: float = 0.18
    """Fractions of the duration over which the person speeds up at the start and slows down to the goal."""
    duration_s: float = 20.0
    """Duration given to the recording (the published demonstrations have no timestamps; the planner's horizon)."""

    def __post_init__(self) -> None:
        for name in ("weight_noise", "path_noise", "pace_noise", "states_sd", "near_table"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise InvalidReward(f"HumanDemoConfig.{name}: expected a non-negative number, got {v!r}")
        for name in ("ramp_in", "ramp_out"):
            v = getattr(self, name)
            if not np.isfinite(v) or not 0 <= v < 0.5:
                raise InvalidReward(f"HumanDemoConfig.{name}: expected a fraction in [0, 0.5), got {v!r}")
        lo, hi = self.states_range
        if not (2 <= lo <= hi):
            raise InvalidReward(f"HumanDemoConfig.states_range: expected 2 <= lo <= hi, got {self.states_range!r}")
        for name in ("path_modes", "pace_modes"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise InvalidReward(f"HumanDemoConfig.{name}: expected a positive integer, got {getattr(self, name)!r}")
        if not np.isfinite(self.duration_s) or self.duration_s <= 0:
            raise InvalidReward(f"HumanDemoConfig.duration_s: expected a positive number, got {self.duration_s!r}")


def pace_statistics(trajectories: Sequence[Trajectory]) -> dict[str, Any]:
    """How demonstrations were recorded: number of states, mean joint-space progress at each tenth of
    the states (taken as equally spaced in time) and the coefficient of variation of the EE's step
    length. Measures the published demonstrations and the human-like ones alike."""
    if not trajectories:
        raise InvalidReward("pace_statistics: expected at least one trajectory")
    lengths, progress, cvs = [], [], []
    for t in trajectories:
        q = t.q
        steps = np.linalg.norm(np.diff(q, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(steps)]) / max(steps.sum(), 1e-12)
        progress.append(np.interp(np.linspace(0.0, 1.0, 11), np.linspace(0.0, 1.0, len(cum)), cum)[1:-1])
        ee = np.linalg.norm(np.diff(t.states[:, 88:91], axis=0), axis=1)
        cvs.append(ee.std() / max(ee.mean(), 1e-12))
        lengths.append(len(q))
    return {"states_mean": float(np.mean(lengths)), "states_sd": float(np.std(lengths)),
            "states_min": int(min(lengths)), "states_max": int(max(lengths)),
            "progress_at_tenths": np.mean(progress, axis=0).tolist(), "ee_step_cv": float(np.mean(cvs))}


PUBLISHED_PROGRESS = (0.109, 0.241, 0.363, 0.468, 0.561, 0.653, 0.754, 0.865, 0.961)
"""Mean joint-space progress at each tenth of the 60 published demonstrations (:func:`pace_statistics`)."""


def human_pace(n: int, rng: np.random.Generator, human: HumanDemoConfig = HumanDemoConfig()) -> np.ndarray:
    """Progress s (n,) from 0 to 1 along the path at ``n`` equally spaced times: speed
    ramp_in(t) ramp_out(t) exp(g(t)), g a smooth random function of s.d. ``pace_noise``."""
    t = np.linspace(0.0, 1.0, 4 * n)
    g = np.zeros_like(t)
    for _ in range(human.pace_modes):
        f, ph = rng.uniform(1.0, 4.0), rng.uniform(0.0, 2.0 * np.pi)
        g += np.sqrt(2.0 / human.pace_modes) * human.pace_noise * np.sin(2.0 * np.pi * f * t + ph)

    def smooth(x: np.ndarray) -> np.ndarray:
        x = np.clip(x, 0.0, 1.0)
        return x * x * (3.0 - 2.0 * x)

    ramp = np.ones_like(t)
    if human.ramp_in > 0:
        ramp *= 0.15 + 0.85 * smooth(t / human.ramp_in)
    if human.ramp_out > 0:
        ramp *= 0.15 + 0.85 * smooth((1.0 - t) / human.ramp_out)
    v = ramp * np.exp(g)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    return np.interp(np.linspace(0.0, 1.0, n), t, s / s[-1])


def _deviation(u: np.ndarray, rng: np.random.Generator, human: HumanDemoConfig) -> np.ndarray:
    """(len(u), 7) smooth joint offsets, zero at u = 0 and 1."""
    k = np.arange(1, human.path_modes + 1)
    a = rng.normal(size=(len(k), 7)) * (human.path_noise * np.sqrt(2.0) / k)[:, None]
    return (np.sin(np.pi * u[:, None, None] * k[None, :, None]) * a[None]).sum(1)


def _follow(q_opt: np.ndarray, objects: np.ndarray, rng: np.random.Generator, human: HumanDemoConfig,
            table_margin: float) -> tuple[np.ndarray, np.ndarray, float]:
    """One person's recording (times (n,), joint angles (n, 7), the scale kept of the deviation) of
    the path ``q_opt`` (T, 7)."""
    from ferl.robot.jaco import within_limits
    from ferl.world.sampling import clear_of_furniture

    seg = np.linalg.norm(np.diff(q_opt, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)]) / max(seg.sum(), 1e-12)  # arc-length parameter of the optimum
    u = np.linspace(0.0, 1.0, 201)
    base = np.stack([np.interp(u, arc, q_opt[:, j]) for j in range(7)], axis=1)
    # near the table the person follows the optimum closely (the hand slides along it): the deviation
    # fades out where the lowest link comes within ``near_table`` of the planner's table margin
    z_low = fk(base)[1][..., 2].min(-1) - (TABLE_Z + table_margin)
    envelope = np.clip(z_low / human.near_table, 0.0, 1.0) ** 2
    dev = _deviation(u, rng, human) * envelope[:, None]
    ok_base = within_limits(base) & clear_of_furniture(base, margin=table_margin)
    scale = 1.0
    for _ in range(6):  # a person does not hit the table or force a joint past its limit: less deviation
        path = base + scale * dev
        if np.all((within_limits(path) & clear_of_furniture(path, margin=table_margin)) | ~ok_base):
            break
        scale *= 0.6
    else:
        path, scale = base, 0.0
    lo, hi = human.states_range
    n = int(np.clip(round(rng.normal(human.states_mean, human.states_sd)), lo, hi))
    s = human_pace(n, rng, human)
    q = np.stack([np.interp(s, u, path[:, j]) for j in range(7)], axis=1)
    q[0], q[-1] = q_opt[0], q_opt[-1]
    return np.linspace(0.0, human.duration_s, n), q, scale


def human_demos(reward: LinearReward, starts: np.ndarray, goals: np.ndarray,
                config: PlannerConfig = PlannerConfig(), human: HumanDemoConfig = HumanDemoConfig(),
                rng: np.random.Generator | int = 0, n_waypoints: int | None = None) -> DemoSet:
    """Human-like demonstrations under ``reward`` for the given pairs (see :class:`HumanDemoConfig`):
    ``states`` resampled uniformly in time to ``n_waypoints`` (default: the planner's), ``recordings``
    as recorded. One planner call for all; demonstration i depends only on ``rng`` and i.

    With the defaults, on the offline tasks' focused pairs, the median ground-truth cost of a
    demonstration (41 states) is 1.02-1.3 times the exact optimum's (``tests/reward/test_demos.py``);
    now and then one is cheaper, where the person's own trade-off led the planner to a better local
    optimum than the exact one found.
    """
    if not isinstance(reward, LinearReward):
        raise InvalidReward(f"reward: expected a LinearReward (ground truth), got {type(reward).__name__}")
    if not isinstance(human, HumanDemoConfig):
        raise InvalidReward(f"human: expected a HumanDemoConfig, got {type(human).__name__}")
    starts, goals = np.atleast_2d(starts), np.atleast_2d(goals)
    if starts.shape != goals.shape or starts.shape[1:] != (7,) or len(starts) == 0:
        raise InvalidReward(f"starts, goals: expected equal shapes (n >= 1, 7), got {starts.shape} and {goals.shape}")
    seed = int(rng.integers(2**63)) if isinstance(rng, np.random.Generator) else int(rng)
    gens = [np.random.default_rng([seed, i]) for i in range(len(starts))]
    eps = np.stack([g.standard_normal(len(reward.weights)) for g in gens])
    sigma = human.weight_noise
    w = reward.weights[None, :] * np.exp(sigma * eps - 0.5 * sigma**2)
    from ferl.reward.maxent import RowLinearCost

    objects = np.array(reward.objects)
    p = plan(starts, goals, RowLinearCost(reward.features, w, starts, goals), objects, config)
    n_out = config.n_upsampled if n_waypoints is None else int(n_waypoints)
    recordings, states = [], []
    for i, (q_opt, g) in enumerate(zip(p.q, gens)):
        t, q, scale = _follow(np.asarray(q_opt, dtype=np.float64), objects, g, human, config.table_margin)
        rec = Trajectory.from_angles(q, objects, timestamps=t, name=f"human_demo_{i:03d}",
                                     provenance={"demonstrator": "human", "weights": w[i].tolist(), "index": i,
                                                 "deviation_scale": scale})
        recordings.append(rec)
        states.append(resample(rec, n_out, objects).states)
    return DemoSet(np.stack(states), starts.copy(), goals.copy(), w, tuple(recordings))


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


__all__ = ["DemoSet", "HumanDemoConfig", "MIN_EE_DISTANCE", "PUBLISHED_PROGRESS", "expert_demos", "human_demos",
           "human_pace", "load_demos", "load_real_demos", "pace_statistics", "resample",
           "sample_start_goal", "simulated_demos"]
