"""The three cooperative environments (PettingZoo Parallel API) and :func:`make_env`."""

from __future__ import annotations

from .base import EGO_ACTIONS, ArenaEnv, EpisodeOver
from .dungeon_escape import DungeonEscapeEnv
from .planar_construction import PlanarConstructionEnv
from .push_block import PushBlockEnv

ENVS: dict[str, type[ArenaEnv]] = {
    "push_block": PushBlockEnv,
    "dungeon_escape": DungeonEscapeEnv,
    "planar_construction": PlanarConstructionEnv,
}


def make_env(name: str, frame: str = "world", render_mode: str | None = None,
             preset: str | None = None, **options) -> ArenaEnv:
    """Make one of the hevbook environments.

    Args:
        name: ``"push_block"``, ``"dungeon_escape"`` or ``"planar_construction"``.
        frame: ``"world"`` (the Herd's Eye View), ``"ego"`` or ``"ego_forward"``: the frame of
            the grid observation and, unless the ``controller`` option says otherwise
            (:func:`~hevbook.envs.options.frame_options`), of the controller.
        render_mode: ``None`` or ``"rgb_array"`` (a top-down image from ``env.render()``).
        preset: a named preset of the env (``env.PRESETS``), applied before ``options``.
        **options: env options (``env.OPTIONS``); defaults are the paper's values.

    Returns:
        A PettingZoo ``ParallelEnv``.

    Raises:
        ValueError: for an unknown name, frame, render mode, preset or option, or an option out
            of range.
    """
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; allowed: {sorted(ENVS)}")
    return ENVS[name](frame=frame, render_mode=render_mode, preset=preset, **options)


__all__ = ["ArenaEnv", "DungeonEscapeEnv", "EGO_ACTIONS", "ENVS", "EpisodeOver",
           "PlanarConstructionEnv", "PushBlockEnv", "make_env"]
