"""Tuple datasets of feature learning (Sec. 4.2, App. A, App. C.1)."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from ferl.features.pairs import (
    TupleDataset,
    equivalence_offsets,
    equivalence_pairs,
    ordered_pairs,
    unique_states,
)
from ferl.features.traces import FeatureTrace, InvalidTrace


def _trace(n: int, start: float, name: str, v0: float = 1.0, vn: float = 0.0) -> FeatureTrace:
    """A trace whose state k has every entry start + k (distinct rows, known identity)."""
    states = np.tile((start + np.arange(n, dtype=float))[:, None], (1, 97))
    return FeatureTrace(states, v0=v0, vn=vn, feature="table", name=name)


@pytest.fixture
def three() -> list[FeatureTrace]:
    # lengths 3, 4, 2: unique states 0..2, 3..6, 7..8
    return [_trace(3, 0, "a"), _trace(4, 100, "b", v0=0.3), _trace(2, 200, "c", vn=0.4)]


def test_ordered_pairs_are_all_in_trace_pairs_earlier_first(three):
    p = ordered_pairs(three)
    assert p.dtype == np.int64 and p.shape == (3 + 6 + 1, 2)
    assert p[:3].tolist() == [[0, 1], [0, 2], [1, 2]]
    assert p[3:9].tolist() == [[3, 4], [3, 5], [3, 6], [4, 5], [4, 6], [5, 6]]
    assert p[9:].tolist() == [[7, 8]]
    states, _ = unique_states(three)
    # the first element is earlier in its trace, i.e. higher (states encode their position)
    assert np.all(states[p[:, 0], 0] < states[p[:, 1], 0])


def test_equivalence_pairs_are_starts_then_ends_of_every_two_traces(three):
    e = equivalence_pairs(three)
    assert e.shape == (2 * comb(3, 2), 2)
    assert e.tolist() == [[0, 3], [0, 7], [3, 7], [2, 6], [2, 8], [6, 8]]


def test_relative_value_coefficients_use_each_states_own_trace(three):
    # start/start: 1 - v0 of each state's trace; end/end: -vn of each state's trace
    c = equivalence_offsets(three)
    np.testing.assert_allclose(c, [[0, 0.7], [0, 0], [0.7, 0], [0, 0], [0, -0.4], [0, -0.4]])


def test_dataset_augments_each_equivalence_tuple_five_times(three):
    d = TupleDataset.from_traces(three)
    assert d.equiv_repeat == 5
    assert len(d.ordered) == 10 and len(d.equivalence) == 30 and d.n_tuples == 40
    np.testing.assert_array_equal(d.equivalence, np.repeat(equivalence_pairs(three), 5, axis=0))
    np.testing.assert_array_equal(d.equivalence_offsets, np.repeat(equivalence_offsets(three), 5, axis=0))
    assert d.states.shape == (9, 97)
    assert d.is_equivalence.sum() == 30 and not d.is_equivalence[:10].any()
    assert np.all(d.offsets[:10] == 0) and d.has_relative_values
    assert d.trace_names == ("a", "b", "c")
    assert [len(t) for t in d.trace_states] == [3, 4, 2]


def test_default_relative_values_give_no_offsets():
    d = TupleDataset.from_traces([_trace(3, 0, "a"), _trace(3, 10, "b")], equiv_repeat=2)
    assert not d.has_relative_values and len(d.equivalence) == 2 * 2


def test_identical_states_are_evaluated_once():
    a, b = _trace(3, 0, "a"), _trace(3, 0, "b")  # same states twice
    states, per = unique_states([a, b])
    assert len(states) == 3 and per[0].tolist() == per[1].tolist() == [0, 1, 2]
    assert equivalence_pairs([a, b]).tolist() == [[0, 0], [2, 2]]


def test_one_trace_has_no_equivalence_tuples():
    d = TupleDataset.from_traces([_trace(5, 0, "a")])
    assert len(d.ordered) == comb(5, 2) and d.equivalence.shape == (0, 2) and d.equivalence_offsets.shape == (0, 2)


def test_real_laptop_traces_give_the_papers_tuple_count(dataset_dir):
    from ferl.io.dataset import read_dataset_traces

    traces = read_dataset_traces(dataset_dir / "traces_laptop.p")[:10]
    d = TupleDataset.from_traces(traces, equiv_repeat=1)
    # |T| = sum_i C(n_i + 1, 2) + 2 C(N, 2) for traces s_0..s_n of n + 1 states
    assert d.n_tuples == sum(comb(len(t), 2) for t in traces) + 2 * comb(10, 2) == 4832 + 90


@pytest.mark.parametrize(
    "bad, match",
    [([], "at least one"), ("abc", "FeatureTrace"), ([np.zeros((3, 97))], r"traces\[0\]"), (5, "list")],
)
def test_bad_traces_are_rejected(bad, match):
    with pytest.raises(InvalidTrace, match=match):
        TupleDataset.from_traces(bad)


def test_single_trace_not_in_a_list_is_rejected():
    with pytest.raises(InvalidTrace, match="single FeatureTrace"):
        ordered_pairs(_trace(3, 0, "a"))


@pytest.mark.parametrize("r", [0, -1, 1.5])
def test_bad_equiv_repeat_is_rejected(three, r):
    with pytest.raises(ValueError, match="equiv_repeat"):
        TupleDataset.from_traces(three, equiv_repeat=r)


def test_a_level_trace_gives_no_ordered_tuples_but_keeps_its_equivalences():
    # v0 == vn: the teacher says the feature is constant along the trace (e.g. between two objects)
    traces = [_trace(3, 0, "a"), _trace(4, 100, "level", v0=1.0, vn=1.0)]
    assert ordered_pairs(traces).tolist() == [[0, 1], [0, 2], [1, 2]]
    d = TupleDataset.from_traces(traces, equiv_repeat=1)
    assert len(d.ordered) == 3
    assert d.equivalence.tolist() == [[0, 3], [2, 6]]


def test_a_single_level_trace_is_rejected_as_giving_nothing_to_learn():
    with pytest.raises(InvalidTrace, match="level"):
        TupleDataset.from_traces([_trace(3, 0, "flat", v0=0.5, vn=0.5)])


def test_pace_tuples_ask_each_inner_state_to_lie_where_an_even_fall_puts_it():
    from ferl.features.pairs import pace_tuples, pace_values

    rng = np.random.default_rng(4)
    t = FeatureTrace(rng.normal(size=(5, 97)), v0=0.9, vn=0.1, feature="table", name="p")
    np.testing.assert_allclose(pace_values(t, "time"), [0.9, 0.7, 0.5, 0.3, 0.1])
    ee = pace_values(t, "ee")
    assert ee[0] == 0.9 and ee[-1] == pytest.approx(0.1) and np.all(np.diff(ee) <= 0)
    pairs, offs = pace_tuples([t], [np.arange(5)], "time")
    assert pairs.tolist() == [[1, 0], [2, 0], [3, 0], [1, 4], [2, 4], [3, 4]]
    # the relative-value logit phi_a - phi_b + (c_a - c_b) R vanishes for the evenly falling values
    phi = pace_values(t, "time") * 2.0  # range R = 2
    d = phi[pairs[:, 0]] - phi[pairs[:, 1]] + (offs[:, 0] - offs[:, 1]) * 2.0
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    data = TupleDataset.from_traces([t], pace="time")
    assert len(data.equivalence) == 6 and TupleDataset.from_traces([t]).equivalence.shape == (0, 2)
    with pytest.raises(ValueError, match="pace"):
        TupleDataset.from_traces([t], pace="speed")
