"""The options every environment shares: the :class:`Option` record, its checks, the camera
rig's options and the frame options that separate what a frame sees from how its agents move.

Each env lists its options as a dict of :class:`Option` objects (its ``OPTIONS``), built from the
checks here, :func:`camera_options` and :func:`frame_options`;
:meth:`~hevbook.envs.base.ArenaEnv.resolve_options` checks every value against them and refuses a
bad one with a message that names the value and what is allowed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

@dataclass(frozen=True)
class Option:
    """One option of an env: default, check and a line of documentation.

    Args:
        default: the paper's value.
        check: returns ``None`` for a good value, else a phrase saying what is allowed.
        doc: what the option does.
    """

    default: Any
    check: Callable[[Any], str | None]
    doc: str


def int_in(lo: int, hi: int) -> Callable[[Any], str | None]:
    """A check for an integer in ``[lo, hi]``.

    Args:
        lo: the smallest allowed value.
        hi: the largest allowed value.

    Returns:
        ``check(x)``: ``None`` for a good value, else a phrase saying what is allowed.
    """
    def check(x):
        if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or not lo <= x <= hi:
            return f"an integer in [{lo}, {hi}]"
        return None
    return check


def float_in(lo: float, hi: float) -> Callable[[Any], str | None]:
    """A check for a real number in ``[lo, hi]``.

    Args:
        lo: the smallest allowed value.
        hi: the largest allowed value.

    Returns:
        ``check(x)``: ``None`` for a good value, else a phrase saying what is allowed.
    """
    def check(x):
        if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) \
                or not lo <= float(x) <= hi:
            return f"a number in [{lo}, {hi}]"
        return None
    return check


def is_bool(x) -> str | None:
    """A check for ``True`` or ``False``.

    Args:
        x: the value to check.

    Returns:
        ``None`` for a bool, else a phrase saying what is allowed.
    """
    return None if isinstance(x, (bool, np.bool_)) else "True or False"


def _camera_yaws(x) -> str | None:
    if (not isinstance(x, (tuple, list)) or not 1 <= len(x) <= 4
            or any(isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                   or not -180.0 <= float(v) <= 180.0 for v in x)):
        return "a tuple of 1 to 4 yaw angles in degrees, each in [-180, 180] (left positive)"
    return None


def camera_options(yaws: tuple) -> dict[str, Option]:
    """The options of an env's camera rig (:ref:`design notes <design-cameras>`): every agent
    carries one
    pinhole camera per yaw, mounted at ``camera_height`` with pitch 0 and the horizontal field
    of view ``camera_hfov``. The renderer reads them from ``env.options``.

    Args:
        yaws: the default yaw of each camera relative to the agent's heading, degrees, left
            positive.

    Returns:
        ``{"camera_yaws", "camera_height", "camera_hfov"}`` as :class:`Option` objects.
    """
    return {
        "camera_yaws": Option(tuple(yaws), _camera_yaws,
                              "yaw of each agent camera from the heading, degrees, left positive"),
        "camera_height": Option(1.35, float_in(0.2, 3.0), "height of the agent cameras"),
        "camera_hfov": Option(66.0, float_in(20.0, 150.0),
                              "horizontal field of view of the agent cameras, degrees "
                              "(Raspberry Pi Camera Module 3)"),
    }


#: the two controllers: ``compass`` snaps to a compass heading and pushes (``MultiDiscrete([3,
#: 3])``), ``turn`` turns, goes and strafes (``Discrete(7)``,
#: :data:`~hevbook.envs.base.EGO_ACTIONS`)
CONTROLLERS = ("compass", "turn")
#: how ``ego_extent`` shrinks what an ego grid covers: ``mask`` keeps its cells and blanks those
#: outside the smaller window, ``finer`` keeps the cell count and shrinks the cells
EGO_EXTENT_MODES = ("mask", "finer")
#: least side of the heading marker's square (``heading_marker``), world units
HEADING_MARKER_SIZE = 0.5
#: the channels ``heading_channels`` appends: the agent's own heading in the world frame
HEADING_CHANNELS = ("heading_cos", "heading_sin")


def _controller(x) -> str | None:
    if x is None or (isinstance(x, str) and x in CONTROLLERS):
        return None
    return f"None (the frame's own: compass in world, turn in the ego frames) or one of " \
           f"{list(CONTROLLERS)}"


def _ego_extent_mode(x) -> str | None:
    return None if isinstance(x, str) and x in EGO_EXTENT_MODES else \
        f"one of {list(EGO_EXTENT_MODES)}"


def _fraction(x) -> str | None:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) \
            or not 0.1 <= float(x) <= 1.0:
        return "a number in [0.1, 1.0] (a fraction of the world grid's side)"
    return None


def frame_options() -> dict[str, Option]:
    """The options every env shares for separating what a frame sees from how agents move
    (the fair Table 3's ablations); their defaults keep each frame's own controller and full grids.

    * ``controller``: ``None`` pairs the controller with the frame (``compass`` for ``world``,
      ``turn`` for ``ego`` and ``ego_forward``); ``"compass"`` or ``"turn"`` sets it, and the
      action space follows it.
    * ``ego_extent``: the side of the ``ego`` and ``ego_forward`` grids as a fraction of the
      world grid's (1: the same extent). ``ego_extent_mode`` says how: ``"mask"`` keeps the
      cells (size and count: the same network, the same resolution) and blanks every cell
      outside the smaller grid's window (:meth:`~hevbook.sensors.grid.GridSensor.window_mask`),
      so only the area seen changes; ``"finer"`` keeps the cell count and shrinks the cells, so
      the agent sees less but in more detail. The world frame refuses an extent below 1; the
      state and the ground truth keep their full extent.
    * ``heading_marker``: draw a square (``HEADING_MARKER_SIZE`` or one RL cell a side,
      whichever is larger) of each agent's own kind just in front of it in the RL grids and
      the state (not in the ground truth), so that an agent's heading can be read in every
      frame: a 1 x 1 box or a disc shows it only up to a quarter turn or not at all, which the
      ``turn`` controller needs in the world frame.
    * ``heading_channels``: append two constant channels to each agent's RL grid, its own
      heading in the world frame as ``(1 + cos)/2`` and ``(1 + sin)/2`` (channels
      ``heading_cos`` and ``heading_sin``), so that the ``turn`` controller can be paired with
      world grids without the agent having to find its heading in a few cells of its grid. The
      marker above is a shape a convolution must pick out from the agent's body: on Push Block
      ``coop`` with world grids and the turning controller, teams with markers had not finished
      the warm-up after 4 M agent steps (:ref:`design notes <design-reporting>`).

    Returns:
        ``{"controller", "ego_extent", "ego_extent_mode", "heading_marker",
        "heading_channels"}`` as :class:`Option` objects.
    """
    return {
        "controller": Option(None, _controller,
                             "None (the frame's: compass in world, turn in ego frames), "
                             "'compass' or 'turn'; the action space follows it"),
        "ego_extent": Option(1.0, _fraction,
                             "side of the ego grids as a fraction of the world grid's "
                             "(ego frames only)"),
        "ego_extent_mode": Option("mask", _ego_extent_mode,
                                  "'mask': same cells, those outside the smaller window blank; "
                                  "'finer': same cell count, smaller cells"),
        "heading_marker": Option(False, is_bool,
                                 "draw a small square in front of every agent in the RL grids "
                                 "and the state, so headings show in every frame"),
        "heading_channels": Option(False, is_bool,
                                   "append each agent's own heading in the world frame to its RL "
                                   "grid as two constant channels, (1 + cos)/2 and (1 + sin)/2"),
    }
