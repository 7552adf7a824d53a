"""Intersection over union of predicted maps, as the Cross-View Transformer counts it.

A cell is predicted occupied when its sigmoid probability is at least the threshold (0.4 in
CVT and the paper; :ref:`design notes <design-hev-cvt>`). True positives, false positives and false
negatives
are summed over the whole validation split, and for the pooled figure over the classes too, and
only then divided: ``IoU = TP / (TP + FP + FN)``. So a class with few occupied cells (agents)
weighs less in the pooled number than one with many (the goal strip), and the per-class IoU,
reported beside it, is what says whether the moving objects were found.
"""

from __future__ import annotations

import math

import torch

#: the thresholds reported by default: CVT's 0.4, and 0.5 beside it.
THRESHOLDS = (0.4, 0.5)


def _check_thresholds(thresholds) -> tuple[float, ...]:
    thresholds = tuple(thresholds)
    if not thresholds or any(isinstance(t, bool) or not isinstance(t, (int, float))
                             or not 0.0 < t <= 1.0 for t in thresholds):
        raise ValueError(f"thresholds must be numbers in (0, 1], got {thresholds!r}")
    return thresholds


def iou_counts(probabilities: torch.Tensor, target: torch.Tensor,
               thresholds=THRESHOLDS) -> torch.Tensor:
    """True positives, false positives and false negatives per threshold and class.

    Args:
        probabilities: ``(B, classes, h, w)`` in [0, 1] (the sigmoid of the logits).
        target: ``(B, classes, h, w)``, 0/1 (a cell is occupied where it is above 0.5).
        thresholds: a cell is predicted occupied where its probability is ``>=`` a threshold.

    Returns:
        int64 ``(len(thresholds), classes, 3)``: ``TP, FP, FN`` summed over the batch and cells.

    Raises:
        ValueError: for mismatched or non-4D shapes, or bad thresholds.
    """
    thresholds = _check_thresholds(thresholds)
    if probabilities.dim() != 4 or probabilities.shape != target.shape:
        raise ValueError(f"probabilities {tuple(probabilities.shape)} and target "
                         f"{tuple(target.shape)} must both be (batch, classes, h, w)")
    truth = target > 0.5
    out = torch.zeros(len(thresholds), probabilities.shape[1], 3, dtype=torch.int64)
    for i, t in enumerate(thresholds):
        pred = probabilities >= t
        out[i, :, 0] = (pred & truth).sum(dim=(0, 2, 3))
        out[i, :, 1] = (pred & ~truth).sum(dim=(0, 2, 3))
        out[i, :, 2] = (~pred & truth).sum(dim=(0, 2, 3))
    return out


def _ratio(tp, fp, fn) -> float:
    total = tp + fp + fn
    return float(tp) / float(total) if total else math.nan


class IoUMeter:
    """Accumulates :func:`iou_counts` over a split, then gives pooled and per-class IoU.

    Args:
        classes: the class names, in channel order.
        thresholds: the thresholds to count at (default :data:`THRESHOLDS`).

    Attributes:
        counts: int64 ``(thresholds, classes, 3)``, ``TP, FP, FN`` so far.
    """

    def __init__(self, classes, thresholds=THRESHOLDS):
        self.classes = [str(c) for c in classes]
        if not self.classes:
            raise ValueError("classes must name at least one class")
        self.thresholds = _check_thresholds(thresholds)
        self.counts = torch.zeros(len(self.thresholds), len(self.classes), 3, dtype=torch.int64)

    def update(self, probabilities: torch.Tensor, target: torch.Tensor) -> None:
        """Add a batch.

        Args:
            probabilities: ``(B, classes, h, w)`` in [0, 1].
            target: ``(B, classes, h, w)``, 0/1.

        Raises:
            ValueError: for a class count other than the meter's, or bad shapes.
        """
        if probabilities.dim() == 4 and probabilities.shape[1] != len(self.classes):
            raise ValueError(f"the meter counts {len(self.classes)} classes {self.classes}, "
                             f"the batch has {probabilities.shape[1]}")
        self.counts += iou_counts(probabilities.detach().cpu(), target.detach().cpu(),
                                  self.thresholds)

    def compute(self) -> dict:
        """The IoUs of everything added so far.

        Returns:
            ``{"iou@0.4": pooled, "iou@0.4/agent": per class, ..., "iou@0.5": ...}`` for each
            threshold and class; ``nan`` where a class was never present nor predicted.
        """
        out = {}
        for i, t in enumerate(self.thresholds):
            tp, fp, fn = (int(v) for v in self.counts[i].sum(dim=0))
            out[f"iou@{t:g}"] = _ratio(tp, fp, fn)
            for c, name in enumerate(self.classes):
                out[f"iou@{t:g}/{name}"] = _ratio(*(int(v) for v in self.counts[i, c]))
        return out
