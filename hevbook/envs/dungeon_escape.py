"""Dungeon Escape: one agent sacrifices itself to the dragon so that another escapes with the key.

===================  ==========================================================================
Import               ``hevbook.make_env("dungeon_escape", frame=...)``
Agents               3 (``agent_0`` .. ``agent_2``), 1 x 1 boxes; agents leave the episode when
                     they are removed (sacrifice, portal)
Action space         ``world``: ``MultiDiscrete([3, 3])``; ``ego``, ``ego_forward``: ``Discrete(7)``
Observation          ``Box(0, 1, (7, 32, 32), float32)``: self, allies, door, portal, key, dragon,
                     wall (walls and pillars 1, tombstones 0.5); cells of 0.8; with
                     ``key_signal="channel"`` ``(8, 32, 32)``, has_key last
State                ``Box(0, 1, (6, 32, 32), float32)``: agent, door, portal, key, dragon, wall
                     (world frame)
Ground truth         dragon, key, agent at 64 x 64 cells of 0.4 (:ref:`design notes <design-grid-sensors>`)
===================  ==========================================================================

**Task** (:ref:`design notes <design-dungeon-escape>`; the ML-Agents Dungeon Escape example).
The 25 x 25 arena of
Push Block, with a door set into the north wall, a portal across the south-east corner and four
pillars. A dragon (a 1.5 x 1.5 box) starts near the door and walks straight to the portal at a
speed drawn each reset from ``dragon_speed`` (U[1, 7) u/s). It walks through pillars and
tombstones; agents it meets are pushed. With ``rotate_arena`` (the default) the whole layout is
turned by a random multiple of 90 degrees each reset, so the door is on a random wall.

* An agent that touches the dragon is removed together with the dragon (it sacrifices itself): a
  1 x 1 tombstone, a solid obstacle, stays where the agent was and a key appears where the
  dragon was.
* An agent that touches the key carries it. The key's footprint then follows its carrier, so the
  key channel shows who carries it (the authors' has-key flag, drawn into the grid), and so
  does the ground truth. With ``key_signal="channel"`` the RL grids show the key only while it
  lies on the floor, and an eighth channel, ``has_key``, is all ones while the observing agent
  carries the key and all zeros otherwise (see **Channels**).
* An agent that touches the portal is removed.

**Rewards.** +1 group reward when the key carrier touches the door. Nothing else is rewarded
or penalised (no time penalty, :ref:`design notes <design-dungeon-escape>`). Every agent's reward is
the group reward.
With ``shaping`` s > 0 (design; 0, the paper's reward, by default) each decision also pays the
change of a potential that counts the team's progress through the task's three stages: in stage
k (0: the dragon is out, 1: the key lies on the floor, 2: it is carried) it is
``s (k + 1 - g / 25) / 3``, with g the distance (at most 25, the arena's side) from the nearest
agent to the dragon, from the nearest agent to the key, or from the carrier to the door; it is s
once escaped and 0 once the key is lost. Over an episode these rewards sum to the potential's
change from start to end, at most s, so they cannot be farmed (potential-based shaping, Ng,
Harada and Russell 1999).

**Termination and truncation.** The episode terminates with +1 when the carrier touches the door,
and with 0 when the dragon reaches the portal (its centre within ``DRAGON_PORTAL_REACH`` of the
portal's), when the carrier walks into the portal, or when no agent is left. It is truncated
after ``max_steps`` decisions: 600 = 3,000 physics steps, the limit of the authors' scene rather
than the stock 15,000. The slowest dragon (1 u/s) reaches the portal about 1,090 physics steps
(218 decisions) after the start, so a team that has not sacrificed by then has lost; a sacrifice
at that last moment still leaves over 1,900 physics steps (38 s, five crossings of the arena's
diagonal at the agents' 5 u/s) to fetch the key and carry it to the door. A longer limit would
only lengthen the episodes of teams that leave the key lying and wander.

**Channels.** One set for every frame (:ref:`design notes <design-grid-sensors>`): the authors'
seven. Pillars
and tombstones block like walls, so they share the wall channel; tombstones are drawn at 0.5,
which tells where an ally fell without an eighth channel.

**The has-key signal** (option ``key_signal``). ``"drawn"`` (the default) draws the carried key
at its carrier: in the ego frames "I carry the key" is then always the key at the grid's centre,
while a world-frame agent must match the key to its own footprint, so the frames are not given
the same information. ``"channel"`` gives every frame the same signal: the key channel shows
the key only on the floor, and the appended ``has_key`` channel is constant over the grid (1
while this agent carries the key, else 0), so a probe that reads the channel's maximum is
exact in every frame. The state (world frame, for the critic) and the ground truth still draw
the carried key at its carrier in both settings.

**Spawn.** The agents start uniformly in the central 12.5 x 12.5 square at random headings, each
with the 5 x 5 box around it clear (:ref:`design notes <design-dungeon-escape>`) of the pillars, the
dragon's start
and the agents placed before it. Between the pillars that leaves a cross-shaped region, so the
agents start near the centre lines, three or more units apart.

**Events** (``infos[agent]["events"]``): ``"sacrifice"``, ``"key_picked"``, ``"escaped"``,
``"portal"`` (an agent left through it), ``"key_lost"`` (the carrier did), ``"dragon_escaped"``.

**Options** (``make_env`` keywords; defaults are the paper's): see :data:`OPTIONS`.
Presets: ``slow_dragon`` and ``book`` (``slow_dragon`` with ``shaping=0.5``): see
:data:`PRESETS`.

Version history: v0 (hevbook 0.1.0).
"""

