"""The simulated novice (ferl.teach.novice): its stated mistakes, measured against the simulated expert.

Each test states one property of :mod:`ferl.teach.novice` as a specification: the traces' ground
truth is monotone at the stated rate (less than the expert's), starts and ends spread as stated,
the traces cover less of the space and the pace is more uneven than the expert's, and everything is
deterministic per seed. Budget: about 25 s (8 traces per feature and teacher, made once).
"""

from __future__ import annotations

import numpy as np
import pytest

from ferl.features.ground_truth import ground_truth
from ferl.teach import expert_traces
from ferl.teach.motion import monotone_fraction
from ferl.teach.novice import NOVICE_FEATURES, STATED_MONOTONE, NoviceConfig, Persona, novice_traces
from ferl.world.scene import TABLE_Z

pytestmark = pytest.mark.slow

FEATURES = ("table", "laptop", "proxemics")
N = 8
SEED = 4


@pytest.fixture(scope="module")
def pools():
    return {(who, f): fn(f, N, seed=SEED) for f in FEATURES
            for who, fn in (("novice", novice_traces), ("expert", expert_traces))}


def _truth(traces, feature):
    return [ground_truth(feature, t.states, normalised=True) for t in traces]


def _centre(trace, feature):
    return trace.states[0, 94:96] if feature == "laptop" else trace.states[0, 91:93]


def _speed_cv(traces):
    cvs = []
    for t in traces:
        v = np.linalg.norm(np.diff(t.states[:, 88:91], axis=0), axis=1) / np.diff(t.timestamps)
        cvs.append(v.std() / v.mean())
    return float(np.mean(cvs))


@pytest.mark.parametrize("feature", FEATURES)
def test_monotone_at_the_stated_rate_and_less_than_the_expert(pools, feature):
    novice = np.mean([monotone_fraction(v) for v in _truth(pools[("novice", feature)], feature)])
    expert = np.mean([monotone_fraction(v) for v in _truth(pools[("expert", feature)], feature)])
    assert STATED_MONOTONE[0] <= novice <= STATED_MONOTONE[1]
    assert novice < expert - 0.05


@pytest.mark.parametrize("feature", FEATURES)
def test_labels_are_the_defaults_but_starts_and_ends_miss_them(pools, feature):
    traces = pools[("novice", feature)]
    assert all(t.v0 == 1.0 and t.vn == 0.0 for t in traces)
    g = _truth(traces, feature)
    e = _truth(pools[("expert", feature)], feature)
    starts, ends = np.array([v[0] for v in g]), np.array([v[-1] for v in g])
    # imprecise: on average further from the labelled 1 and 0 than the expert, and more spread
    assert np.mean(1 - starts) > np.mean([1 - v[0] for v in e]) + 0.02
    assert np.mean(ends) > np.mean([v[-1] for v in e])
    if feature != "table":  # radial features: the start's value spreads more (table: see below)
        assert np.std(starts) > np.std([v[0] for v in e])


@pytest.mark.parametrize("feature", ("laptop", "proxemics"))
def test_start_offsets_and_end_distances_spread_as_stated(pools, feature):
    cfg = NoviceConfig()
    traces = pools[("novice", feature)]
    offsets = np.array([np.linalg.norm(t.states[0, 88:90] - _centre(t, feature)) for t in traces])
    # a 2-D normal offset of s.d. start_error per axis has mean start_error * sqrt(pi / 2) (Rayleigh)
    assert 0.4 * cfg.start_error * np.sqrt(np.pi / 2) < offsets.mean() < 2.0 * cfg.start_error * np.sqrt(np.pi / 2)
    ratios = np.array([t.provenance["plan_distance"] / t.provenance["plan_contour"] for t in traces])
    assert np.all((ratios >= cfg.end_scale[0]) & (ratios <= cfg.end_scale[1]))
    assert ratios.max() - ratios.min() > 0.2  # much wider than the expert's 0.97-1.12


def test_table_traces_start_lower_and_stop_higher_than_the_expert(pools):
    cfg = NoviceConfig()
    nov, exp = pools[("novice", "table")], pools[("expert", "table")]
    nz0, nz1 = np.array([t.states[0, 90] for t in nov]), np.array([t.states[-1, 90] for t in nov])
    ez0, ez1 = np.array([t.states[0, 90] for t in exp]), np.array([t.states[-1, 90] for t in exp])
    assert nz0.mean() < ez0.mean() and nz1.mean() > ez1.mean()
    # as stated: the starts within table_start, the ends within table_end above the table (plus the
    # wobble and the hand's bow, a few cm)
    assert np.all((nz0 > cfg.table_start[0] - 0.05) & (nz0 < cfg.table_start[1] + 0.05))
    assert np.all((nz1 - TABLE_Z > cfg.table_end[0] - 0.03) & (nz1 - TABLE_Z < cfg.table_end[1] + 0.05))


@pytest.mark.parametrize("feature", FEATURES)
def test_coverage_is_poorer_than_the_expert(pools, feature):
    def spread(traces):  # RMS distance (m) of the traces' mean EE positions from their mean
        c = np.array([t.states[:, 88:91].mean(0) for t in traces])
        return float(np.sqrt(((c - c.mean(0)) ** 2).sum(1).mean()))

    assert spread(pools[("novice", feature)]) < 0.85 * spread(pools[("expert", feature)])


@pytest.mark.parametrize("feature", FEATURES)
def test_pace_is_more_uneven_than_the_expert(pools, feature):
    assert _speed_cv(pools[("novice", feature)]) > _speed_cv(pools[("expert", feature)]) + 0.05


def test_deterministic_per_seed_and_trace_i_independent_of_n():
    a = novice_traces("laptop", 2, seed=9)
    b = novice_traces("laptop", 1, seed=9)
    assert np.array_equal(a[1].states, novice_traces("laptop", 2, seed=9)[1].states)
    assert np.array_equal(a[0].states, b[0].states) and np.array_equal(a[0].timestamps, b[0].timestamps)
    assert not np.array_equal(a[0].states, novice_traces("laptop", 1, seed=10)[0].states)
    assert a[0].provenance["teacher"] == "simulated_novice" and a[0].provenance["seed"] == 9
    assert Persona.draw(9) == Persona.draw(9) and Persona.draw(9) != Persona.draw(10)


def test_only_the_user_study_features_and_valid_settings():
    assert set(NOVICE_FEATURES) == {"human", "table", "laptop", "proxemics"}
    with pytest.raises(KeyError, match="coffee.*user study"):
        novice_traces("coffee", 1)
    with pytest.raises(ValueError, match="n: expected a positive integer"):
        novice_traces("laptop", 0)
    with pytest.raises(ValueError, match="NoviceConfig.coverage"):
        NoviceConfig(coverage=1.5)
    with pytest.raises(ValueError, match="NoviceConfig.end_scale"):
        NoviceConfig(end_scale=(1.2, 0.8))
