"""Running policies in an env: episodes, returns, and the random baseline.

A *policy* is any callable ``policy(env, observations) -> {agent: action}`` over the live agents.
The scripted heuristics (:mod:`hevbook.envs.heuristics`) read the env's privileged state; trained
policies read the observations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class RandomPolicy:
    """Uniformly random actions from each agent's action space, from its own seeded stream.

    Args:
        seed: seeds the stream of actions.
    """

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def __call__(self, env, observations) -> dict:
        """Actions for the live agents of ``env`` (``observations`` are not read)."""
        space = env.action_space(env.possible_agents[0])
        if env.controller == "compass":  # the action format is the controller's, not the frame's
            acts = self.rng.integers(0, 3, size=(len(env.agents), 2))
            return {a: acts[i] for i, a in enumerate(env.agents)}
        acts = self.rng.integers(0, space.n, size=len(env.agents))
        return {a: int(acts[i]) for i, a in enumerate(env.agents)}


@dataclass
class EpisodeResult:
    """What one episode gave.

    Attributes:
        episode_return: sum of the group rewards (every agent's reward is the group reward).
        length: decisions taken.
        terminated: the task ended it (done or failed), as opposed to the step limit.
        success: the env's notion of a finished task (``env.success``).
        events: every event name, in order.
        frames: top-down images, when recorded.
    """

    episode_return: float
    length: int
    terminated: bool
    success: bool
    events: list = field(default_factory=list)
    frames: list = field(default_factory=list)


def run_episode(env, policy, seed: int | None = None, record: bool = False,
                frame_stride: int = 1, max_steps: int | None = None) -> EpisodeResult:
    """Play one episode of ``policy`` in ``env``.

    Args:
        env: an hevbook env (made with ``render_mode="rgb_array"`` when ``record``).
        policy: ``policy(env, observations) -> actions``.
        seed: the episode's seed.
        record: keep a top-down image every ``frame_stride`` decisions.
        frame_stride: with ``record``, keep every n-th frame (and always the last).
        max_steps: stop early after this many decisions (the env's own limit still applies).

    Returns:
        An :class:`EpisodeResult`.

    Raises:
        ValueError: when recording from an env without ``render_mode="rgb_array"``.
    """
    if record and env.render_mode != "rgb_array":
        raise ValueError(f"record=True needs an env made with render_mode='rgb_array', got "
                         f"render_mode={env.render_mode!r}")
    obs, _ = env.reset(seed=seed)
    total, length, terminated, events, frames = 0.0, 0, False, [], []
    if record:
        frames.append(env.render())
    while env.agents and (max_steps is None or length < max_steps):
        obs, rewards, terms, truncs, infos = env.step(policy(env, obs))
        length += 1
        info = next(iter(infos.values()))
        total += info["group_reward"]
        events.extend(info["events"])
        terminated = any(terms.values()) and not any(truncs.values()) and not env.agents
        if record and (length % frame_stride == 0 or not env.agents):
            frames.append(env.render())
    return EpisodeResult(total, length, terminated, bool(env.success), events, frames)


def evaluate_policy(env, policy, seeds) -> dict:
    """Mean return, length and success rate of ``policy`` over episodes with the given seeds.

    Args:
        env: an hevbook env.
        policy: ``policy(env, observations) -> actions``.
        seeds: one seed per episode.

    Returns:
        ``{"return", "length", "success", "episodes"}``: the means over the episodes and their
        number.
    """
    results = [run_episode(env, policy, seed=int(s)) for s in seeds]
    return {
        "return": float(np.mean([r.episode_return for r in results])),
        "length": float(np.mean([r.length for r in results])),
        "success": float(np.mean([r.success for r in results])),
        "episodes": len(results),
    }
