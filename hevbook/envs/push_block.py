"""Cooperative Push Block: three agents push blocks of three sizes into a goal strip.

===================  ==========================================================================
Import               ``hevbook.make_env("push_block", frame=...)``
Agents               3 (``agent_0`` .. ``agent_2``), 1 x 1 boxes
Action space         ``world``: ``MultiDiscrete([3, 3])``; ``ego``, ``ego_forward``: ``Discrete(7)``
Observation          ``Box(0, 1, (5, 32, 32), float32)``: self, allies, block (size / 3), goal,
                     wall; cells of 0.8 (the arena plus a margin; ``grid_cells`` a side)
State                ``Box(0, 1, (4, 32, 32), float32)``: agent, block, goal, wall (world frame)
Ground truth         agent, goal, block at 64 x 64 cells of 0.4 (:ref:`design notes <design-grid-sensors>`)
===================  ==========================================================================

**Task** (:ref:`design notes <design-push-block>`; Cohen et al. 2022). A 25 x 25 arena with a goal
strip 4.3
deep along one whole wall. Six blocks, two each of size 1, 2 and 3 (masses 10, 100, 150), spawn
with the three agents in the central 12.5 x 12.5 square, each clear of the others, at random
headings. With ``rotate_arena`` (the default) the goal wall is drawn at random each reset; without
it, the goal is always south, as in the paper's world-centric scenes.

**A block of size k needs k agents.** Floor friction on a block of size k is
``(k - 1/2) x`` the push of one agent (see :mod:`hevbook.sim.world`): k - 1 agents pushing
together do not move it at all, k agents accelerate it at about 1 u/s^2 up to the agents' speed.

**Rewards.** The moment a block touches the goal strip it is removed and the team gets its size
as group reward (+1, +2, +3; 12 in all). Every decision costs ``0.5 / max_steps``, so a full
episode of doing nothing scores -0.5. Every agent's reward is the group reward.
With ``shaping`` s > 0 (design; 0, the paper's reward, by default) each decision also pays the
change of a potential that counts how far the blocks have come:
``s * sum_k size_k (1 - min(g_k, D) / D) / sum_k size_k`` over the episode's blocks, with g_k
the gap between block k and the goal strip (0 once it is in) and D = ``SHAPING_DISTANCE``, a
third of the arena's side. Over an episode these rewards sum to the potential's change from
start to end, at most s, so they cannot be farmed (potential-based shaping, Ng, Harada and
Russell 1999); a block that one agent cannot move earns nothing until enough agents push it.

**Termination and truncation.** The episode terminates when every block is in; it is truncated
after ``max_steps`` decisions (1,000 = 5,000 physics steps, the stock limit).

**Options** (``make_env`` keywords; defaults are the paper's): see :data:`OPTIONS`.
Presets: ``small``, ``book`` and its curriculum stages ``book_gap1`` and ``book_gap2.5``,
``tiny``, ``coop`` (3 agents, a size-2 and a size-1 block: a task that needs two agents to
push together) and its curriculum's first stage ``coop_warmup``: see :data:`PRESETS`.

Version history: v0 (hevbook 0.1.0).
"""

from __future__ import annotations

import math

import numpy as np

from ..sensors.grid import Channel, Footprints
from ..sim.world import CT_BLOCK, CT_GOAL, SUBSTEPS, rotated_box, rotation, square_walls
from .base import ArenaEnv
from .options import Option, camera_options, float_in, frame_options, int_in, is_bool

