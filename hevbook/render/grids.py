"""Grid observations as pictures: each channel painted in its class colour, north or heading up."""

from __future__ import annotations

import numpy as np

#: RGB colour of each grid channel name (the paper's figure: controller blue, allies green,
#: blocks in red shades).
CHANNEL_COLORS = {
    "self": (40, 90, 230), "allies": (40, 170, 60), "agent": (40, 90, 230),
    "block": (200, 30, 30), "goal": (150, 225, 150), "wall": (110, 110, 120),
    "door": (150, 100, 40), "portal": (150, 80, 200), "key": (240, 200, 30),
    "dragon": (20, 120, 40), "target": (255, 140, 0), "puck": (210, 40, 40),
    "placed_puck": (120, 40, 40),
}
#: colour of an empty cell.
GRID_BACKGROUND = (245, 243, 238)


def grid_rgb(grid: np.ndarray, channel_names, cell_px: int = 1) -> np.ndarray:
    """Paint a ``(C, H, W)`` grid as an ``(H * cell_px, W * cell_px, 3)`` uint8 image.

    Channels are painted in order, later ones on top; a cell's colour fades towards the
    background with the channel's value (so blocks of size 1, 2, 3 show as three shades).

    Args:
        grid: ``(C, H, W)`` values in [0, 1].
        channel_names: one name per channel (colours from :data:`CHANNEL_COLORS`).
        cell_px: pixels per cell side.

    Returns:
        uint8 ``(H * cell_px, W * cell_px, 3)``.

    Raises:
        ValueError: when the number of names differs from the number of channels.
    """
    grid = np.asarray(grid)
    names = list(channel_names)
    if grid.ndim != 3 or grid.shape[0] != len(names):
        raise ValueError(f"grid of shape {grid.shape} needs one name per channel, got "
                         f"{len(names)} names {names}")
    img = np.empty((*grid.shape[1:], 3), dtype=np.float32)
    img[:] = GRID_BACKGROUND
    rank = {"allies": 1, "agent": 2, "self": 3}  # agents on top, the observer last
    order = sorted(range(len(names)), key=lambda c: rank.get(names[c], 0))
    for c in order:
        value = grid[c][..., None]
        color = np.array(CHANNEL_COLORS.get(names[c], (90, 90, 90)), dtype=np.float32)
        shade = 0.35 + 0.65 * value  # value 1 is the full colour, small values are lighter
        paint = GRID_BACKGROUND + (color - GRID_BACKGROUND) * shade
        img = np.where(value > 0, paint, img)
    img = img.astype(np.uint8)
    if cell_px > 1:
        img = img.repeat(cell_px, axis=0).repeat(cell_px, axis=1)
    return img
