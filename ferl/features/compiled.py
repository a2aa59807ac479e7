"""The compiled training step (``TrainConfig(trainer="compiled")``, the default): a whole epoch of Adam
steps of :class:`ferl.features.engine.Run` in one call, with no Python per step.

The same steps as the NumPy kernel (``trainer="fast"``): per batch of the epoch's shuffled tuples, its
unique states (ascending), :class:`FeatureNet`'s forward on them, the logits and losses of Eq. 6's
tuples gathered from them, the backward and one Adam step (torch's semantics: L2 weight decay in the
gradient, bias corrections), all in float32. Only the float rounding differs (sums in another order,
libm's exp / log), as between ``fast`` and ``torch``.

Where the time goes: the matrix products call the same OpenBLAS ``sgemm`` NumPy uses (the one in
NumPy's wheel, ``scipy_openblas64_``, linked by name), and the rest (batch planning, leaky ReLU,
softplus, the tuple gather and scatter, Adam) are loops compiled by numba. On the 2-core AMD EPYC a
step takes ~45 us against ~110 us for the NumPy kernel (docs/results.md), 5 sgemm calls ~32 us of it.
numba caches the machine code on disk (first use in a fresh checkout: a few seconds of compilation).

:func:`available` says whether this machine can run it (numba installed and NumPy's OpenBLAS found);
where not, ``Run`` falls back to the NumPy kernel with a warning, which changes results only by
float rounding.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
from functools import lru_cache

import numpy as np

from ferl.features.network import LEAKY_SLOPE

try:
    import numba
    from numba import types as _t
except ImportError:  # pragma: no cover - numba is a dependency
    numba = None

_ONE, _ZERO, _SLOPE = np.float32(1.0), np.float32(0.0), np.float32(LEAKY_SLOPE)


_SGEMM = "scipy_cblas_sgemm64_"
"""The ILP64 CBLAS sgemm of the OpenBLAS in NumPy's wheels (numpy >= 2.0)."""
_RM, _NT, _TR = 101, 111, 112  # CBLAS row-major, no transpose, transpose


def _openblas_path() -> str | None:
    """NumPy's bundled OpenBLAS (Linux/Windows wheels: ``numpy.libs``; macOS: ``numpy/.dylibs``)."""
    root = os.path.dirname(np.__file__)
    for pattern in ("../numpy.libs/libscipy_openblas64_*", ".dylibs/libscipy_openblas64_*", "../numpy.libs/*openblas64*"):
        found = sorted(glob.glob(os.path.join(root, pattern)))
        if found:
            return found[0]
    return None


@lru_cache(maxsize=1)
def _kernel():
    """The compiled kernel with NumPy's sgemm linked in, or the reason there is none (a string)."""
    if numba is None:  # pragma: no cover - numba is a dependency
        return "numba is not installed"
    path = _openblas_path()
    if path is None:
        return "NumPy's OpenBLAS (scipy_openblas64_) was not found next to numpy"
    try:
        lib = ctypes.CDLL(path)
        address = ctypes.cast(getattr(lib, _SGEMM), ctypes.c_void_p).value
    except (OSError, AttributeError) as e:
        return f"{path} has no {_SGEMM} ({e})"
    import llvmlite.binding as ll

    ll.add_symbol(_SGEMM, address)
    return _epoch_kernel


def available() -> bool:
    """Whether the compiled step runs on this machine."""
    return not isinstance(_kernel(), str)


def unavailable_reason() -> str | None:
    """Why the compiled step does not run here (None where it does)."""
    k = _kernel()
    return k if isinstance(k, str) else None


