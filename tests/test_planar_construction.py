"""Planar Construction: the stadium, start states, placement latching, colours and the heuristic."""

import re

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import hevbook
from hevbook.envs import planar_construction as pc
from hevbook.envs.heuristics import heuristic_policy
from hevbook.envs.rollout import RandomPolicy, evaluate_policy
from hevbook.sim.world import CT_PUCK, PhysicsWorld

NOOP = np.array([0, 0])


def _noop(env):
    return {a: NOOP for a in env.agents}


def _inside_convex(poly, points):
    """Which points lie strictly inside a counter-clockwise convex polygon."""
    edges = np.roll(poly, -1, axis=0) - poly
    rel = points[:, None, :] - poly[None]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    return (cross > 1e-9).all(axis=1)


@pytest.mark.parametrize("frame", hevbook.FRAMES)
def test_pettingzoo_parallel_api_and_seeding(frame):
    parallel_api_test(hevbook.make_env("planar_construction", frame=frame), num_cycles=200)
    parallel_seed_test(lambda: hevbook.make_env("planar_construction", frame=frame))


def test_spaces_and_grids_follow_the_paper():
    env = hevbook.make_env("planar_construction")
    env.reset(seed=0)
    assert env.observation_space("agent_0").shape == (5, 32, 64)
    assert env.sensor.channel_names == ("target", "puck", "self", "allies", "wall")
    assert env.state().shape == env.state_space.shape == (4, 32, 64)
    assert env.ground_truth().shape == (2, 64, 128)
    assert len(env.possible_agents) == 6
    for frame in ("ego", "ego_forward"):
        assert hevbook.make_env("planar_construction", frame=frame).observation_space(
            "agent_0").shape == (5, 32, 64)
    # the 64 columns run east-west; the grid margin lets the straight walls show at the edges
    wall = env.observe("agent_0")[4]
    assert wall[0, 20:44].all() and wall[31, 20:44].all() and not wall[1:31, 20:44].any()
    assert wall[16, :2].sum() == 0 and wall[16, 2:5].any() and wall[16, 59:62].any()


def test_the_puck_count_is_uniform_in_its_range_and_targets_are_half_as_many_again():
    env = hevbook.make_env("planar_construction", min_pucks=3, max_pucks=6)
    counts = set()
    for seed in range(60):
        env.reset(seed=seed)
        counts.add(env.n_pucks)
        assert env.n_targets == int(np.floor(1.5 * env.n_pucks + 0.5)) == len(env.targets)
        assert len(env.puck_positions()) == env.n_pucks
    assert counts == {3, 4, 5, 6}
    env = hevbook.make_env("planar_construction")
    for seed in range(100):
        env.reset(seed=seed)
        assert 2 <= env.n_pucks <= 16


@pytest.mark.parametrize("preset", [None, "small", "stage0", "stage3"])
def test_start_states_follow_the_rules(preset):
    env = hevbook.make_env("planar_construction", preset=preset)
    for seed in range(25):
        env.reset(seed=seed)
        pucks, targets = env.puck_positions(), env.targets
        agents = env.agent_poses()[:, :2]
        gaps = np.linalg.norm(pucks[:, None] - targets[None], axis=2)
        assert gaps.min() > env.distance_threshold, (seed, gaps.min())
        centers = np.concatenate([pucks, agents])
        radii = np.concatenate([np.full(len(pucks), pc.PUCK_RADIUS),
                                np.full(len(agents), pc.AGENT_RADIUS)])
        d = np.linalg.norm(centers[:, None] - centers[None], axis=2)
        np.fill_diagonal(d, np.inf)
        assert (d >= radii[:, None] + radii[None] + pc.SPAWN_GAP - 1e-9).all(), seed
        assert (pc.stadium_signed_distance(agents) <= -pc.AGENT_RADIUS).all()
        assert (pc.stadium_signed_distance(pucks) <= -pc.OBJECT_MARGIN).all()
        assert (pc.stadium_signed_distance(targets) <= -pc.OBJECT_MARGIN).all()
        assert not env.placed.any()


def _clear_target(env):
    """A target with no agent or other puck within reach of a puck put on it."""
    agents = env.agent_poses()[:, :2]
    for t in env.targets:
        if np.linalg.norm(agents - t, axis=1).min() > 4.0:
            return t
    raise AssertionError("no target clear of the agents")


