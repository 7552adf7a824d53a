"""Visibility masks, short episodes, whole-dataset shuffling, the east-west flip, and reading
datasets of schema version 1 (the grounded grid's data building blocks)."""

import json

import numpy as np
import pytest
import torch

import hevbook
from hevbook.data import (DatasetError, DatasetShuffleSampler, SCHEMA_VERSION, flip_east_west,
                          mirror_camera_order, open_dataset, record_dataset, visible_cells)
from hevbook.data.format import TARGET_FRAMES, write_shard
from hevbook.render.camera import CameraRig, PinholeCamera

SIZE = (32, 16)  # (width, height): small images keep the tests fast
TINY = dict(cnn_width=8, dim=32, heads=2, head_dim=16, camera_hidden=16,
            decoder_channels=(16, 16, 8))


def _record(out, episodes=3, max_steps=6, env="push_block", **kw):
    kw.setdefault("samples_per_shard", 8)
    options = {"max_steps": max_steps, **kw.pop("env_options", {})}
    return record_dataset(env, episodes, str(out), image_size=SIZE, env_options=options,
                          progress=False, **kw)


# -- visibility ----------------------------------------------------------------------------------

def _grid(half=12.0, cell=1.0):
    xs = np.arange(-half + cell / 2, half, cell)
    X, Y = np.meshgrid(xs, xs[::-1])  # row 0 is the north edge, as the world map's
    return np.stack([X, Y], axis=-1)


def _cell(centers, x, y):
    d = np.hypot(centers[..., 0] - x, centers[..., 1] - y)
    return np.unravel_index(np.argmin(d), d.shape)


def test_a_camera_looking_east_sees_east_and_not_west():
    rig = CameraRig(PinholeCamera(120, 56, 66.0), [0.0], height=1.35)
    centers = _grid()
    seen = visible_cells(centers, [[0.0, 0.0, 0.0]], [True], rig)  # at the origin, facing east
    assert seen[_cell(centers, 8.5, 0.5)] and seen[_cell(centers, 11.5, 0.5)]
    assert not seen[_cell(centers, -8.5, 0.5)]          # behind it
    assert not seen[_cell(centers, 2.5, 0.5)]           # nearer than the image's bottom row (4.5 m)
    assert not seen[_cell(centers, 6.5, 6.5)]           # 45 degrees left: outside the half fov
    assert not seen[:, centers[0, :, 0] < 0].any()      # nothing west of the camera
    # the near edge is where the bottom image row meets the floor: 1.35 f / (H/2 - 0.5 ... + 0.5)
    f = rig.camera.fy
    near = 1.35 * f / (rig.camera.height - 0.5 - rig.camera.cy)
    assert seen[_cell(centers, near + 0.6, 0.5)] and not seen[_cell(centers, near - 0.6, 0.5)]
    # facing west it sees the same cells turned half round; a removed agent sees nothing
    west = visible_cells(centers, [[0.0, 0.0, np.pi]], [True], rig)
    np.testing.assert_array_equal(west, seen[::-1, ::-1])
    assert not visible_cells(centers, [[0.0, 0.0, 0.0]], [False], rig).any()
    short = visible_cells(centers, [[0.0, 0.0, 0.0]], [True], rig, max_range=9.0)
    assert short[_cell(centers, 8.5, 0.5)] and not short[_cell(centers, 11.5, 0.5)]
    with pytest.raises(ValueError, match="max_range"):
        visible_cells(centers, [[0.0, 0.0, 0.0]], [True], rig, max_range=-1.0)
    with pytest.raises(ValueError, match="cell_centers"):
        visible_cells(centers[..., 0], [[0.0, 0.0, 0.0]], [True], rig)


