"""Cooperative Push Block: physics of "a block of size k needs k agents", rules and rewards."""

import numpy as np
import pytest

import hevbook
from hevbook.envs import push_block as pb
from hevbook.envs.heuristics import heuristic_policy
from hevbook.envs.rollout import RandomPolicy, evaluate_policy
from hevbook.sim.world import CT_BLOCK, PhysicsWorld


def _push(size, n_pushers, seconds=3.0):
    """Displacement of a block pushed by ``n_pushers`` agents side by side for ``seconds``."""
    world = PhysicsWorld()
    block = world.add_sliding_body(
        "box", float(size), pb.BLOCK_MASS[size], (0.0, 0.0), 0.0,
        friction_force=pb.BLOCK_FRICTION_IN_PUSHES[size] * pb.AGENT_PUSH,
        friction_torque=pb.BLOCK_FRICTION_IN_PUSHES[size] * pb.AGENT_PUSH * size / 3,
        collision_type=CT_BLOCK)
    for j in range(n_pushers):
        y = (j - (n_pushers - 1) / 2) * min(1.0, size / n_pushers)
        _, control = world.add_agent("box", 1.0, 10.0, pb.AGENT_PUSH,
                                     (-size / 2 - 0.51, y), 0.0)
        control.velocity = (pb.PushBlockEnv.AGENT_SPEED, 0.0)
    world.step(substeps=int(seconds / 0.02))
    return float(block.position.x)


@pytest.mark.parametrize("k", [2, 3])
def test_a_block_of_size_k_needs_k_agents(k):
    too_few = _push(k, k - 1)
    enough = _push(k, k)
    assert abs(too_few) < 0.05, f"{k - 1} agents moved a size-{k} block by {too_few:.3f}"
    assert enough > 2.0, f"{k} agents moved a size-{k} block only {enough:.3f} in 3 s"


def test_one_agent_moves_a_size_one_block_at_full_speed():
    assert _push(1, 1) > 0.8 * pb.PushBlockEnv.AGENT_SPEED * 3.0 - 2.0


def test_spawn_follows_the_reference_layout():
    env = hevbook.make_env("push_block", rotate_arena=False)
    for seed in range(20):
        env.reset(seed=seed)
        blocks = env.block_states()
        assert sorted(size for _, _, size in blocks) == [1, 1, 2, 2, 3, 3]
        centers = [p for p, _, _ in blocks] + list(env.agent_poses()[:, :2])
        assert np.abs(np.array(centers)).max() <= 6.25
        for i in range(len(centers)):
            for j in range(i):
                assert np.abs(centers[i] - centers[j]).max() >= 3.0 - 1e-9
        assert np.allclose(env.goal_normal, [0.0, -1.0])  # the goal is south without rotation


def test_arena_rotation_puts_the_goal_on_every_wall():
    env = hevbook.make_env("push_block")
    normals = set()
    for seed in range(40):
        env.reset(seed=seed)
        normals.add(tuple(np.round(env.goal_normal).astype(int)))
    assert normals == {(0, -1), (0, 1), (1, 0), (-1, 0)}


def test_a_block_touching_the_goal_scores_its_size_and_is_removed():
    env = hevbook.make_env("push_block", rotate_arena=False)
    env.reset(seed=0)
    body, size = next((b, s) for b, s in env.blocks.values() if s == 2)
    body.position = (0.0, -12.5 + 4.3 + size / 2 - 0.05)  # already overlapping the strip edge
    body.angle = 0.0
    _, rewards, terms, truncs, infos = env.step({a: np.array([0, 0]) for a in env.agents})
    assert rewards["agent_0"] == pytest.approx(2.0 - 0.5 / env.max_steps)
    assert infos["agent_0"]["events"] == ["block2_in_goal"]
    assert len(env.blocks) == 5 and not any(terms.values()) and not any(truncs.values())


