"""Batched bound-constrained minimisers for many independent small problems at once.

``fun(x, idx)`` returns the objectives (n,) of the problems ``idx`` (n,) at points ``x`` (n, D);
problems never interact, so every step, line search and convergence test is per problem (a
problem's result does not depend on the batch it is solved in, up to floating-point rounding).
Both minimisers keep the best point seen per problem, so the returned history is non-increasing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

Objective = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class OptimResult:
    """Best point and objective per problem, and the best objective after each iteration."""

    x: torch.Tensor  # (N, D)
    f: torch.Tensor  # (N,)
    history: torch.Tensor  # (N, iterations)
    initial: torch.Tensor  # (N,)
    evaluations: int  # objective evaluations of single problems (a cost measure)


def _project(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    return torch.maximum(torch.minimum(x, hi), lo)


def _value_and_grad(fun: Objective, x: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        f = fun(xg, idx)
        (g,) = torch.autograd.grad(f.sum(), xg)
    return f.detach(), g


def _value(fun: Objective, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return fun(x, idx)


def lbfgs(fun: Objective, x0: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, iterations: int, *,
          memory: int = 8, max_step: float = 0.5, first_step: float = 0.05, max_backtracks: int = 4,
          c1: float = 1e-4, tol: float = 1e-9, stall_window: int = 0, stall_tol: float = 0.0,
          prune: Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> OptimResult:
    """Projected L-BFGS with a backtracking (Armijo) line search, batched over problems.

    Bounds ``lo``/``hi`` (D,) are enforced by projection; variables held at a bound by the gradient
    are left out of the quasi-Newton direction (a simple active set, as in L-BFGS-B). A step moves
    no variable by more than a per-problem radius (at most ``max_step``; doubled after a full step,
    set to the accepted step after backtracking, so that kinks of the objective cost few trials).
    The first step (and any after a reset) is steepest descent moving the largest variable by
    ``first_step``. When the full step fails the Armijo test, the steps 2^-1 .. 2^-max_backtracks
    of every such problem are evaluated in one batch and the longest acceptable one is taken.
    A problem whose line search fails is reset; after three failures in a row, or a decrease below
    ``tol`` (relative), it is converged and no longer evaluated. ``prune(iteration, f, running) ->
    running`` may stop further problems. ``stall_window`` > 0: a problem whose objective decreased by
    at most ``stall_tol * (1 + |f|)`` over its last ``stall_window`` iterations has stalled and is
    converged too (each problem on its own, so a result does not depend on the batch).
    """
    n, d = x0.shape
    dev = x0.device
    x = _project(x0.detach().clone(), lo, hi)
    everyone = torch.arange(n, device=dev)
    f, g = _value_and_grad(fun, x, everyone)
    evaluations = n
    initial = f.clone()
    history = torch.empty((n, iterations), dtype=f.dtype, device=dev)
    s_hist: list[torch.Tensor] = []
    y_hist: list[torch.Tensor] = []
    rho_hist: list[torch.Tensor] = []
    gamma = torch.zeros(n, dtype=x.dtype, device=dev)
    pairs = torch.zeros(n, dtype=torch.long, device=dev)
    failures = torch.zeros(n, dtype=torch.long, device=dev)
    running = torch.isfinite(f)
    radius = torch.full((n,), float(max_step), dtype=x.dtype, device=dev)  # largest joint change of the next step
    for it in range(iterations):
        idx = running.nonzero().flatten()
        if len(idx) == 0:
            history[:, it:] = f[:, None]
            break
        xi, gi = x[idx], g[idx]
        held = ((xi <= lo) & (gi > 0)) | ((xi >= hi) & (gi < 0))
        gm = gi.masked_fill(held, 0.0)
        # two-loop recursion (pairs with rho = 0 are switched off)
        qv = gm.clone()
        alphas = []
        for s_k, y_k, r_k in zip(reversed(s_hist), reversed(y_hist), reversed(rho_hist)):
            a = r_k[idx] * (s_k[idx] * qv).sum(1)
            qv = qv - a[:, None] * y_k[idx]
            alphas.append(a)
        r = gamma[idx, None] * qv
        for (s_k, y_k, r_k), a in zip(zip(s_hist, y_hist, rho_hist), reversed(alphas)):
            b = r_k[idx] * (y_k[idx] * r).sum(1)
            r = r + s_k[idx] * (a - b)[:, None]
        direction = (-r).masked_fill(held, 0.0)
        steepest = -gm * (first_step / gm.abs().amax(1).clamp(min=1e-300))[:, None]
        slope = (gm * direction).sum(1)
        use_steepest = (pairs[idx] == 0) | ~(slope < 0) | ~torch.isfinite(slope)
        direction = torch.where(use_steepest[:, None], steepest, direction)
        big = direction.abs().amax(1)
        direction = direction * torch.clamp(radius[idx] / big.clamp(min=1e-300), max=1.0)[:, None]
        # backtracking line search on the projected path
        fi = f[idx]
        xt = _project(xi + direction, lo, hi)
        ft, gt = _value_and_grad(fun, xt, idx)
        evaluations += len(idx)
        ok = torch.isfinite(ft) & (ft <= fi + c1 * (gi * (xt - xi)).sum(1))
        first_ok = ok.clone()
        pend = (~ok).nonzero().flatten()
        # backtracking alpha = 2^-1 .. 2^-max_backtracks: the longest acceptable step, or (none
        # acceptable) the shortest. Tried one step length at a time for the problems still pending
        # (the same choice as trying all at once, with fewer evaluations).
        alpha = 1.0
        for _ in range(max_backtracks):
            if not len(pend):
                break
            alpha *= 0.5
            xp = _project(xi[pend] + alpha * direction[pend], lo, hi)
            fp = _value(fun, xp, idx[pend])
            evaluations += len(pend)
            okp = torch.isfinite(fp) & (fp <= fi[pend] + c1 * (gi[pend] * (xp - xi[pend])).sum(1))
            xt[pend], ft[pend], ok[pend] = xp, fp, okp
            pend = pend[~okp]
        # adapt the step radius: grow after a full step, shrink to what the line search accepted
        taken = (xt - xi).abs().amax(1)
        radius[idx] = torch.where(first_ok, (2.0 * radius[idx]).clamp(max=max_step),
                                  torch.where(ok, taken.clamp(min=1e-6), 0.25 * radius[idx]))
        late = (ok & ~first_ok).nonzero().flatten()
        if len(late):
            ft[late], gt[late] = _value_and_grad(fun, xt[late], idx[late])
            evaluations += len(late)
        # curvature pair
        s_new = torch.where(ok[:, None], xt - xi, torch.zeros_like(xi))
        y_new = torch.where(ok[:, None], (gt - gi).masked_fill(held, 0.0), torch.zeros_like(xi))
        sy = (s_new * y_new).sum(1)
        valid = ok & (sy > 1e-12 * (s_new * s_new).sum(1).clamp(min=1e-300).sqrt())
        def full(v: torch.Tensor) -> torch.Tensor:  # (len(idx), ...) -> (n, ...), zeros elsewhere
            return torch.zeros((n,) + v.shape[1:], dtype=v.dtype, device=dev).index_copy(0, idx, v)

        s_hist.append(full(s_new))
        y_hist.append(full(y_new))
        rho_hist.append(full(torch.where(valid, 1.0 / sy.clamp(min=1e-300), torch.zeros_like(sy))))
        if len(s_hist) > memory:
            s_hist.pop(0), y_hist.pop(0), rho_hist.pop(0)
        yy = (y_new * y_new).sum(1)
        gamma[idx] = torch.where(valid, sy / yy.clamp(min=1e-300), gamma[idx])
        pairs[idx] = torch.where(valid, pairs[idx] + 1, pairs[idx])
        failed = idx[~ok]
        if len(failed):  # reset the memory of problems whose line search failed
            for r_k in rho_hist:
                r_k[failed] = 0.0
            pairs[failed] = 0
        decrease = torch.where(ok, fi - ft, torch.zeros_like(fi))
        failures[idx] = torch.where(ok, torch.zeros_like(failures[idx]), failures[idx] + 1)
        x[idx] = torch.where(ok[:, None], xt, xi)
        f[idx] = torch.where(ok, ft, fi)
        g[idx] = torch.where(ok[:, None], gt, gi)
        done = (failures[idx] >= 3) | (ok & (decrease <= tol * (1.0 + fi.abs())) & ~use_steepest)
        if stall_window > 0 and it >= stall_window:
            before = history[idx, it - stall_window]
            done = done | (before - f[idx] <= stall_tol * (1.0 + f[idx].abs()))
        running[idx[done]] = False
        if prune is not None:
            running = prune(it, f, running)
        history[:, it] = f
    return OptimResult(x=x, f=f, history=history, initial=initial, evaluations=evaluations)


def adam(fun: Objective, x0: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, iterations: int, *,
         lr: float = 0.1, lr_final: float = 0.02) -> OptimResult:
    """Projected Adam with a cosine step-size decay, keeping the best iterate per problem."""
    n = x0.shape[0]
    everyone = torch.arange(n, device=x0.device)
    x = _project(x0.detach().clone(), lo, hi).requires_grad_(True)
    f, g = _value_and_grad(fun, x.detach(), everyone)
    best_f, best_x = f.clone(), x.detach().clone()
    initial = f.clone()
    history = torch.empty((n, iterations), dtype=f.dtype, device=x0.device)
    opt = torch.optim.Adam([x], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(iterations, 1), eta_min=lr * lr_final)
    for it in range(iterations):
        x.grad = g
        opt.step()
        sched.step()
        with torch.no_grad():
            x.copy_(_project(x, lo, hi))
        if it < iterations - 1:
            f, g = _value_and_grad(fun, x.detach(), everyone)
        else:
            f = _value(fun, x.detach(), everyone)
        better = f < best_f
        best_f = torch.where(better, f, best_f)
        best_x = torch.where(better[:, None], x.detach(), best_x)
        history[:, it] = best_f
    return OptimResult(x=best_x, f=best_f, history=history, initial=initial, evaluations=n * (iterations + 1))
