"""The trace-collection protocols of App. B.1 as plans of key EE poses an expert would move through.

Each ``plan_<feature>(rng, scene, index)`` returns a :class:`Plan`: the start pose (where the
feature is highly expressed), intermediate and end poses (where it is low), and the relative
values ``v0, vn`` the expert would label (App. A). The expert knows the ground-truth formula and
estimates relative values from it, rounded to 10 % (:func:`estimate_relative_value`).

Orientation conventions (measured on the published traces): people hold the hand roughly
horizontal and pointing radially away from the robot base; link 7's z axis is the opposite of the
hand's pointing direction, and the roll about it varies from trace to trace.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ferl.errors import FerlError
from ferl.features.ground_truth import NORMALISERS, canonical_name, ground_truth
from ferl.state import make_states
from ferl.teach.ik import rotation
from ferl.world.scene import BETWEEN_OBJECTS_SCENE, DEFAULT_SCENE, LAPTOP_MOVING, TABLE_CENTER, TABLE_HALF, TABLE_Z, Scene

FEATURES = ("table", "coffee", "laptop", "human", "proxemics", "between_objects", "test_laptop_location")
"""Features the simulated expert can teach."""

HELD_OUT_LAPTOP = 25
"""Index into LAPTOP_MOVING of the laptop position never used for *test laptop location* training
traces (L26 = (-0.5, 0, 0), in the middle of the others); the experiments test there."""

TRAIN_LAPTOPS: tuple[tuple[float, float, float], ...] = tuple(
    p for i, p in enumerate(LAPTOP_MOVING) if i != HELD_OUT_LAPTOP
)

UP = np.array([0.0, 0.0, 1.0])


class UnreachablePlan(FerlError, ValueError):
    """A sampled plan cannot be executed (out of reach, off the table); the expert draws another."""


@dataclass(frozen=True)
class Pose:
    """A key pose of the EE: link 7 origin (3,) and rotation (3, 3) in the base frame."""

    pos: np.ndarray
    rot: np.ndarray


@dataclass(frozen=True)
class Plan:
    """What the expert intends to do for one trace."""

    feature: str
    kind: str
    """Protocol variant (e.g. ``radial``, ``along_line``)."""
    poses: tuple[Pose, ...]
    """Key poses, the first the start (feature high), the last the end (feature low)."""
    scene: Scene
    v0: float = 1.0
    vn: float = 0.0
    track_rotation: bool = False
    """True when the orientation is what is taught (coffee): the IK follows the key rotations.
    Otherwise only the start orientation is set; the person then drags the EE and the wrist
    follows passively (position-only IK with a posture-keeping null-space term)."""
    details: dict = field(default_factory=dict)
    """JSON-serialisable parameters of the plan (for provenance)."""


# --- geometry helpers ---------------------------------------------------------------------------

def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def hand_rotation(pos: np.ndarray, rng: np.random.Generator, roll: float | None = None,
                  azimuth_dev: float = np.radians(20), elevation: tuple[float, float] = (-22.0, 8.0)) -> np.ndarray:
    """A natural hand orientation at ``pos``: pointing roughly radially outward, nearly horizontal.

    Link 7's z axis is minus the pointing direction; ``roll`` about it is uniform when not given.
    """
    az = np.arctan2(pos[1], pos[0]) + rng.uniform(-azimuth_dev, azimuth_dev)
    el = np.radians(rng.uniform(*elevation))
    pointing = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    z = -pointing
    ref = unit(np.cross(UP, z))  # horizontal, perpendicular to z
    x0 = np.cross(z, ref)
    roll = rng.uniform(0.0, 2.0 * np.pi) if roll is None else roll
    x = np.cos(roll) * ref + np.sin(roll) * x0
    return np.stack([x, np.cross(z, x), z], axis=1)


def carry_rotation(rot: np.ndarray, start: np.ndarray, end: np.ndarray, rng: np.random.Generator,
                   drift_deg: float = 8.0) -> np.ndarray:
    """The hand orientation after moving from ``start`` to ``end``: it follows the change of the
    EE's azimuth about the vertical (the hand keeps pointing outward) plus a small random drift."""
    d_az = np.arctan2(end[1], end[0]) - np.arctan2(start[1], start[0])
    d_az = (d_az + np.pi) % (2 * np.pi) - np.pi
    drift = rotation(rng.normal(size=3), np.radians(rng.uniform(0.0, drift_deg)))
    return drift @ rotation(UP, d_az) @ rot


