"""Grid sensors: top-down occupancy grids in the world, ego and ego-forward frames."""

from .grid import AGENT_CHANNELS, FRAMES, Channel, Footprints, GridSensor, rasterize

__all__ = ["AGENT_CHANNELS", "FRAMES", "Channel", "Footprints", "GridSensor", "rasterize"]
