"""Which cells of a top-down map the team's cameras can see: the per-cell visibility mask.

A cell is *visible* when its centre, a point on the floor, lies inside the view frustum of at
least one live camera: in front of the optical centre, projecting inside the image (pixel
centres at integer coordinates, so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``), and,
with ``max_range``, no farther than that along the floor from the camera. Each camera's pose
comes from its agent's true pose and the rig's ``R`` and height
(:meth:`hevbook.render.camera.CameraRig.world_to_camera`), its projection from the rig's ``K``.

Occlusion is not modelled: a cell behind a wall or a block still counts as visible when it is
inside a frustum. So the mask is an upper bound of what the cameras see; it removes the cells
that no camera could show at all (behind the team, below the near edge of every image: with
level cameras at 1.35 m and a 66-degree horizontal field of view at 120 x 56 pixels, the nearest
floor a camera sees is about 4.4 m away). The Cross-View Transformer filters its labels the same
way, by visibility (Zhou and Krähenbühl, CVPR 2022, from the nuScenes visibility tokens).
"""

from __future__ import annotations

import math

import numpy as np


def visible_cells(cell_centers, agent_poses, alive, rig, max_range: float | None = None
                  ) -> np.ndarray:
    """The cells whose centres lie on the floor inside at least one live camera's frustum.

    Args:
        cell_centers: world ``(x, y)`` of every cell centre, ``(h, w, 2)``
            (:meth:`hevbook.sensors.grid.GridSensor.cell_centers`).
        agent_poses: ``(n_agents, 3)`` true ``(x, y, heading)`` of every agent.
        alive: ``(n_agents,)`` bools: only live agents' cameras count.
        rig: the :class:`~hevbook.render.camera.CameraRig` every agent carries.
        max_range: the farthest floor distance from a camera (metres) that counts, or ``None``
            for no limit.

    Returns:
        bool ``(h, w)``.

    Raises:
        ValueError: for shapes that do not fit or a ``max_range`` that is not a positive number.
    """
    centers = np.asarray(cell_centers, dtype=np.float64)
    poses = np.asarray(agent_poses, dtype=np.float64)
    alive = np.asarray(alive, dtype=bool)
    if centers.ndim != 3 or centers.shape[-1] != 2:
        raise ValueError(f"cell_centers must be (h, w, 2), got {centers.shape}")
    if poses.ndim != 2 or poses.shape[1] != 3 or alive.shape != (poses.shape[0],):
        raise ValueError(f"agent_poses must be (n_agents, 3) and alive (n_agents,), got "
                         f"{poses.shape} and {alive.shape}")
    if max_range is not None and (isinstance(max_range, bool)
                                  or not isinstance(max_range, (int, float))
                                  or not math.isfinite(max_range) or max_range <= 0):
        raise ValueError(f"max_range must be a positive number of metres or None, got "
                         f"{max_range!r}")
    h, w = centers.shape[:2]
    floor = np.concatenate([centers.reshape(-1, 2), np.zeros((h * w, 1))], axis=1)
    camera = rig.camera
    seen = np.zeros(h * w, dtype=bool)
    for pose in poses[alive]:
        R_wc, t_wc = rig.world_to_camera(pose)
        if max_range is not None:
            near = np.hypot(floor[:, 0] - pose[0], floor[:, 1] - pose[1]) <= max_range
        else:
            near = np.ones(h * w, dtype=bool)
        for k in range(R_wc.shape[0]):
            cam = floor @ R_wc[k].T + t_wc[k]
            uv = camera.project(cam)
            with np.errstate(invalid="ignore"):
                inside = ((cam[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5)
                          & (uv[:, 1] >= -0.5) & (uv[:, 1] <= camera.height - 0.5))
            seen |= inside & near
    return seen.reshape(h, w)
