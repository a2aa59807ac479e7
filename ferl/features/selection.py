"""Input-space selection by cross-validation over held-out traces (``space="cv"``, the default).

Not in the paper (its App. B.3 heuristic, :mod:`ferl.features.subspace`, scores the FERL loss of the
two halves of 36d on one split). Here each candidate space trains a short network on the traces of
all folds but one and is scored by the **held-out ranking accuracy** on the traces of the left-out
fold: the fraction of in-trace state pairs (i < j) that the network orders as the person did
(``phi(s_i) > phi(s_j)``, ties 1/2). The earliest candidate whose mean over folds is within
``cv_tolerance`` (0.01) of the best wins, and the final network is trained on it from scratch on all
traces.

* Candidates (``TrainConfig.cv_candidates``): ``rel-objects`` (EE relative to both objects: laptop,
  proxemics, between objects, generalises to object positions never seen), ``ee-rel`` (adds EE
  rotation and position: orientation features such as coffee), ``27d`` and ``9d`` (the paper's
  position and orientation halves of 36d).
* Folds: ``min(cv_folds, N)`` groups of traces (seeded shuffle, round-robin); each held out once.
  N = 1: the single trace is interleaved (even states train, odd states are held out).
  Level traces (``v0 == vn``) have no order to score; a fold whose training part implies no tuple
  is skipped.
* Cost: candidates x folds x ``cv_epochs`` epochs on (folds - 1) / folds of the tuples; with the
  defaults (4 x 3 x 10 on 2/3) about 80 epochs' worth of work, less than the final 100-epoch
  training: "cv" costs about 1.8x one 36d training.
* Only what the person gave is used: the traces, their order and their labels. No ground truth.

:func:`select_space` returns a :class:`SelectionResult`; ``learn_feature(..., space="cv")`` stores
its :meth:`~SelectionResult.to_dict` in ``LearnedFeature.selection`` (saved in the model file).
:func:`held_out_ranking` scores any model on traces it did not see (``ferl up`` prints it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ferl.features.engine import Progress, TrainConfig, new_run
from ferl.features.pairs import NoTuples, TupleDataset
from ferl.features.spaces import space_names
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.jsonable import jsonable
from ferl.seeding import Learning, derive_seed

CV_SEED = 3
"""``derive_seed`` purpose of the fold assignment and of the candidates' networks (after
``ferl.seeding.Learning``'s 0-2)."""


def ranking_accuracy(values: np.ndarray) -> float:
    """Fraction of pairs (i < j) of one trace that ``values`` order as the trace does (v_i > v_j; ties 1/2)."""
    v = np.asarray(values, dtype=float)
    i, j = np.triu_indices(len(v), k=1)
    d = v[i] - v[j]
    return float(np.mean((d > 0) + 0.5 * (d == 0))) if len(d) else float("nan")


def held_out_ranking(model: Any, traces: Sequence[FeatureTrace]) -> float:
    """Mean :func:`ranking_accuracy` of ``model.predict`` over the non-level ``traces`` (NaN if none)."""
    vals = [ranking_accuracy(model.predict(t.states)) for t in traces if t.v0 != t.vn]
    return float(np.mean(vals)) if vals else float("nan")


