"""Perception datasets: record, read back, resume, refuse to overwrite, fail loudly on damage."""

import json
import os

import numpy as np
import pytest
import torch

import hevbook
from hevbook.cli import main
from hevbook.data import (DatasetError, SCHEMA_VERSION, ShardGroupedSampler, open_dataset,
                          record_dataset, split_by_episode)
from hevbook.data.format import TARGET_FRAMES, write_shard
from hevbook.envs.heuristics import heuristic_policy
from hevbook.render.camera import CameraRig
from hevbook.render.raster import SceneRenderer

SIZE = (32, 16)  # (width, height): small images keep the tests fast


def _record(out, env="push_block", episodes=3, max_steps=6, **kw):
    kw.setdefault("samples_per_shard", 8)
    return record_dataset(env, episodes, str(out), image_size=SIZE,
                          env_options={"max_steps": max_steps}, progress=False, **kw)


def _arrays(directory):
    manifest = json.loads((directory / "manifest.json").read_text())
    parts = []
    for shard in manifest["shards"]:
        with np.load(directory / shard["file"]) as z:
            parts.append({k: z[k] for k in z.files if k not in ("env", "schema_version")})
    return manifest, {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_round_trip_shapes_dtypes_and_targets(tmp_path):
    manifest = _record(tmp_path / "d", episodes=3, max_steps=6, seed=5)
    assert manifest["complete"] and manifest["episodes_recorded"] == 3
    assert manifest["samples"] == 18 and len(manifest["shards"]) == 2  # 12 + 6 samples
    assert manifest["schema_version"] == SCHEMA_VERSION and manifest["n_cameras"] == 6
    assert manifest["classes"] == ["agent", "goal", "block"]
    data = open_dataset(tmp_path / "d")
    assert len(data) == 18
    item = data[7]
    w, h = SIZE
    assert item["images"].shape == (6, 3, h, w) and item["images"].dtype == torch.float32
    assert 0.0 <= float(item["images"].min()) and float(item["images"].max()) <= 1.0
    assert item["intrinsics"].shape == (6, 3, 3) and item["rotations"].shape == (6, 3, 3)
    assert item["camera_valid"].dtype == torch.bool and bool(item["camera_valid"].all())
    assert item["target"].shape == (3, 64, 64) and item["target"].dtype == torch.float32
    assert (item["episode"], item["step"], item["seed"]) == (1, 1, 6)
    assert "agent_poses" not in item  # never a model input unless asked for
    np.testing.assert_allclose(item["intrinsics"][3].numpy(), manifest["camera_K"], rtol=1e-6)
    np.testing.assert_allclose(item["rotations"][3].numpy(), manifest["camera_rotations"][1],
                               atol=1e-6)
    # replay episode 1 to step 1 and recompute the ground truth and the images
    env = hevbook.make_env("push_block", max_steps=6)
    obs, _ = env.reset(seed=6)
    team = heuristic_policy("push_block")
    obs, *_ = env.step(team(env, obs))
    views = SceneRenderer(env, CameraRig.for_env(env, image_size=SIZE)).render_agent(2)
    np.testing.assert_array_equal((item["images"][4:6] * 255).round().to(torch.uint8).numpy(),
                                  views.transpose(0, 3, 1, 2))
    for frame in TARGET_FRAMES:
        got = open_dataset(tmp_path / "d", target=frame)[7]
        np.testing.assert_array_equal(got["target"].numpy(), env.ground_truth(frame, 0))
    poses = open_dataset(tmp_path / "d", include_poses=True)[7]["agent_poses"]
    np.testing.assert_allclose(poses.numpy(), env.agent_poses(), atol=1e-5)
    batch = next(iter(torch.utils.data.DataLoader(data, batch_size=4)))
    assert batch["images"].shape == (4, 6, 3, h, w) and batch["target"].shape == (4, 3, 64, 64)


def test_resume_after_an_interruption_equals_an_uninterrupted_recording(tmp_path):
    straight = _record(tmp_path / "a", episodes=5, policy="random", seed=3)

    class Interrupt(Exception):
        pass

    made = []

    def failing(env, rig):  # the run dies in the middle of episode 3
        made.append(1)
        if len(made) < 4:
            return SceneRenderer(env, rig)

        class Dying:
            def render_agent(self, i):
                raise Interrupt()
        return Dying()

    with pytest.raises(Interrupt):
        record_dataset("push_block", 5, str(tmp_path / "b"), policy="random", seed=3,
                       image_size=SIZE, env_options={"max_steps": 6}, progress=False,
                       samples_per_shard=8, renderer_factory=failing)
    partial = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert partial["episodes_recorded"] == 2 and not partial["complete"]
    (tmp_path / "b" / ".tmp-shard-00001.npz.999").write_bytes(b"half a shard")
    resumed = _record(tmp_path / "b", episodes=5, policy="random", seed=3, resume=True)
    assert not (tmp_path / "b" / ".tmp-shard-00001.npz.999").exists()
    assert resumed["shards"] == straight["shards"]  # same files, sizes and checksums
    _, a = _arrays(tmp_path / "a")
    _, b = _arrays(tmp_path / "b")
    for key in a:
        assert a[key].tobytes() == b[key].tobytes(), key

    # a shard written but not yet listed (the crash came between the two renames) is redone
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    last = manifest["shards"].pop()
    manifest["episodes_recorded"] -= len(last["episodes"])
    manifest["samples"] -= last["samples"]
    (tmp_path / "b" / "manifest.json").write_text(json.dumps(manifest))
    again = _record(tmp_path / "b", episodes=5, policy="random", seed=3, resume=True)
    assert again["shards"] == straight["shards"]


def test_refuses_to_overwrite_and_checks_resumed_settings(tmp_path):
    _record(tmp_path / "d", episodes=2)
    with pytest.raises(DatasetError, match="not empty.*--resume"):
        _record(tmp_path / "d", episodes=2)
    with pytest.raises(DatasetError, match="seed 0"):
        _record(tmp_path / "d", episodes=2, seed=1, resume=True)
    with pytest.raises(DatasetError, match="more than"):
        _record(tmp_path / "d", episodes=1, resume=True)
    before = (tmp_path / "d" / "shard-00000.npz").read_bytes()
    assert _record(tmp_path / "d", episodes=2, resume=True)["complete"]  # nothing to do
    assert (tmp_path / "d" / "shard-00000.npz").read_bytes() == before
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="no manifest.json"):
        _record(tmp_path / "other", episodes=1, resume=True)


