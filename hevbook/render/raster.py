"""A software renderer of the agents' camera views (numpy and OpenCV, one core).

Every call builds a 3D scene from the 2D world the env describes
(:meth:`~hevbook.envs.base.ArenaEnv.footprints`, ``KIND_HEIGHTS``), then draws it for each camera:

* **Sky and floor.** The image starts as sky. A ground plane reaching far beyond the arena is
  drawn first, then the arena's floor in ``KIND_COLORS["floor"]`` (Planar Construction: its two
  floor pieces in their ``env.piece_colors``), then the kinds of height 0 painted on the floor
  (Push Block's goal strip, Planar Construction's targets).
* **Objects.** Every other footprint is a vertical prism of its kind's height: boxes as boxes,
  discs as 16-gon prisms, in ``KIND_COLORS`` of their kind (all agents one colour); Planar
  Construction's walls take the colour of their piece. Side faces are shaded by how they face a
  fixed light from the north-east (0.64 to 0.92 of the colour), tops keep the full colour, so
  edges read in every view and a face's colour does not depend on the camera.
* **Clipping.** Faces wholly outside the view frustum are dropped in numpy; faces that cross the
  near plane ``z = NEAR`` (the floor always does) are clipped against it (Sutherland-Hodgman), so
  nothing behind the camera wraps around through the projection's sign change.

**Visibility: a painter's algorithm, not a z-buffer.** The scene is a flat floor under vertical
prisms whose footprints do not overlap. A viewing ray, projected on the floor, is a 2D ray from
the camera's floor point, and it meets the prisms in the order in which it meets their
footprints; so an order of the footprints from far to near is a correct drawing order for the
prisms in 3D, for any camera above the floor, at any pitch. Within one convex prism the faces
turned towards the camera never overlap, so their order is free; back faces are culled. The
footprints are sorted by their 2D distance to the camera's floor point. That order is exact for
small objects; for long ones (walls 25 to 32 long) it is not, so every prism longer than
``CHUNK`` (1.0, a wall's thickness) is split into pieces of at most that length, keeping only
the faces on its outside. The floor and its paint are drawn first: nothing is below them. A
z-buffer in numpy would cost per-pixel work for every face in every view; here each visible face
is one ``cv2.fillConvexPoly`` call (with sub-pixel vertices), and the projection of all vertices
of a view is one batched numpy computation, so a book-size view of a full scene takes under
a millisecond (``hevbook bench render``).

Agents see through their own bodies: :meth:`SceneRenderer.render_agent` leaves the observing
agent out (its camera sits above its centre, and Planar Construction's wide agents would
otherwise see their own top at the bottom of the image).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .camera import CameraRig, PinholeCamera
from .footprint_bounds import box_corners, footprint_extent
from .topdown import KIND_COLORS

#: RGB of the sky and of the ground outside the arena (design: apart from every kind's colour).
SKY_COLOR = (150, 190, 232)
GROUND_COLOR = (196, 192, 180)
#: colour of kinds that ``KIND_COLORS`` does not name
UNKNOWN_COLOR = (150, 150, 150)
#: height of kinds that the env's ``KIND_HEIGHTS`` does not name
DEFAULT_HEIGHT = 1.0
#: near clipping plane, world units in front of the optical centre
NEAR = 0.05
#: longest side of one prism piece (see the module docstring), world units
CHUNK = 1.0
#: sides of the polygon that stands for a disc
DISC_SIDES = 16
#: how far the ground plane reaches beyond the arena, world units
GROUND_REACH = 300.0
#: horizontal direction of the light for the side shading, and the shading range
_LIGHT = np.array([math.cos(math.radians(40)), math.sin(math.radians(40))])
_SIDE_SHADE = (0.78, 0.14)  # shade = a + b * cos(angle between face normal and light)
#: sub-pixel bits of the vertices given to OpenCV
_SHIFT = 4
_PX_LIMIT = 1.0e6  # projected coordinates are clamped here so that they fit int32 after shifting


# -- scene construction --------------------------------------------------------------------

def _split_boxes(center, half, angle):
    """Split boxes into pieces of side at most ``CHUNK``.

    Returns the pieces' ``center, half, angle``, the index of the box each came from, and a
    ``(P, 4)`` mask of the piece's sides (in :func:`box_corners` edge order: -y, +x, +y, -x in
    the box's own axes) that lie on the box's outside."""
    m = np.maximum(np.ceil(2 * half / CHUNK - 1e-9), 1).astype(np.int64)  # (N, 2)
    counts = m[:, 0] * m[:, 1]
    src = np.repeat(np.arange(len(half)), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    mx, my = m[src, 0], m[src, 1]
    a, b = k % mx, k // mx
    piece_half = half[src] / m[src]
    local = np.stack([-half[src, 0] + (2 * a + 1) * piece_half[:, 0],
                      -half[src, 1] + (2 * b + 1) * piece_half[:, 1]], axis=-1)
    c, s = np.cos(angle[src]), np.sin(angle[src])
    piece_center = center[src] + np.stack([c * local[:, 0] - s * local[:, 1],
                                           s * local[:, 0] + c * local[:, 1]], axis=-1)
    outside = np.stack([b == 0, a == mx - 1, b == my - 1, a == 0], axis=-1)
    return piece_center, piece_half, angle[src], src, outside


def _side_shade(normals2d) -> np.ndarray:
    return _SIDE_SHADE[0] + _SIDE_SHADE[1] * (normals2d @ _LIGHT)


class _FaceGroups:
    """Faces collected by vertex count: vertices (F, n, 3), normal (F, 3), colour (F, 3),
    background order (F,) (-1 for faces of objects) and object index (F,)."""

    def __init__(self):
        self._parts: dict[int, list] = {}

    def add(self, verts, normals, colors, bg_order, obj):
        n = verts.shape[1]
        F = verts.shape[0]
        if F == 0:
            return
        self._parts.setdefault(n, []).append((
            verts, np.broadcast_to(normals, (F, 3)), np.broadcast_to(colors, (F, 3)),
            np.broadcast_to(np.asarray(bg_order, dtype=np.float64), (F,)),
            np.broadcast_to(np.asarray(obj, dtype=np.int64), (F,))))

    def arrays(self) -> list[tuple]:
        out = []
        for n, parts in sorted(self._parts.items()):
            verts, normals, colors, bg, obj = (np.concatenate([p[i] for p in parts])
                                               for i in range(5))
            out.append((verts, normals, np.clip(colors, 0, 255).round().astype(np.int64),
                        bg, obj))
        return out


class Scene:
    """The 3D scene of one instant: faces grouped by vertex count, and the 2D footprint of
    every object for the drawing order. Built by :meth:`SceneRenderer.scene`.

    Args:
        groups: the faces, one ``(verts, normals, color, bg, obj)`` group per vertex count.
        obj_center: ``(n, 2)`` centre of every object's footprint.
        obj_half: ``(n, 2)`` half extents of the box footprints.
        obj_angle: ``(n,)`` angle of the box footprints, radians.
        obj_radius: ``(n,)`` radius of the disc footprints, 0 for boxes.
        obj_agent: ``(n,)`` the agent's index for parts of an agent, else -1.
    """

    def __init__(self, groups, obj_center, obj_half, obj_angle, obj_radius, obj_agent):
        self.groups = groups
        self.obj_center, self.obj_half = obj_center, obj_half
        self.obj_cos, self.obj_sin = np.cos(obj_angle), np.sin(obj_angle)
        self.obj_radius = obj_radius  # > 0 for discs, 0 for boxes
        self.obj_agent = obj_agent

    @property
    def n_faces(self) -> int:
        return sum(len(g[0]) for g in self.groups)

    def distances(self, point2d) -> np.ndarray:
        """2D distance from ``point2d`` to every object's footprint.

        Args:
            point2d: a world point ``(x, y)``.

        Returns:
            float64 ``(n,)``, 0 inside a footprint.
        """
        d = point2d - self.obj_center
        u = np.abs(self.obj_cos * d[:, 0] + self.obj_sin * d[:, 1])
        v = np.abs(-self.obj_sin * d[:, 0] + self.obj_cos * d[:, 1])
        box = np.hypot(np.maximum(u - self.obj_half[:, 0], 0),
                       np.maximum(v - self.obj_half[:, 1], 0))
        disc = np.maximum(np.hypot(d[:, 0], d[:, 1]) - self.obj_radius, 0)
        return np.where(self.obj_radius > 0, disc, box)


def build_scene(env) -> Scene:
    """The 3D scene of ``env``'s current state (see the module docstring).

    Args:
        env: an hevbook env (reset).

    Returns:
        A :class:`Scene`.
    """
    fp = env.footprints()
    heights = getattr(env, "KIND_HEIGHTS", {})
    kinds = fp.kinds
    kind_height = np.array([float(heights.get(k, DEFAULT_HEIGHT)) for k in kinds])
    kind_color = np.array([KIND_COLORS.get(k, UNKNOWN_COLOR) for k in kinds], dtype=np.float64)
    pieces = getattr(env, "pieces", None)
    piece_colors = getattr(env, "piece_colors", None)
    by_piece = pieces is not None and piece_colors is not None and hasattr(env, "walls")
    wall_kind = kinds.index("wall") if "wall" in kinds else -1

    groups = _FaceGroups()
    up = np.array([0.0, 0.0, 1.0])

    # -- solids: boxes (split into pieces) and discs ---------------------------------------
    b_center, b_half, b_angle = fp.box_center, fp.box_half, fp.box_angle
    b_kind, b_agent = fp.box_kind, fp.box_agent
    b_color = kind_color[b_kind] if len(b_kind) else np.zeros((0, 3))
    b_height = kind_height[b_kind] if len(b_kind) else np.zeros(0)
    if by_piece:  # Planar Construction: walls from the env's pieces, coloured by piece
        keep = b_kind != wall_kind
        walls = env.walls
        w_center = np.array([w[0] for w in walls], dtype=np.float64).reshape(-1, 2)
        w_half = np.array([w[1] for w in walls], dtype=np.float64).reshape(-1, 2) / 2
        w_angle = np.array([w[2] for w in walls], dtype=np.float64)
        w_piece = np.array([w[3] for w in walls], dtype=np.int64)
        w_height = np.array([pieces[p].height for p in w_piece], dtype=np.float64)
        colors = np.asarray(piece_colors, dtype=np.float64)
        b_center = np.concatenate([b_center[keep], w_center])
        b_half = np.concatenate([b_half[keep], w_half])
        b_angle = np.concatenate([b_angle[keep], w_angle])
        b_agent = np.concatenate([b_agent[keep], np.full(len(walls), -1)])
        b_color = np.concatenate([b_color[keep], colors[w_piece]])
        b_height = np.concatenate([b_height[keep], w_height])
    solid = b_height > 0
    pc, ph, pa, src, outside = _split_boxes(b_center[solid], b_half[solid], b_angle[solid])
    p_color, p_height = b_color[solid][src], b_height[solid][src]
    n_box_obj = len(pc)
    corners = box_corners(pc, ph, pa)  # (P, 4, 2)
    obj = np.arange(n_box_obj)
    _add_prisms(groups, corners, p_height, p_color, obj, outside)

    d_solid = kind_height[fp.disc_kind] > 0 if len(fp.disc_kind) else np.zeros(0, dtype=bool)
    dc, dr = fp.disc_center[d_solid], fp.disc_radius[d_solid]
    phi = 2 * np.pi * np.arange(DISC_SIDES) / DISC_SIDES
    ring = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    d_corners = dc[:, None, :] + dr[:, None, None] * ring  # (D, 16, 2) counter-clockwise
    d_kind = fp.disc_kind[d_solid]
    _add_prisms(groups, d_corners, kind_height[d_kind], kind_color[d_kind],
                n_box_obj + np.arange(len(dc)), None)

    obj_center = np.concatenate([pc, dc])
    obj_half = np.concatenate([ph, np.zeros((len(dc), 2))])
    obj_angle = np.concatenate([pa, np.zeros(len(dc))])
    obj_radius = np.concatenate([np.zeros(n_box_obj), dr])
    obj_agent = np.concatenate([b_agent[solid][src], fp.disc_agent[d_solid]])

    # -- background: ground, floor, paint --------------------------------------------------
    lo, hi = footprint_extent(b_center, b_half, b_angle, fp.disc_center, fp.disc_radius)
    far_lo, far_hi = lo - GROUND_REACH, hi + GROUND_REACH
    groups.add(_rect(far_lo, far_hi)[None], up, np.array(GROUND_COLOR, dtype=np.float64), 0, -1)
    if by_piece:
        for i, piece in enumerate(pieces):
            if piece.kind != "floor":
                continue
            for poly in piece.polygons:
                poly = np.asarray(poly, dtype=np.float64)
                verts = np.concatenate([poly, np.zeros((len(poly), 1))], axis=1)[None]
                groups.add(verts, up, np.asarray(piece_colors[i], dtype=np.float64), 1, -1)
    else:
        walls = fp.box_kind == wall_kind
        if walls.any():  # the floor reaches under the walls, whose inside bounds it
            f_lo, f_hi = footprint_extent(fp.box_center[walls], fp.box_half[walls],
                                 fp.box_angle[walls], np.zeros((0, 2)), np.zeros(0))
        else:
            f_lo, f_hi = lo, hi
        groups.add(_rect(f_lo, f_hi)[None], up, np.array(KIND_COLORS["floor"], dtype=np.float64),
                   1, -1)
    paint_b = (kind_height[fp.box_kind] == 0) if len(fp.box_kind) else np.zeros(0, dtype=bool)
    if paint_b.any():
        c = box_corners(fp.box_center[paint_b], fp.box_half[paint_b], fp.box_angle[paint_b])
        verts = np.concatenate([c, np.zeros(c.shape[:2] + (1,))], axis=-1)
        groups.add(verts, up, kind_color[fp.box_kind[paint_b]], 2, -1)
    paint_d = (kind_height[fp.disc_kind] == 0) if len(fp.disc_kind) else np.zeros(0, dtype=bool)
    if paint_d.any():
        c = fp.disc_center[paint_d][:, None, :] + fp.disc_radius[paint_d][:, None, None] * ring
        verts = np.concatenate([c, np.zeros(c.shape[:2] + (1,))], axis=-1)
        groups.add(verts, up, kind_color[fp.disc_kind[paint_d]], 3, -1)
    return Scene(groups.arrays(), obj_center, obj_half, obj_angle, obj_radius, obj_agent)


def _add_prisms(groups, corners, height, color, obj, outside):
    """Side quads (those marked in ``outside``, or all) and the top of each prism over a
    counter-clockwise footprint ``corners (N, K, 2)``."""
    N, K = corners.shape[:2]
    if N == 0:
        return
    nxt = np.roll(corners, -1, axis=1)
    edge = nxt - corners
    normal2 = np.stack([edge[..., 1], -edge[..., 0]], axis=-1)
    normal2 /= np.linalg.norm(normal2, axis=-1, keepdims=True)
    z0 = np.zeros((N, K, 1))
    zh = np.broadcast_to(height[:, None, None], (N, K, 1))
    quads = np.stack([np.concatenate([corners, z0], -1), np.concatenate([nxt, z0], -1),
                      np.concatenate([nxt, zh], -1), np.concatenate([corners, zh], -1)],
                     axis=2)  # (N, K, 4, 3)
    shade = _side_shade(normal2)  # (N, K)
    side_color = color[:, None, :] * shade[..., None]
    mask = np.ones((N, K), dtype=bool) if outside is None else outside
    normals3 = np.concatenate([normal2, np.zeros((N, K, 1))], axis=-1)
    objs = np.broadcast_to(obj[:, None], (N, K))
    groups.add(quads[mask], normals3[mask], side_color[mask], -1, objs[mask])
    top = np.concatenate([corners, zh], axis=-1)
    groups.add(top, np.array([0.0, 0.0, 1.0]), color, -1, obj)


def _rect(lo, hi) -> np.ndarray:
    return np.array([(lo[0], lo[1], 0.0), (hi[0], lo[1], 0.0), (hi[0], hi[1], 0.0),
                     (lo[0], hi[1], 0.0)])


# -- drawing -------------------------------------------------------------------------------

def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Clip a convex camera-frame polygon ``(n, 3)`` to ``z >= NEAR`` (Sutherland-Hodgman)."""
    out = []
    n = len(poly)
    z = poly[:, 2]
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        ina, inb = z[k] >= NEAR, z[(k + 1) % n] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            out.append(a + (NEAR - a[2]) / (b[2] - a[2]) * (b - a))
    return np.array(out).reshape(-1, 3)