from __future__ import annotations

import math

import numpy as np

from ..sensors.grid import Channel, Footprints
from ..sim.world import (CT_AGENT, CT_DOOR, CT_DRAGON, CT_KEY, CT_OBSTACLE, CT_PORTAL,
                         PHYSICS_DT, SUBSTEPS, rotated_box, rotation, square_walls)
from .base import ArenaEnv
from .options import Option, camera_options, float_in, frame_options, int_in, is_bool

ARENA_SIZE = 25.0  # side of the square arena, as Push Block (design notes: Dungeon Escape)
WALL_THICKNESS = 1.0  # design: as Push Block
DOOR_CENTER = (0.0, 12.6)  # on the north wall (design notes: Dungeon Escape)
#: width 3 (:ref:`design notes <design-dungeon-escape>`); depth design: the door's face is 0.4
#: inside the wall's, so
#: an agent pressed against the wall beside the door touches the door's side.
DOOR_SIZE = (3.0, 1.0)
PORTAL_CENTER = (11.58, -11.59)  # south-east corner (design notes: Dungeon Escape)
PORTAL_ANGLE = math.pi / 4  # its long side runs from the south wall to the east wall
PORTAL_SIZE = (4.7, 1.0)  # width 4.7 (design notes: Dungeon Escape); depth design
PILLAR_CENTERS = ((4.5, 4.0), (-4.5, 4.0), (4.5, -4.0), (-4.5, -4.0))  # design notes: Dungeon Escape
PILLAR_RADIUS = 0.72  # design notes: Dungeon Escape
DRAGON_START = (0.0, 8.0)  # design notes: Dungeon Escape
DRAGON_SIZE = 1.5  # side of the dragon's box (design notes: Dungeon Escape)
DRAGON_SPEED = (1.0, 7.0)  # u/s, U[lo, hi) each reset (design notes: Dungeon Escape)
#: design: the dragon has reached the portal when its centre is this close to the portal's
#: centre (its front corner is then inside the portal); above the 0.7 u the fastest dragon walks
#: in one decision, so it cannot pass the test between two decisions.
DRAGON_PORTAL_REACH = 1.0
KEY_SIZE = 0.6  # design: side of the key's footprint, smaller than an agent
TOMBSTONE_SIZE = 1.0  # design: the removed agent's 1 x 1 footprint
#: heights for the cameras (design): walls and the door above the 1.35 camera; the portal a
#: standing frame; the key small and low; the dragon as high as it is wide
KIND_HEIGHTS = {"wall": 1.5, "door": 2.0, "portal": 2.0, "pillar": 2.0, "tombstone": 0.8,
                "key": 0.4, "dragon": 1.5, "agent": 1.0}
