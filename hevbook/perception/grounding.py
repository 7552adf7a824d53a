"""Grounding HEV-CVT's attention in where each camera stands, without being given a pose.

The Herd's Eye View task gives the model every camera's intrinsics ``K`` and its rotation ``R``
on its agent, never the agent's pose. With ``K`` and ``R`` the same in every sample, nothing
else tells a map cell's query which pixels look at it (:ref:`design notes
<design-hev-cvt-grounding>`). This module adds the missing half:

1. :class:`PoseHead` estimates each agent's pose in the *world map's frame* from that agent's
   own cameras. Training supervises it with the poses the recorder stores
   (:func:`pose_loss`); at evaluation it is the only source of a pose.
2. :func:`to_map_frame` moves the estimated poses into the frame of the predicted map: the
   world map's frame itself, or, for the ego maps, the frame of the reference agent's
   estimated pose (moved forward for ``ego_forward``).
3. The geometry of every key pixel against every map query follows from the camera's pose
   (:func:`attention_geometry`): the *bearing bias* favours queries that lie in the direction
   the pixel's ray points, the *range bias* favours, for pixels below the horizon, queries at
   the distance where the ray meets the floor (flat ground, the camera's known height), and
   *CVT's embeddings* (Zhou and Krähenbühl 2022) add the ray's map-frame direction and the
   camera centre to the keys and queries.
4. :func:`agent_splat` draws each live agent's estimated position (and heading) into map
   channels that the decoder's head reads: in the world frame the agent channel is exactly
   a question of where each agent stands.

Poses here are ``(right, up, heading)``: metres from the map's centre along its columns and
against its rows, and the heading in radians counter-clockwise from the map's ``right`` axis
(in the world map's frame: east, north, and the env's own heading).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

#: where the estimated pose comes from: nowhere (the paper's variant), the pose head, or the
#: recorded true pose (the ceiling a learned pose can reach; analysis only).
GROUNDINGS = ("none", "estimated", "true")
#: the geometric forms the grounding can use: three in the attention, and the floor projection
#: of the image features into the map (``"ipm"``).
GEOMETRIES = ("bearing", "range", "cvt", "ipm")
#: the map frames a grounded model can predict.
MAP_FRAMES = ("world", "ego", "ego_forward")
#: rays whose downward component is below this never meet the floor within sight.
_HORIZON_DZ = 0.02


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles wrapped into ``(-pi, pi]``.

    Args:
        a: angles in radians, any shape.

    Returns:
        The same angles in ``(-pi, pi]``.
    """
    return torch.atan2(torch.sin(a), torch.cos(a))


def to_map_frame(world_poses: torch.Tensor, reference: torch.Tensor, frame: str,
                 forward_offset: float = 0.0) -> torch.Tensor:
    """Poses in the world map's frame moved into the frame of the predicted map.

    Args:
        world_poses: ``(B, A, 3)`` poses in the world map's frame.
        reference: int64 ``(B,)``, the agent whose pose an ego map is centred on.
        frame: ``"world"``, ``"ego"`` or ``"ego_forward"``.
        forward_offset: metres the ``ego_forward`` map's centre lies ahead of its agent.

    Returns:
        ``(B, A, 3)`` poses in the predicted map's frame (the input itself for ``"world"``).

    Raises:
        ValueError: for an unknown frame.
    """
    if frame not in MAP_FRAMES:
        raise ValueError(f"unknown map frame {frame!r}; allowed: {list(MAP_FRAMES)}")
    if frame == "world":
        return world_poses
    ref = world_poses[torch.arange(world_poses.shape[0]), reference]  # (B, 3)
    h = ref[:, 2:3]
    ox = ref[:, 0:1] + (forward_offset * torch.cos(h) if frame == "ego_forward" else 0.0)
    oy = ref[:, 1:2] + (forward_offset * torch.sin(h) if frame == "ego_forward" else 0.0)
    dx, dy = world_poses[..., 0] - ox, world_poses[..., 1] - oy
    up = dx * torch.cos(h) + dy * torch.sin(h)
    right = dx * torch.sin(h) - dy * torch.cos(h)
    heading = wrap_angle(world_poses[..., 2] - h + math.pi / 2)
    return torch.stack([right, up, heading], dim=-1)


def reference_agents(camera_valid: torch.Tensor, cameras_per_agent: int) -> torch.Tensor:
    """The reference agent of each sample, as the recorder chooses it: the first live one.

    Args:
        camera_valid: bool ``(B, N)``.
        cameras_per_agent: cameras of each agent (cameras are ordered by agent).

    Returns:
        int64 ``(B,)`` (0 where no agent is live).
    """
    alive = agent_alive(camera_valid, cameras_per_agent)
    first = torch.argmax(alive.to(torch.int8), dim=1)
    return first.to(torch.int64)


