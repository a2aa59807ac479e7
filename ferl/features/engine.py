"""The feature-learning engine behind :func:`ferl.features.training.learn_feature` (Alg. 1, App. C.1).

:class:`Run` is the training state of one network: its inputs, the optimiser, the shuffle
generator and the loss history; :meth:`Run.train` runs epochs over a :class:`TupleDataset`. The
steps are taken by one of three trainers, the same steps up to float rounding:

* ``trainer="compiled"`` (the default): a whole epoch per call of the numba kernel of
  :mod:`ferl.features.compiled` (batch planning included);
* ``trainer="fast"``: the hand-written float32 NumPy kernel (:class:`MLPKernel` + :class:`FusedAdam`),
  each epoch's batches planned vectorised by :func:`plan_epoch`;
* ``trainer="torch"``: autograd and ``torch.optim.Adam``, the specification the others are tested against.

See :mod:`ferl.features.training` for the training recipe and its reasons.
"""

from __future__ import annotations

import contextlib
import math
import threading
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from ferl.features.network import LEAKY_SLOPE, FeatureNet, make_net
from ferl.features.pairs import PACES, TupleDataset
from ferl.features.spaces import DEFAULT_SPACE, SELECTORS, input_space, space_names
from ferl.state import HEURISTIC_SPLIT

