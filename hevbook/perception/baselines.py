"""Trivial baselines that a perception model must beat, class by class.

In the world frame the goal strip takes at most four places (one with the arena fixed), so a
model that has learned only the map's prior already scores well on the pooled IoU. Two
baselines make that visible:

* **all empty**: predict nothing. Its IoU is 0 for every class that ever occurs (no true
  positives); :func:`empty_probabilities` gives it for :func:`~hevbook.perception.train.evaluate`.
* **the map prior** (:class:`MapPrior`): the per-cell mean occupancy of the training set,
  thresholded. Each class gets the threshold that maximises its IoU on the training set itself
  (computed exactly from the means), so the baseline is as strong as a fixed map can be; the
  goal, which never moves with the arena fixed, is found perfectly, and agents and blocks get
  the cells they occupy most often.

Tuning on the training set flatters the prior beside a model scored at a fixed 0.4. For a fair
comparison, score it as any model is scored (:func:`hevbook.perception.calibration.score_predictor`)
through its soft map, :meth:`MapPrior.occupancy_probabilities`, or recalibrate its thresholds on
a calibration split with :meth:`MapPrior.calibrate`. Both choose thresholds with the same
function as the model's, :func:`hevbook.perception.calibration.select_thresholds`.
"""

from __future__ import annotations

import numpy as np
import torch

#: candidate thresholds of :meth:`MapPrior.fit` (besides CVT's 0.4).
PRIOR_THRESHOLDS = tuple(np.round(np.linspace(0.01, 0.99, 99), 2).tolist())


def empty_probabilities(batch: dict) -> torch.Tensor:
    """The all-empty prediction: probability 0 in every cell.

    Args:
        batch: a batch as :func:`hevbook.perception.train.collate` makes it (its ``target``
            gives the shape).

    Returns:
        Zeros shaped like ``batch["target"]``.
    """
    return torch.zeros_like(batch["target"])


