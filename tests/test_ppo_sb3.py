"""The stable-baselines3 baseline: the agent-per-slot VecEnv, checkpoints, resume and playing."""

import csv
import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from hevbook.envs.heuristics import heuristic_policy
from hevbook.envs.rollout import run_episode
from hevbook.marl.agent_vec_env import AgentVecEnv
from hevbook.marl.ppo_sb3 import (LOG_COLUMNS, GridFeaturesExtractor, SB3PPOConfig, SB3TeamPolicy,
                                  checkpoint_paths, load_checkpoint, measure_sb3_throughput,
                                  train_sb3_ppo)

#: a tiny Push Block: 2 agents, one size-1 block, short episodes.
TINY = dict(arena_size=12.0, goal_depth=3.0, n_agents=2, block_counts=(1, 0, 0), max_steps=50)


def tiny_config(**changes):
    values = dict(env="push_block", preset=None, env_options=TINY, n_envs=2, n_steps=16,
                  batch_size=32, n_epochs=2, hidden=32, layers=1, threads=1, seed=0)
    values.update(changes)
    return SB3PPOConfig(**values)


#: every test of this module runs with one torch thread (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_actions(venv, rng):
    if isinstance(venv.action_space, spaces.MultiDiscrete):
        return rng.integers(0, 3, size=(venv.num_envs, 2))
    return rng.integers(0, venv.action_space.n, size=venv.num_envs)


@pytest.mark.parametrize("frame, space", [("world", spaces.MultiDiscrete([3, 3])),
                                          ("ego", spaces.Discrete(7))])
def test_adapter_has_one_slot_per_agent_and_sb3_shapes(frame, space):
    venv = AgentVecEnv("push_block", n_envs=3, frame=frame, env_options=TINY, seed=1)
    assert venv.num_envs == 3 * 2 and venv.n_agents == 2
    assert venv.action_space == space
    assert venv.observation_space.shape == (5, 32, 32)
    assert venv.observation_space.dtype == np.float32
    obs = venv.reset()
    assert obs.shape == (6, 5, 32, 32) and obs.dtype == np.float32
    assert venv.observation_space.contains(obs[0])
    rng = np.random.default_rng(0)
    for _ in range(60):  # past max_steps: every copy ends and resets at least once
        obs, rewards, dones, infos = venv.step(random_actions(venv, rng))
        assert obs.shape == (6, 5, 32, 32) and obs.dtype == np.float32
        assert rewards.shape == (6,) and rewards.dtype == np.float32
        assert dones.shape == (6,) and dones.dtype == bool
        assert len(infos) == 6 and all(isinstance(i, dict) for i in infos)
        for i in np.flatnonzero(dones):
            assert infos[i]["terminal_observation"].shape == (5, 32, 32)
            assert "TimeLimit.truncated" in infos[i] and "is_success" in infos[i]
            assert set(infos[i]["episode"]) == {"r", "l"}
        assert ((obs >= 0) & (obs <= 1)).all()
    assert venv.episodes >= 3
    episodes = venv.pop_team_episodes()
    assert len(episodes) == venv.episodes and venv.pop_team_episodes() == []
    assert all(e["l"] <= 50 for e in episodes)
    # a truncated episode says so, for SB3's bootstrap
    truncated = [e for e in episodes if e["l"] == 50 and not e["success"]]
    assert truncated, episodes
    # SB3's VecEnv plumbing reaches the copy behind each slot
    assert venv.get_attr("frame") == [frame] * 6
    assert venv.env_method("observation_space", "agent_0", indices=[0])[0].shape == (5, 32, 32)
    assert venv.env_is_wrapped(object) == [False] * 6
    venv.close()


