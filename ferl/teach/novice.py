"""A simulated novice teacher: feature traces the way the user study's non-experts gave them (Sec. 5.1.2).

The paper's user study (Sec. 5.1.2, App. "User Study Instructions") had 12 people with technical
background but no knowledge of FERL teach *table*, *laptop* and *proxemics* (after a 10-minute
familiarisation on *human*) with 10 traces each, dragging a simulated JACO2 with the mouse and
recording / saving / discarding traces with buttons. The paper reports their mistakes only in words;
this module turns each into a parameter of :class:`NoviceConfig` (the docstring of each field says
where its value comes from):

* **Imprecise starts and ends.** "There is no easy way to approximate distances and traces in 3D
  space with a 2D interface" (Sec. 7.2, offline FERL with non-expert users): a novice starts only
  roughly above the object (the depth of a mouse drag is ambiguous) and misjudges where the feature's
  contour is (stops short of it or overshoots it), and starts table traces not as high and ends them
  not as low as an expert. The
  default labels (v0 = 1, vn = 0) are kept: the study's features need no others (Sec. 5.1.1), so a
  start that is not at the feature's maximum is mislabelled, as a real novice's is.
* **Wiggles that break monotonicity.** "I know what it wants, but the interface makes it difficult
  to give those exact traces" (Sec. 5.1.2): a drag is corrected by moving back part of the way, or
  past the end and back, and drags bow more than a hand's motion. The published *expert*
  traces are 85-91 % monotone in the ground truth (REFERENCE_NOTES §2; our simulated expert: about
  the same); the novice's are less (:data:`STATED_MONOTONE` is the rate the tests hold it to).
* **Poorer coverage.** "Surprised that with limited coverage it generalized pretty well" (a
  participant, Sec. 5.1.2), although the familiarisation phase explained "how to give diverse and
  pedagogic feature traces" (App. E): each novice has a favourite side of the object and height and
  explores only a fraction (:attr:`NoviceConfig.coverage`) of the directions and heights an expert
  spreads its traces over (App. B.1: "a few different directions and heights").
* **Uneven pace.** Mouse dragging is stop-and-go: every correction is a separate drag that starts
  and stops (each segment has its own speed bell), drags are slower or faster than an expert's
  kinesthetic motion and hesitations are more frequent and longer (:data:`NOVICE_STYLE`).

What is *not* modelled: a person who misunderstands the feature (the study showed each feature in
3D first, "crucial to ensure that all participants have a standardized understanding"), and
discarded traces (a discarded trace is never given to the learner).

The novice teaches the user study's features, :data:`NOVICE_FEATURES`. It reuses the expert's
machinery (:func:`ferl.teach.expert.realise`: IK within the joint limits, above the table, free of
self-collision, speed-limited) on plans of its own. :func:`novice_traces` is deterministic given
the seed, and trace ``i`` does not depend on ``n``; one seed is one person (their favourite
direction and height), as one participant gave all 10 traces of a feature.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from ferl.features.traces import FeatureTrace
from ferl.state import make_states
from ferl.teach.expert import ExpertConfig, TeachingFailed, realise
from ferl.teach.ik import IKConfig
from ferl.teach.motion import HumanStyle, resample
from ferl.teach.protocols import (
    Plan,
    Pose,
    UnreachablePlan,
    carry_rotation,
    default_scene,
    feature_key,
    hand_rotation,
    proxemics_radius,
    require,
)
from ferl.world.scene import TABLE_CENTER, TABLE_HALF, TABLE_Z, Scene

NOVICE_VERSION = "2"
"""Bumped whenever the generated traces change for a given seed (keys of trace caches)."""

NOVICE_FEATURES = ("human", "table", "laptop", "proxemics")
"""The user study's features: *human* (familiarisation), then *table*, *laptop* and *proxemics*."""

