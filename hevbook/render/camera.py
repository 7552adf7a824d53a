"""Pinhole cameras and the camera rig each agent carries (:ref:`design notes <design-cameras>`).

Frames and conventions (every rotation here is a proper rotation, det +1):

==========  ====================================================================================
frame       axes
==========  ====================================================================================
world       x east, y north, z up; the floor is z = 0
body        the agent's: origin on the floor under its centre, x forward along the heading,
            y to its left, z up
camera      OpenCV's: origin at the optical centre, x right in the image, y down in the image,
            z forward along the optical axis
==========  ====================================================================================

* A camera's *yaw* turns it about the body's z axis from the heading, left positive (the env
  option ``camera_yaws``); its *pitch* tilts the optical axis down towards the floor, positive
  down (the paper's cameras have pitch 0). Every camera of a rig sits at ``(0, 0, height)`` in
  the body frame, above the agent's centre.
* ``CameraRig.rotations()`` gives ``R`` camera-to-body, as stored beside each image
  (:ref:`design notes <design-cameras>`): a camera-frame vector ``v_cam`` is ``R @ v_cam`` in the
  body frame.
* ``CameraRig.world_to_camera(pose)`` gives ``R_wc, t_wc`` with ``x_cam = R_wc @ X_world + t_wc``,
  the extrinsics ``cv2.projectPoints`` takes (``rvec = cv2.Rodrigues(R_wc)[0]``, ``tvec = t_wc``).
* Pixels are square; ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]`` with
  ``f = (width / 2) / tan(hfov / 2)`` and the principal point at the image centre: at 480 x 224
  and 66 degrees, ``f = 369.6``, ``cx = 240``, ``cy = 112`` (:ref:`design notes <design-cameras>`).
  A pixel
  ``(u, v)`` has its centre at integer coordinates.
"""

from __future__ import annotations

import math

import numpy as np

from .footprint_bounds import footprint_extent

#: height of the agent cameras above the floor (:ref:`design notes <design-cameras>`)
CAMERA_HEIGHT = 1.35
#: horizontal field of view of the Raspberry Pi Camera Module 3, degrees
#: (:ref:`design notes <design-cameras>`)
CAMERA_HFOV = 66.0


def _is_number(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float, np.integer, np.floating)) \
        and math.isfinite(float(x))


