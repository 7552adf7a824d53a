"""Herd's Eye View perception: HEV-CVT, its loss, its IoU, its baselines and its training.

* :class:`~hevbook.perception.model.HEVCVT` (:class:`~hevbook.perception.model.HEVCVTConfig`):
  the Cross-View Transformer that predicts the world-centric map from every agent's camera
  images, intrinsics ``K`` and rotations ``R``, and never a pose;
* :func:`~hevbook.perception.losses.sigmoid_focal_loss`;
* :class:`~hevbook.perception.metrics.IoUMeter`: IoU at 0.4 (and 0.5), pooled and per class;
* :class:`~hevbook.perception.baselines.MapPrior`: the trivial map-prior baseline;
* :func:`~hevbook.perception.calibration.score_predictor`: one scoring rule for models and
  baselines (IoU at 0.4 and at thresholds calibrated on a split apart, on all or visible
  cells), and reliability diagrams (:func:`~hevbook.perception.calibration.reliability_curve`,
  :func:`~hevbook.perception.calibration.plot_reliability`);
* :func:`~hevbook.perception.train.train_perception` (``hevbook train-perception``),
  :func:`~hevbook.perception.train.evaluate`, :func:`~hevbook.perception.train.load_model`,
  and :class:`~hevbook.perception.train.Predictions` (a model's maps computed once, to read
  them several ways).
"""

from .baselines import MapPrior, empty_probabilities
from .calibration import (ReliabilityMeter, calibrate_thresholds, plot_reliability,
                          reliability_curve, score_predictor)
from .losses import sigmoid_focal_loss
from .metrics import THRESHOLDS, IoUMeter, iou_counts
from .model import BACKBONES, HEVCVT, HEVCVTConfig, ray_directions
from .train import (PerceptionTrainConfig, Predictions, collate, evaluate, load_model,
                    model_probabilities, train_perception)

__all__ = ["BACKBONES", "HEVCVT", "HEVCVTConfig", "IoUMeter", "MapPrior", "PerceptionTrainConfig",
           "Predictions", "ReliabilityMeter", "THRESHOLDS", "calibrate_thresholds", "collate",
           "empty_probabilities", "evaluate", "iou_counts", "load_model", "model_probabilities",
           "plot_reliability", "ray_directions", "reliability_curve", "score_predictor",
           "sigmoid_focal_loss", "train_perception"]