@dataclass(frozen=True)
class SelectionResult:
    """What cross-validation measured and chose."""

    chosen: str
    scores: dict[str, float]
    """Mean held-out ranking accuracy per candidate (0.5 = chance, 1 = every pair ordered right)."""
    fold_scores: dict[str, list[float]]
    """Per candidate, the held-out ranking accuracy of each usable fold."""
    folds: list[list[str]]
    """Names of the held-out traces of each fold."""
    split: str
    """``"traces"`` (folds of traces) or ``"interleaved"`` (N = 1: odd states held out)."""
    epochs: int
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (a score no fold could measure is None)."""
        return jsonable({"method": "cv", "chosen": self.chosen, "scores": dict(self.scores),
                "fold_scores": {k: list(v) for k, v in self.fold_scores.items()},
                "folds": [list(f) for f in self.folds], "split": self.split, "epochs": self.epochs,
                "seconds": self.seconds})


def _row_index(sub: np.ndarray, full: np.ndarray) -> np.ndarray:
    lookup = {row.tobytes(): i for i, row in enumerate(full)}
    return np.array([lookup[row.tobytes()] for row in sub], dtype=np.int64)


@dataclass(frozen=True)
class Fold:
    """One cross-validation fold: what trains, and which states of which held-out traces score it."""

    train: list[FeatureTrace]
    test: list[np.ndarray]
    """Per held-out non-level trace, the indices of its states (in order) into the full dataset."""
    names: list[str]


def make_folds(traces: Sequence[FeatureTrace], data: TupleDataset, k: int, seed: int) -> tuple[list[Fold], str]:
    """The folds of :func:`select_space` (see the module docstring) and the split kind."""
    traces = list(traces)
    n = len(traces)
    if n == 1:
        t = traces[0]
        if len(t) < 4:
            raise InvalidTrace(f"trace {t.name!r}: cross-validation with one trace needs >= 4 states, got {len(t)}")
        train = FeatureTrace(t.states[0::2], v0=t.v0, vn=t.vn, feature=t.feature, name=f"{t.name}[0::2]")
        test = [data.trace_states[0][1::2]] if t.v0 != t.vn else []
        return [Fold([train], test, [f"{t.name}[1::2]"])], "interleaved"
    k = max(2, min(int(k), n))
    order = np.random.default_rng(derive_seed(seed, CV_SEED)).permutation(n)
    folds = []
    for f in range(k):
        held = sorted(int(i) for i in order[f::k])
        folds.append(Fold([traces[i] for i in range(n) if i not in held],
                          [data.trace_states[i] for i in held if traces[i].v0 != traces[i].vn],
                          [traces[i].name for i in held]))
    return folds, "traces"


CandidateTask = tuple[str, TupleDataset, np.ndarray, int, int]
"""(space, training dataset, its rows into the full states, init seed, shuffle seed)."""


def train_candidates(tasks: Sequence[CandidateTask], states: np.ndarray, config: TrainConfig, epochs: int,
                     progress: Progress | None = None) -> list[np.ndarray]:
    """Train every task's network ``epochs`` epochs; returns each one's outputs on all ``states``.

    One function for all candidate trainings, so that a lock-step trainer (every network's step in
    one kernel call) can replace this loop without touching the selection.
    """
    out = []
    for space, train_data, rows, init_seed, shuffle_seed in tasks:
        run = new_run(space, states, config, init_seed, shuffle_seed)
        run.train(train_data, epochs, "cv", space, progress, state_rows=rows)
        out.append(run.values())
    return out


def select_space(traces: Sequence[FeatureTrace], config: TrainConfig = TrainConfig(), seed: int = 0,
                 candidates: Sequence[str] | None = None, progress: Progress | None = None,
                 data: TupleDataset | None = None,
                 trainer: Callable[..., list[np.ndarray]] = train_candidates) -> SelectionResult:
    """Cross-validate the candidate input spaces on held-out traces; returns what won and the scores."""
    t0 = time.perf_counter()
    traces = list(traces)
    candidates = tuple(config.cv_candidates if candidates is None else candidates)
    if not candidates or any(c not in space_names() for c in candidates):
        raise ValueError(f"cv_candidates: expected names from {space_names()}, got {candidates!r}")
    if data is None:
        data = TupleDataset.from_traces(traces, config.equiv_repeat, config.pace)
    folds, split = make_folds(traces, data, config.cv_folds, seed)
    tasks: list[CandidateTask] = []
    where: list[tuple[str, int]] = []
    for fi, fold in enumerate(folds):
        if not fold.test:
            continue
        try:
            train_data = TupleDataset.from_traces(fold.train, config.equiv_repeat, config.pace)
        except NoTuples:
            continue
        rows = _row_index(train_data.states, data.states)
        for ci, cand in enumerate(candidates):
            idx = 1 + ci + len(candidates) * fi
            tasks.append((cand, train_data, rows, derive_seed(seed, Learning.INIT, 1000 + idx),
                          derive_seed(seed, Learning.SHUFFLE, 1000 + idx)))
            where.append((cand, fi))
    values = trainer(tasks, data.states, config, config.cv_epochs, progress) if tasks else []
    fold_scores: dict[str, list[float]] = {c: [] for c in candidates}
    for (cand, fi), v in zip(where, values):
        fold_scores[cand].append(float(np.mean([ranking_accuracy(v[idx]) for idx in folds[fi].test])))
    scores = {c: float(np.mean(s)) if s else float("nan") for c, s in fold_scores.items()}
    usable = [c for c in candidates if fold_scores[c]]
    best = max((scores[c] for c in usable), default=float("nan"))
    chosen = next((c for c in usable if scores[c] >= best - config.cv_tolerance), candidates[0])
    return SelectionResult(chosen=chosen, scores=scores, fold_scores=fold_scores,
                           folds=[f.names for f in folds], split=split, epochs=config.cv_epochs,
                           seconds=time.perf_counter() - t0)


def cross_validated_ranking(traces: Sequence[FeatureTrace], space: str, config: TrainConfig = TrainConfig(),
                            seed: int = 0) -> float:
    """Held-out ranking accuracy of ``space`` on the person's own traces, cross-validated as ``cv``
    scores its candidates (short networks on all folds but one; NaN when no fold can be scored)."""
    return select_space(traces, config, seed, candidates=(space,)).scores[space]


def untrained_ranking(traces: Sequence[FeatureTrace], space: str, hidden: Sequence[int] = (64, 64),
                      seed: int = 0) -> float:
    """:func:`held_out_ranking` of the untrained network ``learn_feature`` would start from on ``space``
    (the reference for the trained one: about 0.5 when a random network orders nothing)."""
    import torch

    from ferl.features.network import make_net
    from ferl.features.spaces import input_space

    sp = input_space(space)
    net = make_net(sp.dim, tuple(hidden), derive_seed(seed, Learning.INIT))
    vals = []
    with torch.no_grad():
        for t in traces:
            if t.v0 != t.vn:
                x = torch.from_numpy(np.ascontiguousarray(sp(np.asarray(t.states, np.float64)), np.float32))
                vals.append(ranking_accuracy(net(x).double().numpy()))
    return float(np.mean(vals)) if vals else float("nan")
