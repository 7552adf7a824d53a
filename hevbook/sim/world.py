"""The pymunk world shared by the three environments.

The floor is the pymunk (x, y) plane seen from above, +y is north, 1 unit = 1 m. There is no
gravity; sliding friction against the floor is modelled the way pymunk's top-down examples do it,
with a pivot joint and a gear joint from each body to the static floor whose ``max_bias`` is 0
(no position correction) and whose ``max_force`` is the Coulomb friction force (torque). A body
therefore stays put until the push on it exceeds that force, then slides, which is what makes
"a block of size k needs k agents" hold (see :mod:`hevbook.envs.push_block`).

Agents are driven the same way: a kinematic *control body* moves at the commanded velocity and a
force-limited pivot joint drags the agent towards it. The joint's ``max_force`` is the agent's
push: an agent alone reaches its commanded speed within a fraction of a second, and the pushes of
several agents against one block add up. An agent never rotates physically (infinite moment); its
heading is set by the controller, either directly (world-frame snap) or as a constant angular
velocity during a decision (ego turn), so no Python runs inside the physics step.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pymunk.batch

#: physics time step in seconds (:ref:`design notes <design-timing>`).
PHYSICS_DT = 0.02
#: physics steps per decision: one env ``step()`` advances this many
#: (:ref:`design notes <design-timing>`).
SUBSTEPS = 5
#: solver iterations; the pushes of several agents on one block need more than the default 10.
SOLVER_ITERATIONS = 10

# Collision types: the env registers begin-handlers for the pairs whose contact is an event.
CT_AGENT = 1
CT_BLOCK = 2
CT_GOAL = 3
CT_WALL = 4
CT_DRAGON = 5
CT_KEY = 6
CT_DOOR = 7
CT_PORTAL = 8
CT_OBSTACLE = 9
CT_PUCK = 10


class PhysicsWorld:
    """A pymunk space with floor friction, force-driven agents and contact events.

    Args:
        iterations: solver iterations per physics step.

    Attributes:
        space: the ``pymunk.Space``.
        events: contacts recorded by the begin-handlers since the last :meth:`pop_events`, as
            ``(kind, shape_a, shape_b)`` tuples; the env turns them into game events.
    """

    def __init__(self, iterations: int = SOLVER_ITERATIONS):
        self.space = pymunk.Space()
        self.space.iterations = iterations
        self.space.gravity = (0.0, 0.0)
        self.floor = self.space.static_body
        self.events: list[tuple[str, pymunk.Shape, pymunk.Shape]] = []
        self.steps = 0  # physics steps taken
        self.layout_version = 0  # bumped whenever a body is added or removed
        self._batch_key = None
        self._rows_cache: dict = {}
        self._buffer = pymunk.batch.Buffer()
        self._pose_fields = (pymunk.batch.BodyFields.BODY_ID | pymunk.batch.BodyFields.ANGLE
                             | pymunk.batch.BodyFields.POSITION)

    def body_poses(self, ids: np.ndarray) -> np.ndarray:
        """``(len(ids), 3)`` poses ``(x, y, angle)`` of the bodies with these ``Body.id`` values.

        All bodies are read in one batch call (much cheaper than a property read per body),
        once per physics step and layout; the rows of a set of ids are remembered while no body
        is added or removed.

        Args:
            ids: int64 array of ``pymunk.Body.id`` values.

        Returns:
            float64 ``(len(ids), 3)``.

        Raises:
            ValueError: when some of the bodies are not in the space.
        """
        if self._batch_key != (self.steps, self.layout_version):
            buf = self._buffer
            buf.clear()
            pymunk.batch.get_space_bodies(self.space, self._pose_fields, buf)
            self._batch_ids = np.frombuffer(buf.int_buf(), dtype=np.int64).copy()
            self._batch_data = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 3)
            self._batch_data = self._batch_data[:, [1, 2, 0]]  # angle, x, y -> x, y, angle
            self._batch_key = (self.steps, self.layout_version)
        key = (ids.tobytes(), self.layout_version)
        rows = self._rows_cache.get(key)
        if rows is None:
            order = np.argsort(self._batch_ids)
            rows = order[np.searchsorted(self._batch_ids, ids, sorter=order)]
            if not np.array_equal(self._batch_ids[rows], ids):
                missing = sorted(set(ids.tolist()) - set(self._batch_ids.tolist()))
                raise ValueError(f"bodies {missing} are not in the space")
            self._rows_cache = {key: rows}  # one layout at a time
        return self._batch_data[rows]

    # -- contact events ---------------------------------------------------------------------
    def record_contacts(self, kind: str, type_a: int, type_b: int, solid: bool = True) -> None:
        """Record every first contact between shapes of two collision types as event ``kind``.

        Args:
            kind: the event name stored in :attr:`events`.
            type_a, type_b: collision types of the two shapes.
            solid: whether the contact is also resolved physically (``False`` for triggers).
        """
        events = self.events

        def begin(arbiter, space, data):
            a, b = arbiter.shapes
            events.append((kind, a, b))
            arbiter.process_collision = solid

        self.space.on_collision(type_a, type_b, begin=begin)

    def pop_events(self) -> list[tuple[str, pymunk.Shape, pymunk.Shape]]:
        """Return and clear the contacts recorded so far."""
        out, self.events[:] = list(self.events), []
        return out

    # -- bodies -----------------------------------------------------------------------------
    def add_static_box(self, center, size, angle: float = 0.0, collision_type: int = CT_WALL,
                       sensor: bool = False, friction: float = 0.5) -> pymunk.Shape:
        """A fixed rectangle (wall, door, tombstone, goal trigger) attached to the floor.

        Args:
            center: ``(x, y)`` of its centre.
            size: ``(w, h)`` before rotation.
            angle: rotation about its centre, radians.
            collision_type: the pymunk collision type (``CT_WALL``, ``CT_GOAL``, ...).
            sensor: a trigger that reports contacts but does not collide.
            friction: the shape's friction coefficient.

        Returns:
            The ``pymunk.Poly`` added to the space.
        """
        w, h = size
        c, s = math.cos(angle), math.sin(angle)
        corners = [(-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)]
        verts = [(center[0] + c * x - s * y, center[1] + s * x + c * y) for x, y in corners]
        shape = pymunk.Poly(self.floor, verts)
        shape.collision_type = collision_type
        shape.sensor = sensor
        shape.friction = friction
        self.space.add(shape)
        return shape

    def add_static_disc(self, center, radius: float, collision_type: int = CT_OBSTACLE,
                        sensor: bool = False) -> pymunk.Shape:
        """A fixed disc (pillar) attached to the floor.

        Args:
            center: ``(x, y)`` of its centre.
            radius: its radius.
            collision_type: the pymunk collision type.
            sensor: a trigger that reports contacts but does not collide.

        Returns:
            The ``pymunk.Circle`` added to the space.
        """
        shape = pymunk.Circle(self.floor, radius, offset=tuple(center))
        shape.collision_type = collision_type
        shape.sensor = sensor
        shape.friction = 0.5
        self.space.add(shape)
        return shape

    def add_sliding_body(self, shape_kind: str, size: float, mass: float, position, angle: float,
                         friction_force: float, friction_torque: float,
                         collision_type: int, friction: float = 0.4) -> pymunk.Body:
        """A dynamic box (side ``size``) or disc (radius ``size``) with Coulomb floor friction.

        Args:
            shape_kind: ``"box"`` or ``"disc"``.
            friction_force: the largest floor friction force (N); below it the body does not move.
            friction_torque: the largest floor friction torque (N m) against yaw.
        """
        if shape_kind == "box":
            moment = pymunk.moment_for_box(mass, (size, size))
            body = pymunk.Body(mass, moment)
            shape = pymunk.Poly.create_box(body, (size, size))
        else:
            moment = pymunk.moment_for_circle(mass, 0.0, size)
            body = pymunk.Body(mass, moment)
            shape = pymunk.Circle(body, size)
        body.position = tuple(position)
        body.angle = angle
        shape.collision_type = collision_type
        shape.friction = friction
        shape.elasticity = 0.0
        slide = pymunk.PivotJoint(self.floor, body, (0.0, 0.0), (0.0, 0.0))
        slide.max_bias = 0.0
        slide.max_force = friction_force
        spin = pymunk.GearJoint(self.floor, body, 0.0, 1.0)
        spin.max_bias = 0.0
        spin.max_force = friction_torque
        self.layout_version += 1
        self.space.add(body, shape, slide, spin)
        return body

    def add_agent(self, shape_kind: str, size: float, mass: float, push_force: float, position,
                  heading: float) -> tuple[pymunk.Body, pymunk.Body]:
        """An agent: a dynamic body that never rotates physically, dragged by a control body.

        Args:
            shape_kind: ``"box"`` (side ``size``) or ``"disc"`` (radius ``size``).
            push_force: the largest force (N) the agent's drive applies; it is both the agent's
                push against objects and its braking.
            heading: initial heading in radians (0 = east, counter-clockwise).

        Returns:
            ``(body, control)``: set ``control.velocity`` to command a velocity.
        """
        body = pymunk.Body(mass, float("inf"))
        if shape_kind == "box":
            shape = pymunk.Poly.create_box(body, (size, size))
        else:
            shape = pymunk.Circle(body, size)
        body.position = tuple(position)
        body.angle = heading
        shape.collision_type = CT_AGENT
        shape.friction = 0.6
        shape.elasticity = 0.0
        control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        control.position = tuple(position)
        drive = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))
        drive.max_bias = 0.0
        drive.max_force = push_force
        self.layout_version += 1
        self.space.add(body, shape, control, drive)
        return body, control

    def add_kinematic_box(self, position, size: float, collision_type: int) -> pymunk.Body:
        """A body that moves at the velocity it is given and pushes whatever it meets (dragon).

        Args:
            position: ``(x, y)`` of its centre.
            size: side of the square.
            collision_type: the pymunk collision type.

        Returns:
            The kinematic ``pymunk.Body`` added to the space.
        """
        body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        body.position = tuple(position)
        shape = pymunk.Poly.create_box(body, (size, size))
        shape.collision_type = collision_type
        self.layout_version += 1
        self.space.add(body, shape)
        return body

    def remove_body(self, body: pymunk.Body) -> None:
        """Remove a body with its shapes and every constraint of the space that holds it.

        (pymunk keeps listing a constraint on a body after it left the space with the other
        body, so only constraints still in the space are removed.)

        Args:
            body: a body in the space.
        """
        in_space = set(self.space.constraints)
        items = list(body.shapes) + [c for c in body.constraints if c in in_space]
        self.space.remove(*items, body)
        self.layout_version += 1

    def step(self, substeps: int = SUBSTEPS, dt: float = PHYSICS_DT) -> None:
        """Advance the physics by ``substeps`` steps of ``dt`` seconds.

        Args:
            substeps: number of physics steps (one decision is :data:`SUBSTEPS`).
            dt: seconds per physics step.
        """
        step = self.space.step
        for _ in range(substeps):
            step(dt)
        self.steps += substeps


def rotation(k_quarter_turns: int) -> np.ndarray:
    """The 2x2 matrix of a rotation by ``k`` quarter turns counter-clockwise (exact integers).

    Args:
        k_quarter_turns: any integer; taken modulo 4.

    Returns:
        float64 ``(2, 2)``.
    """
    k = k_quarter_turns % 4
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k]
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def rotated_box(center, size, quarter_turns: int) -> tuple[tuple, tuple]:
    """An axis-aligned box ``(center, (w, h))`` of a canonical layout, turned by ``k`` quarter
    turns about the origin (it stays axis-aligned).

    Args:
        center: ``(x, y)`` of the box in the canonical layout.
        size: ``(w, h)`` of the box.
        quarter_turns: counter-clockwise quarter turns.

    Returns:
        ``((x, y), (w, h))`` of the turned box.
    """
    c = rotation(quarter_turns) @ np.asarray(center, dtype=np.float64)
    w, h = size
    return (float(c[0]), float(c[1])), ((h, w) if quarter_turns % 2 else (w, h))


def square_walls(half: float, thickness: float) -> list[tuple[tuple, tuple]]:
    """The four walls ``(center, (w, h))`` just outside a square arena ``[-half, half]^2``.

    Args:
        half: half the side of the arena's inside.
        thickness: the walls' thickness.

    Returns:
        Four ``((x, y), (w, h))``: north, south, east, west.
    """
    t = thickness
    return [((0.0, half + t / 2), (2 * half + 2 * t, t)),
            ((0.0, -half - t / 2), (2 * half + 2 * t, t)),
            ((half + t / 2, 0.0), (t, 2 * half)), ((-half - t / 2, 0.0), (t, 2 * half))]
