"""One scoring rule for every model and baseline: IoU at 0.4 and at calibrated thresholds, and
reliability diagrams.

The paper (after the Cross-View Transformer) reports IoU at a threshold of 0.4. What a
probability of 0.4 means depends on the loss: the focal loss with ``alpha = 0.75`` shifts the
probabilities a model settles on (:mod:`hevbook.perception.losses`), so a fixed 0.4 may sit
far from a class's best threshold, while the map prior
(:class:`~hevbook.perception.baselines.MapPrior`) picks its own per class. To compare them
fairly, :func:`score_predictor` scores any predictor the same way:

1. on a *calibration* split, kept apart from the reported one (whole episodes, never trained
   on), it chooses for every class the threshold of highest IoU among :data:`CANDIDATE_THRESHOLDS`
   (:func:`calibrate_thresholds`, which :func:`select_thresholds` decides from the counts);
2. on the *reported* split it gives IoU at 0.4 and at those thresholds (``iou@cal``), on all
   cells and, where the dataset has them, on the visible cells
   (:mod:`hevbook.data.visibility`).

For the map prior, pass its soft map, :meth:`MapPrior.occupancy_probabilities
<hevbook.perception.baselines.MapPrior.occupancy_probabilities>`: its IoU at a threshold ``t``
is the prior thresholded at ``t``, so it goes through the same calibration as a model.

A reliability diagram (:class:`ReliabilityMeter`, :func:`reliability_curve`,
:func:`plot_reliability`) bins the predicted probabilities and shows, per class, how often the
cells of each bin are occupied: a calibrated model lies on the diagonal
(Niculescu-Mizil and Caruana, ICML 2005; Guo et al., ICML 2017, whose expected calibration
error :meth:`ReliabilityMeter.compute` gives too).
"""

from __future__ import annotations

import math
import sys

import numpy as np
import torch

from .metrics import THRESHOLDS, IoUMeter, check_cell_mask, iou_from_counts
from .train import as_predictor, check_batch_size, check_map_frame, collate, inference

#: thresholds :func:`calibrate_thresholds` chooses among: 0.02 to 0.98 in steps of 0.02, and 0.4.
CANDIDATE_THRESHOLDS = tuple(sorted(set(np.round(np.arange(0.02, 0.985, 0.02), 2).tolist())
                                    | {0.4}))
#: the cell sets :func:`score_predictor` reports.
CELL_SETS = ("all", "visible")


def select_thresholds(counts, candidates) -> list[float]:
    """For each class, the candidate threshold of highest IoU.

    Args:
        counts: ``(len(candidates), classes, 3)`` TP, FP, FN at every candidate
            (:func:`~hevbook.perception.metrics.iou_counts`).
        candidates: the thresholds the counts were taken at.

    Returns:
        One threshold per class (the first of the candidates on a tie); where a class was
        never present nor predicted at any candidate, the first candidate.

    Raises:
        ValueError: where the counts do not have one row per candidate.
    """
    candidates = [float(t) for t in candidates]
    counts = torch.as_tensor(counts)
    if counts.dim() != 3 or counts.shape[0] != len(candidates) or counts.shape[2] != 3:
        raise ValueError(f"counts must be (len(candidates) = {len(candidates)}, classes, 3), "
                         f"got {tuple(counts.shape)}")
    iou = iou_from_counts(counts)  # (candidates, classes)
    chosen = []
    for c in range(iou.shape[1]):
        column = iou[:, c]
        if torch.isnan(column).all():
            chosen.append(candidates[0])
            continue
        column = torch.where(torch.isnan(column), torch.full_like(column, -math.inf), column)
        chosen.append(candidates[int(torch.argmax(column))])  # argmax: the first maximum
    return chosen


