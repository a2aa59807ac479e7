"""A simulated expert teacher: feature traces the way a person gives them (App. B.1).

For a feature, the expert plans key EE poses with its protocol (:mod:`ferl.teach.protocols`:
start where the feature is high, end where it is low, diverse directions and heights), then moves
the arm there kinesthetically: a human timing profile with hesitations and smooth jitter
(:mod:`ferl.teach.motion`), tracked in joint space by damped-least-squares IK
(:mod:`ferl.teach.ik`) within the joint limits, above the table and free of self-collision.

Two levels:

* :func:`expert_motion` - one dense joint path ``(t, q, v0, vn, scene)`` at 50 Hz (a teleoperation
  service can replay it on the simulated arm);
* :func:`expert_traces` - ``n`` :class:`~ferl.features.traces.FeatureTrace` s, each resampled to
  about 30 states uniformly in time (like the published traces), high -> low, with timestamps,
  object positions and provenance (seed, index, protocol). Deterministic given the seed, and trace
  ``i`` does not depend on ``n``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

from ferl.errors import FerlError
from ferl.features.traces import FeatureTrace
from ferl.robot.jaco import within_limits
from ferl.state import make_states
from ferl.teach.ik import IKConfig, jacobian, rotation, so3_log, solve_ik, track
from ferl.teach.motion import HumanStyle, progress_profile, ramp, resample, smooth_noise
from ferl.teach.protocols import (
    FEATURES,
    PLANNERS,
    Plan,
    TRAIN_LAPTOPS,
    UnreachablePlan,
    default_scene,
    feature_key,
)
from ferl.world.sampling import clear_of_furniture
from ferl.world.scene import Scene

TEACHER_VERSION = "1"
"""Bumped whenever the generated traces change for a given seed (keys of trace caches)."""

SEED_POSTURE = np.array([2.89, 1.77, 4.27, 2.43, 3.31, 3.47, 2.15])
"""A typical posture of the published traces (EE at (-0.78, 0.02, 0.31), hand pointing outward,
elbow up); IK starts from it turned about joint 1 towards the target's azimuth."""
SEED_AZIMUTH = float(np.arctan2(0.0167, -0.779))


@dataclass(frozen=True)
class ExpertConfig:
    """Settings of the simulated expert."""

    style: HumanStyle = field(default_factory=HumanStyle)
    ik: IKConfig = field(default_factory=IKConfig)
    states: tuple[int, int] = (26, 34)
    """Range (inclusive) of the number of states a trace is resampled to."""
    max_attempts: int = 40
    """Plans drawn per trace before giving up (unreachable plans are redrawn)."""
    max_track_error: float = 0.03
    """Largest EE deviation (m) of the tracked path from the (jittered) targets."""
    end_tolerance: float = 0.015
    """Largest EE error (m) at the key poses."""
    max_slow_down: float = 2.5
    """Largest factor by which the person slows a motion down to respect the joint speed limits
    (a plan needing more passes too close to a singularity and is redrawn)."""
    collision_check: bool = True
    """Reject motions touching the table/mount or colliding with themselves (MuJoCo)."""


class ExpertMotion(NamedTuple):
    """A dense joint path of one trace and its labels."""

    t: np.ndarray
    """(T,) time (s) from the start of the motion."""
    q: np.ndarray
    """(T, 7) joint angles."""
    v0: float
    vn: float
    scene: Scene


class TeachingFailed(FerlError, RuntimeError):
    """No executable plan was found within ``max_attempts``."""


_FEATURE_IDS = {k: i for i, k in enumerate(FEATURES)}


@lru_cache(maxsize=1)
def _jaco():
    from ferl.world.mjcf import JacoModel  # imports mujoco: only when the expert teaches

    return JacoModel.create()