class PinholeCamera:
    """An ideal pinhole camera with square pixels and the principal point at the centre.

    Args:
        width: image width in pixels, a positive integer.
        height: image height in pixels, a positive integer.
        hfov_deg: horizontal field of view in degrees, in (0, 180).

    Raises:
        ValueError: for a size that is not a positive integer or a field of view outside
            (0, 180).
    """

    def __init__(self, width: int, height: int, hfov_deg: float = CAMERA_HFOV):
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"camera {name} must be a positive integer number of pixels, "
                                 f"got {value!r}")
        if not _is_number(hfov_deg) or not 0.0 < float(hfov_deg) < 180.0:
            raise ValueError(f"camera hfov_deg must be a number of degrees in (0, 180), got "
                             f"{hfov_deg!r}")
        self.width, self.height, self.hfov_deg = int(width), int(height), float(hfov_deg)
        self.fx = self.fy = (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        self.cx, self.cy = self.width / 2, self.height / 2
        self.K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)``."""
        return self.width, self.height

    @property
    def vfov_deg(self) -> float:
        """The vertical field of view in degrees."""
        return math.degrees(2 * math.atan(self.cy / self.fy))

    def project(self, points_cam) -> np.ndarray:
        """Pixel coordinates ``(..., 2)`` of camera-frame points ``(..., 3)``; points with
        ``z <= 0`` (at or behind the optical centre) give ``nan``.

        Args:
            points_cam: camera-frame points ``(..., 3)`` (x right, y down, z forward).

        Returns:
            float64 ``(..., 2)`` pixel coordinates ``(u, v)``.

        Raises:
            ValueError: when the last axis is not of length 3.
        """
        p = np.asarray(points_cam, dtype=np.float64)
        if p.shape[-1] != 3:
            raise ValueError(f"points_cam must have shape (..., 3), got {p.shape}")
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
        return np.stack([self.fx * p[..., 0] * inv + self.cx, self.fy * p[..., 1] * inv + self.cy],
                        axis=-1)

    def __repr__(self) -> str:
        return f"PinholeCamera({self.width}, {self.height}, hfov_deg={self.hfov_deg:g})"


def camera_to_body(yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """The rotation camera-to-body of one camera yawed left by ``yaw_deg`` and tilted down by
    ``pitch_deg``: its columns are the camera's x (right), y (down) and z (forward) axes in the
    body frame.

    Args:
        yaw_deg: yaw from the agent's heading, degrees, left positive.
        pitch_deg: downward tilt, degrees.

    Returns:
        float64 ``(3, 3)`` ``R_cb``.
    """
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    forward = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch),
                        -math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def look_at(eye, target) -> tuple[np.ndarray, np.ndarray]:
    """Extrinsics ``(R_wc, t_wc)`` of a camera at world point ``eye`` looking at ``target``
    with the image's up as close to world up as possible.

    Args:
        eye: the camera's centre, a world point ``(x, y, z)``.
        target: the world point it looks at.

    Returns:
        ``(R_wc (3, 3), t_wc (3,))`` with ``x_cam = R_wc @ X + t_wc``.

    Raises:
        ValueError: when ``eye`` and ``target`` coincide or the view is straight up or down.
    """
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise ValueError(f"look_at needs eye != target, got eye={eye.tolist()}")
    forward /= norm
    right = np.cross(forward, (0.0, 0.0, 1.0))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"look_at cannot look straight up or down (eye={eye.tolist()}, "
                         f"target={target.tolist()}); allowed: an oblique view")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R_wc = np.stack([right, down, forward], axis=0)
    return R_wc, -R_wc @ eye


class CameraRig:
    """The cameras mounted on one agent: one per yaw, all at ``height`` above its centre.

    Args:
        camera: the :class:`PinholeCamera` every camera of the rig shares.
        yaws_deg: yaw of each camera from the heading, degrees, left positive, in [-180, 180].
        height: height of the optical centres above the floor, positive.
        pitch_deg: downward tilt of every camera, degrees, in (-90, 90).

    Raises:
        ValueError: for an empty or non-numeric list of yaws, a yaw outside [-180, 180], a
            height that is not positive, or a pitch outside (-90, 90).
    """

    def __init__(self, camera: PinholeCamera, yaws_deg, height: float = CAMERA_HEIGHT,
                 pitch_deg: float = 0.0):
        if not isinstance(camera, PinholeCamera):
            raise ValueError(f"camera must be a PinholeCamera, got {camera!r}")
        yaws = np.atleast_1d(np.asarray(yaws_deg, dtype=object))
        if yaws.ndim != 1 or yaws.size == 0 or not all(_is_number(y) and -180 <= float(y) <= 180
                                                       for y in yaws):
            raise ValueError(f"yaws_deg must be one or more yaw angles in degrees, each in "
                             f"[-180, 180] (left positive), got {yaws_deg!r}")
        if not _is_number(height) or float(height) <= 0:
            raise ValueError(f"camera height must be a positive number, got {height!r}")
        if not _is_number(pitch_deg) or not -90 < float(pitch_deg) < 90:
            raise ValueError(f"pitch_deg must be a number of degrees in (-90, 90), got "
                             f"{pitch_deg!r}")
        self.camera = camera
        self.yaws_deg = tuple(float(y) for y in yaws)
        self.height = float(height)
        self.pitch_deg = float(pitch_deg)
        self._R_cb = np.stack([camera_to_body(y, self.pitch_deg) for y in self.yaws_deg])

    @classmethod
    def for_env(cls, env, image_size=None) -> "CameraRig":
        """The rig of ``env``'s agents from its options (``camera_yaws``, ``camera_height``,
        ``camera_hfov``) at ``image_size`` ``(width, height)`` (default: the profile's).

        Args:
            env: an hevbook env.
            image_size: ``(width, height)`` in pixels, or ``None`` for the active profile's.

        Returns:
            A :class:`CameraRig`.

        Raises:
            ValueError: for an ``image_size`` that is not ``(width, height)`` or a bad camera.
        """
        if image_size is None:
            from ..profiles import get_profile
            image_size = get_profile().image_size
        if not isinstance(image_size, (tuple, list)) or len(image_size) != 2:
            raise ValueError(f"image_size must be (width, height), got {image_size!r}")
        o = env.options
        return cls(PinholeCamera(image_size[0], image_size[1], o["camera_hfov"]),
                   o["camera_yaws"], o["camera_height"])

    @property
    def n_cameras(self) -> int:
        return len(self.yaws_deg)

    def rotations(self) -> np.ndarray:
        """``(n_cameras, 3, 3)`` rotations camera-to-body."""
        return self._R_cb.copy()

    def world_to_camera(self, agent_pose) -> tuple[np.ndarray, np.ndarray]:
        """Extrinsics of every camera for an agent at ``agent_pose`` ``(x, y, heading)``
        (radians): ``R_wc (n, 3, 3)`` and ``t_wc (n, 3)`` with ``x_cam = R_wc @ X + t_wc``.

        Args:
            agent_pose: ``(x, y, heading)``, world coordinates and radians.

        Returns:
            ``(R_wc, t_wc)``, one row per camera of the rig.
        """
        x, y, heading = (float(v) for v in np.asarray(agent_pose, dtype=np.float64)[:3])
        c, s = math.cos(heading), math.sin(heading)
        R_bw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # body -> world
        R_cw = R_bw @ self._R_cb  # (n, 3, 3) camera -> world
        R_wc = np.transpose(R_cw, (0, 2, 1))
        center = np.array([x, y, self.height])
        return R_wc, -R_wc @ center

    def __repr__(self) -> str:
        return (f"CameraRig({self.camera!r}, yaws_deg={self.yaws_deg}, height={self.height:g}, "
                f"pitch_deg={self.pitch_deg:g})")


def arena_extent(env) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` world ``(x, y)`` corners of the box around every footprint of ``env``.

    Args:
        env: an hevbook env (reset, so that its footprints exist).

    Returns:
        ``(lo, hi)``, float64 ``(2,)`` each.
    """
    fp = env.footprints()
    return footprint_extent(fp.box_center, fp.box_half, fp.box_angle, fp.disc_center, fp.disc_radius)


def debug_camera(env, image_size=(640, 360), hfov_deg: float = 60.0,
                 elevation_deg: float = 50.0, azimuth_deg: float = -90.0, margin: float = 0.04):
    """A free camera above the arena for figures: it looks down at ``elevation_deg`` at the
    arena's centre from the compass direction ``azimuth_deg`` (degrees counter-clockwise from
    east; -90: from the south, so north is up in the image), as close as it can while the whole
    arena stays in view.

    Args:
        env: an hevbook env (reset, so that its footprints exist).
        image_size: ``(width, height)`` in pixels.
        hfov_deg: horizontal field of view, degrees.
        elevation_deg: how far above the horizon the camera looks down, degrees.
        azimuth_deg: the compass direction the camera looks from, degrees counter-clockwise
            from east.
        margin: the free border around the arena, a fraction of the image size.

    Returns:
        ``(camera, R_wc, t_wc)`` for :meth:`~hevbook.render.raster.SceneRenderer.render_view`.

    Raises:
        ValueError: for an elevation outside (5, 85) degrees or a bad image size or field of view.
    """
    if not _is_number(elevation_deg) or not 5.0 < float(elevation_deg) < 85.0:
        raise ValueError(f"elevation_deg must be a number of degrees in (5, 85), got "
                         f"{elevation_deg!r}")
    camera = PinholeCamera(image_size[0], image_size[1], hfov_deg)
    lo, hi = arena_extent(env)
    top = max(getattr(env, "KIND_HEIGHTS", {}).values(), default=2.0)
    center = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    corners = np.array([(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (0.0, top)])
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    dist = float(np.linalg.norm(hi - lo))
    for _ in range(60):  # step back until the arena's box projects inside the margins
        R_wc, t_wc = look_at(center + dist * direction, center)
        uv = camera.project(corners @ R_wc.T + t_wc)
        mu, mv = margin * camera.width, margin * camera.height
        inside = (np.isfinite(uv).all() and (uv[:, 0] >= mu).all()
                  and (uv[:, 0] <= camera.width - mu).all() and (uv[:, 1] >= mv).all()
                  and (uv[:, 1] <= camera.height - mv).all())
        if inside:
            break
        dist *= 1.06
    # then come closer while it still fits, for a tight frame
    for _ in range(60):
        R_try, t_try = look_at(center + dist / 1.02 * direction, center)
        uv = camera.project(corners @ R_try.T + t_try)
        if not (np.isfinite(uv).all() and (uv[:, 0] >= mu).all()
                and (uv[:, 0] <= camera.width - mu).all() and (uv[:, 1] >= mv).all()
                and (uv[:, 1] <= camera.height - mv).all()):
            break
        dist /= 1.02
        R_wc, t_wc = R_try, t_try
    return camera, R_wc, t_wc


def views_montage(images, per_row: int = 2) -> np.ndarray:
    """The camera images of one sample as one picture: ``per_row`` images a row, in order (a
    row per agent for rigs of ``per_row`` cameras each).

    Args:
        images: ``(cameras, 3, H, W)`` floats in [0, 1] (a dataset item's ``images``, a tensor
            or an array) or ``(cameras, H, W, 3)`` uint8.
        per_row: images a row.

    Returns:
        ``(rows * H, per_row * W, 3)``, float in [0, 1] or uint8 as given; a short last row is
        padded with black.

    Raises:
        ValueError: for another shape or a ``per_row`` below 1.
    """
    imgs = np.asarray(images)
    if isinstance(per_row, bool) or not isinstance(per_row, int) or per_row < 1:
        raise ValueError(f"per_row must be a positive integer, got {per_row!r}")
    if imgs.ndim == 4 and imgs.shape[1] == 3 and imgs.shape[-1] != 3:
        imgs = imgs.transpose(0, 2, 3, 1)
    if imgs.ndim != 4 or imgs.shape[-1] != 3:
        raise ValueError(f"images must be (cameras, 3, H, W) or (cameras, H, W, 3), got "
                         f"{imgs.shape}")
    n = imgs.shape[0]
    rows = -(-n // per_row)
    padded = np.zeros((rows * per_row, *imgs.shape[1:]), dtype=imgs.dtype)
    padded[:n] = imgs
    return np.concatenate([np.concatenate(list(padded[r * per_row:(r + 1) * per_row]), axis=1)
                           for r in range(rows)], axis=0)
