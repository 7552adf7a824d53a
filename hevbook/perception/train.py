"""Training and evaluating HEV-CVT on a recorded perception dataset (``hevbook train-perception``).

One loop, readable top to bottom, every hyperparameter in :class:`PerceptionTrainConfig`:

* the dataset is split by episode (:func:`~hevbook.data.dataset.split_by_episode`), so
  validation scenes come from episodes never trained on;
* the sigmoid focal loss (:func:`~hevbook.perception.losses.sigmoid_focal_loss`, gamma 2,
  alpha 0.75 by default), AdamW, a one-cycle schedule over the run's ``steps`` (warm-up 30 %,
  div 10, final div 10) and gradient clipping at norm 5 (:ref:`design notes <design-hev-cvt>`);
* validation after every epoch and at the end: IoU at 0.4 pooled and per class, and at 0.5
  (:mod:`hevbook.perception.metrics`);
* the run directory (``out``) holds ``config.json`` (this config and the model's, written at the
  start and printed), ``checkpoint.pt`` (model, optimiser, schedule and step, rewritten every
  ``checkpoint_every`` steps, at each epoch end, at the end and on an interruption),
  ``model.pt`` (the final weights alone, a ``state_dict``), ``history.json`` (losses and each
  validation) and ``metrics.json`` (the final validation, wall time, threads). Every file is
  written atomically and loads with ``torch.load(..., weights_only=True)``.

A run is reproducible: the seed fixes the model's initialisation, the split and every epoch's
order (a :class:`~hevbook.data.dataset.ShardGroupedSampler` seeded by seed and epoch), so a run
resumed with ``resume=True`` continues at the batch it stopped before and ends with the same
weights as one that ran straight through.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass, field

import torch

from ..data import ShardGroupedSampler, open_dataset, split_by_episode
from ..data.augment import flip_east_west
from ..data.dataset import DatasetShuffleSampler
from ..data.format import TARGET_FRAMES, write_atomic
from .losses import sigmoid_focal_loss
from .metrics import THRESHOLDS, IoUMeter
from .checkpoints import expand_state_dict
from .grounding import agent_alive, pose_errors, pose_loss
from .model import HEVCVT, HEVCVTConfig

#: the files of a run directory.
CONFIG_NAME, CHECKPOINT_NAME, MODEL_NAME = "config.json", "checkpoint.pt", "model.pt"
HISTORY_NAME, METRICS_NAME = "history.json", "metrics.json"
#: fields that may change when a run is resumed (they do not change what is computed).
RESUMABLE_CHANGES = ("threads", "max_minutes", "checkpoint_every", "device")
#: the cells the loss counts: every cell, or only those inside a live camera's frustum.
LOSS_CELLS = ("all", "visible")
#: the orders of the training samples: a few shards at a time, or the whole dataset at once.
SAMPLERS = ("shard_grouped", "shuffle")
#: fields added after the first runs were saved, with the value an older ``config.json`` means.
_LATER_FIELDS = {"loss_cells": "all", "sampler": "shard_grouped", "flip_east_west": 0.0,
                 "pose_weight": 1.0}


@dataclass
class PerceptionTrainConfig:
    """Every hyperparameter of a perception training run (saved as ``config.json``).

    Attributes:
        data: the dataset directory (``hevbook collect --out``).
        target: the frame to predict: ``"world"``, ``"ego"`` or ``"ego_forward"``.
        out: the run directory.
        steps: optimiser steps of the whole run (the one-cycle schedule spans them).
        batch_size: samples per step.
        lr: the schedule's peak learning rate.
        weight_decay: AdamW's weight decay.
        pct_start: share of the steps spent warming up.
        div_factor: the schedule starts at ``lr / div_factor``.
        final_div_factor: and ends at ``lr / div_factor / final_div_factor``.
        grad_clip: gradient-norm clipping.
        focal_gamma: focal loss exponent.
        focal_alpha: focal loss positive weight, or ``None`` for none.
        val_fraction: share of episodes held out for validation.
        val_batch_size: samples per validation batch.
        seed: initialisation, split and data order.
        threads: torch threads (``torch.set_num_threads``).
        device: where the model trains: ``"auto"`` (a CUDA GPU when there is one, else the
            CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; a run may resume on another.
        checkpoint_every: steps between checkpoints.
        max_minutes: stop this invocation (checkpointed, resumable) after so many minutes of
            training; ``None`` for no limit.
        loss_cells: ``"all"`` (every cell counts in the loss) or ``"visible"`` (only the cells
            inside a live camera's frustum; the dataset must have been recorded with
            visibility).
        sampler: ``"shard_grouped"`` (:class:`~hevbook.data.dataset.ShardGroupedSampler`, two
            shards at a time) or ``"shuffle"`` (:class:`~hevbook.data.dataset.DatasetShuffleSampler`
            across the whole dataset, which is then held in memory).
        flip_east_west: the probability of training on a sample's east-west mirror
            (:func:`hevbook.data.augment.flip_east_west`), in [0, 1); 0: never.
        pose_weight: the weight of the pose head's loss
            (:func:`~hevbook.perception.grounding.pose_loss`) beside the map's, for a model
            with ``grounding="estimated"``.
        model: the model's sizes; ``classes``, ``map_size``, ``n_cameras`` and the map's and
            rig's geometry are taken from the dataset.
    """

    data: str
    target: str = "world"
    out: str = "runs/perception"
    steps: int = 2000
    batch_size: int = 8
    lr: float = 3e-3
    weight_decay: float = 1e-7
    pct_start: float = 0.3
    div_factor: float = 10.0
    final_div_factor: float = 10.0
    grad_clip: float = 5.0
    focal_gamma: float = 2.0
    focal_alpha: float | None = 0.75
    val_fraction: float = 0.1
    val_batch_size: int = 16
    seed: int = 0
    threads: int = 1
    device: str = "auto"
    checkpoint_every: int = 200
    max_minutes: float | None = None
    loss_cells: str = "all"
    sampler: str = "shard_grouped"
    flip_east_west: float = 0.0
    pose_weight: float = 1.0
    model: HEVCVTConfig = field(default_factory=HEVCVTConfig)

    def __post_init__(self):
        if isinstance(self.model, dict):
            self.model = HEVCVTConfig.from_dict(self.model)
        if self.target not in TARGET_FRAMES:
            raise ValueError(f"unknown target frame {self.target!r}; allowed: "
                             f"{list(TARGET_FRAMES)}")
        for name in ("steps", "batch_size", "val_batch_size", "threads", "checkpoint_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name in ("lr", "div_factor", "final_div_factor", "grad_clip", "pose_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not isinstance(self.weight_decay, (int, float)) or self.weight_decay < 0:
            raise ValueError(f"weight_decay must be a number >= 0, got {self.weight_decay!r}")
        if not isinstance(self.pct_start, (int, float)) or not 0 < self.pct_start < 1:
            raise ValueError(f"pct_start must be in (0, 1), got {self.pct_start!r}")
        if self.max_minutes is not None and (not isinstance(self.max_minutes, (int, float))
                                             or self.max_minutes <= 0):
            raise ValueError(f"max_minutes must be a positive number or None, got "
                             f"{self.max_minutes!r}")
        if self.loss_cells not in LOSS_CELLS:
            raise ValueError(f"unknown loss_cells {self.loss_cells!r}; allowed: {list(LOSS_CELLS)}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {self.sampler!r}; allowed: {list(SAMPLERS)}")
        if isinstance(self.flip_east_west, bool) or not isinstance(
                self.flip_east_west, (int, float)) or not 0 <= self.flip_east_west < 1:
            raise ValueError(f"flip_east_west must be a probability in [0, 1), got "
                             f"{self.flip_east_west!r}")
        resolve_device(self.device)  # a bad or unavailable device fails now
        # the loss checks gamma and alpha; check them now rather than at the first step
        sigmoid_focal_loss(torch.zeros(1), torch.zeros(1), self.focal_gamma, self.focal_alpha)

    def to_dict(self) -> dict:
        """The config as plain JSON values (the model's config nested under ``model``).

        Returns:
            A dict of field name -> value.
        """
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, values: dict) -> "PerceptionTrainConfig":
        """Rebuild a config from :meth:`to_dict`'s output.

        Args:
            values: field name -> value.

        Returns:
            The :class:`PerceptionTrainConfig`.

        Raises:
            ValueError: for an unknown field or a bad value.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown PerceptionTrainConfig fields {unknown}; allowed: "
                             f"{sorted(names)}")
        return cls(**values)


def resolve_device(device: str) -> torch.device:
    """The torch device a name asks for.

    Args:
        device: ``"auto"`` (a CUDA GPU when there is one, else the CPU), ``"cpu"``, ``"cuda"``
            or ``"cuda:N"``.

    Returns:
        The :class:`torch.device`.

    Raises:
        ValueError: for another name, or a CUDA device this machine does not have.
    """
    if not isinstance(device, str) or not (device in ("auto", "cpu", "cuda") or (
            device.startswith("cuda:") and device[5:].isdigit())):
        raise ValueError(f"unknown device {device!r}; allowed: 'auto', 'cpu', 'cuda', 'cuda:N'")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device != "cpu":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(device[5:]) if ":" in device else 0
        if index >= count:
            raise ValueError(f"device {device!r} asked for, but this machine has {count} CUDA "
                             f"device(s)")
    return torch.device(device)


def to_device(batch: dict, device) -> dict:
    """A batch of :func:`collate` with its tensors on ``device``.

    Args:
        batch: from :func:`collate`.
        device: a :class:`torch.device` or its name.

    Returns:
        A new dict (the same tensors where they already are there).
    """
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()}


