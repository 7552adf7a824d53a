"""HEV-CVT: a Cross-View Transformer that predicts the world-centric map from all agents' cameras.

The model follows the Cross-View Transformer (Zhou and Krähenbühl 2022) as the Herd's Eye View
paper adapts it (:ref:`design notes <design-hev-cvt>`), with the one change the task forces: the
agents'
positions are unknown, so nothing in the model says where a camera stands.

Inputs, per sample: every camera's image, its intrinsics ``K`` and its rotation ``R`` (camera
to agent body), and which cameras hold a live agent's view. Never a pose.

1. **Backbone.** Each image goes through the same CNN, tapped at strides 8 and 16
   (:class:`SmallCNN` at CPU scale, :class:`EfficientNetBackbone` at paper scale).
2. **Keys and values.** At each scale the features are projected to the model width ``dim``:
   once for the values, once for the keys. Three embeddings are added to the keys:

   * the *camera embedding*, an MLP of the flattened ``R`` (:ref:`design notes <design-hev-cvt>`);
   * the *ray embedding* (**design**): for every feature-map pixel, the direction of its viewing
     ray in the agent's body frame, ``R K^-1 (u, v, 1)``, normalised and mapped linearly to
     ``dim``. This is how the intrinsics enter: CVT's image embedding without the camera
     position, which is unknown here. A probe on Push Block found it helped on agents;
   * optionally the *rig embedding* (**design**): a learned vector for each camera slot
     ``c = agent * cameras_per_agent + k`` of the dataset's fixed layout. ``R`` is the same
     for every agent's left camera, so without it the model cannot tell which images share an
     agent (and so a viewpoint); the slot says nothing about where that agent is.
3. **Queries.** A learned map embedding of ``(map_h / 8) x (map_w / 8)`` cells, used directly
   (no camera-position term).
4. **Cross-view attention**, two rounds, one per scale: ``heads x head_dim`` multi-head
   attention whose softmax runs jointly over all cameras' keys (a dead agent's cameras are
   masked out), then a residual MLP and two residual bottleneck conv blocks on the query map.
5. **Decoder.** Three blocks of (bilinear x2, conv 3x3, BN, ReLU, conv 1x1, BN) with a residual
   from the encoder output, ``8 x 8 -> 64 x 64`` (``8 x 16 -> 64 x 128``), then a head of one
   logit map per class.

Example::

    from hevbook.perception import HEVCVT, HEVCVTConfig
    model = HEVCVT(HEVCVTConfig(classes=3, map_size=(64, 64), n_cameras=6))
    logits = model(images, intrinsics, rotations, camera_valid)  # (B, 3, 64, 64)
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .grounding import (GEOMETRIES, GROUNDINGS, MAP_FRAMES, PoseHead, agent_alive, agent_splat,
                        attention_geometry, camera_poses, floor_sampling_grid, map_rays,
                        query_centres, reference_agents, to_map_frame)

#: the backbones :class:`HEVCVTConfig` accepts.
BACKBONES = ("cnn",) + tuple(f"efficientnet-b{i}" for i in range(8))
#: where a feature pixel's ray passes through its image (:class:`HEVCVTConfig`).
RAY_CENTRES = ("receptive_field", "cell")
#: the grid the pose head pools each camera's stride-16 features to (rows, columns).
_POSE_FEATURES = (4, 8)
#: channels of the floor projection's encoder.
_FLOOR_CHANNELS = 16
#: fields added after the first models were saved, with the value an older config means.
_SAVED_BEFORE = {"ray_centres": "cell"}


def _positive_int(name, value):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


@dataclass
class HEVCVTConfig:
    """Every size of an :class:`HEVCVT` (saved beside each checkpoint as JSON).

    Attributes:
        classes: ground-truth channels, one logit map each (3 for Push Block).
        map_size: ``(rows, columns)`` of the predicted map (64 x 64; 64 x 128 for Planar
            Construction); both multiples of 8.
        n_cameras: cameras per sample (agents x cameras per agent), for the rig embedding.
        backbone: ``"cnn"`` (:class:`SmallCNN`, CPU scale) or ``"efficientnet-b0"`` ..
            ``"efficientnet-b7"`` (:class:`EfficientNetBackbone`, randomly initialised; B4 at
            paper scale).
        cnn_width: channels of the first :class:`SmallCNN` stage (doubled at stride 16).
        dim: model width: keys, values and queries (CVT's 128).
        heads: attention heads.
        head_dim: dimensions per head (``heads * head_dim`` is the attention width).
        camera_hidden: hidden width of the MLP of ``R`` (the paper's D = 64;
        :ref:`design notes <design-hev-cvt>`).
        ray_embedding: add the embedding of each feature pixel's ray direction to the keys.
        rig_embedding: add a learned embedding of the camera slot to the keys.
        decoder_channels: channels of the three upsampling blocks.
        ray_centres: where a feature pixel's ray passes through the image: ``"receptive_field"``
            (the centre of its receptive field: pixel ``stride * j`` for :class:`SmallCNN`) or
            ``"cell"`` (the centre of the image cell the feature map's grid divides it into,
            up to ``(stride - 1) / 2`` pixels off; the first models were trained with it).
        grounding: where the pose that grounds the attention comes from (**design**,
            :ref:`design notes <design-hev-cvt-grounding>`): ``"none"`` (the paper's variant:
            no pose anywhere), ``"estimated"`` (the model's own
            :class:`~hevbook.perception.grounding.PoseHead`, trained on the recorded poses;
            nothing but images, ``K`` and
            ``R`` at inference) or ``"true"`` (the recorded pose is given: the ceiling of a
            learned pose, for analysis).
        geometry: with grounding, the geometric forms fed into the attention, any of
            ``"bearing"``, ``"range"`` and ``"cvt"`` (:mod:`hevbook.perception.grounding`).
        agent_splat: with grounding, draw each agent's position and heading into the map
            channels the head reads.
        map_frame: the frame of the predicted map (``"world"``, ``"ego"``, ``"ego_forward"``).
        cameras_per_agent: cameras of each agent (cameras are ordered by agent).
        cell_size: metres per map cell.
        world_map_size: ``(rows, columns)`` of the world map, whose frame the pose head
            estimates poses in.
        camera_height: metres of the cameras above the floor.
        forward_offset: metres the ``ego_forward`` map's centre lies ahead of its agent.
        pose_hidden: width of the pose head's MLP.
    """

    classes: int = 3
    map_size: tuple[int, int] = (64, 64)
    n_cameras: int = 6
    backbone: str = "cnn"
    cnn_width: int = 32
    dim: int = 128
    heads: int = 4
    head_dim: int = 32
    camera_hidden: int = 64
    ray_embedding: bool = True
    rig_embedding: bool = True
    decoder_channels: tuple[int, int, int] = field(default=(128, 64, 32))
    ray_centres: str = "receptive_field"
    grounding: str = "none"
    geometry: tuple[str, ...] = field(default=("bearing", "range"))
    agent_splat: bool = True
    map_frame: str = "world"
    cameras_per_agent: int = 2
    cell_size: float = 0.4
    world_map_size: tuple[int, int] = (64, 64)
    camera_height: float = 1.35
    forward_offset: float = 0.0
    pose_hidden: int = 128

    def __post_init__(self):
        self.map_size = tuple(self.map_size)
        self.world_map_size = tuple(self.world_map_size)
        self.decoder_channels = tuple(self.decoder_channels)
        self.geometry = tuple(self.geometry)
        for name in ("classes", "n_cameras", "cnn_width", "dim", "heads", "head_dim",
                     "camera_hidden"):
            _positive_int(name, getattr(self, name))
        if len(self.map_size) != 2 or any(isinstance(v, bool) or not isinstance(v, int)
                                          or v < 8 or v % 8 for v in self.map_size):
            raise ValueError(f"map_size must be (rows, columns), multiples of 8, got "
                             f"{self.map_size!r}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; allowed: {list(BACKBONES)}")
        if len(self.decoder_channels) != 3:
            raise ValueError(f"decoder_channels must be three integers, got "
                             f"{self.decoder_channels!r}")
        for c in self.decoder_channels:
            _positive_int("decoder_channels", c)
        for name in ("ray_embedding", "rig_embedding", "agent_splat"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.ray_centres not in RAY_CENTRES:
            raise ValueError(f"unknown ray_centres {self.ray_centres!r}; allowed: "
                             f"{list(RAY_CENTRES)}")
        if self.grounding not in GROUNDINGS:
            raise ValueError(f"unknown grounding {self.grounding!r}; allowed: {list(GROUNDINGS)}")
        unknown = [g for g in self.geometry if g not in GEOMETRIES]
        if unknown or len(set(self.geometry)) != len(self.geometry):
            raise ValueError(f"geometry must be distinct names from {list(GEOMETRIES)}, got "
                             f"{list(self.geometry)!r}")
        if self.map_frame not in MAP_FRAMES:
            raise ValueError(f"unknown map_frame {self.map_frame!r}; allowed: {list(MAP_FRAMES)}")
        for name in ("cameras_per_agent", "pose_hidden"):
            _positive_int(name, getattr(self, name))
        if self.n_cameras % self.cameras_per_agent:
            raise ValueError(f"n_cameras ({self.n_cameras}) must be a multiple of "
                             f"cameras_per_agent ({self.cameras_per_agent})")
        for name in ("cell_size", "camera_height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"{name} must be a positive number of metres, got {v!r}")
        if isinstance(self.forward_offset, bool) or not isinstance(self.forward_offset,
                                                                   (int, float)):
            raise ValueError(f"forward_offset must be a number of metres, got "
                             f"{self.forward_offset!r}")
        if len(self.world_map_size) != 2 or any(isinstance(v, bool) or not isinstance(v, int)
                                                or v < 1 for v in self.world_map_size):
            raise ValueError(f"world_map_size must be (rows, columns), got "
                             f"{self.world_map_size!r}")

    @property
    def query_size(self) -> tuple[int, int]:
        """``(rows, columns)`` of the learned map embedding: the map size over 8."""
        return self.map_size[0] // 8, self.map_size[1] // 8

    def to_dict(self) -> dict:
        """The config as plain JSON values.

        Returns:
            A dict of field name -> value (tuples as lists).
        """
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict) -> "HEVCVTConfig":
        """Rebuild a config from :meth:`to_dict`'s output.

        Args:
            values: field name -> value.

        Returns:
            The :class:`HEVCVTConfig`.

        Raises:
            ValueError: for an unknown field or a bad value.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown HEVCVTConfig fields {unknown}; allowed: {sorted(names)}")
        return cls(**{**_SAVED_BEFORE, **values})

    def __str__(self) -> str:
        return "HEVCVTConfig " + json.dumps(self.to_dict())


def _conv_bn_relu(c_in, c_out, stride=1):
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out),
                         nn.ReLU(inplace=True))