def _damage_checksum(d):
    path = d / "shard-00000.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _damage_truncate(d):
    path = d / "shard-00000.npz"
    path.write_bytes(path.read_bytes()[:-100])


def _damage_missing(d):
    os.remove(d / "shard-00000.npz")


def _damage_manifest_version(d):
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["schema_version"] = SCHEMA_VERSION + 1
    (d / "manifest.json").write_text(json.dumps(manifest))


def _rewrite_shard(d, change):
    """Rewrite shard 0 through ``change(arrays)`` and list its new checksum: damage that only
    the content checks can find."""
    path = d / "shard-00000.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    written = write_shard(str(path), arrays)
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["shards"][0].update(written)
    (d / "manifest.json").write_text(json.dumps(manifest))


def _damage_shard_version(d):
    _rewrite_shard(d, lambda a: a.update(schema_version=np.array(SCHEMA_VERSION + 1)))


def _damage_sample_count(d):
    _rewrite_shard(d, lambda a: a.update(images=a["images"][:-1]))


def _damage_shape(d):
    _rewrite_shard(d, lambda a: a.update(target_world=a["target_world"][:, :, :32]))


@pytest.mark.parametrize("damage, on_open, message", [
    (_damage_checksum, False, "sha256 checksum"),
    (_damage_truncate, True, "truncated"),
    (_damage_missing, True, "missing"),
    (_damage_manifest_version, True, "schema version"),
    (_damage_shard_version, False, "schema version"),
    (_damage_sample_count, False, "member images"),
    (_damage_shape, False, "member target_world"),
])
def test_damaged_datasets_fail_with_the_file_and_the_fault(tmp_path, damage, on_open, message):
    d = tmp_path / "d"
    _record(d, episodes=2, max_steps=3)
    damage(d)
    name = "manifest.json" if damage is _damage_manifest_version else "shard-00000.npz"
    with pytest.raises(DatasetError, match=message) as err:
        if on_open:
            open_dataset(d)
        else:
            data = open_dataset(d)
            data[0]
    assert name in str(err.value)


