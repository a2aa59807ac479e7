"""Kinematic chain of the Kinova JACO2 7-DoF arm (j2s7s300).

Numbers copied from kinova-ros ``j2s7s300.xacro`` (see ``shared/data/j2s7s300_kinematics.json``);
with these origins the FERL dataset's raw joint angles need no offsets.
Link transform: ``T_link_i = prod_{k<=i} Trans(xyz_k) Rot(rpy_k) Rz(q_k)``, world = robot base frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PI = math.pi
N_JOINTS = 7


@dataclass(frozen=True)
class Joint:
    """One hinge joint of the chain."""

    name: str
    origin_xyz: tuple[float, float, float]
    """Child frame origin in the parent frame at q = 0 (m)."""
    origin_rpy: tuple[float, float, float]
    """URDF fixed-axis roll-pitch-yaw, R = Rz(yaw) Ry(pitch) Rx(roll) (rad)."""
    continuous: bool
    """True when the hardware joint is unlimited."""
    lower: float
    upper: float
    """Hardware limits (rad); +-2pi for continuous joints (only nominal)."""


JOINTS: tuple[Joint, ...] = (
    Joint("joint_1", (0.0, 0.0, 0.15675), (0.0, PI, 0.0), True, -2 * PI, 2 * PI),
    Joint("joint_2", (0.0, 0.0016, -0.11875), (-PI / 2, 0.0, PI), False, 0.8203047484373349, 5.462880558742252),
    Joint("joint_3", (0.0, -0.205, 0.0), (-PI / 2, 0.0, 0.0), True, -2 * PI, 2 * PI),
    Joint("joint_4", (0.0, 0.0, -0.205), (PI / 2, 0.0, PI), False, 0.5235987755982988, 5.759586531581287),
    Joint("joint_5", (0.0, 0.2073, -0.0114), (-PI / 2, 0.0, PI), True, -2 * PI, 2 * PI),
    Joint("joint_6", (0.0, 0.0, -0.10375), (PI / 2, 0.0, PI), False, 1.1344640137963142, 5.148721293383272),
    Joint("joint_7", (0.0, 0.10375, 0.0), (-PI / 2, 0.0, PI), True, -2 * PI, 2 * PI),
)

LIMITED = np.array([not j.continuous for j in JOINTS])
LOWER = np.array([j.lower for j in JOINTS])
UPPER = np.array([j.upper for j in JOINTS])

# Fingers (jaco_dynamics.urdf): origin in link_7, rpy, and the tip offset in the finger frame.
FINGER_ORIGINS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.00279, 0.03126, -0.11467), (-1.570796327, 0.649262481663582, 1.35961148639407)),
    ((-0.02226, -0.02707, -0.11482), (-1.570796327, 0.649262481663582, -1.75545216211587)),
    ((0.02226, -0.02707, -0.11482), (-1.570796327, 0.649262481663582, -1.38614049188413)),
)
FINGER_TIP = (0.044, -0.003, 0.0)
FINGER_LIMITS = (0.0, 2.0)
TOOL_OFFSET = (0.0, 0.0, -0.16)
"""Tool point in the link_7 frame (not used by the FERL state)."""


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF rotation R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def joint_origins() -> tuple[np.ndarray, np.ndarray]:
    """Fixed parent->child transforms at q = 0: rotations (7, 3, 3) and translations (7, 3)."""
    rot = np.stack([rpy_matrix(j.origin_rpy) for j in JOINTS])
    trans = np.array([j.origin_xyz for j in JOINTS], dtype=float)
    return rot, trans


def within_limits(q: np.ndarray) -> np.ndarray:
    """True per row of ``q`` (..., 7) where every limited joint is inside its hardware range."""
    q = np.asarray(q)
    ok = (q >= LOWER) & (q <= UPPER)
    return np.all(ok | ~LIMITED, axis=-1)
