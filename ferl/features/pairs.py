"""Training tuples of feature learning (Sec. 4.2) built from feature traces.

All indices point into ONE array of unique states: the traces' states concatenated in order, exact
duplicate rows merged (first occurrence kept). A network is then evaluated once per unique state
and tuples gather their values by index.

* ``ordered_pairs``: for every trace, all ``C(n, 2)`` in-trace pairs ``(i, j)``, ``i < j``; the
  first element comes earlier, so its feature value should be higher (the paper's ``C(n+1, 2)``
  for a trace ``s_0..s_n``). Traces are HIGH -> LOW (``FeatureTrace`` convention).
* ``equivalence_pairs``: start/start and end/end pairs of every two traces: ``2 C(N, 2)``
  (all start pairs first, then all end pairs, each in ``itertools.combinations`` order).
* Relative values (App. A): an equivalence tuple compares *altered* values
  ``phi(s) + c * phi_range`` with, for a start state, ``c = 1 - v0`` and, for an end state,
  ``c = -vn``. Each state uses the ``v0`` / ``vn`` **of its own trace**: the tuple
  ``(s_0^i, s_0^j)`` then asks ``phi(s_0^i) - phi(s_0^j) = (v0^i - v0^j) * phi_range``. (Read
  literally, App. A writes one ``v0`` for both states, whose shifts would cancel; the reference
  code also uses each trace's own label.) Ordered tuples are not altered, as in the paper; the
  reference code also shifts ordered tuples that contain a trace's first or last state.
* A *level* trace (``v0 == vn``, e.g. moving along the segment between two objects, where the
  feature stays at its maximum) says the feature is constant along it, so it gives no ordered
  tuples; it still enters the start/start and end/end equivalence tuples. (The paper's rule, all
  in-trace pairs ordered, would contradict its own labels. On between objects the difference was
  within one standard error in the full features experiment.) One level trace alone implies no
  tuple at all: :class:`NoTuples`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.state import EE_POSITION


def as_trace_list(traces: Sequence[FeatureTrace]) -> list[FeatureTrace]:
    """``traces`` as a non-empty list of :class:`FeatureTrace`; raises InvalidTrace naming the problem."""
    if isinstance(traces, FeatureTrace):
        raise InvalidTrace("traces: expected a list of FeatureTrace, got a single FeatureTrace")
    try:
        traces = list(traces)
    except TypeError:
        raise InvalidTrace(f"traces: expected a list of FeatureTrace, got {type(traces).__name__}") from None
    if not traces:
        raise InvalidTrace("traces: need at least one feature trace, got none")
    for i, t in enumerate(traces):
        if not isinstance(t, FeatureTrace):
            raise InvalidTrace(f"traces[{i}]: expected a FeatureTrace, got {type(t).__name__}")
    return traces


def unique_states(traces: Sequence[FeatureTrace]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Unique states (u, 97) of the concatenated traces and, per trace, the index of each of its states."""
    traces = as_trace_list(traces)
    cat = np.concatenate([t.states for t in traces])
    _, first, inverse = np.unique(cat, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique rows in order of first occurrence
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index = rank[inverse.reshape(-1)]
    bounds = np.cumsum([0] + [len(t) for t in traces])
    per_trace = [index[a:b].astype(np.int64) for a, b in zip(bounds[:-1], bounds[1:])]
    return cat[first[order]].copy(), per_trace


def ordered_pairs(traces: Sequence[FeatureTrace]) -> np.ndarray:
    """(m, 2) int64 in-trace pairs (earlier = higher, later = lower), ``m = sum_k C(n_k, 2)`` over
    the traces that are not level (``v0 == vn`` traces give none)."""
    traces = as_trace_list(traces)
    _, per_trace = unique_states(traces)
    return ordered_index_pairs(per_trace, level_traces(traces))


def level_traces(traces: Sequence[FeatureTrace]) -> list[bool]:
    """Per trace: its relative values say the feature is constant along it (``v0 == vn``)."""
    return [t.v0 == t.vn for t in traces]


def ordered_index_pairs(per_trace: list[np.ndarray], level: Sequence[bool] | None = None) -> np.ndarray:
    """(m, 2) in-trace pairs of state indices (earlier, later) of every trace not marked ``level``."""
    out = [np.zeros((0, 2), np.int64)]
    for k, idx in enumerate(per_trace):
        if level is not None and level[k]:
            continue
        i, j = np.triu_indices(len(idx), k=1)
        out.append(np.stack([idx[i], idx[j]], axis=1))
    return np.concatenate(out).astype(np.int64)


def _trace_pairs(n: int) -> list[tuple[int, int]]:
    return list(itertools.combinations(range(n), 2))


def equivalence_pairs(traces: Sequence[FeatureTrace]) -> np.ndarray:
    """(2 C(N, 2), 2) int64: start/start pairs of every two traces, then their end/end pairs."""
    _, per_trace = unique_states(traces)
    return _equivalence(per_trace)


def _equivalence(per_trace: list[np.ndarray]) -> np.ndarray:
    pairs = _trace_pairs(len(per_trace))
    starts = [(per_trace[a][0], per_trace[b][0]) for a, b in pairs]
    ends = [(per_trace[a][-1], per_trace[b][-1]) for a, b in pairs]
    return np.asarray(starts + ends, dtype=np.int64).reshape(-1, 2)


def equivalence_offsets(traces: Sequence[FeatureTrace]) -> np.ndarray:
    """(2 C(N, 2), 2) coefficients ``c`` of App. A, aligned with :func:`equivalence_pairs`.

    The altered value of an element is ``phi(s) + c * phi_range``: ``c = 1 - v0`` of the state's
    own trace for a start state, ``c = -vn`` of its own trace for an end state.
    """
    traces = as_trace_list(traces)
    pairs = _trace_pairs(len(traces))
    starts = [(1.0 - traces[a].v0, 1.0 - traces[b].v0) for a, b in pairs]
    ends = [(-traces[a].vn, -traces[b].vn) for a, b in pairs]
    return np.asarray(starts + ends, dtype=np.float64).reshape(-1, 2)


PACES = ("none", "time", "ee")
"""Shape priors from the traces' pace (:func:`pace_values`): ``none`` (the paper), ``time`` (the
feature falls evenly in time along a trace), ``ee`` (evenly along the EE's path)."""


def pace_values(trace: FeatureTrace, pace: str) -> np.ndarray:
    """(n,) the values a trace implies if the feature falls from ``v0`` to ``vn`` at the trace's pace:
    evenly per state (``time``: the states are sampled evenly in time) or evenly per metre of the
    EE's path (``ee``)."""
    n = len(trace)
    if pace == "time":
        c = np.linspace(0.0, 1.0, n)
    elif pace == "ee":
        ee = np.asarray(trace.states[:, EE_POSITION], dtype=np.float64)
        d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ee, axis=0), axis=1))])
        c = d / d[-1] if d[-1] > 0 else np.linspace(0.0, 1.0, n)
    else:
        raise ValueError(f"pace: expected one of {PACES[1:]}, got {pace!r}")
    return trace.v0 - (trace.v0 - trace.vn) * c


