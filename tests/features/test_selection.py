"""Input-space selection by cross-validation on held-out traces (``space="cv"``, the default)."""

from __future__ import annotations

import numpy as np
import pytest

from ferl.features.evaluation import reference_scores
from ferl.features.selection import (
    cross_validated_ranking,
    held_out_ranking,
    make_folds,
    ranking_accuracy,
    select_space,
    train_candidates,
    untrained_ranking,
)
from ferl.features.pairs import TupleDataset
from ferl.features.spaces import DEFAULT_SPACE
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.features.training import TrainConfig, learn_feature
from ferl.teach import HELD_OUT_LAPTOP
from ferl.teach.expert import expert_traces
from ferl.world.sampling import test_states
from ferl.world.scene import DEFAULT_SCENE, LAPTOP_MOVING

UNSEEN = (2, 8, 13, 16, 19, 27, HELD_OUT_LAPTOP)
"""Laptop positions (indices into LAPTOP_MOVING) no training trace may use."""


@pytest.fixture(scope="module")
def moved_laptop_traces() -> list[FeatureTrace]:
    """Simulated expert traces of the laptop feature, each with the laptop somewhere else; none at UNSEEN."""
    banned = {tuple(LAPTOP_MOVING[i]) for i in UNSEEN}
    pool = expert_traces("test_laptop_location", 16, seed=0)
    traces = [t for t in pool if tuple(t.states[0, 94:97]) not in banned][:10]
    assert len(traces) == 10 and len({tuple(t.states[0, 94:97]) for t in traces}) >= 6
    return traces


def test_ranking_accuracy_counts_pairs_ordered_high_to_low_with_ties_half():
    assert ranking_accuracy(np.array([3.0, 2.0, 1.0])) == 1.0
    assert ranking_accuracy(np.array([1.0, 2.0, 3.0])) == 0.0
    assert ranking_accuracy(np.array([1.0, 1.0])) == 0.5


@pytest.mark.slow
def test_cv_is_the_default_and_its_record_names_every_candidates_held_out_score():
    assert DEFAULT_SPACE == "cv" and TrainConfig().space == "cv"
    traces = expert_traces("laptop", 4, seed=1)
    cfg = TrainConfig(hidden=(16,), epochs=2, cv_epochs=2)
    lf = learn_feature(traces, "laptop", cfg, seed=0)
    sel = lf.selection
    assert sel["method"] == "cv" and sel["chosen"] == lf.space in cfg.cv_candidates
    assert set(sel["scores"]) == set(cfg.cv_candidates)
    assert all(0.0 <= v <= 1.0 for v in sel["scores"].values())
    assert sorted(n for f in sel["folds"] for n in f) == sorted(t.name for t in traces)  # each held out once
    # the final network is exactly what training on the chosen space directly gives
    direct = learn_feature(traces, "laptop", cfg, seed=0, space=lf.space)
    s = traces[0].states
    np.testing.assert_array_equal(lf.predict(s), direct.predict(s))


def test_the_choice_is_deterministic_given_the_seed():
    traces = expert_traces("proxemics", 4, seed=2)
    cfg = TrainConfig(hidden=(16,), cv_epochs=2)
    a, b = select_space(traces, cfg, seed=5), select_space(traces, cfg, seed=5)
    assert a.chosen == b.chosen and a.scores == b.scores and a.folds == b.folds


@pytest.mark.slow
def test_cv_picks_an_object_relative_space_for_laptop_traces_with_moved_laptops(moved_laptop_traces):
    r = select_space(moved_laptop_traces, TrainConfig(), seed=0)
    assert r.chosen in ("rel-objects", "ee-rel"), r.scores
    assert r.scores[r.chosen] > r.scores["27d"] + 0.02  # absolute positions do not carry over to a moved laptop


@pytest.mark.slow
def test_cv_picks_a_space_with_the_ee_rotation_for_coffee():
    traces = expert_traces("coffee", 10, seed=0)
    r = select_space(traces, TrainConfig(), seed=0)
    assert r.chosen in ("ee-rel", "9d"), r.scores
    assert r.scores[r.chosen] > r.scores["rel-objects"] + 0.2  # positions alone cannot tell a tilted cup


@pytest.mark.slow
def test_the_default_generalises_to_laptop_positions_never_seen_far_better_than_predicting_zero(moved_laptop_traces):
    lf = learn_feature(moved_laptop_traces, "test_laptop_location", TrainConfig(), seed=0)
    for i in (HELD_OUT_LAPTOP, 2, 19):
        states = test_states(2000, seed=7, scene=DEFAULT_SCENE.with_laptop(LAPTOP_MOVING[i]))
        s = reference_scores(lf, states, "test_laptop_location")
        assert s["mse_norm"] < 0.1 and s["mse_norm"] < s["mse_norm_zero"] / 2, (i, s, lf.selection["scores"])


def test_one_trace_is_interleaved_and_a_too_short_one_is_refused():
    t = expert_traces("table", 1, seed=0)[0]
    data = TupleDataset.from_traces([t])
    folds, split = make_folds([t], data, 3, 0)
    assert split == "interleaved" and len(folds) == 1
    np.testing.assert_array_equal(folds[0].test[0], data.trace_states[0][1::2])
    with pytest.raises(InvalidTrace, match="needs >= 4 states"):
        make_folds([FeatureTrace(t.states[:3], feature="table", name="short")], TupleDataset.from_traces([t]), 3, 0)


@pytest.mark.slow
def test_level_traces_are_not_scored_and_every_fold_holds_out_a_group():
    traces = expert_traces("laptop", 5, seed=3)
    level = FeatureTrace(traces[0].states[:6], v0=0.5, vn=0.5, feature="laptop", name="level")
    data = TupleDataset.from_traces(traces + [level])
    folds, split = make_folds(traces + [level], data, 3, 0)
    assert split == "traces" and len(folds) == 3
    assert sum(len(f.names) for f in folds) == 6
    assert sum(len(f.test) for f in folds) == 5  # the level trace has no order to score


def test_candidate_training_is_one_function_that_returns_values_on_all_states():
    traces = expert_traces("table", 3, seed=0)
    data = TupleDataset.from_traces(traces)
    train = TupleDataset.from_traces(traces[:2])
    rows = np.arange(len(train.states))  # the first traces' states come first in ``data``
    np.testing.assert_array_equal(data.states[rows], train.states)
    out = train_candidates([("27d", train, rows, 1, 2), ("9d", train, rows, 3, 4)], data.states,
                           TrainConfig(hidden=(8,)), epochs=2)
    assert [v.shape for v in out] == [(len(data.states),)] * 2


@pytest.mark.slow
def test_held_out_and_untrained_rankings_are_the_references_ferl_up_prints():
    traces = expert_traces("table", 4, seed=0)
    cfg = TrainConfig(hidden=(16,), epochs=20, cv_epochs=5)
    held = cross_validated_ranking(traces, "27d", cfg, seed=0)
    untrained = untrained_ranking(traces, "27d", cfg.hidden, seed=0)
    assert 0.0 <= untrained <= 1.0 and held > 0.9 and held > untrained
    lf = learn_feature(traces, "table", cfg, seed=0, space="27d")
    assert held_out_ranking(lf, traces) > 0.95  # on its own training traces


def test_bad_candidates_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="cv_candidates"):
        TrainConfig(cv_candidates=("12d",))
    with pytest.raises(ValueError, match="cv_folds"):
        TrainConfig(cv_folds=0)
