"""How fast HEV-CVT trains and predicts (``hevbook bench perception``).

For each scale, a model of that scale's config sees random images with a rig of Push Block's
shape (3 agents x 2 cameras, the dataset's ``K`` and ``R``):

* **parameters** of the model;
* **training step** at batch 4: forward, focal loss, backward, gradient clipping and an AdamW
  step (data loading excluded), the median of ``steps`` timed steps after warm-up;
* **inference** at batch 1 (a sample is every camera of one decision) in eval mode without
  gradients: samples per second, the best of ``repeats`` runs.

The CPU scale is measured at ``threads`` threads (2 by default, the targets' setting) and again
on one thread (``one_thread`` in its row): on a machine busy with other work, two threads that
wait for each other at every operation can be many times slower than one.

The CPU scale is the book's (small CNN, 120 x 56); the paper scale is EfficientNet-B4 at
480 x 224 (design notes: :ref:`design-cameras`, :ref:`design-hev-cvt`). On a machine without a GPU
the paper scale gives its
parameters and one timed inference sample only: a batch-4 training step of B4 at 480 x 224 took
about a minute and a half on one contended CPU core here, too long for ``bench all``; with CUDA
it is measured in full on the GPU. Targets (the CPU
scale, 2 threads, machine otherwise idle): a training step in at most 150 ms and at least 60
samples per second of inference. Other processes slow every figure, so the load average before
and after the run is recorded beside them.
"""

from __future__ import annotations

import os
import statistics
import time

import torch

from .losses import sigmoid_focal_loss
from .model import HEVCVT, HEVCVTConfig

#: targets at CPU scale, 2 threads.
PERCEPTION_TARGETS = {"train_step_ms_batch4": 150.0, "inference_samples_per_s_batch1": 60.0}
#: ``(name, model config, image (width, height))`` of each measured scale.
SCALES = (
    ("cpu", HEVCVTConfig(backbone="cnn"), (120, 56)),
    ("paper", HEVCVTConfig(backbone="efficientnet-b4"), (480, 224)),
)


def _rig(width: int, height: int, batch: int):
    from ..render.camera import CameraRig, PinholeCamera

    rig = CameraRig(PinholeCamera(width, height), (33.0, -33.0))
    K = torch.as_tensor(rig.camera.K, dtype=torch.float32)
    R = torch.as_tensor(rig.rotations(), dtype=torch.float32).repeat(3, 1, 1)
    return K.expand(batch, 6, 3, 3), R.expand(batch, 6, 3, 3)


