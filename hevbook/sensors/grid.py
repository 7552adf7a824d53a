"""Grid sensors: top-down occupancy grids in the world, ego and ego-forward frames.

A grid is ``H x W`` square cells of side ``cell_size`` laid around a *pose* ``(x, y, theta)``: the
grid's "up" (row 0 is the top row) points along ``theta`` and its centre sits at ``(x, y)``.

===============  ======================================================  =======================
frame            pose of the grid                                        paper's name
===============  ======================================================  =======================
``world``        the arena centre, up = north; the same for every agent  Herd's Eye View (HEV)
``ego``          the agent, up = the agent's heading                     BEV, ego-centric
``ego_forward``  the agent moved forward by ``forward_offset``, up =     BEV, ego-forward
                 heading, so the agent sits near the rear edge
===============  ======================================================  =======================

Objects are *footprints*: oriented boxes and discs on the floor, each of a *kind* (``"block2"``,
``"wall"``, ``"agent"``, ...). A cell is set when any part of a footprint covers it
(:ref:`design notes <design-grid-sensors>`), which is decided exactly with the separating-axis
test of the square cell against the
box (or the clamped distance to the disc). The test is convex, so within one grid row the covered
cells form one interval whose ends have a closed form.

Two implementations compute the same grids, chosen by :class:`GridSensor`'s ``backend``:

* ``"numba"`` (the default): compiled kernels (:mod:`hevbook.sensors.raster_kernels`) draw every
  observer's grid of a scene in one call. They loop over poses, footprints and only the rows a
  footprint can touch, and write the final channels directly. Static footprints are packed once
  per episode (and, in the world frame, drawn once); environments hand their moving footprints
  over as packed arrays (:meth:`GridSensor.observe_packed`).
* ``"numpy"``, the reference: :func:`rasterize` computes, for every (pose, footprint, row), the
  interval with numpy and writes the covered cells in one fancy assignment; in large scenes,
  small footprints are computed over a window of rows around them only. No Python loop runs over
  cells, rows or footprints, and all agents' grids are drawn in one call.

Both use the same floating-point operations in the same order, and the tests check that their
grids are identical over thousands of random scenes in every env and frame.

Channels map kinds to values, for example ``Channel("block", {"block1": 1/3, "block2": 2/3,
"block3": 1.0})``; where footprints of one channel overlap, the largest value wins. Agents are
special: the channel names ``"self"`` and ``"allies"`` select the observing agent and the others,
``"agent"`` selects all of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .raster_kernels import BOX_COLUMNS, DISC_COLUMNS, FRAME_CODES, observe_grids

FRAMES = ("world", "ego", "ego_forward")
AGENT_CHANNELS = ("self", "allies", "agent")
#: the implementations of :meth:`GridSensor.observe`: compiled kernels, and the numpy reference
BACKENDS = ("numba", "numpy")
#: footprints whose half extent along the rows is below this many cells get a window of rows
_WINDOW_MAX_EXTENT = 6.0
#: windows are used only where whole-grid interval arrays would hold at least this many rows
_WINDOW_MIN_WORK = 3000


@dataclass(frozen=True)
class Channel:
    """One grid channel: which footprint kinds it shows, and with what value.

    Args:
        name: the channel's name; ``"self"``, ``"allies"`` and ``"agent"`` are agent channels and
            take no kinds.
        kinds: ``{kind: value}``; values in (0, 1].
    """

    name: str
    kinds: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.name in AGENT_CHANNELS:
            if self.kinds:
                raise ValueError(f"agent channel {self.name!r} takes no kinds, got {self.kinds}")
        elif not self.kinds:
            raise ValueError(f"channel {self.name!r} needs at least one kind")
        for kind, value in self.kinds.items():
            if not 0.0 < float(value) <= 1.0:
                raise ValueError(f"value of kind {kind!r} in channel {self.name!r} must be in "
                                 f"(0, 1], got {value!r}")


_NO_CENTER = np.zeros((0, 2))
_NO_VALUE = np.zeros(0)
_NO_INDEX = np.zeros(0, dtype=np.int64)
_NO_BOXES = np.zeros((0, BOX_COLUMNS))
_NO_DISCS = np.zeros((0, DISC_COLUMNS))


@dataclass
class Footprints:
    """What lies on the floor at one instant, as arrays (world coordinates, radians).

    Boxes: ``box_center (N, 2)``, ``box_half (N, 2)`` half extents along the box's own axes,
    ``box_angle (N,)``, ``box_kind (N,)`` indices into ``kinds``, ``box_agent (N,)`` the agent's
    index for footprints of kind ``"agent"`` and -1 for every other kind. Discs:
    ``disc_center (M, 2)``, ``disc_radius (M,)``, ``disc_kind (M,)``, ``disc_agent (M,)``.

    Args:
        kinds: the kind names that ``box_kind`` and ``disc_kind`` index.
        box_center, box_half, box_angle, box_kind, box_agent: the boxes (default: none).
        disc_center, disc_radius, disc_kind, disc_agent: the discs (default: none).
    """

    kinds: tuple
    box_center: np.ndarray = field(default_factory=lambda: _NO_CENTER)
    box_half: np.ndarray = field(default_factory=lambda: _NO_CENTER)
    box_angle: np.ndarray = field(default_factory=lambda: _NO_VALUE)
    box_kind: np.ndarray = field(default_factory=lambda: _NO_INDEX)
    box_agent: np.ndarray = field(default_factory=lambda: _NO_INDEX)
    disc_center: np.ndarray = field(default_factory=lambda: _NO_CENTER)
    disc_radius: np.ndarray = field(default_factory=lambda: _NO_VALUE)
    disc_kind: np.ndarray = field(default_factory=lambda: _NO_INDEX)
    disc_agent: np.ndarray = field(default_factory=lambda: _NO_INDEX)

    @classmethod
    def build(cls, kinds, boxes=(), discs=()) -> "Footprints":
        """Footprints from lists of boxes ``(kind, (x, y), (w, h), angle[, agent])`` and discs
        ``(kind, (x, y), radius[, agent])``; handy in tests and figures.

        Args:
            kinds: the kind names, in channel order.
            boxes: ``(kind, (x, y), (w, h), angle[, agent])`` tuples; ``agent`` defaults to -1.
            discs: ``(kind, (x, y), radius[, agent])`` tuples; ``agent`` defaults to -1.

        Returns:
            A :class:`Footprints`.

        Raises:
            KeyError: for a kind not in ``kinds``.
        """
        kinds = tuple(kinds)
        kind_index = {k: i for i, k in enumerate(kinds)}
        b = [(kind_index[k], *c, w / 2, h / 2, a, (rest[0] if rest else -1))
             for k, c, (w, h), a, *rest in boxes]
        d = [(kind_index[k], *c, r, (rest[0] if rest else -1)) for k, c, r, *rest in discs]
        b = np.array(b, dtype=np.float64).reshape(-1, 7)
        d = np.array(d, dtype=np.float64).reshape(-1, 5)
        return cls(kinds, b[:, 1:3], b[:, 3:5], b[:, 5], b[:, 0].astype(np.int64),
                   b[:, 6].astype(np.int64), d[:, 1:3], d[:, 3], d[:, 0].astype(np.int64),
                   d[:, 4].astype(np.int64))

    @staticmethod
    def concat(parts: list["Footprints"]) -> "Footprints":
        """Join footprints that share the same ``kinds``.

        Args:
            parts: one or more :class:`Footprints` with equal ``kinds``.

        Returns:
            A :class:`Footprints` with the boxes and discs of every part, in order.
        """
        kinds = parts[0].kinds
        cat = np.concatenate
        return Footprints(kinds, *(cat([getattr(p, name) for p in parts]) for name in (
            "box_center", "box_half", "box_angle", "box_kind", "box_agent",
            "disc_center", "disc_radius", "disc_kind", "disc_agent")))

    def packed(self) -> tuple[np.ndarray, np.ndarray]:
        """The footprints as the packed float64 rows of :mod:`hevbook.sensors.raster_kernels`.

        Returns:
            ``(boxes, discs)``: boxes ``(N, 7)`` of ``x, y, angle, half_w, half_h, kind, agent``
            and discs ``(M, 5)`` of ``x, y, radius, kind, agent``, both C-contiguous.
        """
        boxes = np.empty((len(self.box_angle), 7))
        boxes[:, 0:2] = self.box_center
        boxes[:, 2] = self.box_angle
        boxes[:, 3:5] = self.box_half
        boxes[:, 5] = self.box_kind
        boxes[:, 6] = self.box_agent
        discs = np.empty((len(self.disc_radius), 5))
        discs[:, 0:2] = self.disc_center
        discs[:, 2] = self.disc_radius
        discs[:, 3] = self.disc_kind
        discs[:, 4] = self.disc_agent
        return boxes, discs


_ROWS = {}


def _rows(n_rows: int) -> np.ndarray:
    """Row centres ``r + 0.5`` (cached)."""
    if n_rows not in _ROWS:
        _ROWS[n_rows] = np.arange(n_rows) + 0.5
    return _ROWS[n_rows]


def _box_columns(u, v, cos_a, sin_a, h1, h2, rows):
    """Per row, the open interval of column coordinates whose cells meet the box.

    Inputs are (P, N) (or broadcast to it) in cell units: the box's centre ``(u, v)`` (``u``
    along columns minus one half, ``v`` along rows), its first axis ``(cos a, sin a)`` and its
    half extents ``h1, h2``; ``rows`` are the centres ``r + 0.5`` of the rows to consider, as
    (R, 1, 1) or (R, P, N). Returns ``lo, hi`` of shape (R, P, N): cell ``(r, c)`` meets the box
    iff ``lo < c < hi``; an empty interval has ``hi <= lo``. Rows come first so that numpy's
    inner loops run over the long (P, N) axes.

    The separating-axis test of a unit cell against the box has four axes: the cell's own (the
    box's bounding box, ``|dx| < ex`` and ``|dv| < ey``) and the box's two, where
    ``|k dx + m dv| < t`` is the interval ``dx in (-(m/k) dv - t/|k|, -(m/k) dv + t/|k|)``.
    """
    ac, as_ = np.abs(cos_a), np.abs(sin_a)
    widen = 0.5 * (ac + as_)
    # A zero coefficient (an axis-aligned box) becomes a tiny one: the interval is then either
    # astronomically wide or empty, which is the right answer in both cases.
    k1 = np.maximum(ac, 1e-12)
    k2 = np.maximum(as_, 1e-12)
    # Three constraints stacked: axis e1 = (cos a, sin a), axis e2 = (-sin a, cos a), and the
    # box's bounding box along the columns. Per constraint, the slope of the interval's centre
    # in dv and its half width (written into one buffer: fewer numpy calls than stacking).
    buf = np.empty((2, 3, 1, *u.shape))
    slope, width = buf[0], buf[1]
    np.multiply(np.sign(cos_a), sin_a, out=slope[0, 0])
    slope[0, 0] /= k1
    np.multiply(np.sign(sin_a), cos_a, out=slope[1, 0])
    slope[1, 0] /= -k2
    slope[2] = 0.0
    np.add(h1, widen, out=width[0, 0])
    width[0, 0] /= k1
    np.add(h2, widen, out=width[1, 0])
    width[1, 0] /= k2
    np.add(h1 * ac + h2 * as_, 0.5, out=width[2, 0])
    ey = h1 * as_ + h2 * ac + 0.5
    dv = rows - v  # (R, P, N)
    centre = u - dv * slope  # (3, R, P, N), in column coordinates
    lo = (centre - width).max(axis=0)
    hi = (centre + width).min(axis=0)
    return lo, np.where(np.abs(dv) < ey, hi, -np.inf)


def _disc_columns(u, v, radius, rows):
    """Per row, the open interval of column coordinates whose cells meet the disc: the cell's
    clamped distance to the centre is below the radius (arguments as for boxes)."""
    dv = rows - v
    dy = np.maximum(np.abs(dv) - 0.5, 0.0)
    r2 = radius ** 2 - dy * dy
    half = np.where(r2 > 0, 0.5 + np.sqrt(np.maximum(r2, 0.0)), -np.inf)
    return u - half, u + half


def rasterize(footprints: Footprints, poses: np.ndarray, shape: tuple[int, int], cell_size: float,
              box_layer: np.ndarray, disc_layer: np.ndarray, n_layers: int,
              layer_value: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """Draw footprints into grids at the given poses.

    Args:
        footprints: the scene.
        poses: ``(P, 3)`` grid poses ``(x, y, theta)``: centre and direction of "up".
        shape: ``(H, W)`` cells.
        cell_size: side of a cell in world units.
        box_layer, disc_layer: the output layer of each footprint, -1 to skip it.
        n_layers: number of output layers.
        layer_value: the value of a covered cell in each layer (default 1); one value per layer,
            so the order of overlapping writes never matters.
        out: draw into this ``(P, n_layers, H, W)`` float32 array (for example a copy of an
            earlier drawing) instead of a new zero one.

    Returns:
        ``(P, n_layers, H, W)`` float32 grids.
    """
    H, W = shape
    if out is None:
        out = np.zeros((poses.shape[0], n_layers, H, W), dtype=np.float32)
    ox, oy, th = poses[:, 0:1], poses[:, 1:2], poses[:, 2:3]
    up_x, up_y = np.cos(th) / cell_size, np.sin(th) / cell_size  # (P, 1), per cell
    flat_out = out.reshape(-1)
    for centers, layer, is_box in ((footprints.box_center, box_layer, True),
                                   (footprints.disc_center, disc_layer, False)):
        if layer.size == 0:
            continue
        if layer.min() < 0:
            keep = layer >= 0
            if not keep.any():
                continue
            centers, layer = centers[keep], layer[keep]
        else:
            keep = slice(None)
        dx = centers[:, 0] - ox  # (P, N)
        dy = centers[:, 1] - oy
        # right = (up_y, -up_x); u grows to the right (columns), v downwards (rows).
        u = (dx * up_y - dy * up_x) + (W / 2 - 0.5)  # minus 0.5: compare with c, not c + 0.5
        v = H / 2 - (dx * up_x + dy * up_y)
        if is_box:
            half = footprints.box_half[keep] / cell_size
            a = th - (footprints.box_angle[keep] + np.pi / 2)
            cos_a, sin_a = np.cos(a), np.sin(a)
        else:
            radius = footprints.disc_radius[keep] / cell_size
        groups = [(slice(None), False)]
        if u.size * H > _WINDOW_MIN_WORK:
            # Only the rows a footprint can touch are computed: small footprints in a window
            # of rows around them, large ones (long walls) over the whole grid.
            extent = (half[:, 0] * np.abs(sin_a) + half[:, 1] * np.abs(cos_a) if is_box
                      else np.broadcast_to(radius, u.shape))  # half extent along the rows
            small = extent.max(axis=0) < _WINDOW_MAX_EXTENT
            if small.any():
                groups = [(np.flatnonzero(small), True), (np.flatnonzero(~small), False)]
        for idx, windowed in groups:
            if not isinstance(idx, slice) and idx.size == 0:
                continue
            ug, vg = u[:, idx], v[:, idx]
            if windowed:
                n_win = int(np.ceil(2 * extent[:, idx].max())) + 3
                first = np.floor(vg - extent[:, idx]).astype(np.int64) - 1  # (P, n)
                row_idx = first + np.arange(n_win)[:, None, None]  # (R, P, n)
                rows = row_idx + 0.5
            else:
                row_idx, rows = None, _rows(H)[:, None, None]
            if is_box:
                lo, hi = _box_columns(ug, vg, cos_a[:, idx], sin_a[:, idx], half[idx, 0],
                                      half[idx, 1], rows)
            else:
                lo, hi = _disc_columns(ug, vg, radius[idx], rows)
            _fill(flat_out, lo, hi, layer[idx], row_idx, n_layers, H, W, layer_value)
    return out



def _fill(flat_out, lo, hi, layer, row_idx, n_layers, H, W, layer_value):
    """Write the covered cells of open column intervals ``(lo, hi)`` per (row, pose, footprint)
    into the flat ``(P, n_layers, H, W)`` output; ``row_idx`` (R, P, N) gives each row's grid
    row (None: rows 0..H-1)."""
    # open interval (lo, hi) of c  ->  integer columns c_lo..c_hi inside the grid
    with np.errstate(invalid="ignore"):
        c_lo = np.floor(np.maximum(lo, -1.0)) + 1
        c_hi = np.ceil(np.minimum(hi, W)) - 1
        hit = c_hi >= c_lo  # False where an end is nan (a box that only touches a row)
    if row_idx is not None:
        hit &= (row_idx >= 0) & (row_idx < H)
    # flat indices into the (R, P, N) mask: np.nonzero of a 3-d mask is much slower
    f = np.flatnonzero(hit)
    if f.size == 0:
        return
    _, n_poses, n_fp = hit.shape
    r_idx, rest = np.divmod(f, n_poses * n_fp)
    p_idx, n_idx = np.divmod(rest, n_fp)
    if row_idx is not None:
        r_idx = row_idx.reshape(-1)[f]
    start = c_lo.reshape(-1)[f].astype(np.int64)  # the clamps above keep both inside the grid
    count = c_hi.reshape(-1)[f].astype(np.int64) - start + 1
    row_base = ((p_idx * n_layers + layer[n_idx]) * H + r_idx) * W + start
    ends = np.cumsum(count)
    flat = np.arange(ends[-1]) + np.repeat(row_base - (ends - count), count)
    if layer_value is None:
        flat_out[flat] = 1.0
    else:
        flat_out[flat] = np.repeat(layer_value[layer[n_idx]], count)


class GridSensor:
    """A top-down grid of ``H x W`` cells in one of three frames.

    Args:
        frame: ``"world"``, ``"ego"`` or ``"ego_forward"``.
        shape: ``(H, W)`` cells; ``H`` runs along "up" (north or the agent's heading).
        cell_size: side of one cell in world units.
        channels: the channels, in order (see :class:`Channel`).
        kinds: every footprint kind the scene may contain, in the order of
            the ``kinds`` of :class:`Footprints`.
        center: the world-frame grid's centre (the arena's centre); ignored by ego frames.
        forward_offset: how far ahead of the agent the ego-forward grid's centre lies, in world
            units; default 0.4 of the grid's length, so the agent sits a tenth of the length
            from the rear edge.
        backend: ``"numba"`` (compiled kernels, the default) or ``"numpy"`` (the reference);
            both give identical grids.

    Raises:
        ValueError: for an unknown frame or backend, a non-positive size, an unknown or
            repeated kind.
    """

    def __init__(self, frame: str, shape: tuple[int, int], cell_size: float, channels,
                 kinds, center=(0.0, 0.0), forward_offset: float | None = None,
                 backend: str = "numba"):
        if frame not in FRAMES:
            raise ValueError(f"unknown frame {frame!r}; allowed: {list(FRAMES)}")
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; allowed: {list(BACKENDS)}")
        self.backend = backend
        shape = tuple(int(s) for s in shape)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"grid shape must be two positive integers, got {shape!r}")
        if not cell_size > 0:
            raise ValueError(f"cell_size must be positive, got {cell_size!r}")
        self.frame = frame
        self.shape = shape
        self.cell_size = float(cell_size)
        self.channels = tuple(channels)
        self.kinds = tuple(kinds)
        self.center = np.asarray(center, dtype=np.float64)
        length = shape[0] * self.cell_size
        if forward_offset is None:
            forward_offset = 0.4 * length if frame == "ego_forward" else 0.0
        if frame != "ego_forward" and forward_offset != 0.0:
            raise ValueError(f"forward_offset applies to the ego_forward frame only, got "
                             f"{forward_offset!r} for frame {frame!r}")
        self.forward_offset = float(forward_offset)
        names = [c.name for c in self.channels]
        if len(set(names)) != len(names):
            raise ValueError(f"channel names must be unique, got {names}")
        # Each non-agent kind goes to one layer. A channel's first value is drawn straight into
        # the channel's own layer; each further value of a channel gets an extra layer that is
        # max-combined into the channel afterwards, so overlapping writes never need ordering.
        # After those come one layer per agent index, from which self / allies / agent are made.
        self._kind_layer = np.full(len(self.kinds), -1, dtype=np.int64)
        self._kind_value = np.zeros(len(self.kinds), dtype=np.float64)
        kind_channel = np.full(len(self.kinds), -1, dtype=np.int64)  # for the compiled kernels
        self._extra_layers: list[tuple[int, int]] = []  # (channel, layer)
        n_layers = len(self.channels)
        for ci, ch in enumerate(self.channels):
            value_layer = {}
            for kind, value in ch.kinds.items():
                if kind not in self.kinds:
                    raise ValueError(f"channel {ch.name!r} names unknown kind {kind!r}; "
                                     f"allowed: {list(self.kinds)}")
                k = self.kinds.index(kind)
                if self._kind_layer[k] >= 0:
                    raise ValueError(f"kind {kind!r} appears in more than one channel")
                value = float(value)
                if value not in value_layer:
                    if value_layer:
                        value_layer[value] = n_layers
                        self._extra_layers.append((ci, n_layers))
                        n_layers += 1
                    else:
                        value_layer[value] = ci
                self._kind_layer[k] = value_layer[value]
                self._kind_value[k] = value
                kind_channel[k] = ci
        self._n_value_layers = n_layers
        self._agent_channels = {c.name: i for i, c in enumerate(self.channels)
                                if c.name in AGENT_CHANNELS}
        # Agent footprints are drawn into one layer per agent index, after the value layers.
        if self._agent_channels and "agent" in self.kinds:
            self._kind_layer[self.kinds.index("agent")] = n_layers
        layer_value = np.ones(n_layers + 64, dtype=np.float32)  # and up to 64 agent layers
        for k, layer in enumerate(self._kind_layer):
            if 0 <= layer < n_layers:
                layer_value[layer] = self._kind_value[k]
        self._layer_value = layer_value
        self._scaled = bool((layer_value != 1.0).any())
        # The compiled kernels' description of this sensor (raster_kernels.observe_grids).
        agents_drawn = bool(self._agent_channels) and "agent" in self.kinds
        self._kernel_config = np.array(
            [FRAME_CODES[frame], shape[0], shape[1], len(self.channels),
             self.kinds.index("agent") if agents_drawn else -1,
             *(self._agent_channels.get(name, -1) for name in AGENT_CHANNELS),
             *kind_channel], dtype=np.int64)
        self._kernel_values = self._kind_value.astype(np.float32)
        self._kernel_geometry = np.array([self.cell_size, self.forward_offset, *self.center[:2]],
                                         dtype=np.float64)
        self._no_base = np.zeros((0, *shape), dtype=np.float32)
        self._packed_static = None  # (static, boxes, discs, base) of the last static passed
        self._observer_arrays: dict[tuple, np.ndarray] = {}

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.channels)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """``(channels, H, W)``."""
        return (self.n_channels, *self.shape)

    def poses(self, agent_poses: np.ndarray) -> np.ndarray:
        """The grid pose ``(x, y, theta)`` for each agent pose ``(x, y, heading)``.

        Args:
            agent_poses: ``(n, 3)`` (or ``(3,)``) agent poses, world coordinates and radians.

        Returns:
            ``(n, 3)`` grid poses: the arena's centre facing north in the world frame, the agent's
            pose (moved forward by the ego-forward offset) in the ego frames.
        """
        agent_poses = np.asarray(agent_poses, dtype=np.float64).reshape(-1, 3)
        if self.frame == "world":
            pose = np.array([self.center[0], self.center[1], np.pi / 2])
            return np.broadcast_to(pose, agent_poses.shape).copy()
        poses = agent_poses.copy()
        if self.forward_offset:
            poses[:, 0] += self.forward_offset * np.cos(poses[:, 2])
            poses[:, 1] += self.forward_offset * np.sin(poses[:, 2])
        return poses

    def cell_centers(self, pose) -> np.ndarray:
        """World coordinates ``(H, W, 2)`` of the cell centres of a grid at ``pose``.

        Args:
            pose: a grid pose ``(x, y, theta)`` (see :meth:`poses`).

        Returns:
            ``(H, W, 2)`` world ``(x, y)`` of every cell centre.
        """
        x, y, th = pose
        H, W = self.shape
        right = (np.arange(W) + 0.5 - W / 2) * self.cell_size
        up = (H / 2 - np.arange(H) - 0.5) * self.cell_size
        R, U = np.meshgrid(right, up)
        return np.stack([x + R * np.sin(th) + U * np.cos(th),
                         y - R * np.cos(th) + U * np.sin(th)], axis=-1)

    def cell_of(self, points, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The cell that each world point ``(..., 2)`` falls in, for a grid at ``pose``: the
        inverse of :meth:`cell_centers`.

        Args:
            points: world points ``(..., 2)``.
            pose: a grid pose ``(x, y, theta)`` (see :meth:`poses`).

        Returns:
            ``(row, col, inside)``: indices clipped into the grid, and whether the point lies
            inside it.
        """
        x, y, th = pose
        H, W = self.shape
        d = np.asarray(points, dtype=np.float64) - (x, y)
        right = d[..., 0] * np.sin(th) - d[..., 1] * np.cos(th)
        up = d[..., 0] * np.cos(th) + d[..., 1] * np.sin(th)
        col = np.floor(right / self.cell_size + W / 2).astype(np.int64)
        row = np.floor(H / 2 - up / self.cell_size).astype(np.int64)
        inside = (row >= 0) & (row < H) & (col >= 0) & (col < W)
        return row.clip(0, H - 1), col.clip(0, W - 1), inside

    def window_mask(self, fraction: float) -> np.ndarray:
        """The cells of this grid that a grid of the same frame and cell size, ``fraction`` of
        its rows and columns, would cover: 1 inside that window, 0 outside.

        The window has ``round(fraction * H)`` rows and ``round(fraction * W)`` columns and
        sits where the smaller grid would: centred in the ``world`` and ``ego`` frames; in
        ``ego_forward`` shifted so that the agent sits at the same place relative to the
        window (its forward offset shrinks by ``fraction`` too), rounded to whole cells.

        Args:
            fraction: a number in ``(0, 1]``.

        Returns:
            ``(H, W)`` float32 of 0 and 1.

        Raises:
            ValueError: for a fraction outside ``(0, 1]``.
        """
        if isinstance(fraction, bool) or not isinstance(fraction, (int, float, np.integer,
                                                                   np.floating)) \
                or not 0.0 < float(fraction) <= 1.0:
            raise ValueError(f"window fraction must be a number in (0, 1], got {fraction!r}")
        H, W = self.shape
        h, w = max(1, round(fraction * H)), max(1, round(fraction * W))
        behind = self.forward_offset / self.cell_size * (1.0 - h / H)  # rows the agent is moved
        r0 = min(max(int(round((H - h) / 2 + behind)), 0), H - h)
        c0 = (W - w) // 2
        mask = np.zeros((H, W), dtype=np.float32)
        mask[r0:r0 + h, c0:c0 + w] = 1.0
        return mask

    def observe(self, footprints: Footprints, agent_poses: np.ndarray, observers=None,
                static: Footprints | None = None) -> np.ndarray:
        """The grids of the observing agents.

        Args:
            footprints: the scene (or its moving part, when ``static`` is given); agent
                footprints carry their agent index.
            agent_poses: ``(n_agents, 3)`` pose of every agent index (removed agents included;
                their footprints are simply absent).
            observers: agent indices to observe for, default all.
            static: footprints that do not move during an episode (walls, goal). The world
                frame draws them once and reuses that drawing while the same object is passed.

        Returns:
            ``(len(observers), C, H, W)`` float32.

        Raises:
            ValueError: when the footprints' kinds differ from the sensor's, or for an observer
                outside ``[0, n_agents - 1]``.
        """
        if footprints.kinds != self.kinds:
            raise ValueError(f"footprint kinds {footprints.kinds} differ from the sensor's "
                             f"{self.kinds}")
        if static is not None and static.kinds != self.kinds:
            raise ValueError(f"static footprint kinds {static.kinds} differ from the sensor's "
                             f"{self.kinds}")
        if self.backend == "numba":
            for part in (footprints, static):
                if part is None:
                    continue
                for kind in (part.box_kind, part.disc_kind):
                    if kind.size and not 0 <= kind.min() <= kind.max() < len(self.kinds):
                        raise ValueError(f"footprint kind indices must be in "
                                         f"[0, {len(self.kinds) - 1}], got {kind.tolist()}")
            boxes, discs = footprints.packed()
            return self.observe_packed(boxes, discs, agent_poses, observers, static)
        return self._observe_reference(footprints, agent_poses, observers, static)

    def observe_packed(self, boxes: np.ndarray, discs: np.ndarray, agent_poses: np.ndarray,
                       observers=None, static: Footprints | None = None) -> np.ndarray:
        """:meth:`observe` of footprints already packed (:meth:`Footprints.packed`), with the
        compiled kernels whatever the backend: what the environments call each step.

        Args:
            boxes: ``(N, 7)`` float64 packed boxes (the moving ones, when ``static`` is given).
            discs: ``(M, 5)`` float64 packed discs.
            agent_poses: ``(n_agents, 3)`` pose of every agent index.
            observers: agent indices to observe for, default all.
            static: footprints that do not move during an episode; they are packed (and, in
                the world frame, drawn) once while the same object is passed.

        Returns:
            ``(len(observers), C, H, W)`` float32.

        Raises:
            ValueError: for an observer outside ``[0, n_agents - 1]`` or arrays of the wrong
                shape.
        """
        if not (type(agent_poses) is np.ndarray and agent_poses.dtype == np.float64
                and agent_poses.ndim == 2 and agent_poses.flags.c_contiguous):
            agent_poses = np.ascontiguousarray(agent_poses, dtype=np.float64).reshape(-1, 3)
        n_agents = agent_poses.shape[0]
        if agent_poses.shape[1] != 3:
            raise ValueError(f"agent_poses must be (n_agents, 3), got {agent_poses.shape}")
        observers = self._observer_array(observers, n_agents)
        if boxes.ndim != 2 or boxes.shape[1] != 7 or discs.ndim != 2 or discs.shape[1] != 5:
            raise ValueError(f"packed boxes must be (N, 7) and discs (M, 5), got {boxes.shape} "
                             f"and {discs.shape}")
        if not (boxes.dtype == np.float64 and boxes.flags.c_contiguous):
            boxes = np.ascontiguousarray(boxes, dtype=np.float64)
        if not (discs.dtype == np.float64 and discs.flags.c_contiguous):
            discs = np.ascontiguousarray(discs, dtype=np.float64)
        if static is None:
            static_boxes, static_discs, base = _NO_BOXES, _NO_DISCS, self._no_base
        else:
            if self._packed_static is None or self._packed_static[0] is not static:
                self._packed_static = (static, *self._pack_static(static))
            _, static_boxes, static_discs, base = self._packed_static
        return observe_grids(agent_poses, observers, base, static_boxes, static_discs, boxes,
                             discs, self._kernel_config, self._kernel_values,
                             self._kernel_geometry)

    def _observer_array(self, observers, n_agents: int) -> np.ndarray:
        """``observers`` (``None``: all) as a checked int64 array; lists and tuples of indices,
        what the envs pass, are converted once and remembered."""
        if isinstance(observers, (list, tuple)):
            key = (n_agents, *observers)
        elif observers is None:
            key = (n_agents, None)
        else:
            key = None
        array = self._observer_arrays.get(key) if key is not None else None
        if array is not None:
            return array
        if observers is None:
            array = np.arange(n_agents, dtype=np.int64)
        else:
            array = np.asarray(observers, dtype=np.int64).reshape(-1)
            if array.size and not 0 <= array.min() <= array.max() < n_agents:
                raise ValueError(f"observers must be agent indices in [0, {n_agents - 1}], got "
                                 f"{array.tolist()}")
        if key is not None and len(self._observer_arrays) < 256:
            self._observer_arrays[key] = array
        return array

    def _pack_static(self, static: Footprints):
        """Packed static footprints, or in the world frame (when they hold no agents) their
        drawing, which every later grid starts from."""
        boxes, discs = static.packed()
        agent_kind = self._kernel_config[4]
        if self.frame != "world" or (agent_kind >= 0 and (
                (static.box_kind == agent_kind).any() or (static.disc_kind == agent_kind).any())):
            return boxes, discs, self._no_base
        base = observe_grids(np.zeros((1, 3)), np.zeros(1, dtype=np.int64), self._no_base,
                             _NO_BOXES, _NO_DISCS, boxes, discs, self._kernel_config,
                             self._kernel_values, self._kernel_geometry)[0]
        return _NO_BOXES, _NO_DISCS, base

    def _observe_reference(self, footprints: Footprints, agent_poses: np.ndarray, observers,
                           static: Footprints | None) -> np.ndarray:
        """The numpy reference of :meth:`observe` (``backend="numpy"``)."""
        agent_poses = np.asarray(agent_poses, dtype=np.float64).reshape(-1, 3)
        n_agents = agent_poses.shape[0]
        observers = np.arange(n_agents) if observers is None else np.asarray(observers, int)
        if observers.size and not 0 <= observers.min() <= observers.max() < n_agents:
            raise ValueError(f"observers must be agent indices in [0, {n_agents - 1}], got "
                             f"{observers.tolist()}")
        n_obs = len(observers)
        C = self.n_channels
        first_agent = self._n_value_layers
        n_layers = first_agent + (n_agents if self._agent_channels else 0)
        if self.frame == "world":
            pose = self.poses(agent_poses[:1])
            base = None
            if static is not None:
                if getattr(self, "_static_src", None) is not static or \
                        self._static_grid.shape[1] != n_layers:
                    self._static_src = static
                    self._static_grid = self._draw(static, pose, n_layers)
                base = self._static_grid.copy()
            grids = self._draw(footprints, pose, n_layers, out=base)
        else:
            if static is not None:
                footprints = Footprints.concat([static, footprints])
            grids = self._draw(footprints, self.poses(agent_poses[observers]), n_layers)
        for ci, layer in self._extra_layers:
            np.maximum(grids[:, ci], grids[:, layer], out=grids[:, ci])
        if not self._agent_channels:
            return np.repeat(grids[:, :C], n_obs, axis=0) if self.frame == "world" else \
                np.ascontiguousarray(grids[:, :C])
        if self.frame == "world":  # one drawing serves every observer
            obs = np.repeat(grids[:, :C], n_obs, axis=0)
            instances = grids[0, first_agent:]  # (n_agents, H, W)
            mine = instances[observers]
            everyone = instances.sum(axis=0)
        else:
            obs = grids[:, :C]
            instances = grids[:, first_agent:]  # (n_obs, n_agents, H, W)
            mine = instances[np.arange(n_obs), observers]
            everyone = instances.sum(axis=1)
        # agent layers hold 0 or 1, so "any other agent" is min(everyone - mine, 1)
        if "self" in self._agent_channels:
            obs[:, self._agent_channels["self"]] = mine
        if "allies" in self._agent_channels:
            obs[:, self._agent_channels["allies"]] = np.minimum(everyone - mine, 1.0)
        if "agent" in self._agent_channels:
            obs[:, self._agent_channels["agent"]] = np.minimum(everyone, 1.0)
        return obs if self.frame == "world" else np.ascontiguousarray(obs)

    def _draw(self, fp: Footprints, poses: np.ndarray, n_layers: int, out=None):
        """Rasterise footprints into the value layers plus one layer per agent index."""
        if self._agent_channels:
            # agent footprints go to layer first_agent + agent index (their kind maps to 0)
            box_layer = self._kind_layer[fp.box_kind] + np.maximum(fp.box_agent, 0)
            disc_layer = self._kind_layer[fp.disc_kind] + np.maximum(fp.disc_agent, 0)
        else:  # the agent kind maps to -1: agents are not drawn
            box_layer = self._kind_layer[fp.box_kind]
            disc_layer = self._kind_layer[fp.disc_kind]
        return rasterize(fp, poses, self.shape, self.cell_size, box_layer, disc_layer, n_layers,
                         self._layer_value if self._scaled else None, out)
