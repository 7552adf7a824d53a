"""GridSensor: exact footprint coverage, the three frames, and agreement between them."""

import itertools

import numpy as np
import pytest

import hevbook
from hevbook.sensors.grid import Channel, Footprints, GridSensor


def _box_polygon(center, wh, angle):
    w, h = wh
    c, s = np.cos(angle), np.sin(angle)
    pts = np.array([(-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)])
    return np.asarray(center) + pts @ np.array([[c, s], [-s, c]])


def _polygons_overlap(p, q):
    """Separating-axis test of two convex quadrilaterals (touching does not count)."""
    for poly in (p, q):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            a, b = p @ n, q @ n
            if a.max() <= b.min() + 1e-9 or b.max() <= a.min() + 1e-9:
                return False
    return True


@pytest.mark.parametrize("frame", hevbook.FRAMES)
@pytest.mark.parametrize("backend, windows", [("numpy", False), ("numpy", True), ("numba", None)])
def test_cells_are_set_exactly_where_a_footprint_covers_part_of_them(frame, backend, windows,
                                                                    monkeypatch):
    """Brute-force separating-axis test per cell against the sensor: the compiled kernels, and
    the numpy reference over the whole grid or with the windows of rows that it uses for small
    footprints in large scenes."""
    from hevbook.sensors import grid as grid_module
    monkeypatch.setattr(grid_module, "_WINDOW_MIN_WORK", 0 if windows else 10**9)
    rng = np.random.default_rng(1)
    kinds = ("b", "d")
    sensor = GridSensor(frame, (12, 10), 0.7, [Channel("b", {"b": 1.0}), Channel("d", {"d": 1.0})],
                        kinds, backend=backend)
    for _ in range(8):
        boxes = [("b", tuple(rng.uniform(-4, 4, 2)), tuple(rng.uniform(0.3, 3, 2)),
                  rng.uniform(-3, 3)) for _ in range(3)]
        discs = [("d", tuple(rng.uniform(-4, 4, 2)), rng.uniform(0.2, 2)) for _ in range(2)]
        fp = Footprints.build(kinds, boxes, discs)
        agent = np.array([[*rng.uniform(-2, 2, 2), rng.uniform(-3, 3)]])
        grid = sensor.observe(fp, agent)[0]
        pose = sensor.poses(agent)[0]
        centers = sensor.cell_centers(pose)
        th = pose[2]
        right, up = np.array([np.sin(th), -np.cos(th)]), np.array([np.cos(th), np.sin(th)])
        for r, c in itertools.product(range(12), range(10)):
            cell = _box_polygon(centers[r, c], (0.7, 0.7), th)
            want_box = any(_polygons_overlap(cell, _box_polygon(b[1], b[2], b[3])) for b in boxes)
            want_disc = False
            for _, center, radius in discs:
                d = np.asarray(center) - centers[r, c]
                dx, dy = max(abs(d @ right) - 0.35, 0), max(abs(d @ up) - 0.35, 0)
                want_disc |= np.hypot(dx, dy) < radius
            assert bool(grid[0, r, c]) == want_box, (frame, r, c)
            assert bool(grid[1, r, c]) == want_disc, (frame, r, c)


def test_an_aligned_box_covers_exactly_its_cells():
    sensor = GridSensor("world", (8, 8), 1.0, [Channel("b", {"b": 1.0})], ("b",))
    fp = Footprints.build(("b",), [("b", (0.0, 0.0), (2.0, 2.0), 0.0)])
    grid = sensor.observe(fp, np.zeros((1, 3)))[0, 0]
    assert grid.sum() == 4 and grid[3:5, 3:5].all()  # touching neighbours are not covered


def test_largest_value_wins_where_footprints_of_one_channel_overlap():
    kinds = ("small", "large")
    sensor = GridSensor("world", (8, 8), 1.0, [Channel("b", {"small": 0.25, "large": 1.0})],
                        kinds)
    fp = Footprints.build(kinds, [("large", (0.0, 0.0), (2.0, 2.0), 0.0),
                                  ("small", (0.5, 0.5), (3.0, 3.0), 0.0)])
    grid = sensor.observe(fp, np.zeros((1, 3)))[0, 0]
    assert grid[3:5, 3:5].min() == 1.0 and set(np.unique(grid)) == {0.0, 0.25, 1.0}


