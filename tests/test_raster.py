"""The camera renderer: visibility, walls, horizon, near-plane clipping, piece colours."""

import numpy as np
import pytest

import hevbook
from hevbook.render import KIND_COLORS, CameraRig, PinholeCamera, SceneRenderer, debug_camera
from hevbook.render.raster import GROUND_COLOR, SKY_COLOR, shade_mask
from hevbook.sensors.grid import Footprints

KINDS = ("wall", "pillar", "key", "agent")
HEIGHTS = {"wall": 1.5, "pillar": 2.0, "key": 0.4, "agent": 1.0}


class SceneStub:
    """The few attributes the renderer reads, around a hand-made set of footprints."""

    KIND_HEIGHTS = HEIGHTS
    options = {"camera_yaws": (0.0,), "camera_height": 1.35, "camera_hfov": 66.0}
    possible_agents = ["agent_0"]

    def __init__(self, boxes=(), discs=()):
        self._fp = Footprints.build(KINDS, boxes, discs)
        self._alive = np.ones(1, dtype=bool)

    def footprints(self):
        return self._fp

    def agent_poses(self):
        return np.zeros((1, 3))


def shows(img, rgb, tol=10, min_pixels=1):
    """Whether at least ``min_pixels`` pixels have the colour ``rgb`` at some shade."""
    return int(shade_mask(img, rgb, tol).sum()) >= min_pixels


def fraction(img, rgb, tol=10):
    return float(shade_mask(img, rgb, tol).mean())


def view_east(stub, size=(120, 56), x=0.0, y=0.0, yaw_deg=0.0):
    """A camera at 1.35 above (x, y) looking along yaw_deg from east, pitch 0."""
    cam = PinholeCamera(*size, 66.0)
    R, t = CameraRig(cam, (yaw_deg,)).world_to_camera((x, y, 0.0))
    return SceneRenderer(stub, CameraRig(cam, (0.0,))).render_view(cam, R[0], t[0])


def test_a_small_box_behind_a_big_one_is_hidden_until_moved_aside():
    big = ("pillar", (5.0, 0.0), (3.0, 3.0), 0.0)
    hidden = view_east(SceneStub([big, ("key", (8.0, 0.0), (0.6, 0.6), 0.3)]), (480, 224))
    assert shows(hidden, KIND_COLORS["pillar"], min_pixels=1000)
    assert not shows(hidden, KIND_COLORS["key"])
    seen = view_east(SceneStub([big, ("key", (8.0, 5.0), (0.6, 0.6), 0.3)]), (480, 224))
    assert shows(seen, KIND_COLORS["key"], min_pixels=20)
    # and the big box in front of a long wall hides the wall behind it, not the other way
    wall = ("wall", (12.0, 0.0), (1.0, 30.0), 0.0)
    img = view_east(SceneStub([big, wall]), (480, 224))
    assert shows(img[112:116, 235:245], KIND_COLORS["pillar"], min_pixels=30)


def test_a_camera_facing_a_wall_close_up_sees_mostly_wall():
    img = view_east(SceneStub([("wall", (1.0, 0.0), (1.0, 20.0), 0.0)]))
    assert fraction(img, KIND_COLORS["wall"]) > 0.9, fraction(img, KIND_COLORS["wall"])


def test_sky_above_the_horizon_and_floor_below_at_pitch_zero():
    img = view_east(SceneStub([("key", (-20.0, -20.0), (0.5, 0.5), 0.0)]), (480, 224))
    assert (img[:108] == SKY_COLOR).all()
    below = img[116:].reshape(-1, 3)
    floor = (below == KIND_COLORS["floor"]).all(1) | (below == GROUND_COLOR).all(1)
    assert floor.all()


def test_objects_partly_behind_the_camera_are_clipped_not_dropped_or_wrapped():
    # a long box to the camera's left, from 3 behind to 2 in front of it
    stub = SceneStub([("pillar", (-0.5, 1.5), (5.0, 1.0), 0.0)])
    img = view_east(stub, (480, 224))
    left, right = img[:, :200], img[:, 280:]
    assert shows(left, KIND_COLORS["pillar"], min_pixels=2000)
    assert not shows(right, KIND_COLORS["pillar"])
    # only the scene's colours appear: sky, floor, ground, the pillar's shades
    px = img.reshape(-1, 3)
    known = ((px == SKY_COLOR).all(1) | (px == KIND_COLORS["floor"]).all(1)
             | (px == GROUND_COLOR).all(1))
    base = np.array(KIND_COLORS["pillar"], dtype=np.float64)
    s = px @ base / (base @ base)
    known |= np.abs(px - s[:, None] * base).max(1) <= 3
    assert known.all()
    # wholly behind: nothing of it in view
    behind = view_east(SceneStub([("pillar", (-3.0, 0.0), (2.0, 2.0), 0.0)]), (480, 224))
    assert not shows(behind, KIND_COLORS["pillar"])
    # a camera inside a wall sees its inside faces culled, and does not crash
    view_east(SceneStub([("wall", (0.0, 0.0), (3.0, 3.0), 0.0)]))