SPAWN_HALF = ARENA_SIZE / 4  # spawn square 12.5 x 12.5 around the centre (design notes: Dungeon Escape)
SPAWN_CLEARANCE = 2.5  # half side of the 5 x 5 box that must be clear (design notes: Dungeon Escape)
RL_CELLS = 32
GT_CELLS = 64
#: design: with ``shaping``, the distance (the arena's side) over which a stage's progress is
#: counted (module docstring, **Rewards**)
SHAPING_DISTANCE = ARENA_SIZE
GRID_MARGIN = 1.024  # grids cover the arena plus 2.4 %, as Push Block: cells of 0.8 and 0.4
_NO_DISCS = np.zeros((0, 5))  # the moving footprints are all boxes


def _speed_range(x):
    if (not isinstance(x, (tuple, list)) or len(x) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                   for v in x)
            or not 0.0 < float(x[0]) < float(x[1]) <= 10.0):
        return "a pair (lo, hi) of speeds in u/s with 0 < lo < hi <= 10"
    return None


#: the ways the RL grids can show who carries the key (option ``key_signal``)
KEY_SIGNALS = ("drawn", "channel")


def _key_signal(x):
    return None if isinstance(x, str) and x in KEY_SIGNALS else f"one of {list(KEY_SIGNALS)}"


OPTIONS = {
    # At least two: the one who sacrifices never escapes.
    "n_agents": Option(3, int_in(2, 6), "number of agents"),
    "dragon_speed": Option(DRAGON_SPEED, _speed_range,
                           "range (lo, hi) of the dragon's speed in u/s, U[lo, hi) per reset"),
    "max_steps": Option(600, int_in(1, 100_000), "decisions before truncation"),
    "shaping": Option(0.0, float_in(0.0, 1.0),
                      "weight of the potential-based progress reward (0: the paper's)"),
    "rotate_arena": Option(True, is_bool, "turn the layout by a random multiple of 90 degrees "
                                          "at each reset"),
    "key_signal": Option("drawn", _key_signal,
                         "'drawn': the carried key is drawn at its carrier; 'channel': the key "
                         "channel shows it only on the floor and an eighth channel, has_key, is "
                         "all ones while the observer carries it (the same in every frame)"),
    # two cameras per agent, yawed left and right (design notes: Cameras)
    **camera_options((33.0, -33.0)),
    # controller, ego extent, heading markers and channels (hevbook.envs.options.frame_options)
    **frame_options(),
}

#: Named presets: easier versions of the same task for the training chapters.
PRESETS = {
    # A dragon of 1 to 3 u/s never outruns the agents (5 u/s), so a team can learn the
    # sacrifice before it must learn to intercept.
    "slow_dragon": {"dragon_speed": (1.0, 3.0)},
    # ``slow_dragon`` with the progress reward: a random team escapes in about one episode of
    # twenty, and MA-POCA on ``slow_dragon`` alone learnt nothing in 440 k agent steps (world
    # frame, seed 0: a success rate of 0.01); every step towards the stage's object now pays.
    "book": {"dragon_speed": (1.0, 3.0), "shaping": 0.5},
}