def collate(items: list[dict]) -> dict:
    """Stack dataset items into a batch.

    Args:
        items: :class:`~hevbook.data.dataset.PerceptionDataset` items.

    Returns:
        ``images`` ``(B, N, 3, H, W)``, ``intrinsics``, ``rotations`` ``(B, N, 3, 3)``,
        ``camera_valid`` ``(B, N)``, ``target`` ``(B, classes, h, w)``, and where every item
        has them ``episode``, ``step`` and ``seed`` (the episode's seed) as int64 ``(B,)``,
        ``visible`` bool ``(B, h, w)`` and ``world_poses`` ``(B, agents, 3)``.
    """
    batch = {k: torch.stack([it[k] for it in items])
             for k in ("images", "intrinsics", "rotations", "camera_valid", "target")}
    for key in ("visible", "world_poses"):
        if items and all(key in it for it in items):
            batch[key] = torch.stack([it[key] for it in items])
    for k in ("episode", "step", "seed"):
        if items and all(k in it for it in items):
            batch[k] = torch.tensor([it[k] for it in items], dtype=torch.int64)
    return batch


def model_probabilities(model: HEVCVT):
    """A predictor for :func:`evaluate`: the sigmoid of ``model``'s logits.

    Only a model with ``grounding="true"`` (the true-pose ceiling) is given the batch's
    recorded ``world_poses``; every other model sees images, ``K``, ``R`` and which cameras
    are live, nothing else.

    Args:
        model: an :class:`~hevbook.perception.model.HEVCVT` (put in eval mode by :func:`evaluate`).

    Returns:
        ``predict(batch) -> probabilities``; after each call ``predict.world_poses`` holds the
        poses the model grounded its attention in (``None`` for the paper's variant).
    """
    def predict(batch):
        if model.config.grounding == "true" and "world_poses" not in batch:
            raise ValueError("a model with grounding='true' needs each batch's recorded poses: "
                             "open the dataset with include_poses=True")
        b = to_device(batch, next(model.parameters()).device)
        out = model.predict(b["images"], b["intrinsics"], b["rotations"], b["camera_valid"],
                            b["world_poses"] if model.config.grounding == "true" else None)
        predict.world_poses = out["world_poses"]
        return torch.sigmoid(out["logits"])
    predict.model = model
    predict.world_poses = None
    return predict


