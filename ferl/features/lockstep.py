"""Lockstep feature learning: many feature networks trained together, the same steps as alone.

:func:`learn_features_lockstep` takes a list of :class:`FeatureJob` (traces, feature, config, seed,
space: the arguments of :func:`ferl.features.training.learn_feature`) and returns their
:class:`~ferl.features.learned.LearnedFeature` in order, each the network ``learn_feature`` trains
for that job (same initialisation, same shuffles, same batches, same Adam steps) up to float
rounding. :func:`run_lockstep` does the same for any functions that call ``learn_feature`` (a
cross-validation, the subspace heuristic, an experiment's training code).

How: each job runs in its own thread, unchanged. Its :meth:`ferl.features.engine.Run.train`
calls (the heuristic's candidates, the final training, a cross-validation's candidates ...) are
handed to a coordinator through :data:`ferl.features.engine.TRAIN_HOOK` and block; when every
live thread is blocked (or done), the coordinator trains all pending runs together and releases
them. So a job's control flow, seeds, normalisers and records are those of ``learn_feature``
itself; only the inner step loop is shared.

The shared step (:class:`_Group`): the K networks' weights are stacked (K, in, out) per layer and
each layer is one batched matrix product (``torch.baddbmm`` / ``torch.bmm``), forward and
backward written out as in :class:`ferl.features.engine.MLPKernel`, with one vectorised Adam
(torch's formula, per-network step counts) on the stacked flat parameters. Per step network k
evaluates the unique states of its own batch (padded to 2 x batch size rows with a zero row) and
gathers / scatters its tuples' logits and gradients by index. Networks of different input
spaces are padded with zero input columns (their first-layer weights there start at zero, get
zero gradient and stay zero). Networks with different numbers of tuples or epochs step together
until each has taken its own steps; finished ones are written back (weights, Adam moments, step
count, loss history) and dropped from the stack. Networks are grouped by (hidden sizes, batch
size) and, where 16 or more share one, input width; learning rate, weight decay and lambda may differ
within a group.

``device="cuda"`` runs the same code on a GPU; ``dtype="float64"`` trains in double precision
(the result is stored in the float32 :class:`FeatureNet`), where lockstep and one-at-a-time agree
to float64 rounding. Only ``trainer="fast"`` runs are stacked; ``trainer="torch"`` runs train alone.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass
from typing import Any, Callable, Sequence, TypeVar

import numpy as np
import torch

from ferl.features.engine import TRAIN_HOOK, CHUNK_BATCHES, Progress, Run, TrainConfig, flush_denormals, plan_epoch, tuple_losses
from ferl.features.learned import LearnedFeature
from ferl.features.network import LEAKY_SLOPE
from ferl.features.pairs import TupleDataset
from ferl.features.traces import FeatureTrace

__all__ = ["DEVICES", "DTYPES", "FeatureJob", "learn_features_lockstep", "run_lockstep"]

leaky_relu = torch.nn.functional.leaky_relu
leaky_relu_backward = torch.ops.aten.leaky_relu_backward
OWN_GROUP = 16
"""Networks of one input width that train in a group of their own (fewer: padded into a shared group)."""
DTYPES = {"float32": torch.float32, "float64": torch.float64}
DEVICES = ("cpu", "cuda")
T = TypeVar("T")


@dataclass(frozen=True)
class FeatureJob:
    """One ``learn_feature(traces, feature, config, seed, space)`` call for :func:`learn_features_lockstep`."""

    traces: Sequence[FeatureTrace]
    feature: str
    config: TrainConfig = TrainConfig()
    seed: int = 0
    space: str | None = None
    """Overrides ``config.space`` (``None``: use it)."""


def learn_features_lockstep(jobs: Sequence[FeatureJob], device: str = "cpu", dtype: str = "float32",
                            max_networks: int = 256) -> list[LearnedFeature]:
    """Train every job's feature in lockstep; returns ``learn_feature``'s result per job, in order.

    ``max_networks``: jobs run in waves of at most this many (bounds memory and threads). Errors of a
    job (e.g. ``InvalidTrace``) are raised after its wave, as ``learn_feature`` would raise them.
    """
    from ferl.features.training import learn_feature

    jobs = list(jobs)
    for i, j in enumerate(jobs):
        if not isinstance(j, FeatureJob):
            raise ValueError(f"jobs[{i}]: expected a FeatureJob, got {type(j).__name__}")
    fns = [lambda j=j: learn_feature(list(j.traces), j.feature, j.config, j.seed, j.space) for j in jobs]
    return run_lockstep(fns, device=device, dtype=dtype, max_networks=max_networks)


def run_lockstep(fns: Sequence[Callable[[], T]], device: str = "cpu", dtype: str = "float32",
                 max_networks: int = 256, return_exceptions: bool = False) -> list[T]:
    """Call every function (each trains features with ``learn_feature`` / ``Run.train``), their
    trainings in lockstep; returns their results in order.

    ``return_exceptions``: an exception a function raised is returned in its place (else the first
    one is raised once its wave has finished).
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype: expected one of {tuple(DTYPES)}, got {dtype!r}")
    if device not in DEVICES and not str(device).startswith("cuda:"):
        raise ValueError(f"device: expected one of {DEVICES} (or cuda:N), got {device!r}")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but torch finds no CUDA device")
    if not isinstance(max_networks, int) or max_networks < 1:
        raise ValueError(f"max_networks: expected a positive integer, got {max_networks!r}")
    fns = list(fns)
    out: list[Any] = []
    for w in range(0, len(fns), max_networks):
        out.extend(_Coordinator(fns[w : w + max_networks], torch.device(device), DTYPES[dtype]).run())
    errors = [r for r in out if isinstance(r, _Failed)]
    if errors and not return_exceptions:
        raise errors[0].error
    return [r.error if isinstance(r, _Failed) else r for r in out]


