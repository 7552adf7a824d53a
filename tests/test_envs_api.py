"""Every env in every frame: the PettingZoo API, seeding, a random soak, and bad input."""

import re

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import hevbook
from hevbook.envs import EpisodeOver
from hevbook.envs.rollout import RandomPolicy

ENVS = sorted(hevbook.ENV_NAMES)
FRAMES = hevbook.FRAMES


@pytest.mark.parametrize("name", ENVS)
@pytest.mark.parametrize("frame", FRAMES)
def test_pettingzoo_parallel_api_and_seeding(name, frame):
    parallel_api_test(hevbook.make_env(name, frame=frame), num_cycles=200)
    parallel_seed_test(lambda: hevbook.make_env(name, frame=frame))


@pytest.mark.parametrize("name", ENVS)
@pytest.mark.parametrize("frame", FRAMES)
def test_action_spaces_follow_the_frame(name, frame):
    env = hevbook.make_env(name, frame=frame)
    space = env.action_space(env.possible_agents[0])
    if frame == "world":
        assert list(space.nvec) == [3, 3]
    else:
        assert space.n == 7
    obs_shape = env.observation_space(env.possible_agents[0]).shape
    world_shape = hevbook.make_env(name, frame="world").observation_space("agent_0").shape
    assert obs_shape == world_shape  # the frame is the only difference between compared agents


@pytest.mark.parametrize("name", ENVS)
def test_same_seed_same_episode(name):
    def play(seed):
        env = hevbook.make_env(name, frame="ego")
        obs, _ = env.reset(seed=seed)
        policy, trace = RandomPolicy(seed), []
        for _ in range(60):
            if not env.agents:
                break
            obs, rewards, *_ = env.step(policy(env, obs))
            trace.append((sorted(obs), [obs[a].sum() for a in sorted(obs)],
                          sorted(rewards.items())))
        return trace, env.state().copy()
    (a, sa), (b, sb), (c, sc) = play(7), play(7), play(8)
    assert a == b and np.array_equal(sa, sb)
    assert not np.array_equal(sa, sc)


@pytest.mark.parametrize("name", ENVS)
@pytest.mark.parametrize("frame", FRAMES)
def test_random_soak_keeps_bodies_inside_and_observations_finite(name, frame):
    """Random actions for the profile's ``soak_steps`` (20,000 with HEVBOOK_PROFILE=paper)."""
    steps = hevbook.get_profile().soak_steps
    env = hevbook.make_env(name, frame=frame)
    obs, _ = env.reset(seed=0)
    policy = RandomPolicy(0)
    for t in range(steps):
        if not env.agents:
            obs, _ = env.reset(seed=t)
        obs, rewards, *_ = env.step(policy(env, obs))
        for o in obs.values():
            assert np.isfinite(o).all() and o.min() >= 0.0 and o.max() <= 1.0
        if t % 10 == 0:  # every body with a shape (not the agents' control bodies) is inside
            centers = np.array([b.position for b in env._world.space.bodies if b.shapes])
            assert env.inside_arena(centers).all(), (name, t, centers[~env.inside_arena(centers)])
        assert all(np.isfinite(r) for r in rewards.values())


@pytest.mark.parametrize("name", ENVS)
def test_state_and_ground_truth_shapes(name):
    env = hevbook.make_env(name)
    env.reset(seed=0)
    assert env.state().shape == env.state_space.shape
    for frame in FRAMES:
        gt = env.ground_truth(frame)
        assert gt.shape == (len(env.GT_CHANNELS), *env.GT_GRID)
        assert gt.max() == 1.0  # some class is visible in every frame


@pytest.mark.parametrize("name", ENVS)
def test_success_is_set_exactly_when_the_scripted_team_finishes(name):
    from hevbook.envs.heuristics import heuristic_policy
    from hevbook.envs.rollout import run_episode
    env = hevbook.make_env(name)
    results = [run_episode(env, heuristic_policy(name), seed=s) for s in range(3)]
    for r in results:
        finished = r.terminated and r.episode_return > 0
        assert r.success == finished, (name, r.success, r.terminated, r.episode_return)
    assert any(r.success for r in results), name


