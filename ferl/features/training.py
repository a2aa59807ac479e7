"""Feature learning via feature traces (Alg. 1, App. C.1): ``learn_feature``.

Training, as in the paper and its reference code: all tuples (ordered + equivalence, each
equivalence tuple repeated ``equiv_repeat`` = 5 times) are shuffled every epoch and cut into
batches of ``batch_size`` = 32 tuples (the last batch may be smaller); each batch is one Adam step
(lr 1e-3, L2 weight decay 1e-3, torch's ``Adam`` semantics) on the batch's mean per-tuple loss,
``mean(ordered terms + lambda * equivalence terms)`` (Eq. 6, :mod:`ferl.features.loss`).

* lambda: the paper's 10. (The reference weighs equivalence tuples 1 + 10 = 11 in a
  ``BCEWithLogitsLoss`` with target 0.5, which is half of Eq. 5's term: 5.5 in Eq. 6's units.)
* Normaliser: min / max of the network over all training states, tracked at the start of every
  epoch (paper; the reference does this only when relative values are used) and used as the
  feature range of the relative values (App. A); recomputed after the last epoch for the model.
* Speed: per step the network is evaluated ONCE per unique state referenced by the batch (about
  55 of the 64 states), and the tuples gather from it. The default ``trainer="compiled"`` runs a
  whole epoch of these steps in one call of a numba kernel (float32, NumPy's OpenBLAS for the
  matrix products, :mod:`ferl.features.compiled`; 2.2x the NumPy kernel); ``trainer="fast"`` is
  that NumPy kernel (a hand-written float32 forward / backward of :class:`FeatureNet` plus one
  fused Adam kernel, every epoch's batch plan precomputed vectorised), the fallback where numba
  cannot run; ``trainer="torch"`` runs the same steps with autograd and ``torch.optim.Adam`` (the
  specification the other two are tested against). Evaluating all
  ~300 unique states per step instead was measured slower (4.5x the time in matrix products).
* Determinism: all randomness comes from ``seed`` (network init via a local ``torch.Generator``,
  shuffles via NumPy generators); no global RNG state is read or changed. Same seed -> bit-identical
  weights on the same machine.
* While training, float32 subnormals are flushed to zero (Adam's second moments underflow into
  them, which made some runs 20x slower) and torch uses one thread; both are restored afterwards.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ferl.features.engine import (
    CV_CANDIDATES,
    DEFAULT_SPACE,
    SPACES,
    Progress,
    TrainConfig,
    flush_denormals,
    new_run,
    new_run_on,
    one_torch_thread,
)
from ferl.features.learned import LearnedFeature
from ferl.features.network import FeatureNet
from ferl.features.pairs import TupleDataset, as_trace_list
from ferl.features.selection import select_space
from ferl.features.spaces import input_space
from ferl.features.subspace import select_subspace
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.seeding import Learning, derive_seed

__all__ = ["CV_CANDIDATES", "DEFAULT_SPACE", "SPACES", "Fit", "TrainConfig", "check_traces", "fit_inputs", "learn_feature"]


def check_traces(traces: Sequence[FeatureTrace], feature: str) -> list[FeatureTrace]:
    """Validate the traces for learning ``feature``; raises InvalidTrace / ValueError naming the problem."""
    if not isinstance(feature, str) or not feature:
        raise ValueError(f"feature: expected a non-empty name, got {feature!r}")
    traces = as_trace_list(traces)
    for i, t in enumerate(traces):
        if t.feature and t.feature != feature:
            raise InvalidTrace(f"traces[{i}] ({t.name!r}) teaches feature {t.feature!r}, not {feature!r}")
    return traces


@dataclass(frozen=True)
class Fit:
    """A network trained by :func:`fit_inputs`."""

    net: FeatureNet
    normaliser: tuple[float, float]
    """(min, max) of the network over the training inputs."""
    history: list[float]
    """Mean training loss per epoch."""


def fit_inputs(inputs: np.ndarray, data: TupleDataset, config: TrainConfig = TrainConfig(), seed: int = 0,
               progress: Progress | None = None, label: str = "custom") -> Fit:
    """Alg. 1 on any per-state inputs: ``inputs`` (u, d) row i = the network input of ``data.states[i]``.

    For inputs that no named input space computes (named ones: ``learn_feature(..., space=...)``).
    Same network, steps and seeds as :func:`learn_feature`: with ``inputs = input_space(s)(data.states)``
    it trains exactly the network ``learn_feature(..., space=s)`` trains.
    """
    X = np.asarray(inputs)
    if X.ndim != 2 or len(X) != len(data.states) or not np.all(np.isfinite(X)):
        raise ValueError(f"inputs: expected finite (u={len(data.states)}, d), got shape {X.shape}")
    with flush_denormals(), one_torch_thread():
        run = new_run_on(X, config, derive_seed(seed, Learning.INIT), derive_seed(seed, Learning.SHUFFLE))
        run.train(data, config.epochs, "train", label, progress)
        lo, hi = run.normaliser()
    return Fit(run.sync(), (lo, hi), list(run.history))


def learn_feature(traces: list[FeatureTrace], feature: str, config: TrainConfig = TrainConfig(), seed: int = 0,
                  space: str | None = None, progress: Progress | None = None) -> LearnedFeature:
    """Learn the feature ``feature`` from feature traces (Alg. 1); ``space`` overrides ``config.space``.

    ``space="auto"`` first runs the subspace heuristic (App. B.3, :mod:`ferl.features.subspace`)
    and continues training its chosen network on all traces. ``space="cv"`` (the default of
    ``TrainConfig``) first cross-validates ``config.cv_candidates`` on held-out traces
    (:mod:`ferl.features.selection`) and trains a fresh network on the winner, exactly as
    ``space=<winner>`` would; the record is ``LearnedFeature.selection``. ``progress`` receives one dict per
    epoch: ``{phase, space, epoch, epochs, loss, range}``.
    """
    traces = check_traces(traces, feature)
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config: expected a TrainConfig, got {type(config).__name__}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    seed = int(seed)
    space = config.space if space is None else space
    if space not in SPACES:
        raise ValueError(f"space: expected one of {SPACES}, got {space!r}")
    config = dataclasses.replace(config, space=space)
    data = TupleDataset.from_traces(traces, config.equiv_repeat, config.pace)
    heuristic = selection = None
    with flush_denormals(), one_torch_thread():
        if space == "cv":
            result = select_space(traces, config, seed, progress=progress, data=data)
            selection = result.to_dict()
            space = result.chosen
        if space == "auto":
            result, run = select_subspace(traces, config, seed, progress=progress, data=data)
            heuristic = result.to_dict()
            chosen = result.chosen
        else:
            chosen = space
            run = new_run(space, data.states, config, derive_seed(seed, Learning.INIT),
                          derive_seed(seed, Learning.SHUFFLE))
        run.train(data, config.epochs, "train", chosen, progress)
        lo, hi = run.normaliser()
    net = run.sync()
    return LearnedFeature(
        net=net,
        space=chosen,
        indices=input_space(chosen).indices or (),
        normaliser=(lo, hi),
        feature=feature,
        config=_config_dict(config),
        seed=seed,
        provenance=_provenance(traces, data),
        heuristic=heuristic,
        selection=selection,
        history=list(run.history[-config.epochs :]),
    )


def _config_dict(config: TrainConfig) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _provenance(traces: list[FeatureTrace], data: TupleDataset) -> dict[str, Any]:
    return {
        "traces": [t.name for t in traces],
        "trace_files": [t.provenance.get("file") or t.provenance.get("source") for t in traces],
        "trace_lengths": [len(t) for t in traces],
        "relative_values": [[t.v0, t.vn] for t in traces],
        "n_traces": len(traces),
        "n_states": int(len(data.states)),
        "n_ordered": int(len(data.ordered)),
        "n_equivalence": int(len(data.equivalence)),
    }