@dataclass
class _Failed:
    error: BaseException


@dataclass
class _Request:
    run: Run
    data: TupleDataset
    epochs: int
    phase: str
    space: str
    progress: Progress | None
    rows: np.ndarray | None
    order: tuple[int, int] = (0, 0)
    """(function index, its call number): the stack order, so that results do not depend on thread timing."""
    done: bool = False
    error: BaseException | None = None


class _Coordinator:
    """Runs the functions in threads; trains their pending ``Run.train`` calls together."""

    def __init__(self, fns: list[Callable[[], Any]], device: torch.device, dtype: torch.dtype) -> None:
        self.fns, self.device, self.dtype = fns, device, dtype
        self.cv = threading.Condition()
        self.pending: list[_Request] = []
        self.alive = len(fns)
        self.results: list[Any] = [None] * len(fns)
        self.calls = [0] * len(fns)

    def _submit(self, run: Run, data: TupleDataset, epochs: int, phase: str, space: str,
                progress: Progress | None, rows: np.ndarray | None) -> None:
        i = TRAIN_HOOK.index
        self.calls[i] += 1
        req = _Request(run, data, epochs, phase, space, progress, rows, (i, self.calls[i]))
        with self.cv:
            self.pending.append(req)
            self.cv.notify_all()
            while not req.done:
                self.cv.wait()
        if req.error is not None:
            raise req.error

    def _thread(self, i: int) -> None:
        TRAIN_HOOK.submit = self._submit
        TRAIN_HOOK.index = i
        try:
            self.results[i] = self.fns[i]()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            self.results[i] = _Failed(exc)
        finally:
            TRAIN_HOOK.submit = None
            with self.cv:
                self.alive -= 1
                self.cv.notify_all()

    def run(self) -> list[Any]:
        threads = [threading.Thread(target=self._thread, args=(i,), daemon=True, name=f"lockstep-{i}")
                   for i in range(len(self.fns))]
        before = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with flush_denormals():
                for t in threads:
                    t.start()
                while True:
                    with self.cv:
                        while len(self.pending) < self.alive:
                            self.cv.wait()
                        if self.alive == 0:
                            break
                        batch, self.pending = self.pending, []
                    try:
                        train_together(batch, self.device, self.dtype)
                    except BaseException as exc:  # noqa: BLE001 - every waiting job fails with it
                        for r in batch:
                            r.error = exc
                    with self.cv:
                        for r in batch:
                            r.done = True
                        self.cv.notify_all()
                for t in threads:
                    t.join()
        finally:
            torch.set_num_threads(before)
        return self.results


