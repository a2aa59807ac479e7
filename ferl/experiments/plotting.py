"""Plotting helpers in the style of the paper's result figures (Fig. 7, App. B.3, Sec. 6-7).

One panel per feature / task: the metric's mean over seeds with standard-error bars against the
amount of data N (orange), a random baseline in grey. Built on matplotlib's object API with the
Agg canvas (no pyplot, no global state, works headless), so experiments can call it from worker
processes and tests.

Typical use::

    fig, axes = panel_grid(len(features), ncols=6, title="MSE_norm vs N")
    for ax, f in zip(axes, features):
        plot_curve(ax, ns, samples_by_n[f], label="FERL")
        plot_random(ax, ns, random_samples[f])
        style_panel(ax, f, xlabel="N", ylabel="MSE_norm")
    save_figure(fig, out / "mse.png")
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np

ORANGE = "#ee7733"
"""The paper's colour for FERL."""
YELLOW = "#ddaa33"
"""A second method (the paper's user-study 'User' bars)."""
BLUE = "#0077bb"
"""A third method (e.g. ME-IRL in our comparisons)."""
GREY = "#999999"
"""Random baseline."""
PALETTE = (ORANGE, BLUE, YELLOW, "#009988", "#cc3311", "#ee3377", "#33bbee")


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for fewer than two finite values); NaNs are ignored."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    se = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
    return float(v.mean()), se


def panel_grid(n_panels: int, ncols: int = 3, panel_size: tuple[float, float] = (2.6, 2.2),
               title: str | None = None, sharey: bool = False):
    """A figure with ``n_panels`` axes in rows of ``ncols`` (unused cells hidden): (fig, axes list)."""
    from matplotlib.figure import Figure

    if n_panels < 1:
        raise ValueError(f"n_panels: expected at least 1, got {n_panels}")
    ncols = max(1, min(ncols, n_panels))
    nrows = -(-n_panels // ncols)
    fig = Figure(figsize=(panel_size[0] * ncols, panel_size[1] * nrows + (0.4 if title else 0.0)))
    axes = fig.subplots(nrows, ncols, squeeze=False, sharey=sharey).reshape(-1)
    for ax in axes[n_panels:]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig, list(axes[:n_panels])


def plot_curve(ax, x: Sequence[float], samples: Sequence[Sequence[float]], label: str | None = None,
               color: str = ORANGE, marker: str = "o") -> None:
    """Mean +- standard error of ``samples[i]`` (values over seeds) at each ``x[i]``."""
    stats = np.array([mean_se(s) for s in samples])
    if len(stats) == 0:
        return
    ax.errorbar(np.asarray(x, dtype=float), stats[:, 0], yerr=stats[:, 1], color=color, marker=marker,
                markersize=3.5, linewidth=1.4, capsize=2.5, label=label)


def plot_random(ax, x: Sequence[float], samples: Sequence[float], label: str = "random") -> None:
    """The random baseline: a grey line at its mean with a band of +- one standard error."""
    m, se = mean_se(samples)
    if not np.isfinite(m):
        return
    x = np.asarray(x, dtype=float)
    lo, hi = (x.min(), x.max()) if len(x) else (0.0, 1.0)
    ax.hlines(m, lo, hi, colors=GREY, linewidth=1.4, label=label)
    ax.fill_between([lo, hi], [m - se] * 2, [m + se] * 2, color=GREY, alpha=0.25, linewidth=0)


def plot_bars(ax, labels: Sequence[str], samples: Sequence[Sequence[float]],
              colors: Sequence[str] | None = None) -> None:
    """One bar per label: the mean of its samples with a standard-error bar (the paper's bar plots)."""
    stats = np.array([mean_se(s) for s in samples])
    colors = list(colors) if colors is not None else [PALETTE[i % len(PALETTE)] for i in range(len(labels))]
    ax.bar(range(len(labels)), stats[:, 0], yerr=stats[:, 1], color=colors, capsize=3)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=7)


def style_panel(ax, title: str, xlabel: str | None = None, ylabel: str | None = None,
                integer_x: bool = True, ylim: tuple[float, float] | None = None) -> None:
    """Title, labels, light grid, small fonts; integer ticks on x."""
    ax.set_title(title, fontsize=9)
    if xlabel:
        ax.set_xlabel(xlabel, fontsize=8)
    if ylabel:
        ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, alpha=0.3, linewidth=0.5)
    if integer_x:
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if ylim is not None:
        ax.set_ylim(*ylim)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def save_figure(fig, path: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` as PNG (or by the suffix) with the Agg canvas; creates the folder."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    return path


Method = tuple[str, str, str]
"""(method key, label, colour) of one curve or bar of the reward experiments' figures."""
Values = Callable[[str, str, str, int], Sequence[float]]
"""``values(task, method, metric, N)`` -> the metric's values over seeds."""


def reward_accuracy_figure(path: str | Path, tasks: Sequence[str], titles: dict[str, str], methods: Sequence[Method],
                           values: Values, n_values: Callable[[str, str], Sequence[int]], xlabel: str) -> Path:
    """Reward Accuracy (MSE to the GT reward) vs N, one panel per task (``n_values(task, method)``: its Ns)."""
    fig, axes = panel_grid(len(tasks), ncols=3, panel_size=(3.4, 2.8), title="Reward Accuracy: MSE to the GT reward")
    for ax, task in zip(axes, tasks):
        for m, label, color in methods:
            ns = n_values(task, m)
            plot_curve(ax, ns, [values(task, m, "reward_accuracy", n) for n in ns], label=label, color=color)
        style_panel(ax, titles[task], xlabel=xlabel, ylabel="MSE")
    axes[0].legend(fontsize=7)
    return save_figure(fig, path)


def method_bars_figure(path: str | Path, tasks: Sequence[str], titles: dict[str, str], methods: Sequence[Method],
                       values: Values, metric: str, n: int, title: str, ylabel: str | None = None,
                       reference: float | None = None, fit_ylim: bool = False) -> Path:
    """One bar per method of ``metric`` at N = ``n``, one panel per task; ``reference``: a dashed line
    (e.g. 1 = the ground truth's Behavior Accuracy), ``fit_ylim``: the y range fitted around it."""
    fig, axes = panel_grid(len(tasks), ncols=3, panel_size=(2.4, 2.6), title=title)
    for ax, task in zip(axes, tasks):
        samples = [values(task, m, metric, n) for m, _, _ in methods]
        plot_bars(ax, [label for _, label, _ in methods], samples, colors=[c for _, _, c in methods])
        if reference is not None:
            ax.axhline(reference, color="k", linewidth=0.8, linestyle="--")
            flat = [v for s in samples for v in s]
            if fit_ylim and flat:
                ax.set_ylim(min(0.95, min(flat) - 0.02), max(flat) + 0.05)
        style_panel(ax, titles[task], ylabel=ylabel, integer_x=False)
    return save_figure(fig, path)
