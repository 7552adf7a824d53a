"""Drawing: top-down debug images, grid pictures and episode animations (cameras come later)."""

from .grids import CHANNEL_COLORS, GRID_BACKGROUND, grid_rgb
from .topdown import KIND_COLORS, episode_animation, render_topdown

__all__ = ["CHANNEL_COLORS", "GRID_BACKGROUND", "KIND_COLORS", "episode_animation", "grid_rgb", "render_topdown"]