class MapPrior:
    """The per-cell mean occupancy of a training set, thresholded per class.

    Args:
        occupancy: float ``(classes, h, w)``, the share of training samples in which each cell
            is occupied by each class.
        thresholds: one threshold per class; a cell is predicted where its mean is ``>=`` it.
        classes: the class names.

    Attributes:
        occupancy: the means, a float32 tensor.
        thresholds: the per-class thresholds.
        mask: bool ``(classes, h, w)``, the fixed map the prior predicts.
    """

    def __init__(self, occupancy, thresholds, classes):
        self.occupancy = torch.as_tensor(occupancy, dtype=torch.float32)
        if self.occupancy.dim() != 3:
            raise ValueError(f"occupancy must be (classes, h, w), got "
                             f"{tuple(self.occupancy.shape)}")
        self.classes = [str(c) for c in classes]
        self.thresholds = [float(t) for t in thresholds]
        if len(self.classes) != self.occupancy.shape[0] or \
                len(self.thresholds) != self.occupancy.shape[0]:
            raise ValueError(f"need one class name and one threshold per channel of the "
                             f"occupancy ({self.occupancy.shape[0]}), got {len(self.classes)} "
                             f"names and {len(self.thresholds)} thresholds")
        t = torch.tensor(self.thresholds).view(-1, 1, 1)
        self.mask = self.occupancy >= t

    @classmethod
    def fit(cls, dataset, indices=None, thresholds=PRIOR_THRESHOLDS) -> "MapPrior":
        """The mean occupancy of ``dataset[indices]``'s targets, each class thresholded where
        its IoU on those same samples is highest.

        Args:
            dataset: a :class:`~hevbook.data.dataset.PerceptionDataset` (its target frame is used).
            indices: the training samples (default all).
            thresholds: candidate thresholds (CVT's 0.4 is always among them).

        Returns:
            The fitted :class:`MapPrior`.

        Raises:
            ValueError: for no samples.
        """
        indices = range(len(dataset)) if indices is None else list(indices)
        if len(indices) == 0:
            raise ValueError("MapPrior.fit needs at least one training sample")
        total, n = None, 0
        for i in indices:
            target = dataset[i]["target"].double()
            total = target if total is None else total + target
            n += 1
        mean = total / n
        candidates = sorted(set(thresholds) | {0.4})
        # the IoU counts of the fixed map thresholded at each candidate, over those same
        # samples, exactly from the means (a cell occupied in k of n samples adds k to TP or FN)
        counts = torch.zeros(len(candidates), mean.shape[0], 3, dtype=torch.float64)
        for c in range(mean.shape[0]):
            m = mean[c]
            for i, t in enumerate(candidates):
                inside = m >= t
                counts[i, c, 0] = float(m[inside].sum()) * n
                counts[i, c, 1] = float((1 - m[inside]).sum()) * n
                counts[i, c, 2] = float(m[~inside].sum()) * n
        from .calibration import select_thresholds

        best = select_thresholds(counts, candidates)
        return cls(mean.float(), best, dataset.manifest["classes"])

    def occupancy_probabilities(self, batch: dict) -> torch.Tensor:
        """The prior's soft map, the mean occupancy of every cell, for every sample of a batch:
        thresholded at ``t`` it is the prior with threshold ``t``, so it can be scored and
        calibrated as a model is (:func:`hevbook.perception.calibration.score_predictor`).

        Args:
            batch: a batch as :func:`hevbook.perception.train.collate` makes it.

        Returns:
            float ``(B, classes, h, w)``.

        Raises:
            ValueError: where the batch's map is not the prior's shape.
        """
        return self._for_batch(self.occupancy, batch)

    def with_thresholds(self, thresholds) -> "MapPrior":
        """The same means with other per-class thresholds.

        Args:
            thresholds: one threshold per class.

        Returns:
            A new :class:`MapPrior`.

        Raises:
            ValueError: for another number of thresholds.
        """
        return MapPrior(self.occupancy, thresholds, self.classes)

    def calibrate(self, dataset, indices, candidates=None, cells: str = "all") -> "MapPrior":
        """The prior with its thresholds chosen on a calibration split, by the rule models are
        calibrated with (:func:`hevbook.perception.calibration.calibrate_thresholds`).

        Args:
            dataset: a :class:`~hevbook.data.dataset.PerceptionDataset`.
            indices: the calibration samples (apart from the training and reported ones).
            candidates: the thresholds to choose among; default
                :data:`~hevbook.perception.calibration.CANDIDATE_THRESHOLDS`.
            cells: ``"all"`` or ``"visible"``.

        Returns:
            A new :class:`MapPrior`.

        Raises:
            ValueError: as :func:`~hevbook.perception.calibration.calibrate_thresholds`.
        """
        from .calibration import CANDIDATE_THRESHOLDS, calibrate_thresholds

        chosen = calibrate_thresholds(self.occupancy_probabilities, dataset, indices,
                                      CANDIDATE_THRESHOLDS if candidates is None else candidates,
                                      cells)
        return self.with_thresholds(chosen)

    def probabilities(self, batch: dict) -> torch.Tensor:
        """The prior's fixed map for every sample of a batch, as 0/1 probabilities (so any
        threshold in (0, 1] reads the same map).

        Args:
            batch: a batch as :func:`hevbook.perception.train.collate` makes it.

        Returns:
            float ``(B, classes, h, w)``.

        Raises:
            ValueError: where the batch's map is not the prior's shape.
        """
        return self._for_batch(self.mask, batch)

    @staticmethod
    def _for_batch(prior_map: torch.Tensor, batch: dict) -> torch.Tensor:
        """``prior_map`` repeated for every sample of ``batch``, in the targets' dtype."""
        target = batch["target"]
        if tuple(target.shape[1:]) != tuple(prior_map.shape):
            raise ValueError(f"the prior is {tuple(prior_map.shape)}, the batch's targets are "
                             f"{tuple(target.shape[1:])}")
        return prior_map.to(target.dtype).expand(target.shape[0], *prior_map.shape)

    def save(self, path: str) -> None:
        """Write the prior (occupancy, thresholds, classes) atomically, for
        ``torch.load(..., weights_only=True)``.

        Args:
            path: the file to write (``prior.pt`` beside a checkpoint).
        """
        import io

        from ..data.format import write_atomic

        buffer = io.BytesIO()
        torch.save({"occupancy": self.occupancy, "thresholds": self.thresholds,
                    "classes": self.classes}, buffer)
        write_atomic(path, lambda f: f.write(buffer.getvalue()))

    @classmethod
    def load(cls, path: str) -> "MapPrior":
        """Read a prior written by :meth:`save`.

        Args:
            path: the file.

        Returns:
            The :class:`MapPrior`.
        """
        saved = torch.load(path, map_location="cpu", weights_only=True)
        return cls(saved["occupancy"], saved["thresholds"], saved["classes"])

    def __call__(self, batch: dict) -> torch.Tensor:
        return self.probabilities(batch)