class SmallCNN(nn.Module):
    """A plain CNN backbone for CPU scale: four stride-2 stages of two 3x3 conv-BN-ReLU layers,
    tapped at strides 8 and 16.

    Args:
        width: channels at stride 2 and 4; ``2 x width`` at stride 8, ``4 x width`` at 16.

    Attributes:
        channels: ``(channels at stride 8, channels at stride 16)``.
        strides: ``(8, 16)``.
        centre_offsets: where the receptive field of feature pixel ``j`` is centred, as
            ``stride * j + offset`` image pixels: 0 at both taps (every stride-2 3x3
            convolution pads by one, so output ``j`` is centred on input ``2 j``).
    """

    strides = (8, 16)
    centre_offsets = (0.0, 0.0)
    #: the stride-4 tap's ``(stride, centre offset)`` (for the floor projection).
    fine_tap = (4, 0.0)

    def __init__(self, width: int = 32):
        super().__init__()
        w = width
        self.stage8 = nn.Sequential(_conv_bn_relu(3, w, 2), _conv_bn_relu(w, w, 2),
                                    _conv_bn_relu(w, w), _conv_bn_relu(w, 2 * w, 2),
                                    _conv_bn_relu(2 * w, 2 * w))
        self.stage16 = nn.Sequential(_conv_bn_relu(2 * w, 4 * w, 2), _conv_bn_relu(4 * w, 4 * w))
        self.channels = (2 * w, 4 * w)
        self.fine_channels = w

    def forward(self, x: torch.Tensor, fine: bool = False) -> list[torch.Tensor]:
        """Features at strides 8 and 16 (and 4).

        Args:
            x: images ``(N, 3, H, W)`` in [0, 1].
            fine: also return the stride-4 features (``width`` channels), last.

        Returns:
            ``[features at stride 8, features at stride 16]`` (``+ [stride 4]``).
        """
        f4 = self.stage8[:3](x)
        f8 = self.stage8[3:](f4)
        return [f8, self.stage16(f8)] + ([f4] if fine else [])


