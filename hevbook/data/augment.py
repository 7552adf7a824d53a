"""The east-west flip of a perception sample: the scene seen in a mirror.

Mirroring the world east-west (``x -> -x`` about the map's centre, the arena's, at ``x = 0`` in
every env; an agent's heading ``h -> pi - h``) mirrors every agent's body frame left-right
(``y -> -y``). So, exactly:

* each camera image is flipped horizontally (pixel column ``u -> W - 1 - u``);
* a camera yawed ``+a`` from its agent's heading becomes one yawed ``-a``: the flipped image of
  camera ``k`` goes into the slot of the camera whose yaw is ``-yaw_k`` on the same agent
  (:func:`mirror_camera_order`; the rig must be mirror-symmetric, as the book's ``(+33, -33)``
  pair is);
* the principal point moves to ``c_x' = W - 1 - c_x`` (pixel centres are at integer coordinates,
  :mod:`hevbook.render.camera`, so the book's ``c_x = W / 2`` becomes ``W / 2 - 1``); ``R`` of
  each slot stays the slot's own;
* the target map's columns are reversed: in the world frame they run east, in the ego frames
  to the agent's right, and both are mirrored;
* the visibility mask is flipped like the target, the true poses are mirrored.

Where it is valid: the mirrored scene must be one the env could produce. Push Block with the
arena fixed (goal on the south wall) is symmetric east-west; with ``rotate_arena`` the goal's
wall is mirrored to another the env also draws. One thing is not mirrored: the renderer's light
comes from the north-east (:mod:`hevbook.render.raster`), so the side faces of a flipped image
are shaded as under a light from the north-west. The shading is a weak compass cue; a model
trained with the flip cannot rely on it.
"""

from __future__ import annotations

import numpy as np
import torch


def mirror_camera_order(yaws_deg, n_agents: int, tol: float = 1e-6) -> list[int]:
    """The camera permutation of the east-west flip: slot ``c`` of the flipped sample holds
    the flipped image of camera ``order[c]``, the camera of the same agent with the opposite
    yaw.

    Args:
        yaws_deg: the yaws of one agent's cameras, degrees, left positive, in rig order.
        n_agents: agents; cameras are ordered by agent, then by the agent's camera.
        tol: how close ``-yaw`` must be to another camera's yaw, degrees.

    Returns:
        ``order``, a permutation of ``range(n_agents * len(yaws_deg))`` that is its own
        inverse.

    Raises:
        ValueError: where the rig is not mirror-symmetric (a camera has no partner at minus
            its yaw) or ``n_agents`` is not a positive integer.
    """
    yaws = [float(y) for y in yaws_deg]
    if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)) or n_agents < 1:
        raise ValueError(f"n_agents must be a positive integer, got {n_agents!r}")
    partner = []
    for k, y in enumerate(yaws):
        mirrored = -y if abs(abs(y) - 180.0) > tol else y  # straight back stays straight back
        match = [j for j, z in enumerate(yaws) if abs(z - mirrored) <= tol]
        if len(match) != 1:
            raise ValueError(f"the rig's yaws {yaws} are not mirror-symmetric: camera {k} at "
                             f"{y:g} degrees has {len(match)} cameras at {mirrored:g}; the "
                             f"east-west flip needs exactly one")
        partner.append(match[0])
    cpa = len(yaws)
    return [a * cpa + partner[k] for a in range(n_agents) for k in range(cpa)]


def _rig_yaws(manifest: dict) -> list[float]:
    """The yaws of the rig of a dataset, from its manifest's options or its rotations."""
    yaws = manifest.get("env_options", {}).get("camera_yaws")
    if yaws is not None:
        return [float(y) for y in yaws]
    R = np.asarray(manifest["camera_rotations"], dtype=np.float64)  # camera -> body
    forward = R[:, :, 2]
    return np.degrees(np.arctan2(forward[:, 1], forward[:, 0])).tolist()


def flip_east_west(item: dict, manifest: dict) -> dict:
    """The east-west mirror of a dataset item (see the module docstring); flipping twice gives
    the item back.

    Args:
        item: a :class:`~hevbook.data.dataset.PerceptionDataset` item (``images``,
            ``intrinsics``, ``rotations``, ``camera_valid``, ``target``, and ``visible`` and
            ``agent_poses`` and ``world_poses`` where present).
        manifest: the dataset's manifest (the rig's yaws, ``n_agents``, the image width).

    Returns:
        A new item; the other keys are passed on as they are.

    Raises:
        ValueError: where the rig is not mirror-symmetric or the item's cameras do not match
            the manifest.
    """
    order = mirror_camera_order(_rig_yaws(manifest), manifest["n_agents"])
    images = item["images"]
    if images.shape[0] != len(order):
        raise ValueError(f"the item has {images.shape[0]} cameras, the manifest "
                         f"{len(order)} ({manifest['n_agents']} agents x "
                         f"{manifest['cameras_per_agent']})")
    index = torch.tensor(order)
    width = images.shape[-1]
    out = dict(item)
    out["images"] = images[index].flip(-1)
    K = item["intrinsics"][index].clone()
    K[:, 0, 2] = (width - 1) - K[:, 0, 2]
    out["intrinsics"] = K
    out["rotations"] = item["rotations"].clone()  # each slot keeps its own camera's R
    out["camera_valid"] = item["camera_valid"][index]
    out["target"] = item["target"].flip(-1)
    if "visible" in item:
        out["visible"] = item["visible"].flip(-1)
    for key in ("agent_poses", "world_poses"):
        if key in item:
            poses = item[key].clone()
            poses[:, 0] = -poses[:, 0]  # every env's world map is centred on x = 0
            heading = np.pi - poses[:, 2]
            poses[:, 2] = torch.atan2(torch.sin(heading), torch.cos(heading))
            out[key] = poses
    return out


__all__ = ["flip_east_west", "mirror_camera_order"]