def test_objects_hide_the_floor_behind_them_but_not_themselves():
    from hevbook.sensors.grid import Footprints
    rig = CameraRig(PinholeCamera(120, 56, 66.0), [0.0], height=1.35)
    centers = _grid()
    pose = [[0.0, 0.0, 0.0]]
    open_view = visible_cells(centers, pose, [True], rig)
    # a 0.75-high block on [7, 8] x [0, 1]; the camera's own agent, a disc round it, hides nothing
    scene = Footprints.build(("block", "agent", "goal"),
                             boxes=[("block", (7.5, 0.5), (1.0, 1.0), 0.0),
                                    ("goal", (10.5, 0.5), (1.0, 1.0), 0.0)],
                             discs=[("agent", (0.0, 0.0), 0.6, 0)])
    heights = {"block": 0.75, "agent": 1.0, "goal": 0.0}
    seen = visible_cells(centers, pose, [True], rig, occluders=scene, heights=heights)
    assert open_view[_cell(centers, 10.5, 0.5)] and not seen[_cell(centers, 10.5, 0.5)]
    assert seen[_cell(centers, 7.5, 0.5)]                  # the block's own cell: it is seen
    assert seen[_cell(centers, 5.5, 0.5)]                  # in front of it
    assert seen[_cell(centers, 10.5, -3.5)]                # beside its shadow
    assert not (seen & ~open_view).any()                   # occlusion only removes cells
    # a 0.75 block hides the floor up to where the ray clears its near top edge: 1.35 * 7 / 0.6
    shadow_end = 1.35 * 7.0 / (1.35 - 0.75)
    assert shadow_end > 11.5 and not seen[_cell(centers, 11.5, 0.5)]
    # another agent's disc, 1 m high, hides what is behind it; a flat goal hides nothing
    other = Footprints.build(("agent",), discs=[("agent", (6.0, -2.0), 0.5, 1)])
    both = visible_cells(centers, [[0.0, 0.0, 0.0], [6.0, -2.0, np.pi]], [True, False], rig,
                         occluders=other, heights={"agent": 1.0})
    assert not both[_cell(centers, 10.5, -3.5)] and open_view[_cell(centers, 10.5, -3.5)]
    with pytest.raises(ValueError, match="heights"):
        visible_cells(centers, pose, [True], rig, occluders=scene)


def test_recorded_visibility_matches_the_frustums_of_the_true_poses(tmp_path):
    manifest = _record(tmp_path / "d", episodes=2, max_steps=4, seed=3, visibility=True)
    assert manifest["schema_version"] == SCHEMA_VERSION == 2
    assert manifest["visibility"] == {"max_range": None, "occlusion": False}
    env = hevbook.make_env("push_block", max_steps=4)
    rig = CameraRig.for_env(env, image_size=SIZE)
    for frame in TARGET_FRAMES:
        data = open_dataset(tmp_path / "d", target=frame, include_poses=True)
        assert data.has_visibility
        sensor = env.ground_truth_sensor(frame)
        for i in (0, 5):
            item = data[i]
            assert item["visible"].shape == item["target"].shape[1:]
            assert item["visible"].dtype == torch.bool
            poses = item["agent_poses"].double().numpy()
            centers = sensor.cell_centers(sensor.poses(poses[item["reference_agent"]])[0])
            want = visible_cells(centers, poses, item["camera_valid"].numpy()[::2], rig)
            # poses are stored in float64 and read back as float32: a cell on a frustum's edge
            # may flip
            assert (item["visible"].numpy() != want).mean() < 0.002
            if frame == "world" and i == 0:  # at the reset the team sees half the arena
                assert 0.3 < float(item["visible"].float().mean()) < 0.7


def _as_version_1(directory):
    """Rewrite a recording without visibility as the version-1 code wrote it: shards with
    schema_version 1, a manifest without the version-2 fields."""
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["visibility"] is None
    for shard in manifest["shards"]:
        path = directory / shard["file"]
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["schema_version"] = np.array(1, dtype=np.int64)
        shard.update(write_shard(str(path), arrays))
    manifest["schema_version"] = 1
    del manifest["visibility"], manifest["episode_steps"]
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")


def test_version_1_datasets_still_load_without_masks_and_resume_as_version_1(tmp_path):
    d = tmp_path / "old"
    _record(d, episodes=2, max_steps=4, seed=1)
    _as_version_1(d)
    data = open_dataset(d)
    data.check()
    assert data.manifest["schema_version"] == 1 and not data.has_visibility
    assert "visible" not in data[0] and data[0]["target"].shape == (3, 64, 64)
    from hevbook.perception.train import collate
    assert "visible" not in collate([data[0], data[1]])
    # a resumed version-1 recording goes on in version 1; it cannot add masks
    _record(d, episodes=3, max_steps=4, seed=1, resume=True)
    data = open_dataset(d)
    data.check()
    assert data.manifest["schema_version"] == 1 and len(data.manifest["shards"]) >= 2
    with pytest.raises(DatasetError, match="visibility"):
        _record(d, episodes=4, max_steps=4, seed=1, resume=True, visibility=True)
    # a version the reader does not know is refused, naming the versions it reads
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["schema_version"] = 3
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match=r"reads versions \[1, 2\]"):
        open_dataset(d)


# -- short episodes --------------------------------------------------------------------------------

