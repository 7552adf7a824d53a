"""Dungeon Escape: API conformance, the scripted rules, options, a random soak, the heuristic."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from hevbook import make_env
from hevbook.envs.dungeon_escape import (DRAGON_PORTAL_REACH, DRAGON_SIZE, DRAGON_START,
                                         PILLAR_CENTERS, PILLAR_RADIUS, PORTAL_CENTER,
                                         SPAWN_CLEARANCE, SPAWN_HALF, DungeonEscapeEnv,
                                         dungeon_escape_heuristic)
from hevbook.sim.world import CT_KEY, PHYSICS_DT, SUBSTEPS

FRAMES = ("world", "ego", "ego_forward")
PATH = np.subtract(PORTAL_CENTER, DRAGON_START) / math.dist(PORTAL_CENTER, DRAGON_START)
#: off the dragon's path, far from the portal and the pillars (unrotated layout)
SAFE_SPOTS = [(-9.0, -1.0), (-9.0, -8.0), (-1.0, -10.0), (-9.0, 8.0), (-6.0, -10.0), (-7.0, 1.0)]


def make(frame="world", **options):
    return make_env("dungeon_escape", frame=frame, rotate_arena=False, **options)


def place(env, agent, xy):
    """Put an agent at ``xy`` at rest (a scripted test's teleport)."""
    i = env.agent_name_mapping[agent]
    body, control = env._bodies[i], env._controls[i]
    body.position = control.position = tuple(xy)
    body.velocity = control.velocity = (0.0, 0.0)
    env._world.space.reindex_shapes_for_body(body)


def idle(env):
    return {a: env.action_toward(a, (0.0, 0.0)) for a in env.agents}


def drive(mover, direction):
    """A policy: ``mover`` goes along ``direction`` (a vector, or a function of the env), the
    others wait."""
    def actions(env):
        d = direction(env) if callable(direction) else direction
        return {a: env.action_toward(a, d if a == mover else (0.0, 0.0)) for a in env.agents}
    return actions


def clear_the_path(env):
    for agent, xy in zip(env.possible_agents, SAFE_SPOTS):
        place(env, agent, xy)


def step_until(env, event, actions=idle, limit=400):
    """Step until ``event`` happens; returns that step's outputs."""
    for _ in range(limit):
        out = env.step(actions(env))
        infos = out[4]
        if infos and event in next(iter(infos.values()))["events"]:
            return out
        assert env.agents, f"episode ended before {event!r}: {infos}"
    raise AssertionError(f"no {event!r} within {limit} steps")


def sacrifice(env, agent="agent_0"):
    """Put ``agent`` on the dragon's path and wait for the dragon to walk into it."""
    clear_the_path(env)
    place(env, agent, np.add(DRAGON_START, 3.0 * PATH))
    return step_until(env, "sacrifice")


# -- API --------------------------------------------------------------------------------------
@pytest.mark.parametrize("frame", FRAMES)
def test_parallel_api(frame):
    parallel_api_test(make_env("dungeon_escape", frame=frame), num_cycles=200)


@pytest.mark.parametrize("frame", FRAMES)
def test_parallel_seed(frame):
    parallel_seed_test(lambda: make_env("dungeon_escape", frame=frame), num_cycles=200)


def test_spaces_and_channels():
    env = make_env("dungeon_escape")
    env.reset(seed=0)
    assert env.sensor.channel_names == ("self", "allies", "door", "portal", "key", "dragon",
                                        "wall")
    assert env.observation_space("agent_0").shape == (7, 32, 32)
    assert env.state().shape == env.state_space.shape == (6, 32, 32)
    assert env.ground_truth_sensor("world").channel_names == ("dragon", "key", "agent")
    assert env.ground_truth().shape == (3, 64, 64)
    assert env.rl_cell_size == pytest.approx(0.8) and env.gt_cell_size == pytest.approx(0.4)
    assert env.time_penalty_per_step == 0.0 and env.max_steps == 600


# -- layout -----------------------------------------------------------------------------------
def test_layout_rotates_with_the_arena():
    env = make_env("dungeon_escape")
    seen = {}
    for seed in range(40):
        env.reset(seed=seed)
        seen[env.quarter_turns] = (env.door_center, env.portal_center, env.dragon_position)
    assert sorted(seen) == [0, 1, 2, 3]
    north, west, south, east = (seen[k][0] for k in range(4))
    np.testing.assert_allclose(north, (0.0, 12.6))
    np.testing.assert_allclose(west, (-12.6, 0.0))
    np.testing.assert_allclose(south, (0.0, -12.6))
    np.testing.assert_allclose(east, (12.6, 0.0))
    for k, (_, portal, dragon) in seen.items():
        turn = np.linalg.matrix_power(np.array([[0, -1], [1, 0]]), k)
        np.testing.assert_allclose(portal, turn @ PORTAL_CENTER)
        np.testing.assert_allclose(dragon, turn @ np.array(DRAGON_START))
    env = make()
    for seed in range(5):
        env.reset(seed=seed)
        assert env.quarter_turns == 0
        np.testing.assert_allclose(env.door_center, (0.0, 12.6))


@pytest.mark.parametrize("n_agents", [2, 3, 6])
def test_spawn_clearance(n_agents):
    env = make(n_agents=n_agents)
    for seed in range(30):
        env.reset(seed=seed)
        p = env.agent_poses()[:, :2]
        assert np.abs(p).max() <= SPAWN_HALF
        for q in p:  # the 5 x 5 box around each spawn point touches no pillar, dragon, agent
            gap = np.maximum(np.abs(np.array(PILLAR_CENTERS) - q) - SPAWN_CLEARANCE, 0.0)
            assert np.hypot(*gap.T).min() >= PILLAR_RADIUS
            assert np.abs(q - DRAGON_START).max() >= SPAWN_CLEARANCE + DRAGON_SIZE / 2
        cheb = np.abs(p[:, None] - p[None]).max(axis=-1) + np.eye(n_agents) * 99
        assert cheb.min() >= SPAWN_CLEARANCE + 0.5


def test_dragon_speed_is_drawn_per_reset():
    env = make_env("dungeon_escape")
    speeds = []
    for seed in range(50):
        env.reset(seed=seed)
        speeds.append(env.dragon_speed)
    assert 1.0 <= min(speeds) and max(speeds) < 7.0 and np.std(speeds) > 1.0
    env = make_env("dungeon_escape", preset="slow_dragon")
    env.reset(seed=0)
    assert 1.0 <= env.dragon_speed < 3.0


# -- rules ------------------------------------------------------------------------------------
def test_sacrifice_leaves_a_tombstone_and_the_key():
    env = make()
    env.reset(seed=1)
    obs, rewards, terms, truncs, infos = sacrifice(env, "agent_0")
    assert terms["agent_0"] and not terms["agent_1"] and not any(truncs.values())
    assert set(rewards.values()) == {0.0}
    assert "agent_0" in obs and "agent_0" not in env.agents
    assert env.dragon_position is None and env.key_position is not None
    assert len(env.tombstones) == 1
    tomb = np.array(env.tombstones[0][0])
    assert np.hypot(*(tomb - env.agent_poses()[0, :2])) < 1e-9  # where the agent was
    assert np.hypot(*(env.key_position - tomb)) > 1.0  # where the dragon was, beside it
    # the grids show it: key, tombstone (0.5 in the wall channel), no dragon
    o = env.observe("agent_1")
    names = env.sensor.channel_names
    assert o[names.index("dragon")].max() == 0.0 and o[names.index("key")].max() == 1.0
    assert np.isclose(o[names.index("wall")], 0.5).any()
    gt = env.ground_truth()
    assert gt[0].max() == 0.0 and gt[1].max() == 1.0
    # agent_0 never comes back, and an action for it is refused
    for _ in range(20):
        obs, *_ = env.step(idle(env))
        assert "agent_0" not in env.agents and "agent_0" not in obs
    with pytest.raises(ValueError, match=r"actions for removed or finished agents \['agent_0'\]"):
        env.step({**idle(env), "agent_0": np.array([0, 0])})


def test_two_agents_at_the_dragon_at_once_lose_only_one():
    env = make()
    env.reset(seed=2)
    clear_the_path(env)
    for agent, dx in (("agent_0", 1.2), ("agent_1", -1.2)):  # both touch it from the start
        place(env, agent, np.add(DRAGON_START, (dx, 0.0)))
        env._bodies[env.agent_name_mapping[agent]].angle = 0.0
    _, _, terms, _, infos = env.step(idle(env))
    assert len(env._world.events) == 0 and infos["agent_0"]["events"] == ["sacrifice"]
    assert sum(terms[a] for a in ("agent_0", "agent_1")) == 1
    assert len(env.agents) == 2 and len(env.tombstones) == 1


def test_key_pickup_and_door_escape():
    env = make()
    env.reset(seed=3)
    sacrifice(env, "agent_0")
    key = env.key_position
    place(env, "agent_1", key + (0.0, 1.2))
    _, rewards, terms, _, infos = step_until(
        env, "key_picked", drive("agent_1", lambda e: key - e.agent_poses()[1, :2]))
    assert env.key_carrier == "agent_1" and env.key_position is None
    assert set(rewards.values()) == {0.0} and not any(terms.values())
    # the key's footprint rides on the carrier
    gt = env.ground_truth()
    carrier = env.agent_poses()[1, :2]
    sensor = env.ground_truth_sensor("world")
    cells = sensor.cell_centers(sensor.poses(env.agent_poses()[:1])[0])
    keyed = cells[gt[1] > 0]
    assert np.abs(keyed - carrier).max() < 0.8
    # to the door
    place(env, "agent_1", env.door_center - (0.0, 2.5))
    place(env, "agent_2", (-9.0, -8.0))
    obs, rewards, terms, truncs, infos = step_until(env, "escaped", drive("agent_1", (0, 1)))
    assert rewards == {"agent_1": 1.0, "agent_2": 1.0}
    assert all(terms.values()) and not any(truncs.values())
    assert infos["agent_2"]["group_reward"] == 1.0
    assert env.agents == []


def test_shaping_pays_each_stage_and_ends_at_its_weight():
    """The scripted escape of the test above, with the progress reward: each stage raises the
    potential by a third of ``shaping``, and the escape pays 1 and the rest of it."""
    env = make(shaping=0.5)
    env.reset(seed=3)
    assert 0.0 < env.shaping_potential() < 0.5 / 3  # stage 0
    sacrifice(env, "agent_0")
    assert 0.5 / 3 <= env.shaping_potential() <= 2 * 0.5 / 3  # stage 1: the key on the floor
    key = env.key_position
    place(env, "agent_1", key + (0.0, 1.2))
    env._potential = env.shaping_potential()  # the teleport is not the team's progress
    _, rewards, *_ = step_until(
        env, "key_picked", drive("agent_1", lambda e: key - e.agent_poses()[1, :2]))
    assert 2 * 0.5 / 3 <= env.shaping_potential() <= 0.5  # stage 2: carried
    assert rewards["agent_1"] > 0.0
    place(env, "agent_1", env.door_center - (0.0, 2.5))
    env._potential = before = env.shaping_potential()
    _, rewards, terms, _, _ = step_until(env, "escaped", drive("agent_1", (0, 1)))
    assert all(terms.values())
    assert rewards["agent_1"] == pytest.approx(1.0 + 0.5 - before, abs=0.05)
    assert env.shaping_potential() == 0.5
    plain = make()
    plain.reset(seed=3)
    assert plain.shaping_potential() == 0.0


def test_shaped_rewards_of_an_episode_sum_to_the_change_of_the_potential():
    from hevbook.envs.rollout import RandomPolicy

    env = make_env("dungeon_escape", preset="book")
    plain = make_env("dungeon_escape", preset="slow_dragon")
    for seed in range(3):
        env.reset(seed=seed)
        plain.reset(seed=seed)
        first, total, base, steps = env.shaping_potential(), 0.0, 0.0, 0
        policy, policy_plain = RandomPolicy(seed), RandomPolicy(seed)
        while env.agents:
            _, _, _, _, infos = env.step(policy(env, None))
            total += next(iter(infos.values()))["group_reward"]
            _, _, _, _, infos = plain.step(policy_plain(plain, None))
            base += next(iter(infos.values()))["group_reward"]
            steps += 1
        # the same episode, only the rewards differ
        assert not plain.agents and plain.num_steps == steps
        assert total == pytest.approx(base + env.shaping_potential() - first, abs=1e-9)


def test_key_picked_up_against_the_door_escapes_at_once():
    env = make()
    env.reset(seed=12)
    sacrifice(env, "agent_0")
    place(env, "agent_1", env.door_center - (0.0, 2.0))
    for _ in range(10):  # pressed against the door without the key: its begin-contact is spent
        env.step(drive("agent_1", (0, 1))(env))
    assert env.agents and env.key_carrier is None
    # move the key under agent_1
    world = env._world
    world.space.remove(env._key_shape)
    env._key_position = tuple(env.agent_poses()[1, :2])
    env._key_shape = world.add_static_box(env._key_position, (0.6, 0.6), collision_type=CT_KEY,
                                          sensor=True)
    _, rewards, terms, _, infos = env.step(drive("agent_1", (0, 1))(env))
    assert infos["agent_1"]["events"] == ["key_picked", "escaped"]
    assert rewards["agent_1"] == 1.0 and all(terms.values())


def test_door_without_the_key_does_nothing():
    env = make()
    env.reset(seed=4)
    clear_the_path(env)
    place(env, "agent_0", env.door_center - (0.0, 2.5))
    for _ in range(15):
        _, rewards, terms, _, _ = env.step(drive("agent_0", (0, 1))(env))
        assert set(rewards.values()) == {0.0} and not any(terms.values())
    assert env.agent_poses()[0, 1] > 11.0  # it is at the door


def test_dragon_reaching_the_portal_ends_the_episode():
    env = make(dragon_speed=(6.9, 7.0))
    env.reset(seed=5)
    clear_the_path(env)
    n = 0
    while True:
        _, rewards, terms, truncs, infos = env.step(idle(env))
        n += 1
        if env._ended:
            break
    assert infos["agent_0"]["events"] == ["dragon_escaped"]
    assert set(rewards.values()) == {0.0} and all(terms.values()) and not any(truncs.values())
    expected = (math.dist(DRAGON_START, PORTAL_CENTER) - DRAGON_PORTAL_REACH) / (
        env.dragon_speed * SUBSTEPS * PHYSICS_DT)
    assert n == math.ceil(expected)


def test_slowest_dragon_leaves_time_within_the_step_limit():
    env = make(dragon_speed=(1.0, 1.0 + 1e-9))
    env.reset(seed=6)
    clear_the_path(env)
    while not env._ended:
        env.step(idle(env))
    # about 1,090 physics steps of the 3,000 (600 decisions) the episode may last
    assert 1050 <= env.physics_steps <= 1140 and env.num_steps < env.max_steps


def test_portal_removes_an_agent():
    env = make()
    env.reset(seed=7)
    clear_the_path(env)
    portal = np.array(PORTAL_CENTER)
    place(env, "agent_2", portal + (-2.5, 2.5))
    obs, rewards, terms, truncs, infos = step_until(env, "portal", drive("agent_2", (1, -1)))
    assert terms == {"agent_0": False, "agent_1": False, "agent_2": True}
    assert set(rewards.values()) == {0.0}
    assert env.agents == ["agent_0", "agent_1"]
    for _ in range(5):
        env.step(idle(env))
    assert env.agents == ["agent_0", "agent_1"]


def test_carrier_in_the_portal_loses_the_episode():
    env = make()
    env.reset(seed=8)
    sacrifice(env, "agent_0")
    place(env, "agent_1", env.key_position)
    step_until(env, "key_picked")
    place(env, "agent_1", np.array(PORTAL_CENTER) + (-2.5, 2.5))
    _, rewards, terms, _, infos = step_until(env, "key_lost", drive("agent_1", (1, -1)))
    assert infos["agent_2"]["events"] == ["portal", "key_lost"]
    assert set(rewards.values()) == {0.0} and all(terms.values()) and env.agents == []


def test_no_agent_left_ends_the_episode():
    env = make(n_agents=2)
    env.reset(seed=9)
    sacrifice(env, "agent_0")
    place(env, "agent_1", np.array(PORTAL_CENTER) + (-2.5, 2.5))
    _, _, terms, truncs, _ = step_until(env, "portal", drive("agent_1", (1, -1)))
    assert terms == {"agent_1": True} and not truncs["agent_1"] and env.agents == []


def test_step_limit_truncates():
    env = make(max_steps=7)
    env.reset(seed=10)
    clear_the_path(env)
    for n in range(7):
        _, rewards, terms, truncs, _ = env.step(idle(env))
    assert all(truncs.values()) and not any(terms.values()) and env.agents == []


# -- the has-key signal -----------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_key_signal_channel_tells_every_frame_the_same(backend):
    """With ``key_signal="channel"`` a fixed probe, the maximum of the ``has_key`` channel,
    reads "I carry the key" exactly in every frame; the key channel no longer draws the key at
    its carrier, while the state and the ground truth still do."""
    envs = {f: make(f, key_signal="channel", grid_backend=backend) for f in FRAMES}
    drawn = make("ego")
    for env in (*envs.values(), drawn):
        env.reset(seed=3)
    assert all(env.observation_space("agent_1").shape == (8, 32, 32) for env in envs.values())
    assert envs["world"].channel_names[-1] == "has_key"
    assert envs["world"].state_space.shape == drawn.state_space.shape == (6, 32, 32)
    for frame, env in envs.items():
        sacrifice(env, "agent_0")
        key = env.key_position
        o = env.grid_observation("agent_1", "world")  # (behind agent_1 in ego_forward)
        assert o[-1].max() == 0.0 and o[4].max() == 1.0  # the key lies on the floor
        place(env, "agent_1", key + (0.0, 1.2))
        step_until(env, "key_picked", drive("agent_1", lambda e: key - e.agent_poses()[1, :2]))
        assert env.key_carrier == "agent_1"
        obs = env.observations()
        assert obs["agent_1"][-1].min() == obs["agent_1"][-1].max() == 1.0, frame
        assert obs["agent_2"][-1].max() == 0.0, frame
        assert all(o[4].max() == 0.0 for o in obs.values()), frame  # not drawn at the carrier
        assert env.state()[3].max() == 1.0 and env.ground_truth()[1].max() == 1.0
        for other in FRAMES:  # the same probe in every frame's grid of the same scene
            assert env.grid_observation("agent_1", other)[-1].max() == 1.0
            assert env.grid_observation("agent_2", other)[-1].max() == 0.0
    # the default draws the key at its carrier: in the ego frame, at the grid's centre
    sacrifice(drawn, "agent_0")
    key = drawn.key_position
    place(drawn, "agent_1", key + (0.0, 1.2))
    step_until(drawn, "key_picked", drive("agent_1", lambda e: key - e.agent_poses()[1, :2]))
    o = drawn.observe("agent_1")
    assert o.shape == (7, 32, 32) and o[4, 15:17, 15:17].max() == 1.0
    with pytest.raises(ValueError, match=r"key_signal='flag'.*allowed: one of \['drawn', "
                                         r"'channel'\]"):
        make_env("dungeon_escape", key_signal="flag")


# -- options ----------------------------------------------------------------------------------
@pytest.mark.parametrize("options, shown", [
    ({"n_agents": 1}, "n_agents=1"), ({"n_agents": 7}, "n_agents=7"),
    ({"n_agents": 2.0}, "n_agents=2.0"), ({"dragon_speed": (3.0, 2.0)}, "(3.0, 2.0)"),
    ({"dragon_speed": (0.0, 5.0)}, "(0.0, 5.0)"), ({"dragon_speed": (1.0, 11.0)}, "(1.0, 11.0)"),
    ({"dragon_speed": 4.0}, "dragon_speed=4.0"), ({"max_steps": 0}, "max_steps=0"),
    ({"shaping": 1.5}, "shaping=1.5"),
    ({"rotate_arena": "yes"}, "'yes'"), ({"dragon": 1}, "'dragon'"),
])
def test_bad_options_name_the_value(options, shown):
    with pytest.raises(ValueError, match="allowed") as err:
        make_env("dungeon_escape", **options)
    assert shown in str(err.value)


def test_unknown_preset():
    with pytest.raises(ValueError, match="'fast'.*slow_dragon"):
        make_env("dungeon_escape", preset="fast")


# -- soak -------------------------------------------------------------------------------------
@pytest.mark.parametrize("frame", ["world", "ego"])
def test_random_soak_stays_in_the_arena(frame):
    env = make_env("dungeon_escape", frame=frame)
    obs, _ = env.reset(seed=11)
    for a in env.possible_agents:
        env.action_space(a).seed(11)
    for n in range(3000):
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        for o in obs.values():
            assert o.dtype == np.float32 and np.isfinite(o).all()
            assert o.min() >= 0.0 and o.max() <= 1.0
        # (control bodies only carry a velocity; their position drifts and means nothing)
        controls = set(env._controls)
        for body in env._world.space.bodies:
            if body not in controls:  # walls at 12.5, bodies half a unit wide or more
                assert np.abs(body.position).max() < 12.2, (n, body.position)
        if n % 100 == 0:
            s, g = env.state(), env.ground_truth(frame)
            assert np.isfinite(s).all() and 0 <= s.min() and s.max() <= 1
            assert np.isfinite(g).all() and 0 <= g.min() and g.max() <= 1
        if not env.agents:
            obs, _ = env.reset()


# -- heuristic --------------------------------------------------------------------------------
def run_episodes(policy, seeds, frame="world"):
    env = make_env("dungeon_escape", frame=frame)
    wins, lengths = 0, []
    for seed in seeds:
        env.reset(seed=seed)
        for a in env.possible_agents:
            env.action_space(a).seed(seed)
        total = 0.0
        while env.agents:
            _, rewards, *_ = env.step(policy(env))
            total += next(iter(rewards.values()))
        wins += total > 0
        lengths.append(env.num_steps)
    return wins / len(seeds), float(np.mean(lengths))


def random_policy(env):
    return {a: env.action_space(a).sample() for a in env.agents}


def test_heuristic_beats_random():
    heuristic, heuristic_len = run_episodes(dungeon_escape_heuristic, range(20))
    random, random_len = run_episodes(random_policy, range(10))
    assert heuristic >= 0.75, (heuristic, heuristic_len)
    assert heuristic > random + 0.5, (heuristic, random)


def test_heuristic_works_in_ego_frames():
    rate, _ = run_episodes(dungeon_escape_heuristic, range(10), frame="ego")
    assert rate >= 0.6, rate


def test_env_class_is_registered():
    from hevbook.envs import ENVS
    assert ENVS["dungeon_escape"] is DungeonEscapeEnv