def predicted_batches(predictor, dataset, indices, batch_size: int = 16,
                      progress: bool = False):
    """Run a predictor over samples of a dataset, batch by batch, without gradients (a model
    in eval mode, put back as it was afterwards).

    Args:
        predictor: an :class:`~hevbook.perception.model.HEVCVT` or a
            ``predict(batch) -> probabilities``.
        dataset: a :class:`~hevbook.data.dataset.PerceptionDataset`.
        indices: the samples.
        batch_size: samples per batch.
        progress: show a progress bar (on stdout).

    Yields:
        ``(probabilities, target, visible)`` on the CPU; ``visible`` is ``None`` where the
        dataset has no visibility masks.

    Raises:
        ValueError: for no samples, a bad batch size, a predictor that is neither, or a
            grounded model on another frame's maps.
    """
    from tqdm import tqdm

    indices = list(indices)
    if not indices:
        raise ValueError("need at least one sample")
    check_batch_size(batch_size)
    predict, model = as_predictor(predictor)
    check_map_frame(model, dataset)
    with inference(model):
        for start in tqdm(range(0, len(indices), batch_size), desc="predict",
                          disable=not progress, file=sys.stdout, leave=False):
            batch = collate([dataset[i] for i in indices[start:start + batch_size]])
            yield (predict(batch).detach().cpu().float(), batch["target"],
                   batch.get("visible"))


def _check_cells(cells, dataset) -> tuple[str, ...]:
    cells = (cells,) if isinstance(cells, str) else tuple(cells)
    bad = [c for c in cells if c not in CELL_SETS]
    if bad or not cells:
        raise ValueError(f"unknown cell sets {bad or cells!r}; allowed: {list(CELL_SETS)}")
    if "visible" in cells:
        dataset.require_visibility(f"cells {list(cells)}")
    return cells


def calibrate_thresholds(predictor, dataset, indices, candidates=CANDIDATE_THRESHOLDS,
                         cells: str = "all", batch_size: int = 16) -> list[float]:
    """Per-class thresholds of highest IoU on a calibration split.

    Args:
        predictor: an :class:`~hevbook.perception.model.HEVCVT` or a
            ``predict(batch) -> probabilities``; for the map prior its
            :meth:`~hevbook.perception.baselines.MapPrior.occupancy_probabilities`.
        dataset: a :class:`~hevbook.data.dataset.PerceptionDataset`.
        indices: the calibration samples (apart from those reported).
        candidates: the thresholds to choose among.
        cells: ``"all"`` or ``"visible"`` (count only the visible cells).
        batch_size: samples per batch.

    Returns:
        One threshold per class, in channel order.

    Raises:
        ValueError: for no samples, bad candidates, or ``"visible"`` on a dataset without
            masks.
    """
    (cells,) = _check_cells(cells, dataset)
    meter = IoUMeter(dataset.manifest["classes"], candidates)
    for p, target, visible in predicted_batches(predictor, dataset, indices, batch_size):
        meter.update(p, target, visible if cells == "visible" else None)
    return select_thresholds(meter.counts, meter.thresholds)


def score_predictor(predictor, dataset, calibration_indices, report_indices,
                    thresholds=THRESHOLDS, candidates=CANDIDATE_THRESHOLDS, cells=("all",),
                    batch_size: int = 16) -> dict:
    """The scoring rule of every model and baseline: IoU at fixed thresholds and at per-class
    thresholds chosen on a calibration split, on the reported split.

    Args:
        predictor: an :class:`~hevbook.perception.model.HEVCVT` or a
            ``predict(batch) -> probabilities`` (the map prior's
            :meth:`~hevbook.perception.baselines.MapPrior.occupancy_probabilities`).
        dataset: a :class:`~hevbook.data.dataset.PerceptionDataset`.
        calibration_indices: the samples the thresholds are chosen on.
        report_indices: the samples scored; none may be a calibration sample.
        thresholds: the fixed thresholds reported (CVT's 0.4 and 0.5 by default).
        candidates: the thresholds calibration chooses among.
        cells: the cell sets to report, from ``("all", "visible")``; each gets its own
            calibration.
        batch_size: samples per batch.

    Returns:
        ``{cells: {"thresholds": {class: calibrated threshold}, "iou@0.4": ...,
        "iou@0.4/agent": ..., "iou@cal": ..., "iou@cal/agent": ..., "samples": n}}`` for each
        cell set, plus ``"calibration_samples"``.

    Raises:
        ValueError: for overlapping or empty splits, an unknown cell set, or ``"visible"`` on a
            dataset without masks.
    """
    cells = _check_cells(cells, dataset)
    calibration, report = list(calibration_indices), list(report_indices)
    overlap = sorted(set(calibration) & set(report))
    if overlap:
        raise ValueError(f"the calibration and reported splits share {len(overlap)} samples "
                         f"(e.g. {overlap[:3]}); keep them apart")
    if not calibration or not report:
        raise ValueError(f"both splits need samples, got {len(calibration)} calibration and "
                         f"{len(report)} reported")
    classes = dataset.manifest["classes"]
    calib = {c: IoUMeter(classes, candidates) for c in cells}
    for p, target, visible in predicted_batches(predictor, dataset, calibration, batch_size):
        for c, meter in calib.items():
            meter.update(p, target, visible if c == "visible" else None)
    chosen = {c: select_thresholds(m.counts, m.thresholds) for c, m in calib.items()}
    meters = {c: IoUMeter(classes, thresholds, {"cal": chosen[c]}) for c in cells}
    for p, target, visible in predicted_batches(predictor, dataset, report, batch_size):
        for c, meter in meters.items():
            meter.update(p, target, visible if c == "visible" else None)
    out = {}
    for c, meter in meters.items():
        out[c] = {"thresholds": dict(zip(classes, chosen[c])), **meter.compute(),
                  "samples": len(report)}
    out["calibration_samples"] = len(calibration)
    return out