ARENA_SIZE = 25.0  # side of the square arena (design notes: Cooperative Push Block)
GOAL_DEPTH = 4.3  # depth of the goal strip along one wall
WALL_THICKNESS = 1.0  # design: thick enough that nothing tunnels through at these speeds
BLOCK_SIZES = (1, 2, 3)
BLOCK_MASS = {1: 10.0, 2: 100.0, 3: 150.0}  # design notes: Cooperative Push Block
AGENT_PUSH = ArenaEnv.AGENT_PUSH  # N; the cube agent's push, the unit of block friction
#: floor friction of a size-k block in units of one agent's push: k - 1 agents cannot move it.
BLOCK_FRICTION_IN_PUSHES = {k: k - 0.5 for k in BLOCK_SIZES}
BLOCK_HEIGHT = 0.75  # for the cameras (design notes: Cooperative Push Block)
WALL_HEIGHT = 1.5  # design: above the 1.35 camera, so the walls meet the sky in every view
AGENT_HEIGHT = 1.0  # a 1 x 1 x 1 cube (design notes: Agents and controllers)
SPAWN_CLEARANCE = 1.5  # half side of the clearance box (3 x 3) around a spawn point
GOAL_CLEARANCE = 0.25  # design: the least gap between a new block's corners and the goal strip
RL_CELLS = 32
GT_CELLS = 64
GRID_MARGIN = 1.024  # grids cover the arena plus 2.4 % so the walls show at the edges
_NO_DISCS = np.zeros((0, 5))  # Push Block has no disc footprints
#: design: with ``shaping``, the gap to the goal (as a share of the arena's side) beyond which a
#: block's progress earns nothing (module docstring, **Rewards**)
SHAPING_DISTANCE = 1 / 3


def _block_counts(x):
    if (not isinstance(x, (tuple, list)) or len(x) != 3
            or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= 4
                   for n in x) or sum(x) < 1):
        return "three integers (blocks of size 1, 2, 3), each in [0, 4], at least one block"
    return None


def _frictions(x):
    if (not isinstance(x, (tuple, list)) or len(x) != 3
            or any(isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 <= f <= 5
                   for f in x)):
        return "three numbers (blocks of size 1, 2, 3), each in [0, 5] agent pushes"
    return None


def _gap(x):
    if x is None:
        return None
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not GOAL_CLEARANCE <= x <= 20:
        return f"None or a number in [{GOAL_CLEARANCE}, 20]"
    return None


OPTIONS = {
    "n_agents": Option(3, int_in(1, 6), "number of agents"),
    "block_counts": Option((2, 2, 2), _block_counts, "blocks of size 1, 2 and 3"),
    "arena_size": Option(ARENA_SIZE, float_in(12.0, 50.0), "side of the square arena"),
    "goal_depth": Option(GOAL_DEPTH, float_in(1.0, 8.0), "depth of the goal strip"),
    "max_steps": Option(1000, int_in(1, 100_000), "decisions before truncation"),
    "shaping": Option(0.0, float_in(0.0, 1.0),
                      "weight of the potential-based progress reward (0: the paper's reward)"),
    "rotate_arena": Option(True, is_bool, "put the goal on a random wall at each reset"),
    "grid_cells": Option(RL_CELLS, int_in(8, 128), "cells a side of the agents' grids"),
    "block_friction": Option(tuple(BLOCK_FRICTION_IN_PUSHES[k] for k in BLOCK_SIZES), _frictions,
                             "floor friction of blocks of size 1, 2 and 3 in agent pushes "
                             "(k - 1/2: k - 1 agents cannot move a size-k block)"),
    "block_goal_gap": Option(None, _gap, "blocks spawn with the circle around each at most this "
                             "far from the goal (None: anywhere in the spawn square); for "
                             "curricula"),
    # two cameras per agent, yawed left and right (design notes: Cameras)
    **camera_options((33.0, -33.0)),
    # controller, ego extent, heading markers and channels (hevbook.envs.options.frame_options)
    **frame_options(),
}

