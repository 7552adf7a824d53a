"""Drawing: top-down debug images and episode animations (cameras come later)."""

from .topdown import KIND_COLORS, episode_animation, render_topdown

__all__ = ["KIND_COLORS", "episode_animation", "render_topdown"]
