"""Drawing: agent cameras and the software renderer, top-down debug images, grid pictures and
episode animations."""

from .camera import CameraRig, PinholeCamera, debug_camera, views_montage
from .grids import CHANNEL_COLORS, GRID_BACKGROUND, grid_rgb
from .raster import SceneRenderer
from .topdown import KIND_COLORS, episode_animation, render_topdown

__all__ = ["CHANNEL_COLORS", "GRID_BACKGROUND", "KIND_COLORS", "CameraRig", "PinholeCamera",
           "SceneRenderer", "debug_camera", "episode_animation", "grid_rgb", "render_topdown",
           "views_montage"]
