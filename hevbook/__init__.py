"""hevbook: the Herd's Eye View (Nash, Vardy, Churchill), rebuilt in Python.

The names a reader needs first:

* :func:`make_env` makes one of the three environments in one of the three frames.
* :class:`GridSensor` draws top-down grids in the world, ego and ego-forward frames.
* :func:`seed_everything` and :func:`get_profile` (``ci``, ``book``, ``paper``).
"""

from __future__ import annotations

__version__ = "0.1.0"

from .envs import ENVS, make_env
from .profiles import get_profile, seed_everything
from .sensors.grid import Channel, Footprints, GridSensor

ENV_NAMES = tuple(sorted(ENVS))
FRAMES = ("world", "ego", "ego_forward")

__all__ = ["Channel", "ENV_NAMES", "FRAMES", "Footprints", "GridSensor", "__version__",
           "get_profile", "make_env", "seed_everything"]
