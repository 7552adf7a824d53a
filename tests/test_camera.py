"""Pinhole cameras and agent rigs: intrinsics, extrinsics against OpenCV, frame conventions."""

import math

import cv2
import numpy as np
import pytest

import hevbook
from hevbook.render import CameraRig, PinholeCamera, debug_camera


def test_intrinsics_at_paper_size():
    cam = PinholeCamera(480, 224, 66.0)
    assert cam.K.dtype == np.float64 and cam.K.shape == (3, 3)
    assert cam.K[0, 0] == pytest.approx(369.6, abs=0.05) and cam.K[1, 1] == cam.K[0, 0]
    assert (cam.K[0, 2], cam.K[1, 2]) == (240.0, 112.0)
    assert cam.K[2].tolist() == [0.0, 0.0, 1.0] and cam.K[0, 1] == cam.K[1, 0] == 0.0


def test_projection_matches_opencv_on_random_rigs():
    rng = np.random.default_rng(0)
    cam = PinholeCamera(480, 224, 66.0)
    for trial in range(20):
        yaws = rng.uniform(-180, 180, size=int(rng.integers(1, 5)))
        rig = CameraRig(cam, yaws, height=rng.uniform(0.3, 2.5), pitch_deg=rng.uniform(-30, 30))
        pose = (rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-math.pi, math.pi))
        R_wc, t_wc = rig.world_to_camera(pose)
        for R, t in zip(R_wc, t_wc):
            # random points in front of this camera, back in the world frame
            p_cam = np.stack([rng.uniform(-5, 5, 50), rng.uniform(-3, 3, 50),
                              rng.uniform(0.5, 30, 50)], axis=1)
            world = (p_cam - t) @ R  # R^T (p - t)
            ours = cam.project(world @ R.T + t)
            rvec, _ = cv2.Rodrigues(R)
            theirs, _ = cv2.projectPoints(world.reshape(-1, 1, 3), rvec, t, cam.K, None)
            assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-3, trial


def test_points_behind_the_camera_project_to_nan():
    uv = PinholeCamera(120, 56).project([[0.0, 0.0, -1.0], [0.0, 0.0, 2.0]])
    assert np.isnan(uv[0]).all() and uv[1].tolist() == [60.0, 28.0]


def test_rig_rotations_are_proper_and_yaw_left_is_positive():
    rig = CameraRig(PinholeCamera(120, 56), (33.0, -33.0, 0.0, 180.0), pitch_deg=10.0)
    R = rig.rotations()
    assert R.shape == (4, 3, 3)
    for r in R:
        assert np.allclose(r.T @ r, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    forward = R[:, :, 2]  # the optical axes in the body frame (x forward, y left, z up)
    assert forward[0, 1] > 0.5 and forward[1, 1] < -0.5  # +33 looks left, -33 right
    assert forward[2, 0] > 0.9 and forward[3, 0] < -0.9
    assert (forward[:, 2] < 0).all()  # positive pitch tilts down
    assert np.allclose(R[2, :, 0], [0, -1, 0]) and R[2, 2, 1] < 0  # image x right, y down


def test_world_to_camera_puts_the_camera_on_the_agent():
    rig = CameraRig(PinholeCamera(120, 56), (33.0, -33.0), height=1.35)
    R_wc, t_wc = rig.world_to_camera((3.0, -2.0, math.pi / 2))  # facing north
    for R, t in zip(R_wc, t_wc):
        assert np.allclose(-R.T @ t, [3.0, -2.0, 1.35])
    # a point to the agent's left (west) is in front of the left camera only
    west = np.array([-2.0, -1.0, 1.35])
    assert (R_wc[0] @ west + t_wc[0])[2] > 0 > (R_wc[1] @ west + t_wc[1])[2]


def test_rig_for_env_reads_the_options_and_the_profile():
    env = hevbook.make_env("push_block", camera_yaws=(45.0, -45.0), camera_hfov=70.0)
    rig = CameraRig.for_env(env)
    assert rig.yaws_deg == (45.0, -45.0) and rig.camera.hfov_deg == 70.0
    assert rig.camera.image_size == hevbook.get_profile().image_size
    assert CameraRig.for_env(hevbook.make_env("planar_construction"), (480, 224)).n_cameras == 1


@pytest.mark.parametrize("args, word", [((0, 56, 66.0), "width"), ((120, 5.5, 66.0), "height"),
                                        ((120, 56, 180.0), "hfov_deg"),
                                        ((120, 56, "wide"), "hfov_deg")])
def test_bad_camera_arguments_name_the_value(args, word):
    with pytest.raises(ValueError, match=word) as err:
        PinholeCamera(*args)
    assert repr(args[[0, 1, 2][["width", "height", "hfov_deg"].index(word)]]) in str(err.value)


def test_bad_rig_arguments_name_the_value():
    cam = PinholeCamera(120, 56)
    with pytest.raises(ValueError, match=r"yaws_deg.*\(\)"):
        CameraRig(cam, ())
    with pytest.raises(ValueError, match="200"):
        CameraRig(cam, (200.0,))
    with pytest.raises(ValueError, match="height.*-1"):
        CameraRig(cam, (0.0,), height=-1)
    with pytest.raises(ValueError, match="pitch_deg.*95"):
        CameraRig(cam, (0.0,), pitch_deg=95)


def test_debug_camera_frames_the_arena():
    env = hevbook.make_env("planar_construction")
    env.reset(seed=0)
    cam, R, t = debug_camera(env)
    corners = np.array([(x, y, 0.0) for x in (-35, 35) for y in (-20, 20)])
    uv = cam.project(corners @ R.T + t)
    assert (uv >= 0).all() and (uv[:, 0] < 640).all() and (uv[:, 1] < 360).all()
    with pytest.raises(ValueError, match="elevation_deg.*90"):
        debug_camera(env, elevation_deg=90)


def test_views_montage_tiles_a_samples_cameras_in_rows():
    import torch

    from hevbook.render import views_montage

    images = torch.rand(6, 3, 4, 5)
    tiled = views_montage(images)
    assert tiled.shape == (12, 10, 3)
    assert np.allclose(tiled[4:8, 5:10], images[3].permute(1, 2, 0).numpy())  # agent 1, right
    odd = views_montage(np.full((5, 4, 5, 3), 7, np.uint8), per_row=2)
    assert odd.shape == (12, 10, 3) and odd.dtype == np.uint8 and (odd[8:, 5:] == 0).all()
    with pytest.raises(ValueError, match="per_row must be a positive integer, got 0"):
        views_montage(images, per_row=0)
    with pytest.raises(ValueError, match=r"images must be \(cameras, 3, H, W\)"):
        views_montage(np.zeros((6, 4, 5)))