def train_together(requests: Sequence[_Request], device: torch.device, dtype: torch.dtype) -> None:
    """Train every request (its ``Run.train`` call) in lockstep groups of one architecture and batch size."""
    groups: dict[tuple, list[_Request]] = {}
    for r in sorted(requests, key=lambda r: r.order):  # the order of the functions, not of the threads
        if r.epochs < 1:
            continue
        groups.setdefault((tuple(r.run.net.hidden), r.run.config.batch_size), []).append(r)
    for (hidden, batch_size), rs in groups.items():
        # an input width with many networks gets a group of its own (no zero columns to multiply);
        # the rest share one, padded to the widest
        by_width: dict[int, list[_Request]] = {}
        for r in rs:
            by_width.setdefault(r.run.net.input_dim, []).append(r)
        own = [g for g in by_width.values() if len(g) >= OWN_GROUP]
        rest = [r for g in by_width.values() if len(g) < OWN_GROUP for r in g]
        for g in own + ([rest] if rest else []):
            _Group(g, hidden, batch_size, device, dtype).train()


def _split(flat: np.ndarray, dims: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per layer (W (in, out), b (out,)) views of a flat vector in :class:`MLPKernel`'s layout."""
    out, o = [], 0
    for a, b in zip(dims[:-1], dims[1:]):
        out.append((flat[o : o + a * b].reshape(a, b), flat[o + a * b : o + a * b + b]))
        o += a * b + b
    return out


class _Group:
    """K networks of one architecture stepped together (see the module docstring)."""

    def __init__(self, requests: list[_Request], hidden: tuple[int, ...], batch_size: int,
                 device: torch.device, dtype: torch.dtype) -> None:
        # networks with equal Adam step counts next to each other: one fused Adam call per such run
        requests = sorted(requests, key=lambda r: (r.run.adam.step, r.order))
        self.reqs = requests
        self.device, self.dtype, self.B = device, dtype, batch_size
        K = len(requests)
        self.d_in = [r.run.net.input_dim for r in requests]
        self.dims = (max(self.d_in),) + tuple(hidden) + (1,)
        self.rows = [np.arange(len(r.data.states)) if r.rows is None else np.asarray(r.rows) for r in requests]
        # training inputs of every network, padded to the widest (zero columns) and stacked row-wise,
        # with one zero row at the end for the padding of a batch's unique states
        sizes = [len(x) for x in self.rows]
        self.offset = np.concatenate([[0], np.cumsum(sizes)])
        D = self.dims[0]
        X = np.zeros((self.offset[-1] + 1, D), np.float64)
        for k, r in enumerate(requests):
            X[self.offset[k] : self.offset[k + 1], : self.d_in[k]] = r.run.X[self.rows[k]]
        self.pad_row = int(self.offset[-1])
        self.X = torch.from_numpy(X).to(device=device, dtype=dtype)
        # the per-state values for the normaliser: (K, u_max) row indices into X (pad -> pad row)
        u_max = max(sizes)
        vr = np.full((K, u_max), self.pad_row, np.int64)
        vm = np.zeros((K, u_max), bool)
        for k in range(K):
            vr[k, : sizes[k]] = np.arange(self.offset[k], self.offset[k + 1])
            vm[k, : sizes[k]] = True
        self.value_rows = torch.from_numpy(vr).to(device)
        self.value_mask = torch.from_numpy(vm).to(device)
        self.nb = np.array([-(-r.data.n_tuples // batch_size) for r in requests], np.int64)
        self.total = self.nb * np.array([r.epochs for r in requests], np.int64)
        self.lr = np.array([r.run.config.lr for r in requests], np.float64)
        self.wd = np.array([r.run.config.weight_decay for r in requests], np.float64)
        self.lam = np.array([r.run.config.lam for r in requests], np.float64)
        self.every = np.array([r.run.config.normalise_every_epoch for r in requests], bool)
        self.step0 = np.array([r.run.adam.step for r in requests], np.int64)
        # stacked parameters, gradients and Adam moments: (K, P) in MLPKernel's layout per network
        P = sum(a * b + b for a, b in zip(self.dims[:-1], self.dims[1:]))
        state = np.zeros((3, K, P), np.float64)
        for k, r in enumerate(requests):
            dims_k = (self.d_in[k],) + self.dims[1:]
            for s, src in enumerate((r.run.kernel.theta, r.run.adam.m, r.run.adam.v)):
                for (W, b), (Wk, bk) in zip(_split(state[s, k], self.dims), _split(src, dims_k)):
                    W[: Wk.shape[0]] = Wk
                    b[...] = bk
        t = torch.from_numpy(state).to(device=device, dtype=dtype)
        self.theta, self.m, self.v = t[0].clone(), t[1].clone(), t[2].clone()
        self.grad = torch.zeros_like(self.theta)
        self._no_correction = torch.tensor(2.0**40, device=device)  # FusedAdam's trick: the kernel's own corrections are 1
        self.history: list[list[float]] = [[] for _ in requests]
        self.value_range = np.zeros(K)
        self.alive = np.arange(K)  # indices (into requests) of the networks still stepping
        nb_max, B2 = int(self.nb.max()), 2 * batch_size
        self.U = torch.full((K, nb_max, B2), self.pad_row, dtype=torch.int64, device=device)
        self.IA = torch.zeros((K, nb_max, batch_size), dtype=torch.int64, device=device)
        self.IB = torch.zeros_like(self.IA)
        self.A = torch.zeros((K, nb_max, batch_size), dtype=dtype, device=device)
        self.C = torch.zeros_like(self.A)
        self.SH = torch.zeros_like(self.A)
        self.Dlog = torch.zeros_like(self.A)
        self.n_unique = np.zeros((K, nb_max), np.int64)
        """Unique states of each network's batches this epoch (the rows beyond the largest are skipped)."""
        self.plans: list[Any] = [None] * K

    # ----- views of the stacked parameters ---------------------------------------------------
    def _layers(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        out, o = [], 0
        n = flat.shape[0]
        for a, b in zip(self.dims[:-1], self.dims[1:]):
            out.append((flat[:, o : o + a * b].view(n, a, b), flat[:, o + a * b : o + a * b + b]))
            o += a * b + b
        return out

    def _values(self, layers, idx: torch.Tensor) -> torch.Tensor:
        """(len(idx), u_max) values of networks ``idx`` (positions in the stack) on their training states."""
        x = self.X[self.value_rows[torch.as_tensor(self.alive[idx.cpu().numpy()], device=self.device)]]
        for W, b in layers[:-1]:
            x = leaky_relu(torch.baddbmm(b[idx].unsqueeze(1), x, W[idx]), LEAKY_SLOPE)
        W, b = layers[-1]
        return torch.nn.functional.softplus(torch.baddbmm(b[idx].unsqueeze(1), x, W[idx]).squeeze(-1))

    # ----- per-epoch plans ------------------------------------------------------------------------
    def _start_epochs(self, pos: np.ndarray, layers) -> None:
        """New epoch for the networks at stack positions ``pos``: normaliser, shuffle, batch plan."""
        ks = self.alive[pos]
        need = [p for p, k in zip(pos, ks) if self.every[k] or not self.history[k]]
        if need:
            idx = torch.as_tensor(np.asarray(need), device=self.device)
            vals = self._values(layers, idx)
            mask = self.value_mask[torch.as_tensor(self.alive[np.asarray(need)], device=self.device)]
            # the single trainer's normaliser: float32 values, min / max in float64
            v = vals.to(torch.float32).to(torch.float64)
            hi = torch.where(mask, v, -torch.inf).amax(1).cpu().numpy()
            lo = torch.where(mask, v, torch.inf).amin(1).cpu().numpy()
            for j, p in enumerate(need):
                self.value_range[self.alive[p]] = hi[j] - lo[j]
        B = self.B
        U, IA, IB, A, C, SH = [], [], [], [], [], []
        for k in ks:
            r = self.reqs[k]
            perm = r.run.rng.permutation(r.data.n_tuples)
            chunk = CHUNK_BATCHES * B  # as Run.train: the batches do not depend on the chunking
            parts = [plan_epoch(r.data, perm[c0 : c0 + chunk], B) for c0 in range(0, len(perm), chunk)]
            u = np.full((int(self.nb[k]), 2 * B), self.pad_row, np.int64)
            nb0 = 0
            self.n_unique[k] = 0
            for plan in parts:
                counts = np.diff(plan.starts)
                self.n_unique[k, nb0 : nb0 + plan.n_batches] = counts
                batch = np.repeat(np.arange(plan.n_batches), counts)
                col = np.arange(len(plan.unique)) - plan.starts[batch]
                u[nb0 + batch, col] = plan.unique + self.offset[k]
                nb0 += plan.n_batches
            cat = lambda f: np.concatenate([getattr(p, f) for p in parts])  # noqa: E731
            valid, is_eq, count = cat("valid"), cat("is_eq"), cat("count")
            scale = (1.0 / count)[:, None] * valid
            lam = self.lam[k]
            U.append(u)
            IA.append(cat("ia"))
            IB.append(cat("ib"))
            A.append(np.where(is_eq, 2 * lam, 1.0) * scale)
            C.append(np.where(is_eq, -lam, -1.0) * scale)
            SH.append((cat("offdiff") * self.value_range[k]).astype(np.float32))
            self.plans[k] = (valid, is_eq, count)
        n = int(self.nb[ks].max())
        kt = torch.as_tensor(ks, device=self.device)

        def put(dst: torch.Tensor, arrs: list[np.ndarray], dtype) -> None:
            buf = np.zeros((len(arrs), n) + arrs[0].shape[1:], dtype)
            if dst is self.U:
                buf[...] = self.pad_row
            for j, a in enumerate(arrs):
                buf[j, : len(a)] = a
            dst[kt, :n] = torch.from_numpy(buf).to(device=self.device, dtype=dst.dtype)

        put(self.U, U, np.int64)
        put(self.IA, IA, np.int64)
        put(self.IB, IB, np.int64)
        # the single trainer's float32 coefficients (A, C, shift), in this group's dtype
        put(self.A, [a.astype(np.float32) for a in A], np.float64)
        put(self.C, [c.astype(np.float32) for c in C], np.float64)
        put(self.SH, SH, np.float64)

    def _end_epochs(self, pos: np.ndarray) -> None:
        ks = self.alive[pos]
        D = self.Dlog[torch.as_tensor(ks, device=self.device)].to(torch.float32).cpu().numpy().astype(np.float64)
        for j, k in enumerate(ks):
            valid, is_eq, count = self.plans[k]
            nb = len(count)
            losses = tuple_losses(D[j, :nb], is_eq, float(self.reqs[k].run.config.lam))
            loss = float((np.where(valid, losses, 0.0).sum(1) / count).mean())
            self.history[k].append(loss)
            r = self.reqs[k]
            if r.progress is not None:
                r.progress({"phase": r.phase, "space": r.space, "epoch": len(self.history[k]), "epochs": r.epochs,
                            "loss": loss, "range": float(self.value_range[k])})

    # ----- the lockstep loop ----------------------------------------------------------------------
    def train(self) -> None:
        dev, dt = self.device, self.dtype
        t = 0
        while len(self.alive):
            ks = self.alive
            n = len(ks)
            layers = self._layers(self.theta)
            glayers = self._layers(self.grad)
            j = t % self.nb[ks]
            starting = np.flatnonzero(j == 0)
            if len(starting):
                self._start_epochs(starting, layers)
            kt = torch.as_tensor(ks, device=dev)
            jt = torch.as_tensor(j, device=dev)
            # forward on each network's unique batch states
            nu = int(self.n_unique[ks, j].max())  # rows beyond every network's unique states: padding only
            x = self.X.index_select(0, self.U[kt, jt, :nu].reshape(-1)).view(n, nu, -1)  # (n, nu, D)
            acts, pre = [x], []
            h = x
            for W, b in layers[:-1]:
                z = torch.baddbmm(b.unsqueeze(1), h, W)
                h = leaky_relu(z, LEAKY_SLOPE)
                acts.append(h)
                pre.append(z)
            W_last, b_last = layers[-1]
            z = torch.baddbmm(b_last.unsqueeze(1), h, W_last).squeeze(-1)  # (n, 2B)
            phi = torch.nn.functional.softplus(z)
            ia, ib = self.IA[kt, jt], self.IB[kt, jt]
            d = phi.gather(1, ia) - phi.gather(1, ib) + self.SH[kt, jt]
            self.Dlog[kt, jt] = d
            gd = self.A[kt, jt] * torch.sigmoid(d) + self.C[kt, jt]
            gz = torch.zeros_like(phi).scatter_add_(1, ia, gd).scatter_add_(1, ib, -gd)
            gz = gz * -torch.expm1(-phi)  # softplus' = sigmoid(z) = 1 - exp(-softplus(z))
            # backward
            gW, gb = glayers[-1]
            g = gz.unsqueeze(-1)  # (n, 2B, 1)
            gW.copy_(torch.bmm(acts[-1].transpose(1, 2), g))
            gb.copy_(g.sum(1))
            g = g * W_last.transpose(1, 2)  # (n, 2B, H)
            for layer in range(len(layers) - 2, -1, -1):
                g = leaky_relu_backward(g, pre[layer], LEAKY_SLOPE, False)
                gW, gb = glayers[layer]
                gW.copy_(torch.bmm(acts[layer].transpose(1, 2), g))
                gb.copy_(g.sum(1))
                if layer:
                    g = torch.bmm(g, layers[layer][0].transpose(1, 2))
            self._adam(ks, self.step0[ks] + t + 1)
            t += 1
            ending = np.flatnonzero((t % self.nb[ks]) == 0)
            if len(ending):
                self._end_epochs(ending)
            finished = np.flatnonzero(self.total[ks] <= t)
            if len(finished):
                self._finish(finished, t)

    def _adam(self, ks: np.ndarray, step: np.ndarray) -> None:
        """One Adam step of every network (torch's Adam with L2 weight decay, bias-corrected).

        Networks with equal step counts (contiguous in the stack), learning rate and weight decay take
        one call of torch's fused Adam kernel, with the bias corrections folded into lr and eps as in
        :class:`ferl.features.engine.FusedAdam`; otherwise the same formula per network, vectorised."""
        b1, b2, eps = 0.9, 0.999, 1e-8
        fused = getattr(torch, "_fused_adam_", None)
        cut = np.flatnonzero((np.diff(step) != 0) | (np.diff(self.lr[ks]) != 0) | (np.diff(self.wd[ks]) != 0)) + 1
        runs = list(zip(np.concatenate([[0], cut]), np.concatenate([cut, [len(ks)]])))
        if fused is not None:
            for a, b in runs:
                st = int(step[a])
                bc1, bc2s = 1 - b1**st, math.sqrt(1 - b2**st)
                fused([self.theta[a:b]], [self.grad[a:b]], [self.m[a:b]], [self.v[a:b]], [], [self._no_correction],
                      lr=float(self.lr[ks[a]]) * bc2s / bc1, beta1=b1, beta2=b2, weight_decay=float(self.wd[ks[a]]),
                      eps=eps * bc2s, amsgrad=False, maximize=False)
            return
        dev, dt = self.device, self.dtype
        bc1 = 1 - b1**step
        bc2s = np.sqrt(1 - b2**step)
        lr = torch.as_tensor(self.lr[ks] * bc2s / bc1, device=dev, dtype=dt).unsqueeze(1)
        ep = torch.as_tensor(eps * bc2s, device=dev, dtype=dt).unsqueeze(1)
        wd = torch.as_tensor(self.wd[ks], device=dev, dtype=dt).unsqueeze(1)
        g = self.grad.addcmul_(wd, self.theta)
        self.m.lerp_(g, 1 - b1)
        self.v.mul_(b2).addcmul_(g, g, value=1 - b2)
        self.theta.sub_(lr * self.m / (self.v.sqrt() + ep))

    def _finish(self, pos: np.ndarray, t: int) -> None:
        """Write the finished networks back into their runs and drop them from the stack."""
        state = torch.stack([self.theta[pos], self.m[pos], self.v[pos]]).to("cpu", torch.float64).numpy()
        for j, k in enumerate(self.alive[pos]):
            r = self.reqs[k]
            dims_k = (self.d_in[k],) + self.dims[1:]
            for s, dst in enumerate((r.run.kernel.theta, r.run.adam.m, r.run.adam.v)):
                for (W, b), (Wk, bk) in zip(_split(state[s, j], self.dims), _split(dst, dims_k)):
                    Wk[...] = W[: Wk.shape[0]]
                    bk[...] = b
            r.run.adam.step += t
            r.run.history.extend(self.history[k])
        keep = np.setdiff1d(np.arange(len(self.alive)), pos)
        kt = torch.as_tensor(keep, device=self.device)
        self.theta, self.m, self.v = self.theta[kt], self.m[kt], self.v[kt]
        self.grad = torch.zeros_like(self.theta)
        self.alive = self.alive[keep]
