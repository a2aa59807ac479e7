"""Derived seeds: every stochastic step of ferl gets its own seed, named by its purpose.

A derived seed is a pure function of a base seed and integer keys (NumPy ``SeedSequence``), so a
run is reproducible from its base seed alone and two purposes never share a random stream.

Three historic widths are in use, each kept so that every stored result can be reproduced
bit for bit (changing any of them changes every number of the experiments that use it):

* :func:`derive_seed` - 63 bits, ``SeedSequence(seed, spawn_key=(purpose, index))``: feature learning
  (:class:`Learning`);
* :func:`seed32` - the first 32-bit word of ``SeedSequence([base, purpose, *keys])``: the offline
  and online experiments (:class:`Offline`, :class:`Online`);
* :func:`seed31` - the same word shifted right by one (31 bits): the features experiment
  (:class:`Features`).

The purpose numbers are part of the results too: the two reward experiments numbered their
purposes independently (offline's 8 is FERL's MaxEnt seed, online's 8 the test samples), and the
tables below keep each number.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


def derive_seed(seed: int, purpose: int, index: int = 0) -> int:
    """An independent 63-bit seed for (``seed``, purpose, index)."""
    return int(np.random.SeedSequence(seed, spawn_key=(purpose, index)).generate_state(2, np.uint64)[0] >> np.uint64(1))


def seed32(base: int, purpose: int, *key: int) -> int:
    """A 32-bit seed for one purpose and run (keys: task, seed, N, ...) from ``base``."""
    return int(np.random.SeedSequence([int(base), int(purpose), *[int(k) for k in key]]).generate_state(1)[0])


def seed31(base: int, purpose: int, *key: int) -> int:
    """:func:`seed32` shifted right by one bit (31 bits; the features experiment's seeds)."""
    return seed32(base, purpose, *key) >> 1


class Learning(IntEnum):
    """Purposes of :func:`derive_seed` in feature learning (:mod:`ferl.features`)."""

    INIT = 0
    """Network initialisation (index: heuristic candidate + 1, 0 for the final network)."""
    SHUFFLE = 1
    """Per-epoch tuple shuffles."""
    SPLIT = 2
    """The subspace heuristic's held-out traces."""


class Features(IntEnum):
    """Purposes of :func:`seed31` in ``ferl experiment features`` (base: ``--seed``)."""

    SIM_POOL = 1
    """Simulated expert trace pool (key: feature)."""
    TEST_STATES = 2
    """Test states of every feature."""
    MSE_SUBSETS = 3
    """Trace subsets of the MSE study (key: source, feature, N)."""
    MSE_TRAINING = 4
    """Training seed of an MSE-study job (key: source, feature, N, subset)."""
    GENERALISATION_SUBSETS = 5
    """Trace subsets of the generalisation study (key: source, feature, N)."""
    GENERALISATION_TRAINING = 6
    """Training seed of a generalisation job (key: source, feature, subset)."""
    CV_SPLIT = 7
    """Cross-validation split of ``cv`` (base: the job's training seed)."""
    UNSEEN_SUBSETS = 8
    """Trace subsets of the unseen-laptop study (key: source, feature, N)."""
    UNSEEN_TRAINING = 9
    """Training seed of an unseen-laptop job (key: subset)."""


class Offline(IntEnum):
    """Purposes of :func:`seed32` in ``ferl experiment offline`` (base: ``seed_base``)."""

    DEMO_PAIRS = 1
    """Start/goal pairs of the demonstrations (key: task, seed, N)."""
    DEMO_NOISE = 2
    """Noisy-expert weight perturbations (key: task)."""
    TRACE_POOL = 3
    """Trace pool (key: feature)."""
    FEATURE_TRAINING = 4
    """Feature learning (key: feature, seed, N)."""
    TEST_STATES = 5
    """S_test (taken modulo 2**31)."""
    TEST_PAIRS = 6
    """Evaluation start/goal pairs."""
    TEST_SAMPLES = 7
    """Base of the Test Probability samples (then :attr:`SAMPLE_OBJECTIVE` per objective)."""
    FERL = 8
    """Offline FERL's MaxEnt (key: task, seed, N; also FERL on the ground-truth features)."""
    MEIRL = 9
    """Deep ME-IRL (key: task, seed, N)."""
    SHALLOW = 10
    """Shallow baseline (key: task, seed, N, K)."""
    TRACE_ORDER = 11
    """Permutation of the pool a run takes its first N traces from (key: feature, seed)."""
    SAMPLE_OBJECTIVE = 12
    """One Test Probability objective (base: the :attr:`TEST_SAMPLES` seed; key: objective)."""


class Online(IntEnum):
    """Purposes of :func:`seed32` in ``ferl experiment online`` (base: ``seed_base``)."""

    PAIR_CANDIDATES = 1
    """Start/goal candidates of the online task (key: task, seed)."""
    TRACE_POOL = 3
    """Trace pool (key: feature index in (table, laptop, proxemics))."""
    TRACE_ORDER = 4
    """Permutation of the pool a run takes its first N traces from (key: task, seed)."""
    FEATURE_TRAINING = 5
    """Feature learning of the missing feature (key: task, seed, N)."""
    TEST_STATES = 6
    """S_test (taken modulo 2**31)."""
    TEST_PAIRS = 7
    """Evaluation start/goal pairs."""
    TEST_SAMPLES = 8
    """Test Probability samples."""
    DEMO_PAIRS = 9
    """Start/goal pairs of the demonstrations (key: task, seed, N)."""
    MEIRL = 10
    """Deep ME-IRL (key: task, seed, N)."""
    HUMAN = 11
    """The simulated person's pushes (key: task, seed)."""
