"""Sound reporting of RL results (:ref:`design notes <design-reporting>`; Agarwal et al. 2021, "Deep
RL at the
Edge of the Statistical Precipice"), in numpy and scipy.

The paper reports one trained policy per cell and drops the episodes that timed out. We report,
per (env, frame):

* per policy, over fixed evaluation episodes: the success rate, the episode length with timeouts
  counted at the limit, and the paper-style mean +- sd over successful episodes only
  (:func:`episode_summary`);
* across training seeds: the interquartile mean (:func:`interquartile_mean`) with a 95 %
  stratified-bootstrap interval (:func:`stratified_bootstrap_ci`), and the probability that one
  method improves on another (:func:`probability_of_improvement`).

Scores are given as a list of 1-d arrays, one per *task* (an env, say), each holding one score
per training run; tasks may have different numbers of runs. The bootstrap resamples runs with
replacement within each task (stratified), so every resample keeps the design of the study.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy import stats as _scipy_stats


def _tasks(scores) -> list[np.ndarray]:
    """Scores as a list of finite 1-d float arrays, one per task."""
    if isinstance(scores, np.ndarray) and scores.ndim == 1:
        scores = [scores]
    tasks = [np.asarray(t, dtype=np.float64).reshape(-1) for t in scores]
    if not tasks or any(t.size == 0 for t in tasks):
        raise ValueError(f"scores need at least one task with at least one run, got task sizes "
                         f"{[t.size for t in tasks]}")
    for i, t in enumerate(tasks):
        if not np.isfinite(t).all():
            raise ValueError(f"scores of task {i} are not all finite: {t.tolist()}")
    return tasks


def interquartile_mean(scores) -> float:
    """The mean of the middle 50 % of all scores (25 % trimmed from each end), pooled over tasks.

    Args:
        scores: one array of run scores per task, or one 1-d array.

    Returns:
        The interquartile mean; for fewer than 4 scores, where nothing can be trimmed, the mean.

    Raises:
        ValueError: for empty or non-finite scores.
    """
    pooled = np.concatenate(_tasks(scores))
    return float(_scipy_stats.trim_mean(pooled, 0.25))


def stratified_bootstrap_ci(scores, statistic: Callable = interquartile_mean,
                            confidence: float = 0.95, n_resamples: int = 2000,
                            seed: int = 0) -> tuple[float, float, float]:
    """A percentile confidence interval of ``statistic`` by the stratified bootstrap.

    Args:
        scores: one array of run scores per task, or one 1-d array.
        statistic: maps a list of per-task arrays to a number (default: the IQM).
        confidence: the interval's coverage, in (0, 1).
        n_resamples: bootstrap resamples.
        seed: seeds the resampling, so the same call gives the same interval.

    Returns:
        ``(estimate, low, high)``: the statistic of the data and the interval's ends.

    Raises:
        ValueError: for empty or non-finite scores, a confidence outside (0, 1) or fewer than
            100 resamples.
    """
    tasks = _tasks(scores)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if int(n_resamples) < 100:
        raise ValueError(f"n_resamples must be at least 100, got {n_resamples!r}")
    rng = np.random.default_rng(seed)
    n = int(n_resamples)
    if statistic is interquartile_mean:  # all resamples at once: one row each
        pooled = np.concatenate([t[rng.integers(0, t.size, size=(n, t.size))] for t in tasks],
                                axis=1)
        draws = _scipy_stats.trim_mean(pooled, 0.25, axis=1)
    else:
        draws = np.empty(n)
        for b in range(n):
            draws[b] = statistic([t[rng.integers(0, t.size, size=t.size)] for t in tasks])
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(draws, [alpha, 1.0 - alpha])
    return float(statistic(tasks)), float(low), float(high)


def probability_of_improvement(x, y) -> float:
    """P(X > Y): the chance that a run of method X scores higher than a run of method Y on the
    same task, ties counted half, averaged over tasks (the Mann-Whitney U statistic / (n m)).

    Args:
        x, y: one array of run scores per task for each method, tasks in the same order.

    Returns:
        A probability in [0, 1]; 0.5 means no difference.

    Raises:
        ValueError: for empty or non-finite scores or different numbers of tasks.
    """
    xs, ys = _tasks(x), _tasks(y)
    if len(xs) != len(ys):
        raise ValueError(f"x has {len(xs)} tasks and y has {len(ys)}; they must match")
    per_task = []
    for a, b in zip(xs, ys):
        greater = (a[:, None] > b[None, :]).mean()
        ties = (a[:, None] == b[None, :]).mean()
        per_task.append(greater + 0.5 * ties)
    return float(np.mean(per_task))


def episode_summary(lengths: Sequence[float], successes: Sequence[bool], limit: float,
                    unit: float = 1.0) -> dict:
    """Episode-level figures of one policy over its evaluation episodes.

    Args:
        lengths: episode lengths (decisions); a timed-out episode has the limit's length.
        successes: whether each episode finished the task.
        limit: the step limit, at which timeouts are counted.
        unit: divide lengths by this for the reported figures (1 for decisions; the paper's Push
            Block unit is physics steps / 10, that is decisions / 2, so ``unit=2``).

    Returns:
        ``{"episodes", "success_rate", "length_mean", "length_sd"}`` with timeouts at the limit,
        and ``"paper_mean", "paper_sd"`` over successful episodes only (``nan`` when none).

    Raises:
        ValueError: for mismatched lengths, no episodes, lengths above the limit, or a
            non-positive unit.
    """
    lengths = np.asarray(lengths, dtype=np.float64)
    successes = np.asarray(successes, dtype=bool)
    if lengths.size == 0 or lengths.shape != successes.shape:
        raise ValueError(f"need one success flag per episode and at least one episode, got "
                         f"{lengths.size} lengths and {successes.size} flags")
    if (lengths > limit).any() or (lengths < 0).any():
        raise ValueError(f"episode lengths must lie in [0, {limit}], got min {lengths.min()} and "
                         f"max {lengths.max()}")
    if not unit > 0:
        raise ValueError(f"unit must be positive, got {unit!r}")
    counted = np.where(successes, lengths, float(limit)) / unit
    ok = lengths[successes] / unit
    return {
        "episodes": int(lengths.size),
        "success_rate": float(successes.mean()),
        "length_mean": float(counted.mean()),
        "length_sd": float(counted.std(ddof=1)) if counted.size > 1 else 0.0,
        "paper_mean": float(ok.mean()) if ok.size else float("nan"),
        "paper_sd": float(ok.std(ddof=1)) if ok.size > 1 else float("nan"),
    }