#: Named presets: smaller versions of the same task for the training chapters.
PRESETS = {
    # A 15 x 15 arena (goal 3 deep) with one block each of sizes 1 and 2: the blocks start close
    # to the goal, an episode is short, and cooperation (the size-2 block) is still needed.
    "small": {"arena_size": 15.0, "goal_depth": 3.0, "block_counts": (1, 1, 0), "max_steps": 300},
    # The training chapter's task, sized so that a team learns it on a laptop CPU in minutes:
    # a 13 x 13 arena (the smallest that fits four objects' spawn clearances), 2 agents, two
    # size-1 blocks, 200 decisions. Random agents almost never deliver a block here.
    "book": {"arena_size": 13.0, "goal_depth": 3.0, "n_agents": 2, "block_counts": (2, 0, 0),
             "max_steps": 200},
    # The book task with the blocks starting at most 1 (or 2.5) from the goal: the stages of
    # the book's curriculum, where a push towards the goal pays off often enough to be learned.
    **{f"book_gap{g:g}": {"arena_size": 13.0, "goal_depth": 3.0, "n_agents": 2,
                          "block_counts": (2, 0, 0), "max_steps": 200, "block_goal_gap": g}
       for g in (1.0, 2.5)},
    # The smallest task that is still a team task, for a training test that must finish in a
    # minute: a 12 x 12 arena, 2 agents, one size-1 block at most 1 from the goal, 50 decisions.
    "tiny": {"arena_size": 12.0, "goal_depth": 3.0, "n_agents": 2, "block_counts": (1, 0, 0),
             "max_steps": 50, "block_goal_gap": 1.0},
    # A task that needs cooperation, for the fair Table 3: 3 agents, a size-2 block (two of
    # them must push it together) and a size-1 block, both at most 1 from the goal, in a
    # 15 x 15 arena (the smallest that fits five objects' spawn clearances), 150 decisions.
    # The scripted team finishes it (arena fixed, seeds 0-29): 30 of 30 in 46.0 decisions on
    # average with the compass controller, 26 of 30 in 86.8 with the turning one; a random team
    # finished none of 60. With the blocks at most 2.5 from the goal, a world-frame team after
    # the warm-up below (seed 0, shaping 0.5) reached a training success of 0.26 in 3 M agent
    # steps; at most 1 from it, 0.27 in 1.2 M.
    "coop": {"arena_size": 15.0, "goal_depth": 3.0, "n_agents": 3, "block_counts": (1, 1, 0),
             "max_steps": 150, "block_goal_gap": 1.0},
    # The warm-up stage of ``coop``'s curriculum: the same arena and team with its size-1 block
    # alone, at most 1 from the goal. A random team delivers no size-2 block in ``coop`` (0 of
    # 60 episodes, arena fixed) and so gives a learner nothing to start from; here it finishes
    # 3 of 100, about as often as in ``tiny`` (2 of 60). With it (and shaping=0.5) a world-frame
    # team (seed 0, arena fixed) was promoted to ``coop`` after 691 k agent steps.
    "coop_warmup": {"arena_size": 15.0, "goal_depth": 3.0, "n_agents": 3,
                    "block_counts": (1, 0, 0), "max_steps": 150, "block_goal_gap": 1.0},
}