def render_scene(scene: Scene, camera: PinholeCamera, R_wc, t_wc, exclude_agent=None,
                 out=None) -> np.ndarray:
    """Draw ``scene`` for one camera with extrinsics ``R_wc, t_wc``: an ``(H, W, 3)`` uint8 RGB
    image (written into ``out`` when given). Objects of agent ``exclude_agent`` are left out.

    Args:
        scene: from :func:`build_scene`.
        camera: the :class:`~hevbook.render.camera.PinholeCamera`.
        R_wc: world-to-camera rotation ``(3, 3)``.
        t_wc: world-to-camera translation ``(3,)``.
        exclude_agent: an agent's index (its own body is not drawn), or ``None``.
        out: a uint8 ``(H, W, 3)`` array to draw into, or ``None``.

    Returns:
        uint8 ``(H, W, 3)`` (``out`` when given).
    """
    W, H = camera.width, camera.height
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    R = np.asarray(R_wc, dtype=np.float64)
    t = np.asarray(t_wc, dtype=np.float64)
    eye = -R.T @ t
    img = np.empty((H, W, 3), dtype=np.uint8) if out is None else out
    img[:] = SKY_COLOR
    dist = scene.distances(eye[:2])
    excluded = (scene.obj_agent == exclude_agent) if exclude_agent is not None else None
    keys, polys, colors = [], [], []
    scale = float(1 << _SHIFT)
    for verts, normals, color, bg, obj in scene.groups:
        is_bg = bg >= 0
        facing = np.einsum("fi,fi->f", normals, eye - verts[:, 0]) > 1e-9
        keep = is_bg | facing
        if excluded is not None:
            keep &= ~(excluded[obj] & (obj >= 0))
        idx = np.flatnonzero(keep)
        if not idx.size:
            continue
        Xc = verts[idx] @ R.T + t  # (F, n, 3)
        x, y, z = Xc[..., 0], Xc[..., 1], Xc[..., 2]
        out_of_view = ((z < NEAR).all(1) | (fx * x > (W - cx) * z).all(1)
                       | (fx * x < -cx * z).all(1) | (fy * y > (H - cy) * z).all(1)
                       | (fy * y < -cy * z).all(1))
        inside = ~out_of_view
        crossing = inside & (z < NEAR).any(1)
        whole = inside & ~crossing
        key = np.where(is_bg[idx], bg[idx] - 1e9, -dist[np.maximum(obj[idx], 0)])
        if whole.any():
            zw = z[whole]
            uv = np.stack([fx * x[whole] / zw + cx, fy * y[whole] / zw + cy], axis=-1)
            pts = np.round(np.clip(uv, -_PX_LIMIT, _PX_LIMIT) * scale).astype(np.int32)
            polys.extend(pts)
            keys.append(key[whole])
            colors.extend(color[idx[whole]].tolist())
        for k in np.flatnonzero(crossing):
            clipped = _clip_near(Xc[k])
            if len(clipped) < 3:
                continue
            uv = np.stack([fx * clipped[:, 0] / clipped[:, 2] + cx,
                           fy * clipped[:, 1] / clipped[:, 2] + cy], axis=-1)
            polys.append(np.round(np.clip(uv, -_PX_LIMIT, _PX_LIMIT) * scale)
                         .astype(np.int32))
            keys.append(key[k:k + 1])
            colors.append(color[idx[k]].tolist())
    if polys:
        order = np.argsort(np.concatenate(keys), kind="stable")
        fill = cv2.fillConvexPoly
        for k in order.tolist():
            fill(img, polys[k], colors[k], cv2.LINE_8, _SHIFT)
    return img