class ReliabilityMeter:
    """Accumulates, per class and probability bin, how many cells were predicted in the bin,
    their mean predicted probability and how often they were occupied.

    Args:
        classes: the class names, in channel order.
        bins: equal-width bins over [0, 1] (a probability of exactly 1 falls in the last).

    Attributes:
        count: int64 ``(classes, bins)`` cells per bin.
        sum_probability: float64 ``(classes, bins)``.
        sum_occupied: float64 ``(classes, bins)``.

    Raises:
        ValueError: for no classes or ``bins`` not a positive integer.
    """

    def __init__(self, classes, bins: int = 10):
        self.classes = [str(c) for c in classes]
        if not self.classes:
            raise ValueError("classes must name at least one class")
        if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
            raise ValueError(f"bins must be a positive integer, got {bins!r}")
        self.bins = bins
        shape = (len(self.classes), bins)
        self.count = torch.zeros(shape, dtype=torch.int64)
        self.sum_probability = torch.zeros(shape, dtype=torch.float64)
        self.sum_occupied = torch.zeros(shape, dtype=torch.float64)

    def update(self, probabilities: torch.Tensor, target: torch.Tensor, mask=None) -> None:
        """Add a batch.

        Args:
            probabilities: ``(B, classes, h, w)`` in [0, 1].
            target: ``(B, classes, h, w)``, 0/1.
            mask: count only these cells, bool ``(B, h, w)`` or ``(B, classes, h, w)``;
                ``None``: every cell.

        Raises:
            ValueError: for bad shapes or another class count.
        """
        p = probabilities.detach().cpu().double()
        y = (target.detach().cpu() > 0.5).double()
        if p.dim() != 4 or p.shape != y.shape or p.shape[1] != len(self.classes):
            raise ValueError(f"probabilities {tuple(p.shape)} and target {tuple(y.shape)} must "
                             f"both be (batch, {len(self.classes)} classes, h, w)")
        m = check_cell_mask(None if mask is None else torch.as_tensor(mask).cpu(), p.shape)
        m = torch.ones_like(p, dtype=torch.bool) if m is None else m.expand_as(p)
        index = (p * self.bins).long().clamp(0, self.bins - 1)
        for c in range(len(self.classes)):
            sel = m[:, c].reshape(-1)
            k = index[:, c].reshape(-1)[sel]
            self.count[c] += torch.bincount(k, minlength=self.bins)
            self.sum_probability[c] += torch.bincount(k, p[:, c].reshape(-1)[sel],
                                                      minlength=self.bins)
            self.sum_occupied[c] += torch.bincount(k, y[:, c].reshape(-1)[sel],
                                                   minlength=self.bins)

    def compute(self) -> dict:
        """The reliability curve of each class.

        Returns:
            ``{class: {"bin_edges": (bins + 1,), "count": (bins,), "mean_predicted": (bins,),
            "observed": (bins,), "ece": float}}`` as numpy arrays; ``mean_predicted`` and
            ``observed`` (the share of the bin's cells that were occupied) are ``nan`` for an
            empty bin; ``ece`` is the expected calibration error, the count-weighted mean of
            ``|observed - mean_predicted|``.
        """
        edges = np.linspace(0.0, 1.0, self.bins + 1)
        out = {}
        for c, name in enumerate(self.classes):
            n = self.count[c].numpy().astype(np.float64)
            with np.errstate(invalid="ignore", divide="ignore"):
                pred = np.where(n > 0, self.sum_probability[c].numpy() / n, np.nan)
                obs = np.where(n > 0, self.sum_occupied[c].numpy() / n, np.nan)
            total = n.sum()
            ece = float(np.nansum(n * np.abs(obs - pred)) / total) if total else math.nan
            out[name] = {"bin_edges": edges, "count": n.astype(np.int64),
                         "mean_predicted": pred, "observed": obs, "ece": ece}
        return out