def pace_tuples(traces: Sequence[FeatureTrace], per_trace: list[np.ndarray], pace: str) -> tuple[np.ndarray, np.ndarray]:
    """Relative-value tuples (App. A's scheme, extended from the trace ends to every state): each
    inner state ``s_i`` of a non-level trace against the trace's start and end, with coefficients
    ``c = -y`` (``y``: :func:`pace_values`) so that the tuple asks ``phi(s_i) - phi(s_0) =
    (y_i - v0) * phi_range``. Returns (m, 2) index pairs and (m, 2) coefficients."""
    pairs, offs = [np.zeros((0, 2), np.int64)], [np.zeros((0, 2))]
    for t, idx in zip(traces, per_trace):
        if t.v0 == t.vn or len(idx) < 3:
            continue
        y = pace_values(t, pace)
        inner = np.arange(1, len(idx) - 1)
        for end in (0, len(idx) - 1):
            pairs.append(np.stack([idx[inner], np.full(len(inner), idx[end])], axis=1))
            offs.append(np.stack([-y[inner], np.full(len(inner), -y[end])], axis=1))
    return np.concatenate(pairs).astype(np.int64), np.concatenate(offs)


class NoTuples(InvalidTrace):
    """The traces imply no training tuple (a single level trace): there is nothing to learn from."""