def test_a_puck_near_a_target_is_placed_once_and_stays_in_play():
    env = hevbook.make_env("planar_construction", min_pucks=4, max_pucks=4)
    env.reset(seed=3)
    target = _clear_target(env)
    puck = env._pucks[0]
    puck.position = tuple(target + np.array([env.distance_threshold - 0.5, 0.0]))
    _, rewards, terms, truncs, infos = env.step(_noop(env))
    assert rewards["agent_0"] == pytest.approx(12.0 / 4 - 1.0 / env.max_steps)
    assert infos["agent_0"]["events"] == ["puck_placed"]
    assert env.placed.tolist() == [True, False, False, False]
    assert not any(terms.values()) and not any(truncs.values())
    # it stays on the floor, shown at half value in the puck channel
    assert puck in env._world.space.bodies
    assert env.observe("agent_0")[1].max() == 1.0  # unplaced pucks
    assert 0.5 in np.unique(env.observe("agent_0")[1])
    # leaving and coming back scores nothing more
    puck.position = (0.0, 0.0)  # anywhere else
    env.step(_noop(env))
    puck.position = tuple(target)
    _, rewards, *_ = env.step(_noop(env))
    assert rewards["agent_0"] == pytest.approx(-1.0 / env.max_steps)
    assert env.placed.sum() == 1


def test_placing_every_puck_terminates_and_the_limit_truncates():
    env = hevbook.make_env("planar_construction", min_pucks=1, max_pucks=1)
    env.reset(seed=0)
    env._pucks[0].position = tuple(_clear_target(env))
    _, rewards, terms, truncs, _ = env.step(_noop(env))
    assert rewards["agent_0"] == pytest.approx(12.0 - 1.0 / env.max_steps)
    assert all(terms.values()) and not any(truncs.values()) and env.agents == [] and env.success
    env = hevbook.make_env("planar_construction", max_steps=50)
    result = evaluate_policy(env, lambda e, o: _noop(e), [0])
    assert result["return"] == pytest.approx(-1.0) and result["length"] == 50
    assert result["success"] == 0.0


def test_shaping_pays_puck_progress_and_sums_to_the_change_of_its_potential():
    env = hevbook.make_env("planar_construction", min_pucks=2, max_pucks=2, shaping=0.5)
    plain = hevbook.make_env("planar_construction", min_pucks=2, max_pucks=2)
    env.reset(seed=4)
    plain.reset(seed=4)
    assert env.shaping_potential() < 0.0 and plain.shaping_potential() == 0.0
    target = env.nearest_targets()[0]
    start = env.puck_positions()[0]
    gap = np.linalg.norm(start - target) - env.distance_threshold
    # puck 0 moved 2 u straight towards its target: 0.5 x (12 / 2) x 2 / 10 = 0.6
    step = 2.0 * (target - start) / np.linalg.norm(target - start)
    env._pucks[0].position = tuple(start + step)
    _, rewards, *_ = env.step(_noop(env))
    progress = 0.5 * 12.0 / 2 * 2.0 / pc.SHAPING_DISTANCE
    assert rewards["agent_0"] == pytest.approx(progress - 1.0 / env.max_steps, abs=1e-3)
    # pushed back where it was: the gain is returned
    env._pucks[0].position = tuple(start)
    _, rewards, *_ = env.step(_noop(env))
    assert rewards["agent_0"] == pytest.approx(-progress - 1.0 / env.max_steps, abs=1e-3)
    # placed: the placement reward and the rest of the puck's potential
    env._pucks[0].position = tuple(target)
    _, rewards, _, _, infos = env.step(_noop(env))
    assert infos["agent_0"]["events"] == ["puck_placed"]
    rest = 0.5 * 12.0 / 2 * gap / pc.SHAPING_DISTANCE
    assert rewards["agent_0"] == pytest.approx(6.0 + rest - 1.0 / env.max_steps, abs=1e-3)
    # the same episodes, only the rewards differ
    shaped, plain = (hevbook.make_env("planar_construction", preset="book", shaping=s)
                     for s in (0.5, 0.0))
    for e in (shaped, plain):
        e.reset(seed=11)
    assert np.array_equal(shaped.puck_positions(), plain.puck_positions())
    assert hevbook.make_env("planar_construction", preset="book").shaping == 0.5


def test_there_is_no_arena_rotation_option():
    with pytest.raises(ValueError, match=r"unknown option 'rotate_arena' for "
                                         r"planar_construction; allowed: \["):
        hevbook.make_env("planar_construction", rotate_arena=False)