class EfficientNetBackbone(nn.Module):
    """EfficientNet (efficientnet-pytorch, randomly initialised) cut after its stride-16
    stage, tapped at strides 8 and 16 as CVT taps it.

    ImageNet weights cannot be downloaded here, so the network starts from ``from_name``'s
    random initialisation; the blocks after the stride-16 tap are dropped.

    Args:
        name: ``"efficientnet-b0"`` .. ``"efficientnet-b7"``.

    Attributes:
        channels: ``(channels at stride 8, channels at stride 16)``.
        strides: ``(8, 16)``.
        centre_offsets: ``stride - 1`` at each tap: TensorFlow's "same" padding pads a stride-2
            convolution on the far side only, so output ``j`` is centred on input ``2 j + 1``
            (measured on EfficientNet-B0 with the squeeze-and-excitation gates off; the
            padding is built for a 224-pixel image and kept at any input size).
    """

    strides = (8, 16)
    centre_offsets = (7.0, 15.0)
    fine_tap = (8, 7.0)

    def __init__(self, name: str = "efficientnet-b4"):
        super().__init__()
        from efficientnet_pytorch import EfficientNet

        if name not in BACKBONES[1:]:
            raise ValueError(f"unknown EfficientNet {name!r}; allowed: {list(BACKBONES[1:])}")
        net = EfficientNet.from_name(name)
        self.stem = nn.Sequential(net._conv_stem, net._bn0, net._swish)
        self.drop_connect_rate = net._global_params.drop_connect_rate or 0.0
        self.n_blocks = len(net._blocks)
        stride, taps, channels = 2, {}, {}
        for idx, block in enumerate(net._blocks):
            s = block._block_args.stride
            s = int(s[0] if isinstance(s, (list, tuple)) else s)
            if s > 1 and stride in (8, 16):
                taps[stride] = idx - 1
                channels[stride] = net._blocks[idx - 1]._block_args.output_filters
            stride *= s
            if 16 in taps:
                break
        self.blocks = nn.ModuleList(net._blocks[:taps[16] + 1])
        self.taps = (taps[8], taps[16])
        self.channels = (int(channels[8]), int(channels[16]))
        self.fine_channels = self.channels[0]

    def forward(self, x: torch.Tensor, fine: bool = False) -> list[torch.Tensor]:
        """Features at strides 8 and 16.

        Args:
            x: images ``(N, 3, H, W)`` in [0, 1].
            fine: also return the features the floor projection samples, last (here the
                stride-8 ones again, ``fine_tap``).

        Returns:
            ``[features at stride 8, features at stride 16]`` (``+ [stride 8]``).
        """
        x = self.stem(x)
        out = []
        for idx, block in enumerate(self.blocks):
            rate = self.drop_connect_rate * idx / self.n_blocks if self.drop_connect_rate else None
            x = block(x, drop_connect_rate=rate)
            if idx in self.taps:
                out.append(x)
        return out + ([out[0]] if fine else [])


