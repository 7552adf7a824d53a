"""Intervals across seeds and the verdicts they reach: the one rule by which every comparison of
the book's tables is decided (:mod:`hevbook.experiments.tables`).

A cell's figure is the interquartile mean over its seeds with a 95 % stratified-bootstrap
interval (:mod:`hevbook.marl.stats`); a comparison is decided only by intervals that do not
overlap:

* ``reproduced``: the world-centric interval is better than each other frame's, whole;
* ``not reproduced``: some other frame's interval is better than the world-centric one, whole;
* ``inconclusive``: anything else (overlapping intervals, or a cell with fewer than
  :data:`MIN_SEEDS` finished seeds: with one or two runs an interval says nothing).
"""

from __future__ import annotations

import numpy as np

from ..marl.stats import probability_of_improvement, stratified_bootstrap_ci

#: the three verdicts a comparison can reach.
VERDICTS = ("reproduced", "not reproduced", "inconclusive")
#: fewest seeds of a cell for a verdict.
MIN_SEEDS = 3



def interval(scores, seed: int = 0) -> dict:
    """IQM and 95 % stratified-bootstrap interval of per-seed scores.

    Args:
        scores: one score per seed (``None`` entries are left out).
        seed: seeds the bootstrap.

    Returns:
        ``{"iqm", "low", "high", "n", "runs"}``, or ``None`` without any score.
    """
    scores = np.asarray([s for s in scores if s is not None], dtype=np.float64)
    if scores.size == 0:
        return None
    iqm, low, high = stratified_bootstrap_ci([scores], seed=seed)
    return {"iqm": float(iqm), "low": float(low), "high": float(high), "n": int(scores.size),
            "runs": scores.tolist()}


def better(a: dict, b: dict, higher_is_better: bool) -> bool:
    """Whether interval ``a`` is better than interval ``b``, whole (they do not overlap).

    Args:
        a: one cell's :func:`interval`.
        b: the other's.
        higher_is_better: ``True`` for IoU, ``False`` for episode length.
    """
    return a["low"] > b["high"] if higher_is_better else a["high"] < b["low"]


def compare(world: dict | None, others: list[dict | None], higher_is_better: bool) -> str:
    """The verdict of the world-centric interval against the other frames' (module docstring).

    Args:
        world: the world-centric cell's :func:`interval`.
        others: the other frames' intervals (``None`` for a cell without runs).
        higher_is_better: ``True`` for IoU, ``False`` for episode length.

    Returns:
        One of :data:`VERDICTS`.
    """
    cells = [world] + list(others)
    if not others or any(c is None or c["n"] < MIN_SEEDS for c in cells):
        return "inconclusive"

    if all(better(world, o, higher_is_better) for o in others):
        return "reproduced"
    if any(better(o, world, higher_is_better) for o in others):
        return "not reproduced"
    return "inconclusive"


def overall(verdicts: list[str]) -> str:
    """The verdict over several comparisons (the rows of a table): reproduced only if every one
    is, not reproduced if any one is not, else inconclusive.

    Args:
        verdicts: one of :data:`VERDICTS` per comparison.

    Returns:
        One of :data:`VERDICTS` (``"inconclusive"`` for no verdicts).
    """
    if verdicts and all(v == "reproduced" for v in verdicts):
        return "reproduced"
    if "not reproduced" in verdicts:
        return "not reproduced"
    return "inconclusive"


def explain(world: dict | None, others: dict, higher_is_better: bool) -> str:
    """Why :func:`compare` gives its verdict, in a few words.

    Args:
        world: the world-centric cell's :func:`interval`.
        others: ``{name: interval or None}`` of what it is compared with (frames, the prior).
        higher_is_better: ``True`` for IoU, ``False`` for episode length.

    Returns:
        A phrase: what is missing, which intervals overlap, or which side wins whole.
    """
    cells = {"world": world, **others}
    missing = [n for n, c in cells.items() if c is None]
    if missing:
        return "no runs yet: " + ", ".join(missing)
    few = [f"{n} {c['n']}" for n, c in cells.items() if c["n"] < MIN_SEEDS]
    if few:
        return f"seeds below the {MIN_SEEDS} needed: " + ", ".join(few)

    verdict = compare(world, list(others.values()), higher_is_better)
    if verdict == "reproduced":
        return "the world-centric interval is better than " + ", ".join(others) + ", whole"
    if verdict == "not reproduced":
        return ", ".join(n for n, c in others.items() if better(c, world, higher_is_better)) + \
            " better than world-centric, whole intervals apart"
    return "the world-centric interval overlaps " + ", ".join(
        n for n, c in others.items() if not better(world, c, higher_is_better))


def p_improvement(a: dict | None, b: dict | None, higher_is_better: bool) -> float | None:
    """The probability that a seed of cell ``a`` scores better than a seed of cell ``b``
    (:func:`hevbook.marl.stats.probability_of_improvement`).

    Args:
        a: one cell's :func:`interval`.
        b: the other's.
        higher_is_better: ``True`` for IoU, ``False`` for episode length.

    Returns:
        The probability, or ``None`` where a cell has no runs.
    """
    if a is None or b is None:
        return None
    x, y = np.asarray(a["runs"]), np.asarray(b["runs"])
    if not higher_is_better:
        x, y = -x, -y
    return float(probability_of_improvement([x], [y]))