class DungeonEscapeEnv(ArenaEnv):
    __doc__ = __doc__
    NAME = "dungeon_escape"
    OPTIONS = OPTIONS
    PRESETS = PRESETS
    KINDS = ("wall", "door", "portal", "pillar", "tombstone", "key", "dragon", "agent")
    DELIVERY_EVENTS = ("escaped",)
    _DRAGON_KIND = KINDS.index("dragon")
    _KEY_KIND = KINDS.index("key")
    RL_CHANNELS = (Channel("self"), Channel("allies"), Channel("door", {"door": 1.0}),
                   Channel("portal", {"portal": 1.0}), Channel("key", {"key": 1.0}),
                   Channel("dragon", {"dragon": 1.0}),
                   Channel("wall", {"wall": 1.0, "pillar": 1.0, "tombstone": 0.5}))
    GT_CHANNELS = (Channel("dragon", {"dragon": 1.0}), Channel("key", {"key": 1.0}),
                   Channel("agent"))
    RL_GRID = (RL_CELLS, RL_CELLS)
    GT_GRID = (GT_CELLS, GT_CELLS)
    KIND_HEIGHTS = KIND_HEIGHTS

    def _configure(self):
        o = self.options
        self.n_agents = o["n_agents"]
        self.half = ARENA_SIZE / 2
        self.max_steps = o["max_steps"]
        self.time_penalty_per_step = 0.0
        self.shaping = float(o["shaping"])
        self._key_channel = o["key_signal"] == "channel"
        self._hide_carried_key = False  # set while the RL grids of key_signal="channel" draw
        self.rl_cell_size = ARENA_SIZE * GRID_MARGIN / RL_CELLS
        self.gt_cell_size = ARENA_SIZE * GRID_MARGIN / GT_CELLS

    # -- layout -----------------------------------------------------------------------------
    def _build(self, rng):
        world, o = self._world, self.options
        half, t = self.half, WALL_THICKNESS
        self.quarter_turns = k = int(rng.integers(4)) if o["rotate_arena"] else 0
        rot = rotation(k)
        self.dragon_speed = float(rng.uniform(*o["dragon_speed"]))

        def place(center, size):  # an axis-aligned box of the canonical layout, rotated
            return rotated_box(center, size, k)

        self.walls = [place(c, wh) for c, wh in square_walls(half, t)]
        for c, wh in self.walls:
            world.add_static_box(c, wh)
        self.door = place(DOOR_CENTER, DOOR_SIZE)
        self._door_shape = world.add_static_box(*self.door, collision_type=CT_DOOR)
        self.portal = (tuple(rot @ np.array(PORTAL_CENTER)), PORTAL_SIZE,
                       PORTAL_ANGLE + k * math.pi / 2)
        world.add_static_box(self.portal[0], self.portal[1], angle=self.portal[2],
                             collision_type=CT_PORTAL, sensor=True)
        self.pillars = [tuple(rot @ np.array(c)) for c in PILLAR_CENTERS]
        for c in self.pillars:
            world.add_static_disc(c, PILLAR_RADIUS, collision_type=CT_OBSTACLE)
        self.tombstones: list[tuple[tuple, float]] = []  # (centre, angle)
        self._portal_center = np.array(self.portal[0])
        self._dragon = world.add_kinematic_box(tuple(rot @ np.array(DRAGON_START)), DRAGON_SIZE,
                                               CT_DRAGON)
        self._key_shape = None  # the key on the floor
        self._key_position: tuple | None = None
        self._key_carrier: int | None = None
        world.record_contacts("sacrifice", CT_AGENT, CT_DRAGON)
        world.record_contacts("key", CT_AGENT, CT_KEY, solid=False)
        world.record_contacts("door", CT_AGENT, CT_DOOR)
        world.record_contacts("portal", CT_AGENT, CT_PORTAL, solid=False)
        # Agents: sampled in the canonical layout, whose spawn square is symmetric, then rotated.
        self._agent_of_shape = {}
        for i, p in enumerate(self._spawn_points(rng, self.n_agents)):
            body, control = world.add_agent("box", self.AGENT_SIZE, self.AGENT_MASS,
                                            self.AGENT_PUSH, tuple(rot @ p),
                                            float(rng.uniform(-np.pi, np.pi)))
            self._bodies[i], self._controls[i] = body, control
            self._agent_of_shape[next(iter(body.shapes))] = i
        self._potential = self.shaping_potential()

    @staticmethod
    def _spawn_points(rng, n, tries=400, restarts=50) -> list[np.ndarray]:
        """Spawn points in the canonical layout: uniform in the central square, each with a
        5 x 5 box around it that touches no pillar, the dragon's start, nor an agent already
        placed (bounded by its circle of radius 0.71, as its heading is not drawn yet)."""
        pillars = np.array(PILLAR_CENTERS)
        dragon = np.array(DRAGON_START)
        agent_radius = math.sqrt(2) / 2

        def box_to(p, centers):  # distance from the 5 x 5 box around p to points
            gap = np.maximum(np.abs(centers - p) - SPAWN_CLEARANCE, 0.0)
            return np.hypot(gap[..., 0], gap[..., 1])

        for _ in range(restarts):
            placed: list[np.ndarray] = []
            for _ in range(tries):
                p = rng.uniform(-SPAWN_HALF, SPAWN_HALF, size=2)
                if (box_to(p, pillars).min() >= PILLAR_RADIUS
                        and np.abs(p - dragon).max() >= SPAWN_CLEARANCE + DRAGON_SIZE / 2
                        and (not placed or box_to(p, np.array(placed)).min() >= agent_radius)):
                    placed.append(p)
                    if len(placed) == n:
                        return placed
        raise RuntimeError(f"could not place {n} agents with {2 * SPAWN_CLEARANCE} x "
                           f"{2 * SPAWN_CLEARANCE} clearance in the spawn square")

    def _static_footprints(self):
        boxes = [("wall", c, wh, 0.0) for c, wh in self.walls]
        boxes.append(("door", *self.door, 0.0))
        boxes.append(("portal", *self.portal))
        boxes += [("tombstone", c, (TOMBSTONE_SIZE, TOMBSTONE_SIZE), a) for c, a in self.tombstones]
        discs = [("pillar", c, PILLAR_RADIUS) for c in self.pillars]
        return Footprints.build(self.KINDS, boxes, discs)

    def _moving_bodies(self):
        return [] if self._dragon is None else [self._dragon]

    def _signal_channel_names(self):
        return ("has_key",) if self._key_channel else ()

    def _signal_channels(self, grids, observers):
        """With ``key_signal="channel"``, the ``has_key`` channel appended: all ones in the
        grid of the key's carrier, zeros in every other."""
        if not self._key_channel:
            return grids
        n, _, H, W = grids.shape
        out = np.zeros((n, grids.shape[1] + 1, H, W), dtype=np.float32)
        out[:, :-1] = grids
        if self._key_carrier is not None:
            out[np.asarray(observers) == self._key_carrier, -1] = 1.0
        return out

    def _rl_grids(self, frame, observers):
        """The RL grids; with ``key_signal="channel"`` the carried key is left out of them."""
        self._hide_carried_key = self._key_channel
        try:
            return super()._rl_grids(frame, observers)
        finally:
            self._hide_carried_key = False

    def _packed_footprints(self, agent_poses):
        """The agents', the dragon's and the key's boxes, rows in the order of the pose read
        (agents, then the dragon), then the key: only their poses are written each step."""
        self._read_poses()
        key_state = (self._key_carrier, self._key_position)
        if getattr(self, "_packed_layout", None) is not self._layout_key or \
                self._packed_key_state != key_state:
            live = self._pose_agents
            rows = [(0.0, 0.0, 0.0, self.AGENT_SIZE / 2, self.KINDS.index("agent"), i)
                    for i in live]
            if self._dragon is not None:
                rows.append((0.0, 0.0, 0.0, DRAGON_SIZE / 2, self._DRAGON_KIND, -1))
            if self._key_position is not None:
                rows.append((*self._key_position, 0.0, KEY_SIZE / 2, self._KEY_KIND, -1))
            elif self._key_carrier is not None:
                rows.append((0.0, 0.0, 0.0, KEY_SIZE / 2, self._KEY_KIND, -1))
            r = np.array(rows, dtype=np.float64).reshape(-1, 6)
            self._packed_boxes = np.column_stack([r[:, :4], r[:, 3:]])
            self._packed_layout, self._packed_key_state = self._layout_key, key_state
        boxes = self._packed_boxes
        n_live = len(self._pose_agents)
        read = self._pose_read
        boxes[:n_live, 0:3] = read[:n_live]
        if self._dragon is not None:
            boxes[n_live, 0:2] = read[n_live, 0:2]  # the dragon's footprint never turns
        if self._key_carrier is not None:
            boxes[-1, 0:3] = agent_poses[self._key_carrier]
            if self._hide_carried_key:
                return boxes[:-1], _NO_DISCS
        return boxes, _NO_DISCS

    def _dynamic_footprints(self, agent_poses):
        agents = self._agent_parts(agent_poses)
        extra = []  # (x, y, half side, angle, kind) of the dragon and the key
        if self._dragon is not None:
            self._read_poses()
            x, y = self._moving_poses[0, :2]
            extra.append((x, y, DRAGON_SIZE / 2, 0.0, self._DRAGON_KIND))
        if self._key_carrier is not None and not self._hide_carried_key:
            x, y, heading = agent_poses[self._key_carrier]
            extra.append((x, y, KEY_SIZE / 2, heading, self._KEY_KIND))
        elif self._key_position is not None:
            extra.append((*self._key_position, KEY_SIZE / 2, 0.0, self._KEY_KIND))
        if not extra:
            return Footprints(self.KINDS, **agents)
        e = np.array(extra)
        cat = np.concatenate
        return Footprints(
            self.KINDS, box_center=cat([e[:, :2], agents["box_center"]]),
            box_half=cat([np.repeat(e[:, 2:3], 2, axis=1), agents["box_half"]]),
            box_angle=cat([e[:, 3], agents["box_angle"]]),
            box_kind=cat([e[:, 4].astype(np.int64), agents["box_kind"]]),
            box_agent=cat([np.full(len(extra), -1), agents["box_agent"]]))

    # -- rules ------------------------------------------------------------------------------
    def _pre_physics(self):
        """The dragon walks straight at the portal's centre (and stops on it)."""
        if self._dragon is None:
            return
        d = self._portal_center - np.array(self._dragon.position)
        dist = float(np.hypot(*d))
        if dist < 1e-9:
            self._dragon.velocity = (0.0, 0.0)
            return
        speed = min(self.dragon_speed, dist / (SUBSTEPS * PHYSICS_DT))
        self._dragon.velocity = (float(d[0]) * speed / dist, float(d[1]) * speed / dist)

    def _resolve_events(self):
        reward, events, removed, terminated = 0.0, [], [], False
        # Contacts in the order they happened; the first event that ends the episode wins, and
        # an agent removed earlier in the decision takes part in nothing after it.
        for kind, agent_shape, other in self._world.pop_events():
            if terminated:
                break
            i = self._agent_of_shape.get(agent_shape)
            if i is None:
                continue
            if kind == "sacrifice":
                if self._dragon is None:  # a second agent touched it in the same decision
                    continue
                self._sacrifice(i)
                removed.append(i)
                events.append("sacrifice")
            elif kind == "key":
                if other is not self._key_shape:
                    continue
                self._pick_up_key(i)
                events.append("key_picked")
                # A carrier already pressed against the door gets no new begin-contact.
                # (Shape.shapes_collide fails an assertion on shapes apart in pymunk 7.)
                if any(q.shape is self._door_shape
                       for q in self._world.space.shape_query(agent_shape)):
                    reward, terminated, self.success = reward + 1.0, True, True
                    events.append("escaped")
            elif kind == "door":
                if self._key_carrier == i:
                    reward, terminated, self.success = reward + 1.0, True, True
                    events.append("escaped")
            elif kind == "portal":
                self._remove_agent(i)
                removed.append(i)
                events.append("portal")
                if self._key_carrier == i:
                    terminated = True
                    events.append("key_lost")
        if not terminated and self._dragon is not None:
            gap = self._portal_center - np.array(self._dragon.position)
            if float(np.hypot(*gap)) <= DRAGON_PORTAL_REACH:
                terminated = True
                events.append("dragon_escaped")
        if not self._agent_of_shape:
            terminated = True
        if self.shaping:
            potential = self.shaping_potential()
            reward += potential - self._potential
            self._potential = potential
        return reward, events, removed, terminated

    def shaping_potential(self) -> float:
        """The potential of the progress reward (module docstring, **Rewards**): ``shaping``
        times ``(k + 1 - g / 25) / 3`` in stage k (0: the dragon is out, 1: the key lies on the
        floor, 2: it is carried), with g the distance (at most 25) from the nearest agent to the
        dragon, from the nearest agent to the key, or from the carrier to the door; ``shaping``
        once escaped, 0 once the key is lost or no agent is left (and 0 without ``shaping``).

        Returns:
            The potential, a float in ``[0, shaping]``.
        """
        if not self.shaping or self.success:
            return self.shaping if self.success else 0.0
        live = list(self._agent_of_shape.values())
        if not live:
            return 0.0
        if self._dragon is not None:
            stage, goal, who = 0, np.array(self._dragon.position), live
        elif self._key_position is not None:
            stage, goal, who = 1, np.array(self._key_position), live
        elif self._key_carrier in live:
            stage, goal, who = 2, self.door_center, [self._key_carrier]
        else:  # the key went through the portal with its carrier
            return 0.0
        xy = np.array([self._bodies[i].position for i in who], dtype=np.float64)
        g = float(np.min(np.hypot(*(xy - goal).T)))
        return self.shaping * (stage + 1 - min(g, SHAPING_DISTANCE) / SHAPING_DISTANCE) / 3

    def _remove_agent(self, i: int) -> None:
        """Take agent ``i``'s body and its control body out of the world (the base class read
        this decision's poses before, so its final observation is where it was removed)."""
        body = self._bodies[i]
        del self._agent_of_shape[next(iter(body.shapes))]
        self._world.remove_body(body)  # its shape and the drive joint
        self._world.remove_body(self._controls[i])

    def _sacrifice(self, i: int) -> None:
        """Agent ``i`` and the dragon go; a tombstone and the key stay."""
        body = self._bodies[i]
        center, angle = tuple(body.position), float(body.angle)
        self._remove_agent(i)
        self._world.add_static_box(center, (TOMBSTONE_SIZE, TOMBSTONE_SIZE), angle=angle,
                                   collision_type=CT_OBSTACLE)
        self.tombstones.append((center, angle))
        self._static = self._static_footprints()  # a new object: the world grids redraw it once
        self._key_position = tuple(self._dragon.position)
        self._key_shape = self._world.add_static_box(self._key_position, (KEY_SIZE, KEY_SIZE),
                                                     collision_type=CT_KEY, sensor=True)
        self._world.remove_body(self._dragon)
        self._dragon = None

    def _pick_up_key(self, i: int) -> None:
        self._world.space.remove(self._key_shape)
        self._key_shape, self._key_position, self._key_carrier = None, None, i

    # -- for heuristics, tests and cameras --------------------------------------------------
    @property
    def dragon_position(self) -> np.ndarray | None:
        """The dragon's centre, or ``None`` once it is gone."""
        return None if self._dragon is None else np.array(self._dragon.position)

    @property
    def key_position(self) -> np.ndarray | None:
        """The key's centre while it lies on the floor, else ``None``."""
        return None if self._key_position is None else np.array(self._key_position)

    @property
    def key_carrier(self) -> str | None:
        """The agent that carries the key, if any."""
        return None if self._key_carrier is None else self.possible_agents[self._key_carrier]

    @property
    def door_center(self) -> np.ndarray:
        return np.array(self.door[0])

    @property
    def portal_center(self) -> np.ndarray:
        return self._portal_center.copy()

    def obstacle_discs(self) -> list[tuple[np.ndarray, float]]:
        """``(centre, radius)`` of the pillars and (by their circumscribed circle) tombstones."""
        return ([(np.array(c), PILLAR_RADIUS) for c in self.pillars]
                + [(np.array(c), TOMBSTONE_SIZE / math.sqrt(2)) for c, _ in self.tombstones])

    @property
    def physics_steps(self) -> int:
        """Physics steps so far in this episode."""
        return self.num_steps * SUBSTEPS