def test_removed_agent_gets_done_once_then_zeros_until_its_copy_resets():
    venv = AgentVecEnv("dungeon_escape", n_envs=1, seed=3)
    env, policy = venv.envs[0], heuristic_policy("dungeon_escape")
    obs = venv.reset()
    removed, padded_steps, ended = None, 0, False
    for _ in range(600):
        live = list(env.agents)
        actions = np.full((venv.num_envs, 2), 1, dtype=np.int64)  # padded slots: ignored
        for agent, action in policy(env, {a: obs[venv._slot[a]] for a in live}).items():
            actions[venv._slot[agent]] = action
        obs, rewards, dones, infos = venv.step(actions)
        if removed is None:
            gone = [k for k in range(venv.num_envs) if dones[k]]
            if gone and env.agents and env.num_steps > 0:  # a removal, the episode goes on
                removed = gone[0]
                assert len(gone) == 1
                agent = venv.possible_agents[removed]
                assert agent not in env.agents
                assert infos[removed]["TimeLimit.truncated"] is False
                assert infos[removed]["terminal_observation"].any()  # its real last view
                assert infos[removed]["episode"]["l"] == env.num_steps
                assert not obs[removed].any()
                assert not venv.live_mask()[removed]
            continue
        if dones.all():  # the copy's episode ended: the padded slot ends as terminal
            assert "episode" not in infos[removed]
            assert not infos[removed]["terminal_observation"].any()
            assert obs[removed].any() and venv.live_mask().all()  # a fresh episode
            ended = True
            break
        padded_steps += 1
        assert not dones[removed] and rewards[removed] == 0.0 and not obs[removed].any()
    assert removed is not None and ended and padded_steps > 0, (removed, ended, padded_steps)


def test_same_seed_gives_the_same_observations():
    def play(seed):
        venv = AgentVecEnv("push_block", n_envs=2, env_options=TINY, seed=seed)
        rng = np.random.default_rng(7)
        out = [venv.reset()]
        for _ in range(55):  # across an episode end and reset
            out.append(venv.step(random_actions(venv, rng))[0])
        return np.stack(out)

    a, b, c = play(5), play(5), play(6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], c[0])
    venv = AgentVecEnv("push_block", n_envs=2, env_options=TINY, seed=5)
    assert venv.episode_seed(0, 0) != venv.episode_seed(1, 0) != venv.episode_seed(0, 1)


def test_features_extractor_is_the_shared_grid_encoder():
    space = spaces.Box(0.0, 1.0, (5, 32, 32), np.float32)
    extractor = GridFeaturesExtractor(space, hidden=64)
    assert extractor.features_dim == 64
    assert extractor(torch.zeros(3, 5, 32, 32)).shape == (3, 64)
    assert SB3PPOConfig(preset=None).policy_kwargs()["net_arch"] == dict(pi=[256, 256],
                                                                         vf=[256, 256])
    assert SB3PPOConfig(preset=None).policy_kwargs()["normalize_images"] is False


