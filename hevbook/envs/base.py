"""What the three environments share: controllers, the step skeleton and observations.

Each environment subclasses :class:`ArenaEnv` and supplies its layout (``_build``), its events
(``_resolve_events``) and its footprints (``_dynamic_footprints``). The base class owns the
PettingZoo Parallel API, input checking, the two controllers and the grid observations, so the
rules read the same in every env:

* ``world`` agents act with ``MultiDiscrete([3, 3])``: branch 0 is none / north / south, branch 1
  is none / east / west; the agent snaps to that compass heading and pushes forward
  (:ref:`design notes <design-agents>`).
* ``ego`` and ``ego_forward`` agents act with ``Discrete(7)``: no-op, forward, back, turn left,
  turn right, strafe left, strafe right; turns are 200 deg/s, strafes push at 0.75 of forward.
* One ``step()`` is one decision: the action is held for 5 physics steps of 0.02 s.

The controller follows the frame unless the ``controller`` option says otherwise
(:func:`~hevbook.envs.options.frame_options`, shared by every env): ``"compass"`` is the world agents' controller and
``"turn"`` the ego agents', so that a frame's observations can be paired with the other
frame's controller (the action space follows the controller). The same options give the ego
grids an extent of their own (``ego_extent``), and can mark every agent's heading in the RL grids
(``heading_marker``) or give each agent its own heading as two channels (``heading_channels``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..sensors.grid import BACKENDS, FRAMES, Channel, Footprints, GridSensor
from ..sim.world import PHYSICS_DT, SUBSTEPS, PhysicsWorld
from .options import HEADING_CHANNELS, HEADING_MARKER_SIZE, Option

#: turn rate of ego agents (:ref:`design notes <design-agents>`: 200 deg/s, 4 deg per physics step).
TURN_RATE = math.radians(200.0)
#: strafe push relative to forward (:ref:`design notes <design-agents>`).
STRAFE_FACTOR = 0.75

EGO_ACTIONS = ("noop", "forward", "back", "turn_left", "turn_right", "strafe_left", "strafe_right")
#: world-frame branches: [ns][ew] -> compass heading in radians (None: stand still);
#: ns is none / north / south, ew is none / east / west.
_COMPASS = tuple(tuple(None if (ns, ew) == (0, 0) else
                       math.atan2((0.0, 1.0, -1.0)[ns], (0.0, 1.0, -1.0)[ew])
                       for ew in range(3)) for ns in range(3))


class EpisodeOver(RuntimeError):
    """Raised by ``step()`` when no agent is alive (the episode ended; call ``reset()``)."""


class ArenaEnv(ParallelEnv):
    """Base class of the hevbook environments (PettingZoo Parallel API).

    Subclasses set ``NAME``, ``OPTIONS``, ``PRESETS``, ``KINDS``, ``RL_CHANNELS``,
    ``GT_CHANNELS``, the grid geometry and the agent's physics constants, and implement
    ``_build``, ``_dynamic_footprints`` and ``_resolve_events``.

    Args:
        frame: ``"world"``, ``"ego"`` or ``"ego_forward"``: the frame of the grid observation
            and, unless the ``controller`` option says otherwise, of the controller.
        render_mode: ``None`` or ``"rgb_array"`` (a top-down image).
        preset: a named preset of options (see ``PRESETS``), applied before ``options``.
        grid_backend: ``"numba"`` (compiled, the default) or ``"numpy"`` (the reference) for
            the grid sensors (see :class:`~hevbook.sensors.grid.GridSensor`); both give
            identical grids.
        **options: the env's options (see ``OPTIONS``).

    Raises:
        ValueError: unknown frame, render mode, preset, grid backend or option, or an option
            out of range.
    """

    NAME = "arena"
    #: event names (``infos[agent]["events"]``) that count as one object delivered: a block in
    #: the goal, a puck placed, the key through the door; see
    #: :meth:`~hevbook.envs.base.ArenaEnv.count_deliveries`.
    DELIVERY_EVENTS: tuple[str, ...] = ()
    OPTIONS: dict[str, Option] = {}
    PRESETS: dict[str, dict] = {}
    KINDS: tuple[str, ...] = ()
    RL_CHANNELS: tuple[Channel, ...] = ()
    GT_CHANNELS: tuple[Channel, ...] = ()
    RL_GRID = (32, 32)
    GT_GRID = (64, 64)
    # The defaults are the 1 x 1 cube agent of Push Block and Dungeon Escape (design notes:
    # Agents and controllers); Planar Construction overrides them for its disc agents.
    AGENT_SHAPE = "box"
    AGENT_SIZE = 1.0  # side of a box agent or radius of a disc agent
    AGENT_MASS = 10.0
    AGENT_SPEED = 5.0  # u/s, design
    AGENT_PUSH = 400.0  # N, design: full speed within one decision when nothing is in the way
    #: height of each footprint kind for the cameras (0: painted on the floor)
    KIND_HEIGHTS: dict[str, float] = {}
    metadata = {"render_modes": ["rgb_array"],
                "render_fps": int(round(1 / (SUBSTEPS * PHYSICS_DT))),
                "is_parallelizable": True}

    def __init__(self, frame: str = "world", render_mode: str | None = None,
                 preset: str | None = None, grid_backend: str = "numba", **options):
        if frame not in FRAMES:
            raise ValueError(f"unknown frame {frame!r}; allowed: {list(FRAMES)}")
        if grid_backend not in BACKENDS:
            raise ValueError(f"unknown grid_backend {grid_backend!r}; allowed: {list(BACKENDS)}")
        self.grid_backend = grid_backend
        allowed_modes = self.metadata["render_modes"]
        if render_mode is not None and render_mode not in allowed_modes:
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: None or "
                             f"{allowed_modes}")
        self.frame = frame
        self.render_mode = render_mode
        self.preset = preset
        self.options = self.resolve_options(preset, options)
        self.metadata = dict(self.metadata, name=f"{self.NAME}_{frame}")
        o = self.options
        if frame == "world" and o.get("ego_extent", 1.0) != 1.0:
            raise ValueError(f"option ego_extent={o['ego_extent']!r} applies to the ego frames, "
                             f"not frame 'world'; allowed: 1.0 in the world frame")
        #: ``"compass"`` or ``"turn"``: the option, or the frame's own controller
        self.controller = o.get("controller") or ("compass" if frame == "world" else "turn")
        self._configure()
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.agent_name_mapping = {a: i for i, a in enumerate(self.possible_agents)}
        self._ego_masks: dict[str, np.ndarray | None] = {}
        self.sensor = self._rl_sensor(frame)
        self._frame_sensors = {frame: self.sensor}
        self.state_sensor = self._make_sensor(
            "world", self.RL_GRID, self.rl_cell_size,
            tuple(Channel("agent") if c.name == "self" else c for c in self.RL_CHANNELS
                  if c.name != "allies"))
        #: the channels of the RL observation: the sensor's, the env's signal channels, then
        #: the agent's heading (``heading_channels``)
        self.channel_names = (self.sensor.channel_names + self._signal_channel_names()
                              + (HEADING_CHANNELS if o.get("heading_channels") else ()))
        obs_space = spaces.Box(0.0, 1.0, (len(self.channel_names), *self.sensor.shape),
                               dtype=np.float32)
        act_space = (spaces.MultiDiscrete([3, 3]) if self.controller == "compass"
                     else spaces.Discrete(len(EGO_ACTIONS)))
        self._observation_spaces = {a: obs_space for a in self.possible_agents}
        self._action_spaces = {a: act_space for a in self.possible_agents}
        self.state_space = spaces.Box(0.0, 1.0, self.state_sensor.obs_shape, dtype=np.float32)
        self.agents: list[str] = []
        self._rng = np.random.default_rng()
        self._world: PhysicsWorld | None = None
        self._poses_world = None
        self._poses_key = None
        self._layout_key = None
        self._ended = True

    # -- options ----------------------------------------------------------------------------
    @classmethod
    def resolve_options(cls, preset: str | None, options: dict) -> dict:
        """The defaults, updated by the preset, then by ``options``, all checked.

        Args:
            preset: a name in ``PRESETS``, or ``None``.
            options: option values by name, applied after the preset.

        Returns:
            Every option's value by name.

        Raises:
            ValueError: an unknown preset or option, an option out of range, or options that
                do not fit together.
        """
        if preset is not None and preset not in cls.PRESETS:
            raise ValueError(f"unknown preset {preset!r} for {cls.NAME}; allowed: "
                             f"{sorted(cls.PRESETS)}")
        merged = {name: opt.default for name, opt in cls.OPTIONS.items()}
        if preset is not None:
            merged.update(cls.PRESETS[preset])
        for name, value in options.items():
            if name not in cls.OPTIONS:
                raise ValueError(f"unknown option {name!r} for {cls.NAME}; allowed: "
                                 f"{sorted(cls.OPTIONS)}")
            merged[name] = value
        for name, value in merged.items():
            problem = cls.OPTIONS[name].check(value)
            if problem is not None:
                raise ValueError(f"option {name}={value!r} for {cls.NAME} is out of range; "
                                 f"allowed: {problem}")
        cls._check_option_relations(merged)
        return merged

    @classmethod
    def _check_option_relations(cls, options: dict) -> None:
        """Checks that involve several options (subclasses raise ``ValueError``)."""

    def _configure(self) -> None:
        """Derive sizes from the options (subclasses set ``n_agents``, cell sizes, ...)."""
        raise NotImplementedError

    def _make_sensor(self, frame, shape, cell_size, channels) -> GridSensor:
        return GridSensor(frame, shape, cell_size, channels, self.KINDS,
                          backend=self.grid_backend)

    def _rl_sensor(self, frame: str) -> GridSensor:
        """The RL grid sensor of ``frame``, with the ego extent of the options (the mask of
        ``ego_extent_mode="mask"`` goes to ``_ego_masks[frame]``)."""
        extent = float(self.options.get("ego_extent", 1.0))
        mode = self.options.get("ego_extent_mode", "mask")
        cell = self.rl_cell_size
        if frame != "world" and extent != 1.0 and mode == "finer":
            cell = cell * extent
        sensor = self._make_sensor(frame, self.RL_GRID, cell, self.RL_CHANNELS)
        self._ego_masks[frame] = (sensor.window_mask(extent) if frame != "world"
                                  and extent != 1.0 and mode == "mask" else None)
        return sensor

    def _signal_channel_names(self) -> tuple[str, ...]:
        """Names of the channels an env appends to the sensor's (see :meth:`_signal_channels`)."""
        return ()

    def _signal_channels(self, grids: np.ndarray, observers) -> np.ndarray:
        """The RL grids with the env's signal channels appended (none here).

        Args:
            grids: ``(len(observers), C, H, W)`` float32 from the RL sensor.
            observers: the agent indices of the grids' rows.

        Returns:
            ``(len(observers), len(channel_names), H, W)`` float32.
        """
        return grids

    def _rl_grids(self, frame: str, observers) -> np.ndarray:
        """The RL observation grids of ``observers`` in ``frame``: the sensor's grids, with the
        heading markers, the ego window, the env's signal channels and the heading channels."""
        if frame not in self._frame_sensors:
            self._frame_sensors[frame] = self._rl_sensor(frame)
        grids = self._sense(self._frame_sensors[frame], observers,
                            markers=self.options.get("heading_marker", False))
        mask = self._ego_masks.get(frame)
        if mask is not None:
            grids *= mask
        grids = self._signal_channels(grids, observers)
        if not self.options.get("heading_channels", False):
            return grids
        heading = self.agent_poses()[np.asarray(observers, dtype=np.int64), 2]
        n, c, h, w = grids.shape
        out = np.empty((n, c + 2, h, w), dtype=np.float32)
        out[:, :c] = grids
        out[:, c] = ((1.0 + np.cos(heading)) / 2.0)[:, None, None]
        out[:, c + 1] = ((1.0 + np.sin(heading)) / 2.0)[:, None, None]
        return out

    def ground_truth_sensor(self, frame: str) -> GridSensor:
        """The perception ground-truth grid (:ref:`design notes <design-grid-sensors>`) in
        ``frame``.

        Args:
            frame: ``"world"``, ``"ego"`` or ``"ego_forward"``.

        Returns:
            A :class:`~hevbook.sensors.grid.GridSensor` with the env's ground-truth channels.

        Raises:
            ValueError: for an unknown frame.
        """
        return self._make_sensor(frame, self.GT_GRID, self.gt_cell_size, self.GT_CHANNELS)

    # -- spaces -----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Space:
        """The observation space of ``agent``: a ``Box(0, 1, (channels, 32, 32), float32)``.

        Args:
            agent: one of ``possible_agents``.

        Raises:
            KeyError: for an unknown agent.
        """
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """The action space of ``agent``: ``MultiDiscrete([3, 3])`` for the ``compass``
        controller (the world frame's), ``Discrete(7)`` (see :data:`EGO_ACTIONS`) for ``turn``
        (the ego frames').

        Args:
            agent: one of ``possible_agents``.

        Raises:
            KeyError: for an unknown agent.
        """
        return self._action_spaces[agent]

    # -- reset / step -----------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode.

        Args:
            seed: seeds the episode's random layout; the same seed gives the same episode.
            options: accepted for the PettingZoo API and not read: an env's options are fixed
                when it is made (``make_env(name, **options)``).

        Returns:
            ``(observations, infos)`` for every agent.

        Raises:
            ValueError: for a seed that is not a non-negative integer or ``None``.
        """
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
            self._rng = np.random.default_rng(int(seed))
        self._world = PhysicsWorld()
        self.agents = list(self.possible_agents)
        self.num_steps = 0
        self._ended = False
        self.success = False  # set by the env when the task is done
        self._alive = np.ones(self.n_agents, dtype=bool)
        self._bodies: list = [None] * self.n_agents
        self._controls: list = [None] * self.n_agents
        self._build(self._rng)
        self._static = self._static_footprints()
        obs = self._observe()
        infos = {a: {"group_reward": 0.0, "events": []} for a in self.agents}
        return obs, infos

    def step(self, actions: dict):
        """Advance one decision (5 physics steps).

        Args:
            actions: one action for every live agent.

        Returns:
            ``(observations, rewards, terminations, truncations, infos)``.

        Raises:
            EpisodeOver: when the episode has ended.
            ValueError: for actions of unknown or removed agents, missing agents, or actions
                outside the action space.
        """
        if self._ended or self._world is None:
            raise EpisodeOver(f"step() called on an ended episode of {self.NAME}; "
                              f"call reset() first")
        self._check_actions(actions)
        # 1. apply the controllers
        for agent in self.agents:
            self._apply_action(self.agent_name_mapping[agent], actions[agent])
        # 2. advance the physics, collecting contact events
        self._pre_physics()
        self._world.step()
        self.num_steps += 1
        self.agent_poses()  # read the poses before any agent is removed from the world
        # 3. turn contacts and rules into events, rewards, removals and the end of the episode
        live_before = list(self.agents)
        group_reward, events, removed, terminated = self._resolve_events()
        group_reward += self.time_penalty_per_step
        truncated = (not terminated) and self.num_steps >= self.max_steps
        # 4. observe (removed agents get a final observation too), reward, end what must end
        if removed:
            for i in removed:
                self._alive[i] = False
            self.agents = [a for a in live_before if self._alive[self.agent_name_mapping[a]]]
            terminations = {a: bool(terminated or not self._alive[self.agent_name_mapping[a]])
                            for a in live_before}
        else:
            terminations = dict.fromkeys(live_before, bool(terminated))
        obs = self._observe(live_before)
        group_reward = float(group_reward)
        rewards = dict.fromkeys(live_before, group_reward)
        truncations = dict.fromkeys(live_before, bool(truncated))
        infos = {a: {"group_reward": group_reward, "events": list(events)} for a in live_before}
        if terminated or truncated or not self.agents:
            self.agents = []
            self._ended = True
        return obs, rewards, terminations, truncations, infos

    def _check_actions(self, actions) -> None:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict of agent name -> action, got "
                             f"{type(actions).__name__}")
        live = set(self.agents)
        extra = [a for a in actions if a not in live]
        if extra:
            dead = [a for a in extra if a in self.agent_name_mapping]
            what = "removed or finished" if dead else "unknown"
            raise ValueError(f"actions for {what} agents {sorted(map(str, extra))}; live agents: "
                             f"{self.agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for live agents {missing}")
        for agent, action in actions.items():
            if not self._valid_action(action):
                space = self._action_spaces[self.possible_agents[0]]
                allowed = ("two integers [ns, ew] each in {0, 1, 2} (MultiDiscrete([3, 3]))"
                           if self.controller == "compass"
                           else "an integer in 0..6 (Discrete(7))")
                raise ValueError(f"action {action!r} for {agent} is outside the action space "
                                 f"{space}; allowed: {allowed}")

    def _valid_action(self, action) -> bool:
        if self.controller == "compass":
            if type(action) is np.ndarray:
                if action.shape != (2,) or action.dtype.kind not in "iu":
                    return False
                ns, ew = action.tolist()
                return 0 <= ns <= 2 and 0 <= ew <= 2
            if isinstance(action, (list, tuple)) and len(action) == 2:
                return all(type(x) is int and 0 <= x <= 2 for x in action)
            return False
        if type(action) is int:
            return 0 <= action < len(EGO_ACTIONS)
        if isinstance(action, np.ndarray):
            return action.shape == () and action.dtype.kind in "iu" and 0 <= action < 7
        return isinstance(action, np.integer) and 0 <= action < len(EGO_ACTIONS)

    def _apply_action(self, i: int, action) -> None:
        """Set the agent's commanded velocity and heading change for the next decision."""
        body, control = self._bodies[i], self._controls[i]
        speed = self.AGENT_SPEED
        if self.controller == "compass":
            ns, ew = action.tolist() if type(action) is np.ndarray else action
            heading = _COMPASS[int(ns)][int(ew)]
            if heading is None:
                control.velocity = (0.0, 0.0)
                return
            body.angle = heading
            control.velocity = (speed * math.cos(heading), speed * math.sin(heading))
            return
        a = int(action)
        body.angular_velocity = (TURN_RATE if a == 3 else -TURN_RATE) if a in (3, 4) else 0.0
        if a == 0 or a in (3, 4):
            control.velocity = (0.0, 0.0)
            return
        h = body.angle
        fx, fy = math.cos(h), math.sin(h)
        if a == 1:
            v = (speed * fx, speed * fy)
        elif a == 2:
            v = (-speed * fx, -speed * fy)
        else:  # strafe: left is (-fy, fx)
            s = STRAFE_FACTOR * speed * (1.0 if a == 5 else -1.0)
            v = (-s * fy, s * fx)
        control.velocity = v

    def _pre_physics(self) -> None:
        """Hook before the physics of a decision (the dragon's walk)."""

    # -- observations -----------------------------------------------------------------------
    @classmethod
    def count_deliveries(cls, events) -> int:
        """How many of ``events`` (event names of one or more steps) delivered an object.

        Args:
            events: an iterable of event names.

        Returns:
            The number of them in ``DELIVERY_EVENTS``.
        """
        return sum(e in cls.DELIVERY_EVENTS for e in events)

    def agent_poses(self) -> np.ndarray:
        """``(n_agents, 3)`` pose ``(x, y, heading)`` of every agent (last pose if removed)."""
        self._read_poses()
        return self._last_poses

    def _moving_bodies(self) -> list:
        """The bodies besides the agents whose poses the footprints and rules read every step
        (blocks, pucks, the dragon), in a fixed order while the layout does not change."""
        return []

    def _read_poses(self) -> None:
        """Read every moving body's pose in one batch, once per physics step and layout.

        The live agents' poses go to ``_last_poses`` (a new array each time, so earlier ones
        stay as they were; removed agents keep their last pose), the poses of
        :meth:`_moving_bodies` to ``_moving_poses``. The read is redone only after a physics
        step, a new episode (a new world), or a body added or removed.
        """
        world = self._world
        key = (world.steps, world.layout_version)
        if self._poses_world is world and self._poses_key == key:
            return
        if self._poses_world is not world:
            self._last_poses = np.zeros((self.n_agents, 3))
        layout = (world, world.layout_version, self._alive.tobytes())
        if self._layout_key is None or self._layout_key[0] is not world or \
                self._layout_key[1:] != layout[1:]:
            live = np.array([i for i in np.flatnonzero(self._alive)
                             if self._bodies[i].space is not None], dtype=np.int64)
            moving = self._moving_bodies()
            self._pose_ids = np.array([self._bodies[i].id for i in live]
                                      + [b.id for b in moving], dtype=np.int64)
            self._pose_agents = live
            self._layout_key = layout
        poses = self._last_poses.copy()
        n_live = len(self._pose_agents)
        read = self._world.body_poses(self._pose_ids) if len(self._pose_ids) else \
            np.zeros((0, 3))
        poses[self._pose_agents] = read[:n_live]
        self._moving_poses = read[n_live:]
        self._pose_read = read
        self._last_poses, self._poses_world, self._poses_key = poses, world, key

    def footprints(self) -> Footprints:
        """Everything on the floor now: the static layout and the moving objects."""
        return Footprints.concat([self._static, self._dynamic_footprints(self.agent_poses())])

    def _agent_parts(self, agent_poses: np.ndarray) -> dict:
        """Footprint arrays of the live agents (boxes or discs tagged with their index), as
        keyword arguments of :class:`Footprints` for the agents' shape."""
        live = np.flatnonzero(self._alive)
        kind = np.full(live.size, self.KINDS.index("agent"), dtype=np.int64)
        if self.AGENT_SHAPE == "box":
            return dict(box_center=agent_poses[live, :2],
                        box_half=np.full((live.size, 2), self.AGENT_SIZE / 2),
                        box_angle=agent_poses[live, 2], box_kind=kind, box_agent=live)
        return dict(disc_center=agent_poses[live, :2],
                    disc_radius=np.full(live.size, self.AGENT_SIZE), disc_kind=kind,
                    disc_agent=live)

    def _packed_footprints(self, agent_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The moving footprints packed for the compiled sensors (see
        :meth:`~hevbook.sensors.grid.Footprints.packed`); the envs override this to write them
        straight into preallocated arrays, with the same footprints as
        :meth:`_dynamic_footprints`."""
        return self._dynamic_footprints(agent_poses).packed()

    def _heading_markers(self, agent_poses: np.ndarray) -> np.ndarray:
        """Packed boxes ``(live agents, 7)`` of the heading markers: a square of the agent
        kind, tagged with its agent, just in front of each live agent (touching its front face
        or, for a disc, its rim); its side is ``HEADING_MARKER_SIZE`` or one RL cell, whichever
        is larger, so that it reaches cells the agent does not."""
        live = np.flatnonzero(self._alive)
        front = self.AGENT_SIZE / 2 if self.AGENT_SHAPE == "box" else self.AGENT_SIZE
        side = max(HEADING_MARKER_SIZE, self.rl_cell_size)
        reach = front + side / 2
        p = agent_poses[live]
        boxes = np.empty((live.size, 7))
        boxes[:, 0] = p[:, 0] + reach * np.cos(p[:, 2])
        boxes[:, 1] = p[:, 1] + reach * np.sin(p[:, 2])
        boxes[:, 2] = p[:, 2]
        boxes[:, 3:5] = side / 2
        boxes[:, 5] = self.KINDS.index("agent")
        boxes[:, 6] = live
        return boxes

    def _sense(self, sensor: GridSensor, observers, markers: bool = False) -> np.ndarray:
        """``sensor``'s grids of the current scene for the agent indices ``observers``, with
        the heading markers (``heading_marker``) when ``markers``."""
        poses = self.agent_poses()
        if sensor.backend == "numpy":
            moving = self._dynamic_footprints(poses)
            if markers:
                m = self._heading_markers(poses)
                moving = Footprints.concat([moving, Footprints(
                    self.KINDS, m[:, 0:2], m[:, 3:5], m[:, 2], m[:, 5].astype(np.int64),
                    m[:, 6].astype(np.int64))])
            return sensor.observe(moving, poses, observers=observers, static=self._static)
        boxes, discs = self._packed_footprints(poses)
        if markers:
            boxes = np.concatenate([boxes, self._heading_markers(poses)])
        return sensor.observe_packed(boxes, discs, poses, observers=observers,
                                     static=self._static)

    def _observe(self, agents=None) -> dict:
        agents = self.agents if agents is None else agents
        if not agents:
            return {}
        grids = self._rl_grids(self.frame, [self.agent_name_mapping[a] for a in agents])
        return {a: grids[k] for k, a in enumerate(agents)}

    def observations(self) -> dict:
        """The current grid observations of all live agents, as ``step()`` returns them."""
        return self._observe()

    def observe(self, agent: str) -> np.ndarray:
        """The current grid observation of one agent.

        Args:
            agent: one of ``possible_agents``.

        Returns:
            ``(channels, 32, 32)`` float32 in the env's frame.

        Raises:
            ValueError: for an unknown agent.
        """
        if agent not in self.agent_name_mapping:
            raise ValueError(f"unknown agent {agent!r}; allowed: {self.possible_agents}")
        return self._observe([agent])[agent]

    def grid_observation(self, agent: str, frame: str | None = None) -> np.ndarray:
        """``agent``'s RL grid of the current scene in ``frame`` (default: the env's own frame),
        for comparing the frames on one scene; the env's own observations are unchanged.

        Args:
            agent: one of ``possible_agents``.
            frame: ``"world"``, ``"ego"``, ``"ego_forward"`` or ``None`` (the env's frame).

        Returns:
            ``(channels, 32, 32)`` float32.

        Raises:
            ValueError: for an unknown agent or frame.
        """
        if agent not in self.agent_name_mapping:
            raise ValueError(f"unknown agent {agent!r}; allowed: {self.possible_agents}")
        frame = self.frame if frame is None else frame
        if frame not in FRAMES:
            raise ValueError(f"unknown frame {frame!r}; allowed: {list(FRAMES)}")
        return self._rl_grids(frame, [self.agent_name_mapping[agent]])[0]

    def state(self) -> np.ndarray:
        """The global state for a centralised critic: the world-frame grid of the RL channels
        with all agents in one ``agent`` channel, shape ``state_space.shape``.

        Raises:
            EpisodeOver: when called before the first ``reset()``.
        """
        if self._world is None:
            raise EpisodeOver(f"state() called before reset() on {self.NAME}")
        return self._sense(self.state_sensor, [0],
                           markers=self.options.get("heading_marker", False))[0]

    def ground_truth(self, frame: str = "world", reference_agent: int = 0) -> np.ndarray:
        """The perception target (classes x 64 x 64, or 64 x 128) in ``frame``; ego frames are
        centred on ``reference_agent`` (its last pose if it was removed).

        Args:
            frame: ``"world"``, ``"ego"`` or ``"ego_forward"``.
            reference_agent: index of the agent that ego frames are centred on.

        Returns:
            float32 ``(classes, H, W)`` with the env's ground-truth channels.

        Raises:
            ValueError: for a reference agent outside ``[0, n_agents - 1]`` or an unknown frame.
        """
        if not 0 <= reference_agent < self.n_agents:
            raise ValueError(f"reference_agent must be in [0, {self.n_agents - 1}], got "
                             f"{reference_agent!r}")
        key = ("ground_truth", frame)
        if key not in self._frame_sensors:
            self._frame_sensors[key] = self.ground_truth_sensor(frame)
        return self._sense(self._frame_sensors[key], [reference_agent])[0]

    def inside_arena(self, points) -> np.ndarray:
        """Whether world points ``(..., 2)`` lie inside the arena's inner walls (square arenas
        of side ``2 * self.half``; the stadium overrides this).

        Args:
            points: world points ``(..., 2)``.

        Returns:
            bool ``(...)``.
        """
        p = np.asarray(points, dtype=np.float64)
        return (np.abs(p) <= self.half + 1e-9).all(axis=-1)

    # -- rendering --------------------------------------------------------------------------
    def render(self):
        """A top-down RGB image of the arena (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode is None:
            return None
        from ..render.topdown import render_topdown
        return render_topdown(self)

    def close(self) -> None:
        self._world = None

    # -- helpers for heuristics -------------------------------------------------------------
    def action_toward(self, agent: str, direction) -> Any:
        """The action that moves ``agent`` along world ``direction`` (a 2-vector; zero = stop)
        under this env's controller: the nearest compass heading for ``compass``, turn then
        go forward for ``turn``.

        Args:
            agent: one of ``possible_agents``.
            direction: a world 2-vector; its length does not matter, zero means stand still.

        Returns:
            An action of ``action_space(agent)``.
        """
        dx, dy = float(direction[0]), float(direction[1])
        if self.controller == "compass":
            if dx * dx + dy * dy < 1e-12:
                return np.array([0, 0], dtype=np.int64)
            octant = int(round(math.atan2(dy, dx) / (math.pi / 4))) % 8
            ns = (0, 1, 1, 1, 0, 2, 2, 2)[octant]
            ew = (1, 1, 0, 2, 2, 2, 0, 1)[octant]
            return np.array([ns, ew], dtype=np.int64)
        if dx * dx + dy * dy < 1e-12:
            return 0
        body = self._bodies[self.agent_name_mapping[agent]]
        err = (math.atan2(dy, dx) - body.angle + math.pi) % (2 * math.pi) - math.pi
        if abs(err) > math.radians(25):
            return 3 if err > 0 else 4
        return 1

    # -- to implement -----------------------------------------------------------------------
    def _build(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _static_footprints(self) -> Footprints:
        raise NotImplementedError

    def _dynamic_footprints(self, agent_poses: np.ndarray) -> Footprints:
        """The moving footprints (agents and objects), given the agents' current poses."""
        raise NotImplementedError

    def _resolve_events(self) -> tuple[float, list, list, bool]:
        """Returns ``(group_reward, events, removed_agent_indices, terminated)``."""
        raise NotImplementedError
