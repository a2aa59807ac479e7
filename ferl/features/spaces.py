"""Input spaces beyond the paper's index subspaces: object-relative coordinates.

The paper feeds the network a selection of raw-state entries (``ferl.state.SUBSPACES``: 36d, 27d,
9d, 6d-laptop, ...). Features about objects are functions of where the EE is *relative to* an
object, which a network on absolute coordinates must discover from few traces, and which it
cannot extrapolate to object positions it never saw (App. B.3, *test laptop location*). The
spaces here give it relative coordinates directly, generically (relative vectors and horizontal
distances between the EE and the objects; no feature formula, e.g. no distance to the segment
between the objects):

| name | dim | content |
|---|---|---|
| ``rel-laptop`` | 4 | EE - laptop (xyz), horizontal distance EE-laptop |
| ``rel-human`` | 4 | EE - human (xyz), horizontal distance EE-human |
| ``rel-objects`` | 11 | EE - a, EE - b, b - a (xyz), horizontal distances EE-a, EE-b |
| ``ee-rel`` | 23 | EE rotation (9), EE xyz (3), ``rel-objects`` (11) |
| ``36d+rel`` | 47 | the paper's 36d, ``rel-objects`` (11) |

(Slot a holds the human or object 1, slot b the laptop or object 2.) Every space maps raw states
(..., 97) to (..., dim) and works on numpy arrays and torch tensors alike (differentiable).

:func:`input_space` resolves these and the paper's subspaces by name; every part of
``ferl.features`` takes any of them (``learn_feature(..., space="rel-objects")``, the heuristic's
candidates, ``LearnedFeature`` files, ``ferl feature learn --space``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ferl.state import EE_POSITION, EE_ROTATION, OBJECT_A, OBJECT_B, STATE_DIM, SUBSPACES

Array = Any  # numpy.ndarray or torch.Tensor


def _is_torch(x: Array) -> bool:
    return type(x).__module__.startswith("torch")


def _cat(parts: list[Array]) -> Array:
    if _is_torch(parts[0]):
        import torch

        return torch.cat(parts, dim=-1)
    return np.concatenate(parts, axis=-1)


def _hdist(v: Array) -> Array:
    """Horizontal (xy) length of vectors (..., 3) -> (..., 1)."""
    sq = v[..., 0:1] ** 2 + v[..., 1:2] ** 2
    if _is_torch(v):
        import torch

        return torch.sqrt(sq + 1e-12)
    return np.sqrt(sq)


def _check(states: Array) -> None:
    if states.shape[-1] != STATE_DIM:
        raise ValueError(f"states: expected last dimension {STATE_DIM}, got shape {tuple(states.shape)}")


def rel_laptop(states: Array) -> Array:
    """EE - laptop (xyz) and their horizontal distance: (..., 4)."""
    d = states[..., EE_POSITION] - states[..., OBJECT_B]
    return _cat([d, _hdist(d)])


def rel_human(states: Array) -> Array:
    """EE - human (xyz) and their horizontal distance: (..., 4)."""
    d = states[..., EE_POSITION] - states[..., OBJECT_A]
    return _cat([d, _hdist(d)])


def rel_objects(states: Array) -> Array:
    """EE - a, EE - b, b - a (xyz) and the horizontal distances EE-a, EE-b: (..., 11)."""
    ee, a, b = states[..., EE_POSITION], states[..., OBJECT_A], states[..., OBJECT_B]
    da, db = ee - a, ee - b
    return _cat([da, db, b - a, _hdist(da), _hdist(db)])


def ee_rel(states: Array) -> Array:
    """EE rotation (9), EE xyz (3) and :func:`rel_objects` (11): (..., 23)."""
    return _cat([states[..., EE_ROTATION], states[..., EE_POSITION], rel_objects(states)])


def paper36_rel(states: Array) -> Array:
    """The paper's 36d (EE rotation, link xyz, object xyz) and :func:`rel_objects`: (..., 47)."""
    return _cat([states[..., 61:97], rel_objects(states)])


@dataclass(frozen=True)
class InputSpace:
    """A named map from raw states (..., 97) to network inputs (..., dim), numpy or torch."""

    name: str
    dim: int
    description: str
    fn: Callable[[Array], Array] = field(repr=False)
    indices: tuple[int, ...] | None = None
    """Raw-state indices when the space is a plain selection (the paper's subspaces), else None."""

    def __call__(self, states: Array) -> Array:
        _check(states)
        return self.fn(states)


def _selection(name: str) -> InputSpace:
    sub = SUBSPACES[name]
    idx = list(sub.indices)

    def select(states: Array) -> Array:
        return states[..., idx]

    return InputSpace(name, sub.dim, sub.description, select, tuple(sub.indices))


RELATIVE_SPACES: dict[str, InputSpace] = {
    s.name: s
    for s in (
        InputSpace("rel-laptop", 4, "EE - laptop (xyz) + horizontal distance", rel_laptop),
        InputSpace("rel-human", 4, "EE - human (xyz) + horizontal distance", rel_human),
        InputSpace("rel-objects", 11, "EE - a, EE - b, b - a (xyz) + horizontal distances to a and b", rel_objects),
        InputSpace("ee-rel", 23, "EE rotation (9) + EE xyz (3) + rel-objects (11)", ee_rel),
        InputSpace("36d+rel", 47, "the paper's 36d + rel-objects (11)", paper36_rel),
    )
}
"""The object-relative spaces of this module."""


SELECTORS = ("auto", "cv")
"""Names that choose an input space from the traces instead of naming one: ``auto`` (the
heuristic of App. B.3, :mod:`ferl.features.subspace`) and ``cv`` (cross-validation on held-out
traces, :mod:`ferl.features.selection`)."""
DEFAULT_SPACE = "cv"
"""The input space every entry point uses unless told otherwise (``TrainConfig.space``,
``ferl feature learn``, the feature-learner service, ``ferl up``, the online scenario): measured to
generalise best (docs/results.md). The paper's choices stay available by name: ``36d``, ``27d``,
``auto``."""


def space_names() -> tuple[str, ...]:
    """Every name :func:`input_space` resolves: the paper's subspaces, then the relative spaces."""
    return tuple(SUBSPACES) + tuple(RELATIVE_SPACES)


def input_space(name: str) -> InputSpace:
    """The input space called ``name`` (a ``ferl.state.SUBSPACES`` subspace or a relative space)."""
    if name in RELATIVE_SPACES:
        return RELATIVE_SPACES[name]
    if name in SUBSPACES:
        return _selection(name)
    raise KeyError(f"unknown input space {name!r}; known: {list(space_names())}")
