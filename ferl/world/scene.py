"""The FERL world in the robot base frame (z up, m), from the paper's lab set-up.

Geometry of the fixed furniture is constant; object positions are parameters of a ``Scene``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

TABLE_Z = -0.1016
"""Height of the table surface (the ``table`` feature's zero is the base frame, not this)."""

MOUNT_CENTER = (0.0, 0.0, -0.0508)
MOUNT_HALF = (0.1524, 0.4064, 0.0508)
TABLE_CENTER = (-0.4064, 0.0, -0.1143)
TABLE_HALF = (0.8125, 0.4064, 0.0127)
LEG_RADIUS = 0.027
LEG_HALF_LENGTH = 0.3302
LEG_CENTERS = ((0.2936, 0.22, -0.4486), (0.2936, -0.22, -0.4486), (-1.1064, 0.22, -0.4486), (-1.1064, -0.22, -0.4486))
FLOOR_Z = -0.7788
CABINET_CENTER = (0.6, 0.0, 0.0)
CABINET_HALF = (0.1905, 0.381, 0.71)
"""World-frame half extents (the cabinet is rotated 90 deg about z)."""
LAPTOP_HALF = (0.1143, 0.1524, 0.0127)
"""Laptop box; its centre sits at the laptop position shifted down by 0.1016 m (on the table)."""

HUMAN = (-0.2, -0.5, 0.6)
LAPTOP = (-0.8, 0.0, 0.0)
OBJECT1 = (-0.6, -0.2, 0.0)
OBJECT2 = (-0.2, 0.0, 0.0)
HUMAN_OLD = (-0.6, -0.55, 0.0)
"""Human position stored in 10 of the published laptop traces (a spurious difference)."""

LAPTOP_MOVING: tuple[tuple[float, float, float], ...] = (
    (-0.8, 0.0, 0.0), (-0.6, 0.0, 0.0), (-0.4, 0.0, 0.0), (-0.8, 0.2, 0.0), (-0.6, 0.2, 0.0),
    (-0.4, 0.2, 0.0), (-0.8, -0.2, 0.0), (-0.6, -0.2, 0.0), (-0.4, -0.2, 0.0), (-0.5, -0.1, 0.0),
    (-0.7, -0.1, 0.0), (-0.3, -0.1, 0.0), (-0.3, 0.1, 0.0), (-0.5, 0.1, 0.0), (-0.7, 0.1, 0.0),
    (-0.3, 0.3, 0.0), (-0.5, 0.3, 0.0), (-0.7, 0.3, 0.0), (-0.5, -0.3, 0.0), (-0.7, -0.3, 0.0),
    (-0.3, -0.3, 0.0), (-0.6, -0.3, 0.0), (-0.5, -0.2, 0.0), (-0.7, -0.2, 0.0), (-0.3, 0.0, 0.0),
    (-0.5, 0.0, 0.0), (-0.6, 0.1, 0.0), (-0.8, 0.1, 0.0), (-0.4, 0.3, 0.0), (-0.6, 0.3, 0.0),
)
"""Laptop positions L1..L30 of the paper's moving-laptop ("test laptop location") experiment."""


@dataclass(frozen=True)
class Scene:
    """Positions of the two objects whose centres enter the raw state (slots 91:94 and 94:97).

    In most tasks ``object_a`` is the human and ``object_b`` the laptop; for *between objects*
    they are objects 1 and 2.
    """

    object_a: tuple[float, float, float] = HUMAN
    """Centre stored at state[91:94] (human, or object 1)."""
    object_b: tuple[float, float, float] = LAPTOP
    """Centre stored at state[94:97] (laptop, or object 2)."""
    labels: tuple[str, str] = field(default=("human", "laptop"))
    """What the two slots hold."""

    def __post_init__(self) -> None:
        for name in ("object_a", "object_b"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"Scene.{name}: expected 3 finite coordinates, got {getattr(self, name)!r}")

    @property
    def objects(self) -> np.ndarray:
        """(6,) object centres in state order."""
        return np.concatenate([self.object_a, self.object_b]).astype(float)

    def with_laptop(self, xyz: tuple[float, float, float]) -> "Scene":
        return replace(self, object_b=tuple(float(v) for v in xyz))


DEFAULT_SCENE = Scene()
BETWEEN_OBJECTS_SCENE = Scene(OBJECT1, OBJECT2, ("object1", "object2"))