STATED_MONOTONE = (0.55, 0.85)
"""Range of the mean fraction of monotone steps (ground truth, high -> low) of a novice's traces of
each feature: below the published expert traces' 85-91 %, and below the simulated expert's."""

NOVICE_STYLE = HumanStyle(
    ee_speed=(0.03, 0.25),  # expert (0.05, 0.12): drags are sometimes slow and careful, sometimes hasty
    hesitation_prob=0.9,  # expert 0.35: more pauses (re-grabbing the arm with the mouse, re-aiming the view)
    hesitation_s=(0.5, 2.0),  # expert (0.3, 0.8)
    jitter=(0.004, 0.009),  # as the expert's (m), but slow (below): a drift in depth, no hand tremor
    jitter_hz=(0.2, 0.8),  # expert (0.4, 1.6)
    bow=0.18,  # expert 0.08: a drag in the screen plane is not a straight line in 3-D
)
"""The novice's motion: the expert's kinesthetic :class:`~ferl.teach.motion.HumanStyle` with a
wider spread of speeds, more and longer hesitations, a slower wobble and larger bows (uneven pace)."""


@dataclass(frozen=True)
class NoviceConfig:
    """Settings of the simulated novice; the expert's value of each is given for comparison."""

    style: HumanStyle = NOVICE_STYLE
    ik: IKConfig = field(default_factory=IKConfig)
    states: tuple[int, int] = (22, 40)
    """Range (inclusive) of the number of states a trace is resampled to (expert: 26-34): more
    spread, as the pace is."""
    start_error: float = 0.045
    """Standard deviation (m, per horizontal axis) of where a novice starts "right above" the object
    (expert: 0.012). A mouse drag moves the EE in the screen plane, so its depth is a guess: 4.5 cm,
    about a seventh of the 0.3 m radius, puts the start value of *laptop* at 0.7-0.95 of its maximum
    in most traces, while labelled 1. (Calibrated, with :attr:`end_scale` and the table ranges,
    against the study's finding that user features were much closer to the expert's than to random:
    a first version with 6 cm, 0.7-1.4, starts 0.25-0.6 m and ends 0.06-0.3 m gave table and
    proxemics features no better than random.)"""
    end_scale: tuple[float, float] = (0.8, 1.3)
    """Range of the distance a novice moves away as a multiple of the contour's distance (expert
    0.97-1.12): stops short of it (the end, labelled 0, is still above zero) or goes well past it;
    "no easy way to approximate distances ... with a 2D interface" (Sec. 7.2, offline FERL with non-expert users)."""
    coverage: float = 0.25
    """Fraction of the expert's range of directions (all 360 degrees) and heights a novice's traces
    of one feature span, around their favourite side and height: "limited coverage" (Sec. 5.1.2)."""
    table_start: tuple[float, float] = (0.35, 0.65)
    """Height range (m, EE z) of a table trace's start (expert 0.45-0.72: starting "up at a height",
    App. B.1); novices often start lower, so the start labelled 1 is not the highest state."""
    table_end: tuple[float, float] = (0.06, 0.2)
    """Height above the table (m) of a table trace's end (expert 0.07-0.12): stopping short, as it is
    hard to see from a 2-D view how close the hand is to the table."""
    correction_prob: float = 0.6
    """Chance per trace of a mid-way correction: after part of the way the novice drags the arm back
    by :attr:`correction_back` of the distance covered, then on (a break in monotonicity)."""
    correction_back: tuple[float, float] = (0.1, 0.35)
    overshoot_prob: float = 0.35
    """Chance per trace of overshooting the end (by :attr:`overshoot` of the trace's length) and
    coming back to it: for *table* this passes below the end height, for the others beyond the contour."""
    overshoot: tuple[float, float] = (0.1, 0.3)
    drags: tuple[int, int] = (1, 3)
    """Range (inclusive) of the number of separate mouse drags a straight stretch of a trace is made
    of: the cursor reaches the edge of the view or the person re-aims, releases and grabs again, so
    the arm stops between drags and each drag has its own speed (stop-and-go pace)."""
    max_attempts: int = 60
    max_track_error: float = 0.035
    end_tolerance: float = 0.02
    max_slow_down: float = 2.5
    collision_check: bool = True

    def __post_init__(self) -> None:
        for name in ("start_error", "coverage", "correction_prob", "overshoot_prob"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0 or (name != "start_error" and v > 1):
                raise ValueError(f"NoviceConfig.{name}: expected a number in [0, 1]"
                                 f"{' (m, >= 0)' if name == 'start_error' else ''}, got {v!r}")
        if not (1 <= self.drags[0] <= self.drags[1]):
            raise ValueError(f"NoviceConfig.drags: expected a range (lo, hi) with 1 <= lo <= hi, got {self.drags!r}")
        for name in ("states", "end_scale", "table_start", "table_end", "correction_back", "overshoot"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"NoviceConfig.{name}: expected a range (lo, hi) with 0 <= lo <= hi, got {(lo, hi)!r}")
        if self.states[0] < 2:
            raise ValueError(f"NoviceConfig.states: a trace needs at least 2 states, got {self.states!r}")

    def expert_config(self) -> ExpertConfig:
        """The settings of the shared execution (:func:`ferl.teach.expert.realise`)."""
        return ExpertConfig(style=self.style, ik=self.ik, states=self.states, max_attempts=self.max_attempts,
                            max_track_error=self.max_track_error, end_tolerance=self.end_tolerance,
                            max_slow_down=self.max_slow_down, collision_check=self.collision_check)


@dataclass(frozen=True)
class Persona:
    """One novice's habits (drawn once per seed): favourite side and height."""

    direction: float
    """Favourite direction (rad, in the xy plane) to move away from an object, relative to the direction
    from the object towards the robot's base (where the arm can go)."""
    azimuth: float
    """Favourite azimuth offset (rad) of table traces around the side of the table facing the robot."""
    height: float
    """Favourite height in [0, 1] of the expert's height range."""

    @classmethod
    def draw(cls, seed: int) -> "Persona":
        g = np.random.default_rng([int(seed), 77_001])
        return cls(float(g.uniform(-np.pi / 2, np.pi / 2)), float(g.uniform(-1.0, 1.0)), float(g.uniform(0.0, 1.0)))


# --- plans ----------------------------------------------------------------------------------------

def _around(rng: np.random.Generator, centre: float, half_width: float, coverage: float) -> float:
    """A value the novice picks: ``centre`` +- ``coverage`` of ``half_width``."""
    return centre + coverage * rng.uniform(-half_width, half_width)


def _height(rng: np.random.Generator, z_range: tuple[float, float], persona: Persona, coverage: float) -> float:
    lo, hi = z_range
    u = np.clip(_around(rng, persona.height, 0.5, coverage), 0.0, 1.0)
    return float(lo + u * (hi - lo))


def _with_mistakes(points: list[np.ndarray], rng: np.random.Generator, config: NoviceConfig,
                   overshoot_axis: np.ndarray | None = None) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Key EE positions of a start -> end drag with a novice's corrections: part of the way and back
    a little, and past the end and back (along ``overshoot_axis`` if given, else the trace's direction)."""
    start, end = points[0], points[-1]
    out = [start]
    info: dict[str, Any] = {"correction": False, "overshoot": False}
    if rng.random() < config.correction_prob:
        f = rng.uniform(0.35, 0.7)
        a = start + f * (end - start)
        b = start + f * (1.0 - rng.uniform(*config.correction_back)) * (end - start)
        out += [a, b]
        info["correction"] = True
    if rng.random() < config.overshoot_prob:
        d = end - start if overshoot_axis is None else overshoot_axis * np.linalg.norm(end - start)
        out.append(end + rng.uniform(*config.overshoot) * d)
        info["overshoot"] = True
    out.append(end)
    k = [int(rng.integers(config.drags[0], config.drags[1] + 1)) for _ in out[1:]]
    split = [out[0]]
    for a, b, m in zip(out[:-1], out[1:], k):  # each stretch in m drags of random lengths
        cuts = np.sort(rng.uniform(0.2, 0.8, size=m - 1)) if m > 1 else np.zeros(0)
        split += [a + c * (b - a) for c in cuts] + [b]
    info["drags"] = int(sum(k))
    return split, info


def _plan(feature: str, positions: list[np.ndarray], rng: np.random.Generator, scene: Scene, kind: str,
          details: dict[str, Any], rot0: np.ndarray | None = None, track_rotation: bool = False) -> Plan:
    require(*positions)
    rots = [hand_rotation(positions[0], rng) if rot0 is None else rot0]
    for a, b in zip(positions[:-1], positions[1:]):
        rots.append(carry_rotation(rots[-1], a, b, rng))
    return Plan(feature, kind, tuple(Pose(p, r) for p, r in zip(positions, rots)), scene,
                track_rotation=track_rotation, details=details)


def _radial(feature: str, centre_xy: np.ndarray, radius_of: Callable[[float], float], z_range: tuple[float, float],
            rng: np.random.Generator, scene: Scene, persona: Persona, config: NoviceConfig) -> Plan:
    """From roughly above ``centre_xy`` away in (about) the favourite direction, to a misjudged contour."""
    start = np.array([*(centre_xy + rng.normal(scale=config.start_error, size=2)),
                      _height(rng, z_range, persona, config.coverage)])
    towards_base = float(np.arctan2(-centre_xy[1], -centre_xy[0]))
    phi = _around(rng, towards_base + persona.direction, np.pi, config.coverage)
    r = radius_of(phi) * rng.uniform(*config.end_scale)
    end = start + np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(-0.1, 0.1) * config.coverage])
    end[2] = np.clip(end[2], z_range[0], z_range[1] + 0.1)
    positions, info = _with_mistakes([start, end], rng, config)
    return _plan(feature, positions, rng, scene, "radial",
                 {"direction_rad": float(phi), "distance": float(r), "contour": float(radius_of(phi)),
                  "start_offset": float(np.linalg.norm(start[:2] - centre_xy)), **info})