def test_unknown_names_are_refused_with_what_is_allowed():
    with pytest.raises(ValueError, match=r"unknown env 'pushblock'; allowed: \['dungeon"):
        hevbook.make_env("pushblock")
    with pytest.raises(ValueError, match=r"unknown frame 'bev'; allowed: \['world', 'ego', "):
        hevbook.make_env("push_block", frame="bev")
    with pytest.raises(ValueError, match=r"unknown render_mode 'human'"):
        hevbook.make_env("push_block", render_mode="human")
    with pytest.raises(ValueError, match=r"unknown option 'agents'.*allowed: \[.*'n_agents'"):
        hevbook.make_env("push_block", agents=3)
    with pytest.raises(ValueError, match=r"unknown preset 'huge'.*allowed: \['book', "
                       r"'book_gap1', 'book_gap2.5', 'small', 'tiny'\]"):
        hevbook.make_env("push_block", preset="huge")


@pytest.mark.parametrize("option, value, allowed", [
    ("n_agents", 0, r"an integer in \[1, 6\]"),
    ("n_agents", 2.5, r"an integer in \[1, 6\]"),
    ("arena_size", 500.0, r"a number in \[12.0, 50.0\]"),
    ("max_steps", -1, r"an integer in \[1, 100000\]"),
    ("rotate_arena", "yes", "True or False"),
    ("block_counts", (2, 2), "three integers"),
])
def test_out_of_range_options_name_the_value(option, value, allowed):
    with pytest.raises(ValueError, match=rf"option {option}={re.escape(repr(value))} .*allowed: "
                                         rf"{allowed}"):
        hevbook.make_env("push_block", **{option: value})


@pytest.mark.parametrize("name", ENVS)
def test_bad_actions_are_refused(name):
    env = hevbook.make_env(name, frame="world")
    env.reset(seed=0)
    ok = {a: np.array([0, 0]) for a in env.agents}
    with pytest.raises(ValueError, match=r"action array\(\[3, 0\]\) for agent_0 is outside"):
        env.step({**ok, "agent_0": np.array([3, 0])})
    with pytest.raises(ValueError, match=r"outside the action space"):
        env.step({**ok, "agent_0": 4})
    with pytest.raises(ValueError, match=r"unknown agents \['agent_99'\]"):
        env.step({**ok, "agent_99": np.array([0, 0])})
    with pytest.raises(ValueError, match=r"missing actions for live agents \['agent_0'\]"):
        env.step({a: v for a, v in ok.items() if a != "agent_0"})
    ego = hevbook.make_env(name, frame="ego")
    ego.reset(seed=0)
    with pytest.raises(ValueError, match=r"action 7 for agent_0 is outside .*0\.\.6"):
        ego.step({a: (7 if a == "agent_0" else 0) for a in ego.agents})
    with pytest.raises(ValueError, match=r"action True for agent_0"):
        ego.step({a: (True if a == "agent_0" else 0) for a in ego.agents})


def test_step_after_the_end_is_refused():
    env = hevbook.make_env("push_block", max_steps=1)
    with pytest.raises(EpisodeOver, match="call reset"):
        env.step({})
    env.reset(seed=0)
    env.step({a: np.array([0, 0]) for a in env.agents})
    with pytest.raises(EpisodeOver, match="ended episode of push_block"):
        env.step({a: np.array([0, 0]) for a in env.possible_agents})
    with pytest.raises(ValueError, match="seed must be a non-negative integer or None, got -3"):
        env.reset(seed=-3)


def test_render_gives_a_top_down_image():
    env = hevbook.make_env("push_block", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 5  # floor, goal, walls, blocks, agents
    assert hevbook.make_env("push_block").render() is None


@pytest.mark.parametrize("env_name", ["push_block", "dungeon_escape", "planar_construction"])
def test_deliveries_count_the_objects_a_scripted_team_brings_home(env_name):
    from hevbook.marl.evaluate import baseline_policies, play_episodes

    env = hevbook.make_env(env_name, preset={"push_block": "tiny", "dungeon_escape": "slow_dragon",
                                             "planar_construction": "small"}[env_name])
    played = play_episodes(env, baseline_policies(env_name)["heuristic"], [0, 1])
    assert all(played["success"]), played
    # Push Block tiny: its one block; Dungeon Escape: the key through the door; Planar
    # Construction: every puck
    assert all(d >= 1 for d in played["delivered"]), played
    env.reset(seed=1)
    expected = env.n_pucks if env_name == "planar_construction" else 1
    assert played["delivered"][1] == expected
    assert env.count_deliveries(["sacrifice", "key_picked", "portal"]) == 0