def epoch(X: np.ndarray, tuples: np.ndarray, is_eq: np.ndarray, offdiff: np.ndarray, value_range: float,
          batch_size: int, lam: float, theta: np.ndarray, grad: np.ndarray, m: np.ndarray, v: np.ndarray,
          dims: np.ndarray, step0: int, lr: float, betas: tuple[float, float], eps: float, weight_decay: float) -> np.ndarray:
    """One epoch: Adam steps ``step0 + 1, ...`` over ``tuples`` (already in the epoch's shuffled order) cut
    into batches of ``batch_size``, in place on ``theta``, ``m``, ``v``; returns each batch's mean loss (Eq. 6).

    ``X``: (states, d + 1) float32 network inputs with a trailing column of ones; ``tuples`` (n, 2) int64
    rows of ``X`` (the first should be higher), ``is_eq`` (n,) equivalence tuples, ``offdiff`` (n,)
    ``c_a - c_b`` of the relative values (times ``value_range``: the logit shift); ``theta`` / ``grad`` /
    ``m`` / ``v``: the flat float32 layout of :class:`ferl.features.engine.MLPKernel`; ``dims``:
    (d, h_1, ..., h_k, 1).
    """
    kernel = _kernel()
    if isinstance(kernel, str):
        raise RuntimeError(f"the compiled trainer is not available: {kernel}")
    losses = np.zeros(-(-len(tuples) // batch_size), np.float64)
    kernel(X, tuples, is_eq, offdiff, value_range, batch_size, lam, theta, grad, m, v, dims, step0, lr, betas[0],
           betas[1], eps, weight_decay, losses)
    return losses


if numba is not None:
    _sgemm = _t.ExternalFunction(_SGEMM, _t.void(_t.int32, _t.int32, _t.int32, _t.int64, _t.int64, _t.int64, _t.float32,
                                                 _t.voidptr, _t.int64, _t.voidptr, _t.int64, _t.float32, _t.voidptr,
                                                 _t.int64))
    """NumPy's sgemm, called by name (linked at load time, so numba can cache the machine code on disk)."""
    _jit = numba.njit(cache=True, error_model="numpy", nogil=True, fastmath={"reassoc", "contract", "nsz"})
else:  # pragma: no cover - numba is a dependency; _kernel() then says why there is no kernel
    def _jit(f):
        return f


@_jit
def _epoch_kernel(X, tuples, is_eq, offdiff, value_range, batch_size, lam, theta, grad, m, v, dims, step0, lr, beta1,
                  beta2, eps, wd, losses):
    n, u, d1 = tuples.shape[0], X.shape[0], X.shape[1]
    B = batch_size
    nh = dims.shape[0] - 2  # hidden layers
    maxh = 1
    for layer in range(1, nh + 1):
        maxh = max(maxh, dims[layer])
    maxu = 2 * B
    # offsets of each layer's matrix (in, out) and bias in theta / grad; layer 1's bias is the last
    # row of its matrix (the inputs' column of ones)
    woff = np.zeros(nh + 1, np.int64)
    o = 0
    for layer in range(nh + 1):
        woff[layer] = o
        o += dims[layer] * dims[layer + 1] + dims[layer + 1]
    x = np.empty((maxu, d1), np.float32)  # the batch's unique states
    acts = np.empty((nh, maxu, maxh), np.float32)  # hidden layer outputs (after the leaky ReLU)
    slopes = np.empty((nh, maxu, maxh), np.float32)  # the leaky ReLU's derivative
    G = np.empty((maxu, maxh), np.float32)
    Gp = np.empty((maxu, maxh), np.float32)
    phi = np.empty(maxu, np.float32)
    dphi = np.empty(maxu, np.float32)
    gz = np.empty(maxu, np.float32)
    ids = np.empty(maxu, np.int64)
    local = np.full(u, -1, np.int64)  # a state's row in the batch (-1: not in it)
    ia = np.empty(B, np.int64)
    ib = np.empty(B, np.int64)
    n_theta = theta.shape[0]
    b1f, b2f, wdf = np.float32(beta1), np.float32(beta2), np.float32(wd)
    c1, c2 = np.float32(1.0 - beta1), np.float32(1.0 - beta2)
    lamf = np.float32(lam)
    for j in range(losses.shape[0]):
        t0 = j * B
        cnt = min(B, n - t0)
        # the batch's unique states, ascending (as the NumPy kernel's plan has them)
        nu = 0
        for t in range(cnt):
            for e in range(2):
                s_id = tuples[t0 + t, e]
                if local[s_id] < 0:
                    local[s_id] = 0
                    ids[nu] = s_id
                    nu += 1
        ids[:nu].sort()
        for i in range(nu):
            local[ids[i]] = i
            x[i] = X[ids[i]]
        for t in range(cnt):
            ia[t] = local[tuples[t0 + t, 0]]
            ib[t] = local[tuples[t0 + t, 1]]
        for i in range(nu):
            local[ids[i]] = -1
        h1 = dims[1]
        # forward: layer 1 (bias folded), then the other hidden layers
        _sgemm(_RM, _NT, _NT, nu, h1, d1, _ONE, x.ctypes, d1, theta.ctypes, h1, _ZERO, acts[0].ctypes, maxh)
        a = acts[0]
        s = slopes[0]
        for i in range(nu):
            for c in range(h1):
                hv = a[i, c]
                sv = _ONE if hv > _ZERO else _SLOPE
                s[i, c] = sv
                a[i, c] = hv * sv
        for layer in range(1, nh):
            hin, hout = dims[layer], dims[layer + 1]
            w = theta[woff[layer] : woff[layer] + hin * hout]
            bias = theta[woff[layer] + hin * hout : woff[layer + 1]]
            _sgemm(_RM, _NT, _NT, nu, hout, hin, _ONE, acts[layer - 1].ctypes, maxh, w.ctypes, hout, _ZERO,
                   acts[layer].ctypes, maxh)
            a = acts[layer]
            s = slopes[layer]
            for i in range(nu):
                for c in range(hout):
                    hv = a[i, c] + bias[c]
                    sv = _ONE if hv > _ZERO else _SLOPE
                    s[i, c] = sv
                    a[i, c] = hv * sv
        # output: softplus(a . w + b)
        hl = dims[nh]
        ow = woff[nh]
        a = acts[nh - 1]
        for i in range(nu):
            z = theta[ow + hl]
            for c in range(hl):
                z += a[i, c] * theta[ow + c]
            e = np.float32(math.exp(-abs(z)))
            phi[i] = max(z, _ZERO) + np.float32(math.log1p(e))
            dphi[i] = _ONE / (_ONE + e) if z >= _ZERO else e / (_ONE + e)  # softplus' = sigmoid(z)
            gz[i] = _ZERO
        # each tuple's logit d = phi_a - phi_b + shift, its loss (Eq. 6) and dL/dd = A sigmoid(d) + C
        # (the batch mean: ordered (s - 1) / n, equivalence lam (2 s - 1) / n), gathered back per state
        inv = np.float32(1.0 / cnt)
        total = 0.0
        for t in range(cnt):
            p, q = ia[t], ib[t]
            dd = phi[p] - phi[q] + np.float32(offdiff[t0 + t] * value_range)
            e = np.float32(math.exp(-abs(dd)))
            sp_neg = max(-dd, _ZERO) + np.float32(math.log1p(e))  # softplus(-d)
            sig = _ONE / (_ONE + e) if dd >= _ZERO else e / (_ONE + e)
            if is_eq[t0 + t]:
                total += lamf * (np.float32(2.0) * sp_neg + dd)  # lam (softplus(-d) + softplus(d))
                g = (np.float32(2.0) * lamf * inv) * sig - lamf * inv
            else:
                total += sp_neg
                g = inv * sig - inv
            gz[p] += g
            gz[q] -= g
        losses[j] = total / cnt
        for i in range(nu):
            gz[i] *= dphi[i]
        # backward: output layer
        gsum = _ZERO
        for c in range(hl):
            grad[ow + c] = _ZERO
        s = slopes[nh - 1]
        for i in range(nu):
            gi = gz[i]
            gsum += gi
            for c in range(hl):
                grad[ow + c] += a[i, c] * gi
                G[i, c] = gi * theta[ow + c] * s[i, c]
        grad[ow + hl] = gsum
        # hidden layers nh-1 .. 1: weights, bias, and the gradient one layer down
        for layer in range(nh - 1, 0, -1):
            hin, hout = dims[layer], dims[layer + 1]
            wo = woff[layer]
            _sgemm(_RM, _TR, _NT, hin, hout, nu, _ONE, acts[layer - 1].ctypes, maxh, G.ctypes, maxh, _ZERO,
                   grad[wo:].ctypes, hout)
            for c in range(hout):
                grad[wo + hin * hout + c] = _ZERO
            for i in range(nu):
                for c in range(hout):
                    grad[wo + hin * hout + c] += G[i, c]
            _sgemm(_RM, _NT, _TR, nu, hin, hout, _ONE, G.ctypes, maxh, theta[wo:].ctypes, hout, _ZERO, Gp.ctypes, maxh)
            s = slopes[layer - 1]
            for i in range(nu):
                for c in range(hin):
                    Gp[i, c] *= s[i, c]
            G, Gp = Gp, G
        # layer 1: weights and bias together
        _sgemm(_RM, _TR, _NT, d1, h1, nu, _ONE, x.ctypes, d1, G.ctypes, maxh, _ZERO, grad.ctypes, h1)
        # Adam (torch.optim.Adam, L2 weight decay), its bias corrections folded into lr and eps
        t_step = step0 + j + 1
        bc1 = 1.0 - beta1**t_step
        bc2_sqrt = math.sqrt(1.0 - beta2**t_step)
        lr_t = np.float32(lr * bc2_sqrt / bc1)
        eps_t = np.float32(eps * bc2_sqrt)
        for k in range(n_theta):
            g = grad[k] + wdf * theta[k]
            mk = m[k] * b1f + c1 * g
            vk = v[k] * b2f + c2 * g * g
            m[k] = mk
            v[k] = vk
            theta[k] -= lr_t * mk / (np.sqrt(vk) + eps_t)
