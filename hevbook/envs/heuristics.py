"""Scripted team policies: a sanity baseline per env, and the data source before training.

Each heuristic reads the env's privileged state (positions of everything) and returns actions
through ``env.action_toward``, so it drives agents in any frame. They are deliberately simple:
good enough to show that the task can be done and to beat random actions by a wide margin.
"""

from __future__ import annotations

import numpy as np


def push_block_heuristic(env, observations=None) -> dict:
    """The whole team pushes the block nearest the goal into the goal, one block at a time.

    Each agent takes a slot behind the block (the side away from the goal), spread across the
    block's width; it walks around the block when it is on the wrong side, and pushes along the
    goal's normal once in its slot, steering back towards the block's centre line.
    """
    blocks = env.block_states()
    if not blocks:
        return {a: env.action_toward(a, (0.0, 0.0)) for a in env.agents}
    n = env.goal_normal  # from the arena into the goal
    t = np.array([-n[1], n[0]])
    # the block nearest the goal: nothing stands between it and the goal
    pos, _, size = max(blocks, key=lambda b: float(b[0] @ n) + b[2] / 2)
    half = size / 2
    reach = half * np.sqrt(2.0)  # the block's corners may point anywhere
    k = len(env.agents)
    poses = env.agent_poses()
    actions = {}
    for rank, agent in enumerate(env.agents):
        p = poses[env.agent_name_mapping[agent], :2]
        rel = p - pos
        along, across = float(rel @ n), float(rel @ t)
        slot = (rank - (k - 1) / 2) * min(0.9, half / max(k - 1, 1) + 0.2)
        if along < -0.9 * half and abs(across - slot) < 0.5:
            # in the slot: push towards the goal, correcting the drift across
            direction = n - 0.8 * (across - slot) * t
        elif along > -(reach + 0.4) and abs(across) < reach + 1.0:
            # beside or in front of the block: step out sideways, then back behind it
            side = 1.0 if across >= 0.0 else -1.0
            out = 1.0 if abs(across) < reach + 0.8 else 0.0
            direction = out * side * t - n
        else:
            approach = pos - (reach + 0.8) * n + slot * t
            direction = approach - p
            direction = direction / (np.linalg.norm(direction) + 1e-9)
            direction = direction + _repulsion(p, blocks, pos)
        actions[agent] = env.action_toward(agent, direction)
    return actions


def _repulsion(p, blocks, target_pos, reach=1.6):
    """A push away from the blocks other than the target, for walking around them."""
    out = np.zeros(2)
    for q, _, size in blocks:
        if q is target_pos:
            continue
        d = p - q
        dist = float(np.linalg.norm(d))
        gap = dist - size / 2 * 1.2
        if gap < reach:
            out += (reach - gap) / reach * d / (dist + 1e-9) * 1.5
    return out


HEURISTICS = {"push_block": push_block_heuristic}

try:
    from .dungeon_escape import dungeon_escape_heuristic
    HEURISTICS["dungeon_escape"] = dungeon_escape_heuristic
except ImportError:  # pragma: no cover
    pass
try:
    from .planar_construction import planar_construction_heuristic
    HEURISTICS["planar_construction"] = planar_construction_heuristic
except ImportError:  # pragma: no cover
    pass


def heuristic_policy(name: str):
    """The scripted team policy of env ``name``, as ``policy(env, observations) -> actions``.

    Raises:
        ValueError: for an env without a heuristic.
    """
    if name not in HEURISTICS:
        raise ValueError(f"no heuristic for env {name!r}; allowed: {sorted(HEURISTICS)}")
    return HEURISTICS[name]