def test_short_episodes_cap_the_recording_not_the_env(tmp_path):
    manifest = record_dataset("push_block", 4, str(tmp_path / "d"), seed=11, image_size=SIZE,
                              episode_steps=3, env_options={"rotate_arena": False},
                              progress=False)
    assert manifest["episode_steps"] == 3 and manifest["samples"] == 12
    assert manifest["env_options"]["max_steps"] == hevbook.make_env("push_block").options[
        "max_steps"]  # the env's limit (and its time penalty) untouched
    data = open_dataset(tmp_path / "d", include_poses=True)
    assert [data[i]["step"] for i in range(6)] == [0, 1, 2, 0, 1, 2]
    # every episode is a fresh layout: the block maps of the episodes' first steps differ
    firsts = [data[i]["target"][2] for i in range(0, 12, 3)]
    assert all(not torch.equal(firsts[a], firsts[b]) for a in range(4) for b in range(a))
    with pytest.raises(DatasetError, match="episode_steps"):
        record_dataset("push_block", 5, str(tmp_path / "d"), seed=11, image_size=SIZE,
                       episode_steps=4, env_options={"rotate_arena": False}, progress=False,
                       resume=True)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="episode_steps"):
            record_dataset("push_block", 1, str(tmp_path / f"bad{bad}"), episode_steps=bad,
                           image_size=SIZE, progress=False)
    with pytest.raises(ValueError, match="visibility_range"):
        record_dataset("push_block", 1, str(tmp_path / "bad_range"), visibility_range=5.0,
                       image_size=SIZE, progress=False)


def test_dungeon_escape_records_with_the_arena_fixed(tmp_path):
    manifest = record_dataset("dungeon_escape", 2, str(tmp_path / "d"), seed=4, image_size=SIZE,
                              episode_steps=2, env_options={"rotate_arena": False},
                              visibility=True, progress=False)
    assert manifest["env_options"]["rotate_arena"] is False and manifest["samples"] == 4
    env = hevbook.make_env("dungeon_escape", rotate_arena=False)
    for seed in (4, 5):
        env.reset(seed=seed)
        assert env.quarter_turns == 0
    assert open_dataset(tmp_path / "d").has_visibility
    occluded = record_dataset("dungeon_escape", 1, str(tmp_path / "o"), seed=4, image_size=SIZE,
                              episode_steps=2, env_options={"rotate_arena": False},
                              visibility=True, visibility_occlusion=True, progress=False)
    assert occluded["visibility"] == {"max_range": None, "occlusion": True}
    a, b = open_dataset(tmp_path / "d")[0]["visible"], open_dataset(tmp_path / "o")[0]["visible"]
    assert (b <= a).all() and b.sum() < a.sum()  # the dungeon's walls hide some of the floor


# -- shuffling across the whole dataset --------------------------------------------------------

def test_dataset_shuffle_sampler_mixes_every_shard(tmp_path):
    _record(tmp_path / "d", episodes=6, max_steps=4, seed=0, samples_per_shard=4)
    data = open_dataset(tmp_path / "d", cache_shards=None)
    assert data.cache_shards == len(data.manifest["shards"]) == 6
    sampler = DatasetShuffleSampler(data, seed=3)
    first = list(sampler)
    assert sorted(first) == list(range(len(data))) and first == list(sampler)
    sampler.set_epoch(1)
    assert list(sampler) != first
    # the first quarter of an epoch already draws from more shards than two
    assert len(set(data.shard_of_sample[first[:6]].tolist())) > 2
    subset = DatasetShuffleSampler(data, indices=[0, 5, 9], seed=0)
    assert sorted(subset) == [0, 5, 9] and len(subset) == 3
    with pytest.raises(ValueError, match="cache_shards=None"):
        DatasetShuffleSampler(open_dataset(tmp_path / "d", cache_shards=2))
    with pytest.raises(ValueError, match="cache_shards"):
        open_dataset(tmp_path / "d", cache_shards=0)


# -- the east-west flip ------------------------------------------------------------------------

def test_mirror_camera_order_swaps_left_and_right_on_each_agent():
    assert mirror_camera_order([33.0, -33.0], 3) == [1, 0, 3, 2, 5, 4]
    assert mirror_camera_order([0.0, 90.0, 180.0, -90.0], 1) == [0, 3, 2, 1]
    with pytest.raises(ValueError, match="not mirror-symmetric"):
        mirror_camera_order([33.0, -20.0], 2)
    with pytest.raises(ValueError, match="n_agents"):
        mirror_camera_order([33.0, -33.0], 0)


@pytest.fixture(scope="module")
def visible_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("flip") / "d"
    record_dataset("push_block", 2, str(out), seed=8, image_size=SIZE, episode_steps=3,
                   env_options={"rotate_arena": False}, visibility=True, progress=False)
    return open_dataset(out, include_poses=True)