def test_dungeon_escape_removed_agents_have_invalid_black_cameras(tmp_path):
    # seed 2: the heuristic's agent 0 meets the dragon at step 6 and the others play on
    _record(tmp_path / "d", env="dungeon_escape", episodes=1, max_steps=12, seed=2)
    data = open_dataset(tmp_path / "d", target="ego")
    valid = np.stack([data[i]["camera_valid"].numpy() for i in range(len(data))])
    assert valid[0].all() and not valid[-1, :2].any() and valid[-1, 2:].all(), valid
    gone = next(i for i in range(len(data)) if not valid[i, 0])
    item = data[gone]
    assert float(item["images"][:2].abs().sum()) == 0.0 and float(item["images"][2:].sum()) > 0
    assert item["reference_agent"] == 1  # the lowest-index live agent
    assert data[0]["reference_agent"] == 0


def test_bad_arguments_are_refused(tmp_path):
    _record(tmp_path / "d", episodes=2, max_steps=3)
    with pytest.raises(ValueError, match="unknown target frame 'bev'"):
        open_dataset(tmp_path / "d", target="bev")
    with pytest.raises(DatasetError, match="not a perception dataset"):
        open_dataset(tmp_path / "nothing")
    bad = [dict(env_name="push_blocks"), dict(episodes=0), dict(policy="smart"),
           dict(seed=-1), dict(samples_per_shard=0), dict(image_size=(32,)),
           dict(frame="bev"), dict(env_options={"max_step": 3})]
    for change in bad:
        kw = dict(env_name="push_block", episodes=1, out=str(tmp_path / "new"),
                  progress=False, image_size=SIZE)
        kw.update(change)
        with pytest.raises(ValueError):
            record_dataset(**kw)
    assert not (tmp_path / "new").exists()


def test_split_by_episode_holds_out_whole_episodes(tmp_path):
    _record(tmp_path / "d", episodes=5, max_steps=3)
    data = open_dataset(tmp_path / "d")
    train, val = split_by_episode(data, 0.4)
    assert sorted(train + val) == list(range(len(data))) and not set(train) & set(val)
    train_eps = set(data.episode_of_sample[train].tolist())
    val_eps = set(data.episode_of_sample[val].tolist())
    assert len(val_eps) == 2 and not train_eps & val_eps
    with pytest.raises(ValueError, match="fraction"):
        split_by_episode(data, 1.0)
    order = list(ShardGroupedSampler(data, indices=train, seed=1))
    assert sorted(order) == train


def test_collect_command_records_and_resumes(tmp_path, capsys):
    out = tmp_path / "d"
    args = ["collect", "--env", "push_block", "--episodes", "2", "--out", str(out),
            "--max-steps", "3", "--samples-per-shard", "3", "--no-progress"]
    assert main(args) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "6 samples" in line and "2 shards" in line and str(out) in line
    assert main(args) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(args + ["--resume"]) == 0
    assert main(["collect", "--env", "push_block", "--episodes", "0", "--out",
                 str(tmp_path / "e")]) == 2
    assert "episodes" in capsys.readouterr().err