def agent_alive(camera_valid: torch.Tensor, cameras_per_agent: int) -> torch.Tensor:
    """Which agents have a live camera.

    Args:
        camera_valid: bool ``(B, N)``.
        cameras_per_agent: cameras of each agent (cameras are ordered by agent).

    Returns:
        bool ``(B, A)``.
    """
    B, N = camera_valid.shape
    return camera_valid.view(B, N // cameras_per_agent, cameras_per_agent).any(dim=-1)


class PoseHead(nn.Module):
    """Each agent's pose in the world map's frame, from its own cameras' stride-16 features.

    The features of each camera are squeezed to ``squeeze`` channels by a 1x1 convolution and
    flattened with their layout (where in the image a wall's edge is seen is what places the
    camera), the agent's cameras are concatenated, and an MLP gives ``(right / half width,
    up / half height, cos heading, sin heading)``.

    Args:
        channels: channels of the stride-16 features.
        feature_hw: ``(h, w)`` of the stride-16 features.
        cameras_per_agent: cameras of each agent.
        half_extent: ``(half width, half height)`` of the world map, metres.
        squeeze: channels after the 1x1 convolution.
        hidden: width of the MLP.
    """

    def __init__(self, channels: int, feature_hw: tuple[int, int], cameras_per_agent: int,
                 half_extent: tuple[float, float], squeeze: int = 16, hidden: int = 128):
        super().__init__()
        self.cameras_per_agent = cameras_per_agent
        self.squeeze = nn.Sequential(nn.Conv2d(channels, squeeze, 1, bias=False),
                                     nn.BatchNorm2d(squeeze), nn.ReLU(inplace=True))
        flat = squeeze * feature_hw[0] * feature_hw[1] * cameras_per_agent
        self.mlp = nn.Sequential(nn.Linear(flat, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, 4))
        self.register_buffer("half_extent", torch.tensor(half_extent, dtype=torch.float32),
                             persistent=False)

    def forward(self, features16: torch.Tensor, batch: int) -> torch.Tensor:
        """Estimate the poses.

        Args:
            features16: ``(B * N, C, h, w)`` stride-16 features of every camera.
            batch: ``B``.

        Returns:
            ``(B, A, 3)`` poses ``(right, up, heading)`` in the world map's frame.
        """
        x = self.squeeze(features16)
        x = x.reshape(batch, -1, self.cameras_per_agent * x[0].numel())  # (B, A, flat)
        out = self.mlp(x)
        xy = torch.tanh(out[..., :2]) * 1.1 * self.half_extent
        heading = torch.atan2(out[..., 3], out[..., 2])
        return torch.cat([xy, heading.unsqueeze(-1)], dim=-1)


def pose_loss(estimated: torch.Tensor, true: torch.Tensor, alive: torch.Tensor,
              position_scale: float = 0.4) -> torch.Tensor:
    """The pose head's loss over live agents: the Huber loss of the position error in units of
    ``position_scale`` metres (a map cell), plus ``1 - cos`` of the heading error.

    Args:
        estimated: ``(B, A, 3)``.
        true: ``(B, A, 3)``, the recorded poses in the same frame.
        alive: bool ``(B, A)``.
        position_scale: metres that count as one unit of position error.

    Returns:
        A scalar (0 when no agent is live).
    """
    err = (estimated[..., :2] - true[..., :2]) / position_scale
    position = F.huber_loss(err, torch.zeros_like(err), reduction="none", delta=1.0).sum(-1)
    heading = 1.0 - torch.cos(estimated[..., 2] - true[..., 2])
    per_agent = position + 2.0 * heading
    weight = alive.to(per_agent.dtype)
    return (per_agent * weight).sum() / weight.sum().clamp(min=1.0)


def pose_errors(estimated: torch.Tensor, true: torch.Tensor, alive: torch.Tensor):
    """Position error (metres) and heading error (degrees) of each live agent.

    Args:
        estimated: ``(B, A, 3)``.
        true: ``(B, A, 3)``.
        alive: bool ``(B, A)``.

    Returns:
        ``(metres, degrees)``, 1-D tensors over the live agents.
    """
    metres = (estimated[..., :2] - true[..., :2]).norm(dim=-1)[alive]
    degrees = wrap_angle(estimated[..., 2] - true[..., 2]).abs()[alive] * (180.0 / math.pi)
    return metres, degrees


def query_centres(query_hw: tuple[int, int], cells_per_query: int, cell_size: float
                  ) -> torch.Tensor:
    """The map-frame centre of every query cell, in the order the queries are flattened
    (row-major, the map's top row first).

    Args:
        query_hw: ``(rows, columns)`` of the query map.
        cells_per_query: map cells along each side of a query cell (8).
        cell_size: metres per map cell.

    Returns:
        ``(Q, 2)`` ``(right, up)`` in metres.
    """
    qh, qw = query_hw
    span = cells_per_query * cell_size
    right = (torch.arange(qw, dtype=torch.float32) + 0.5) * span - qw * span / 2
    up = qh * span / 2 - (torch.arange(qh, dtype=torch.float32) + 0.5) * span
    uu, rr = torch.meshgrid(up, right, indexing="ij")
    return torch.stack([rr, uu], dim=-1).reshape(-1, 2)


def camera_poses(map_poses: torch.Tensor, cameras_per_agent: int) -> torch.Tensor:
    """Every camera's pose: its agent's (the rig sits at the agent's centre).

    Args:
        map_poses: ``(B, A, 3)`` agent poses.
        cameras_per_agent: cameras of each agent (cameras are ordered by agent).

    Returns:
        ``(B, A * cameras_per_agent, 3)``.
    """
    return map_poses.repeat_interleave(cameras_per_agent, dim=1)


def map_rays(rays_body: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """Ray directions turned from the agent's body frame into the map's frame.

    Args:
        rays_body: ``(B, N, 3, h, w)`` unit rays, body frame (x forward, y left, z up).
        poses: ``(B, N, 3)`` camera poses in the map's frame.

    Returns:
        ``(B, N, 3, h * w)`` unit rays ``(right, up, z)``.
    """
    B, N = poses.shape[:2]
    r = rays_body.reshape(B, N, 3, -1)
    c, s = torch.cos(poses[..., 2:3]), torch.sin(poses[..., 2:3])
    x, y = r[:, :, 0], r[:, :, 1]
    return torch.stack([c * x - s * y, s * x + c * y, r[:, :, 2]], dim=2)


def attention_geometry(queries_xy: torch.Tensor, poses: torch.Tensor, rays: torch.Tensor,
                       camera_height: float, range_sigma: float):
    """The bearing and range terms of every (query, key pixel) pair.

    Args:
        queries_xy: ``(Q, 2)`` query centres, map frame, metres.
        poses: ``(B, N, 3)`` camera poses, map frame.
        rays: ``(B, N, 3, P)`` map-frame unit rays of the key pixels.
        camera_height: metres above the floor.
        range_sigma: metres of range error that cost one unit at zero range (it grows with the
            range, as a pixel row spans more floor the farther it looks).

    Returns:
        ``(bearing, range)``, each ``(B, Q, N * P)``: ``cos(angle) - 1`` between the ray and the
        direction from the camera to the query (0 when aligned, -2 opposite), and minus the
        squared normalised range error for pixels below the horizon (0 above it, at most 9 in
        size).
    """
    B, N, _, P = rays.shape
    v = queries_xy.view(1, 1, -1, 1, 2) - poses[:, :, None, None, :2]  # (B, N, Q, 1, 2)
    dist = v.norm(dim=-1).clamp(min=1e-3)  # (B, N, Q, 1)
    d_xy = rays[:, :, :2].transpose(2, 3).unsqueeze(2)  # (B, N, 1, P, 2)
    horizontal = d_xy.norm(dim=-1).clamp(min=1e-6)  # (B, N, 1, P)
    bearing = (v * d_xy).sum(-1) / (dist * horizontal) - 1.0  # (B, N, Q, P)
    down = -rays[:, :, 2].unsqueeze(2)  # (B, N, 1, P)
    below = down > _HORIZON_DZ
    ground = camera_height * horizontal / down.clamp(min=_HORIZON_DZ)
    err = (dist - ground) / (range_sigma + 0.25 * ground)
    rng = torch.where(below, -(err * err).clamp(max=9.0), torch.zeros_like(err))
    flat = (lambda t: t.permute(0, 2, 1, 3).reshape(B, -1, N * P))
    return flat(bearing), flat(rng)


def floor_sampling_grid(map_hw: tuple[int, int], cell_size: float, poses: torch.Tensor,
                        intrinsics: torch.Tensor, rotations: torch.Tensor, camera_height: float,
                        image_hw: tuple[int, int], receptive_field: tuple[int, float],
                        feature_hw: tuple[int, int]):
    """Where each camera sees the floor under every map cell: inverse perspective mapping.

    The centre of every map cell, on the floor (``z = 0``), is moved into each camera's frame
    by the camera's pose, projected by its ``K``, and expressed in the coordinates of a feature
    map whose pixel ``j`` looks through image pixel ``stride * j + offset``.

    Args:
        map_hw: ``(rows, columns)`` of the map.
        cell_size: metres per cell.
        poses: ``(B, N, 3)`` camera poses in the map's frame.
        intrinsics: ``(B, N, 3, 3)``.
        rotations: ``(B, N, 3, 3)`` camera to body.
        camera_height: metres above the floor.
        image_hw: ``(H, W)`` of the images ``K`` refers to.
        receptive_field: ``(stride, offset)`` of the feature map.
        feature_hw: ``(h, w)`` of the feature map.

    Returns:
        ``(grid, seen)``: ``(B * N, rows, columns, 2)`` coordinates for
        :func:`torch.nn.functional.grid_sample` (``align_corners=False``), and bool
        ``(B, N, rows, columns)``, whether the cell's floor point lies in front of the camera
        and inside its image.
    """
    H, W = map_hw
    B, N = poses.shape[:2]
    device, dtype = poses.device, poses.dtype
    right = ((torch.arange(W, device=device, dtype=dtype) + 0.5) - W / 2) * cell_size
    up = (H / 2 - (torch.arange(H, device=device, dtype=dtype) + 0.5)) * cell_size
    dr = (right.view(1, 1, 1, W) - poses[..., 0, None, None]).expand(B, N, H, W)
    du = (up.view(1, 1, H, 1) - poses[..., 1, None, None]).expand(B, N, H, W)
    c, s = torch.cos(poses[..., 2, None, None]), torch.sin(poses[..., 2, None, None])
    body = torch.stack([c * dr + s * du, -s * dr + c * du,
                        torch.full_like(dr, -camera_height)], dim=-1)  # (B, N, H, W, 3)
    cam = torch.einsum("bnji,bnhwj->bnhwi", rotations, body)  # R^T: body -> camera
    z = cam[..., 2]
    front = z > 0.05
    zs = torch.where(front, z, torch.ones_like(z))
    pix = torch.einsum("bnij,bnhwj->bnhwi", intrinsics, cam / zs.unsqueeze(-1))
    u, v = pix[..., 0], pix[..., 1]
    (img_h, img_w), (h, w) = image_hw, feature_hw
    seen = front & (u >= -0.5) & (u <= img_w - 0.5) & (v >= -0.5) & (v <= img_h - 0.5)
    stride, offset = receptive_field
    gx = ((u - offset) / stride + 0.5) / w * 2 - 1
    gy = ((v - offset) / stride + 0.5) / h * 2 - 1
    grid = torch.stack([gx, gy], dim=-1).clamp(-2.0, 2.0)
    return grid.reshape(B * N, H, W, 2), seen


def agent_splat(map_poses: torch.Tensor, alive: torch.Tensor, map_hw: tuple[int, int],
                cell_size: float, sigma_cells: float = 1.0) -> torch.Tensor:
    """Each live agent's position drawn as a Gaussian on the map, with its heading.

    Args:
        map_poses: ``(B, A, 3)`` poses in the map's frame.
        alive: bool ``(B, A)``.
        map_hw: ``(rows, columns)`` of the map.
        cell_size: metres per cell.
        sigma_cells: the Gaussian's spread in cells.

    Returns:
        ``(B, 3, rows, columns)``: the largest of the agents' Gaussians, and ``cos`` and ``sin``
        of the heading of the agent each cell is nearest to, weighted by that Gaussian.
    """
    H, W = map_hw
    device, dtype = map_poses.device, map_poses.dtype
    right = ((torch.arange(W, device=device, dtype=dtype) + 0.5) - W / 2) * cell_size
    up = (H / 2 - (torch.arange(H, device=device, dtype=dtype) + 0.5)) * cell_size
    dr = right.view(1, 1, 1, W) - map_poses[..., 0, None, None]
    du = up.view(1, 1, H, 1) - map_poses[..., 1, None, None]
    g = torch.exp(-(dr * dr + du * du) / (2 * (sigma_cells * cell_size) ** 2))  # (B, A, H, W)
    g = g * alive[..., None, None].to(dtype)
    peak, which = g.max(dim=1)  # (B, H, W)
    heading = torch.gather(map_poses[..., 2], 1, which.flatten(1)).view_as(peak)
    return torch.stack([peak, peak * torch.cos(heading), peak * torch.sin(heading)], dim=1)


__all__ = ["GEOMETRIES", "GROUNDINGS", "MAP_FRAMES", "PoseHead", "agent_alive", "agent_splat",
           "attention_geometry", "camera_poses", "floor_sampling_grid", "map_rays",
           "pose_errors", "pose_loss",
           "query_centres", "reference_agents", "to_map_frame", "wrap_angle"]
