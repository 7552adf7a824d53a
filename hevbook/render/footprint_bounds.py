"""Bounds of footprints: the corners of oriented boxes, and the box around boxes and discs.

The renderer (:mod:`hevbook.render.raster`) builds its prisms from box corners, and the cameras
(:mod:`hevbook.render.camera`) frame the arena from the same extent; both import them from here.
"""

from __future__ import annotations

import numpy as np


def box_corners(center, half, angle) -> np.ndarray:
    """``(N, 4, 2)`` counter-clockwise corners of oriented boxes.

    Args:
        center: ``(N, 2)`` box centres.
        half: ``(N, 2)`` half extents along each box's own axes.
        angle: ``(N,)`` box angles, radians.

    Returns:
        ``(N, 4, 2)`` corners, in edge order -y, +x, +y, -x of the box's own frame.
    """
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    lx = np.array([-1.0, 1.0, 1.0, -1.0]) * half[:, :1]
    ly = np.array([-1.0, -1.0, 1.0, 1.0]) * half[:, 1:2]
    return np.stack([center[:, :1] + c * lx - s * ly, center[:, 1:2] + s * lx + c * ly], axis=-1)


def footprint_extent(b_center, b_half, b_angle, d_center, d_radius):
    """``(lo, hi)`` corners of the axis-aligned box around oriented boxes and discs.

    Args:
        b_center, b_half, b_angle: the boxes, as in :func:`box_corners`.
        d_center: ``(M, 2)`` disc centres.
        d_radius: ``(M,)`` disc radii.

    Returns:
        ``(lo, hi)``, ``(2,)`` each; ``(-1, -1), (1, 1)`` when there is nothing.
    """
    pts = [np.zeros((0, 2))]
    if len(b_center):
        pts.append(box_corners(b_center, b_half, b_angle).reshape(-1, 2))
    if len(d_center):
        pts += [d_center - d_radius[:, None], d_center + d_radius[:, None]]
    pts = np.concatenate(pts)
    if not len(pts):
        return np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    return pts.min(axis=0), pts.max(axis=0)