# -- scripted heuristic ---------------------------------------------------------------------
#: the speed the heuristic plans with: a little under AGENT_SPEED, for the 45-degree headings.
_PLAN_SPEED = 4.5
#: centre distance at which an agent touches the dragon (half sides 0.5 + 0.75), with a margin.
_TOUCH = 1.1


def _intercept(agent_pos, dragon_pos, dragon_vel, portal):
    """The earliest point on the dragon's remaining path that the agent can reach first, and
    when, or ``None``; the path stops short of the portal so that the agent stays out of it."""
    speed = float(np.hypot(*dragon_vel))
    remaining = float(np.hypot(*(portal - dragon_pos))) - 3.0
    if speed < 1e-9 or remaining <= 0:
        return None
    t = np.linspace(0.0, remaining / speed, 200)
    path = dragon_pos + t[:, None] * dragon_vel
    ok = np.hypot(*(path - agent_pos).T) - _TOUCH <= _PLAN_SPEED * t
    if not ok.any():
        return None
    j = int(np.argmax(ok))
    return path[j], float(t[j])


def _steer(position, target, obstacles, clearance=0.7):
    """The direction to ``target``, or, when a disc obstacle is in the way, the direction that
    just passes it (the tangent to the disc grown by ``clearance``) on the side of the target."""
    d = target - position
    dist = float(np.hypot(*d))
    if dist < 1e-9:
        return d
    heading = math.atan2(d[1], d[0])
    for center, radius in obstacles:
        rel = center - position
        gap = float(np.hypot(*rel))
        if gap >= dist + radius or gap > 3.0:  # beyond the target or far away
            continue
        half_angle = math.asin(min(1.0, (radius + clearance) / gap))
        off = (heading - math.atan2(rel[1], rel[0]) + math.pi) % (2 * math.pi) - math.pi
        if abs(off) < half_angle:  # the straight line runs into the grown disc
            heading += (half_angle if off >= 0 else -half_angle) - off
            break
    return np.array([math.cos(heading), math.sin(heading)])


