"""Scripted team policies: a sanity baseline per env, and the data source before training.

Each env module keeps its heuristic beside the env (as Gymnasium keeps ``heuristic`` beside
LunarLander); this module collects them by env name. Each heuristic reads the env's privileged
state (positions of everything) and returns actions through ``env.action_toward``, so it drives
agents in any frame. They are deliberately simple: good enough to show that the task can be
done and to beat random actions by a wide margin.
"""

from __future__ import annotations

from .dungeon_escape import dungeon_escape_heuristic
from .planar_construction import planar_construction_heuristic
from .push_block import PushBlockHeuristic, push_block_constant_policy

#: env name -> a factory of its team policy (a class for policies that keep a memory).
HEURISTICS = {
    "push_block": PushBlockHeuristic,
    "dungeon_escape": lambda: dungeon_escape_heuristic,
    "planar_construction": lambda: planar_construction_heuristic,
}


def heuristic_policy(name: str):
    """A new scripted team policy of env ``name``, as ``policy(env, observations) -> actions``
    (use one per env: some remember the episode so far).

    Args:
        name: an env name with an entry in :data:`HEURISTICS`.

    Returns:
        A callable ``policy(env, observations) -> {agent: action}``.

    Raises:
        ValueError: for an env without a heuristic.
    """
    if name not in HEURISTICS:
        raise ValueError(f"no heuristic for env {name!r}; allowed: {sorted(HEURISTICS)}")
    return HEURISTICS[name]()


#: env name -> its constant policy: the same simple move every decision, no planning.
CONSTANT_POLICIES = {
    "push_block": push_block_constant_policy,
}


def constant_policy(name: str):
    """The constant team policy of env ``name``: every agent pushes towards the goal, always.

    Random agents are too weak a bar for a learning claim; this one shows what a team gets
    without looking at the blocks.

    Args:
        name: an env name with an entry in :data:`CONSTANT_POLICIES`.

    Returns:
        A callable ``policy(env, observations) -> {agent: action}``.

    Raises:
        ValueError: for an env without a constant policy.
    """
    if name not in CONSTANT_POLICIES:
        raise ValueError(f"no constant policy for env {name!r}; allowed: "
                         f"{sorted(CONSTANT_POLICIES)}")
    return CONSTANT_POLICIES[name]