REACH_SHOULDER = np.array([0.0, 0.0, 0.2755])
REACH = 0.84
"""Conservative reach of the EE (link 7 origin) from the shoulder (m); the IK checks the rest."""


def reachable(p: np.ndarray) -> bool:
    """Coarse workspace check: within reach, not over the base or in the cabinet, above the table."""
    rho = np.hypot(p[0], p[1])
    return (np.linalg.norm(p - REACH_SHOULDER) <= REACH and rho >= 0.15 and p[0] <= 0.3
            and p[2] >= TABLE_Z + 0.06 and p[2] <= 0.85)


def require(*points: np.ndarray) -> None:
    for p in points:
        if not reachable(p):
            raise UnreachablePlan(f"EE position {np.round(p, 3).tolist()} is out of the workspace")


def estimate_relative_value(feature: str, pos: np.ndarray, rot: np.ndarray, scene: Scene) -> float:
    """An expert's estimate of a pose's feature value relative to the feature's range, to 10 %."""
    key = canonical_name(feature)
    state = _pose_state(pos, rot, scene)
    v = float(ground_truth(key, state)) / NORMALISERS[key]
    return float(np.clip(np.round(v, 1), 0.0, 1.0))


def _pose_state(pos: np.ndarray, rot: np.ndarray, scene: Scene) -> np.ndarray:
    """A 97-D state carrying only the EE pose and objects (enough for every ground truth)."""
    s = make_states(np.zeros(7), scene.objects).copy()
    s[61:70] = np.asarray(rot).reshape(9)
    s[88:91] = pos
    return s


def _xy(v) -> np.ndarray:
    return np.asarray(v, dtype=float)[:2]


# --- protocols ----------------------------------------------------------------------------------

def _radial(feature: str, centre_xy: np.ndarray, radius_of: Callable[[float], float], z_range: tuple[float, float],
            rng: np.random.Generator, scene: Scene, kind: str = "radial") -> Plan:
    """Start right above ``centre_xy`` and move away in a random direction to the contour at
    distance ``radius_of(direction)`` (the expert overshoots or stops short a little)."""
    start = np.array([*(centre_xy + rng.normal(scale=0.012, size=2)), rng.uniform(*z_range)])
    phi = rng.uniform(-np.pi, np.pi)
    r = radius_of(phi) * rng.uniform(0.97, 1.12)
    end = start + np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(-0.1, 0.1)])
    end[2] = np.clip(end[2], z_range[0], z_range[1] + 0.1)
    require(start, end)
    r0 = hand_rotation(start, rng)
    return Plan(feature, kind, (Pose(start, r0), Pose(end, carry_rotation(r0, start, end, rng))), scene,
                details={"direction_rad": float(phi), "distance": float(r)})


def plan_table(rng: np.random.Generator, scene: Scene, index: int) -> Plan:
    """High above the table, then down (with some sideways drift) until just above it; the hand is
    kept about level so that it does not hit the table (the orientation is tracked)."""
    rho, az = rng.uniform(0.35, 0.7), np.pi + rng.uniform(-1.1, 1.1)
    start = np.array([rho * np.cos(az), rho * np.sin(az), rng.uniform(0.45, 0.72)])
    drift = rng.uniform(0.0, 0.15) * unit(rng.normal(size=2))
    end = np.array([*(start[:2] + drift), TABLE_Z + rng.uniform(0.07, 0.12)])
    lo = np.asarray(TABLE_CENTER[:2]) - np.asarray(TABLE_HALF[:2]) + 0.1
    hi = np.asarray(TABLE_CENTER[:2]) + np.asarray(TABLE_HALF[:2]) - 0.1
    if not (np.all(end[:2] >= lo) and np.all(end[:2] <= hi)):
        raise UnreachablePlan("table trace would end beyond the table top")
    require(start, end)
    roll = rng.uniform(0.0, 2.0 * np.pi)
    r0 = hand_rotation(start, rng, roll=roll, elevation=(-15.0, 5.0))
    r1 = hand_rotation(end, rng, roll=roll + rng.normal(scale=0.15), elevation=(2.0, 12.0))
    return Plan("table", "down", (Pose(start, r0), Pose(end, r1)), scene, track_rotation=True)