class SceneRenderer:
    """Camera images of an env's current state (see the module docstring).

    Args:
        env: a reset hevbook env (or any object with ``footprints()``, ``KIND_HEIGHTS``,
            ``agent_poses()``, ``_alive``, ``possible_agents`` and, without ``rig``, the camera
            options).
        rig: the agents' :class:`~hevbook.render.camera.CameraRig`; default
            ``CameraRig.for_env(env)`` at the profile's image size.

    Raises:
        ValueError: when ``rig`` is not a :class:`~hevbook.render.camera.CameraRig`.

    Example::

        renderer = SceneRenderer(env)
        images = renderer.render_agent(0)  # (n_cameras, H, W, 3) uint8
    """

    def __init__(self, env, rig: CameraRig | None = None):
        self.env = env
        self.rig = CameraRig.for_env(env) if rig is None else rig
        if not isinstance(self.rig, CameraRig):
            raise ValueError(f"rig must be a CameraRig, got {rig!r}")

    def scene(self) -> Scene:
        """The 3D scene of the env's current state."""
        return build_scene(self.env)

    def _check_agent(self, i):
        n = len(self.env.possible_agents)
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < n:
            raise ValueError(f"agent index must be an integer in [0, {n - 1}], got {i!r}")

    def _render_rig(self, scene, i, out):
        R_wc, t_wc = self.rig.world_to_camera(self.env.agent_poses()[i])
        for c in range(self.rig.n_cameras):
            render_scene(scene, self.rig.camera, R_wc[c], t_wc[c], exclude_agent=int(i),
                         out=out[c])
        return out

    def render_agent(self, i: int) -> np.ndarray:
        """``(n_cameras, H, W, 3)`` uint8 images of agent ``i``'s cameras (its last pose if it
        was removed).

        Args:
            i: the agent's index in ``env.possible_agents``.

        Returns:
            uint8 ``(n_cameras, H, W, 3)``.

        Raises:
            ValueError: for an index outside the env's agents.
        """
        self._check_agent(i)
        cam = self.rig.camera
        out = np.empty((self.rig.n_cameras, cam.height, cam.width, 3), dtype=np.uint8)
        return self._render_rig(self.scene(), i, out)

    def render_all(self) -> dict[str, np.ndarray]:
        """``{agent name: (n_cameras, H, W, 3) images}`` for every live agent; the scene is
        built once for all of them."""
        scene = self.scene()
        cam = self.rig.camera
        images = {}
        for i in np.flatnonzero(self.env._alive):
            out = np.empty((self.rig.n_cameras, cam.height, cam.width, 3), dtype=np.uint8)
            images[self.env.possible_agents[i]] = self._render_rig(scene, int(i), out)
        return images

    def render_view(self, camera: PinholeCamera, R_wc, t_wc) -> np.ndarray:
        """``(H, W, 3)`` uint8 image of any camera (for example
        :func:`~hevbook.render.camera.debug_camera`'s), with every agent drawn.

        Args:
            camera: the :class:`~hevbook.render.camera.PinholeCamera`.
            R_wc: world-to-camera rotation ``(3, 3)``.
            t_wc: world-to-camera translation ``(3,)``.

        Returns:
            uint8 ``(H, W, 3)``.

        Raises:
            ValueError: when ``camera`` is not a ``PinholeCamera``.
        """
        if not isinstance(camera, PinholeCamera):
            raise ValueError(f"camera must be a PinholeCamera, got {camera!r}")
        return render_scene(self.scene(), camera, R_wc, t_wc)


def shade_mask(image: np.ndarray, rgb, tol: float = 10.0) -> np.ndarray:
    """Which pixels of an ``(H, W, 3)`` image show the colour ``rgb`` at some shade (the
    renderer darkens side faces to 55-100 % of a colour): ``(H, W)`` bool, for checking what a
    camera sees.

    Args:
        image: uint8 (or float) ``(H, W, 3)`` RGB.
        rgb: the full colour ``(r, g, b)``, 0-255.
        tol: the largest difference per channel from the shaded colour.

    Returns:
        bool ``(H, W)``.
    """
    base = np.asarray(rgb, dtype=np.float64)
    px = np.asarray(image, dtype=np.float64).reshape(-1, 3)
    s = px @ base / (base @ base)
    match = (np.abs(px - s[:, None] * base).max(axis=1) <= tol) & (s > 0.55) & (s < 1.05)
    return match.reshape(np.shape(image)[:2])