def reliability_curve(predictor, dataset, indices, bins: int = 10, cells: str = "all",
                      batch_size: int = 16) -> dict:
    """The reliability curve of a predictor on samples of a dataset, per class.

    Args:
        predictor: an :class:`~hevbook.perception.model.HEVCVT` or a
            ``predict(batch) -> probabilities``.
        dataset: a :class:`~hevbook.data.dataset.PerceptionDataset`.
        indices: the samples (held-out episodes).
        bins: equal-width probability bins.
        cells: ``"all"`` or ``"visible"``.
        batch_size: samples per batch.

    Returns:
        :meth:`ReliabilityMeter.compute`'s dict.

    Raises:
        ValueError: as :class:`ReliabilityMeter` and :func:`predicted_batches`, or for
            ``"visible"`` on a dataset without masks.
    """
    (cells,) = _check_cells(cells, dataset)
    meter = ReliabilityMeter(dataset.manifest["classes"], bins)
    for p, target, visible in predicted_batches(predictor, dataset, indices, batch_size):
        meter.update(p, target, visible if cells == "visible" else None)
    return meter.compute()


def plot_reliability(curves: dict, ax=None, classes=None, min_count: int = 1, title=None):
    """Draw reliability curves: the observed frequency of each bin against its mean predicted
    probability, one line per class, with the diagonal of perfect calibration.

    Args:
        curves: :func:`reliability_curve`'s (or :meth:`ReliabilityMeter.compute`'s) dict.
        ax: a matplotlib ``Axes`` to draw in; default a new figure's.
        classes: the classes to draw, default all.
        min_count: leave out bins with fewer cells than this.
        title: the axes' title, or ``None`` for none.

    Returns:
        The ``Axes``.

    Raises:
        ValueError: for a class that is not in ``curves``.
    """
    import matplotlib.pyplot as plt

    names = list(curves) if classes is None else list(classes)
    unknown = [c for c in names if c not in curves]
    if unknown:
        raise ValueError(f"unknown classes {unknown}; allowed: {list(curves)}")
    if ax is None:
        _, ax = plt.subplots(figsize=(4.2, 4.0))
    ax.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="calibrated")
    for name in names:
        curve = curves[name]
        keep = np.asarray(curve["count"]) >= max(int(min_count), 1)
        ax.plot(np.asarray(curve["mean_predicted"])[keep], np.asarray(curve["observed"])[keep],
                marker="o", markersize=3, label=f"{name} (ECE {curve['ece']:.3f})")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted probability (bin mean)")
    ax.set_ylabel("observed occupancy")
    ax.legend(fontsize="small", loc="upper left")
    if title is not None:
        ax.set_title(title)
    return ax


__all__ = ["CANDIDATE_THRESHOLDS", "CELL_SETS", "ReliabilityMeter", "calibrate_thresholds",
           "plot_reliability", "predicted_batches", "reliability_curve", "score_predictor",
           "select_thresholds"]