SPACES = space_names() + SELECTORS
"""Names ``learn_feature`` takes: the paper's subspaces, the object-relative spaces of
:mod:`ferl.features.spaces`, and the :data:`SELECTORS`."""
CV_CANDIDATES = ("rel-objects", "ee-rel", "27d", "9d")
"""Candidates of ``cv``, most object-relative first (the earliest within ``cv_tolerance`` of the best wins)."""
TRAINERS = ("compiled", "fast", "torch")
KERNEL_TRAINERS = ("compiled", "fast")
"""Trainers that step :class:`MLPKernel`'s flat weights (the same steps up to float rounding)."""
CHUNK_BATCHES = 1024
"""Batches planned at a time (memory of a plan ~ CHUNK_BATCHES x (unique states + 8 kB))."""
Progress = Callable[[dict], None]
"""Receives one dict per epoch: ``{phase, space, epoch, epochs, loss, range}``."""
TRAIN_HOOK = threading.local()
"""``TRAIN_HOOK.submit``, where a thread sets it, receives that thread's :meth:`Run.train` calls of the
fast trainer (``submit(run, data, epochs, phase, space, progress, state_rows)``): the lockstep trainer
(:mod:`ferl.features.lockstep`) trains them together with other threads' runs, the same steps."""


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of feature learning (App. C.1 defaults)."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes (paper: 2 x 64; the reference config: 3 x 128)."""
    epochs: int = 100
    """Epochs K over all tuples."""
    batch_size: int = 32
    """Tuples per Adam step."""
    lr: float = 1e-3
    weight_decay: float = 1e-3
    """L2 weight decay added to the gradient (torch ``Adam(weight_decay=...)``)."""
    equiv_repeat: int = 5
    """Copies of each equivalence tuple in the dataset (data augmentation, App. C.1)."""
    lam: float = 10.0
    """lambda of Eq. 6 (paper 10; see the module docstring for the reference's 11)."""
    space: str = DEFAULT_SPACE
    """Input space (a ``ferl.state.SUBSPACES`` subspace or an object-relative space of
    :mod:`ferl.features.spaces`), ``"auto"`` for the heuristic of App. B.3 or ``"cv"`` (default) for
    cross-validation over held-out traces (:mod:`ferl.features.selection`). The paper: ``36d``."""
    normalise_every_epoch: bool = True
    """Track the min/max normaliser every epoch (paper); False: once, from the initial network."""
    heuristic_epochs: int = 10
    """Epochs per candidate subspace in the heuristic."""
    heuristic_candidates: tuple[str, ...] = HEURISTIC_SPLIT
    """Candidate subspaces of the heuristic (paper: the 9-D orientation and 27-D position halves of 36d)."""
    cv_candidates: tuple[str, ...] = CV_CANDIDATES
    """Candidate spaces of ``cv``."""
    cv_folds: int = 3
    """Folds of held-out traces of ``cv`` (at most the number of traces)."""
    cv_epochs: int = 10
    """Epochs per candidate and fold of ``cv``."""
    cv_tolerance: float = 0.01
    """Held-out ranking accuracies within this of the best count as a tie, won by the earliest candidate:
    where the traces cannot tell spaces apart (a laptop that never moved), the object-relative one,
    which also holds where the objects move."""
    pace: str = "none"
    """Shape prior from the traces' pace (:data:`ferl.features.pairs.PACES`; not in the paper): ``none``,
    ``time`` or ``ee`` add relative-value tuples asking every state of a trace to lie where an even
    fall from v0 to vn puts it (:func:`ferl.features.pairs.pace_tuples`)."""
    standardise_inputs: bool = False
    """Standardise network inputs with the training states' mean / std (not in the paper). Measured on
    10 real traces (36d, 3 seeds): MSE_norm laptop 0.018 -> 0.009, proxemics 0.40 -> 0.32, coffee
    0.05 -> 0.40; hence off by default."""
    trainer: str = "compiled"
    """``"compiled"`` (the step compiled by numba, :mod:`ferl.features.compiled`; where it cannot run,
    ``"fast"`` with a warning), ``"fast"`` (NumPy kernel + fused Adam) or ``"torch"`` (autograd). All
    three take the same steps up to float rounding."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(self.hidden))
        object.__setattr__(self, "heuristic_candidates", tuple(self.heuristic_candidates))
        object.__setattr__(self, "cv_candidates", tuple(self.cv_candidates))
        if not self.hidden or not all(isinstance(h, int) and h > 0 for h in self.hidden):
            raise ValueError(f"hidden: expected positive layer sizes, got {self.hidden!r}")
        for f in ("epochs", "batch_size", "equiv_repeat", "cv_folds", "cv_epochs"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{f}: expected a positive integer, got {v!r}")
        if not isinstance(self.heuristic_epochs, int) or self.heuristic_epochs < 1:
            raise ValueError(f"heuristic_epochs: expected a positive integer, got {self.heuristic_epochs!r}")
        for f in ("lr", "weight_decay", "lam", "cv_tolerance"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (f == "lr" and v == 0):
                raise ValueError(f"{f}: expected a finite non-negative number{' > 0' if f == 'lr' else ''}, got {v!r}")
        if self.space not in SPACES:
            raise ValueError(f"space: expected one of {SPACES}, got {self.space!r}")
        named = space_names()
        if len(self.heuristic_candidates) < 2 or any(c not in named for c in self.heuristic_candidates):
            raise ValueError(f"heuristic_candidates: expected 2+ names from {named}, got {self.heuristic_candidates!r}")
        if len(self.cv_candidates) < 1 or any(c not in named for c in self.cv_candidates):
            raise ValueError(f"cv_candidates: expected names from {named}, got {self.cv_candidates!r}")
        if self.pace not in PACES:
            raise ValueError(f"pace: expected one of {PACES}, got {self.pace!r}")
        if self.trainer not in TRAINERS:
            raise ValueError(f"trainer: expected one of {TRAINERS}, got {self.trainer!r}")


# ---------------------------------------------------------------------------------------------
# Batch plans: per epoch, everything a step needs, computed vectorised.
# ---------------------------------------------------------------------------------------------
@dataclass
class EpochPlan:
    """The batches of one epoch: unique states per batch and how tuples index them."""

    starts: np.ndarray
    """(nb + 1,) offsets into ``unique``: batch b uses ``unique[starts[b]:starts[b+1]]``."""
    unique: np.ndarray
    """Concatenated unique state indices of every batch."""
    ia: np.ndarray
    """(nb, B) local index (into the batch's unique states) of each tuple's first element."""
    ib: np.ndarray
    valid: np.ndarray
    """(nb, B) bool: a real tuple (False for the padding of the last batch)."""
    is_eq: np.ndarray
    """(nb, B) bool equivalence tuple."""
    offdiff: np.ndarray
    """(nb, B) ``c_a - c_b`` relative-value coefficients (times the range gives the logit shift)."""
    count: np.ndarray
    """(nb,) tuples per batch."""

    @property
    def n_batches(self) -> int:
        return len(self.count)


def plan_epoch(data: TupleDataset, perm: np.ndarray, batch_size: int) -> EpochPlan:
    """Cut the permuted tuples into batches and find each batch's unique states (no Python loop).

    A (batches x states) presence bitmap gives each batch's unique states in ascending order and,
    through its running count, the local index of every tuple element.
    """
    tuples = data.tuples
    n, u = len(perm), len(data.states)
    nb = -(-n // batch_size)
    flat = np.zeros(nb * batch_size, bool)
    flat[:n] = True
    valid = flat.reshape(nb, batch_size)
    ids = tuples[perm]  # (n, 2)
    batch = np.arange(n) // batch_size
    keys = batch[:, None] * u + ids  # (n, 2) positions in the bitmap
    present = np.zeros(nb * u, bool)
    present[keys.reshape(-1)] = True
    where = np.flatnonzero(present)
    unique = where % u
    position = np.empty(nb * u, np.int64)
    position[where] = np.arange(len(where))  # index of each present (batch, state) in ``unique``
    starts = np.zeros(nb + 1, np.int64)
    np.cumsum(present.reshape(nb, u).sum(1), out=starts[1:])
    local = position[keys] - starts[batch][:, None]

    def full(x, fill, dtype):
        out = np.full(nb * batch_size, fill, dtype=dtype)
        out[:n] = x
        return out.reshape(nb, batch_size)

    offs = data.offsets[perm]
    return EpochPlan(
        starts=starts,
        unique=unique,
        ia=full(local[:, 0], 0, np.int64),
        ib=full(local[:, 1], 0, np.int64),
        valid=valid,
        is_eq=full(data.is_equivalence[perm], False, bool),
        offdiff=full(offs[:, 0] - offs[:, 1], 0.0, np.float64),
        count=np.minimum(batch_size, n - np.arange(nb) * batch_size),
    )


def tuple_losses(d: np.ndarray, is_eq: np.ndarray, lam: float) -> np.ndarray:
    """Per-tuple loss of Eq. 6 from logits ``d``: softplus(-d), or lam (softplus(-d) + softplus(d))."""
    sp_neg = np.logaddexp(0.0, -d)
    return np.where(is_eq, lam * (2.0 * sp_neg + d), sp_neg)  # softplus(d) = softplus(-d) + d


# ---------------------------------------------------------------------------------------------
# The fast kernel: FeatureNet forward / backward in float32 NumPy, fused Adam.
# ---------------------------------------------------------------------------------------------
_F32 = np.float32


_ADAM_FACTORS: dict[tuple[float, float, float, float], list[tuple[float, float]]] = {}
"""Per (lr, betas, eps): the folded (lr, eps) of :class:`FusedAdam` for step 1, 2, ... (index = step),
computed once per process instead of at every step (the same floats: the same expressions)."""


def _adam_factors(lr: float, betas: tuple[float, float], eps: float) -> list[tuple[float, float]]:
    return _ADAM_FACTORS.setdefault((float(lr), float(betas[0]), float(betas[1]), float(eps)), [(math.nan, math.nan)])


def _extend_adam_factors(factors: list[tuple[float, float]], lr: float, betas: tuple[float, float], eps: float,
                         step: int) -> None:
    b1, b2 = betas
    for t in range(len(factors), max(step + 1, 2 * len(factors))):
        bc1, bc2_sqrt = 1 - b1**t, math.sqrt(1 - b2**t)
        factors.append((lr * bc2_sqrt / bc1, eps * bc2_sqrt))


class FusedAdam:
    """torch.optim.Adam (L2 weight decay, bias-corrected) on one flat float32 vector, in place.

    One call of torch's fused Adam kernel per step. Its bias corrections are folded into the
    learning rate and eps, ``lr / bc1 * m / (sqrt(v) / sqrt(bc2) + eps)
    = (lr sqrt(bc2) / bc1) * m / (sqrt(v) + eps sqrt(bc2))``, and the kernel is given a step count
    so large that its own corrections are exactly 1: no step tensor has to be made per step.
    """

    _NO_CORRECTION = 2.0**40  # beta**step underflows to 0 for both betas

    def __init__(self, theta: np.ndarray, grad: np.ndarray, lr: float, weight_decay: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.theta, self.grad = theta, grad
        self.m = np.zeros_like(theta)
        self.v = np.zeros_like(theta)
        self.step = 0
        self.lr, self.wd, self.betas, self.eps = lr, weight_decay, betas, eps
        self._t = [[torch.from_numpy(a)] for a in (theta, grad, self.m, self.v)]
        self._fused = getattr(torch, "_fused_adam_", None)
        self._step_t = [torch.tensor(self._NO_CORRECTION)]
        self._factors = _adam_factors(lr, betas, eps)

    def __call__(self) -> None:
        self.step += 1
        b1, b2 = self.betas
        if self._fused is not None:
            factors = self._factors
            if self.step >= len(factors):
                _extend_adam_factors(factors, self.lr, self.betas, self.eps, self.step)
            lr_t, eps_t = factors[self.step]
            p, g, m, v = self._t
            self._fused(p, g, m, v, [], self._step_t, lr=lr_t, beta1=b1, beta2=b2,
                        weight_decay=self.wd, eps=eps_t, amsgrad=False, maximize=False)
            return
        bc1, bc2_sqrt = 1 - b1**self.step, math.sqrt(1 - b2**self.step)
        g = self.grad  # NumPy fallback, the formula of torch's single-tensor Adam
        g += _F32(self.wd) * self.theta
        self.m *= _F32(b1)
        self.m += _F32(1 - b1) * g
        self.v *= _F32(b2)
        self.v += _F32(1 - b2) * g * g
        denom = np.sqrt(self.v) / _F32(bc2_sqrt) + _F32(self.eps)
        self.theta -= _F32(self.lr / bc1) * self.m / denom


class MLPKernel:
    """A :class:`FeatureNet`'s weights as one flat float32 vector with (in, out) matrix views."""

    def __init__(self, net: FeatureNet) -> None:
        dims = (net.input_dim,) + tuple(net.hidden) + (1,)
        sizes = [(a * b, b) for a, b in zip(dims[:-1], dims[1:])]
        n = sum(w + b for w, b in sizes)
        self.theta = np.zeros(n, _F32)
        self.grad = np.zeros(n, _F32)
        self.W, self.b, self.gW, self.gb = [], [], [], []
        o = 0
        for (a, b_) in zip(dims[:-1], dims[1:]):
            for arr, W_list, b_list in ((self.theta, self.W, self.b), (self.grad, self.gW, self.gb)):
                W_list.append(arr[o : o + a * b_].reshape(a, b_))
                b_list.append(arr[o + a * b_ : o + a * b_ + b_])
            o += a * b_ + b_
        self.w_last, self.gw_last = self.W[-1][:, 0], self.gW[-1][:, 0]
        # [W_1; b_1] as one (d + 1, h_1) matrix (the layout stores b_1 right after W_1): inputs
        # with a column of ones then need no separate bias add, and one matmul gives both gradients
        d, h1 = dims[0], dims[1]
        self.W1_aug = self.theta[: (d + 1) * h1].reshape(d + 1, h1)
        self.gW1_aug = self.grad[: (d + 1) * h1].reshape(d + 1, h1)
        self.n_hidden = len(dims) - 2
        self.load_from(net)

    def load_from(self, net: FeatureNet) -> None:
        with torch.no_grad():
            for k, layer in enumerate(net.layers):
                self.W[k][...] = layer.weight.detach().numpy().T
                self.b[k][...] = layer.bias.detach().numpy()

    def store_to(self, net: FeatureNet) -> None:
        with torch.no_grad():
            for k, layer in enumerate(net.layers):
                layer.weight.copy_(torch.from_numpy(np.ascontiguousarray(self.W[k].T)))
                layer.bias.copy_(torch.from_numpy(self.b[k].copy()))

    def values(self, X: np.ndarray) -> np.ndarray:
        """Forward only: (n, d) float32 -> (n,) float32."""
        x = X
        for k in range(self.n_hidden):
            h = x @ self.W[k]
            h += self.b[k]
            x = np.maximum(h, h * _F32(LEAKY_SLOPE))
        return np.logaddexp(_F32(0), x @ self.w_last + self.b[-1][0])


def _compiled_available() -> bool:
    """Whether ``trainer="compiled"`` runs here; warns once, naming the reason, where it falls back to ``fast``."""
    from ferl.features import compiled

    reason = compiled.unavailable_reason()
    if reason is not None and not getattr(_compiled_available, "warned", False):
        _compiled_available.warned = True  # type: ignore[attr-defined]
        warnings.warn(f"trainer 'compiled' falls back to 'fast' (same steps up to float rounding): {reason}",
                      RuntimeWarning, stacklevel=3)
    return reason is None


class Run:
    """Training state of one network: net, kernel / optimiser, shuffle RNG, normaliser."""

    def __init__(self, net: FeatureNet, X: np.ndarray, config: TrainConfig, rng: np.random.Generator) -> None:
        self.net, self.config, self.rng = net, config, rng
        self.X = np.ascontiguousarray(X, dtype=_F32)
        self.compiled = config.trainer == "compiled" and _compiled_available()
        if config.trainer in KERNEL_TRAINERS:
            self.kernel = MLPKernel(net)
            self.adam = FusedAdam(self.kernel.theta, self.kernel.grad, config.lr, config.weight_decay)
        else:
            self.net.train()
            self.opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
            self.Xt = torch.from_numpy(self.X)
        self.history: list[float] = []

    # values of all given rows (no grad), float64
    def values(self, X: np.ndarray | None = None) -> np.ndarray:
        X = self.X if X is None else np.ascontiguousarray(X, dtype=_F32)
        if self.config.trainer in KERNEL_TRAINERS:
            return self.kernel.values(X).astype(np.float64)
        with torch.no_grad():
            return self.net.forward_standardised(torch.from_numpy(X)).double().numpy()

    def normaliser(self, rows: np.ndarray | None = None) -> tuple[float, float]:
        v = self.values(None if rows is None else self.X[rows])
        return float(v.min()), float(v.max())

    def sync(self) -> FeatureNet:
        if self.config.trainer in KERNEL_TRAINERS:
            self.kernel.store_to(self.net)
        self.net.eval()
        return self.net

    def train(self, data: TupleDataset, epochs: int, phase: str, space: str, progress: Progress | None,
              state_rows: np.ndarray | None = None) -> None:
        """``epochs`` epochs over ``data`` (whose state indices are rows of ``self.X`` via ``state_rows``)."""
        cfg = self.config
        submit = getattr(TRAIN_HOOK, "submit", None)
        if submit is not None and cfg.trainer in KERNEL_TRAINERS:
            submit(self, data, epochs, phase, space, progress, state_rows)
            return
        rows = np.arange(len(data.states)) if state_rows is None else state_rows
        X = self.X[rows]
        if cfg.trainer in KERNEL_TRAINERS:
            X_aug = np.concatenate([X, np.ones((len(X), 1), _F32)], axis=1)
        value_range = None
        for epoch in range(epochs):
            if value_range is None or cfg.normalise_every_epoch:
                lo, hi = self.normaliser(rows)
                value_range = hi - lo
            perm = self.rng.permutation(data.n_tuples)
            if self.compiled:
                loss = self._epoch_compiled(X_aug, data, perm, value_range)
            else:
                loss = self._epoch_planned(X_aug if cfg.trainer == "fast" else X, data, perm, value_range)
            self.history.append(loss)
            if progress is not None:
                progress({"phase": phase, "space": space, "epoch": epoch + 1, "epochs": epochs, "loss": loss,
                          "range": value_range})

    def _epoch_planned(self, X: np.ndarray, data: TupleDataset, perm: np.ndarray, value_range: float) -> float:
        """One epoch of the NumPy or torch trainer over plans of :func:`plan_epoch`; returns its loss."""
        cfg = self.config
        chunk = CHUNK_BATCHES * cfg.batch_size  # plans are built per chunk of batches (bounded memory)
        batch_means = []
        for c0 in range(0, len(perm), chunk):
            plan = plan_epoch(data, perm[c0 : c0 + chunk], cfg.batch_size)
            if cfg.trainer == "fast":
                with np.errstate(over="ignore"):  # exp(-d) = inf for d << 0 gives sigmoid(d) = 0, as it should
                    d = self._steps_fast(X, plan, value_range)
            else:
                d = self._steps_torch(X, plan, value_range)
            losses = tuple_losses(d, plan.is_eq, cfg.lam)
            batch_means.append(np.where(plan.valid, losses, 0.0).sum(1) / plan.count)
        return float(np.concatenate(batch_means).mean())

    def _incidence(self, plan: EpochPlan) -> np.ndarray:
        """(nb, 2B, B) +-1 incidence matrices M[b, u, t] (d = phi @ M, dphi = M @ dd), in a reused buffer."""
        nb, B = plan.ia.shape
        M = getattr(self, "_M", None)
        if M is None or M.shape[0] < nb or M.shape[1:] != (2 * B, B):
            M = self._M = np.zeros((max(nb, min(CHUNK_BATCHES, 64)), 2 * B, B), _F32)
            self._M_set: tuple[np.ndarray, ...] = ()
        Mf = M.reshape(-1)
        for idx in self._M_set:  # clear only what the previous plan set
            Mf[idx] = 0
        n = int(plan.count.sum())
        t = np.arange(n)
        base = (t // B) * (2 * B * B) + t % B  # batch t // B, column t % B
        flat_a = base + plan.ia.reshape(-1)[:n] * B
        flat_b = base + plan.ib.reshape(-1)[:n] * B
        Mf[flat_a] = 1  # one entry per tuple: no duplicates within flat_a, nor within flat_b
        Mf[flat_b] -= 1  # (a tuple whose two elements are the same state gets 0)
        self._M_set = (flat_a, flat_b)
        return M[:nb]

    def _steps_fast(self, X: np.ndarray, plan: EpochPlan, value_range: float) -> np.ndarray:
        """The Adam steps of ``plan``'s batches with the NumPy kernel; returns the (nb, B) logits seen.

        ``X`` carries a trailing column of ones (the first layer's bias is folded into its matrix).
        """
        cfg, k = self.config, self.kernel
        nb, B = plan.ia.shape
        A, C, shift = self._loss_coefficients(plan, value_range)
        use_shift = bool(np.any(shift))
        M = self._incidence(plan)
        Xall = X[plan.unique]
        D = np.zeros((nb, B), _F32)
        starts = plan.starts.tolist()
        W, b, gW, gb = k.W, k.b, k.gW, k.gb
        W0, gW0 = k.W1_aug, k.gW1_aug
        w_last, gw_last, gb_last = k.w_last, k.gw_last, gb[-1]
        b_last = b[-1][0:1]
        nh = k.n_hidden
        ones = np.ones(2 * B, _F32)
        zero, one, slope, rest = _F32(0), _F32(1), _F32(LEAKY_SLOPE), _F32(1 - LEAKY_SLOPE)
        exp, expm1, logaddexp, dot = np.exp, np.expm1, np.logaddexp, np.dot
        adam = self.adam
        for j in range(nb):
            u0, u1 = starts[j], starts[j + 1]
            nu = u1 - u0
            x = Xall[u0:u1]
            # forward; leaky ReLU as h * s with s = 0.01 + 0.99 [h > 0] (s is kept for the backward)
            h = x @ W0
            s = (h > zero).astype(_F32)
            s *= rest
            s += slope
            h *= s
            acts, slopes = [x, h], [s]
            for layer in range(1, nh):
                h = h @ W[layer]
                h += b[layer]
                s = (h > zero).astype(_F32)
                s *= rest
                s += slope
                h *= s
                acts.append(h)
                slopes.append(s)
            z = h @ w_last
            z += b_last
            phi = logaddexp(zero, z)  # softplus
            # loss gradient w.r.t. each state's value, through the incidence matrix
            Mb = M[j, :nu]
            d = phi @ Mb
            if use_shift:
                d += shift[j]
            D[j] = d
            gd = A[j] / (exp(-d) + one)  # A * sigmoid(d) + C
            gd += C[j]
            gz = Mb @ gd
            gz *= -expm1(-phi)  # softplus' = sigmoid(z) = 1 - exp(-softplus(z))
            # backward
            dot(h.T, gz, out=gw_last)
            gb_last[0] = ones[:nu] @ gz
            g = gz[:, None] * w_last
            for layer in range(nh - 1, 0, -1):
                g *= slopes[layer]
                dot(acts[layer].T, g, out=gW[layer])
                dot(ones[:nu], g, out=gb[layer])
                g = g @ W[layer].T  # the transposed view: BLAS's own transposed operand, same bits as a copy and ~1.5 us less
            g *= slopes[0]
            dot(x.T, g, out=gW0)  # weights and bias of layer 1
            adam()
        return D

    def _loss_coefficients(self, plan: EpochPlan, value_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nb, B) float32 A, C, shift of a plan: dL/dd = A * sigmoid(d) + C per tuple (the batch mean:
        ordered (s - 1)/n, equivalence lam (2s - 1)/n), and the relative values' logit shift."""
        lam = self.config.lam
        scale = (1.0 / plan.count)[:, None] * plan.valid
        A = (np.where(plan.is_eq, 2 * lam, 1.0) * scale).astype(_F32)
        C = (np.where(plan.is_eq, -lam, -1.0) * scale).astype(_F32)
        return A, C, (plan.offdiff * value_range).astype(_F32)

    def _epoch_compiled(self, X: np.ndarray, data: TupleDataset, perm: np.ndarray, value_range: float) -> float:
        """One epoch of Adam steps in one call of the compiled kernel (the batches of ``perm``, the same steps as
        :meth:`_steps_fast` up to float rounding); returns the epoch's loss (mean of the batch means)."""
        from ferl.features import compiled

        k, adam, cfg = self.kernel, self.adam, self.config
        dims = getattr(self, "_dims", None)
        if dims is None:
            dims = self._dims = np.array([self.net.input_dim, *self.net.hidden, 1], np.int64)
        offs = data.offsets[perm]
        losses = compiled.epoch(X, data.tuples[perm], data.is_equivalence[perm], offs[:, 0] - offs[:, 1], value_range,
                                cfg.batch_size, cfg.lam, k.theta, k.grad, adam.m, adam.v, dims, adam.step, adam.lr,
                                adam.betas, adam.eps, adam.wd)
        adam.step += len(losses)
        return float(losses.mean())

    def _steps_torch(self, X: np.ndarray, plan: EpochPlan, value_range: float) -> np.ndarray:
        """The same steps with autograd and torch.optim.Adam (the specification of the fast path)."""
        cfg, net, opt = self.config, self.net, self.opt
        nb, B = plan.ia.shape
        Xt = torch.from_numpy(X)
        D = np.zeros((nb, B))
        for j in range(nb):
            n = int(plan.count[j])
            u = torch.from_numpy(plan.unique[plan.starts[j] : plan.starts[j + 1]])
            phi = net.forward_standardised(Xt[u])  # X is standardised already
            ia = torch.from_numpy(plan.ia[j, :n])
            ib = torch.from_numpy(plan.ib[j, :n])
            d = phi[ia] - phi[ib] + torch.from_numpy(plan.offdiff[j, :n] * value_range).float()
            eq = torch.from_numpy(plan.is_eq[j, :n])
            per = torch.where(eq, cfg.lam * (F.softplus(-d) + F.softplus(d)), F.softplus(-d))
            loss = per.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            D[j, :n] = d.detach().double().numpy()
        return D


def new_run(space: str, states: np.ndarray, config: TrainConfig, init_seed: int, shuffle_seed: int) -> Run:
    """A freshly initialised network on ``space`` and its training state for ``states`` (u, 97)."""
    return new_run_on(input_space(space)(states), config, init_seed, shuffle_seed)


def new_run_on(inputs: np.ndarray, config: TrainConfig, init_seed: int, shuffle_seed: int) -> Run:
    X = np.asarray(inputs, dtype=np.float64)
    net = make_net(X.shape[1], config.hidden, init_seed, standardise=config.standardise_inputs)
    if config.standardise_inputs:
        mean, std = X.mean(0), X.std(0)
        net.set_standardisation(torch.from_numpy(mean).float(), torch.from_numpy(std).float())
        X = (X - mean) / net.input_std.double().numpy()
    return Run(net, X, config, np.random.default_rng(shuffle_seed))


@contextlib.contextmanager
def flush_denormals():
    """Flush float32 subnormals to zero while training (Adam's second moments underflow into them
    and make every step several times slower). Restores the default (off) afterwards."""
    on = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if on:
            torch.set_flush_denormal(False)


@contextlib.contextmanager
def one_torch_thread():
    """One torch thread for these tiny networks (two are many times slower); restores the setting."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