@pytest.mark.parametrize("options, shown", [
    ({"distance_threshold": 0.5}, r"distance_threshold=0.5 .*allowed: a number in \[1.0, 32.0\]"),
    ({"min_pucks": 0}, r"min_pucks=0 .*allowed: an integer in \[1, 16\]"),
    ({"max_pucks": 17}, r"max_pucks=17 .*allowed: an integer in \[1, 16\]"),
    ({"n_agents": 9}, r"n_agents=9 .*allowed: an integer in \[1, 8\]"),
    ({"randomize_colors": "yes"}, r"randomize_colors='yes' .*allowed: True or False"),
    ({"max_steps": 0}, r"max_steps=0 .*allowed: an integer in \[1, 100000\]"),
    ({"shaping": -0.1}, r"shaping=-0.1 .*allowed: a number in \[0.0, 1.0\]"),
    ({"min_pucks": 5, "max_pucks": 3}, r"min_pucks=5 is larger than max_pucks=3"),
    ({"randomize_colors": True, "color_hues": (300, 400)}, r"color_hues=\(300, 400\) .*allowed: "
     r"None or a pair \(lo, hi\) of hues in degrees with 0 <= lo < hi <= 360"),
    ({"color_hues": (0, 300)}, r"color_hues=\(0, 300\) needs randomize_colors=True"),
])
def test_bad_options_are_refused_naming_the_value(options, shown):
    with pytest.raises(ValueError, match=shown):
        hevbook.make_env("planar_construction", **options)


def test_curriculum_runs_from_easy_to_the_paper():
    stages = [pc.curriculum(k) for k in range(len(pc.CURRICULUM))]
    assert stages[0] == {"min_pucks": 1, "max_pucks": 2, "distance_threshold": 32.0}
    assert stages[-1] == {"min_pucks": 8, "max_pucks": 16, "distance_threshold": 4.0}
    thresholds = [s["distance_threshold"] for s in stages]
    assert thresholds == sorted(thresholds, reverse=True)
    for k, stage in enumerate(stages):
        env = hevbook.make_env("planar_construction", **stage)
        env.reset(seed=k)
        assert env.options == hevbook.make_env("planar_construction",
                                               preset=f"stage{k}").options
    with pytest.raises(ValueError, match=re.escape("unknown curriculum stage 4; allowed: an "
                                                   "integer in [0, 3]")):
        pc.curriculum(4)


def _colours(env, steps):
    out = [env.piece_colors.copy()]
    for _ in range(steps):
        env.step(_noop(env))
        out.append(env.piece_colors.copy())
    return np.array(out)


