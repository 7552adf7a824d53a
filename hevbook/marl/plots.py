"""Plots of training runs: learning curves across seeds and final-performance intervals.

Curves follow Agarwal et al. (2021): at each point of a common grid of agent steps, the
interquartile mean over the training runs, with a 95 % stratified-bootstrap band. Each run's
log is read with :func:`read_log` (the ``log.csv`` of
:func:`~hevbook.marl.poca.train.train_poca`) and interpolated onto the grid, so runs of different
lengths or update sizes line up.
"""

from __future__ import annotations

import csv
import os
from typing import Sequence

import numpy as np

from .stats import interquartile_mean, stratified_bootstrap_ci


def read_log(path: str) -> dict[str, np.ndarray]:
    """A run's ``log.csv`` as columns (numbers where they parse, NaN where blank).

    Args:
        path: the CSV file, or a run directory holding ``log.csv``.

    Returns:
        Column name -> array.

    Raises:
        FileNotFoundError: no log there.
    """
    if os.path.isdir(path):
        path = os.path.join(path, "log.csv")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for key in (rows[0].keys() if rows else ()):
        values = [r[key] for r in rows]
        try:
            out[key] = np.array([float(v) if v != "" else np.nan for v in values])
        except ValueError:
            out[key] = np.array(values)
    return out


def curve_band(logs: Sequence[dict], key: str, x: str = "agent_steps", points: int = 50,
               seed: int = 0) -> dict[str, np.ndarray]:
    """IQM and 95 % bootstrap band of ``key`` across runs on a common grid of ``x``.

    Args:
        logs: one :func:`read_log` dict per run.
        key: the column to summarise (``"delivered"``, ``"success"``, ...).
        x: the column of the grid.
        points: grid points, from the largest first ``x`` to the smallest last one.
        seed: seeds the bootstrap.

    Returns:
        ``{"x", "iqm", "low", "high"}``; NaN where fewer than one run has a value.

    Raises:
        ValueError: no runs, or runs that do not overlap in ``x``.
    """
    if not logs:
        raise ValueError("curve_band needs at least one run")
    lo = max(float(np.nanmin(log[x])) for log in logs)
    hi = min(float(np.nanmax(log[x])) for log in logs)
    if not hi > lo:
        raise ValueError(f"the runs do not overlap in {x}: from {lo} to {hi}")
    grid = np.linspace(lo, hi, points)
    per_run = []
    for log in logs:
        ok = np.isfinite(log[key])
        per_run.append(np.interp(grid, log[x][ok], log[key][ok]) if ok.sum() >= 2
                       else np.full(points, np.nan))
    per_run = np.array(per_run)
    iqm, low, high = (np.full(points, np.nan) for _ in range(3))
    for k in range(points):
        values = per_run[:, k][np.isfinite(per_run[:, k])]
        if values.size:
            iqm[k] = interquartile_mean(values)
            if values.size > 1:
                _, low[k], high[k] = stratified_bootstrap_ci([values], n_resamples=200,
                                                             seed=seed)
            else:
                low[k] = high[k] = values[0]
    return {"x": grid, "iqm": iqm, "low": low, "high": high}


def plot_learning_curves(groups: dict[str, Sequence[dict]], key: str = "delivered",
                         x: str = "agent_steps", ax=None, ylabel: str | None = None):
    """One IQM curve with its band per group of runs (a method, a frame, ...).

    Args:
        groups: label -> the :func:`read_log` dicts of its runs.
        key: the column plotted.
        x: the column of the horizontal axis.
        ax: a matplotlib axes (a new figure when ``None``).
        ylabel: the vertical axis' label (default: ``key``).

    Returns:
        The axes.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.2))
    for label, logs in groups.items():
        band = curve_band(list(logs), key, x)
        line, = ax.plot(band["x"], band["iqm"], lw=1.4, label=f"{label} ({len(logs)} runs)")
        ax.fill_between(band["x"], band["low"], band["high"], color=line.get_color(),
                        alpha=0.2, lw=0)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel(ylabel or key)
    ax.legend()  # the rc font size: at the page's width (hevbook.render.figures) it is legible
    return ax


def plot_intervals(groups: dict[str, Sequence[float]], ax=None, xlabel: str = "score"):
    """IQM and 95 % stratified-bootstrap interval of one final score per run, per group.

    Args:
        groups: label -> one score per training run.
        ax: a matplotlib axes (a new figure when ``None``).
        xlabel: the horizontal axis' label.

    Returns:
        The axes.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 0.5 + 0.4 * len(groups)))
    for k, (label, scores) in enumerate(groups.items()):
        estimate, low, high = stratified_bootstrap_ci([np.asarray(scores, dtype=float)])
        ax.plot([low, high], [k, k], lw=6, alpha=0.4, solid_capstyle="butt")
        ax.plot([estimate], [k], "k|", ms=14)
    ax.set_yticks(range(len(groups)), list(groups))
    ax.set_xlabel(xlabel)
    return ax
