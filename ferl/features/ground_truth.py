"""Ground-truth features of the paper (Sec. 5.1.1; REFERENCE_NOTES §3), in numpy and torch.

Every function takes raw states (..., 97) (numpy array or torch tensor) and returns (...,) raw
feature values; ``NORMALISERS`` gives the feature ranges used to put them on a common scale.
Where the paper and the reference code differ we follow the paper:

* ``table`` is the paper's ``EE^z - T^z`` with the table surface T^z = -0.1016 m; the reference uses
  ``EE^z``. They differ by a constant, which min/max normalisation removes.
* ``human`` uses the 0.3 m radius (the reference also uses 0.4 in one place).
* ``between_objects`` is the paper's ``max(0, 0.2 - min(0.8 d_line, d_O1, d_O2))`` with d_line the
  xy distance to the *segment* O1O2.

The torch versions add 1e-12 under square roots so that gradients stay finite at the centre of an
object (values differ from numpy by at most 1e-6 there).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ferl.state import EE_POSITION, OBJECT_A, OBJECT_B
from ferl.world.scene import TABLE_Z

Array = Any  # numpy.ndarray or torch.Tensor


def _is_torch(x: Array) -> bool:
    return type(x).__module__.startswith("torch")


def _sqrt(x: Array) -> Array:
    if _is_torch(x):
        import torch

        return torch.sqrt(x + 1e-12)
    return np.sqrt(x)


def _relu(x: Array) -> Array:
    return x.clamp(min=0.0) if _is_torch(x) else np.maximum(x, 0.0)


def _minimum(a: Array, b: Array) -> Array:
    if _is_torch(a):
        import torch

        return torch.minimum(a, b)
    return np.minimum(a, b)


def _xy_distance(states: Array, obj: slice) -> Array:
    d = states[..., EE_POSITION][..., :2] - states[..., obj][..., :2]
    return _sqrt((d**2).sum(-1))


def table(states: Array) -> Array:
    """Height of the EE (link 7 origin) above the table surface: EE^z - T^z."""
    return states[..., EE_POSITION.start + 2] - TABLE_Z


def coffee(states: Array) -> Array:
    """How far the cup is from upright: 1 - R_EE[2, 0] (EE x axis against world up)."""
    return 1.0 - states[..., 61 + 6]


def laptop(states: Array) -> Array:
    """max(0, 0.3 - ||EE_xy - L_xy||): being above the laptop (object slot b)."""
    return _relu(0.3 - _xy_distance(states, OBJECT_B))


def human(states: Array) -> Array:
    """max(0, 0.3 - ||EE_xy - H_xy||): being above the human (object slot a)."""
    return _relu(0.3 - _xy_distance(states, OBJECT_A))


def proxemics(states: Array) -> Array:
    """max(0, 0.3 - sqrt((x - Hx)^2 + ((y - Hy)/3)^2)): three times stronger in front of the human."""
    d = states[..., EE_POSITION][..., :2] - states[..., OBJECT_A][..., :2]
    return _relu(0.3 - _sqrt(d[..., 0] ** 2 + (d[..., 1] / 3.0) ** 2))


def between_objects(states: Array) -> Array:
    """max(0, 0.2 - min(0.8 d_line, d_O1, d_O2)) with O1, O2 in slots a, b (paper's variant)."""
    ee = states[..., EE_POSITION][..., :2]
    o1 = states[..., OBJECT_A][..., :2]
    o2 = states[..., OBJECT_B][..., :2]
    seg = o2 - o1
    t = ((ee - o1) * seg).sum(-1) / ((seg**2).sum(-1) + 1e-12)
    t = t.clamp(0.0, 1.0) if _is_torch(t) else np.clip(t, 0.0, 1.0)
    foot = o1 + t[..., None] * seg
    d_line = _sqrt(((ee - foot) ** 2).sum(-1))
    d1 = _sqrt(((ee - o1) ** 2).sum(-1))
    d2 = _sqrt(((ee - o2) ** 2).sum(-1))
    return _relu(0.2 - _minimum(0.8 * d_line, _minimum(d1, d2)))


def efficiency(q: Array) -> Array:
    """Squared joint-space step length ||q_{t+1} - q_t||^2 along trajectories (..., T, 7) -> (..., T-1)."""
    return ((q[..., 1:, :] - q[..., :-1, :]) ** 2).sum(-1)


STATE_FEATURES: dict[str, Callable[[Array], Array]] = {
    "table": table,
    "coffee": coffee,
    "laptop": laptop,
    "human": human,
    "proxemics": proxemics,
    "between_objects": between_objects,
}
"""Features of a single state, by name."""

NORMALISERS: dict[str, float] = {
    "table": 0.98,
    "coffee": 1.0,
    "laptop": 0.3,
    "human": 0.3,
    "proxemics": 0.3,
    "between_objects": 0.2,
    "efficiency": 0.22,
}
"""Feature ranges (REFERENCE_NOTES §3): value / normaliser puts features on a comparable scale."""

ALIASES = {"betweenobjects": "between_objects", "between": "between_objects", "test_laptop": "laptop",
           "laptopmoving": "laptop", "test_laptop_location": "laptop"}


def canonical_name(name: str) -> str:
    """Canonical feature name; raises KeyError listing the known names."""
    key = name.strip().lower().replace("-", "_").replace(" ", "_")
    key = ALIASES.get(key, key)
    if key not in STATE_FEATURES:
        raise KeyError(f"unknown ground-truth feature {name!r}; known: {sorted(STATE_FEATURES)}")
    return key


def ground_truth(name: str, states: Array, normalised: bool = False) -> Array:
    """Value of the named state feature on states (..., 97); divided by its normaliser if asked."""
    key = canonical_name(name)
    value = STATE_FEATURES[key](states)
    return value / NORMALISERS[key] if normalised else value
