"""The compiled training step (``TrainConfig(trainer="compiled")``, the default): a whole chunk of Adam
steps of :class:`ferl.features.engine.Run` in one call, with no Python per step.

The same steps as the NumPy kernel (``trainer="fast"``): per batch, :class:`FeatureNet`'s forward on
the batch's unique states, the logits of Eq. 6's tuples gathered from them, the backward and one
Adam step (torch's semantics: L2 weight decay in the gradient, bias corrections), all in float32.
Only the float rounding differs (sums in another order, libm's exp / log), as between ``fast`` and
``torch``.

Where the time goes: the matrix products call the same OpenBLAS ``sgemm`` NumPy uses (the one in
NumPy's wheel, ``scipy_openblas64_``), and the rest (leaky ReLU, softplus, the tuple gather and
scatter, Adam) are loops compiled by numba. On the 2-core AMD EPYC this is ~49 us per step against
~110 us for the NumPy kernel (docs/results.md). The machine code is cached on disk by numba (first
use in a fresh checkout: ~2 s of compilation).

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
    return _kernel_steps


def available() -> bool:
    """Whether the compiled step runs on this machine."""
    return not isinstance(_kernel(), str)


def unavailable_reason() -> str | None:
    """Why the compiled step does not run here (None where it does)."""
    k = _kernel()
    return k if isinstance(k, str) else None


def steps(X: np.ndarray, starts: np.ndarray, ia: np.ndarray, ib: np.ndarray, count: np.ndarray, A: np.ndarray,
          C: np.ndarray, shift: np.ndarray, theta: np.ndarray, grad: np.ndarray, m: np.ndarray, v: np.ndarray,
          dims: np.ndarray, step0: int, lr: float, betas: tuple[float, float], eps: float, weight_decay: float,
          D: np.ndarray) -> None:
    """Adam steps ``step0 + 1 .. step0 + nb`` for the ``nb`` batches of a plan, in place on ``theta``, ``m``, ``v``.

    ``X``: (unique states of all batches, d + 1) float32 inputs with a trailing column of ones, batch b's
    rows ``starts[b]:starts[b+1]``; ``ia`` / ``ib`` (nb, B): each tuple's two states as local row indices;
    ``count`` (nb,): tuples per batch; ``A``, ``C`` (nb, B): dL/dd = A sigmoid(d) + C per tuple; ``shift``
    (nb, B): the relative values' logit shift; ``theta`` / ``grad`` / ``m`` / ``v``: the flat float32
    layout of :class:`ferl.features.engine.MLPKernel`; ``dims``: (d, h_1, ..., h_k, 1). Writes each
    tuple's logit into ``D`` (nb, B) float32.
    """
    kernel = _kernel()
    if isinstance(kernel, str):
        raise RuntimeError(f"the compiled trainer is not available: {kernel}")
    kernel(X, starts, ia, ib, count, A, C, shift, theta, grad, m, v, dims, step0, lr, betas[0], betas[1], eps,
           weight_decay, D)


if numba is not None:
    _sgemm = _t.ExternalFunction(_SGEMM, _t.void(_t.int32, _t.int32, _t.int32, _t.int64, _t.int64, _t.int64, _t.float32,
                                                 _t.voidptr, _t.int64, _t.voidptr, _t.int64, _t.float32, _t.voidptr,
                                                 _t.int64))
    """NumPy's sgemm, called by name (linked at load time, so numba can cache the machine code on disk)."""
    _jit = numba.njit(cache=True, error_model="numpy", nogil=True)
else:  # pragma: no cover - numba is a dependency; _kernel() then says why there is no kernel
    def _jit(f):
        return f


@_jit
def _kernel_steps(X, starts, ia, ib, count, A, C, shift, theta, grad, m, v, dims, step0, lr, beta1, beta2, eps, wd, D):
    nb, B = ia.shape
    nh = dims.shape[0] - 2  # hidden layers
    d1 = dims[0] + 1  # inputs with the column of ones: layer 1's bias is its matrix's last row
    maxh = 1
    for layer in range(1, nh + 1):
        maxh = max(maxh, dims[layer])
    maxu = 2 * B
    # offsets of each layer's matrix (in, out) and bias in theta / grad
    woff = np.zeros(nh + 1, np.int64)
    o = 0
    for layer in range(nh + 1):
        woff[layer] = o
        o += dims[layer] * dims[layer + 1] + dims[layer + 1]
    acts = np.empty((nh, maxu, maxh), np.float32)  # hidden layer outputs (after the leaky ReLU)
    slopes = np.empty((nh, maxu, maxh), np.float32)  # the leaky ReLU's derivative
    G = np.empty((maxu, maxh), np.float32)
    Gp = np.empty((maxu, maxh), np.float32)
    phi = np.empty(maxu, np.float32)
    gz = np.empty(maxu, np.float32)
    n_theta = theta.shape[0]
    b1f, b2f, wdf = np.float32(beta1), np.float32(beta2), np.float32(wd)
    c1, c2 = np.float32(1.0 - beta1), np.float32(1.0 - beta2)
    for j in range(nb):
        u0 = starts[j]
        nu = starts[j + 1] - u0
        x = X[u0 : u0 + nu]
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
            phi[i] = max(z, _ZERO) + np.float32(math.log1p(math.exp(-abs(z))))
            gz[i] = _ZERO
        # the tuples' logits d = phi_a - phi_b + shift, and dL/dphi through the gather
        for t in range(count[j]):
            p, q = ia[j, t], ib[j, t]
            dd = phi[p] - phi[q] + shift[j, t]
            D[j, t] = dd
            g = A[j, t] / (np.float32(math.exp(-dd)) + _ONE) + C[j, t]
            gz[p] += g
            gz[q] -= g
        for i in range(nu):
            gz[i] *= -np.float32(math.expm1(-phi[i]))  # softplus' = sigmoid(z) = 1 - exp(-softplus(z))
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