def ray_directions(intrinsics: torch.Tensor, rotations: torch.Tensor, image_hw: tuple[int, int],
                   feature_hw: tuple[int, int], receptive_field: tuple[int, float] | None = None
                   ) -> torch.Tensor:
    """The unit direction, in the agent's body frame, of the ray through every feature-map
    pixel: ``R K^-1 (u, v, 1)``, normalised.

    Args:
        intrinsics: ``K``, ``(..., 3, 3)`` in pixels of the image.
        rotations: ``R`` camera to body, ``(..., 3, 3)``.
        image_hw: ``(H, W)`` of the image ``K`` refers to.
        feature_hw: ``(h, w)`` of the feature map.
        receptive_field: ``(stride, offset)``: pixel ``j`` looks through image pixel
            ``stride * j + offset``, the centre of its receptive field; ``None``: through the
            centre of the ``j``-th of ``w`` equal image cells.

    Returns:
        ``(..., 3, h, w)`` unit vectors.
    """
    (H, W), (h, w) = image_hw, feature_hw
    device, dtype = intrinsics.device, intrinsics.dtype
    # the image pixel each feature pixel (i, j) looks through (pixel centres at integers)
    if receptive_field is None:
        u = (torch.arange(w, device=device, dtype=dtype) + 0.5) * (W / w) - 0.5
        v = (torch.arange(h, device=device, dtype=dtype) + 0.5) * (H / h) - 0.5
    else:
        stride, offset = receptive_field
        u = torch.arange(w, device=device, dtype=dtype) * stride + offset
        v = torch.arange(h, device=device, dtype=dtype) * stride + offset
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pixels = torch.stack([uu, vv, torch.ones_like(uu)]).reshape(3, h * w)
    rays = rotations @ torch.linalg.inv(intrinsics) @ pixels  # (..., 3, h*w)
    rays = rays / rays.norm(dim=-2, keepdim=True)
    return rays.reshape(*rays.shape[:-1], h, w)