def plan_table(rng: np.random.Generator, scene: Scene, persona: Persona, config: NoviceConfig) -> Plan:
    """From a height down towards the table, on the novice's favourite side, stopping short (often)."""
    rho = _around(rng, 0.525, 0.175, max(config.coverage, 0.5))
    az = np.pi + _around(rng, persona.azimuth, 1.1, config.coverage)
    start = np.array([rho * np.cos(az), rho * np.sin(az), rng.uniform(*config.table_start)])
    drift = rng.uniform(0.0, 0.15) * rng.normal(size=2) / np.sqrt(2)
    end = np.array([*(start[:2] + drift), TABLE_Z + rng.uniform(*config.table_end)])
    lo = np.asarray(TABLE_CENTER[:2]) - np.asarray(TABLE_HALF[:2]) + 0.1
    hi = np.asarray(TABLE_CENTER[:2]) + np.asarray(TABLE_HALF[:2]) - 0.1
    if not (np.all(end[:2] >= lo) and np.all(end[:2] <= hi)):
        raise UnreachablePlan("table trace would end beyond the table top")
    positions, info = _with_mistakes([start, end], rng, config, overshoot_axis=np.array([0.0, 0.0, -1.0]))
    for p in positions:  # an overshoot towards the table stops just above it
        p[2] = max(p[2], TABLE_Z + 0.06)
    roll = rng.uniform(0.0, 2.0 * np.pi)
    rots = [hand_rotation(p, rng, roll=roll + rng.normal(scale=0.15), elevation=(-15.0, 12.0)) for p in positions]
    require(*positions)
    return Plan("table", "down", tuple(Pose(p, r) for p, r in zip(positions, rots)), scene, track_rotation=True,
                details={"start_height": float(start[2]), "end_above_table": float(end[2] - TABLE_Z), **info})