def test_all_blocks_in_terminates_and_the_limit_truncates():
    env = hevbook.make_env("push_block", rotate_arena=False, block_counts=(1, 0, 0))
    env.reset(seed=0)
    body, _ = next(iter(env.blocks.values()))
    body.position = (0.0, -10.0)
    _, rewards, terms, truncs, _ = env.step({a: np.array([0, 0]) for a in env.agents})
    assert all(terms.values()) and not any(truncs.values()) and env.agents == [] and env.success
    env = hevbook.make_env("push_block", max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        _, rewards, terms, truncs, _ = env.step({a: np.array([0, 0]) for a in env.agents})
    assert all(truncs.values()) and not any(terms.values()) and env.agents == []
    assert rewards["agent_0"] == pytest.approx(-0.5 / 3)


def test_time_penalty_sums_to_minus_half_over_a_full_episode():
    env = hevbook.make_env("push_block", max_steps=50)
    result = evaluate_policy(env, lambda e, o: {a: np.array([0, 0]) for a in e.agents}, [0])
    assert result["return"] == pytest.approx(-0.5) and result["length"] == 50


def test_heuristic_team_beats_random_agents():
    env = hevbook.make_env("push_block")
    heuristic = evaluate_policy(env, heuristic_policy("push_block"), range(4))
    random = evaluate_policy(env, RandomPolicy(0), range(4))
    assert heuristic["return"] > random["return"] + 2.0, (heuristic, random)


def test_small_preset_is_the_same_env_scaled_down():
    env = hevbook.make_env("push_block", preset="small")
    assert env.options["arena_size"] == 15.0 and env.options["block_counts"] == (1, 1, 0)
    obs, _ = env.reset(seed=0)
    assert obs["agent_0"].shape == (5, 32, 32)
    assert env.rl_cell_size == pytest.approx(15.0 * 1.024 / 32)


def _block_gaps(env):
    """The gap between each block's farthest-reaching corner and the goal strip."""
    edge = env.half - env.options["goal_depth"]
    gaps = []
    for pos, angle, size in env.block_states():
        c, s = abs(np.cos(angle)), abs(np.sin(angle))
        n = env.goal_normal
        reach = size / 2 * (c * abs(n[0]) + s * abs(n[1])) + size / 2 * (s * abs(n[0]) +
                                                                           c * abs(n[1]))
        gaps.append(edge - (pos @ n + reach))
    return np.array(gaps)


@pytest.mark.parametrize("preset", [None, "book", "small", "coop"])
def test_no_block_starts_touching_the_goal_and_every_layout_places(preset):
    env = hevbook.make_env("push_block", preset=preset)
    for seed in range(60):
        env.reset(seed=seed)  # no RuntimeError: a layout that jams is drawn again whole
        assert (_block_gaps(env) > 0.2).all(), seed


def test_block_goal_gap_puts_blocks_near_the_goal():
    env = hevbook.make_env("push_block", preset="book_gap1")
    gaps = []
    for seed in range(40):
        env.reset(seed=seed)
        gaps.extend(_block_gaps(env))
    gaps = np.array(gaps)
    # the gap is measured from the circle around the block: a square not turned 45 degrees
    # reaches less far, by at most (sqrt 2 - 1) / 2 of its side
    assert (gaps > 0.2).all() and (gaps <= 1.0 + (np.sqrt(2) - 1) / 2 + 1e-6).all()
    with pytest.raises(ValueError, match=r"block_goal_gap=0.1 .*allowed: None or a number"):
        hevbook.make_env("push_block", block_goal_gap=0.1)


def _teleport(env, body, xy, angle=0.0, control=None):
    for b in (body, control):
        if b is not None:
            b.position, b.velocity = tuple(xy), (0.0, 0.0)
    body.angle = angle
    env._world.space.reindex_shapes_for_body(body)


@pytest.mark.parametrize("pushers", [1, 2])
def test_coop_needs_two_agents_to_move_its_size_two_block(pushers):
    """In ``coop`` one agent pushing the size-2 block for 20 decisions leaves it where it was;
    two side by side move it."""
    env = hevbook.make_env("push_block", preset="coop", rotate_arena=False)
    assert env.n_agents == 3
    env.reset(seed=0)
    assert sorted(size for _, _, size in env.block_states()) == [1, 2]
    blocks = {size: body for body, size in env.blocks.values()}
    _teleport(env, blocks[2], (0.0, 0.0))
    _teleport(env, blocks[1], (-5.0, 5.0))
    spots = [(-1.6, 0.52), (-1.6, -0.52)][:pushers] + [(5.0, 5.0), (3.0, 5.0)][:3 - pushers]
    for i, xy in enumerate(spots):
        _teleport(env, env._bodies[i], xy, 0.0, env._controls[i])
    for _ in range(20):
        env.step({a: (np.array([0, 1]) if env.agent_name_mapping[a] < pushers
                      else np.array([0, 0])) for a in env.agents})
    moved = float(blocks[2].position.x)
    if pushers == 1:
        assert abs(moved) < 0.05, moved
    else:
        assert moved > 1.0, moved


@pytest.mark.parametrize("frame", ["world", "ego"])
def test_the_scripted_team_finishes_coop(frame):
    env = hevbook.make_env("push_block", frame=frame, preset="coop", rotate_arena=False)
    result = evaluate_policy(env, heuristic_policy("push_block"), range(6))
    assert result["success"] >= (1.0 if frame == "world" else 0.66), result
    assert result["length"] < env.max_steps, result


@pytest.mark.parametrize("pushers", [1, 2])
def test_shaping_pays_only_for_blocks_that_move_towards_the_goal(pushers):
    """With ``shaping``, the rewards beyond the time penalty are the potential's change: one
    agent pushing the size-2 block towards the goal earns nothing, two earn it."""
    env = hevbook.make_env("push_block", preset="coop", rotate_arena=False, shaping=0.5)
    env.reset(seed=0)
    blocks = {size: body for body, size in env.blocks.values()}
    _teleport(env, blocks[2], (0.0, 0.0))
    _teleport(env, blocks[1], (-5.0, 5.0))
    spots = [(0.52, 1.6), (-0.52, 1.6)][:pushers] + [(5.0, 5.0), (3.0, 5.0)][:3 - pushers]
    for i, xy in enumerate(spots):
        _teleport(env, env._bodies[i], xy, -np.pi / 2, env._controls[i])
    start = env._potential = env.shaping_potential()
    assert 0.0 < start < 0.5
    paid = 0.0
    for _ in range(10):  # push south, towards the goal
        _, rewards, *_ = env.step({a: (np.array([2, 0]) if env.agent_name_mapping[a] < pushers
                                       else np.array([0, 0])) for a in env.agents})
        paid += rewards["agent_0"] - env.time_penalty_per_step
    assert paid == pytest.approx(env.shaping_potential() - start, abs=1e-9)
    if pushers == 1:  # it creeps by at most a few hundredths of a unit (see the coop test)
        assert abs(paid) < 3e-3, paid
    else:
        assert paid > 0.01, paid


def test_shaping_ends_at_its_weight_and_zero_keeps_the_papers_reward():
    rewards = {}
    for shaping in (0.0, 0.5):
        env = hevbook.make_env("push_block", preset="coop", rotate_arena=False, shaping=shaping)
        result = evaluate_policy(env, heuristic_policy("push_block"), [3])
        rewards[shaping] = result["return"]
        assert result["success"] == 1.0
        assert env.shaping_potential() == pytest.approx(shaping)  # every block in
    # the shaped return adds the potential's change: its end (0.5) less its start
    assert 0.0 < rewards[0.5] - rewards[0.0] < 0.5
