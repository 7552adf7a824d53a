"""Closing the loop: observations from a predicted map, and teams that act on them."""

import numpy as np
import pytest
import torch

import hevbook
from hevbook.envs.heuristics import constant_policy
from hevbook.envs.rollout import RandomPolicy
from hevbook.marl.evaluate import evaluate_policy_factory
from hevbook.perception import HEVCVT, HEVCVTConfig
from hevbook.perception.closed_loop import (ClosedLoopTeam, PredictedMapObserver,
                                            evaluate_closed_loop, pool_to_grid)


def _classes(env):
    return [c.name for c in env.GT_CHANNELS]


def test_pooling_marks_a_cell_when_any_of_its_map_cells_is_occupied():
    occupancy = np.zeros((1, 4, 4), dtype=np.uint8)
    occupancy[0, 0, 1] = 1
    occupancy[0, 3, 3] = 1
    assert pool_to_grid(occupancy, (2, 2)).tolist() == [[[1.0, 0.0], [0.0, 1.0]]]
    with pytest.raises(ValueError, match="a 4 x 4 map does not pool to a 3 x 3 grid"):
        pool_to_grid(occupancy, (3, 3))


@pytest.mark.parametrize("name, preset", [("push_block", "tiny"), ("dungeon_escape", None),
                                          ("planar_construction", "small")])
def test_the_ground_truth_map_rebuilds_the_simulators_grid(name, preset):
    env = hevbook.make_env(name, preset=preset)
    observer = PredictedMapObserver(env, _classes(env))
    obs, _ = env.reset(seed=5)
    policy = RandomPolicy(0)
    for _ in range(25):
        if not env.agents:
            break
        rebuilt = observer.observations(env.ground_truth("world").astype(np.uint8), obs)
        for agent in obs:
            np.testing.assert_array_equal(rebuilt[agent], obs[agent])
        blind = observer.observations(None, obs)
        for agent in obs:
            for k, channel in enumerate(observer.channels):
                if channel in observer.predicted_channels:
                    assert not blind[agent][k].any()
                else:
                    np.testing.assert_array_equal(blind[agent][k], obs[agent][k])
        obs, *_ = env.step(policy(env, obs))
    assert "allies" in observer.predicted_channels and "self" not in observer.predicted_channels


def test_the_observer_refuses_ego_frames_and_other_classes():
    with pytest.raises(ValueError, match="must be in the world frame, got frame 'ego'"):
        PredictedMapObserver(hevbook.make_env("push_block", frame="ego"),
                             ["agent", "goal", "block"])
    with pytest.raises(ValueError, match=r"the model predicts \['agent'\]; push_block's ground "
                                         r"truth is \['agent', 'goal', 'block'\]"):
        PredictedMapObserver(hevbook.make_env("push_block"), ["agent"])


def _small_model(env, cameras):
    torch.manual_seed(0)
    return HEVCVT(HEVCVTConfig(classes=len(env.GT_CHANNELS), n_cameras=cameras, cnn_width=8,
                               dim=32, heads=2, head_dim=16, camera_hidden=16,
                               decoder_channels=(16, 16, 8)))