@dataclass(frozen=True)
class TupleDataset:
    """The tuple dataset T = T_ord U T_equiv of a set of traces, as indices into ``states``."""

    states: np.ndarray
    """(u, 97) unique raw states of the traces (first-occurrence order)."""
    ordered: np.ndarray
    """(m, 2) int64 ordered tuples (first should be higher)."""
    equivalence: np.ndarray
    """(k * equiv_repeat, 2) int64 equivalence tuples, each repeated ``equiv_repeat`` times (App. C.1)."""
    equivalence_offsets: np.ndarray
    """(k * equiv_repeat, 2) relative-value coefficients ``c`` of each element (App. A)."""
    trace_states: tuple[np.ndarray, ...]
    """Per trace, the indices of its states into ``states``."""
    trace_names: tuple[str, ...]
    equiv_repeat: int

    @classmethod
    def from_traces(cls, traces: Sequence[FeatureTrace], equiv_repeat: int = 5, pace: str = "none") -> "TupleDataset":
        """``pace`` other than ``none`` adds :func:`pace_tuples` (once each) after the repeated
        equivalence tuples."""
        if not isinstance(equiv_repeat, (int, np.integer)) or equiv_repeat < 1:
            raise ValueError(f"equiv_repeat: expected a positive integer, got {equiv_repeat!r}")
        if pace not in PACES:
            raise ValueError(f"pace: expected one of {PACES}, got {pace!r}")
        traces = as_trace_list(traces)
        states, per_trace = unique_states(traces)
        eq = _equivalence(per_trace)
        off = equivalence_offsets(traces)
        ordered = ordered_index_pairs(per_trace, level_traces(traces))
        if len(ordered) + len(eq) == 0:
            raise NoTuples(f"traces: {traces[0].name!r} alone is level (v0 == vn = {traces[0].v0}) and gives "
                               "no training tuples; add traces")
        eq_all, off_all = np.repeat(eq, equiv_repeat, axis=0), np.repeat(off, equiv_repeat, axis=0)
        if pace != "none":
            p_pairs, p_offs = pace_tuples(traces, per_trace, pace)
            eq_all, off_all = np.concatenate([eq_all, p_pairs]), np.concatenate([off_all, p_offs])
        return cls(
            states=states,
            ordered=ordered,
            equivalence=eq_all,
            equivalence_offsets=off_all,
            trace_states=tuple(per_trace),
            trace_names=tuple(t.name for t in traces),
            equiv_repeat=int(equiv_repeat),
        )

    @property
    def n_tuples(self) -> int:
        return len(self.ordered) + len(self.equivalence)

    @property
    def tuples(self) -> np.ndarray:
        """(T, 2) all tuples: ordered first, then (augmented) equivalence."""
        return np.concatenate([self.ordered, self.equivalence])

    @property
    def is_equivalence(self) -> np.ndarray:
        """(T,) bool, aligned with :attr:`tuples`."""
        return np.concatenate([np.zeros(len(self.ordered), bool), np.ones(len(self.equivalence), bool)])

    @property
    def offsets(self) -> np.ndarray:
        """(T, 2) relative-value coefficients aligned with :attr:`tuples` (zero for ordered tuples)."""
        return np.concatenate([np.zeros((len(self.ordered), 2)), self.equivalence_offsets])

    @property
    def has_relative_values(self) -> bool:
        return bool(np.any(self.equivalence_offsets != 0.0))
