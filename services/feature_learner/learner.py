"""The feature learner's bookkeeping and its one training job, without the bus.

:class:`TraceBook` collects the traces of each feature (deduplicated by trace id, in arrival order)
and decides when to train automatically; :func:`train` runs Alg. 1 (:func:`ferl.features.training.learn_feature`)
on a feature's traces, stores the model, and computes what is shown and reported: MSE_norm
against the ground truth on the paper's test set (when the feature has one) and the feature field
on about 10,000 reachable EE positions.

Limits (no message can make a training exhaust memory or time): at most :data:`MAX_TRACES` traces
and :data:`MAX_STATES` states per feature (further traces are refused, counted), at most
:data:`MAX_EPOCHS` epochs and layers of at most ``ferl.features.learned.MAX_LAYER_SIZE`` units. A
training uses at most :data:`MAX_TUPLES` ordered tuples (a trace of n states gives n (n - 1) / 2):
beyond that, the longest traces are subsampled evenly in index to a common length (first and last
state kept, ``subsampled_from`` in the trace's provenance), the largest length that fits.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from ferl.features.learned import MAX_LAYER_SIZE, MAX_LAYERS
from ferl.features.spaces import DEFAULT_SPACE, SELECTORS, space_names
from ferl.features.traces import FeatureTrace
from ferl.state import EE_POSITION, make_states
from ferl.world.scene import Scene
from ..common.keys import check_name
from ..common.options import ConfigError, option


MAX_TRACES = 500
"""Traces kept per feature."""
MAX_STATES = 500_000
"""States kept per feature (all its traces together)."""
MAX_TUPLES = 1_000_000
"""Ordered tuples of one training (beyond: traces subsampled, see the module docstring)."""
MAX_EPOCHS = 10_000
"""= ``maximum`` of ``options.epochs`` in ``schemas/feature-command.json``."""


class TrainingCancelled(Exception):
    """Raised from the progress callback when the service is asked to stop mid-training."""


@dataclass(frozen=True)
class LearnerConfig:
    """Options of the feature-learner service (each field is a ``ferl serve feature-learner`` option
    unless noted); a bad value raises :class:`ConfigError` naming the field."""

    features: tuple[str, ...] = field(default=(), metadata=option(
        "feature to learn (repeatable; default: every feature whose traces arrive)", flag="--feature",
        metavar="NAME", repeat=True))
    """Features to learn; empty: every feature whose traces arrive."""
    n_traces: int = 10
    """Train automatically each time this many new traces of a feature have arrived (0: only when asked)."""
    epochs: int = 100
    """Training epochs (paper: 100)."""
    space: str = DEFAULT_SPACE
    """Input space (36d, 27d, 9d, 6d-laptop, ... ``ferl.features.spaces.space_names()``), ``cv`` (default:
    cross-validated on held-out traces, ``ferl.features.selection``) or ``auto``
    (the heuristic of App. B.3)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes, e.g. 64,64."""
    seed: int = 0
    """Training seed."""
    field_points: int = 10_000
    """Reachable EE positions of the feature field logged to Rerun (0: no field)."""
    field_seed: int = field(default=1, metadata=option(cli=False))
    """Seed of the feature field's EE positions."""
    test_states: int = 10_000
    """States of the paper's test set for MSE_norm (0: no evaluation)."""
    catch_up_timeout: float = 5.0
    """How long a catch-up query to capture's stored traces waits for replies (s)."""

    def __post_init__(self) -> None:
        for name in self.features:
            check_name("features", name)
        spaces = space_names() + SELECTORS
        if not isinstance(self.n_traces, int) or self.n_traces < 0:
            raise ConfigError(f"expected an integer >= 0, got {self.n_traces!r}", field="n_traces")
        if not isinstance(self.epochs, int) or not 1 <= self.epochs <= MAX_EPOCHS:
            raise ConfigError(f"expected an integer in 1-{MAX_EPOCHS}, got {self.epochs!r}", field="epochs")
        if self.space not in spaces:
            raise ConfigError(f"expected one of {spaces}, got {self.space!r}", field="space")
        if not self.hidden or len(self.hidden) > MAX_LAYERS or \
                any((not isinstance(h, int)) or not 1 <= h <= MAX_LAYER_SIZE for h in self.hidden):
            raise ConfigError(f"expected 1-{MAX_LAYERS} layer sizes in 1-{MAX_LAYER_SIZE}, got {self.hidden!r}",
                              field="hidden")
        for name in ("field_points", "test_states", "seed", "field_seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ConfigError(f"expected an integer >= 0, got {v!r}", field=name)
        if not self.catch_up_timeout > 0:
            raise ConfigError(f"expected a positive number of seconds, got {self.catch_up_timeout!r}",
                              field="catch_up_timeout")


@dataclass
class FeatureBook:
    """The traces of one feature and its training history."""

    name: str
    traces: dict[str, FeatureTrace] = field(default_factory=dict)
    """Trace id -> trace, in arrival order."""
    version: int = 0
    """Trainings finished so far."""
    trained_on: int = 0
    """Number of traces the last model was trained on."""
    train_iter: int = 0
    """Epochs trained so far over all versions (the ``train_iter`` Rerun timeline)."""
    mse_norm: float | None = None
    path: Path | None = None

    @property
    def new_traces(self) -> int:
        return len(self.traces) - self.trained_on


class TraceBook:
    """Traces per feature, deduplicated by id; which features are due for automatic training."""

    def __init__(self, config: LearnerConfig):
        self.config = config
        self.books: dict[str, FeatureBook] = {f: FeatureBook(f) for f in config.features}

    def wants(self, feature: str) -> bool:
        return bool(feature) and (not self.config.features or feature in self.config.features)

    def book(self, feature: str) -> FeatureBook:
        if feature not in self.books:
            self.books[feature] = FeatureBook(feature)
        return self.books[feature]

    def add(self, trace_id: str, trace: FeatureTrace) -> bool:
        """Keep ``trace`` (True) unless it is of another feature or already known (False); raises
        ValueError when the feature already holds MAX_TRACES traces or MAX_STATES states."""
        if not self.wants(trace.feature):
            return False
        b = self.book(trace.feature)
        if trace_id in b.traces:
            return False
        states = sum(len(t) for t in b.traces.values())
        if len(b.traces) >= MAX_TRACES or states + len(trace) > MAX_STATES:
            raise ValueError(f"feature {trace.feature!r}: full ({len(b.traces)} traces, {states} states; at most "
                             f"{MAX_TRACES} and {MAX_STATES}); trace {trace_id!r} refused (reset the feature)")
        b.traces[trace_id] = trace
        return True

    def due(self) -> list[str]:
        """Features with ``n_traces`` new traces since their last training (automatic training)."""
        n = self.config.n_traces
        return [f for f, b in self.books.items() if n and b.new_traces >= n]

    def reset(self, feature: str) -> None:
        self.books[feature] = FeatureBook(feature)


def ordered_tuples(lengths: list[int]) -> int:
    return sum(n * (n - 1) // 2 for n in lengths)


def fit_tuples(traces: list[FeatureTrace], max_tuples: int = MAX_TUPLES) -> list[FeatureTrace]:
    """``traces`` with at most ``max_tuples`` ordered tuples in all: traces longer than the largest
    common length that fits are subsampled evenly in index, first and last state kept."""
    lengths = [len(t) for t in traces]
    if ordered_tuples(lengths) <= max_tuples:
        return list(traces)
    lo, hi = 2, max(lengths)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if ordered_tuples([min(n, mid) for n in lengths]) <= max_tuples:
            lo = mid
        else:
            hi = mid - 1
    out = []
    for t in traces:
        if len(t) <= lo:
            out.append(t)
            continue
        idx = np.unique(np.round(np.linspace(0, len(t) - 1, lo)).astype(int))
        out.append(FeatureTrace(states=t.states[idx], v0=t.v0, vn=t.vn, feature=t.feature, name=t.name,
                                timestamps=None if t.timestamps is None else t.timestamps[idx],
                                provenance=dict(t.provenance, subsampled_from=len(t))))
    return out


@lru_cache(maxsize=4)
def _field_configs(n: int, seed: int) -> np.ndarray:
    from ferl.world.sampling import sample_realistic_configs

    return sample_realistic_configs(n, seed)


@lru_cache(maxsize=4)
def _paper_configs(n: int, seed: int) -> np.ndarray:
    from ferl.world.sampling import sample_paper_test_configs

    return sample_paper_test_configs(n, seed)


def known_feature(name: str) -> str | None:
    """Canonical ground-truth name of ``name``, or None when the feature has no ground truth."""
    from ferl.features.ground_truth import canonical_name

    try:
        return canonical_name(name)
    except KeyError:
        return None


def scene_of(traces: list[FeatureTrace]) -> Scene:
    """The objects of the most recent trace (state[91:97]) as a Scene."""
    o = np.asarray(traces[-1].states[0, 91:97], dtype=float)
    labels = traces[-1].provenance.get("object_labels") or ("human", "laptop")
    return Scene(tuple(o[:3]), tuple(o[3:]), tuple(labels))


@dataclass
class TrainResult:
    """What one training produced."""

    feature: str
    version: int
    model: object
    """The :class:`ferl.features.learned.LearnedFeature`."""
    path: Path
    trace_ids: list[str]
    train_seconds: float
    mse_norm: float | None
    field_points: np.ndarray | None
    field_values: np.ndarray | None
    field_truth: np.ndarray | None
    losses: list[float]
    quality: dict = field(default_factory=dict)
    """What the numbers mean (:func:`quality`): references and the held-out ranking accuracy."""


def train(book: FeatureBook, config: LearnerConfig, features_dir: Path,
          progress: Callable[[dict], None] | None = None) -> TrainResult:
    """Train ``book``'s feature on all its traces, store it as ``<features_dir>/<name>.safetensors``."""
    from ferl.features.evaluation import reference_scores
    from ferl.features.ground_truth import ground_truth
    from ferl.features.training import TrainConfig, learn_feature

    ids = list(book.traces)
    traces = fit_tuples([book.traces[i] for i in ids])
    if not traces:
        raise ValueError(f"feature {book.name!r}: no traces to train on")
    cfg = TrainConfig(hidden=tuple(config.hidden), epochs=config.epochs, space=config.space)
    losses: list[float] = []

    def on_epoch(info: dict) -> None:
        if info.get("phase") == "train" and info.get("loss") is not None:
            losses.append(float(info["loss"]))
        if progress is not None:
            progress(info)

    t0 = time.perf_counter()
    model = learn_feature(traces, book.name, cfg, seed=config.seed, progress=on_epoch)
    seconds = time.perf_counter() - t0
    model.provenance["version"] = book.version + 1
    path = model.save(Path(features_dir) / f"{book.name}.safetensors")
    scene = scene_of(traces)
    truth_name = known_feature(book.name)
    mse = None
    q = quality(model, traces, cfg, config.seed)
    if truth_name is not None and config.test_states:
        test = make_states(_paper_configs(config.test_states, 0), scene.objects)
        q.update(reference_scores(model, test, truth_name))
        mse = q["mse_norm"]
    pts = vals = gt = None
    if config.field_points:
        states = make_states(_field_configs(config.field_points, config.field_seed), scene.objects)
        pts = states[:, EE_POSITION]
        vals = model.predict(states)
        gt = ground_truth(truth_name, states) if truth_name is not None else None
    return TrainResult(book.name, book.version + 1, model, path, ids, seconds, mse, pts, vals, gt, losses, q)


def quality(model, traces: list[FeatureTrace], cfg, seed: int) -> dict:
    """Scores a person can judge without ground truth: the held-out ranking accuracy on their own
    traces (cross-validated, ``ferl.features.selection``; from ``cv``'s record when it chose the
    space) and the same for the untrained network (the reference)."""
    from ferl.features.selection import cross_validated_ranking, untrained_ranking

    sel = model.selection
    if sel is not None and sel.get("scores", {}).get(model.space) is not None:
        held = float(sel["scores"][model.space])
    else:
        try:
            held = cross_validated_ranking(traces, model.space, cfg, seed)
        except ValueError:  # too few states to hold any out
            held = float("nan")
    out = {"held_out_ranking": None if np.isnan(held) else held,
           "untrained_ranking": untrained_ranking(traces, model.space, cfg.hidden, seed)}
    if np.isnan(out["untrained_ranking"]):
        out["untrained_ranking"] = None
    if sel is not None:
        out["cv_scores"] = dict(sel["scores"])
    return out
