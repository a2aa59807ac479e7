"""The FERL feature-learning loss (Sec. 4.2, Eq. 2-6), vectorised over tuples.

``values`` holds the network's output once per unique state; tuples are (k, 2) index arrays into
it. Relative values (App. A) enter as per-element coefficients ``c`` (see
:mod:`ferl.features.pairs`): the compared value of an element is ``phi(s) + c * value_range``.

With ``d = phi(s)' - phi(s')'`` the per-tuple terms are, written stably,

* ordered (Eq. 4):      ``-log P(s > s') = softplus(-d)``
* equivalence (Eq. 5):  ``-log P(s > s') - log P(s' > s) = softplus(-d) + softplus(d)``

``reduction="sum"`` is the paper's definition (sums over the tuple sets); ``"mean"`` divides by
the number of tuples, which is what a training step minimises (the batch estimate of Eq. 6, as
in the reference, whose ``BCEWithLogitsLoss`` averages over the batch).
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

Tensor = torch.Tensor


def _as_index(pairs) -> Tensor:
    t = torch.as_tensor(pairs, dtype=torch.long)
    if t.ndim != 2 or t.shape[1] != 2:
        raise ValueError(f"pairs: expected shape (k, 2), got {tuple(t.shape)}")
    return t


def preference_logit(values: Tensor, pairs, offsets=None, value_range: float | Tensor = 1.0) -> Tensor:
    """(k,) ``d = phi(s)' - phi(s')'``, the logit of P(s > s') of Eq. 2."""
    idx = _as_index(pairs)
    d = values[idx[:, 0]] - values[idx[:, 1]]
    if offsets is not None:
        off = torch.as_tensor(offsets, dtype=values.dtype)
        d = d + (off[:, 0] - off[:, 1]) * value_range
    return d


def probability(values: Tensor, pairs, offsets=None, value_range: float | Tensor = 1.0) -> Tensor:
    """P(s > s') = e^phi(s) / (e^phi(s) + e^phi(s'))  # Eq. 2"""
    return torch.sigmoid(preference_logit(values, pairs, offsets, value_range))


def _reduce(x: Tensor, reduction: str) -> Tensor:
    if reduction == "sum":
        return x.sum()
    if reduction == "mean":
        return x.mean() if x.numel() else x.sum()
    if reduction == "none":
        return x
    raise ValueError(f"reduction: expected 'sum', 'mean' or 'none', got {reduction!r}")


def loss_ord(values: Tensor, pairs, offsets=None, value_range: float | Tensor = 1.0, reduction: str = "sum") -> Tensor:
    """L_ord = -sum log P(s > s') over ordered tuples  # Eq. 3/4"""
    return _reduce(F.softplus(-preference_logit(values, pairs, offsets, value_range)), reduction)


def loss_equiv(values: Tensor, pairs, offsets=None, value_range: float | Tensor = 1.0, reduction: str = "sum") -> Tensor:
    """L_equiv = -sum [log P(s > s') + log P(s' > s)] over equivalence tuples  # Eq. 5"""
    d = preference_logit(values, pairs, offsets, value_range)
    return _reduce(F.softplus(-d) + F.softplus(d), reduction)


def total_loss(values: Tensor, ordered, equivalence, lam: float = 10.0, equivalence_offsets=None,
               value_range: float | Tensor = 1.0, reduction: str = "sum") -> Tensor:
    """L = L_ord + lambda L_equiv  # Eq. 6

    ``reduction="mean"``: ``(L_ord + lambda L_equiv) / (n_ord + n_equiv)`` (per-tuple mean).
    """
    lo = loss_ord(values, ordered, reduction="sum")
    le = loss_equiv(values, equivalence, equivalence_offsets, value_range, reduction="sum")
    total = lo + lam * le
    if reduction == "sum":
        return total
    if reduction == "mean":
        n = len(ordered) + len(equivalence)
        return total / max(n, 1)
    raise ValueError(f"reduction: expected 'sum' or 'mean', got {reduction!r}")


def naive_tuple_loss(phi: Callable[[Tensor], Tensor], s: Tensor, s_prime: Tensor, equivalence: bool,
                     lam: float = 10.0, offset: float = 0.0, offset_prime: float = 0.0,
                     value_range: float | Tensor = 1.0) -> Tensor:
    """The loss of ONE tuple, evaluating ``phi`` on each of its two states (the reference's way).

    Written directly from Eq. 2-5 (probabilities, logs), without the vectorised machinery; used
    as the specification in tests and by the naive trainer of the benchmark. Ordered tuples weigh
    1, equivalence tuples ``lam``.
    """
    a = phi(s.reshape(1, -1)).reshape(()) + offset * value_range
    b = phi(s_prime.reshape(1, -1)).reshape(()) + offset_prime * value_range
    log_p_ab = a - torch.logaddexp(a, b)  # log e^a / (e^a + e^b)
    if not equivalence:
        return -log_p_ab
    log_p_ba = b - torch.logaddexp(a, b)
    return -lam * (log_p_ab + log_p_ba)
