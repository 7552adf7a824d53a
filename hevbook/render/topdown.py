"""A top-down debug image of any hevbook env, and an animation helper for the book.

The image is drawn from the env's footprints (the same shapes the grid sensors see), north up,
with OpenCV polygon filling at ``px_per_unit`` pixels per world unit. Agents get an arrow for
their heading and a number.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

#: RGB colour of each footprint kind (unknown kinds are drawn grey).
KIND_COLORS = {
    "floor": (236, 232, 222),
    "wall": (90, 90, 100),
    "goal": (120, 200, 120),
    "block1": (250, 170, 150),
    "block2": (230, 110, 90),
    "block3": (180, 50, 40),
    "agent": (60, 110, 220),
    "door": (150, 100, 40),
    "portal": (150, 80, 200),
    "pillar": (120, 120, 130),
    "tombstone": (70, 70, 70),
    "key": (240, 200, 30),
    "dragon": (40, 150, 60),
    "target": (255, 140, 0),
    "puck": (210, 40, 40),
    "placed_puck": (120, 40, 40),
}
#: drawing order: later kinds are drawn on top.
_ORDER = ("goal", "target", "portal", "door", "wall", "pillar", "tombstone", "block1",
          "block2", "block3", "placed_puck", "puck", "dragon", "key", "agent")


def _box_polygon(center, half, angle):
    c, s = math.cos(angle), math.sin(angle)
    hx, hy = half
    pts = np.array([(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)])
    return center + pts @ np.array([[c, s], [-s, c]])


def render_topdown(env, px_per_unit: float = 16.0) -> np.ndarray:
    """A north-up RGB image (uint8, H x W x 3) of the env's current state.

    Args:
        env: a reset hevbook env.
        px_per_unit: resolution.

    Returns:
        The image; its extent is the world-frame grid's (the arena plus a margin).
    """
    sensor = env.state_sensor
    h_units, w_units = sensor.shape[0] * sensor.cell_size, sensor.shape[1] * sensor.cell_size
    H, W = int(round(h_units * px_per_unit)), int(round(w_units * px_per_unit))
    cx, cy = sensor.center
    img = np.empty((H, W, 3), dtype=np.uint8)
    img[:] = KIND_COLORS["floor"]
    shift = 4  # sub-pixel precision of cv2 polygons

    def to_px(p):
        x = (np.asarray(p)[..., 0] - cx + w_units / 2) * px_per_unit
        y = (cy + h_units / 2 - np.asarray(p)[..., 1]) * px_per_unit
        return np.round(np.stack([x, y], -1) * (1 << shift)).astype(np.int32)

    fp = env.footprints()
    order = {k: _ORDER.index(k) if k in _ORDER else -1 for k in fp.kinds}
    items = []
    for i in range(len(fp.box_kind)):
        kind = fp.kinds[fp.box_kind[i]]
        items.append((order[kind], "box", kind, i))
    for i in range(len(fp.disc_kind)):
        kind = fp.kinds[fp.disc_kind[i]]
        items.append((order[kind], "disc", kind, i))
    for _, shape, kind, i in sorted(items, key=lambda t: t[0]):
        color = KIND_COLORS.get(kind, (150, 150, 150))
        if shape == "box":
            poly = _box_polygon(fp.box_center[i], fp.box_half[i], fp.box_angle[i])
            cv2.fillPoly(img, [to_px(poly)], color, lineType=cv2.LINE_AA, shift=shift)
        else:
            c = to_px(fp.disc_center[i])
            r = int(round(fp.disc_radius[i] * px_per_unit * (1 << shift)))
            cv2.circle(img, tuple(int(v) for v in c), r, color, -1, cv2.LINE_AA, shift)
    poses = env.agent_poses()
    for i in np.flatnonzero(env._alive):
        x, y, h = poses[i]
        tip = to_px(np.array([x + 0.9 * math.cos(h), y + 0.9 * math.sin(h)])) >> shift
        base = to_px(np.array([x, y])) >> shift
        cv2.arrowedLine(img, tuple(int(v) for v in base), tuple(int(v) for v in tip),
                        (255, 255, 255), 2, cv2.LINE_AA, tipLength=0.4)
        cv2.putText(img, str(i), (int(base[0]) + 6, int(base[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def episode_animation(frames, fps: int = 10, title: str | None = None, scale: float = 4.0):
    """A matplotlib animation of top-down frames; ``.to_jshtml()`` plays it in the HTML book.

    Args:
        frames: a non-empty list of RGB images of one size.
        fps: frames per second.
        title: drawn above the animation.
        scale: figure width in inches.

    Raises:
        ValueError: for an empty list of frames.
    """
    import matplotlib.pyplot as plt
    from matplotlib import animation

    if not frames:
        raise ValueError("episode_animation needs at least one frame, got none")
    h, w = frames[0].shape[:2]
    fig, ax = plt.subplots(figsize=(scale, scale * h / w))
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    im = ax.imshow(frames[0])
    fig.tight_layout()

    def update(k):
        im.set_data(frames[k])
        return (im,)

    anim = animation.FuncAnimation(fig, update, frames=len(frames), interval=1000 / fps,
                                   blit=True)
    plt.close(fig)
    return anim
