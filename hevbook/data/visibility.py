"""Which cells of a top-down map the team's cameras can see: the per-cell visibility mask.

A cell is *visible* when its centre, a point on the floor, lies inside the view frustum of at
least one live camera: in front of the optical centre, projecting inside the image (pixel
centres at integer coordinates, so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``), and,
with ``max_range``, no farther than that along the floor from the camera. Each camera's pose
comes from its agent's true pose and the rig's ``R`` and height
(:meth:`hevbook.render.camera.CameraRig.world_to_camera`), its projection from the rig's ``K``.

Without ``occluders`` occlusion is not modelled: a cell behind a wall or a block still counts
as visible when it is inside a frustum. So that mask is an upper bound of what the cameras see;
it removes the cells that no camera could show at all (behind the team, below the near edge of
every image: with level cameras at 1.35 m and a 66-degree horizontal field of view at 120 x 56
pixels, the nearest floor a camera sees is about 4.5 m away). With ``occluders`` (the scene's
footprints as prisms of their kinds' heights, :class:`~hevbook.sensors.grid.Footprints`), a
cell also needs a clear line of sight: the segment from the optical centre down to the cell's
centre on the floor must pass above every other object (an object standing on the cell itself
does not hide it: the camera sees that object, which is what the cell's label is about); the
camera's own agent never hides anything. The Cross-View Transformer filters its labels the same
way, by visibility (Zhou and Krähenbühl, CVPR 2022, from the nuScenes visibility tokens).
"""

from __future__ import annotations

import math

import numpy as np


def _box_entry_exit(start, step, center, half, angle):
    """Parameters ``(t_in, t_out)``, ``(M, J)``, where segments ``start + t step`` (``(2,)``,
    ``(M, 2)``) are inside oriented boxes ``J``; ``t_in > t_out`` where they miss."""
    c, s = np.cos(angle), np.sin(angle)  # (J,)
    rel = start[None, :] - center  # (J, 2)
    d = np.stack([rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c], axis=1)
    e = np.stack([step[:, None, 0] * c + step[:, None, 1] * s,
                  -step[:, None, 0] * s + step[:, None, 1] * c], axis=2)  # (M, J, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = (-half[None] - d[None]) / e
        hi = (half[None] - d[None]) / e
    t0, t1 = np.minimum(lo, hi), np.maximum(lo, hi)
    parallel = np.abs(e) < 1e-12  # no motion along the axis: inside for all t, or never
    inside = np.abs(d[None]) <= half[None]
    t0 = np.where(parallel, np.where(inside, -np.inf, np.inf), t0)
    t1 = np.where(parallel, np.where(inside, np.inf, -np.inf), t1)
    return t0.max(axis=2), t1.min(axis=2)


def _disc_entry_exit(start, step, center, radius):
    """Like :func:`_box_entry_exit` for discs."""
    rel = start[None, :] - center  # (J, 2)
    a = (step ** 2).sum(axis=1)[:, None]  # (M, 1)
    b = 2 * step @ rel.T  # (M, J)
    c = (rel ** 2).sum(axis=1)[None, :] - radius[None, :] ** 2
    disc = b ** 2 - 4 * a * c
    root = np.sqrt(np.where(disc >= 0, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(disc >= 0, (-b - root) / (2 * a), np.inf)
        t1 = np.where(disc >= 0, (-b + root) / (2 * a), -np.inf)
    return t0, t1


def _occluded(camera_xy, height, floor, occluders, heights, agent):
    """Whether each floor point's line of sight from a camera at ``camera_xy`` and ``height``
    passes through an object (not the camera's own agent, nor one that covers the point)."""
    hidden = np.zeros(len(floor), dtype=bool)
    if len(floor) == 0:
        return hidden
    step = floor - camera_xy[None, :]
    parts = []
    fp = occluders
    kind_height = np.array([float(heights.get(k, 0.0)) for k in fp.kinds] or [0.0])
    if len(fp.box_center):
        keep = (kind_height[fp.box_kind] > 0) & (fp.box_agent != agent)
        if keep.any():
            t0, t1 = _box_entry_exit(camera_xy, step, fp.box_center[keep], fp.box_half[keep],
                                     fp.box_angle[keep])
            parts.append((t0, t1, kind_height[fp.box_kind[keep]]))
    if len(fp.disc_center):
        keep = (kind_height[fp.disc_kind] > 0) & (fp.disc_agent != agent)
        if keep.any():
            t0, t1 = _disc_entry_exit(camera_xy, step, fp.disc_center[keep],
                                      fp.disc_radius[keep])
            parts.append((t0, t1, kind_height[fp.disc_kind[keep]]))
    for t0, t1, h in parts:
        # the ray is at height height * (1 - t): below the object's top from t >= 1 - h / height
        low = np.maximum(np.maximum(t0, 0.0), 1.0 - h[None, :] / height)
        covers_point = t1 >= 1.0 - 1e-9  # the object stands on the point: it does not hide it
        hidden |= ((low <= np.minimum(t1, 1.0)) & (low < 1.0) & ~covers_point).any(axis=1)
    return hidden


def visible_cells(cell_centers, agent_poses, alive, rig, max_range: float | None = None,
                  occluders=None, heights: dict | None = None) -> np.ndarray:
    """The cells whose centres lie on the floor inside at least one live camera's frustum.

    Args:
        cell_centers: world ``(x, y)`` of every cell centre, ``(h, w, 2)``
            (:meth:`hevbook.sensors.grid.GridSensor.cell_centers`).
        agent_poses: ``(n_agents, 3)`` true ``(x, y, heading)`` of every agent.
        alive: ``(n_agents,)`` bools: only live agents' cameras count.
        rig: the :class:`~hevbook.render.camera.CameraRig` every agent carries.
        max_range: the farthest floor distance from a camera (metres) that counts, or ``None``
            for no limit.
        occluders: the scene's :class:`~hevbook.sensors.grid.Footprints` (``env.footprints()``)
            to test lines of sight against, or ``None`` for no occlusion.
        heights: with ``occluders``, the height of each kind in metres (``env.KIND_HEIGHTS``);
            kinds not named, or of height 0, hide nothing.

    Returns:
        bool ``(h, w)``.

    Raises:
        ValueError: for shapes that do not fit, a ``max_range`` that is not a positive number,
            or ``occluders`` without ``heights``.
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
    if occluders is not None and not isinstance(heights, dict):
        raise ValueError(f"occluders need heights, a dict of kind -> metres (env.KIND_HEIGHTS), "
                         f"got {heights!r}")
    h, w = centers.shape[:2]
    floor = np.concatenate([centers.reshape(-1, 2), np.zeros((h * w, 1))], axis=1)
    camera = rig.camera
    seen = np.zeros(h * w, dtype=bool)
    for agent in np.flatnonzero(alive):
        pose = poses[agent]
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
            inside &= near & ~seen
            if occluders is not None and inside.any():
                candidates = np.flatnonzero(inside)
                hidden = _occluded(pose[:2], rig.height, floor[candidates, :2], occluders,
                                   heights, int(agent))
                inside[candidates[hidden]] = False
            seen |= inside
    return seen.reshape(h, w)