class CrossViewAttention(nn.Module):
    """One round of cross-view attention: map queries attend to the keys of every camera at
    once, then a residual MLP and two residual bottleneck conv blocks refine the query map.

    Args:
        feature_channels: channels of this scale's backbone features.
        config: the model's :class:`HEVCVTConfig`.
    """

    def __init__(self, feature_channels: int, config: HEVCVTConfig):
        super().__init__()
        dim, inner = config.dim, config.heads * config.head_dim
        self.heads, self.head_dim = config.heads, config.head_dim
        self.key_proj = nn.Sequential(nn.BatchNorm2d(feature_channels), nn.ReLU(),
                                      nn.Conv2d(feature_channels, dim, 1, bias=False))
        self.value_proj = nn.Sequential(nn.BatchNorm2d(feature_channels), nn.ReLU(),
                                        nn.Conv2d(feature_channels, dim, 1, bias=False))
        self.ray_embed = nn.Conv2d(3, dim, 1, bias=False) if config.ray_embedding else None
        self.norm_q, self.norm_k, self.norm_v = (nn.LayerNorm(dim) for _ in range(3))
        self.to_q = nn.Linear(dim, inner)
        self.to_k = nn.Linear(dim, inner)
        self.to_v = nn.Linear(dim, inner)
        self.proj = nn.Linear(inner, dim)
        self.prenorm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.postnorm = nn.LayerNorm(dim)
        self.conv_blocks = nn.ModuleList(_Bottleneck(dim) for _ in range(2))
        geometry = config.geometry if config.grounding != "none" else ()
        # per-head strengths of the geometric biases (softplus of these; 2.0 and 0.5 at start)
        self.bearing_weight = (nn.Parameter(torch.full((self.heads,), math.log(math.e ** 2 - 1)))
                               if "bearing" in geometry else None)
        self.range_weight = (nn.Parameter(torch.full((self.heads,), math.log(math.e ** 0.5 - 1)))
                             if "range" in geometry else None)
        if "cvt" in geometry:  # CVT's embeddings: map-frame rays, camera centres, map positions
            self.ray_map_embed = nn.Linear(3, dim, bias=False)
            self.centre_embed = nn.Linear(2, dim, bias=False)
            self.position_embed = nn.Linear(2, dim, bias=False)
        else:
            self.ray_map_embed = self.centre_embed = self.position_embed = None

    def forward(self, queries: torch.Tensor, features: torch.Tensor, camera_keys: torch.Tensor,
                rays: torch.Tensor | None, camera_valid: torch.Tensor,
                grounding: dict | None = None) -> torch.Tensor:
        """Update the query map from one scale of every camera's features.

        Args:
            queries: ``(B, dim, qh, qw)``.
            features: ``(B * N, C, h, w)`` backbone features of the ``N`` cameras.
            camera_keys: ``(B, N, dim)``, the per-camera embeddings (of ``R``, and of the slot).
            rays: ``(B, N, 3, h, w)`` ray directions, or ``None`` without the ray embedding.
            camera_valid: bool ``(B, N)``; invalid cameras get no attention.
            grounding: for a grounded model, this scale's geometry from the cameras' poses:
                ``bearing`` and ``range`` ``(B, Q, N * h * w)``
                (:func:`~hevbook.perception.grounding.attention_geometry`), ``rays_map``
                ``(B, N, 3, h * w)``, ``centres``
                ``(B, N, 2)`` and ``queries_xy`` ``(Q, 2)`` (positions over the map's half
                extent).

        Returns:
            The new queries, ``(B, dim, qh, qw)``.
        """
        B, dim, qh, qw = queries.shape
        N = camera_keys.shape[1]
        h, w = features.shape[-2:]
        keys = self.key_proj(features)
        if self.ray_embed is not None:
            keys = keys + self.ray_embed(rays.flatten(0, 1))
        keys = keys.view(B, N, dim, h * w) + camera_keys.unsqueeze(-1)
        keys = keys.permute(0, 1, 3, 2)  # (B, N, h*w, dim)
        cvt = grounding is not None and self.ray_map_embed is not None
        if cvt:
            centres = self.centre_embed(grounding["centres"])  # (B, N, dim)
            keys = (keys + self.ray_map_embed(grounding["rays_map"].transpose(2, 3))
                    - centres.unsqueeze(2))
        keys = keys.reshape(B, N * h * w, dim)
        values = self.value_proj(features).view(B, N, dim, h * w)
        values = values.permute(0, 1, 3, 2).reshape(B, N * h * w, dim)
        x = queries.flatten(2).transpose(1, 2)  # (B, Q, dim)
        query_in = self.norm_q(x)
        if cvt:
            query_in = query_in + self.position_embed(grounding["queries_xy"])
        q = self.to_q(query_in).view(B, -1, self.heads, self.head_dim).transpose(1, 2)
        k = self.to_k(self.norm_k(keys)).view(B, -1, self.heads, self.head_dim).transpose(1, 2)
        v = self.to_v(self.norm_v(values)).view(B, -1, self.heads, self.head_dim).transpose(1, 2)
        # one softmax over the keys of all cameras; a dead agent's cameras are left out
        mask = camera_valid.repeat_interleave(h * w, dim=1)[:, None, None, :]
        if grounding is None:
            attended = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        else:
            logits = (q @ k.transpose(-1, -2)) / math.sqrt(self.head_dim)  # (B, H, Q, N*h*w)
            if cvt:  # CVT's query of camera n is the map position minus n's centre embedding
                qc = F.linear(centres, self.to_q.weight).view(B, N, self.heads, self.head_dim)
                kc = (k.view(B, self.heads, N, h * w, self.head_dim)
                      * qc.permute(0, 2, 1, 3).unsqueeze(3)).sum(-1)
                logits = logits - kc.reshape(B, self.heads, 1, N * h * w) / math.sqrt(
                    self.head_dim)
            if self.bearing_weight is not None:
                logits = logits + (F.softplus(self.bearing_weight).view(1, -1, 1, 1)
                                   * grounding["bearing"].unsqueeze(1))
            if self.range_weight is not None:
                logits = logits + (F.softplus(self.range_weight).view(1, -1, 1, 1)
                                   * grounding["range"].unsqueeze(1))
            logits = logits.masked_fill(~mask, float("-inf"))
            attended = torch.softmax(logits, dim=-1) @ v
        attended = attended.transpose(1, 2).reshape(B, -1, self.heads * self.head_dim)
        x = x + self.proj(attended)
        x = x + self.mlp(self.prenorm(x))
        x = self.postnorm(x).transpose(1, 2).reshape(B, dim, qh, qw)
        for block in self.conv_blocks:
            x = block(x)
        return x


