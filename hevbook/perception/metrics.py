"""Intersection over union of predicted maps, as the Cross-View Transformer counts it.

A cell is predicted occupied when its sigmoid probability is at least the threshold (0.4 in
CVT and the paper; :ref:`design notes <design-hev-cvt>`). True positives, false positives and false
negatives
are summed over the whole validation split, and for the pooled figure over the classes too, and
only then divided: ``IoU = TP / (TP + FP + FN)``. So a class with few occupied cells (agents)
weighs less in the pooled number than one with many (the goal strip), and the per-class IoU,
reported beside it, is what says whether the moving objects were found.

Two options change what is counted, never the defaults: a cell ``mask`` (for example the
dataset's visibility mask, :mod:`hevbook.data.visibility`) counts only the cells it marks, and
``class_thresholds`` adds named sets of one threshold per class (thresholds chosen on a
calibration split, :func:`hevbook.perception.calibration.calibrate_thresholds`).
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


def check_cell_mask(mask, shape) -> torch.Tensor | None:
    """A cell mask as a bool tensor that broadcasts over ``(B, classes, h, w)``.

    Args:
        mask: ``None`` (every cell), or bool ``(B, h, w)`` (one mask for every class, as the
            dataset's ``visible``) or ``(B, classes, h, w)``.
        shape: the shape of the probabilities ``(B, classes, h, w)``.

    Returns:
        ``None``, or a bool tensor ``(B, 1, h, w)`` or ``(B, classes, h, w)``.

    Raises:
        ValueError: for a mask of another shape.
    """
    if mask is None:
        return None
    mask = torch.as_tensor(mask)
    b, _, h, w = shape
    if tuple(mask.shape) == (b, h, w):
        mask = mask.unsqueeze(1)
    elif tuple(mask.shape) != tuple(shape):
        raise ValueError(f"mask {tuple(mask.shape)} must be (batch, h, w) = {(b, h, w)} or "
                         f"(batch, classes, h, w) = {tuple(shape)}")
    return mask.bool()


def _counts_at(probabilities, truth, mask, t) -> torch.Tensor:
    """``(classes, 3)`` TP, FP, FN at threshold ``t`` (a number or a ``(1, classes, 1, 1)``
    tensor of per-class thresholds)."""
    pred = probabilities >= t
    tp, fp, fn = pred & truth, pred & ~truth, ~pred & truth
    if mask is not None:
        tp, fp, fn = tp & mask, fp & mask, fn & mask
    return torch.stack([x.sum(dim=(0, 2, 3)) for x in (tp, fp, fn)], dim=1).to(torch.int64)


def iou_counts(probabilities: torch.Tensor, target: torch.Tensor,
               thresholds=THRESHOLDS, mask=None) -> torch.Tensor:
    """True positives, false positives and false negatives per threshold and class.

    Args:
        probabilities: ``(B, classes, h, w)`` in [0, 1] (the sigmoid of the logits).
        target: ``(B, classes, h, w)``, 0/1 (a cell is occupied where it is above 0.5).
        thresholds: a cell is predicted occupied where its probability is ``>=`` a threshold.
        mask: count only the cells where it is True: bool ``(B, h, w)`` or
            ``(B, classes, h, w)`` (:func:`check_cell_mask`); ``None``: every cell.

    Returns:
        int64 ``(len(thresholds), classes, 3)``: ``TP, FP, FN`` summed over the batch and cells.

    Raises:
        ValueError: for mismatched or non-4D shapes, a mask of another shape, or bad
            thresholds.
    """
    thresholds = _check_thresholds(thresholds)
    if probabilities.dim() != 4 or probabilities.shape != target.shape:
        raise ValueError(f"probabilities {tuple(probabilities.shape)} and target "
                         f"{tuple(target.shape)} must both be (batch, classes, h, w)")
    mask = check_cell_mask(mask, probabilities.shape)
    truth = target > 0.5
    out = torch.zeros(len(thresholds), probabilities.shape[1], 3, dtype=torch.int64)
    for i, t in enumerate(thresholds):
        out[i] = _counts_at(probabilities, truth, mask, t)
    return out


def class_iou_counts(probabilities: torch.Tensor, target: torch.Tensor, class_thresholds,
                     mask=None) -> torch.Tensor:
    """Like :func:`iou_counts` at one threshold per class.

    Args:
        probabilities: ``(B, classes, h, w)`` in [0, 1].
        target: ``(B, classes, h, w)``, 0/1.
        class_thresholds: one threshold in (0, 1] per class, in channel order.
        mask: as in :func:`iou_counts`.

    Returns:
        int64 ``(classes, 3)``: ``TP, FP, FN``.

    Raises:
        ValueError: for bad shapes or a threshold list of another length or range.
    """
    t = _check_thresholds(class_thresholds)
    if probabilities.dim() != 4 or probabilities.shape != target.shape:
        raise ValueError(f"probabilities {tuple(probabilities.shape)} and target "
                         f"{tuple(target.shape)} must both be (batch, classes, h, w)")
    if len(t) != probabilities.shape[1]:
        raise ValueError(f"class_thresholds must give one threshold per class "
                         f"({probabilities.shape[1]}), got {len(t)}: {t!r}")
    mask = check_cell_mask(mask, probabilities.shape)
    per_class = torch.tensor(t, dtype=probabilities.dtype).view(1, -1, 1, 1)
    return _counts_at(probabilities, target > 0.5, mask, per_class)


def iou_from_counts(counts) -> torch.Tensor:
    """IoU ``TP / (TP + FP + FN)`` of counts ``(..., 3)``; ``nan`` where the sum is 0.

    Args:
        counts: ``(..., 3)`` true positives, false positives, false negatives.

    Returns:
        float64 ``(...)``.
    """
    c = torch.as_tensor(counts, dtype=torch.float64)
    total = c.sum(dim=-1)
    return torch.where(total > 0, c[..., 0] / total.clamp(min=1e-300),
                       torch.full_like(total, math.nan))


def _ratio(tp, fp, fn) -> float:
    total = tp + fp + fn
    return float(tp) / float(total) if total else math.nan


class IoUMeter:
    """Accumulates :func:`iou_counts` over a split, then gives pooled and per-class IoU.

    Args:
        classes: the class names, in channel order.
        thresholds: the thresholds to count at (default :data:`THRESHOLDS`).
        class_thresholds: named sets of per-class thresholds, ``{name: [one per class]}``
            (e.g. ``{"cal": [0.3, 0.5, 0.25]}``), reported as ``iou@name`` and
            ``iou@name/class``; default none.

    Attributes:
        counts: int64 ``(thresholds, classes, 3)``, ``TP, FP, FN`` so far.
        class_counts: ``{name: int64 (classes, 3)}`` for each set of per-class thresholds.

    Raises:
        ValueError: for no classes, bad thresholds, or a per-class set of another length.
    """

    def __init__(self, classes, thresholds=THRESHOLDS, class_thresholds: dict | None = None):
        self.classes = [str(c) for c in classes]
        if not self.classes:
            raise ValueError("classes must name at least one class")
        self.thresholds = _check_thresholds(thresholds)
        self.counts = torch.zeros(len(self.thresholds), len(self.classes), 3, dtype=torch.int64)
        self.class_thresholds = {}
        for name, values in (class_thresholds or {}).items():
            values = _check_thresholds(values)
            if len(values) != len(self.classes):
                raise ValueError(f"class_thresholds[{name!r}] must give one threshold per class "
                                 f"{self.classes}, got {values!r}")
            self.class_thresholds[str(name)] = values
        self.class_counts = {name: torch.zeros(len(self.classes), 3, dtype=torch.int64)
                             for name in self.class_thresholds}

    def update(self, probabilities: torch.Tensor, target: torch.Tensor, mask=None) -> None:
        """Add a batch.

        Args:
            probabilities: ``(B, classes, h, w)`` in [0, 1].
            target: ``(B, classes, h, w)``, 0/1.
            mask: count only these cells (:func:`iou_counts`); ``None``: every cell.

        Raises:
            ValueError: for a class count other than the meter's, or bad shapes.
        """
        if probabilities.dim() == 4 and probabilities.shape[1] != len(self.classes):
            raise ValueError(f"the meter counts {len(self.classes)} classes {self.classes}, "
                             f"the batch has {probabilities.shape[1]}")
        probabilities, target = probabilities.detach().cpu(), target.detach().cpu()
        mask = None if mask is None else torch.as_tensor(mask).detach().cpu()
        self.counts += iou_counts(probabilities, target, self.thresholds, mask)
        for name, values in self.class_thresholds.items():
            self.class_counts[name] += class_iou_counts(probabilities, target, values, mask)

    def compute(self) -> dict:
        """The IoUs of everything added so far.

        Returns:
            ``{"iou@0.4": pooled, "iou@0.4/agent": per class, ..., "iou@0.5": ...}`` for each
            threshold and class (and ``iou@name``, ``iou@name/class`` for each set of per-class
            thresholds); ``nan`` where a class was never present nor predicted.
        """
        out = {}
        for i, t in enumerate(self.thresholds):
            tp, fp, fn = (int(v) for v in self.counts[i].sum(dim=0))
            out[f"iou@{t:g}"] = _ratio(tp, fp, fn)
            for c, name in enumerate(self.classes):
                out[f"iou@{t:g}/{name}"] = _ratio(*(int(v) for v in self.counts[i, c]))
        for set_name, counts in self.class_counts.items():
            out[f"iou@{set_name}"] = _ratio(*(int(v) for v in counts.sum(dim=0)))
            for c, name in enumerate(self.classes):
                out[f"iou@{set_name}/{name}"] = _ratio(*(int(v) for v in counts[c]))
        return out