def check_map_frame(model: HEVCVT | None, dataset) -> None:
    """Refuse to score a grounded model on another frame's maps (its geometry is that of its
    own frame, so the scores would mean nothing).

    Args:
        model: the model behind a predictor, or ``None`` for a baseline.
        dataset: a :class:`~hevbook.data.dataset.PerceptionDataset`.

    Raises:
        ValueError: for a grounded model whose ``map_frame`` is not the dataset's target.
    """
    if (model is not None and model.config.grounding != "none"
            and model.config.map_frame != dataset.target):
        raise ValueError(f"this grounded model predicts {model.config.map_frame!r} maps, the "
                         f"dataset's target is {dataset.target!r}; open it with "
                         f"target={model.config.map_frame!r}")


def as_predictor(predictor):
    """``(predict(batch) -> probabilities, model or None)`` of an
    :class:`~hevbook.perception.model.HEVCVT` or of a callable predictor (its ``model``
    attribute, when it has one).

    Args:
        predictor: a model, or a ``predict(batch) -> probabilities``.

    Returns:
        The predict function and the model behind it.

    Raises:
        ValueError: for a predictor that is neither.
    """
    if isinstance(predictor, HEVCVT):
        return model_probabilities(predictor), predictor
    if not callable(predictor):
        raise ValueError(f"predictor must be an HEVCVT or a callable predict(batch) -> "
                         f"probabilities, got {predictor!r}")
    return predictor, getattr(predictor, "model", None)