def test_flipping_twice_is_the_identity(visible_dataset):
    item = visible_dataset[4]
    twice = flip_east_west(flip_east_west(item, visible_dataset.manifest),
                           visible_dataset.manifest)
    for key, value in item.items():
        if isinstance(value, torch.Tensor):
            assert torch.allclose(twice[key].float(), value.float(), atol=1e-5), key
        else:
            assert twice[key] == value
    once = flip_east_west(item, visible_dataset.manifest)
    assert not torch.equal(once["images"], item["images"])
    assert torch.equal(once["target"], item["target"].flip(-1))
    assert torch.equal(once["visible"], item["visible"].flip(-1))
    assert torch.equal(once["images"][0], item["images"][1].flip(-1))  # agent 0: right <-> left


def _body_ray(K, R, u, v):
    d = R @ torch.linalg.solve(K, torch.tensor([u, v, 1.0], dtype=K.dtype))
    return d / d.norm()


def test_a_flipped_sample_sees_the_mirrored_rays(visible_dataset):
    """Pixel (u, v) of camera k and pixel (W - 1 - u, v) of its flipped slot are rays mirrored in
    the body frame (y -> -y), for every camera and pixel: the swap and the principal point are
    exact."""
    item = visible_dataset[0]
    flipped = flip_east_west(item, visible_dataset.manifest)
    w = item["images"].shape[-1]
    order = mirror_camera_order(visible_dataset.manifest["env_options"]["camera_yaws"],
                                visible_dataset.manifest["n_agents"])
    mirror = torch.diag(torch.tensor([1.0, -1.0, 1.0]))
    for slot, k in enumerate(order):
        for u, v in ((0.0, 0.0), (5.0, 9.0), (w - 1.0, 15.0)):
            a = mirror @ _body_ray(item["intrinsics"][k], item["rotations"][k], u, v)
            b = _body_ray(flipped["intrinsics"][slot], flipped["rotations"][slot], w - 1 - u, v)
            assert torch.allclose(a, b, atol=1e-6), (slot, k, u, v)
    # the true poses are mirrored about the world map's centre, x = 0
    p, q = item["agent_poses"], flipped["agent_poses"]
    assert torch.allclose(q[:, 0], -p[:, 0]) and torch.allclose(q[:, 1], p[:, 1])
    assert torch.allclose(torch.cos(q[:, 2]), -torch.cos(p[:, 2]), atol=1e-6)
    assert torch.allclose(torch.sin(q[:, 2]), torch.sin(p[:, 2]), atol=1e-6)
    # the flipped target is the world map of the mirrored poses: agents land where the mirrored
    # poses put them
    env = hevbook.make_env("push_block")
    sensor = env.ground_truth_sensor("world")
    pose = sensor.poses(np.zeros((1, 3)))[0]
    checked = 0
    for x, y in q[:, :2].double().numpy():
        row, col, inside = sensor.cell_of(np.array([x, y]), pose)
        if inside:
            assert flipped["target"][0, row, col] == 1
            checked += 1
    assert checked > 0, "no mirrored agent fell inside the map: the check above saw nothing"


def test_a_flipped_sample_trains(visible_dataset, tmp_path):
    from hevbook.perception import HEVCVTConfig, PerceptionTrainConfig, train_perception
    config = PerceptionTrainConfig(data=visible_dataset.path, out=str(tmp_path / "run"), steps=2,
                                   batch_size=2, val_fraction=0.5, flip_east_west=0.5,
                                   loss_cells="visible", sampler="shuffle", device="cpu",
                                   model=HEVCVTConfig(**TINY))
    result = train_perception(config, progress=False, log=lambda *_: None)
    assert result["complete"] and np.isfinite(result["history"]["loss"][-1][1])


def test_a_run_saved_before_the_new_options_still_resumes(visible_dataset, tmp_path):
    from hevbook.perception import HEVCVTConfig, PerceptionTrainConfig, train_perception
    config = PerceptionTrainConfig(data=visible_dataset.path, out=str(tmp_path / "run"), steps=2,
                                   batch_size=2, val_fraction=0.5, device="cpu",
                                   model=HEVCVTConfig(**TINY))
    train_perception(config, progress=False, stop_after=1, log=lambda *_: None)
    path = tmp_path / "run" / "config.json"
    saved = json.loads(path.read_text())
    for key in ("loss_cells", "sampler", "flip_east_west"):  # as a run of the older code saved it
        del saved["train"][key]
    path.write_text(json.dumps(saved))
    assert train_perception(config, resume=True, progress=False, log=lambda *_: None)["complete"]
    changed = PerceptionTrainConfig(**{**config.to_dict(), "loss_cells": "visible"})
    with pytest.raises(ValueError, match="loss_cells"):
        train_perception(changed, resume=True, progress=False, log=lambda *_: None)
    for bad, match in (({"loss_cells": "seen"}, "loss_cells"), ({"sampler": "random"}, "sampler"),
                       ({"flip_east_west": 1.0}, "flip_east_west")):
        with pytest.raises(ValueError, match=match):
            PerceptionTrainConfig(data="x", **bad)