class _Bottleneck(nn.Module):
    """A residual bottleneck block (1x1 down, 3x3, 1x1 up), as in CVT's refinement."""

    def __init__(self, dim: int):
        super().__init__()
        mid = max(dim // 4, 8)
        self.body = nn.Sequential(
            nn.Conv2d(dim, mid, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid),
            nn.ReLU(inplace=True), nn.Conv2d(mid, dim, 1, bias=False), nn.BatchNorm2d(dim))

    def forward(self, x):
        return F.relu(x + self.body(x))


class _DecoderBlock(nn.Module):
    """Bilinear x2, conv 3x3, BN, ReLU, conv 1x1, BN, plus a residual from the encoder output."""

    def __init__(self, c_in: int, c_out: int, skip: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True), nn.Conv2d(c_out, c_out, 1, bias=False), nn.BatchNorm2d(c_out))
        self.skip = nn.Conv2d(skip, c_out, 1)

    def forward(self, x, encoded):
        x = self.conv(x)
        up = F.interpolate(self.skip(encoded), size=x.shape[-2:], mode="bilinear",
                           align_corners=False)
        return F.relu(x + up)


class HEVCVT(nn.Module):
    """The Herd's Eye View Cross-View Transformer (see the module docstring for the design).

    Args:
        config: the sizes; default :class:`HEVCVTConfig` ``()`` (Push Block at CPU scale).

    Attributes:
        config: the :class:`HEVCVTConfig`.
        backbone: the image backbone (:class:`SmallCNN` or :class:`EfficientNetBackbone`).
        map_embedding: the learned queries, ``(dim, map_h / 8, map_w / 8)``.
    """

    def __init__(self, config: HEVCVTConfig | None = None):
        super().__init__()
        config = HEVCVTConfig() if config is None else config
        if not isinstance(config, HEVCVTConfig):
            raise ValueError(f"config must be an HEVCVTConfig, got {type(config).__name__}")
        self.config = config
        dim = config.dim
        self.backbone = (SmallCNN(config.cnn_width) if config.backbone == "cnn"
                         else EfficientNetBackbone(config.backbone))
        qh, qw = config.query_size
        self.map_embedding = nn.Parameter(torch.randn(dim, qh, qw) / math.sqrt(dim))
        self.camera_embed = nn.Sequential(nn.Linear(9, config.camera_hidden), nn.ReLU(),
                                          nn.Linear(config.camera_hidden, dim))
        self.rig_embed = (nn.Parameter(torch.zeros(config.n_cameras, dim))
                          if config.rig_embedding else None)
        self.cross_views = nn.ModuleList(CrossViewAttention(c, config)
                                         for c in self.backbone.channels)
        c1, c2, c3 = config.decoder_channels
        self.decoder = nn.ModuleList([_DecoderBlock(dim, c1, dim), _DecoderBlock(c1, c2, dim),
                                      _DecoderBlock(c2, c3, dim)])
        grounded = config.grounding != "none"
        self.splat = grounded and config.agent_splat
        self.floor = None
        if grounded and "ipm" in config.geometry:  # the floor projection's own small encoder
            self.floor = nn.Sequential(
                nn.Conv2d(self.backbone.fine_channels + 1, _FLOOR_CHANNELS, 3, padding=1,
                          bias=False), nn.BatchNorm2d(_FLOOR_CHANNELS), nn.ReLU(inplace=True),
                nn.Conv2d(_FLOOR_CHANNELS, _FLOOR_CHANNELS, 3, padding=2, dilation=2,
                          bias=False), nn.BatchNorm2d(_FLOOR_CHANNELS), nn.ReLU(inplace=True))
        extra = (3 if self.splat else 0) + (_FLOOR_CHANNELS if self.floor is not None else 0)
        self.head = nn.Sequential(nn.Conv2d(c3 + extra, c3, 3, padding=1, bias=False),
                                  nn.BatchNorm2d(c3), nn.ReLU(inplace=True),
                                  nn.Conv2d(c3, config.classes, 1))
        world_half = (config.world_map_size[1] * config.cell_size / 2,
                      config.world_map_size[0] * config.cell_size / 2)
        self.pose_head = None
        if config.grounding == "estimated":
            self.pose_head = PoseHead(self.backbone.channels[1], _POSE_FEATURES,
                                      config.cameras_per_agent, world_half,
                                      hidden=config.pose_hidden)
        half = (config.map_size[1] * config.cell_size / 2,
                config.map_size[0] * config.cell_size / 2)
        self.register_buffer("half_extent", torch.tensor(half), persistent=False)
        self.register_buffer("queries_xy", query_centres((qh, qw), 8, config.cell_size)
                             if grounded else torch.zeros(0, 2), persistent=False)

    def _floor_features(self, fine: torch.Tensor, cams: torch.Tensor, intrinsics: torch.Tensor,
                        rotations: torch.Tensor, camera_valid: torch.Tensor,
                        image_hw: tuple[int, int]) -> torch.Tensor:
        """The fine image features projected onto the floor of every map cell, averaged over
        the live cameras that see it, with the share of cameras that do, through
        :attr:`floor`."""
        config = self.config
        B, N = cams.shape[:2]
        grid, seen = floor_sampling_grid(config.map_size, config.cell_size, cams, intrinsics,
                                         rotations, config.camera_height, image_hw,
                                         self.backbone.fine_tap, tuple(fine.shape[-2:]))
        sampled = F.grid_sample(fine, grid, mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # (B * N, C, rows, columns)
        weight = (seen & camera_valid[:, :, None, None]).to(sampled.dtype)  # (B, N, rows, cols)
        sampled = sampled.view(B, N, *sampled.shape[1:]) * weight.unsqueeze(2)
        count = weight.sum(1)  # (B, rows, columns)
        mean = sampled.sum(1) / count.clamp(min=1.0).unsqueeze(1)
        return self.floor(torch.cat([mean, (count / N).unsqueeze(1)], dim=1))

    def parameter_count(self) -> int:
        """Trainable parameters.

        Returns:
            The number of trainable scalars.
        """
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, rotations: torch.Tensor,
                camera_valid: torch.Tensor | None = None,
                true_poses: torch.Tensor | None = None) -> torch.Tensor:
        """Predict the map's logits from every camera of each sample.

        Args:
            images: float ``(B, N, 3, H, W)`` in [0, 1].
            intrinsics: ``K`` of each camera, ``(B, N, 3, 3)``.
            rotations: ``R`` camera to body of each camera, ``(B, N, 3, 3)``.
            camera_valid: bool ``(B, N)``, False for a removed agent's cameras (default all
                valid).
            true_poses: ``(B, agents, 3)`` recorded poses in the world map's frame, for a model
                with ``grounding="true"`` only (the others never take a pose).

        Returns:
            Logits ``(B, classes, map_h, map_w)``; the sigmoid gives the probability that a
            cell is occupied by each class.

        Raises:
            ValueError: for inputs of the wrong shape, a camera count other than the config's
                ``n_cameras`` while the rig embedding is on, or ``true_poses`` missing for (or
                given to) a model whose grounding does (or does not) take them.
        """
        return self.predict(images, intrinsics, rotations, camera_valid, true_poses)["logits"]

    def predict(self, images: torch.Tensor, intrinsics: torch.Tensor, rotations: torch.Tensor,
                camera_valid: torch.Tensor | None = None,
                true_poses: torch.Tensor | None = None) -> dict:
        """:meth:`forward`, also giving the poses the model grounded its attention in.

        Args:
            images, intrinsics, rotations, camera_valid, true_poses: as :meth:`forward`.

        Returns:
            ``{"logits": (B, classes, map_h, map_w), "world_poses": (B, agents, 3) or None}``:
            the pose head's estimates (``grounding="estimated"``, with their gradient), the
            given poses (``"true"``) or ``None`` (``"none"``).

        Raises:
            ValueError: as :meth:`forward`.
        """
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (batch, cameras, 3, H, W), got "
                             f"{tuple(images.shape)}")
        B, N, _, H, W = images.shape
        for name, t in (("intrinsics", intrinsics), ("rotations", rotations)):
            if tuple(t.shape) != (B, N, 3, 3):
                raise ValueError(f"{name} must be ({B}, {N}, 3, 3) for these images, got "
                                 f"{tuple(t.shape)}")
        if self.rig_embed is not None and N != self.config.n_cameras:
            raise ValueError(f"this model's rig embedding knows {self.config.n_cameras} cameras, "
                             f"the input has {N}")
        if camera_valid is None:
            camera_valid = torch.ones(B, N, dtype=torch.bool, device=images.device)
        elif tuple(camera_valid.shape) != (B, N):
            raise ValueError(f"camera_valid must be ({B}, {N}), got {tuple(camera_valid.shape)}")
        camera_valid = camera_valid.bool()
        # a sample with no live camera would have nothing to attend to: let it attend to all
        config = self.config
        cpa = config.cameras_per_agent
        alive = agent_alive(camera_valid, cpa)  # the live agents, before the fallback
        camera_valid = camera_valid | ~camera_valid.any(dim=1, keepdim=True)
        if config.grounding == "true":
            if true_poses is None or tuple(true_poses.shape) != (B, N // cpa, 3):
                raise ValueError(f"a model with grounding='true' needs true_poses of shape "
                                 f"({B}, {N // cpa}, 3), got "
                                 f"{None if true_poses is None else tuple(true_poses.shape)}")
        elif true_poses is not None:
            raise ValueError(f"true_poses given to a model with grounding="
                             f"{config.grounding!r}; only grounding='true' takes a pose")
        floor = self.floor is not None and config.grounding != "none"
        features = self.backbone(images.flatten(0, 1), fine=True) if floor \
            else self.backbone(images.flatten(0, 1))
        camera_keys = self.camera_embed(rotations.flatten(-2))  # (B, N, dim)
        if self.rig_embed is not None:
            camera_keys = camera_keys + self.rig_embed
        world_poses = None
        if config.grounding == "estimated":
            world_poses = self.pose_head(
                F.adaptive_avg_pool2d(features[1], _POSE_FEATURES), B)
        elif config.grounding == "true":
            world_poses = true_poses.to(images.dtype)
        map_poses = None
        if world_poses is not None:  # the attention's geometry follows the poses, not their loss
            map_poses = to_map_frame(world_poses.detach(), reference_agents(camera_valid, cpa),
                                     config.map_frame, config.forward_offset)
            cams = camera_poses(map_poses, cpa)
        x = self.map_embedding.expand(B, *self.map_embedding.shape)
        for cross_view, feats, stride, offset in zip(self.cross_views, features,
                                                     self.backbone.strides,
                                                     self.backbone.centre_offsets):
            rays = None
            if config.ray_embedding or map_poses is not None:
                rays = ray_directions(intrinsics, rotations, (H, W), tuple(feats.shape[-2:]),
                                      (stride, offset) if config.ray_centres == "receptive_field"
                                      else None)
            grounding = None
            if map_poses is not None:
                rays_map = map_rays(rays, cams)
                bearing, rng = attention_geometry(self.queries_xy, cams, rays_map,
                                                  config.camera_height, config.cell_size * 4)
                grounding = {"bearing": bearing, "range": rng, "rays_map": rays_map,
                             "centres": cams[..., :2] / self.half_extent,
                             "queries_xy": self.queries_xy / self.half_extent}
            x = cross_view(x, feats, camera_keys, rays if config.ray_embedding else None,
                           camera_valid, grounding)
        encoded, y = x, x
        for block in self.decoder:
            y = block(y, encoded)
        extras = [y]
        if self.splat:
            extras.append(agent_splat(map_poses, alive, config.map_size, config.cell_size))
        if floor:
            extras.append(self._floor_features(features[-1], cams, intrinsics, rotations,
                                               camera_valid, (H, W)))
        y = torch.cat(extras, dim=1) if len(extras) > 1 else y
        return {"logits": self.head(y), "world_poses": world_poses}
