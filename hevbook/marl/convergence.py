"""When a team has finished learning, and how fast it got there.

A comparison of frames is about trained teams: the episode length and success of a team that has
stopped improving. A run that stops on a fixed budget, with its learning rate decayed to zero,
compares how fast the frames learn instead. This module separates the two:

* :class:`ConvergenceRule` says whether a run's training success has gone flat: a line fitted to
  the success over the last ``window`` of the run (by agent steps) changes by at most
  ``tolerance`` across it, or the success is at least ``solved``. A flat line counts only where
  the rows cover the whole window: a curriculum stage that began inside it has only begun to
  learn its task, and its first, level stretch near zero is not a plateau.
  :func:`~hevbook.marl.poca.train.train_poca` trains on past its nominal steps, at the schedule's
  final values (a constant tail), until the rule holds or a cap is reached.
* :func:`steps_to_success` is the learning speed: the agent steps at which the training success
  first reaches a threshold, over a full window of episodes.

Both read the rows of a run's ``log.csv`` (one per update: ``agent_steps`` and ``success``, the
success rate of the last finished episodes).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class ConvergenceRule:
    """The rule that a run's training success has gone flat.

    Attributes:
        window: the share of the run, counted in agent steps back from its last update, that
            the line is fitted over (in (0, 1)).
        tolerance: the most the fitted line may change across the window, in success rate.
        solved: a success (the mean over the window) at which the run counts as converged
            whatever its slope.
        min_rows: the fewest updates in the window for a fit; fewer never converge.
    """

    # the last 40 %, not a fifth: each row's success is the mean of the last 100 episodes
    # (sd about 0.05), and a line over a fifth of a Push Block coop run swung between +0.035
    # and +0.22 while the team climbed from 0.34 to 0.59 (book/design_notes, "training until
    # flat"); checked after every update, it let two rising runs stop at its first dip
    window: float = 0.4
    tolerance: float = 0.02
    solved: float = 0.95
    min_rows: int = 5

    def __post_init__(self):
        for name, low, high in (("window", 0.0, 1.0), ("tolerance", 0.0, 1.0),
                                ("solved", 0.0, 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not low < value <= high:
                raise ValueError(f"{name} must be a number in ({low:g}, {high:g}], "
                                 f"got {value!r}")
        if self.window >= 1.0:
            raise ValueError(f"window must be below 1, got {self.window!r}")
        if isinstance(self.min_rows, bool) or not isinstance(self.min_rows, int) \
                or self.min_rows < 2:
            raise ValueError(f"min_rows must be an integer of at least 2, got "
                             f"{self.min_rows!r}")

    def to_json(self) -> str:
        """The rule as JSON (for the run directory)."""
        return json.dumps(asdict(self), sort_keys=True)

    def check(self, rows: list[dict]) -> dict:
        """Whether the run of these log rows has converged.

        Args:
            rows: log rows in order, each with ``agent_steps`` and ``success`` (rows whose
                success is not a number, before any episode finished, are skipped).

        Returns:
            ``{"converged": bool, "why": "flat" | "solved" | "rising" | "falling" |
            "too recent" | "too few updates", "change": fitted change across the window
            (``nan`` without a fit), "success": mean success over the window, "window_rows":
            n}``. ``"too recent"``: the line is level, but the rows begin inside the window
            (the stage they are of began there), so it is not yet a plateau.
        """
        fit = window_change(rows, "success", self.window)
        out = {"converged": False, "why": "too few updates", "change": math.nan,
               "success": fit["mean"], "window_rows": fit["rows"]}
        if fit["rows"] < self.min_rows or math.isnan(fit["change"]):
            return out
        out["change"] = fit["change"]
        mean = fit["mean"]
        if mean >= self.solved:
            out.update(converged=True, why="solved")
        elif abs(out["change"]) <= self.tolerance:
            # the rows' stage began an update before its first row (a run without a curriculum
            # at 0); a stage that began after the window's start has not filled it
            first, second = (float(r["agent_steps"]) for r in rows[:2])
            if first - (second - first) > fit["start"]:
                out["why"] = "too recent"
            else:
                out.update(converged=True, why="flat")
        else:
            out["why"] = "rising" if out["change"] > 0 else "falling"
        return out


def window_change(rows: list[dict], key: str, window: float) -> dict:
    """A line fitted to one logged quantity over the last ``window`` of a run, by agent steps:
    how much it still changed there. :class:`ConvergenceRule` reads the success this way; the
    fair Table 3 reads the episode length too, which the rule does not judge.

    Args:
        rows: log rows in order, each with ``agent_steps`` and ``key`` (rows whose ``key`` is
            not a number are skipped).
        key: the quantity, e.g. ``"success"`` or ``"length"``.
        window: the share of the run, counted in agent steps back from its last row, in (0, 1).

    Returns:
        ``{"change": the fitted line's change across the window (``nan`` with fewer than two
        rows, or no steps between them), "mean": the quantity's mean over the window (``nan``
        without rows), "rows": n, "start": the agent steps where the window begins (``nan``
        without rows)}``.

    Raises:
        ValueError: for a window outside (0, 1).
    """
    if isinstance(window, bool) or not isinstance(window, (int, float)) \
            or not 0.0 < window < 1.0:
        raise ValueError(f"window must be a share of the run in (0, 1), got {window!r}")
    rows = [r for r in rows if _finite(r.get(key))]
    if not rows:
        return {"change": math.nan, "mean": math.nan, "rows": 0, "start": math.nan}
    end = float(rows[-1]["agent_steps"])
    start = end * (1.0 - window)
    tail = [r for r in rows if float(r["agent_steps"]) >= start]
    steps = np.array([float(r["agent_steps"]) for r in tail])
    values = np.array([float(r[key]) for r in tail])
    out = {"change": math.nan, "mean": float(values.mean()), "rows": len(tail), "start": start}
    if len(tail) >= 2 and steps[-1] > steps[0]:
        out["change"] = float(np.polyfit(steps, values, 1)[0]) * (end - start)
    return out


def steps_to_success(rows: list[dict], threshold: float, min_episodes: int = 0) -> int | None:
    """The learning speed: the agent steps of the first update whose training success reaches
    ``threshold``, over a full window of episodes.

    A row's success is the mean over the last finished episodes of its stage, up to the
    trainer's window of them (``promote_window``). Just after a run starts, or moves on to a
    curriculum stage, that mean holds only a few episodes, and one lucky episode reads as a
    success of 1. ``min_episodes`` skips those rows.

    Args:
        rows: log rows in order, each with ``agent_steps`` and ``success``; with
            ``min_episodes``, also ``stage_episodes``, the episodes finished in the row's stage
            so far.
        threshold: a success rate in (0, 1].
        min_episodes: the fewest episodes of the stage a row's success must be over to count
            (0: every row counts).

    Returns:
        The agent steps, or ``None`` when the run never reached it.

    Raises:
        ValueError: for a threshold outside (0, 1], a negative ``min_episodes``, or rows
            without ``stage_episodes`` when ``min_episodes`` is set.
    """
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) \
            or not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold must be a success rate in (0, 1], got {threshold!r}")
    if isinstance(min_episodes, bool) or not isinstance(min_episodes, int) or min_episodes < 0:
        raise ValueError(f"min_episodes must be an integer of at least 0, got {min_episodes!r}")
    for row in rows:
        if min_episodes:
            if "stage_episodes" not in row:
                raise ValueError("min_episodes needs each row's stage_episodes; row at "
                                 f"{row.get('agent_steps')} agent steps has none")
            if row["stage_episodes"] < min_episodes:
                continue
        if _finite(row.get("success")) and float(row["success"]) >= threshold:
            return int(row["agent_steps"])
    return None


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) \
        and math.isfinite(value)