def _start_configuration(plan: Plan, config: ExpertConfig) -> np.ndarray:
    """A configuration at the plan's start pose, from the seed posture turned towards it.

    When the start orientation is not reachable and the plan does not teach orientation, the
    position alone is reached from the closest orientation found (people adapt their grip).
    """
    start = plan.poses[0]
    seed = SEED_POSTURE.copy()
    seed[0] -= np.arctan2(start.pos[1], start.pos[0]) - SEED_AZIMUTH  # joint 1 turns the arm (az = -q1 + c)
    res = solve_ik(start.pos, start.rot, seed, q_rest=seed, config=config.ik)
    if res.converged:
        return res.q
    if not plan.track_rotation:
        res = solve_ik(start.pos, None, res.q, q_rest=res.q, config=config.ik)
        if res.converged:
            return res.q
    raise UnreachablePlan("IK found no configuration for the start pose")


def _segment_durations(plan: Plan, rng: np.random.Generator, style: HumanStyle) -> np.ndarray:
    out = []
    for a, b in zip(plan.poses[:-1], plan.poses[1:]):
        length = float(np.linalg.norm(b.pos - a.pos))
        angle = float(np.linalg.norm(so3_log(b.rot @ a.rot.T))) if plan.track_rotation else 0.0
        out.append(max(length / rng.uniform(*style.ee_speed), angle / rng.uniform(*style.rot_speed), style.min_segment))
    return np.array(out)


