"""Compact copies of trained HEV-CVT weights, for shipping beside the book.

A shipped checkpoint must stay under 2 MiB. The paper variant at CPU scale (1.0 M parameters)
fits in float16; the grounded variant (:mod:`hevbook.perception.grounding`) does not. So
:func:`compact_state_dict` stores every large weight as int8 with one float16 scale per output
row (symmetric, round to nearest: ``w = q * scale``, ``|q| <= 127``) and the rest in float16;
:func:`expand_state_dict` turns it back into float32 tensors, and
:func:`~hevbook.perception.train.load_model` does so whenever it meets a compact file. It is
still a plain ``state_dict`` of tensors, loaded with ``torch.load(..., weights_only=True)``.

The rounding error of a row is at most half its scale, ``max|w| / 254``; :func:`ship_model`
reports the largest weight change relative to its tensor's range, and what it does to a model's
IoU is measured by scoring the shipped copy beside the trained one
(``book/checkpoints/perception/README.md``).
"""

from __future__ import annotations

import json
import os
import shutil

import torch

#: the suffix of the scale that goes with an int8 tensor in a compact state dict.
SCALE_SUFFIX = "::int8_scale"
#: float tensors with at least this many elements are stored as int8.
INT8_MIN_ELEMENTS = 4096


def compact_state_dict(state: dict, min_elements: int = INT8_MIN_ELEMENTS) -> dict:
    """A compact copy of a state dict (see the module docstring).

    Args:
        state: a model's ``state_dict``.
        min_elements: float tensors at least this large, of two or more dimensions, become
            int8 with a float16 scale per row; other float tensors become float16.

    Returns:
        A new dict of tensors.
    """
    out = {}
    for name, t in state.items():
        t = t.detach().cpu()
        if not t.is_floating_point():
            out[name] = t.clone()
        elif t.dim() >= 2 and t.numel() >= min_elements:
            rows = t.float().reshape(t.shape[0], -1)
            scale = (rows.abs().amax(dim=1) / 127.0).clamp(min=1e-12)
            out[name] = torch.round(rows / scale[:, None]).clamp(-127, 127).to(
                torch.int8).reshape(t.shape)
            out[name + SCALE_SUFFIX] = scale.to(torch.float16)
        else:
            out[name] = t.to(torch.float16)
    return out


def expand_state_dict(state: dict) -> dict:
    """The float32 state dict of a compact (or float16, or plain) one.

    Args:
        state: a state dict, compact or not.

    Returns:
        A new dict: every float tensor in float32, every int8 tensor with a scale multiplied
        back.
    """
    out = {}
    for name, t in state.items():
        if name.endswith(SCALE_SUFFIX):
            continue
        scale = state.get(name + SCALE_SUFFIX)
        if scale is not None:
            rows = t.float().reshape(t.shape[0], -1) * scale.float()[:, None]
            out[name] = rows.reshape(t.shape)
        else:
            out[name] = t.float() if t.is_floating_point() else t
    return out


def ship_model(run_dir: str, out_dir: str, files=("config.json", "metrics.json",
                                                   "history.json")) -> dict:
    """Copy a finished training run's description and its weights, compacted, to ``out_dir``.

    Args:
        run_dir: the run directory ``train_perception`` wrote (with ``model.pt``).
        out_dir: where the shipped copy goes (made if missing).
        files: the files copied as they are.

    Returns:
        ``{"bytes": size of the shipped model.pt, "max_relative_error": the largest change of
        a weight over the largest magnitude in its tensor}``.

    Raises:
        FileNotFoundError: without ``model.pt`` or one of ``files`` in ``run_dir``.
    """
    from ..data.format import write_atomic

    state = torch.load(os.path.join(run_dir, "model.pt"), map_location="cpu",
                       weights_only=True)
    compact = compact_state_dict(state)
    os.makedirs(out_dir, exist_ok=True)
    for name in files:
        shutil.copyfile(os.path.join(run_dir, name), os.path.join(out_dir, name))
    path = os.path.join(out_dir, "model.pt")
    write_atomic(path, lambda f: torch.save(compact, f))
    back = expand_state_dict(compact)
    error = max((float((back[k] - v.float()).abs().max() / v.float().abs().max().clamp(min=1e-12))
                 for k, v in state.items() if v.is_floating_point() and v.numel()), default=0.0)
    summary = {"bytes": os.path.getsize(path), "max_relative_error": error}
    text = json.dumps(summary, indent=2) + "\n"
    write_atomic(os.path.join(out_dir, "shipped.json"), lambda f: f.write(text.encode()))
    return summary


__all__ = ["INT8_MIN_ELEMENTS", "SCALE_SUFFIX", "compact_state_dict", "expand_state_dict",
           "ship_model"]