class PushBlockEnv(ArenaEnv):
    __doc__ = __doc__
    NAME = "push_block"
    OPTIONS = OPTIONS
    PRESETS = PRESETS
    KINDS = ("wall", "goal", "block1", "block2", "block3", "agent")
    DELIVERY_EVENTS = ("block1_in_goal", "block2_in_goal", "block3_in_goal")
    RL_CHANNELS = (Channel("self"), Channel("allies"),
                   Channel("block", {"block1": 1 / 3, "block2": 2 / 3, "block3": 1.0}),
                   Channel("goal", {"goal": 1.0}), Channel("wall", {"wall": 1.0}))
    GT_CHANNELS = (Channel("agent"), Channel("goal", {"goal": 1.0}),
                   Channel("block", {"block1": 1.0, "block2": 1.0, "block3": 1.0}))
    RL_GRID = (RL_CELLS, RL_CELLS)
    GT_GRID = (GT_CELLS, GT_CELLS)
    KIND_HEIGHTS = {"wall": WALL_HEIGHT, "goal": 0.0, "block1": BLOCK_HEIGHT,
                    "block2": BLOCK_HEIGHT, "block3": BLOCK_HEIGHT, "agent": AGENT_HEIGHT}

    @classmethod
    def _check_option_relations(cls, o):
        n_objects = o["n_agents"] + sum(o["block_counts"])
        spawn = o["arena_size"] / 2
        # each object needs about a 3 x 3 clear box inside the spawn square
        if n_objects * (2 * SPAWN_CLEARANCE) ** 2 > 0.9 * spawn ** 2:
            raise ValueError(f"{n_objects} agents and blocks do not fit the spawn square of an "
                             f"arena_size={o['arena_size']!r} arena; allowed: fewer objects or "
                             f"a larger arena")
        if o["goal_depth"] > o["arena_size"] / 4:
            raise ValueError(f"option goal_depth={o['goal_depth']!r} is out of range; allowed: "
                             f"at most a quarter of arena_size ({o['arena_size'] / 4})")

    def _configure(self):
        o = self.options
        self.n_agents = o["n_agents"]
        self.half = o["arena_size"] / 2
        self.max_steps = o["max_steps"]
        self.time_penalty_per_step = -0.5 / self.max_steps
        self.shaping = float(o["shaping"])
        self.RL_GRID = (o["grid_cells"], o["grid_cells"])
        self.rl_cell_size = o["arena_size"] * GRID_MARGIN / o["grid_cells"]
        self.gt_cell_size = o["arena_size"] * GRID_MARGIN / GT_CELLS

    # -- layout -----------------------------------------------------------------------------
    def _build(self, rng):
        world, o = self._world, self.options
        half, depth = self.half, o["goal_depth"]
        self.quarter_turns = int(rng.integers(4)) if o["rotate_arena"] else 0
        rot = rotation(self.quarter_turns)
        self.goal_normal = rot @ np.array([0.0, -1.0])  # points from the arena into the goal
        # Walls and goal strip in the canonical layout (goal south), then rotated.
        t = WALL_THICKNESS
        self.walls = [rotated_box(c, wh, self.quarter_turns) for c, wh in square_walls(half, t)]
        for c, wh in self.walls:
            world.add_static_box(c, wh)
        self.goal = rotated_box((0.0, -half + depth / 2), (2 * half, depth), self.quarter_turns)
        world.add_static_box(*self.goal, collision_type=CT_GOAL, sensor=True)
        world.record_contacts("block_in_goal", CT_BLOCK, CT_GOAL, solid=False)
        # Spawn blocks (largest first, they are the hardest to place) and agents.
        sizes = [k for k in BLOCK_SIZES[::-1] for _ in range(o["block_counts"][k - 1])]
        radii = [max(SPAWN_CLEARANCE, k / 2 * math.sqrt(2)) for k in sizes]
        radii += [SPAWN_CLEARANCE] * self.n_agents
        # a block never starts touching the goal: its corners stay GOAL_CLEARANCE short of it
        limits = [half - depth - k / 2 * math.sqrt(2) - GOAL_CLEARANCE for k in sizes]
        limits += [math.inf] * self.n_agents
        gap = o["block_goal_gap"]
        bands = [(lim - (gap - GOAL_CLEARANCE), lim) if gap is not None else None
                 for lim in limits[:len(sizes)]] + [None] * self.n_agents
        centers = self._spawn_points(rng, radii, half / 2, self.goal_normal, limits, bands)
        self.blocks = {}  # shape -> (body, size)
        self._block_arrays = None
        for (x, y), size in zip(centers, sizes):
            body = world.add_sliding_body(
                "box", float(size), BLOCK_MASS[size], (x, y), float(rng.uniform(0, 2 * np.pi)),
                friction_force=o["block_friction"][size - 1] * AGENT_PUSH,
                friction_torque=o["block_friction"][size - 1] * AGENT_PUSH * size / 3,
                collision_type=CT_BLOCK)
            self.blocks[next(iter(body.shapes))] = (body, size)
        self._sizes_total, self._sizes_in = float(sum(sizes)), 0.0
        self._potential = self.shaping_potential()
        for i, (x, y) in enumerate(centers[len(sizes):]):
            body, control = world.add_agent("box", self.AGENT_SIZE, self.AGENT_MASS,
                                            self.AGENT_PUSH, (x, y),
                                            float(rng.uniform(-np.pi, np.pi)))
            self._bodies[i], self._controls[i] = body, control

    @staticmethod
    def _spawn_points(rng, radii, half_square, normal, limits, bands, tries=500, layouts=200):
        """Centres in ``[-half_square, half_square]^2``, each clear of the others (Chebyshev
        distance at least the sum of their clearance radii) and each at most ``limits[i]``
        along ``normal`` (towards the goal); an object with a band ``(lo, hi)`` has its
        coordinate along ``normal`` drawn uniformly from the band instead. An object that finds
        no place within ``tries`` draws starts the whole layout again, up to ``layouts`` times:
        early objects can take the room the later ones need."""
        for _ in range(layouts):
            placed = []
            for r, limit, band in zip(radii, limits, bands):
                for _ in range(tries):
                    p = rng.uniform(-half_square, half_square, size=2)
                    if band is not None:  # keep the position across the normal, set it along
                        p = p + (rng.uniform(*band) - p @ normal) * normal
                    if p @ normal <= limit and all(
                            max(abs(p[0] - q[0]), abs(p[1] - q[1])) >= r + rq for q, rq in placed):
                        placed.append((p, r))
                        break
                else:
                    break
            if len(placed) == len(radii):
                return [tuple(p) for p, _ in placed]
        raise RuntimeError(f"could not place {len(radii)} objects clear of each other and of "
                           f"the goal in a {2 * half_square} square")

    def _static_footprints(self):
        boxes = [("wall", c, wh, 0.0) for c, wh in self.walls]
        boxes.append(("goal", self.goal[0], self.goal[1], 0.0))
        return Footprints.build(self.KINDS, boxes)

    def _moving_bodies(self):
        return [body for body, _ in self.blocks.values()]

    def _dynamic_footprints(self, agent_poses):
        agents = self._agent_parts(agent_poses)
        if not self.blocks:
            return Footprints(self.KINDS, **agents)
        if self._block_arrays is None:  # the blocks change only when one scores
            sizes = np.array([size for _, size in self.blocks.values()], dtype=np.float64)
            self._block_arrays = (np.repeat(sizes[:, None] / 2, 2, axis=1),
                                  np.array([self.KINDS.index(f"block{int(k)}") for k in sizes]))
        half, kind = self._block_arrays
        self._read_poses()
        blocks = self._moving_poses
        cat = np.concatenate
        return Footprints(
            self.KINDS, box_center=cat([blocks[:, :2], agents["box_center"]]),
            box_half=cat([half, agents["box_half"]]), box_angle=cat([blocks[:, 2],
                                                                    agents["box_angle"]]),
            box_kind=cat([kind, agents["box_kind"]]),
            box_agent=cat([np.full(len(kind), -1), agents["box_agent"]]))

    def _packed_footprints(self, agent_poses):
        """The agents' and blocks' boxes, rows in the order of the pose read (agents, then
        :meth:`_moving_bodies`): only their poses are written each step."""
        self._read_poses()
        if getattr(self, "_packed_layout", None) is not self._layout_key:
            live = self._pose_agents
            half = [self.AGENT_SIZE / 2] * len(live) + [size / 2 for _, size in
                                                       self.blocks.values()]
            kind = [self.KINDS.index("agent")] * len(live) + [
                self.KINDS.index(f"block{size}") for _, size in self.blocks.values()]
            boxes = np.empty((len(half), 7))
            boxes[:, 3] = boxes[:, 4] = half
            boxes[:, 5] = kind
            boxes[:, 6] = -1.0
            boxes[:len(live), 6] = live
            self._packed_boxes, self._packed_layout = boxes, self._layout_key
        self._packed_boxes[:, 0:3] = self._pose_read
        return self._packed_boxes, _NO_DISCS

    # -- rules ------------------------------------------------------------------------------
    def _resolve_events(self):
        reward, events = 0.0, []
        for kind, block_shape, _goal in self._world.pop_events():
            if block_shape in self.blocks:  # a block can touch twice within one decision
                body, size = self.blocks.pop(block_shape)
                self._block_arrays = None
                self._world.remove_body(body)
                reward += float(size)
                self._sizes_in += float(size)
                events.append(f"block{size}_in_goal")
        self.success = not self.blocks
        if self.shaping:
            potential = self.shaping_potential()
            reward += potential - self._potential
            self._potential = potential
        return reward, events, [], self.success

    def shaping_potential(self) -> float:
        """The potential of the progress reward (module docstring, **Rewards**): ``shaping``
        times the size-weighted share of the way the episode's blocks have come (0 without
        ``shaping``).

        Returns:
            The potential, a float in ``[0, shaping]``.
        """
        if not self.shaping or not self._sizes_total:
            return 0.0
        reach = SHAPING_DISTANCE * 2 * self.half
        edge = self.half - self.options["goal_depth"]  # the strip's edge along goal_normal
        come = self._sizes_in
        for body, size in self.blocks.values():
            gap = max(0.0, edge - float(np.array(body.position) @ self.goal_normal) - size / 2)
            come += size * (1.0 - min(gap, reach) / reach)
        return self.shaping * come / self._sizes_total

    # -- for heuristics and cameras ---------------------------------------------------------
    def block_states(self) -> list[tuple[np.ndarray, float, int]]:
        """``(position, angle, size)`` of every block still in play."""
        return [(np.array(body.position), body.angle, size)
                for body, size in self.blocks.values()]

    @property
    def physics_steps(self) -> int:
        """Physics steps so far in this episode (the paper's unit is this / 10)."""
        return self.num_steps * SUBSTEPS