def measure_scale(config: HEVCVTConfig, image_size, steps: int = 10, repeats: int = 3,
                  inference_samples: int = 30, train: bool = True, device: str = "cpu",
                  seed: int = 0) -> dict:
    """Parameters, training-step time at batch 4 and inference rate at batch 1 of one model.

    Args:
        config: the model's sizes (6 cameras).
        image_size: ``(width, height)`` of the camera images.
        steps: timed training steps (after 2 warm-up steps); the median is reported.
        repeats: inference runs of ``inference_samples`` samples; the best is reported.
        inference_samples: samples per inference run.
        train: time training steps (``train_step_ms_batch4`` is ``None`` without).
        device: ``"cpu"`` or ``"cuda"``.
        seed: the model's initialisation and the random images.

    Returns:
        ``{"parameters", "train_step_ms_batch4", "train_step_ms_all",
        "inference_samples_per_s_batch1", "image_size", "device"}``.

    Raises:
        ValueError: for a ``steps``, ``repeats`` or ``inference_samples`` below 1.
    """
    for name, v in (("steps", steps), ("repeats", repeats),
                    ("inference_samples", inference_samples)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    torch.manual_seed(seed)
    width, height = image_size
    model = HEVCVT(config).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    images = torch.rand(4, config.n_cameras, 3, height, width, device=device)
    K, R = (t.to(device) for t in _rig(width, height, 4))
    target = (torch.rand(4, config.classes, *config.map_size, device=device) < 0.05).float()

    def sync():
        if device != "cpu":
            torch.cuda.synchronize()

    times = []
    model.train()
    for i in range(steps + 2 if train else 0):
        sync()
        start = time.perf_counter()
        loss = sigmoid_focal_loss(model(images, K, R), target)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()
        sync()
        if i >= 2:
            times.append(time.perf_counter() - start)
    model.eval()
    best = 0.0
    with torch.no_grad():
        if train:  # warm-up
            model(images[:1], K[:1], R[:1])
        for _ in range(repeats):
            sync()
            start = time.perf_counter()
            for _ in range(inference_samples):
                model(images[:1], K[:1], R[:1])
            sync()
            best = max(best, inference_samples / (time.perf_counter() - start))
    return {"parameters": model.parameter_count(), "image_size": list(image_size),
            "device": device,
            "train_step_ms_batch4": 1e3 * statistics.median(times) if times else None,
            "train_step_ms_all": [1e3 * t for t in times],
            "inference_samples_per_s_batch1": best}


def bench_perception(steps: int | None = None, repeats: int = 3, threads: int = 2,
                     scales=("cpu", "paper"), progress: bool = True) -> dict:
    """Measure every scale of :data:`SCALES` (see the module docstring).

    Args:
        steps: timed training steps at CPU scale (default 20); the paper scale, on a GPU,
            times a fifth of them (at least 2).
        repeats: inference runs per scale; the best is kept.
        threads: torch threads during the measurement (restored after).
        scales: which scales to measure: ``"cpu"``, ``"paper"``.
        progress: print a line per scale.

    Returns:
        ``{"benchmark": "perception", "threads", "load_average_before", "load_average_after",
        "targets", "rows": [{"scale", "backbone", "parameters", "train_step_ms_batch4",
        "inference_samples_per_s_batch1", ...}]}``.

    Raises:
        ValueError: for an unknown scale or bad sizes.
    """
    from ..provenance import run_machine_info

    known = [name for name, _, _ in SCALES]
    for s in scales:
        if s not in known:
            raise ValueError(f"unknown scale {s!r}; allowed: {known}")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    steps = 20 if steps is None else steps
    before_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    load_before = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    rows = []
    try:
        for name, config, size in SCALES:
            if name not in scales:
                continue
            if name == "paper":
                cuda = torch.cuda.is_available()
                row = measure_scale(config, size, steps=max(2, steps // 5), repeats=repeats
                                    if cuda else 1, inference_samples=10 if cuda else 1,
                                    train=cuda, device="cuda" if cuda else "cpu")
                if not cuda:
                    row["note"] = ("no GPU: parameters and one inference sample only; a batch-4 "
                                   "training step takes minutes on a CPU")
            else:
                row = measure_scale(config, size, steps=steps, repeats=repeats)
            row.update(scale=name, backbone=config.backbone, batch_train=4, batch_inference=1,
                       threads=threads)
            if name == "cpu":
                row["targets"] = dict(PERCEPTION_TARGETS)
                row["meets_targets"] = (
                    row["train_step_ms_batch4"] <= PERCEPTION_TARGETS["train_step_ms_batch4"]
                    and row["inference_samples_per_s_batch1"]
                    >= PERCEPTION_TARGETS["inference_samples_per_s_batch1"])
            rows.append(row)
            if name == "cpu" and threads > 1:
                # beside it, one thread: on a busy machine, threads that wait on each other at
                # every operation can be many times slower than one thread alone
                torch.set_num_threads(1)
                single = measure_scale(config, size, steps=steps, repeats=repeats)
                torch.set_num_threads(threads)
                single.update(scale="cpu", backbone=config.backbone, batch_train=4,
                              batch_inference=1, threads=1)
                row["one_thread"] = single
            if progress:
                step_ms = row["train_step_ms_batch4"]
                step_s = "not measured" if step_ms is None else f"{step_ms:8.1f} ms"
                print(f"{name:<6} {config.backbone:<16} {size[0]}x{size[1]} "
                      f"{row['parameters']:>10,} parameters  train step (batch 4) "
                      f"{step_s}  inference (batch 1) "
                      f"{row['inference_samples_per_s_batch1']:7.1f} samples/s  "
                      f"({threads} threads)", flush=True)
                if "one_thread" in row:
                    one = row["one_thread"]
                    print(f"{'':<6} {'':<16} {'':<7}  {'':>10}  one thread:          "
                          f"{one['train_step_ms_batch4']:8.1f} ms  inference (batch 1) "
                          f"{one['inference_samples_per_s_batch1']:7.1f} samples/s", flush=True)
    finally:
        torch.set_num_threads(before_threads)
    load_after = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return {"benchmark": "perception", "threads": threads, "steps": steps, "repeats": repeats,
            "machine": run_machine_info(), "load_average_before": load_before,
            "load_average_after": load_after, "targets": dict(PERCEPTION_TARGETS), "rows": rows}
