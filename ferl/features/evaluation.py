"""Quality of a learned feature against ground truth (Sec. 5.1.2, REFERENCE_NOTES §3).

``MSE_norm = MSE(learned, truth) / mean_r MSE(random_r, truth)`` where

* learned and each random network's output are min/max-normalised to [0, 1] over the test states,
* the ground truth is min/max-normalised over the test states (``truth_norm="minmax"``, default).
  The paper divides it by its maximum (``truth_norm="max"``), which is the same for features whose
  minimum is 0, but the table height is negative on 16 % of the paper's test states: divided by
  its maximum it spans [-0.37, 1] against predictions in [0, 1], and the exact ground truth itself
  then scores MSE_norm 0.39 (36d random nets),
* ``random_r`` are randomly initialised, untrained networks of the same architecture and input
  subspace (``n_random`` of them, seeded).

1 is chance level, 0 a perfect feature.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ferl.features.ground_truth import ground_truth
from ferl.features.learned import LearnedFeature
from ferl.features.network import make_net
from ferl.features.spaces import input_space


def normalise01(values: np.ndarray) -> np.ndarray:
    """Min/max-normalise to [0, 1] (a constant array -> zeros)."""
    v = np.asarray(values, dtype=np.float64)
    lo, hi = v.min(), v.max()
    return (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v)


def normalise_truth(truth: np.ndarray, how: str = "minmax") -> np.ndarray:
    """Ground truth min/max-normalised (default) or divided by its max (``how="max"``, the paper)."""
    t = np.asarray(truth, dtype=np.float64)
    if how == "max":
        m = np.abs(t).max()
        return t / m if m > 0 else t
    if how == "minmax":
        return normalise01(t)
    raise ValueError(f"truth_norm: expected 'max' or 'minmax', got {how!r}")


def mse_norm(predicted: np.ndarray, truth: np.ndarray, random_predictions: Sequence[np.ndarray] | np.ndarray,
             truth_norm: str = "minmax") -> float:
    """MSE_norm of ``predicted`` (n,) against ``truth`` (n,), relative to ``random_predictions`` (r, n)."""
    p = np.asarray(predicted, dtype=np.float64).reshape(-1)
    t = normalise_truth(np.asarray(truth).reshape(-1), truth_norm)
    rand = np.atleast_2d(np.asarray(random_predictions, dtype=np.float64))
    if p.shape != t.shape or rand.shape[1] != t.shape[0]:
        raise ValueError(f"mse_norm: shapes differ: predicted {p.shape}, truth {t.shape}, random {rand.shape}")
    mse = float(np.mean((normalise01(p) - t) ** 2))
    mse_random = float(np.mean([np.mean((normalise01(r) - t) ** 2) for r in rand]))
    return mse / mse_random


def random_predictions(space: str, states: np.ndarray, hidden: Sequence[int] = (64, 64), n: int = 10,
                       seed: int = 12345) -> np.ndarray:
    """(n, len(states)) outputs of ``n`` randomly initialised untrained networks on ``space``."""
    sub = input_space(space)
    x = torch.from_numpy(np.ascontiguousarray(sub(np.asarray(states, dtype=np.float64)), dtype=np.float32))
    out = []
    with torch.no_grad():
        for r in range(n):
            out.append(make_net(sub.dim, tuple(hidden), seed + r)(x).double().numpy())
    return np.stack(out)


def evaluate(feature: LearnedFeature, states: np.ndarray, truth_feature: str | None = None, n_random: int = 10,
             seed: int = 12345, truth_norm: str = "minmax") -> float:
    """MSE_norm of a learned feature on ``states`` (n, 97) against ground truth ``truth_feature``."""
    name = truth_feature or feature.feature
    truth = ground_truth(name, states)
    rand = random_predictions(feature.space, states, feature.net.hidden, n_random, seed)
    return mse_norm(feature.predict(states), truth, rand, truth_norm)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties)."""
    ra, rb = _ranks(np.asarray(a, np.float64)), _ranks(np.asarray(b, np.float64))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / den) if den > 0 else 0.0


def _ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x), dtype=np.float64)
    xs = x[order]
    # average the ranks of tied values
    bounds = np.flatnonzero(np.concatenate([[True], xs[1:] != xs[:-1], [True]]))
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi - lo > 1:
            ranks[order[lo:hi]] = (lo + hi - 1) / 2.0
    return ranks


def reference_scores(feature: LearnedFeature, states: np.ndarray, truth_feature: str | None = None,
                     n_random: int = 10, seed: int = 12345) -> dict[str, float]:
    """MSE_norm of ``feature`` on ``states`` next to what it means: ``mse_norm_untrained`` (1 by
    construction: the mean of untrained networks) and ``mse_norm_zero`` (an all-zero predictor,
    i.e. the mean square of the normalised truth: a feature that is 0 almost everywhere scores low
    without learning anything)."""
    name = truth_feature or feature.feature
    truth = ground_truth(name, states)
    rand = random_predictions(feature.space, states, feature.net.hidden, n_random, seed)
    return {"mse_norm": mse_norm(feature.predict(states), truth, rand),
            "mse_norm_zero": mse_norm(np.zeros(len(states)), truth, rand),
            "mse_norm_untrained": 1.0}