class PushBlockHeuristic:
    """The whole team pushes the block nearest the goal into the goal, one block at a time.

    Each agent takes a slot behind the block (the side away from the goal), spread across the
    block's width; it walks around the block when it is on the wrong side, and pushes along the
    goal's normal once in its slot, steering back towards the block's centre line. Two memories
    get the team out of jams: a block that has not moved towards the goal for
    ``PATIENCE`` decisions is set aside for ``SET_ASIDE`` decisions (another block is taken),
    and an agent that has hardly moved for ``STUCK_STEPS`` decisions walks in a random
    direction for ``WIGGLE_STEPS`` decisions (longer in the ego frames, where turning takes
    several decisions). The randomness comes from the episode's step
    count, so an episode with a given seed plays the same way every time.

    Use one instance per env; it notices a new episode by the env's step count.
    """

    #: (world, ego) frames: ego agents stand still while they turn, so they get longer
    PATIENCE = (40, 120)
    SET_ASIDE = (80, 80)
    STUCK_STEPS = (12, 24)
    WIGGLE_STEPS = (4, 10)

    def __init__(self):
        self._last_step = None

    def _new_episode(self, env):
        ego = env.controller == "turn"  # turning agents stand still while they turn
        self._stuck_steps, self._wiggle_steps = self.STUCK_STEPS[ego], self.WIGGLE_STEPS[ego]
        self._patience, self._set_aside_steps = self.PATIENCE[ego], self.SET_ASIDE[ego]
        self._set_aside: dict[int, int] = {}  # block body id -> step until which it is skipped
        self._target = None  # (body id, best progress along the goal normal, step of it)
        self._trail = {a: [] for a in env.possible_agents}
        self._wiggle: dict[str, tuple[int, np.ndarray]] = {}

    def __call__(self, env, observations=None) -> dict:
        step = env.num_steps
        if self._last_step is None or step <= self._last_step:
            self._new_episode(env)
        self._last_step = step
        blocks = [(body.id, np.array(body.position), size)
                  for body, size in env.blocks.values()]
        if not blocks:
            return {a: env.action_toward(a, (0.0, 0.0)) for a in env.agents}
        n = env.goal_normal  # from the arena into the goal
        t = np.array([-n[1], n[0]])
        target = self._choose(blocks, n, step)
        _, pos, size = target
        half = size / 2
        reach = half * np.sqrt(2.0)  # the block's corners may point anywhere
        k = len(env.agents)
        poses = env.agent_poses()
        rng = np.random.default_rng(step)
        actions = {}
        for rank, agent in enumerate(env.agents):
            p = poses[env.agent_name_mapping[agent], :2]
            direction = self._unstick(agent, p, step, rng)
            if direction is None:
                direction = self._direction(p, pos, half, reach, n, t, rank, k, blocks)
            actions[agent] = env.action_toward(agent, direction)
        return actions

    def _choose(self, blocks, n, step):
        """The block nearest the goal among those not set aside; set the target aside when it
        has made no progress for the patience of this frame."""
        free = [b for b in blocks if self._set_aside.get(b[0], -1) < step] or blocks
        best = max(free, key=lambda b: float(b[1] @ n) + b[2] / 2)
        progress = float(best[1] @ n)
        if self._target is None or self._target[0] != best[0]:
            self._target = (best[0], progress, step)
        elif progress > self._target[1] + 0.3:
            self._target = (best[0], progress, step)
        elif step - self._target[2] > self._patience and len(free) > 1:
            self._set_aside[best[0]] = step + self._set_aside_steps
            self._target = None
            return self._choose(blocks, n, step)
        return best

    def _unstick(self, agent, p, step, rng):
        """A random direction while the agent wiggles out of a jam, else ``None``."""
        trail = self._trail[agent]
        trail.append(p.copy())
        del trail[:-self._stuck_steps]
        if agent in self._wiggle:
            until, direction = self._wiggle[agent]
            if step < until:
                return direction
            del self._wiggle[agent]
            trail.clear()
        elif len(trail) == self._stuck_steps and np.linalg.norm(trail[-1] - trail[0]) < 0.3:
            angle = rng.uniform(0, 2 * np.pi)
            direction = np.array([np.cos(angle), np.sin(angle)])
            self._wiggle[agent] = (step + self._wiggle_steps, direction)
            return direction
        return None

    @staticmethod
    def _direction(p, pos, half, reach, n, t, rank, k, blocks):
        rel = p - pos
        along, across = float(rel @ n), float(rel @ t)
        slot = (rank - (k - 1) / 2) * min(0.9, half / max(k - 1, 1) + 0.2)
        if along < -0.9 * half and abs(across - slot) < 0.5:
            # in the slot: push towards the goal, correcting the drift across
            return n - 0.8 * (across - slot) * t
        if along > -(reach + 0.4) and abs(across) < reach + 1.0:
            # beside or in front of the block: step out sideways, then back behind it
            side = 1.0 if across >= 0.0 else -1.0
            out = 1.0 if abs(across) < reach + 0.8 else 0.0
            return out * side * t - n
        approach = pos - (reach + 0.8) * n + slot * t
        direction = approach - p
        direction = direction / (np.linalg.norm(direction) + 1e-9)
        return direction + _repulsion(p, blocks, pos)


def _repulsion(p, blocks, target_pos, reach=1.6):
    """A push away from the blocks other than the target, for walking around them."""
    out = np.zeros(2)
    for _, q, size in blocks:
        if q is target_pos:
            continue
        d = p - q
        dist = float(np.linalg.norm(d))
        gap = dist - size / 2 * 1.2
        if gap < reach:
            out += (reach - gap) / reach * d / (dist + 1e-9) * 1.5
    return out


def push_block_constant_policy(env, observations=None) -> dict:
    """Every agent always pushes straight towards the goal wall (along ``env.goal_normal``).

    A stronger bar than random actions: blocks in front of an agent drift into the goal without
    any planning, so a trained team has to beat this before it has learned anything about the
    blocks (it knows which wall is the goal, which the agents see in their grids).

    Args:
        env: a Push Block env.
        observations: not read.

    Returns:
        ``{agent: action}`` for the live agents.
    """
    return {a: env.action_toward(a, env.goal_normal) for a in env.agents}