def test_piece_colours_change_every_step_only_when_randomised_and_are_reproducible():
    fixed = hevbook.make_env("planar_construction")
    fixed.reset(seed=1)
    assert fixed.piece_colors.shape == (6, 3) and fixed.piece_colors.dtype == np.uint8
    assert (_colours(fixed, 5) == pc.PIECE_COLORS).all()

    def run(seed):
        env = hevbook.make_env("planar_construction", randomize_colors=True)
        env.reset(seed=seed)
        return env, _colours(env, 5)

    env_a, a = run(1)
    _, b = run(1)
    _, c = run(2)
    assert a.shape == (6, 6, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert all(not np.array_equal(a[k], a[k + 1]) for k in range(5))
    # colours do not disturb the layouts: the same seed lays out the same episode
    assert np.array_equal(env_a.targets, fixed.targets)
    env_a.reset()
    fixed.reset()
    assert np.array_equal(env_a.targets, fixed.targets)


def _hues(colors):
    import colorsys

    rgb = np.asarray(colors, dtype=np.float64).reshape(-1, 3) / 255.0
    return np.array([360.0 * colorsys.rgb_to_hsv(*c)[0] for c in rgb])


def test_hue_bands_split_the_random_colours_and_leave_the_layouts_alone():
    def colours(hues, seed=3):
        env = hevbook.make_env("planar_construction", randomize_colors=True, color_hues=hues)
        env.reset(seed=seed)
        return env, _colours(env, 30)

    env_train, train = colours((0, 300))
    env_held, held = colours((300, 360))
    # one degree of slack: the colours are rounded to 8 bits a channel (and 359.9 is 0)
    held_hues = _hues(held)
    assert (_hues(train) < 301).all() and ((held_hues > 299) | (held_hues < 1)).all()
    assert _hues(train).max() - _hues(train).min() > 200  # the band is covered, not one hue
    assert np.array_equal(colours((300, 360))[1], held)  # seeded
    sv = np.asarray(held, dtype=np.float64) / 255.0
    assert (sv.max(axis=-1) >= pc.COLOR_MIN_SV - 0.01).all()  # value: never near-black
    assert np.array_equal(env_train.targets, env_held.targets)
    assert np.array_equal(pc.hsv_to_rgb(np.array([0.0, 120.0, 240.0]), np.ones(3), np.ones(3)),
                          [[255, 0, 0], [0, 255, 0], [0, 0, 255]])


def test_pieces_tile_the_stadium():
    env = hevbook.make_env("planar_construction")
    assert tuple(p.name for p in env.pieces) == pc.PIECES
    assert [p.kind for p in env.pieces] == ["wall"] * 4 + ["floor"] * 2
    assert [len(p.polygons) for p in env.pieces] == [1, 1, 16, 16, 1, 1]
    rng = np.random.default_rng(0)
    points = rng.uniform((-36.0, -21.0), (36.0, 21.0), size=(20000, 2))
    sd = pc.stadium_signed_distance(points)
    in_floor = sum(_inside_convex(p.polygons[0], points).astype(int) for p in env.pieces[4:])
    in_wall = sum(_inside_convex(poly, points).astype(int)
                  for p in env.pieces[:4] for poly in p.polygons)
    assert (in_floor[sd < -0.01] == 1).all()  # every interior point is in exactly one half
    assert not in_wall[sd < -0.01].any()  # the walls lie outside the interior
    assert not (in_floor > 0)[sd > 0.11].any()  # the cap polygon bulges less than 0.11
    assert ((in_floor > 0) | (in_wall > 0))[sd < 0.9].all()  # walls and floor leave no gap


def test_random_soak_keeps_everything_inside_the_stadium():
    env = hevbook.make_env("planar_construction")
    obs, _ = env.reset(seed=0)
    policy = RandomPolicy(0)
    for t in range(3000):
        if not env.agents:
            obs, _ = env.reset(seed=t)
        obs, rewards, *_ = env.step(policy(env, obs))
        for o in obs.values():
            assert np.isfinite(o).all() and o.min() >= 0.0 and o.max() <= 1.0
        if t % 25 == 0:
            depth = pc.stadium_signed_distance(
                np.concatenate([env.puck_positions(), env.agent_poses()[:, :2]]))
            # radius 1.5 each; the wall polygon bulges up to 0.1 beyond the circle
            assert depth.max() <= -1.5 + 0.2, (t, depth.max())
        assert all(np.isfinite(r) for r in rewards.values())


def test_agents_run_at_their_speed_and_released_pucks_stop_soon():
    world = PhysicsWorld()
    _, control = world.add_agent("disc", pc.AGENT_RADIUS, pc.AGENT_MASS, pc.AGENT_PUSH,
                                 (0.0, 0.0), 0.0)
    agent = next(b for b in world.space.bodies if b.shapes)
    control.velocity = (pc.AGENT_SPEED, 0.0)
    world.step()  # one decision
    assert agent.velocity.x == pytest.approx(pc.AGENT_SPEED, rel=0.05)
    puck = world.add_sliding_body("disc", pc.PUCK_RADIUS, pc.PUCK_MASS, (10.0, 0.0), 0.0,
                                  friction_force=pc.PUCK_FRICTION_FORCE,
                                  friction_torque=pc.PUCK_FRICTION_TORQUE,
                                  collision_type=CT_PUCK)
    puck.velocity = (pc.AGENT_SPEED, 0.0)
    world.step(substeps=100)
    assert abs(puck.velocity.x) < 1e-6 and 0.5 < puck.position.x - 10.0 < 1.0


def test_agent_vectors_follow_the_authors_layout():
    env = hevbook.make_env("planar_construction", frame="ego")
    env.reset(seed=0)
    env.step({a: 1 for a in env.agents})  # forward
    v = env.agent_vectors()
    assert v.shape == (6, 4) and np.isfinite(v).all()
    assert np.allclose(v[:, 0], 0.0, atol=0.05) and (v[:, 1] > 0.5).all()  # moving forward
    assert (v[:, 2] > 0).all() and (np.abs(v[:, 3]) <= 1.0).all()


def test_heuristic_team_beats_random_agents():
    env = hevbook.make_env("planar_construction")
    heuristic = evaluate_policy(env, heuristic_policy("planar_construction"), range(3))
    random = evaluate_policy(env, RandomPolicy(0), range(3))
    assert heuristic["return"] > random["return"] + 5.0, (heuristic, random)


@pytest.mark.parametrize("frame", ["world", "ego"])
def test_the_scripted_team_finishes_few_pucks_well_inside_the_limit(frame):
    """``few_pucks``: episodes that end, so that episode length can compare frames."""
    env = hevbook.make_env("planar_construction", frame=frame, preset="few_pucks")
    assert (env.options["min_pucks"], env.options["max_pucks"]) == (1, 2)
    result = evaluate_policy(env, heuristic_policy("planar_construction"), range(6))
    assert result["success"] == 1.0 and result["length"] < env.max_steps / 2, result
