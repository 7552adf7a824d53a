"""The training loss of HEV-CVT: the sigmoid focal loss (Lin et al. 2017), as CVT trains with it.

For a logit ``x`` with probability ``p = sigmoid(x)`` and a 0/1 target ``y``, with
``p_t = p`` where ``y = 1`` and ``1 - p`` where ``y = 0``::

    FL(x, y) = alpha_t * (1 - p_t) ** gamma * BCE(x, y),   alpha_t = alpha y + (1 - alpha)(1 - y)

``gamma = 2`` damps the loss of the many cells that are already easy (the empty floor), so the
few occupied cells carry the gradient. CVT (:ref:`design notes <design-hev-cvt>`) trains with
``alpha`` off (no
``alpha_t`` factor). An early probe of the paper's variant on Push Block found that agent and
block probabilities never rose to the 0.4 threshold with alpha off, while ``alpha = 0.75``
(weighting the occupied cells three to one) learned them, so 0.75 is the default of
:class:`hevbook.perception.train.PerceptionTrainConfig` and ``None`` turns it off. The grounded
model learns either way, and 0.75 only moves where its best threshold lies (0.52 to 0.56 against
0.42 to 0.46 with alpha off; the loss row of the :ref:`design notes <design-hev-cvt>` gives the
measurement), and a new model should train with alpha off so that 0.4 means what the paper means.

With ``mask`` the loss counts only the cells it marks (CVT trains on visible cells only,
filtering its labels by visibility; :mod:`hevbook.data.visibility` gives the mask here):
``"mean"`` then averages over the marked cells alone.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0,
                       alpha: float | None = 0.75, reduction: str = "mean",
                       mask: torch.Tensor | None = None) -> torch.Tensor:
    """The sigmoid focal loss of logits against 0/1 (or soft) targets.

    Args:
        logits: raw scores, any shape.
        target: the same shape, values in [0, 1].
        gamma: the focusing exponent, at least 0 (0 with ``alpha=None`` is plain BCE).
        alpha: the weight of positive cells, in [0, 1]; ``None`` for no weighting (CVT's
            "alpha off").
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.
        mask: count only the elements where it is True; bool, broadcastable to the logits'
            shape (a ``(B, 1, h, w)`` visibility mask for ``(B, classes, h, w)`` logits).
            ``"mean"`` divides by the number of elements counted (and gives 0 when there are
            none); ``"none"`` gives 0 where the mask is False. ``None``: every element.

    Returns:
        The loss, a scalar (or per element with ``reduction="none"``).

    Raises:
        ValueError: for mismatched shapes, a negative ``gamma``, an ``alpha`` outside [0, 1],
            an unknown ``reduction`` or a mask that does not broadcast to the logits.
    """
    if logits.shape != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} "
                         f"must have the same shape")
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or gamma < 0:
        raise ValueError(f"gamma must be a number >= 0, got {gamma!r}")
    if alpha is not None and (isinstance(alpha, bool) or not isinstance(alpha, (int, float))
                              or not 0.0 <= alpha <= 1.0):
        raise ValueError(f"alpha must be a number in [0, 1] or None, got {alpha!r}")
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"unknown reduction {reduction!r}; allowed: ['mean', 'sum', 'none']")
    target = target.to(logits.dtype)
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t) ** gamma
    if alpha is not None:
        loss = loss * (alpha * target + (1 - alpha) * (1 - target))
    if mask is not None:
        mask = torch.as_tensor(mask, device=loss.device)
        try:
            mask = torch.broadcast_to(mask.bool(), loss.shape)
        except RuntimeError:
            raise ValueError(f"mask {tuple(mask.shape)} does not broadcast to the logits' shape "
                             f"{tuple(loss.shape)}") from None
        loss = loss * mask.to(loss.dtype)
        if reduction == "mean":
            return loss.sum() / mask.sum().clamp(min=1).to(loss.dtype)
    if reduction == "mean":
        return loss.mean()
    if reduction == "sum":
        return loss.sum()
    return loss