def test_ego_grid_is_rotated_with_the_agent():
    kinds = ("b", "agent")
    sensor = GridSensor("ego", (9, 9), 1.0, [Channel("self"), Channel("b", {"b": 1.0})], kinds)
    # a box 3 units north of an agent that faces north is straight ahead: above the centre
    fp = Footprints.build(kinds, [("b", (0.0, 3.0), (1.0, 1.0), 0.0),
                                  ("agent", (0.0, 0.0), (1.0, 1.0), np.pi / 2, 0)])
    north = sensor.observe(fp, np.array([[0.0, 0.0, np.pi / 2]]))[0]
    assert north[1, 1, 4] == 1.0 and north[0, 4, 4] == 1.0
    # facing east, the same box is on the agent's left
    east = sensor.observe(fp, np.array([[0.0, 0.0, 0.0]]))[0]
    assert east[1, 4, 1] == 1.0


def test_ego_forward_puts_the_agent_near_the_rear_edge():
    sensor = GridSensor("ego_forward", (32, 32), 0.8, [Channel("self")], ("agent",))
    fp = Footprints.build(("agent",), [("agent", (2.0, -1.0), (1.0, 1.0), 0.3, 0)])
    grid = sensor.observe(fp, np.array([[2.0, -1.0, 0.3]]))[0, 0]
    rows = np.nonzero(grid.any(axis=1))[0]
    assert rows.min() >= 32 * 0.8 and rows.max() < 32, rows


@pytest.mark.parametrize("name", sorted(hevbook.ENV_NAMES))
@pytest.mark.parametrize("frame", ["ego", "ego_forward"])
def test_ego_grid_equals_world_grid_moved_into_the_agent_pose(name, frame):
    """Sample a fine world grid at each ego cell centre: they agree up to cell rounding."""
    env = hevbook.make_env(name, frame="world")
    env.reset(seed=3)
    world = env.ground_truth_sensor("world")
    ego = env.ground_truth_sensor(frame)
    fp, poses = env.footprints(), env.agent_poses()
    for i in range(env.n_agents):
        w = world.observe(fp, poses, observers=[i])[0]
        e = ego.observe(fp, poses, observers=[i])[0]
        centers = ego.cell_centers(ego.poses(poses[i:i + 1])[0])
        H, W = world.shape
        c = np.floor((centers[..., 0] - world.center[0]) / world.cell_size + W / 2).astype(int)
        r = np.floor(H / 2 - (centers[..., 1] - world.center[1]) / world.cell_size).astype(int)
        inside = (r >= 1) & (r < H - 1) & (c >= 1) & (c < W - 1)
        for ch in range(world.n_channels):
            wc = w[ch] > 0
            # every ego cell that is set has a set world cell within one cell, and vice versa
            near = np.zeros_like(wc)
            for dr, dc in itertools.product((-1, 0, 1), repeat=2):
                near |= np.roll(np.roll(wc, dr, 0), dc, 1)
            ec = e[ch] > 0
            assert not (ec & inside & ~near[r.clip(0, H - 1), c.clip(0, W - 1)]).any(), (name, ch)
            exact = (ec == wc[r.clip(0, H - 1), c.clip(0, W - 1)])[inside]
            assert exact.mean() > 0.97, (name, frame, i, ch, exact.mean())


def test_bad_sensor_arguments_name_the_value():
    with pytest.raises(ValueError, match="unknown frame 'bird'.*allowed"):
        GridSensor("bird", (4, 4), 1.0, [Channel("self")], ("agent",))
    with pytest.raises(ValueError, match="cell_size must be positive, got -1"):
        GridSensor("world", (4, 4), -1, [Channel("self")], ("agent",))
    with pytest.raises(ValueError, match="unknown kind 'blok'"):
        GridSensor("world", (4, 4), 1.0, [Channel("b", {"blok": 1.0})], ("block",))
    with pytest.raises(ValueError, match=r"must be in \(0, 1\], got 2"):
        Channel("b", {"block": 2})
