"""The compiled grid kernels give the numpy reference's grids, bit for bit.

Random scenes of every kind of footprint (long thin walls, tiny boxes, axis-aligned and exact
quarter-turn poses, discs, agents with their indices, footprints off the grid) are drawn with both
backends of :class:`~hevbook.sensors.grid.GridSensor`; then every env is stepped in every frame
with both backends from the same seeds and actions, and their observations, states and
ground-truth grids are compared.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

import hevbook
from hevbook.envs.heuristics import heuristic_policy
from hevbook.sensors import raster_kernels
from hevbook.sensors.grid import Channel, Footprints, GridSensor

KINDS = ("wall", "small", "large", "disc", "agent")
CHANNELS = (Channel("self"), Channel("allies"),
            Channel("thing", {"small": 0.25, "large": 1.0, "disc": 0.5}),
            Channel("wall", {"wall": 1.0}), Channel("agent"))
QUARTERS = np.arange(-4, 5) * (np.pi / 2)


def _angles(rng, n):
    """Random angles, a third of them exact multiples of a quarter turn."""
    a = rng.uniform(-np.pi, np.pi, n)
    exact = rng.random(n) < 1 / 3
    a[exact] = rng.choice(QUARTERS, exact.sum())
    return a


def _random_scene(rng, n_agents, extent):
    """Footprints and agent poses over a square of half side ``extent`` (and a little beyond)."""
    n_box, n_disc = rng.integers(0, 12), rng.integers(0, 8)
    box_kind = rng.choice([0, 1, 2, 4], n_box)
    box_half = np.where(rng.random((n_box, 1)) < 0.3, rng.uniform(0.01, 0.3, (n_box, 2)),
                        rng.uniform(0.2, 4.0, (n_box, 2)))
    box_half[box_kind == 0, 0] = rng.uniform(2 * extent / 3, 2 * extent, (box_kind == 0).sum())
    disc_kind = rng.choice([3, 4], n_disc)
    box_agent = np.where(box_kind == 4, rng.integers(0, n_agents, n_box), -1)
    disc_agent = np.where(disc_kind == 4, rng.integers(0, n_agents, n_disc), -1)
    fp = Footprints(KINDS, rng.uniform(-1.2 * extent, 1.2 * extent, (n_box, 2)), box_half,
                    _angles(rng, n_box), box_kind, box_agent,
                    rng.uniform(-1.2 * extent, 1.2 * extent, (n_disc, 2)),
                    rng.uniform(0.05, 3.0, n_disc), disc_kind, disc_agent)
    poses = np.column_stack([rng.uniform(-extent, extent, (n_agents, 2)), _angles(rng, n_agents)])
    # some footprints centred on a cell corner or edge of an axis-aligned grid
    if n_box:
        fp.box_center[0] = np.round(fp.box_center[0])
    return fp, poses


@pytest.mark.parametrize("frame", hevbook.FRAMES)
@pytest.mark.parametrize("shape, cell", [((32, 32), 0.8), ((32, 64), 1.28), ((12, 10), 1.0)])
def test_random_scenes_give_identical_grids(frame, shape, cell):
    rng = np.random.default_rng(sum(map(ord, frame)) + shape[1])
    kw = dict(center=(0.5, -0.25)) if frame == "world" else {}
    numba_sensor = GridSensor(frame, shape, cell, CHANNELS, KINDS, backend="numba", **kw)
    numpy_sensor = GridSensor(frame, shape, cell, CHANNELS, KINDS, backend="numpy", **kw)
    extent = shape[1] * cell / 2
    grids = 0
    for trial in range(200):
        n_agents = int(rng.integers(1, 7))
        fp, poses = _random_scene(rng, n_agents, extent)
        static, _ = _random_scene(rng, n_agents, extent)
        static.box_kind[static.box_kind == 4] = 0  # the static part holds walls and things
        static.box_agent[:] = -1
        static.disc_kind[:] = 3
        static.disc_agent[:] = -1
        observers = (None if trial % 3 == 0 else
                     rng.choice(n_agents, int(rng.integers(1, n_agents + 1)), replace=False))
        for kwargs in ({}, {"static": static}):
            want = numpy_sensor.observe(fp, poses, observers=observers, **kwargs)
            got = numba_sensor.observe(fp, poses, observers=observers, **kwargs)
            assert got.dtype == np.float32 and got.shape == want.shape
            assert np.array_equal(got, want), (frame, shape, trial, kwargs.keys(),
                                               int((got != want).sum()))
            grids += len(want)
    assert grids > 800


#: the frame options (hevbook.envs.options.frame_options) and Dungeon Escape's has-key channel:
#: each env and frame is also compared with them set, the controller swapped
FRAME_OPTIONS = {"heading_marker": True, "ego_extent": 0.5}
OPTION_CASES = [({}, None), (FRAME_OPTIONS, "mask"), (FRAME_OPTIONS, "finer")]


@pytest.mark.parametrize("name", sorted(hevbook.ENV_NAMES))
@pytest.mark.parametrize("frame", hevbook.FRAMES)
@pytest.mark.parametrize("case", range(len(OPTION_CASES)))
def test_envs_observe_the_same_with_both_backends(name, frame, case):
    """The scripted team (blocks scored, sacrifices, the key carried, pucks placed) and random
    actions, the same actions for both envs; with the frame options, too."""
    options = {"min_pucks": 16, "max_pucks": 16} if name == "planar_construction" else {}
    extra, mode = OPTION_CASES[case]
    if extra:
        options.update(extra, ego_extent_mode=mode,
                       controller="turn" if frame == "world" else "compass")
        if frame == "world":
            options["ego_extent"] = 1.0
        if name == "dungeon_escape":
            options["key_signal"] = "channel"
    envs = {backend: hevbook.make_env(name, frame=frame, grid_backend=backend, **options)
            for backend in ("numba", "numpy")}
    fast, ref = envs["numba"], envs["numpy"]
    rng = np.random.default_rng(7)
    compared, events = 0, set()
    for episode, policy in enumerate((heuristic_policy(name), None)):
        obs = {b: env.reset(seed=episode)[0] for b, env in envs.items()}
        for t in range(120):
            assert obs["numba"].keys() == obs["numpy"].keys()
            for agent, want in obs["numpy"].items():
                assert np.array_equal(obs["numba"][agent], want), (episode, t, agent)
                compared += 1
            if t % 40 == 0:
                assert np.array_equal(fast.state(), ref.state())
                for gt_frame in hevbook.FRAMES:
                    assert np.array_equal(fast.ground_truth(gt_frame, 1),
                                          ref.ground_truth(gt_frame, 1))
                other = "ego" if frame == "world" else "world"
                agent = ref.possible_agents[-1]
                assert np.array_equal(fast.grid_observation(agent, other),
                                      ref.grid_observation(agent, other))
            if not ref.agents:
                break
            if policy is not None:
                actions = policy(ref)
            else:
                actions = {a: (rng.integers(0, 3, 2) if ref.controller == "compass"
                               else int(rng.integers(7))) for a in ref.agents}
            results = {b: env.step(actions) for b, env in envs.items()}
            assert results["numba"][1] == results["numpy"][1]  # rewards
            assert np.array_equal(fast.agent_poses(), ref.agent_poses())
            events.update(e for info in results["numpy"][4].values() for e in info["events"])
            obs = {b: r[0] for b, r in results.items()}
    assert compared > 300 and events, (compared, events)


def test_a_second_process_loads_the_kernels_from_the_cache():
    """``cache=True``: once compiled (here, by this process), a new process loads the kernels
    from numba's cache instead of compiling them again."""
    raster_kernels.warm_up()
    code = ("from hevbook.sensors import raster_kernels as k; k.warm_up(); "
            "s = k.observe_grids.stats; print(len(s.cache_hits), len(s.cache_misses))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=dict(os.environ, NUMBA_DISABLE_JIT="0"))
    hits, misses = map(int, out.stdout.split())
    assert hits == 1 and misses == 0, out


def test_packed_footprints_keep_every_field():
    fp = Footprints.build(KINDS, [("large", (1.0, 2.0), (3.0, 4.0), 0.5),
                                  ("agent", (0.0, -1.0), (1.0, 1.0), 0.25, 2)],
                          [("disc", (5.0, 6.0), 0.75), ("agent", (7.0, 8.0), 1.5, 1)])
    boxes, discs = fp.packed()
    assert boxes.tolist() == [[1.0, 2.0, 0.5, 1.5, 2.0, 2.0, -1.0],
                              [0.0, -1.0, 0.25, 0.5, 0.5, 4.0, 2.0]]
    assert discs.tolist() == [[5.0, 6.0, 0.75, 3.0, -1.0], [7.0, 8.0, 1.5, 4.0, 1.0]]
    assert raster_kernels.BOX_COLUMNS == 7 and raster_kernels.DISC_COLUMNS == 5


def test_bad_backend_and_bad_input_name_the_value():
    with pytest.raises(ValueError, match="unknown backend 'cuda'.*allowed"):
        GridSensor("world", (4, 4), 1.0, CHANNELS, KINDS, backend="cuda")
    with pytest.raises(ValueError, match="unknown grid_backend 'cuda'.*allowed"):
        hevbook.make_env("push_block", grid_backend="cuda")
    sensor = GridSensor("ego", (4, 4), 1.0, CHANNELS, KINDS)
    fp = Footprints.build(KINDS, [("small", (0.0, 0.0), (1.0, 1.0), 0.0)])
    with pytest.raises(ValueError, match=r"observers must be agent indices in \[0, 1\], got \[2\]"):
        sensor.observe(fp, np.zeros((2, 3)), observers=[2])
    bad = Footprints(KINDS, np.zeros((1, 2)), np.ones((1, 2)), np.zeros(1), np.array([9]),
                     np.array([-1]))
    with pytest.raises(ValueError, match=r"kind indices must be in \[0, 4\], got \[9\]"):
        sensor.observe(bad, np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"packed boxes must be \(N, 7\)"):
        sensor.observe_packed(np.zeros((1, 5)), np.zeros((0, 5)), np.zeros((1, 3)))