def test_short_training_checkpoints_resumes_and_plays(tmp_path):
    config = tiny_config()
    run = tmp_path / "run"
    result = train_sb3_ppo(config, 2048, run, progress=False, log=None, checkpoint_every=512)
    assert result["agent_steps"] == 2048
    ckpts = checkpoint_paths(run)
    assert 1 <= len(ckpts) <= 3 and ckpts[-1].name == "step_000000002048.pt"
    state = torch.load(ckpts[-1], weights_only=True)
    assert state["agent_steps"] == 2048 and state["episodes"] == result["episodes"] > 0
    assert any(k.startswith("features_extractor.encoder") for k in state["policy"])
    assert json.loads((run / "config.json").read_text()) == config.to_dict()
    with open(run / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == LOG_COLUMNS and int(rows[-1]["agent_steps"]) == 2048
    assert int(rows[-1]["env_steps"]) == 1024 and float(rows[-1]["fps"]) > 0

    # the same command twice never overwrites a run; resume needs the same config
    with pytest.raises(FileExistsError, match="resume=True"):
        train_sb3_ppo(config, 2048, run, progress=False, log=None)
    with pytest.raises(ValueError, match="lr"):
        train_sb3_ppo(tiny_config(lr=1e-3), 4096, run, resume=True, progress=False, log=None)

    result = train_sb3_ppo(config, 3072, run, resume=True, progress=False, log=None)
    assert result["agent_steps"] == 3072 and result["episodes"] > state["episodes"]
    resumed = load_checkpoint(checkpoint_paths(run)[-1])
    assert resumed["agent_steps"] == 3072 and resumed["n_updates"] > state["n_updates"]
    with open(run / "log.csv", newline="") as f:
        steps = [int(r["agent_steps"]) for r in csv.DictReader(f)]
    assert steps == sorted(set(steps)) and steps[-1] == 3072

    team = SB3TeamPolicy(run)
    assert team.agent_steps == 3072 and team.config == config
    env = team.make_env()
    first = run_episode(env, team, seed=11)
    assert 1 <= first.length <= 50
    assert run_episode(env, team, seed=11).length == first.length  # deterministic
    sampled = SB3TeamPolicy(checkpoint_paths(run)[0], deterministic=False, seed=1)
    assert 1 <= run_episode(env, sampled, seed=11).length <= 50


def test_team_policy_in_an_ego_frame_and_throughput(tmp_path):
    config = tiny_config(frame="ego", n_envs=1)
    train_sb3_ppo(config, 64, tmp_path / "ego", progress=False, log=None)
    team = SB3TeamPolicy(tmp_path / "ego")
    env = team.make_env()
    obs, _ = env.reset(seed=0)
    actions = team(env, obs)
    assert set(actions) == set(env.agents)
    assert all(type(a) is int and 0 <= a < 7 for a in actions.values())
    figures = measure_sb3_throughput(config, 100)
    assert figures["agent_steps"] == 128  # whole rollouts of 1 x 2 slots x 16 steps
    assert figures["agent_steps_per_s"] > 0 and figures["threads"] == 1
    assert figures["num_envs"] == 2 and figures["n_envs"] == 1


@pytest.mark.parametrize("field, value, message", [
    ("env", "tetris", r"env='tetris' .*allowed: \['dungeon_escape'"),
    ("frame", "top", r"frame='top' .*allowed: \['world'"),
    ("n_envs", 0, r"n_envs=0 .*allowed: an integer >= 1"),
    ("batch_size", 1, r"batch_size=1 .*allowed: an integer >= 2"),
    ("n_steps", 2.5, r"n_steps=2.5 .*allowed: an integer >= 1"),
    ("lr", 0.0, r"lr=0.0 .*allowed: a number in \(0.0, 1.0\]"),
    ("gamma", 1.5, r"gamma=1.5 .*allowed: a number in \(0.0, 1.0\]"),
    ("ent_coef", -0.1, r"ent_coef=-0.1 .*allowed: a number in \[0.0, 1.0\]"),
    ("threads", 0, r"threads=0 .*allowed: an integer >= 1"),
    ("seed", -1, r"seed=-1 .*allowed: an integer >= 0"),
    ("lr_schedule", "cosine", r"lr_schedule='cosine' .*allowed: \['constant', 'linear'\]"),
    ("share_encoder", "yes", r"share_encoder='yes' .*allowed: True or False"),
    ("preset", "huge", r"preset 'huge' .*allowed: \["),
    ("env_options", {"colour": 1}, r"option 'colour' .*allowed: \['arena_size'"),
])
def test_bad_config_values_raise_naming_the_value(field, value, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**{field: value})


def test_bad_training_arguments_raise(tmp_path):
    with pytest.raises(ValueError, match="total_steps=0 .*integer >= 1"):
        train_sb3_ppo(tiny_config(), 0, tmp_path / "r", progress=False, log=None)
    with pytest.raises(ValueError, match="batch_size=1024 is larger than a rollout"):
        train_sb3_ppo(tiny_config(batch_size=1024), 64, tmp_path / "r", progress=False,
                      log=None)
    with pytest.raises(ValueError, match="n_envs=0"):
        AgentVecEnv("push_block", n_envs=0, env_options=TINY)
