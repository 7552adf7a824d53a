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
                       r"'book_gap1', 'book_gap2.5', 'coop', 'coop_warmup', 'small', 'tiny'\]"):
        hevbook.make_env("push_block", preset="huge")


@pytest.mark.parametrize("option, value, allowed", [
    ("n_agents", 0, r"an integer in \[1, 6\]"),
    ("n_agents", 2.5, r"an integer in \[1, 6\]"),
    ("arena_size", 500.0, r"a number in \[12.0, 50.0\]"),
    ("max_steps", -1, r"an integer in \[1, 100000\]"),
    ("rotate_arena", "yes", "True or False"),
    ("block_counts", (2, 2), "three integers"),
    ("controller", "ego", r"None \(the frame's own.*\['compass', 'turn'\]"),
    ("ego_extent", 0.05, r"a number in \[0.1, 1.0\]"),
    ("ego_extent_mode", "crop", r"one of \['mask', 'finer'\]"),
    ("heading_marker", "yes", "True or False"),
    ("heading_channels", 1, "True or False"),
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


# -- the frame options (hevbook.envs.options.frame_options) -------------------------------------
CONTROLLER_PAIRS = [("world", "turn"), ("ego", "compass"), ("ego_forward", "compass")]


@pytest.mark.parametrize("name", ENVS)
@pytest.mark.parametrize("frame, controller", CONTROLLER_PAIRS)
def test_the_controller_option_sets_the_action_space_whatever_the_frame(name, frame, controller):
    env = hevbook.make_env(name, frame=frame, controller=controller)
    space = env.action_space("agent_0")
    assert env.controller == controller and env.frame == frame
    if controller == "compass":
        assert list(space.nvec) == [3, 3]
    else:
        assert space.n == 7
    own = hevbook.make_env(name, frame=frame)
    assert env.observation_space("agent_0") == own.observation_space("agent_0")
    assert own.controller == ("compass" if frame == "world" else "turn")
    # random actions of the controller's space step; the other controller's are refused
    obs, _ = env.reset(seed=0)
    space.seed(0)
    for _ in range(30):
        obs, *_ = env.step({a: space.sample() for a in env.agents})
        if not env.agents:
            break
    assert all(o.shape == own.observation_space("agent_0").shape for o in obs.values())
    env.reset(seed=0)
    wrong = 1 if controller == "compass" else np.array([1, 0])
    with pytest.raises(ValueError, match="outside the action space"):
        env.step({a: wrong for a in env.agents})
    # the random baseline acts in the controller's format too
    obs, _ = env.reset(seed=0)
    random_team = RandomPolicy(seed=0)
    for _ in range(5):
        actions = random_team(env, obs)
        assert all(space.contains(np.asarray(a) if controller == "compass" else a)
                   for a in actions.values()), actions
        obs, *_ = env.step(actions)


@pytest.mark.parametrize("frame, controller", CONTROLLER_PAIRS)
def test_a_compass_agent_moves_along_the_compass_and_a_turning_one_turns(frame, controller):
    env = hevbook.make_env("push_block", frame=frame, controller=controller, rotate_arena=False)
    env.reset(seed=0)
    start = env.agent_poses().copy()
    action = np.array([1, 0]) if controller == "compass" else 3  # north / turn left
    for _ in range(3):
        env.step({a: action for a in env.agents})
    end = env.agent_poses()
    if controller == "compass":
        assert np.allclose(end[:, 2] % (2 * np.pi), np.pi / 2)
        assert (end[:, 1] - start[:, 1] > 1.0).all()
    else:
        turned = (end[:, 2] - start[:, 2]) % (2 * np.pi)
        assert np.allclose(turned, 3 * np.radians(20.0), atol=1e-6)
        assert np.abs(end[:, :2] - start[:, :2]).max() < 0.2


@pytest.mark.parametrize("name, preset", [("push_block", "coop"), ("dungeon_escape", None),
                                          ("planar_construction", "small")])
@pytest.mark.parametrize("frame, controller", [("world", "turn"), ("ego", "compass")])
def test_scripted_teams_work_with_either_controller_in_either_frame(name, preset, frame,
                                                                     controller):
    from hevbook.envs.heuristics import heuristic_policy
    from hevbook.envs.rollout import run_episode
    env = hevbook.make_env(name, frame=frame, controller=controller, preset=preset)
    results = [run_episode(env, heuristic_policy(name), seed=s) for s in range(3)]
    assert any(r.success for r in results), (name, frame, controller, results)


def _put(env, body, xy, angle=None, control=None):
    """Teleport a body (and an agent's control body) and forget the poses read before."""
    for b in (body, control):
        if b is not None:
            b.position = tuple(xy)
            b.velocity = (0.0, 0.0)
    if angle is not None:
        body.angle = angle
    env._world.space.reindex_shapes_for_body(body)
    env._world._batch_key = None
    env._poses_world = None


def _scene(frame, **options):
    """Push Block ``coop`` (15 x 15), fixed arena: agent_0 at the centre facing north, the
    size-1 block 5 east of it (outside half the ego extent: 15.36 / 4 = 3.84 each way, inside
    the full one), the size-2 block 2.5 west (inside both), the other agents out of the way."""
    env = hevbook.make_env("push_block", frame=frame, preset="coop", rotate_arena=False,
                           **options)
    env.reset(seed=0)
    blocks = {size: body for body, size in env.blocks.values()}
    _put(env, blocks[1], (5.0, 0.0), 0.0)
    _put(env, blocks[2], (-2.5, 0.0), 0.0)
    for i, xy in ((0, (0.0, 0.0)), (1, (-5.5, 5.5)), (2, (5.5, 5.5))):
        _put(env, env._bodies[i], xy, np.pi / 2, env._controls[i])
    return env


@pytest.mark.parametrize("mode", ["mask", "finer"])
@pytest.mark.parametrize("frame", ["ego", "ego_forward"])
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_half_ego_extent_hides_what_lies_beyond_it(mode, frame, backend):
    half = _scene(frame, ego_extent=0.5, ego_extent_mode=mode, grid_backend=backend)
    full = _scene(frame, grid_backend=backend)
    block = half.channel_names.index("block")
    o_half, o_full = half.observe("agent_0"), full.observe("agent_0")
    assert o_half.shape == o_full.shape == (5, 32, 32)  # the same network input either way
    def values(o):  # the block sizes drawn: 1/3 and 2/3
        return {round(float(v), 3) for v in np.unique(o[block]) if v > 0}

    assert values(o_full) == {0.333, 0.667}  # both blocks in the full ego grid
    assert values(o_half) == {0.667}  # only the near one at half extent
    assert o_half[half.channel_names.index("self")].max() == 1.0  # the agent itself is seen
    world = half.grid_observation("agent_0", "world")
    assert values(world) == {0.333, 0.667}  # the world grid, full extent, sees both
    assert np.array_equal(half.state(), full.state())  # the critic's state is not cut
    if mode == "mask":  # the same cells: inside the window the grids agree, outside all blank
        mask = half._ego_masks[frame]
        assert mask.sum() == 16 * 16
        assert np.array_equal(o_half, o_full * mask)
    else:
        assert half.sensor.cell_size == pytest.approx(full.sensor.cell_size / 2)


def test_ego_extent_is_refused_in_the_world_frame():
    with pytest.raises(ValueError, match=r"ego_extent=0.5 applies to the ego frames.*allowed"):
        hevbook.make_env("push_block", frame="world", ego_extent=0.5)


@pytest.mark.parametrize("name", ENVS)
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_heading_markers_show_each_agent_s_heading_in_the_world_grid(name, backend):
    env = hevbook.make_env(name, frame="world", heading_marker=True, grid_backend=backend)
    plain = hevbook.make_env(name, frame="world", grid_backend=backend)
    for e in (env, plain):
        e.reset(seed=1)
    self_ch = env.channel_names.index("self")
    for agent in env.agents:
        i = env.agent_name_mapping[agent]
        x, y, heading = env.agent_poses()[i]
        marked, bare = env.observe(agent)[self_ch], plain.observe(agent)[self_ch]
        extra = (marked > 0) & (bare == 0)
        assert extra.any() and (marked >= bare).all()
        centers = env.sensor.cell_centers(env.sensor.poses(env.agent_poses()[:1])[0])
        ahead = (centers[extra] - (x, y)) @ (np.cos(heading), np.sin(heading))
        assert (ahead > 0).all(), (name, agent)  # every marker cell lies in front of the agent
    assert not np.array_equal(env.state(), plain.state())
    assert np.array_equal(env.ground_truth(), plain.ground_truth())  # the target is unchanged



@pytest.mark.parametrize("name", ENVS)
def test_heading_channels_give_each_agent_its_own_world_heading(name):
    env = hevbook.make_env(name, frame="world", controller="turn", heading_channels=True)
    plain = hevbook.make_env(name, frame="world", controller="turn")
    assert env.channel_names == plain.channel_names + ("heading_cos", "heading_sin")
    agent = env.possible_agents[0]
    assert env.observation_space(agent).shape == (
        plain.observation_space(agent).shape[0] + 2, *plain.observation_space(agent).shape[1:])
    for e in (env, plain):
        e.reset(seed=2)
    for step in range(3):  # turning changes the channels, and only them
        obs = env.step({a: 3 for a in env.agents})[0]
        bare = plain.step({a: 3 for a in plain.agents})[0]
        for a, o in obs.items():
            heading = env.agent_poses()[env.agent_name_mapping[a], 2]
            assert env.observation_space(a).contains(o)
            np.testing.assert_array_equal(o[:-2], bare[a])
            np.testing.assert_allclose(o[-2], (1 + np.cos(heading)) / 2, atol=1e-6)
            np.testing.assert_allclose(o[-1], (1 + np.sin(heading)) / 2, atol=1e-6)
    assert np.array_equal(env.state(), plain.state())  # the state and target are unchanged
    assert np.array_equal(env.ground_truth(), plain.ground_truth())