def check_batch_size(batch_size) -> None:
    """Refuse a batch size that is not a positive integer, naming it.

    Args:
        batch_size: the value to check.

    Raises:
        ValueError: for anything but a positive integer.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")


@contextlib.contextmanager
def inference(model: HEVCVT | None):
    """No gradients, and ``model`` (when not ``None``) in eval mode, put back as it was.

    Args:
        model: the model to evaluate with, or ``None`` for a baseline (no mode to set).
    """
    was_training = model.training if model is not None else False
    if model is not None:
        model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        if model is not None:
            model.train(was_training)


class Predictions:
    """A predictor's maps, and a model's estimated poses, on samples of a dataset, computed
    once and then a predictor itself.

    Reading one model several ways (:func:`~hevbook.perception.calibration.score_predictor`,
    :func:`~hevbook.perception.calibration.reliability_curve`, :func:`evaluate` at more
    thresholds, the pose error) runs its forward pass each time, and on a CPU that pass is most
    of the cost. A ``Predictions`` runs it once. Called on a batch of the same samples it
    returns their stored probabilities, found by each sample's episode seed and step (one
    sample per decision, and no two datasets of a grid share an episode seed), and sets
    ``world_poses`` as :func:`model_probabilities` does.

    Args:
        predictor: an :class:`~hevbook.perception.model.HEVCVT` or a
            ``predict(batch) -> probabilities``.
        dataset: a :class:`~hevbook.data.dataset.PerceptionDataset` (opened with
            ``include_poses=True`` for a true-pose model, or to keep the estimated poses).
        indices: the samples to predict.
        batch_size: samples per batch.
        progress: show a progress bar (on stdout).

    Attributes:
        probabilities: ``(samples, classes, h, w)`` float32, in the order of ``indices``.
        model: the model behind the predictor (``None`` for a baseline).

    Raises:
        ValueError: for no samples, a bad batch size, a repeated sample, or a model on another
            frame's maps; when called, for a batch holding a sample not predicted.
    """

    def __init__(self, predictor, dataset, indices, batch_size: int = 16,
                 progress: bool = False):
        from tqdm import tqdm

        indices = [int(i) for i in indices]
        if not indices:
            raise ValueError("Predictions needs at least one sample")
        if len(set(indices)) != len(indices):
            raise ValueError(f"Predictions got {len(indices) - len(set(indices))} repeated "
                             f"sample index(es); give each sample once")
        check_batch_size(batch_size)
        predict, self.model = as_predictor(predictor)
        check_map_frame(self.model, dataset)
        maps, poses, keys = [], [], []
        with inference(self.model):
            for start in tqdm(range(0, len(indices), batch_size), desc="predict",
                              disable=not progress, file=sys.stdout, leave=False):
                batch = collate([dataset[i] for i in indices[start:start + batch_size]])
                maps.append(predict(batch).detach().cpu().float())
                estimated = getattr(predict, "world_poses", None)
                poses.append(None if estimated is None else estimated.detach().cpu())
                keys.extend(zip(batch["seed"].tolist(), batch["step"].tolist()))
        self.probabilities = torch.cat(maps)
        self._poses = None if any(p is None for p in poses) else torch.cat(poses)
        self._row = {key: row for row, key in enumerate(keys)}
        if len(self._row) != len(keys):
            raise ValueError("two of the samples share an episode seed and step; Predictions "
                             "needs one sample per decision")
        self.world_poses = None

    def __len__(self) -> int:
        return len(self._row)

    def __call__(self, batch: dict) -> torch.Tensor:
        keys = list(zip(batch["seed"].tolist(), batch["step"].tolist()))
        missing = [k for k in keys if k not in self._row]
        if missing:
            seed, step = missing[0]
            raise ValueError(f"the sample of episode seed {seed}, step {step} is not among the "
                             f"{len(self)} predicted ({len(missing)} of this batch's "
                             f"{len(keys)} are not)")
        rows = torch.tensor([self._row[k] for k in keys], dtype=torch.int64)
        self.world_poses = None if self._poses is None else self._poses[rows]
        return self.probabilities[rows]


def evaluate(predictor, dataset, indices, batch_size: int = 16, thresholds=THRESHOLDS,
             progress: bool = False, visible_cells: bool = False,
             class_thresholds: dict | None = None) -> dict:
    """IoU of a predictor over samples of a dataset (CVT's convention, pooled over them).

    Args:
        predictor: an :class:`~hevbook.perception.model.HEVCVT`, or any
            ``predict(batch) -> probabilities`` (a
            :class:`~hevbook.perception.baselines.MapPrior`,
            :func:`~hevbook.perception.baselines.empty_probabilities`, a model's
            :class:`~hevbook.perception.train.Predictions`).
        dataset: a :class:`~hevbook.data.dataset.PerceptionDataset`.
        indices: the samples (e.g. the validation side of the split).
        batch_size: samples per batch.
        thresholds: IoU thresholds.
        progress: show a progress bar (on stdout).
        visible_cells: also count on the visible cells alone, reported under keys prefixed
            ``visible/`` (the dataset must have been recorded with visibility).
        class_thresholds: named sets of per-class thresholds (see
            :class:`~hevbook.perception.metrics.IoUMeter`).

    Returns:
        :meth:`IoUMeter.compute <hevbook.perception.metrics.IoUMeter.compute>`'s dict, plus
        ``"samples"`` (and the ``visible/`` keys), and for a model that estimates its poses,
        on a dataset opened with ``include_poses=True``, the pose head's error over the live
        agents: ``pose/metres`` and ``pose/degrees`` (medians), ``pose/metres_mean`` and
        ``pose/within_cell`` (the share placed within one map cell).

    Raises:
        ValueError: for no samples, a bad batch size, or ``visible_cells`` on a dataset without
            visibility masks.
    """
    from tqdm import tqdm

    indices = list(indices)
    if not indices:
        raise ValueError("evaluate needs at least one sample")
    check_batch_size(batch_size)
    if visible_cells:
        dataset.require_visibility("visible_cells=True")
    predictor, model = as_predictor(predictor)
    check_map_frame(model, dataset)
    meter = IoUMeter(dataset.manifest["classes"], thresholds, class_thresholds)
    seen = IoUMeter(dataset.manifest["classes"], thresholds, class_thresholds) \
        if visible_cells else None
    metres, degrees = [], []
    with inference(model):
        for start in tqdm(range(0, len(indices), batch_size), desc="validate",
                          disable=not progress, file=sys.stdout, leave=False):
            batch = collate([dataset[i] for i in indices[start:start + batch_size]])
            probabilities = predictor(batch)
            meter.update(probabilities, batch["target"])
            estimated = getattr(predictor, "world_poses", None)
            if (model is not None and model.config.grounding == "estimated"
                    and estimated is not None and "world_poses" in batch):
                alive = agent_alive(batch["camera_valid"], model.config.cameras_per_agent)
                m, d = pose_errors(estimated.cpu(), batch["world_poses"], alive)
                metres.append(m)
                degrees.append(d)
            if seen is not None:
                seen.update(probabilities, batch["target"], batch["visible"])
    out = meter.compute()
    out["samples"] = len(indices)
    if metres:
        m, d = torch.cat(metres), torch.cat(degrees)
        out.update({"pose/metres": float(m.median()), "pose/metres_mean": float(m.mean()),
                    "pose/degrees": float(d.median()),
                    "pose/within_cell": float((m <= dataset.manifest["gt_cell_size"]).float()
                                              .mean())})
    if seen is not None:
        out.update({f"visible/{k}": v for k, v in seen.compute().items()})
    return out


def _save_torch(path: str, obj) -> None:
    write_atomic(path, lambda f: torch.save(obj, f))


def _save_json(path: str, obj) -> None:
    text = json.dumps(obj, indent=2, allow_nan=True) + "\n"
    write_atomic(path, lambda f: f.write(text.encode()))


def build_model(config: PerceptionTrainConfig, manifest: dict) -> HEVCVT:
    """The model of a run: ``config.model`` with the dataset's classes, map size and cameras.

    Args:
        config: the run's config (its ``model`` is updated in place).
        manifest: the dataset's manifest.

    Returns:
        A freshly initialised :class:`~hevbook.perception.model.HEVCVT`.
    """
    config.model = dataclasses.replace(config.model, **dataset_geometry(manifest, config.target))
    return HEVCVT(config.model)


def dataset_geometry(manifest: dict, target: str) -> dict:
    """The :class:`~hevbook.perception.model.HEVCVTConfig` fields a dataset fixes for a target
    frame: classes, map size, cameras, and the map's and rig's geometry.

    Args:
        manifest: the dataset's manifest.
        target: ``"world"``, ``"ego"`` or ``"ego_forward"``.

    Returns:
        Field name -> value.
    """
    from ..envs import make_env

    env = make_env(manifest["env"], **manifest["env_options"])
    try:
        forward_offset = float(env.ground_truth_sensor(target).forward_offset)
        height = float(env.options["camera_height"])
    finally:
        env.close()
    return dict(classes=len(manifest["classes"]),
                map_size=tuple(manifest["grid_shapes"][target]),
                n_cameras=manifest["n_cameras"], cameras_per_agent=manifest["cameras_per_agent"],
                cell_size=float(manifest["gt_cell_size"]),
                world_map_size=tuple(manifest["grid_shapes"]["world"]),
                camera_height=height, map_frame=target, forward_offset=forward_offset)


def load_model(run_dir: str, file: str = MODEL_NAME) -> HEVCVT:
    """Load a trained model from its run directory (``config.json`` beside its weights).

    Args:
        run_dir: the directory ``train_perception`` wrote (or a shipped checkpoint's).
        file: ``model.pt`` (final weights) or ``checkpoint.pt`` (the last checkpoint).

    Returns:
        The :class:`~hevbook.perception.model.HEVCVT` in eval mode.

    Raises:
        FileNotFoundError: without ``config.json`` or the weights.
    """
    with open(os.path.join(run_dir, CONFIG_NAME)) as f:
        saved = json.load(f)
    model = HEVCVT(HEVCVTConfig.from_dict(saved["model"]))
    state = torch.load(os.path.join(run_dir, file), map_location="cpu", weights_only=True)
    if file == CHECKPOINT_NAME:
        state = state["model"]
    model.load_state_dict(expand_state_dict(state))  # float16 or compact shipped copies too
    return model.eval()


def _check_resume(config: PerceptionTrainConfig, saved: dict) -> None:
    now = config.to_dict()
    saved = {**_LATER_FIELDS, **saved}  # a run saved before these fields existed used these
    changed = sorted(k for k in set(now) | set(saved)
                     if k not in RESUMABLE_CHANGES and now.get(k) != saved.get(k))
    if changed:
        detail = ", ".join(f"{k}: saved {saved.get(k)!r}, now {now.get(k)!r}" for k in changed)
        raise ValueError(f"cannot resume the run in {config.out} with a different config "
                         f"({detail}); only {list(RESUMABLE_CHANGES)} may change")


def train_perception(config: PerceptionTrainConfig, resume: bool = False, progress: bool = True,
                     stop_after: int | None = None, log=print) -> dict:
    """Train HEV-CVT (see the module docstring), or continue an interrupted run.

    Args:
        config: the run's hyperparameters.
        resume: continue the run in ``config.out`` from its last checkpoint (the config must
            match the saved one, except the fields in :data:`RESUMABLE_CHANGES`).
        progress: show a tqdm progress bar (on stderr).
        stop_after: stop (checkpointed) after this many steps of this invocation, as an
            interruption would; ``None`` to run to ``config.steps``.
        log: where the config, each validation and the summary line are written.

    Returns:
        ``{"step", "complete", "history", "metrics" (the last validation), "elapsed_s",
        "parameters", "out"}``.

    Raises:
        ValueError: ``out`` already holds a run and ``resume`` is False; ``resume`` with nothing
            to resume or a changed config; a dataset whose split leaves a side empty.
    """
    from tqdm import tqdm

    out = config.out
    config_path = os.path.join(out, CONFIG_NAME)
    ckpt_path = os.path.join(out, CHECKPOINT_NAME)
    if resume:
        if not os.path.isfile(config_path):
            raise ValueError(f"nothing to resume in {out}: no {CONFIG_NAME}; run without "
                             f"--resume to start a new run there")
    elif os.path.exists(config_path):
        raise ValueError(f"{out} already holds a run ({CONFIG_NAME} is there); pass --resume "
                         f"to continue it, or choose another --out")
    dataset = open_dataset(config.data, target=config.target,
                           cache_shards=None if config.sampler == "shuffle" else 2,
                           include_poses=config.model.grounding != "none")
    if config.loss_cells == "visible":
        dataset.require_visibility("loss_cells='visible'")
    train_idx, val_idx = split_by_episode(dataset, config.val_fraction, seed=config.seed)
    spe = len(train_idx) // config.batch_size
    if spe < 1:
        raise ValueError(f"the training split has {len(train_idx)} samples, fewer than one "
                         f"batch of {config.batch_size}")
    threads_before = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        from ..profiles import seed_everything

        seed_everything(config.seed)
        device = resolve_device(config.device)
        model = build_model(config, dataset.manifest).to(device)
        if resume:
            with open(config_path) as f:
                _check_resume(config, json.load(f)["train"])
        os.makedirs(out, exist_ok=True)
        saved = {"train": config.to_dict(), "model": config.model.to_dict(),
                 "dataset": {"path": os.path.abspath(config.data), "env": dataset.manifest["env"],
                             "samples": len(dataset), "train_samples": len(train_idx),
                             "val_samples": len(val_idx),
                             "env_options": dataset.manifest["env_options"],
                             "classes": dataset.manifest["classes"]},
                 "parameters": model.parameter_count()}
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr,
                                      weight_decay=config.weight_decay)
        scheduler = torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=config.lr, total_steps=config.steps, pct_start=config.pct_start,
            div_factor=config.div_factor, final_div_factor=config.final_div_factor)
        step, elapsed, history = 0, 0.0, {"loss": [], "validation": []}
        if resume and os.path.isfile(ckpt_path):
            ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            step, elapsed, history = int(ckpt["step"]), float(ckpt["elapsed_s"]), ckpt["history"]
        if not resume:
            _save_json(config_path, saved)
        log(f"train-perception: {saved['dataset']['env']} {config.target} frame, "
            f"{len(train_idx)} training / {len(val_idx)} validation samples, "
            f"{saved['parameters']:,} parameters, {config.threads} threads, on {device}"
            + (f", resuming at step {step}" if step else ""))
        log(json.dumps(saved["train"]))

        def checkpoint():
            _save_torch(ckpt_path, {"model": model.state_dict(),
                                    "optimizer": optimizer.state_dict(),
                                    "scheduler": scheduler.state_dict(), "step": step,
                                    "elapsed_s": elapsed, "history": history})
            _save_json(os.path.join(out, HISTORY_NAME), history)

        def validate():
            t0 = time.perf_counter()
            metrics = evaluate(model, dataset, val_idx, config.val_batch_size)
            metrics.update(step=step, epoch=step / spe, elapsed_s=elapsed,
                           seconds=time.perf_counter() - t0)
            history["validation"].append(metrics)
            per_class = " ".join(f"{c} {metrics[f'iou@0.4/{c}']:.3f}"
                                 for c in dataset.manifest["classes"])
            pose = (f", pose error {metrics['pose/metres']:.2f} m {metrics['pose/degrees']:.1f} "
                    f"deg (medians)" if "pose/metres" in metrics else "")
            log(f"step {step} (epoch {step / spe:.2f}): val IoU@0.4 {metrics['iou@0.4']:.3f} "
                f"({per_class}), IoU@0.5 {metrics['iou@0.5']:.3f}{pose}")
            return metrics

        model.train()
        if config.sampler == "shuffle":
            sampler = DatasetShuffleSampler(dataset, train_idx, seed=config.seed)
        else:
            sampler = ShardGroupedSampler(dataset, train_idx, seed=config.seed)

        def training_item(i: int, epoch: int):
            item = dataset[i]
            if config.flip_east_west:  # the flip of sample i in an epoch is seeded by both
                draw = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch * 7919 + i)
                if float(torch.rand((), generator=draw)) < config.flip_east_west:
                    item = flip_east_west(item, dataset.manifest)
            return item
        bar = tqdm(total=config.steps, initial=step, disable=not progress, desc="train",
                   unit="step", dynamic_ncols=True)
        ran, start_invocation = 0, time.perf_counter()
        stopped = False
        try:
            while step < config.steps:
                epoch, position = divmod(step, spe)
                sampler.set_epoch(epoch)
                order = list(sampler)
                for b in range(position, spe):
                    if step >= config.steps:
                        break
                    if (stop_after is not None and ran >= stop_after) or (
                            config.max_minutes is not None and
                            time.perf_counter() - start_invocation > 60 * config.max_minutes):
                        stopped = True
                        break
                    t0 = time.perf_counter()
                    batch = to_device(collate([training_item(i, epoch) for i in order[
                        b * config.batch_size:(b + 1) * config.batch_size]]), device)
                    grounding = config.model.grounding
                    prediction = model.predict(
                        batch["images"], batch["intrinsics"], batch["rotations"],
                        batch["camera_valid"],
                        batch["world_poses"] if grounding == "true" else None)
                    loss = sigmoid_focal_loss(
                        prediction["logits"], batch["target"], config.focal_gamma,
                        config.focal_alpha,
                        mask=batch["visible"].unsqueeze(1) if config.loss_cells == "visible"
                        else None)
                    if grounding == "estimated":
                        loss = loss + config.pose_weight * pose_loss(
                            prediction["world_poses"], batch["world_poses"],
                            agent_alive(batch["camera_valid"], config.model.cameras_per_agent),
                            dataset.manifest["gt_cell_size"])
                    if not torch.isfinite(loss):
                        raise FloatingPointError(f"loss became {loss.item()} at step {step}")
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                    optimizer.step()
                    scheduler.step()
                    step, ran = step + 1, ran + 1
                    elapsed += time.perf_counter() - t0
                    loss_value = loss.detach().item()
                    history["loss"].append([step, loss_value])
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss_value:.4f}",
                                    lr=f"{scheduler.get_last_lr()[0]:.2e}", refresh=False)
                    if step % config.checkpoint_every == 0:
                        checkpoint()
                if stopped:
                    break
                if step % spe == 0 or step >= config.steps:
                    validate()
                    checkpoint()
        except KeyboardInterrupt:
            checkpoint()
            raise
        finally:
            bar.close()
        checkpoint()
        complete = step >= config.steps
        result = {"step": step, "complete": complete, "history": history,
                  "metrics": history["validation"][-1] if history["validation"] else None,
                  "elapsed_s": elapsed, "parameters": saved["parameters"], "out": out}
        if complete:
            _save_torch(os.path.join(out, MODEL_NAME),
                        {k: v.cpu() for k, v in model.state_dict().items()})
            _save_json(os.path.join(out, METRICS_NAME), {
                "validation": result["metrics"], "steps": step, "train_seconds": elapsed,
                "threads": config.threads, "device": str(device),
                "parameters": saved["parameters"],
                "samples_per_s": step * config.batch_size / elapsed if elapsed else None})
            m = result["metrics"]
            log(f"train-perception: {step} steps in {elapsed / 60:.1f} min of training, val "
                f"IoU@0.4 {m['iou@0.4']:.3f}; weights in {os.path.join(out, MODEL_NAME)}")
        else:
            log(f"train-perception: stopped at step {step} of {config.steps}; continue with "
                f"resume (--resume)")
        return result
    finally:
        torch.set_num_threads(threads_before)


def count_parameters(config: HEVCVTConfig) -> int:
    """Trainable parameters of a model of this config, without training it.

    Args:
        config: the sizes.

    Returns:
        The parameter count.
    """
    return HEVCVT(config).parameter_count()


__all__ = ["LOSS_CELLS", "RESUMABLE_CHANGES", "SAMPLERS", "PerceptionTrainConfig", "Predictions",
           "as_predictor", "build_model", "check_batch_size", "check_map_frame", "collate",
           "count_parameters", "dataset_geometry", "evaluate", "inference", "load_model",
           "model_probabilities", "train_perception"]

