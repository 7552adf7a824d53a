"""Planar Construction: six disc agents push pucks onto target points in a stadium.

===================  ==========================================================================
Import               ``hevbook.make_env("planar_construction", frame=...)``
Agents               6 (``agent_0`` .. ``agent_5``), discs of radius 1.5
Action space         ``world``: ``MultiDiscrete([3, 3])``; ``ego``, ``ego_forward``: ``Discrete(7)``
Observation          ``Box(0, 1, (5, 32, 64), float32)``: target, puck (placed 0.5), self,
                     allies, wall; cells of 1.28, rows along "up" (north or the heading)
State                ``Box(0, 1, (4, 32, 64), float32)``: target, puck, agent, wall (world frame)
Ground truth         puck (placed or not), agent at 64 x 128 cells of 0.64
                     (:ref:`design notes <design-grid-sensors>`)
===================  ==========================================================================

**Task** (:ref:`design notes <design-planar-construction>`; Strickland and Vardy's planar
construction, as the paper's
authors rebuilt it in Unity). A stadium arena, 70 long (east-west) and 40 wide: a straight section
30 long between two half-disc caps of radius 20. Each episode draws a number of pucks uniformly
from ``[min_pucks, max_pucks]`` (2 to 16, the paper) and about 1.5 times as many target points
(rounded half up). Pucks and targets are uniform in the arena at least ``OBJECT_MARGIN`` (5)
from the wall, so that at the start an agent fits between any puck and the wall. A puck's target
is whichever target point is nearest to it now, so several pucks may share one. Start states have
no puck within ``distance_threshold`` of a target, no overlapping agents or pucks, and everything
inside the stadium; agents start at random headings.

**Placement latching.** A puck is *placed* the first time it comes within ``distance_threshold``
of any target point; it stays placed for the rest of the episode, wherever it is pushed later.
A placed puck stays on the floor: it is still an obstacle and still pushable (nothing in the
task removes it, and a construction that vanished would not be one), and it stays visible, at
half value in the ``puck`` channel, so that a policy can tell finished work from unfinished.
The test runs once per decision; a puck moves about 0.3 u in a decision, well under the smallest
threshold.

**Rewards.** Each newly placed puck gives the team ``12 / n_pucks`` (12 in an episode where every
puck is placed, as in Push Block); every physics step costs ``1 / (5 max_steps)``, so every
decision costs ``1 / max_steps`` and a whole episode of doing nothing scores -1. Every agent's
reward is the group reward. With ``shaping`` s > 0 (design; 0, the paper's reward, by default)
each decision also pays the change of the potential ``-s (12 / n_pucks) sum_i g_i / 10``, where
``g_i`` is how far unplaced puck i is from being placed (its distance to the nearest target
point minus ``distance_threshold``): a puck pushed 10 u nearer earns s times its placement
reward, a puck pushed away costs as much, and over an episode these rewards sum to the
potential's change from start to end, so they cannot be farmed by pushing back and forth
(potential-based shaping, Ng, Harada and Russell 1999).

**Termination and truncation.** The episode terminates when every puck is placed, and is
truncated after ``max_steps`` decisions: 1,000 by default (5,000 physics steps, the limit of the
other two envs). The original's limit is unknown; the paper's Table 3 episode lengths for this
env (177 to 240, probably physics steps / 10, i.e. about 350 to 480 decisions) fit well inside
1,000 decisions with their spread, while an agent needs about 230 decisions to cross the arena.

**No arena rotation.** Push Block and Dungeon Escape rotate their square arena so that the goal
side is random; here the targets are already random every episode and the stadium is symmetric,
so there is no ``rotate_arena`` option (passing one raises ``ValueError``).

**Grids.** The world grid is 32 rows (north-south) by 64 columns (east-west), the paper's 32 x 64,
with cells of 1.28: the arena's 40 x 70 plus 2.4 % so that the straight walls show in the edge
rows (with cells of exactly 1.25 they would lie just outside the grid). The ego frames use the
same 32 x 64 shape with the rows along the agent's heading, so the three frames see the same
number of cells; the ego grid therefore reaches 20.5 ahead and behind and 41 to each side.
Target points are drawn as discs of radius ``TARGET_RADIUS`` (0.5): the paper only says they are
observed through the grid sensor; a small marker, not the threshold circle, keeps the channel the
same across the curriculum, whose threshold shrinks from 32 to 4.

**Pieces and colours.** Walls and floor are six pieces (:data:`PIECES`): the north and south
straight walls, the west and east caps, the west and east halves of the floor. ``env.pieces``
gives each piece's polygons in world coordinates (a wall piece: one quadrilateral per wall box;
a floor piece: one convex polygon reaching the walls' inner faces) and its height;
``env.piece_colors`` is a ``(6, 3)`` ``uint8`` array of their RGB colours in that order. With
``randomize_colors`` every reset and every step draws six new colours (the paper's domain
randomisation for the camera data), from a generator seeded by the episode's seed; otherwise the
colours are the fixed :data:`PIECE_COLORS`. The option does not change the layouts drawn.
``color_hues`` restricts the random colours to a band of hues: ``(lo, hi)`` in degrees draws
each colour's hue uniformly from ``[lo, hi)`` and its saturation and value from ``[0.25, 1]``
(HSV), so that a perception dataset can be validated on colours it never saw in training (train
on ``(0, 300)``, validate on ``(300, 360)``: the magentas and pinks). ``None`` (the default) draws
each RGB channel uniformly from 0 to 255.

**Privileged state** for heuristics and cameras: ``env.targets`` ``(n_targets, 2)``,
``env.puck_positions()``, ``env.placed`` (one flag per puck), ``env.nearest_targets()``.

**Agent vector.** The authors' agents also saw a 4-vector (velocity, distance and angle to the
nearest target); it is not part of the observation here, so that the grid frame is the only
difference between compared agents, but :meth:`PlanarConstructionEnv.agent_vectors` computes it.

**Options** (``make_env`` keywords; defaults are the paper's, see :data:`OPTIONS`):

======================  =======  =============================================================
``n_agents``            6        1 to 8
``min_pucks``           2        fewest pucks in an episode, 1 to 16
``max_pucks``           16       most pucks in an episode, ``min_pucks`` to 16
``distance_threshold``  4.0      placement distance, 1 to 32 (the authors' last curriculum stage)
``max_steps``           1000     decisions before truncation
``randomize_colors``    False    new wall and floor colours at every step
``color_hues``          None     ``(lo, hi)``: random colours only of hues in ``[lo, hi)`` degrees
``controller``          None     ``"compass"`` or ``"turn"``; None: the frame's own
                                 (:func:`~hevbook.envs.options.frame_options`)
``ego_extent``          1.0      side of the ego grids as a fraction of the world grid's
``ego_extent_mode``     "mask"   ``"mask"`` (same cells, blank outside) or ``"finer"``
``heading_marker``      False    a square in front of every agent in the RL grids and state
``heading_channels``    False    the agent's own heading as two constant channels, appended
======================  =======  =============================================================

Presets: ``small``, ``book`` (``small`` with ``shaping=0.5``), ``few_pucks`` (``book`` with one
or two pucks and 500 decisions: episodes that trained teams can finish) and the stages of the
curriculum, ``stage0`` .. ``stage3`` (see :data:`PRESETS` and :func:`curriculum`).

Version history: v0 (hevbook 0.1.0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..sensors.grid import Channel, Footprints
from ..sim.world import CT_PUCK, SUBSTEPS
from .base import ArenaEnv
from .options import Option, camera_options, float_in, frame_options, int_in, is_bool

ARENA_LENGTH = 70.0  # east-west, overall (design notes: Planar Construction)
ARENA_WIDTH = 40.0  # north-south (design notes: Planar Construction)
CAP_RADIUS = ARENA_WIDTH / 2  # radius of the two half-disc caps (design notes: Planar Construction)
HALF_STRAIGHT = (ARENA_LENGTH - ARENA_WIDTH) / 2  # the straight section is 30 long
CAP_SEGMENTS = 16  # design: wall boxes per cap; the polygon bulges < 0.1 beyond the circle
WALL_THICKNESS = 1.0  # design, as Push Block
WALL_HEIGHT = 2.0  # design, for the cameras: a 1.35-high camera sees the wall's colour
AGENT_RADIUS = 1.5  # design notes: Agents and controllers
AGENT_MASS = 10.0  # design notes: Agents and controllers
#: u/s; design. The original's drive is a third of the other envs' (1 u/s gained per physics
#: step, not 3), which in our model would be about 5/3 u/s against Push Block's 5; we take 3 u/s,
#: so that the arena, nearly three times as long, is crossed in about 230 decisions.
AGENT_SPEED = 3.0
AGENT_PUSH = 300.0  # N; design: 3 u/s within one decision when free, 60 x a puck's friction
PUCK_RADIUS = 1.5  # design notes: Planar Construction
PUCK_MASS = 1.0  # design notes: Planar Construction
MAX_PUCKS = 16  # the paper: 2 to 16 pucks per round
#: N; design. The original's pucks have no drag, but a Unity rigid body still rubs on the floor;
#: a top-down model needs this Coulomb friction (mu = 0.5 at g = 9.81) or a pushed puck would
#: slide forever. A puck let go at 3 u/s stops within 0.9 u.
PUCK_FRICTION_FORCE = 0.5 * 9.81 * PUCK_MASS
PUCK_FRICTION_TORQUE = 2 / 3 * PUCK_FRICTION_FORCE * PUCK_RADIUS  # uniform pressure on a disc
PUCK_HEIGHT = 1.0  # design, for the cameras
PLACEMENT_REWARD = 12.0  # group reward for placing every puck (design notes: Planar Construction)
#: design: with ``shaping`` s, a puck brought this many units nearer to placement earns s times
#: its placement reward (see the module docstring, **Rewards**).
SHAPING_DISTANCE = 10.0
TARGETS_PER_PUCK = 1.5  # design notes: Planar Construction
TARGET_RADIUS = 0.5  # design: footprint of a target point in the grids
SPAWN_GAP = 0.5  # design: free space between any two spawned discs and between them and walls
#: design: pucks, and the targets "sampled like the pucks"
#: (:ref:`design notes <design-planar-construction>`), start this
#: far inside the wall, so that an agent fits between any puck and the wall: at the start every
#: puck can be pushed in every direction. (A puck against a wall can only slide along it.)
OBJECT_MARGIN = PUCK_RADIUS + 2 * AGENT_RADIUS + SPAWN_GAP
SPAWN_POOL = 1024  # candidate points drawn per layout attempt
SPAWN_ATTEMPTS = 200  # layouts tried before giving up
RL_ROWS, RL_COLS = 32, 64  # the paper's Table 1 (32 x 64)
GT_ROWS, GT_COLS = 64, 128  # design notes: Grid sensors
GRID_MARGIN = 1.024  # grids cover the arena plus 2.4 % so the walls show at the edges
_NO_BOXES = np.zeros((0, 7))  # the moving footprints are all discs

#: the six pieces of walls and floor, in the order of ``env.piece_colors``.
PIECES = ("north_wall", "south_wall", "west_wall", "east_wall", "west_floor", "east_floor")
#: design: the colours of the pieces without ``randomize_colors``, all different.
PIECE_COLORS = np.array([[70, 110, 180], [200, 170, 60], [90, 160, 90], [160, 90, 160],
                         [190, 190, 190], [150, 150, 150]], dtype=np.uint8)

#: The authors' curriculum (:ref:`design notes <design-planar-construction>`): pucks 1-2 up to 8-16,
#: threshold 32 down
#: to 4, as ``(min_pucks, max_pucks, distance_threshold)`` per stage; design in between.
CURRICULUM = ((1, 2, 32.0), (2, 4, 16.0), (4, 8, 8.0), (8, 16, 4.0))


def curriculum(stage: int) -> dict:
    """The options of curriculum stage ``stage`` (0 .. 3): few pucks and a large threshold
    first, the paper's hardest setting last.

    Args:
        stage: an integer in ``0 .. 3``.

    Returns:
        ``{"min_pucks", "max_pucks", "distance_threshold"}``, to pass as env options.

    Raises:
        ValueError: for a stage outside ``0 .. len(CURRICULUM) - 1``.
    """
    if isinstance(stage, bool) or not isinstance(stage, (int, np.integer)) \
            or not 0 <= stage < len(CURRICULUM):
        raise ValueError(f"unknown curriculum stage {stage!r}; allowed: an integer in "
                         f"[0, {len(CURRICULUM) - 1}]")
    lo, hi, threshold = CURRICULUM[stage]
    return {"min_pucks": lo, "max_pucks": hi, "distance_threshold": threshold}


def stadium_signed_distance(points) -> np.ndarray:
    """Signed distance from points ``(..., 2)`` to the stadium's inner boundary (the ideal
    curve, not the wall polygon): negative inside, positive outside.

    Args:
        points: world points ``(..., 2)``.

    Returns:
        float64 ``(...)``.
    """
    p = np.asarray(points, dtype=np.float64)
    dx = p[..., 0] - np.clip(p[..., 0], -HALF_STRAIGHT, HALF_STRAIGHT)
    return np.hypot(dx, p[..., 1]) - CAP_RADIUS


@dataclass(frozen=True)
class Piece:
    """One of the six wall and floor pieces, for renderers and cameras.

    Attributes:
        name: one of :data:`PIECES`.
        kind: ``"wall"`` or ``"floor"``.
        polygons: convex polygons ``(K, 2)`` in world coordinates, counter-clockwise.
        height: how high the piece stands (0 for the floor).
    """

    name: str
    kind: str
    polygons: tuple
    height: float


def _box_corners(center, size, angle) -> np.ndarray:
    w, h = size
    c, s = math.cos(angle), math.sin(angle)
    local = np.array([(-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)])
    return np.asarray(center) + local @ np.array([[c, s], [-s, c]])


def _stadium_layout():
    """The wall boxes ``(center, (w, h), angle, piece)`` and the six pieces."""
    t, R = WALL_THICKNESS, CAP_RADIUS
    straight = 2 * HALF_STRAIGHT + 2 * t  # reaches a little into the caps, so the ring is closed
    walls = [((0.0, R + t / 2), (straight, t), 0.0, 0), ((0.0, -R - t / 2), (straight, t), 0.0, 1)]
    dphi = math.pi / CAP_SEGMENTS
    # Each cap box's inner face is tangent to the circle, so the interior polygon contains the
    # disc; its length makes neighbouring boxes meet at their outer faces (no gaps).
    length = 2 * (R + t) * math.tan(dphi / 2)
    vertices = {}  # per cap, the inner polygon's vertices from north to south or back
    for piece, cx, start in ((2, -HALF_STRAIGHT, math.pi / 2), (3, HALF_STRAIGHT, -math.pi / 2)):
        for k in range(CAP_SEGMENTS):
            phi = start + (k + 0.5) * dphi
            c = (cx + (R + t / 2) * math.cos(phi), (R + t / 2) * math.sin(phi))
            walls.append((c, (t, length), phi, piece))
        r_vertex = R / math.cos(dphi / 2)
        vertices[piece] = [(cx + r_vertex * math.cos(start + k * dphi),
                            r_vertex * math.sin(start + k * dphi))
                           for k in range(CAP_SEGMENTS + 1)]
    pieces = []
    for i in range(4):
        pieces.append(Piece(PIECES[i], "wall", tuple(_box_corners(c, wh, a)
                                                      for c, wh, a, p in walls if p == i),
                            WALL_HEIGHT))
    # The floor reaches the walls' inner faces: the straight walls' (y = +-R) up to where they
    # cross the first cap box's inner face, then the caps' inner polygon.
    (x0, y0), (x1, y1) = vertices[3][0], vertices[3][1]
    corner = x0 + (-R - y0) / (y1 - y0) * (x1 - x0)
    west = [(0.0, R), (-corner, R)] + vertices[2][1:-1] + [(-corner, -R), (0.0, -R)]  # CCW
    east = [(0.0, -R), (corner, -R)] + vertices[3][1:-1] + [(corner, R), (0.0, R)]  # CCW
    for name, poly in (("west_floor", west), ("east_floor", east)):
        pieces.append(Piece(name, "floor", (np.array(poly),), 0.0))
    return walls, tuple(pieces)


_WALLS, _PIECES = _stadium_layout()

#: saturation and value of the colours drawn with ``color_hues`` lie in [COLOR_MIN_SV, 1]: grey
#: and near-black colours have no hue to hold out.
COLOR_MIN_SV = 0.25


def _hue_band(x):
    if x is None:
        return None
    if (not isinstance(x, (tuple, list)) or len(x) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                   for v in x)
            or not 0.0 <= float(x[0]) < float(x[1]) <= 360.0):
        return "None or a pair (lo, hi) of hues in degrees with 0 <= lo < hi <= 360"
    return None


def hsv_to_rgb(h, s, v) -> np.ndarray:
    """RGB ``uint8`` colours of hues ``h`` (degrees), saturations ``s`` and values ``v`` (0..1).

    Args:
        h: array of hues in ``[0, 360)``.
        s: array of saturations in ``[0, 1]``, the shape of ``h``.
        v: array of values in ``[0, 1]``, the shape of ``h``.

    Returns:
        ``uint8`` array of shape ``h.shape + (3,)``.
    """
    h, s, v = (np.asarray(a, dtype=np.float64) for a in (h, s, v))
    k = np.stack([(5.0 + h / 60.0) % 6.0, (3.0 + h / 60.0) % 6.0, (1.0 + h / 60.0) % 6.0], -1)
    rgb = v[..., None] - (v * s)[..., None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.round(255.0 * rgb).astype(np.uint8)


OPTIONS = {
    "n_agents": Option(6, int_in(1, 8), "number of agents"),
    "min_pucks": Option(2, int_in(1, MAX_PUCKS), "fewest pucks in an episode"),
    "max_pucks": Option(MAX_PUCKS, int_in(1, MAX_PUCKS), "most pucks in an episode"),
    "distance_threshold": Option(4.0, float_in(1.0, 32.0),
                                 "a puck this close to a target point is placed"),
    "max_steps": Option(1000, int_in(1, 100_000), "decisions before truncation"),
    "shaping": Option(0.0, float_in(0.0, 1.0),
                      "weight of the potential-based puck-progress reward (0: the paper's)"),
    "randomize_colors": Option(False, is_bool,
                               "draw new colours for the six wall and floor pieces every step"),
    "color_hues": Option(None, _hue_band,
                         "None, or (lo, hi): random colours only of hues in [lo, hi) degrees"),
    # one forward camera per agent (design notes: Cameras)
    **camera_options((0.0,)),
    # controller, ego extent and heading markers (hevbook.envs.options.frame_options)
    **frame_options(),
}

#: Named presets: smaller versions of the same task for the training chapters.
PRESETS = {
    # Two to four pucks and a threshold twice the paper's: a random policy sometimes places one,
    # so learning starts, and 300 decisions are enough to cross the arena and back.
    "small": {"min_pucks": 2, "max_pucks": 4, "distance_threshold": 8.0, "max_steps": 300},
    # ``small`` with the puck-progress reward, for the book's budget of a few hundred episodes:
    # in ``small`` a random team places a puck in about one episode of fifteen, too rare to learn
    # from; every push towards a target now pays a little, and what a team earns from that over
    # an episode depends only on where the pucks end up. (Three agents on one or two pucks,
    # twice the decisions for the same agent steps, learnt nothing in 300 k: its agents seldom
    # meet a puck.)
    "book": {"min_pucks": 2, "max_pucks": 4, "distance_threshold": 8.0, "max_steps": 300,
             "shaping": 0.5},
    # ``book`` with episodes a trained team can finish, so that episode length compares the
    # frames in the fair Table 3: one or two pucks (two or three target points) and 500
    # decisions. No team trained on ``book`` finished one of 1,500 evaluation episodes; here the
    # scripted team places every puck of seeds 0-19 in 115 decisions on average (world frame)
    # and a random team none in 500.
    "few_pucks": {"min_pucks": 1, "max_pucks": 2, "distance_threshold": 8.0, "max_steps": 500,
                  "shaping": 0.5},
    **{f"stage{k}": curriculum(k) for k in range(len(CURRICULUM))},
}


class PlanarConstructionEnv(ArenaEnv):
    __doc__ = __doc__
    NAME = "planar_construction"
    OPTIONS = OPTIONS
    PRESETS = PRESETS
    KINDS = ("wall", "target", "puck", "placed_puck", "agent")
    DELIVERY_EVENTS = ("puck_placed",)
    RL_CHANNELS = (Channel("target", {"target": 1.0}),
                   Channel("puck", {"puck": 1.0, "placed_puck": 0.5}),
                   Channel("self"), Channel("allies"), Channel("wall", {"wall": 1.0}))
    GT_CHANNELS = (Channel("puck", {"puck": 1.0, "placed_puck": 1.0}), Channel("agent"))
    RL_GRID = (RL_ROWS, RL_COLS)
    GT_GRID = (GT_ROWS, GT_COLS)
    AGENT_SHAPE = "disc"
    AGENT_SIZE = AGENT_RADIUS
    AGENT_MASS = AGENT_MASS
    AGENT_SPEED = AGENT_SPEED
    AGENT_PUSH = AGENT_PUSH
    KIND_HEIGHTS = {"wall": WALL_HEIGHT, "target": 0.0, "puck": PUCK_HEIGHT,
                    "placed_puck": PUCK_HEIGHT, "agent": 1.0}
    #: the wall boxes ``(center, (w, h), angle, piece index)``; they never move.
    walls = _WALLS
    #: the six wall and floor pieces (:class:`Piece`), in the order of ``piece_colors``.
    pieces = _PIECES

    @classmethod
    def _check_option_relations(cls, o):
        if o["min_pucks"] > o["max_pucks"]:
            raise ValueError(f"option min_pucks={o['min_pucks']!r} is larger than "
                             f"max_pucks={o['max_pucks']!r}; allowed: min_pucks <= max_pucks")
        if o["color_hues"] is not None and not o["randomize_colors"]:
            raise ValueError(f"color_hues={o['color_hues']!r} needs randomize_colors=True "
                             f"(the fixed colours have no hue band); allowed: color_hues=None, "
                             f"or randomize_colors=True with it")

    def inside_arena(self, points) -> np.ndarray:
        """Whether world points ``(..., 2)`` lie inside the stadium (its wall polygon bulges
        at most 0.1 beyond the ideal curve).

        Args:
            points: world points ``(..., 2)``.

        Returns:
            bool ``(...)``.
        """
        return stadium_signed_distance(points) <= 0.1 + 1e-9

    def _configure(self):
        o = self.options
        self.n_agents = o["n_agents"]
        self.max_steps = o["max_steps"]
        self.distance_threshold = float(o["distance_threshold"])
        # -1 / limit per physics step (design notes: Planar Construction), SUBSTEPS physics steps a
        # decision
        self.time_penalty_per_step = -1.0 / self.max_steps
        self.shaping = float(o["shaping"])
        self.rl_cell_size = ARENA_WIDTH * GRID_MARGIN / RL_ROWS
        self.gt_cell_size = ARENA_WIDTH * GRID_MARGIN / GT_ROWS
        self.piece_colors = PIECE_COLORS.copy()
        k = {name: i for i, name in enumerate(self.KINDS)}
        self._k_puck, self._k_placed = k["puck"], k["placed_puck"]

    # -- layout -----------------------------------------------------------------------------
    def _build(self, rng):
        world, o = self._world, self.options
        for c, wh, angle, _piece in self.walls:
            world.add_static_box(c, wh, angle)
        self.n_pucks = int(rng.integers(o["min_pucks"], o["max_pucks"] + 1))
        self.n_targets = int(math.floor(TARGETS_PER_PUCK * self.n_pucks + 0.5))
        self.targets, pucks, agents = self._sample_layout(rng)
        self._target_xy = (self.targets[:, 0].copy(), self.targets[:, 1].copy())
        self._pucks = [
            world.add_sliding_body("disc", PUCK_RADIUS, PUCK_MASS, p, 0.0,
                                   friction_force=PUCK_FRICTION_FORCE,
                                   friction_torque=PUCK_FRICTION_TORQUE, collision_type=CT_PUCK)
            for p in pucks]
        self.placed = np.zeros(self.n_pucks, dtype=bool)
        self._potential = self.shaping_potential(pucks)
        self._puck_radius = np.full(self.n_pucks, PUCK_RADIUS)
        for i, p in enumerate(agents):
            body, control = world.add_agent("disc", AGENT_RADIUS, AGENT_MASS, AGENT_PUSH, p,
                                            float(rng.uniform(-np.pi, np.pi)))
            self._bodies[i], self._controls[i] = body, control
        # Colours get their own generator, seeded from the episode's, so that the layouts of
        # later episodes do not depend on how many steps drew colours.
        self._color_rng = np.random.default_rng(int(rng.integers(2 ** 63)))
        self._draw_colors()

    def _sample_layout(self, rng):
        """Targets, pucks and agents obeying the start rules (module docstring), drawn by
        rejection: a layout whose pucks cannot all be placed far enough from the targets and
        clear of each other is drawn again."""
        threshold = self.distance_threshold
        for _ in range(SPAWN_ATTEMPTS):
            targets = self._interior_points(rng, self.n_targets, OBJECT_MARGIN)
            pool = self._interior_points(rng, SPAWN_POOL, OBJECT_MARGIN)
            d2 = ((pool[:, None, :] - targets[None]) ** 2).sum(-1).min(axis=1)
            pucks = self._clear_subset(pool[d2 > threshold ** 2], PUCK_RADIUS, self.n_pucks, [])
            if pucks is None:
                continue
            pool = self._interior_points(rng, SPAWN_POOL, AGENT_RADIUS + SPAWN_GAP)
            agents = self._clear_subset(pool, AGENT_RADIUS, self.n_agents,
                                        [(p, PUCK_RADIUS) for p in pucks])
            if agents is not None:
                return targets, pucks, agents
        raise RuntimeError(f"could not lay out {self.n_pucks} pucks farther than "
                           f"distance_threshold={threshold!r} from {self.n_targets} targets in "
                           f"{SPAWN_ATTEMPTS} attempts; use fewer pucks or a smaller threshold")

    @staticmethod
    def _interior_points(rng, n, margin):
        """``n`` points uniform in the stadium, at least ``margin`` inside its boundary."""
        out, have = [], 0
        while have < n:
            p = rng.uniform((-ARENA_LENGTH / 2, -ARENA_WIDTH / 2),
                            (ARENA_LENGTH / 2, ARENA_WIDTH / 2), size=(n + 16, 2))
            p = p[stadium_signed_distance(p) <= -margin]
            out.append(p)
            have += len(p)
        return np.concatenate(out)[:n]

    @staticmethod
    def _clear_subset(candidates, radius, n, placed):
        """The first ``n`` candidates, in order, that keep ``SPAWN_GAP`` from each other and
        from the ``placed`` discs ``(center, radius)``; ``None`` if there are not enough."""
        centers = [np.asarray(c) for c, _ in placed]
        radii = [r for _, r in placed]
        chosen = []
        for p in candidates:
            if centers:
                d2 = ((np.array(centers) - p) ** 2).sum(axis=1)
                if (d2 < (np.array(radii) + radius + SPAWN_GAP) ** 2).any():
                    continue
            centers.append(p)
            radii.append(radius)
            chosen.append((float(p[0]), float(p[1])))
            if len(chosen) == n:
                return chosen
        return None

    def _draw_colors(self):
        hues = self.options["color_hues"]
        if self.options["randomize_colors"] and hues is not None:
            n = len(PIECES)
            self.piece_colors = hsv_to_rgb(self._color_rng.uniform(hues[0], hues[1], n),
                                           self._color_rng.uniform(COLOR_MIN_SV, 1.0, n),
                                           self._color_rng.uniform(COLOR_MIN_SV, 1.0, n))
        elif self.options["randomize_colors"]:
            self.piece_colors = self._color_rng.integers(0, 256, size=(len(PIECES), 3),
                                                         dtype=np.uint8)
        else:
            self.piece_colors = PIECE_COLORS.copy()

    def _pre_physics(self):
        if self.options["randomize_colors"]:
            self._draw_colors()

    # -- footprints -------------------------------------------------------------------------
    def _static_footprints(self):
        # The targets never move within an episode, so the world grid draws them only once.
        boxes = [("wall", c, wh, angle) for c, wh, angle, _ in self.walls]
        discs = [("target", tuple(t), TARGET_RADIUS) for t in self.targets]
        return Footprints.build(self.KINDS, boxes, discs)

    def _moving_bodies(self):
        return self._pucks

    def _packed_footprints(self, agent_poses):
        """The agents' and pucks' discs, rows in the order of the pose read (agents, then the
        pucks): only their centres are written each step (and the pucks' kinds when one is
        placed)."""
        self._read_poses()
        if getattr(self, "_packed_layout", None) is not self._layout_key or \
                self._packed_placed is not self.placed:
            live = self._pose_agents
            n = len(live) + self.n_pucks
            discs = np.empty((n, 5))
            discs[:len(live), 2] = self.AGENT_SIZE
            discs[:len(live), 3] = self.KINDS.index("agent")
            discs[:len(live), 4] = live
            discs[len(live):, 2] = self._puck_radius
            discs[len(live):, 3] = np.where(self.placed, self._k_placed, self._k_puck)
            discs[len(live):, 4] = -1.0
            self._packed_discs = discs
            self._packed_layout, self._packed_placed = self._layout_key, self.placed
        self._packed_discs[:, 0:2] = self._pose_read[:, 0:2]
        return _NO_BOXES, self._packed_discs

    def _dynamic_footprints(self, agent_poses):
        agents = self._agent_parts(agent_poses)
        cat = np.concatenate
        kind = np.where(self.placed, self._k_placed, self._k_puck)
        return Footprints(
            self.KINDS,
            disc_center=cat([self.puck_positions(), agents["disc_center"]]),
            disc_radius=cat([self._puck_radius, agents["disc_radius"]]),
            disc_kind=cat([kind, agents["disc_kind"]]),
            disc_agent=cat([np.full(self.n_pucks, -1), agents["disc_agent"]]))

    # -- rules ------------------------------------------------------------------------------
    def _resolve_events(self):
        events = []
        waiting = np.flatnonzero(~self.placed)
        distance = self._target_distances(self.puck_positions()) if waiting.size else None
        if waiting.size:
            newly = waiting[distance[waiting] <= self.distance_threshold]
            if newly.size:
                self.placed = self.placed.copy()
                self.placed[newly] = True
                events = ["puck_placed"] * int(newly.size)
        reward = PLACEMENT_REWARD / self.n_pucks * len(events)
        if self.shaping:
            potential = self._potential_of(distance)
            reward += potential - self._potential
            self._potential = potential
        self.success = bool(self.placed.all())
        return reward, events, [], self.success

    # -- for heuristics, cameras and renderers ----------------------------------------------
    def puck_positions(self) -> np.ndarray:
        """``(n_pucks, 2)`` centres of the pucks (placed ones included), read once per
        decision like :meth:`~hevbook.envs.base.ArenaEnv.agent_poses` (the rules, the grids and a
        heuristic share it)."""
        self._read_poses()
        return self._moving_poses[:, :2].copy()

    def shaping_potential(self, pucks=None) -> float:
        """The potential of the puck-progress reward (module docstring, **Rewards**): minus
        ``shaping`` times the placement reward of one puck times, summed over the unplaced
        pucks, how far each is from being placed (its distance to the nearest target point
        beyond the threshold) in units of ``SHAPING_DISTANCE``. 0 when ``shaping`` is 0 or every
        puck is placed.

        Args:
            pucks: puck centres ``(n_pucks, 2)``, or ``None`` for the pucks' positions now.

        Returns:
            The potential, a float <= 0.
        """
        if not self.shaping:
            return 0.0
        pucks = self.puck_positions() if pucks is None else np.asarray(pucks, float)
        return self._potential_of(self._target_distances(pucks))

    def _target_distances(self, pucks) -> np.ndarray:
        """Each puck's distance to its nearest target point, ``(n_pucks,)``."""
        tx, ty = self._target_xy
        dx = pucks[:, 0:1] - tx
        dy = pucks[:, 1:2] - ty
        return np.sqrt((dx * dx + dy * dy).min(axis=1))

    def _potential_of(self, distance) -> float:
        """:meth:`shaping_potential` from the pucks' target distances (``None``: all placed)."""
        if not self.shaping or distance is None or self.placed.all():
            return 0.0
        gap = np.maximum(distance[~self.placed] - self.distance_threshold, 0.0)
        return float(-self.shaping * PLACEMENT_REWARD / self.n_pucks
                     * gap.sum() / SHAPING_DISTANCE)

    def nearest_targets(self, points=None) -> np.ndarray:
        """The nearest target point to each of ``points`` ``(n, 2)`` (default: the pucks).

        Args:
            points: world points ``(n, 2)``, or ``None`` for the pucks' positions.

        Returns:
            float64 ``(n, 2)``.
        """
        points = self.puck_positions() if points is None else np.asarray(points, float)
        d2 = ((points[:, None, :] - self.targets[None]) ** 2).sum(-1)
        return self.targets[d2.argmin(axis=1)]

    def agent_vectors(self) -> np.ndarray:
        """The authors' extra 4-vector per agent (:ref:`design notes <design-planar-construction>`),
        ``(n_agents, 4)``:
        the agent's velocity / ``AGENT_SPEED`` along its frame's right and up (world: east,
        north; ego: right, forward), the distance to the nearest target point / 32, and that
        point's bearing from "up", counter-clockwise, / 180 deg."""
        poses = self.agent_poses()
        vel = np.array([body.velocity for body in self._bodies], dtype=np.float64)
        up = np.full(self.n_agents, np.pi / 2) if self.frame == "world" else poses[:, 2]
        c, s = np.cos(up), np.sin(up)  # up = (c, s), right = (s, -c)
        v = np.stack([vel[:, 0] * s - vel[:, 1] * c, vel[:, 0] * c + vel[:, 1] * s], axis=1)
        d = self.nearest_targets(poses[:, :2]) - poses[:, :2]
        bearing = (np.arctan2(d[:, 1], d[:, 0]) - up + np.pi) % (2 * np.pi) - np.pi
        return np.column_stack([v / AGENT_SPEED, np.hypot(d[:, 0], d[:, 1]) / 32.0,
                                np.degrees(bearing) / 180.0])

    @property
    def physics_steps(self) -> int:
        """Physics steps so far in this episode."""
        return self.num_steps * SUBSTEPS


