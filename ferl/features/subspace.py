"""The subspace-selection heuristic of App. B.3.

For each candidate subspace (default: the 9-D orientation and 27-D position halves of 36d) a
network is trained ``heuristic_epochs`` (10) epochs on half of the traces and scored by the FERL
loss (Eq. 6, mean per tuple) on the other half; the lowest held-out loss wins and that network
(with its optimiser state) is then trained on all traces (the paper: "the subspace model with
the lower loss is then used for phi and trained on all traces"; the reference continues it too).

Split (seeded): with N >= 2 traces, floor(N / 2) random traces are held out, as in the reference.
Held-out tuples: the ordered tuples of the held-out traces and every equivalence tuple that
involves a held-out trace (also with a training trace: do their starts / ends agree?), repeated
``equiv_repeat`` times as in training. With N = 1 (the reference crashes there) the single trace
is interleaved: the even-indexed states form the training trace and the odd-indexed states the
held-out trace (both still run high -> low over the whole range; needs >= 4 states). Relative
values use the network's range over all trace states.

Note (measured on the real coffee traces): with lambda = 10 and the 5x augmentation the
equivalence terms dominate the mean held-out loss, so a nearly flat network (small output range,
hence small start / end mismatches) can beat one that orders the held-out traces far better. The
record keeps both parts (``ordered_losses``, ``equivalence_losses``) to make this visible.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from ferl.features.loss import loss_equiv, loss_ord, total_loss
from ferl.features.pairs import TupleDataset, level_traces, ordered_index_pairs, equivalence_offsets
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.features.engine import Progress, Run, TrainConfig, new_run
from ferl.features.spaces import space_names
from ferl.seeding import Learning, derive_seed


@dataclass(frozen=True)
class HeuristicResult:
    """What the heuristic did and why it chose ``chosen``."""

    chosen: str
    losses: dict[str, float]
    """Held-out FERL loss (Eq. 6, mean per tuple) per candidate."""
    train_losses: dict[str, float]
    """Last-epoch training loss per candidate."""
    ordered_losses: dict[str, float]
    """Held-out L_ord (Eq. 4) per candidate, mean per ordered tuple (log 2 = chance)."""
    equivalence_losses: dict[str, float]
    """Held-out L_equiv (Eq. 5) per candidate, mean per equivalence tuple (2 log 2 = perfect)."""
    split: str
    """``"traces"`` (half of the traces held out) or ``"interleaved"`` (N = 1: odd states held out)."""
    train_traces: tuple[str, ...]
    test_traces: tuple[str, ...]
    epochs: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "chosen": self.chosen,
            "losses": dict(self.losses),
            "train_losses": dict(self.train_losses),
            "ordered_losses": dict(self.ordered_losses),
            "equivalence_losses": dict(self.equivalence_losses),
            "split": self.split,
            "train_traces": list(self.train_traces),
            "test_traces": list(self.test_traces),
            "epochs": self.epochs,
        }


def _row_index(sub: np.ndarray, full: np.ndarray) -> np.ndarray:
    lookup = {row.tobytes(): i for i, row in enumerate(full)}
    return np.array([lookup[row.tobytes()] for row in sub], dtype=np.int64)


def _interleave(trace: FeatureTrace) -> tuple[FeatureTrace, FeatureTrace]:
    if len(trace) < 4:
        raise InvalidTrace(f"trace {trace.name!r}: the subspace heuristic with one trace needs >= 4 states, got {len(trace)}")
    kw = dict(v0=trace.v0, vn=trace.vn, feature=trace.feature)
    return (FeatureTrace(trace.states[0::2], name=f"{trace.name}[0::2]", **kw),
            FeatureTrace(trace.states[1::2], name=f"{trace.name}[1::2]", **kw))


def informative_split(traces: Sequence[FeatureTrace], test: Sequence[int]) -> list[int]:
    """Held-out trace indices ``test``, changed if the training part would be one level trace
    (``v0 == vn``, no tuples): it swaps places with the first held-out trace that is not level."""
    test = sorted(int(i) for i in test)
    train = [i for i in range(len(traces)) if i not in test]
    if len(train) == 1 and traces[train[0]].v0 == traces[train[0]].vn:
        swap = next((i for i in test if traces[i].v0 != traces[i].vn), None)
        if swap is not None:
            test = sorted([train[0]] + [i for i in test if i != swap])
    return test


def select_subspace(traces: Sequence[FeatureTrace], config: TrainConfig = TrainConfig(), seed: int = 0,
                    candidates: Sequence[str] | None = None, progress: Progress | None = None,
                    data: TupleDataset | None = None) -> tuple[HeuristicResult, Run]:
    """Run the heuristic; returns its record and the chosen candidate's training state (to continue)."""
    traces = list(traces)
    candidates = tuple(config.heuristic_candidates if candidates is None else candidates)
    if len(candidates) < 1 or any(c not in space_names() for c in candidates):
        raise ValueError(f"candidates: expected names from {space_names()}, got {candidates!r}")
    if data is None:
        data = TupleDataset.from_traces(traces, config.equiv_repeat, config.pace)
    n = len(traces)
    R = config.equiv_repeat
    if n == 1:
        train_tr, test_tr = _interleave(traces[0])
        train_traces, split = [train_tr], "interleaved"
        test_ordered = ordered_index_pairs([data.trace_states[0][1::2]], level_traces(traces))
        test_eq = np.zeros((0, 2), np.int64)
        test_off = np.zeros((0, 2))
        test_names = (test_tr.name,)
    else:
        rng = np.random.default_rng(derive_seed(seed, Learning.SPLIT))
        test = informative_split(traces, rng.choice(n, size=n // 2, replace=False).tolist())
        train = [i for i in range(n) if i not in test]
        train_traces, split = [traces[i] for i in train], "traces"
        test_ordered = ordered_index_pairs([data.trace_states[i] for i in test], [level_traces(traces)[i] for i in test])
        combos = list(itertools.combinations(range(n), 2))
        keep = np.array([a in test or b in test for a, b in combos] * 2, dtype=bool)
        eq = np.asarray([(data.trace_states[a][0], data.trace_states[b][0]) for a, b in combos]
                        + [(data.trace_states[a][-1], data.trace_states[b][-1]) for a, b in combos],
                        dtype=np.int64).reshape(-1, 2)
        test_eq = np.repeat(eq[keep], R, axis=0)
        test_off = np.repeat(equivalence_offsets(traces)[keep], R, axis=0)
        test_names = tuple(traces[i].name for i in test)
    train_data = TupleDataset.from_traces(train_traces, R, config.pace)
    rows = _row_index(train_data.states, data.states)

    losses, train_losses, ord_losses, eq_losses, runs = {}, {}, {}, {}, {}
    for ci, cand in enumerate(candidates):
        run = new_run(cand, data.states, config, derive_seed(seed, Learning.INIT, 1 + ci),
                      derive_seed(seed, Learning.SHUFFLE, 1 + ci))
        run.train(train_data, config.heuristic_epochs, "heuristic", cand, progress, state_rows=rows)
        values = torch.from_numpy(run.values())
        value_range = float(values.max() - values.min())
        held_out = total_loss(values, test_ordered, test_eq, config.lam, test_off, value_range, reduction="mean")
        losses[cand] = float(held_out)
        ord_losses[cand] = float(loss_ord(values, test_ordered, reduction="mean"))
        eq_losses[cand] = float(loss_equiv(values, test_eq, test_off, value_range, reduction="mean")) if len(test_eq) else 0.0
        train_losses[cand] = run.history[-1]
        runs[cand] = run
    chosen = min(candidates, key=lambda c: (losses[c], candidates.index(c)))
    result = HeuristicResult(
        chosen=chosen,
        losses=losses,
        train_losses=train_losses,
        ordered_losses=ord_losses,
        equivalence_losses=eq_losses,
        split=split,
        train_traces=tuple(t.name for t in train_traces),
        test_traces=test_names,
        epochs=config.heuristic_epochs,
    )
    return result, runs[chosen]
