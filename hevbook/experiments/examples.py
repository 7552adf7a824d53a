"""Qualitative predictions of the perception grid: what the seed-0 model of every cell predicts
on a few fixed held-out samples, small enough to commit beside the results.

For each dataset the same samples are used in every frame (the validation split of seed 0 is
the same whatever the target frame), so a figure can put the world-centric and ego-centric
predictions of one scene side by side:

* ``perception/DATASET/examples-images.npz``: ``images`` uint8 ``(samples, cameras, H, W, 3)``,
  ``samples`` (their indices in the dataset) and ``cameras_per_agent``, once per dataset;
* ``perception/DATASET/FRAME/seed0-examples.npz``: ``probabilities`` and ``target`` uint8
  ``(samples, classes, h, w)`` (probabilities times 255), ``samples``, ``classes``, and the
  map prior's ``prior`` uint8 ``(classes, h, w)``.
"""

from __future__ import annotations

import io
import os

import numpy as np

#: held-out samples per dataset
EXAMPLE_SAMPLES = 3


def example_indices(val_idx, n: int = EXAMPLE_SAMPLES) -> list[int]:
    """``n`` samples spread evenly over a validation split (the same split gives the same ones).

    Args:
        val_idx: the validation samples, in order.
        n: how many.

    Returns:
        Sample indices.

    Raises:
        ValueError: for fewer validation samples than ``n`` or ``n < 1``.
    """
    val_idx = [int(i) for i in val_idx]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if len(val_idx) < n:
        raise ValueError(f"{n} examples need at least {n} validation samples, got {len(val_idx)}")
    picks = np.linspace(0, len(val_idx) - 1, n + 2)[1:-1].round().astype(int)
    return [val_idx[k] for k in picks]


def examples_path(results_dir: str, run) -> str:
    """Where a perception run's examples go (beside its result).

    Args:
        results_dir: the profile's results directory.
        run: a :class:`~hevbook.experiments.run_specs.PerceptionRun`.

    Returns:
        The ``.npz`` path.
    """
    return os.path.join(results_dir, run.id + "-examples.npz")


def images_path(results_dir: str, dataset_name: str) -> str:
    """Where a dataset's example images go.

    Args:
        results_dir: the profile's results directory.
        dataset_name: the dataset's name in the grid (``"push_block-fixed"``, for instance).

    Returns:
        The ``.npz`` path.
    """
    return os.path.join(results_dir, "perception", dataset_name, "examples-images.npz")


def _save_npz(path: str, **arrays) -> None:
    from ..data.format import write_atomic

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_atomic(path, lambda f: f.write(buffer.getvalue()))


def write_examples(run, model, prior, dataset, val_idx, results_dir: str) -> str:
    """Predict the example samples with a trained model and store them (and, once per dataset,
    their camera images).

    Args:
        run: the :class:`~hevbook.experiments.run_specs.PerceptionRun`.
        model: its trained :class:`~hevbook.perception.model.HEVCVT`.
        prior: its :class:`~hevbook.perception.baselines.MapPrior`.
        dataset: the run's dataset, opened for its target frame.
        val_idx: the run's validation samples.
        results_dir: the results directory.

    Returns:
        The examples file's path.
    """
    import torch

    from ..perception.train import collate, model_probabilities

    picks = example_indices(val_idx)
    batch = collate([dataset[i] for i in picks])
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            probabilities = model_probabilities(model)(batch).cpu()
    finally:
        model.train(was_training)

    def to_u8(x):
        return np.asarray(torch.as_tensor(x).clamp(0, 1).mul(255).round(), dtype=np.uint8)

    path = examples_path(results_dir, run)
    _save_npz(path, probabilities=to_u8(probabilities), target=to_u8(batch["target"]),
              prior=to_u8(prior.occupancy), samples=np.array(picks, dtype=np.int64),
              classes=np.array(dataset.manifest["classes"]))
    images = images_path(results_dir, run.dataset.name)
    if not os.path.isfile(images):
        _save_npz(images, images=to_u8(batch["images"].permute(0, 1, 3, 4, 2)),
                  samples=np.array(picks, dtype=np.int64),
                  cameras_per_agent=np.int64(dataset.manifest["cameras_per_agent"]))
    return path


def scene_dependence(cell: dict) -> dict[str, dict[str, float]]:
    """How much one frame's predictions depend on their scene, class by class: the mean
    correlation (over the map's cells) of each example's predicted probabilities with the truth
    of its own scene, and with the truths of the other examples' scenes. A model that predicts
    the same map whatever its cameras show scores the same on both; one that reads its scene
    scores higher on its own.

    Args:
        cell: one frame of the ``"frames"`` of
            :func:`~hevbook.experiments.examples.read_examples`: ``"probabilities"`` and
            ``"target"`` of shape ``(samples, classes, h, w)`` and its ``"classes"``.

    Returns:
        ``{class: {"own": float, "other": float}}``; NaN where a map has one value everywhere
        (no correlation is defined).

    Raises:
        ValueError: for fewer than 2 examples, or predictions and truths of other shapes.
    """
    p, t = np.asarray(cell["probabilities"], float), np.asarray(cell["target"], float)
    if p.shape != t.shape or p.ndim != 4 or p.shape[1] != len(cell["classes"]):
        raise ValueError(f"probabilities {p.shape} and target {t.shape} must both be (samples, "
                         f"{len(cell['classes'])} classes, h, w)")
    n = p.shape[0]
    if n < 2:
        raise ValueError(f"scene dependence needs at least 2 examples, got {n}")

    def corr(a, b):
        a, b = a.ravel() - a.mean(), b.ravel() - b.mean()
        denominator = np.sqrt((a * a).sum() * (b * b).sum())
        return float((a * b).sum() / denominator) if denominator > 0 else float("nan")

    out = {}
    for c, name in enumerate(cell["classes"]):
        own = [corr(p[k, c], t[k, c]) for k in range(n)]
        other = [corr(p[k, c], t[j, c]) for k in range(n) for j in range(n) if j != k]
        out[str(name)] = {"own": float(np.mean(own)), "other": float(np.mean(other))}
    return out


def read_examples(results_dir: str, dataset_name: str) -> dict | None:
    """The stored examples of one dataset: its images and each frame's seed-0 predictions.

    Args:
        results_dir: the results directory.
        dataset_name: a dataset of the grid (``"push_block-fixed"``, ...).

    Returns:
        ``{"images": uint8 (samples, cameras, H, W, 3), "samples", "cameras_per_agent",
        "frames": {frame:
        {"probabilities", "target" (float in [0, 1]), "prior", "classes"}}}``, or ``None``
        without images.
    """
    from .run_specs import FRAMES

    path = images_path(results_dir, dataset_name)
    if not os.path.isfile(path):
        return None
    with np.load(path) as f:
        out = {"images": f["images"], "samples": f["samples"].tolist(), "frames": {},
               "cameras_per_agent": int(f["cameras_per_agent"])}
    for frame in FRAMES:
        p = os.path.join(results_dir, "perception", dataset_name, frame, "seed0-examples.npz")
        if not os.path.isfile(p):
            continue
        with np.load(p) as f:
            if f["samples"].tolist() != out["samples"]:
                continue  # made from another split: not the same scenes
            out["frames"][frame] = {"probabilities": f["probabilities"] / 255.0,
                                    "target": f["target"] / 255.0, "prior": f["prior"] / 255.0,
                                    "classes": [str(c) for c in f["classes"]]}
    return out