def test_a_team_on_the_predicted_map_plays_and_its_maps_are_scored():
    env = hevbook.make_env("push_block", preset="tiny")
    model = _small_model(env, cameras=4)
    team = constant_policy("push_block")
    loop = ClosedLoopTeam(team, model, env, _classes(env), (48, 24))
    obs, _ = env.reset(seed=1)
    actions = loop(env, obs)
    assert set(actions) == set(env.agents)
    assert loop.last_map.shape == (3, 64, 64) and loop.last_map.dtype == np.uint8
    out = evaluate_closed_loop(env, lambda s: team, model, _classes(env), (48, 24), episodes=2,
                               seed=7)
    assert set(out) == {"ground_truth", "predicted", "blind"}
    truth = evaluate_policy_factory(env, lambda s: team, 2, 7)
    assert out["ground_truth"]["episodes"] == truth["episodes"]  # the same episodes
    assert 0.0 <= out["predicted"]["map_iou"]["iou@0.4"] <= 1.0
    assert {"iou@0.4/agent", "iou@0.4/goal", "iou@0.4/block"} <= set(out["predicted"]["map_iou"])
    with pytest.raises(ValueError, match=r"unknown variants \['oracle'\]"):
        evaluate_closed_loop(env, lambda s: team, model, _classes(env), (48, 24), 1, 7,
                             variants=("oracle",))
    with pytest.raises(ValueError, match="unknown variant 'x'; allowed: 'predicted', 'blind'"):
        ClosedLoopTeam(team, model, env, _classes(env), (48, 24), variant="x")


def _grounded_model(env, cameras, grounding="estimated", **extra):
    torch.manual_seed(0)
    return HEVCVT(HEVCVTConfig(classes=len(env.GT_CHANNELS), n_cameras=cameras, cnn_width=8,
                               dim=32, heads=2, head_dim=16, camera_hidden=16,
                               decoder_channels=(16, 16, 8), grounding=grounding,
                               geometry=("bearing", "range"), **extra))


def test_a_grounded_model_drives_the_loop_from_the_camera_images_alone(monkeypatch):
    env = hevbook.make_env("push_block", preset="tiny")
    model = _grounded_model(env, cameras=4)
    calls = []
    predict = model.predict

    def spy(images, intrinsics, rotations, camera_valid=None, true_poses=None):
        calls.append(true_poses)
        return predict(images, intrinsics, rotations, camera_valid, true_poses)

    monkeypatch.setattr(model, "predict", spy)
    team = constant_policy("push_block")
    loop = ClosedLoopTeam(team, model, env, _classes(env), (48, 24))
    obs, _ = env.reset(seed=1)
    model.eval()
    first = loop.predict_map()
    assert calls == [None]  # no pose reached the model
    # the simulator's poses change, the camera images stay: the map stays (the model reads
    # its agents' poses from the images only)
    images = loop.camera_images()
    monkeypatch.setattr(loop, "camera_images", lambda: images)
    before = env.agent_poses().copy()
    for _ in range(3):
        obs, *_ = env.step(team(env, obs))
    assert np.abs(env.agent_poses() - before).max() > 0.05  # the agents moved
    np.testing.assert_array_equal(loop.predict_map(), first)
    assert calls == [None, None]
    monkeypatch.undo()
    out = evaluate_closed_loop(env, lambda s: team, model, _classes(env), (48, 24), episodes=1,
                               seed=7)
    assert set(out) == {"ground_truth", "predicted", "blind"}
    assert 0.0 <= out["predicted"]["map_iou"]["iou@0.4"] <= 1.0


def test_the_loop_refuses_the_true_pose_ceiling_and_other_frames_maps():
    env = hevbook.make_env("push_block", preset="tiny")
    team = constant_policy("push_block")
    ceiling = _grounded_model(env, cameras=4, grounding="true")
    with pytest.raises(ValueError, match="a model with grounding='true' reads the simulator's "
                                         "recorded poses.*allowed: grounding 'none' or "
                                         "'estimated'"):
        ClosedLoopTeam(team, ceiling, env, _classes(env), (48, 24))
    played = []
    with pytest.raises(ValueError, match="grounding='true'"):  # before any episode is played
        evaluate_closed_loop(env, lambda s: played.append(s) or team, ceiling, _classes(env),
                             (48, 24), 1, 7)
    assert played == []
    ego = _grounded_model(env, cameras=4, map_frame="ego")
    with pytest.raises(ValueError, match="predicts 'ego' maps; the closed loop's team acts on "
                                         "world-frame maps"):
        ClosedLoopTeam(team, ego, env, _classes(env), (48, 24))