def _targets(plan: Plan, durations: np.ndarray, noise_seed: int, style: HumanStyle,
             slow: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time (T,), EE position (T, 3) and rotation (T, 3, 3) targets of the plan's motion.

    ``slow`` >= 1 is how much the person slowed down (to respect the joint speed limits): the
    whole motion, wobble and hesitations included, is stretched in time by that factor.
    """
    rng = np.random.default_rng(noise_seed)
    pos, rot = [], []
    for k, (a, b) in enumerate(zip(plan.poses[:-1], plan.poses[1:])):
        s = progress_profile(durations[k], style.rate * slow, rng, style)
        if k:
            s = s[1:]
        d = b.pos - a.pos
        side = np.cross(d, rng.normal(size=3))
        side = side / max(np.linalg.norm(side), 1e-12)
        bow = rng.uniform(-style.bow, style.bow) * np.linalg.norm(d)
        pos.append(a.pos + s[:, None] * d + (bow * np.sin(np.pi * s))[:, None] * side)
        w = so3_log(b.rot @ a.rot.T)
        rot.append(np.stack([rotation(w, si * np.linalg.norm(w)) @ a.rot for si in s]))
    pos, rot = np.concatenate(pos), np.concatenate(rot)
    t = np.arange(len(pos)) / (style.rate * slow)  # nominal time: the wobble is a function of it
    env = ramp(t, style.ramp_s)[:, None]
    pos = pos + env * smooth_noise(t, rng.uniform(*style.jitter), 3, rng, style.jitter_hz)
    wob = env * smooth_noise(t, style.jitter_rot, 3, rng, style.jitter_hz)
    rot = np.stack([rotation(w, np.linalg.norm(w)) @ r for w, r in zip(wob, rot)])
    return np.arange(len(pos)) / style.rate, pos, rot


def _check(q: np.ndarray, config: ExpertConfig) -> None:
    if not np.all(within_limits(q)):
        raise UnreachablePlan("joint path leaves the joint limits")
    if not np.all(clear_of_furniture(q, margin=0.02)):
        raise UnreachablePlan("a link origin comes within 2 cm of the table, mount or floor")
    if config.collision_check:
        jaco = _jaco()
        for qi in q[:: max(1, len(q) // 40)]:
            d = jaco.collide(qi)
            if jaco.self_collision(d) or jaco.table_collision(d):
                raise UnreachablePlan("the arm touches itself or the table")


def realise(plan: Plan, rng: np.random.Generator, config: ExpertConfig = ExpertConfig()) -> ExpertMotion:
    """Move the arm through ``plan`` like a person: returns the dense joint path.

    Raises :class:`UnreachablePlan` when the motion cannot be executed within the limits.
    """
    style = config.style
    q0 = _start_configuration(plan, config)
    durations = _segment_durations(plan, rng, style)
    noise_seed = int(rng.integers(2**63))
    limit = np.asarray(style.joint_speed_limit)
    slow = 1.0
    while True:  # slow down until the joints respect their speed limits
        t, pos, rot = _targets(plan, durations, noise_seed, style, slow)
        q = track(q0, pos, rot if plan.track_rotation else None, q_rest=q0, config=config.ik)
        ratio = float((np.abs(np.diff(q, axis=0)).max(0) / np.diff(t).min() / limit).max())
        if ratio <= 1.0:
            break
        slow *= 1.05 * ratio
        if slow > config.max_slow_down:
            raise UnreachablePlan(f"joints would exceed their speed limits unless {slow:.1f} times slower")
    ee = np.array([jacobian(qi)[0] for qi in q[::5]])
    if np.abs(ee - pos[::5]).max() > config.max_track_error:
        raise UnreachablePlan("IK could not follow the EE path (out of reach or at a joint limit)")
    if np.linalg.norm(jacobian(q[-1])[0] - pos[-1]) > config.end_tolerance:
        raise UnreachablePlan("IK did not reach the end pose")
    _check(q, config)
    return ExpertMotion(t, q, plan.v0, plan.vn, plan.scene)


def _trace_rng(feature: str, seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), _FEATURE_IDS[feature], int(index)])


def _scene_for(key: str, seed: int, index: int, scene: Scene | None) -> Scene:
    if scene is not None:
        if not isinstance(scene, Scene):
            raise ValueError(f"scene: expected a ferl.world.scene.Scene, got {type(scene).__name__}")
        return scene
    return default_scene(key, index, np.random.default_rng([int(seed), 9_999]))


def _motion(key: str, rng: np.random.Generator, scene: Scene, index: int,
            config: ExpertConfig) -> tuple[ExpertMotion, Plan, int]:
    last = ""
    for attempt in range(config.max_attempts):
        try:
            plan = PLANNERS[key](rng, scene, index)
            return realise(plan, rng, config), plan, attempt
        except UnreachablePlan as exc:
            last = str(exc)
    raise TeachingFailed(f"{key}: no executable trace after {config.max_attempts} plans (last: {last})")


def expert_motion(feature: str, rng: np.random.Generator | int, scene: Scene | None = None,
                  index: int = 0, config: ExpertConfig = ExpertConfig()) -> ExpertMotion:
    """One dense kinesthetic motion ``(t, q, v0, vn, scene)`` teaching ``feature``.

    ``index`` picks the protocol variant where a feature has several (between objects);
    ``scene`` defaults to the feature's scene (:func:`ferl.teach.protocols.default_scene`).
    """
    key = feature_key(feature)
    g = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    scene = _scene_for(key, int(g.integers(2**31)), index, scene)
    return _motion(key, g, scene, index, config)[0]


def expert_traces(feature: str, n: int, seed: int = 0, scene: Scene | None = None,
                  config: ExpertConfig = ExpertConfig()) -> list[FeatureTrace]:
    """``n`` simulated expert traces of ``feature`` (high -> low), deterministic given ``seed``."""
    key = feature_key(feature)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected a positive integer, got {n!r}")
    if not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed: expected an integer, got {seed!r}")
    traces = []
    for i in range(int(n)):
        rng = _trace_rng(key, seed, i)
        sc = _scene_for(key, seed, i, scene)
        motion, plan, attempt = _motion(key, rng, sc, i, config)
        n_states = int(rng.integers(config.states[0], config.states[1] + 1))
        ts, qs = resample(motion.t, motion.q, n_states)
        provenance: dict[str, Any] = {
            "teacher": "simulated_expert",
            "feature": key,
            "seed": int(seed),
            "index": i,
            "protocol": plan.kind,
            "attempt": attempt,
            "objects": sc.objects.tolist(),
            "object_labels": list(sc.labels),
            "dense_rate_hz": config.style.rate,
            **{f"plan_{k}": v for k, v in plan.details.items()},
        }
        traces.append(FeatureTrace(
            states=make_states(qs, sc.objects), v0=motion.v0, vn=motion.vn, feature=key,
            name=f"sim_{key}_s{seed}_{i:03d}", timestamps=ts, provenance=provenance,
        ))
    return traces


__all__ = ["ExpertConfig", "ExpertMotion", "TeachingFailed", "expert_motion", "expert_traces", "realise", "TRAIN_LAPTOPS"]