def dungeon_escape_heuristic(env: DungeonEscapeEnv, observations=None) -> dict:
    """Scripted team play from the env's privileged state (positions of dragon, key, door).

    While the dragon lives, the agent that can reach its path soonest stands in its way and the
    others wait off its path near the door. Once the key lies on the floor, the nearest live
    agent fetches it; the carrier goes to the door.

    Args:
        env: a :class:`DungeonEscapeEnv` (any frame).
        observations: ignored (the heuristic reads the env's state).

    Returns:
        ``{agent: action}`` for every live agent.
    """
    agents = list(env.agents)
    if not agents:
        return {}
    poses = env.agent_poses()
    pos = {a: poses[env.agent_name_mapping[a], :2] for a in agents}
    door = env.door_center
    obstacles = env.obstacle_discs()
    targets = {}
    dragon = env.dragon_position
    if dragon is not None:
        portal = env.portal_center
        to_portal = portal - dragon
        vel = to_portal / max(float(np.hypot(*to_portal)), 1e-9) * env.dragon_speed
        plans = {a: _intercept(pos[a], dragon, vel, portal) for a in agents}
        reachable = [a for a in agents if plans[a] is not None]
        if reachable:
            hunter = min(reachable, key=lambda a: plans[a][1])
            point = plans[hunter][0]
            # on the path: walk into the dragon; else get to the point first
            near_path = float(np.hypot(*(pos[hunter] - point))) < 0.6
            targets[hunter] = dragon if near_path else point
        else:  # nobody gets there first: everyone chases
            hunter = None
            targets = {a: dragon for a in agents}
        # the others wait inside the door, to the side away from the dragon's path
        inward = -door / max(float(np.hypot(*door)), 1e-9)
        lateral = np.array([-inward[1], inward[0]])
        if float(lateral @ to_portal) > 0:
            lateral = -lateral
        waiters = [a for a in agents if a not in targets]
        for n, a in enumerate(waiters):
            targets[a] = door + 3.5 * inward + (2.5 + 2.0 * n) * lateral
    else:
        carrier, key = env.key_carrier, env.key_position
        if carrier is not None:
            targets[carrier] = door
        elif key is not None:
            fetcher = min(agents, key=lambda a: float(np.hypot(*(pos[a] - key))))
            targets[fetcher] = key
        for a in agents:
            targets.setdefault(a, pos[a])  # wait where it stands
    return {a: env.action_toward(a, _steer(pos[a], targets[a], obstacles)) for a in agents}
