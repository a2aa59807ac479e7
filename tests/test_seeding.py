"""ferl.seeding: derived seeds are pure functions of (base, purpose, keys) with their historic values."""

from __future__ import annotations

import numpy as np

from ferl.seeding import Features, Learning, Offline, Online, derive_seed, seed31, seed32


def test_seed32_is_the_first_word_of_the_seed_sequence_of_base_purpose_and_keys():
    ss = np.random.SeedSequence([2022, 8, 1, 0, 2])
    assert seed32(2022, Offline.FERL, 1, 0, 2) == int(ss.generate_state(1)[0])
    assert seed32(2022, 8, 1, 0, 2) == seed32(2022, Offline.FERL, 1, 0, 2)  # the purpose is its number


def test_seed31_is_seed32_without_its_lowest_bit():
    for key in [(1, 0), (4, 1, 2, 4, 0), (9, 3)]:
        assert seed31(0, *key) == seed32(0, *key) >> 1 < 2**31


def test_derive_seed_spawns_63_bit_seeds_per_purpose_and_index():
    a = derive_seed(5, Learning.INIT)
    assert a == int(np.random.SeedSequence(5, spawn_key=(0, 0)).generate_state(2, np.uint64)[0] >> np.uint64(1))
    assert 0 <= a < 2**63
    assert len({derive_seed(5, p, i) for p in Learning for i in range(3)}) == 9


def test_the_purpose_numbers_are_the_historic_ones():
    # changing any of these changes every stored result of the experiment that uses it
    assert [int(p) for p in Learning] == [0, 1, 2]
    assert [int(p) for p in Features] == list(range(1, 10))
    assert [int(p) for p in Offline] == list(range(1, 13))
    assert {p.name: int(p) for p in Online} == {"PAIR_CANDIDATES": 1, "TRACE_POOL": 3, "TRACE_ORDER": 4,
                                                "FEATURE_TRAINING": 5, "TEST_STATES": 6, "TEST_PAIRS": 7,
                                                "TEST_SAMPLES": 8, "DEMO_PAIRS": 9, "MEIRL": 10, "HUMAN": 11}


def test_known_values_are_reproduced():
    # seeds of the released runs (seed_base 2022, --seed 0): the table pool, the features test states,
    # a network initialisation
    assert seed32(2022, Offline.TRACE_POOL, 0) == 907612997
    assert seed31(0, Features.TEST_STATES) == 1570558271
    assert derive_seed(0, Learning.INIT) == 1317536309490288386