def plan_laptop(rng, scene, persona, config) -> Plan:
    return _radial("laptop", np.asarray(scene.object_b[:2]), lambda phi: 0.3, (0.08, 0.5), rng, scene, persona, config)


def plan_human(rng, scene, persona, config) -> Plan:
    return _radial("human", np.asarray(scene.object_a[:2]), lambda phi: 0.3, (0.1, 0.55), rng, scene, persona, config)


def plan_proxemics(rng, scene, persona, config) -> Plan:
    return _radial("proxemics", np.asarray(scene.object_a[:2]), proxemics_radius, (0.1, 0.55), rng, scene, persona,
                   config)


PLANNERS: dict[str, Callable[[np.random.Generator, Scene, Persona, NoviceConfig], Plan]] = {
    "human": plan_human, "table": plan_table, "laptop": plan_laptop, "proxemics": plan_proxemics,
}


def novice_key(feature: str) -> str:
    """The protocol name of ``feature``; a clear error for features the user study did not have."""
    key = feature_key(feature)
    if key not in PLANNERS:
        raise KeyError(f"feature {feature!r}: the simulated novice teaches only the user study's features "
                       f"{list(NOVICE_FEATURES)}")
    return key


_FEATURE_IDS = {k: i for i, k in enumerate(NOVICE_FEATURES)}


