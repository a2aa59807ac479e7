"""The canonical 97-D raw state of FERL (the published dataset's layout) and its input subspaces.

| indices | content |
|---|---|
| 0:7 | joint angles q1..q7 (rad, unwrapped) |
| 7:70 | row-major rotations of links 1..7 (link k at 7 + 9(k-1)) |
| 70:91 | origins of links 1..7 (link k at 70 + 3(k-1)); EE = link 7 = 88:91 |
| 91:94, 94:97 | object centres (human, laptop) or (object 1, object 2) |

:func:`assemble_states` is the layout; :func:`make_states` builds states by the numpy FK,
:func:`ferl.state_torch.make_states_torch` by the torch FK (differentiable, for the planner).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ferl.robot.fk import fk
from ferl.robot.jaco import N_JOINTS

STATE_DIM = 97
ANGLES = slice(0, 7)
ROTATIONS = slice(7, 70)
POSITIONS = slice(70, 91)
OBJECTS = slice(91, 97)
OBJECT_A = slice(91, 94)
OBJECT_B = slice(94, 97)
EE_ROTATION = slice(61, 70)
EE_POSITION = slice(88, 91)


@dataclass(frozen=True)
class Subspace:
    """A named selection of raw-state indices used as a feature network's input."""

    name: str
    indices: tuple[int, ...]
    description: str

    @property
    def dim(self) -> int:
        return len(self.indices)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Select this subspace from states (..., 97)."""
        return np.asarray(states)[..., list(self.indices)]


def _r(s: slice) -> tuple[int, ...]:
    return tuple(range(s.start, s.stop))


SUBSPACES: dict[str, Subspace] = {
    s.name: s
    for s in (
        Subspace("36d", _r(slice(61, 97)), "EE rotation (9) + link xyz (21) + object xyz (6): the paper's raw state"),
        Subspace("27d", _r(slice(70, 97)), "link xyz (21) + object xyz (6): the positions part of 36d"),
        Subspace("9d", _r(EE_ROTATION), "EE rotation (9): the orientation part of 36d (coffee)"),
        Subspace("6d-laptop", _r(EE_POSITION) + _r(OBJECT_B), "EE xyz + laptop (object b) xyz"),
        Subspace("6d-human", _r(EE_POSITION) + _r(OBJECT_A), "EE xyz + human (object a) xyz"),
        Subspace("9d-objects", _r(EE_POSITION) + _r(OBJECTS), "EE xyz + both objects' xyz (between objects, App. D.1)"),
    )
}
"""The paper's input subspaces (REFERENCE_NOTES §1, App. B.3)."""

HEURISTIC_SPLIT = ("9d", "27d")
"""The two halves of 36d between which the subspace heuristic of App. B.3 chooses."""


def subspace(name: str) -> Subspace:
    try:
        return SUBSPACES[name]
    except KeyError:
        raise KeyError(f"unknown subspace {name!r}; known: {sorted(SUBSPACES)}") from None


def assemble_states(q: np.ndarray, rot: np.ndarray, pos: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """Raw states (..., 97) from joint angles (..., 7), link rotations (..., 7, 3, 3), link origins
    (..., 7, 3) and object centres (6,) or (..., 6) (e.g. the poses MuJoCo reports)."""
    q = np.asarray(q, dtype=np.float64)
    batch = q.shape[:-1]
    objects = np.broadcast_to(np.asarray(objects, dtype=np.float64), batch + (6,))
    return np.concatenate([q, np.reshape(rot, batch + (63,)), np.reshape(pos, batch + (21,)), objects], axis=-1)


def make_states(q: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """Raw states (..., 97) from joint angles (..., 7) and object centres (6,) or (..., 6), by FK."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != N_JOINTS:
        raise ValueError(f"q: expected last dimension 7, got shape {q.shape}")
    rot, pos = fk(q)
    return assemble_states(q, rot, pos, objects)


def check_states(states: np.ndarray, what: str = "states") -> np.ndarray:
    """Validate a (n, 97) float array of finite raw states; raises ValueError naming the problem."""
    a = np.asarray(states)
    if a.ndim != 2 or a.shape[1] != STATE_DIM:
        raise ValueError(f"{what}: expected shape (n, {STATE_DIM}), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{what}: expected numbers, got dtype {a.dtype}")
    bad = ~np.isfinite(a)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(f"{what}: non-finite value at row {row}, column {col} ({int(bad.sum())} in all)")
    return a.astype(np.float64, copy=False)


@dataclass(frozen=True)
class RawState:
    """A batch of raw states (n, 97) with named views; construct with ``RawState.from_angles``."""

    vector: np.ndarray

    def __post_init__(self) -> None:
        v = check_states(self.vector, "RawState.vector")
        v = v.copy()
        v.setflags(write=False)
        object.__setattr__(self, "vector", v)

    @classmethod
    def from_angles(cls, q: np.ndarray, objects: np.ndarray) -> "RawState":
        return cls(make_states(np.atleast_2d(q), objects))

    def __len__(self) -> int:
        return len(self.vector)

    @property
    def angles(self) -> np.ndarray:
        return self.vector[:, ANGLES]

    @property
    def rotations(self) -> np.ndarray:
        """(n, 7, 3, 3) link rotations."""
        return self.vector[:, ROTATIONS].reshape(-1, 7, 3, 3)

    @property
    def positions(self) -> np.ndarray:
        """(n, 7, 3) link origins."""
        return self.vector[:, POSITIONS].reshape(-1, 7, 3)

    @property
    def ee_position(self) -> np.ndarray:
        return self.vector[:, EE_POSITION]

    @property
    def ee_rotation(self) -> np.ndarray:
        return self.vector[:, EE_ROTATION].reshape(-1, 3, 3)

    @property
    def objects(self) -> np.ndarray:
        """(n, 2, 3) object centres (slot a, slot b)."""
        return self.vector[:, OBJECTS].reshape(-1, 2, 3)