def plan_coffee(rng: np.random.Generator, scene: Scene, index: int) -> Plan:
    """Cup upside down (EE x axis pointing down), then rotated about a horizontal axis until
    upright, sometimes while carrying the cup somewhere else."""
    rho, az = rng.uniform(0.35, 0.7), np.pi + rng.uniform(-1.3, 1.3)
    start = np.array([rho * np.cos(az), rho * np.sin(az), rng.uniform(0.1, 0.55)])
    x = unit(-UP + rng.normal(scale=0.08, size=3))
    inward = -unit(np.array([*start[:2], 0.0]))
    z = rotation(UP, rng.uniform(-0.5, 0.5)) @ inward
    z = unit(z - (z @ x) * x)
    r0 = np.stack([x, np.cross(z, x), z], axis=1)
    axis = rotation(UP, rng.uniform(-0.5, 0.5)) @ unit(np.array([z[0], z[1], 0.0]))
    angle = (np.pi - rng.uniform(0.03, 0.22)) * rng.choice([-1.0, 1.0])
    r1 = rotation(axis, angle) @ r0
    if rng.random() < 0.4:
        end = start + np.array([*(rng.uniform(0.05, 0.3) * unit(rng.normal(size=2))), rng.uniform(-0.1, 0.1)])
    else:
        end = start + rng.normal(scale=0.015, size=3)
    require(start, end)
    return Plan("coffee", "upright", (Pose(start, r0), Pose(end, r1)), scene, track_rotation=True,
                details={"rotation_rad": float(angle)})


def plan_laptop(rng: np.random.Generator, scene: Scene, index: int) -> Plan:
    """Above the laptop's middle, then away (many directions and heights) to the 0.3 m radius."""
    return _radial("laptop", _xy(scene.object_b), lambda phi: 0.3, (0.08, 0.5), rng, scene)


def plan_test_laptop_location(rng: np.random.Generator, scene: Scene, index: int) -> Plan:
    """As *laptop*, with the laptop wherever ``scene`` puts it (one of the training positions)."""
    p = _radial("test_laptop_location", _xy(scene.object_b), lambda phi: 0.3, (0.08, 0.5), rng, scene)
    return Plan(p.feature, p.kind, p.poses, p.scene, details={**p.details, "laptop": list(scene.object_b)})


def plan_human(rng: np.random.Generator, scene: Scene, index: int) -> Plan:
    """Above the human, then away to the 0.3 m radius (the user study's familiarisation feature)."""
    return _radial("human", _xy(scene.object_a), lambda phi: 0.3, (0.1, 0.55), rng, scene)


def proxemics_radius(phi: float) -> float:
    """Distance from the human to the zero contour of *proxemics* in direction ``phi``: the ellipse
    with semi-axes 0.3 m (x, sides) and 0.9 m (y, in front)."""
    return 0.3 / np.sqrt(np.cos(phi) ** 2 + (np.sin(phi) / 3.0) ** 2)


def plan_proxemics(rng: np.random.Generator, scene: Scene, index: int) -> Plan:
    """Right in front of the human, then away to the ellipse: far in front, less to the sides."""
    return _radial("proxemics", _xy(scene.object_a), proxemics_radius, (0.1, 0.55), rng, scene)


BETWEEN_KINDS = ("object_radial", "object_radial", "object_radial", "along_line", "along_line",
                 "perpendicular", "perpendicular", "perpendicular", "turn_away", "turn_away")
"""Trace types of *between objects* by trace index (App. B.1; 12/8/12/8 of 40)."""

BETWEEN_ZERO = 0.25
"""Where *between objects* reaches zero: 0.2 - 0.8 d = 0 at d = 0.25 m from the segment O1O2
(the distance to the segment never exceeds the distance to either object, so the 0.8 d_line term
is always the minimum: the ground truth is a 0.25 m 'capsule' around the segment)."""


