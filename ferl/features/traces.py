"""Feature traces (Sec. 4.1): state sequences along which a feature decreases monotonically.

Convention: ``FeatureTrace.states[0]`` has the HIGHEST feature value and ``states[-1]`` the lowest
(the paper's high -> low order). The published dataset stores traces low -> high; its importer
reverses them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ferl.errors import FerlError
from ferl.state import STATE_DIM


class InvalidTrace(FerlError, ValueError):
    """A feature trace violates its contract; the message names the trace and the field."""


@dataclass(frozen=True)
class FeatureTrace:
    """One feature trace: states ordered high -> low feature value, with relative values."""

    states: np.ndarray
    """(n, 97) raw states, ``states[0]`` where the feature is highest."""
    v0: float = 1.0
    """Relative feature value of the start, in [0, 1] (App. A); 1 = the domain maximum."""
    vn: float = 0.0
    """Relative feature value of the end, in [0, 1] (App. A); 0 = the domain minimum."""
    feature: str = ""
    """Name of the feature the person was teaching."""
    name: str = "trace"
    """Identifier used in error messages and provenance."""
    timestamps: np.ndarray | None = None
    """(n,) source clock time of each state (s), when known."""
    provenance: dict[str, Any] = field(default_factory=dict)
    """Where the trace came from (file, index, teacher, seed, ...); JSON-serialisable."""

    def __post_init__(self) -> None:
        s = np.asarray(self.states)
        if s.ndim != 2 or s.shape[1] != STATE_DIM:
            raise InvalidTrace(f"trace {self.name!r}: states must have shape (n, {STATE_DIM}), got {s.shape}")
        if len(s) < 2:
            raise InvalidTrace(f"trace {self.name!r}: states needs at least 2 states, got {len(s)}")
        if not np.issubdtype(s.dtype, np.number) or not np.all(np.isfinite(s)):
            raise InvalidTrace(f"trace {self.name!r}: states contains non-finite values")
        for f in ("v0", "vn"):
            v = getattr(self, f)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
                raise InvalidTrace(f"trace {self.name!r}: {f} must be a number in [0, 1], got {v!r}")
        if self.vn > self.v0:
            raise InvalidTrace(f"trace {self.name!r}: vn ({self.vn}) must not exceed v0 ({self.v0})")
        s = s.astype(np.float64, copy=True)
        s.setflags(write=False)
        object.__setattr__(self, "states", s)
        object.__setattr__(self, "v0", float(self.v0))
        object.__setattr__(self, "vn", float(self.vn))
        if self.timestamps is not None:
            t = np.asarray(self.timestamps, dtype=np.float64)
            if t.shape != (len(s),) or not np.all(np.isfinite(t)):
                raise InvalidTrace(f"trace {self.name!r}: timestamps must be {len(s)} finite numbers, got shape {t.shape}")
            object.__setattr__(self, "timestamps", t)

    def __len__(self) -> int:
        return len(self.states)