def novice_traces(feature: str, n: int, seed: int = 0, scene: Scene | None = None,
                  config: NoviceConfig = NoviceConfig()) -> list[FeatureTrace]:
    """``n`` simulated novice traces of ``feature`` (labelled high -> low), deterministic given ``seed``
    (one seed is one person); trace ``i`` does not depend on ``n``."""
    key = novice_key(feature)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected a positive integer, got {n!r}")
    if not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed: expected an integer, got {seed!r}")
    if scene is not None and not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a ferl.world.scene.Scene, got {type(scene).__name__}")
    sc = scene if scene is not None else default_scene(key)
    persona = Persona.draw(seed)
    exec_config = config.expert_config()
    traces = []
    for i in range(int(n)):
        rng = np.random.default_rng([int(seed), 50 + _FEATURE_IDS[key], int(i)])
        last = ""
        for attempt in range(config.max_attempts):
            try:  # a person whose favourite motion is out of reach tries a little wider each time
                wider = replace(config, coverage=min(1.0, config.coverage * (1.0 + attempt / 10)))
                plan = PLANNERS[key](rng, sc, persona, wider)
                motion = realise(plan, rng, exec_config)
                break
            except UnreachablePlan as exc:
                last = str(exc)
        else:
            raise TeachingFailed(f"{key}: no executable novice trace after {config.max_attempts} plans (last: {last})")
        n_states = int(rng.integers(config.states[0], config.states[1] + 1))
        ts, qs = resample(motion.t, motion.q, n_states)
        provenance: dict[str, Any] = {
            "teacher": "simulated_novice", "feature": key, "seed": int(seed), "index": i, "protocol": plan.kind,
            "attempt": attempt, "objects": sc.objects.tolist(), "object_labels": list(sc.labels),
            "persona": {"direction": persona.direction, "azimuth": persona.azimuth, "height": persona.height},
            "dense_rate_hz": config.style.rate, **{f"plan_{k}": v for k, v in plan.details.items()},
        }
        traces.append(FeatureTrace(states=make_states(qs, sc.objects), v0=1.0, vn=0.0, feature=key,
                                   name=f"novice_{key}_s{seed}_{i:03d}", timestamps=ts, provenance=provenance))
    return traces


__all__ = ["NOVICE_FEATURES", "NOVICE_STYLE", "NOVICE_VERSION", "NoviceConfig", "Persona", "STATED_MONOTONE",
           "novice_key", "novice_traces"]