@pytest.mark.parametrize("name", hevbook.ENV_NAMES)
def test_images_have_the_rigs_shape_and_dtype(name):
    env = hevbook.make_env(name)
    env.reset(seed=0)
    renderer = SceneRenderer(env)
    rig = renderer.rig
    w, h = hevbook.get_profile().image_size
    images = renderer.render_agent(0)
    assert images.shape == (rig.n_cameras, h, w, 3) and images.dtype == np.uint8
    every = renderer.render_all()
    assert list(every) == env.agents
    assert all(v.shape == images.shape and v.dtype == np.uint8 for v in every.values())
    with pytest.raises(ValueError, match=str(env.n_agents)):
        renderer.render_agent(env.n_agents)


def test_objects_appear_where_the_world_says():
    """The centre of every visible block, projected by the rig's own extrinsics, has its
    kind's colour in the image, unless something nearer stands on the same line of sight."""
    env = hevbook.make_env("push_block")
    env.reset(seed=3)
    rig = CameraRig.for_env(env, (480, 224))
    renderer = SceneRenderer(env, rig)
    fp, poses = env.footprints(), env.agent_poses()
    checked = 0
    for i in range(env.n_agents):
        images = renderer.render_agent(i)
        R_wc, t_wc = rig.world_to_camera(poses[i])
        for k_idx, c in zip(fp.box_kind, fp.box_center):
            kind = fp.kinds[k_idx]
            if not kind.startswith("block"):
                continue
            d = np.hypot(*(c - poses[i, :2]))
            blockers = [cc for cc in fp.box_center if 0.1 < np.hypot(*(cc - poses[i, :2])) < d
                        and abs(np.cross(np.append((c - poses[i, :2]) / d, 0),
                                         np.append(cc - poses[i, :2], 0))[2]) < 2.5]
            for k in range(rig.n_cameras):
                x_cam = R_wc[k] @ np.array([c[0], c[1], 0.375]) + t_wc[k]
                u, v = rig.camera.project(x_cam)
                if x_cam[2] > 1 and 0 <= u < 480 and 0 <= v < 224 and not blockers:
                    assert shows(images[k][int(v):int(v) + 1, int(u):int(u) + 1],
                                 KIND_COLORS[kind]), (i, k, kind)
                    checked += 1
    assert checked >= 2, checked


def test_the_left_camera_sees_what_is_on_the_agents_left():
    env = SceneStub([("key", (0.0, 6.0), (1.0, 1.0), 0.0)])  # north of an agent facing east
    cam = PinholeCamera(120, 56, 66.0)
    env.options = dict(env.options, camera_yaws=(45.0, -45.0))
    images = SceneRenderer(env, CameraRig(cam, (60.0, -60.0))).render_agent(0)
    assert shows(images[0], KIND_COLORS["key"], min_pixels=5)
    assert not shows(images[1], KIND_COLORS["key"])


def test_planar_walls_take_new_piece_colours_every_step():
    env = hevbook.make_env("planar_construction", randomize_colors=True, n_agents=2)
    env.reset(seed=4)
    renderer = SceneRenderer(env)
    cam, R, t = debug_camera(env, (320, 180))
    before_colors = env.piece_colors.copy()
    before = renderer.render_view(cam, R, t)
    env.step({a: [0, 0] for a in env.agents})
    after = renderer.render_view(cam, R, t)
    assert not np.array_equal(before_colors, env.piece_colors)
    for img, colors in ((before, before_colors), (after, env.piece_colors)):
        for rgb in colors:  # every wall and floor piece, at some shade
            if max(rgb) > 40:  # very dark colours cannot be told apart by shade
                assert shows(img, rgb, min_pixels=20), rgb
    assert np.abs(before.astype(int) - after.astype(int)).max(-1).mean() > 10


def test_the_debug_camera_sees_the_whole_arena():
    env = hevbook.make_env("push_block")
    env.reset(seed=1)
    cam, R, t = debug_camera(env)
    img = SceneRenderer(env).render_view(cam, R, t)
    assert img.shape == (360, 640, 3) and img.dtype == np.uint8
    for kind in ("wall", "goal", "block1", "block2", "block3", "agent"):
        assert shows(img, KIND_COLORS[kind], min_pixels=20), kind
    # all four walls: each side of the image has wall pixels
    wall = np.array(KIND_COLORS["wall"], dtype=np.float64)
    px = img.astype(np.float64)
    s = px @ wall / (wall @ wall)
    is_wall = (np.abs(px - s[..., None] * wall).max(-1) <= 10) & (s > 0.55)
    rows, cols = np.nonzero(is_wall)
    assert cols.min() < 200 and cols.max() > 440 and rows.min() < 120 and rows.max() > 240