def plan_between_objects(rng: np.random.Generator, scene: Scene, index: int) -> Plan:
    """One of the App. B.1 trace types, chosen by ``index`` (see :data:`BETWEEN_KINDS`):

    * ``object_radial``: on top of an object, moving away radially (away from the other object) to
      the zero contour, or (one in three) stopping half-way with the end labelled (vn > 0);
    * ``along_line``: along the segment between the objects at some height, labelled start = end
      (on the segment the feature is at its maximum, so v0 = vn = 1);
    * ``perpendicular``: from a point on (or just beside) the segment perpendicularly away to the
      zero contour, the start labelled with its estimated value;
    * ``turn_away``: from one object towards the other, then turning away orthogonally.
    """
    kind = BETWEEN_KINDS[index % len(BETWEEN_KINDS)]
    o1, o2 = _xy(scene.object_a), _xy(scene.object_b)
    u = unit(o2 - o1)
    nrm = np.array([-u[1], u[0]])
    z = rng.uniform(0.06, 0.5)
    dz = lambda: rng.uniform(-0.08, 0.08)  # noqa: E731
    side = rng.choice([-1.0, 1.0])
    if kind == "object_radial":
        first = rng.random() < 0.5
        centre, away = (o1, -u) if first else (o2, u)
        phi = np.arctan2(away[1], away[0]) + rng.uniform(-np.pi / 2, np.pi / 2)
        dist = BETWEEN_ZERO * rng.uniform(0.97, 1.1)
        if rng.random() < 1 / 3:
            dist = rng.uniform(0.08, 0.18)
        start_xy = centre + rng.normal(scale=0.01, size=2)
        pts = [start_xy, start_xy + dist * np.array([np.cos(phi), np.sin(phi)])]
    elif kind == "along_line":
        a, b = rng.uniform(0.0, 0.1), rng.uniform(0.9, 1.0)
        if rng.random() < 0.5:
            a, b = b, a
        seg = o2 - o1
        pts = [o1 + a * seg, o1 + b * seg]
    elif kind == "perpendicular":
        foot = o1 + rng.uniform(0.2, 0.8) * (o2 - o1)
        offset = 0.0 if rng.random() < 0.5 else rng.uniform(0.03, 0.12)
        pts = [foot + side * offset * nrm, foot + side * BETWEEN_ZERO * rng.uniform(0.97, 1.1) * nrm]
    else:  # turn_away
        first = rng.random() < 0.5
        origin, direction = (o1, u) if first else (o2, -u)
        corner = origin + rng.uniform(0.3, 0.7) * np.linalg.norm(o2 - o1) * direction
        pts = [origin, corner, corner + side * BETWEEN_ZERO * rng.uniform(0.97, 1.1) * nrm]
    positions = [np.array([*pts[0], z])]
    for p in pts[1:]:
        positions.append(np.array([*p, np.clip(positions[-1][2] + dz(), 0.05, 0.55)]))
    require(*positions)
    rots = [hand_rotation(positions[0], rng)]
    for a, b in zip(positions[:-1], positions[1:]):
        rots.append(carry_rotation(rots[-1], a, b, rng))
    v0 = estimate_relative_value("between_objects", positions[0], rots[0], scene)
    vn = estimate_relative_value("between_objects", positions[-1], rots[-1], scene)
    if v0 < vn:
        raise UnreachablePlan("between objects plan would start lower than it ends")
    poses = tuple(Pose(p, r) for p, r in zip(positions, rots))
    return Plan("between_objects", kind, poses, scene, v0=v0, vn=vn)


PLANNERS: dict[str, Callable[[np.random.Generator, Scene, int], Plan]] = {
    "table": plan_table,
    "coffee": plan_coffee,
    "laptop": plan_laptop,
    "human": plan_human,
    "proxemics": plan_proxemics,
    "between_objects": plan_between_objects,
    "test_laptop_location": plan_test_laptop_location,
}


def feature_key(feature: str) -> str:
    """The protocol name of ``feature`` (accepts ``-``/space spellings); raises KeyError if unknown."""
    key = feature.strip().lower().replace("-", "_").replace(" ", "_")
    key = {"betweenobjects": "between_objects", "between": "between_objects",
           "laptopmoving": "test_laptop_location", "test_laptop": "test_laptop_location"}.get(key, key)
    if key not in PLANNERS:
        raise KeyError(f"no teaching protocol for feature {feature!r}; known: {list(FEATURES)}")
    return key


def default_scene(feature: str, index: int = 0, rng: np.random.Generator | None = None) -> Scene:
    """The scene a feature is taught in; for *test laptop location* one of :data:`TRAIN_LAPTOPS`
    (the laptop positions are cycled in a seeded random order)."""
    key = feature_key(feature)
    if key == "between_objects":
        return BETWEEN_OBJECTS_SCENE
    if key == "test_laptop_location":
        order = (rng or np.random.default_rng(0)).permutation(len(TRAIN_LAPTOPS))
        return DEFAULT_SCENE.with_laptop(TRAIN_LAPTOPS[order[index % len(order)]])
    return DEFAULT_SCENE
