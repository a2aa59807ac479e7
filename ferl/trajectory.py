"""Joint-space trajectories (demonstrations, plans, executions) with their raw states."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ferl.state import check_states, make_states


@dataclass(frozen=True)
class Trajectory:
    """A trajectory: joint angles over time and the matching (n, 97) raw states."""

    states: np.ndarray
    """(n, 97) raw states; ``states[:, 0:7]`` are the joint angles."""
    timestamps: np.ndarray | None = None
    """(n,) time of each waypoint (s), when known."""
    name: str = "trajectory"
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        s = check_states(self.states, f"trajectory {self.name!r}: states").copy()
        s.setflags(write=False)
        object.__setattr__(self, "states", s)
        if self.timestamps is not None:
            t = np.asarray(self.timestamps, dtype=np.float64)
            if t.shape != (len(s),) or not np.all(np.isfinite(t)):
                raise ValueError(f"trajectory {self.name!r}: timestamps must be {len(s)} finite numbers, got {t.shape}")
            object.__setattr__(self, "timestamps", t)

    @classmethod
    def from_angles(cls, q: np.ndarray, objects: np.ndarray, **kw: Any) -> "Trajectory":
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 7:
            raise ValueError(f"trajectory {kw.get('name', 'trajectory')!r}: q must have shape (n, 7), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"trajectory {kw.get('name', 'trajectory')!r}: q contains non-finite values")
        return cls(make_states(q, objects), **kw)

    @property
    def q(self) -> np.ndarray:
        return self.states[:, 0:7]

    def __len__(self) -> int:
        return len(self.states)