def planar_construction_heuristic(env: PlanarConstructionEnv, observations=None) -> dict:
    """A scripted team (privileged state): each agent takes an unplaced puck (greedy
    assignment, distinct pucks while there are enough), walks round to the point behind the
    puck on the far side from the puck's nearest target, then pushes it there.

    Args:
        env: a reset env, in any frame.
        observations: not read (the signature of :mod:`hevbook.envs.rollout` policies).

    Returns:
        ``{agent: action}`` for every live agent, in the env's frame.
    """
    actions = {a: env.action_toward(a, (0.0, 0.0)) for a in env.agents}
    todo = np.flatnonzero(~env.placed)
    if todo.size == 0 or not env.agents:
        return actions
    poses = env.agent_poses()
    every_puck = env.puck_positions()
    p = every_puck[todo]
    to_target = env.nearest_targets(p) - p
    u = to_target / np.maximum(np.linalg.norm(to_target, axis=1, keepdims=True), 1e-9)
    contact = AGENT_RADIUS + PUCK_RADIUS
    behind = p - u * (contact + 0.3)
    # A behind point in the wall cannot be reached: take the nearest reachable point instead,
    # and push obliquely from there (a puck at the wall can only slide along it).
    depth = stadium_signed_distance(behind) + AGENT_RADIUS + 0.2
    outside = depth > 0
    if outside.any():
        b = behind[outside]
        centre = np.column_stack([np.clip(b[:, 0], -HALF_STRAIGHT, HALF_STRAIGHT),
                                  np.zeros(len(b))])
        inward = (centre - b) / np.maximum(np.linalg.norm(centre - b, axis=1, keepdims=True),
                                           1e-9)
        behind[outside] = b + inward * depth[outside, None]
        push = p[outside] - behind[outside]
        u[outside] = push / np.maximum(np.linalg.norm(push, axis=1, keepdims=True), 1e-9)
    live = [env.agent_name_mapping[a] for a in env.agents]
    pos = poses[live, :2]
    # Greedy assignment, cheapest (agent, puck) pair first; a puck near its target is cheaper,
    # so nearly finished work is finished first.
    cost = np.linalg.norm(pos[:, None] - behind[None], axis=2) \
        + 0.5 * np.linalg.norm(to_target, axis=1)[None]
    assignment = {}
    for flat in np.argsort(cost, axis=None):
        ai, pj = divmod(int(flat), len(todo))
        if ai not in assignment and pj not in assignment.values():
            assignment[ai] = pj
            if len(assignment) == min(len(live), len(todo)):
                break
    for ai, pj in assignment.items():
        agent = env.possible_agents[live[ai]]
        rel = pos[ai] - p[pj]
        along = float(rel @ u[pj])  # negative: behind the puck
        side = rel - along * u[pj]
        lateral = float(np.linalg.norm(side))
        if along < 0 and lateral < 1.0:
            # lined up behind: push through the puck's centre towards the target
            actions[agent] = env.action_toward(
                agent, -rel / max(float(np.linalg.norm(rel)), 1e-9) + u[pj])
            continue
        # Three regions with margins between them, so that no agent dithers on a boundary:
        if along <= -(contact + 0.1):
            # behind the puck already: close in on the line behind it, the further back the
            # further out, so that even a compass heading never takes the agent forward
            goal = behind[pj] - u[pj] * (0.5 * min(lateral, 3.0))
        elif lateral < contact + 0.5:
            # beside or in front: step out sideways (away from a wall on that side, backwards)
            n = side / lateral if lateral > 1e-6 else np.array([-u[pj, 1], u[pj, 0]])
            goal = p[pj] + n * (contact + 1.0) + u[pj] * along
            if stadium_signed_distance(goal) > -AGENT_RADIUS:
                goal = pos[ai] - u[pj] * contact
        else:
            goal = pos[ai] - u[pj] * (along + contact + 0.6)  # clear sideways: go back
        direction = goal - pos[ai]
        direction = direction / max(float(np.linalg.norm(direction)), 1e-9)
        # walking, not pushing: keep clear of the other pucks so as not to shove them about
        away = pos[ai] - every_puck
        dist = np.linalg.norm(away, axis=1)
        near = dist < contact + 1.5
        near[todo[pj]] = False
        for d, r in zip(away[near], dist[near]):
            d = d / max(r, 1e-9)
            if d @ direction < 0:  # heading towards it: slide round it
                tangent = np.array([-d[1], d[0]])
                tangent = tangent if tangent @ direction >= 0 else -tangent
                direction = direction + (contact + 1.5 - r) / 1.5 * (0.5 * d + tangent)
        actions[agent] = env.action_toward(agent, direction)
    return actions
