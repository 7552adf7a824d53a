"""SB3's view of a multi-agent hevbook env: every (env copy, agent slot) pair as one
sub-environment of a ``VecEnv``, for the shared-parameter PPO baseline
(:mod:`hevbook.marl.ppo_sb3`).

**Agents as sub-environments.** :class:`AgentVecEnv` runs ``n_envs`` copies of an hevbook env in
one process and presents every (copy, agent slot of ``possible_agents``) pair to SB3 as one
sub-environment, so ``num_envs = n_envs * len(possible_agents)`` and SB3's one policy is shared
by all agents. Slot ``i`` is agent ``possible_agents[i % n_agents]`` of copy ``i // n_agents``.
A batch of actions is one team action per copy.

**Why our own adapter and not SuperSuit.** SuperSuit would need three wrappers
(``black_death_v3`` so that Dungeon Escape keeps a fixed number of agents,
``pettingzoo_env_to_vec_env_v1``, ``concat_vec_envs_v1``) and one more dependency, and its black
death never marks a removed agent done when it is removed (only when the whole env ends). Our
adapter is a page of code without the dependency, handles removal explicitly and keeps the
episode statistics of the team (return, length, ``env.success``) that the evaluation reports.

**Removed agents ("black death").** Dungeon Escape removes agents mid-episode (a sacrifice, the
portal). A removed agent's slot gets ``done=True`` on the step it is removed, with its real
final reward and, in ``infos[i]["terminal_observation"]``, its real final observation. From then
until its copy's episode ends the slot sees an all-zero observation and reward 0, and its
actions are ignored; when the copy's episode ends the padded slot is marked done once more
(terminal, so the padding never bootstraps from the next episode's first observation). Those
padding steps are *trained on*, as with SuperSuit's ``black_death``: PPO fits the value of the
zero observation (towards 0) and spends policy-gradient samples on actions that change nothing.
That is a known bias of this baseline, and one of the things MA-POCA's masking of removed
agents avoids; Push Block and Planar Construction remove no agents and are unaffected. The
padding also counts in the agent-step figures (SB3 trains on it). There is no posthumous credit
either: an agent that sacrifices itself in Dungeon Escape never sees the team's later +1, which
MA-POCA's posthumous bootstrap gives it.

**Episodes.** When a copy's episode ends (every agent gone, terminated or truncated) every slot
of the copy is marked done, the live ones with ``TimeLimit.truncated`` in their infos on a
truncation (SB3 then bootstraps from the terminal observation), and the copy is reset with a
seed derived from the adapter's seed, the copy and its episode counter, so a run is
reproducible. Each slot that ends gets ``infos[i]["episode"] = {"r", "l"}`` (SB3's
``ep_info_buffer``) and, at the copy's end, ``infos[i]["is_success"]``; the team's episodes
(return of the group reward, length, success) are kept by the adapter for the CSV log.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from ..envs import make_env


class AgentVecEnv(VecEnv):
    """``n_envs`` copies of an hevbook env as one SB3 ``VecEnv`` of one slot per agent.

    The module docstring gives the slot layout, removed agents and episode ends.

    Args:
        env: an hevbook env name (``hevbook.make_env``).
        n_envs: copies of the env stepped in this process.
        frame: ``"world"``, ``"ego"`` or ``"ego_forward"``.
        preset: a preset of the env, or ``None``.
        env_options: the env's options (applied after the preset).
        seed: seeds every episode of every copy (see :meth:`episode_seed`).

    Raises:
        ValueError: an unknown env, frame, preset or option, or ``n_envs`` below 1.

    Attributes:
        envs: the env copies.
        n_agents: agent slots per copy (``len(possible_agents)``).
        team_episodes: the finished team episodes not yet taken by :meth:`pop_team_episodes`.
        episodes: team episodes finished so far.
    """

    def __init__(self, env: str = "push_block", n_envs: int = 1, frame: str = "world",
                 preset: str | None = None, env_options: dict | None = None, seed: int = 0):
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs={n_envs!r} is not allowed; allowed: an integer >= 1")
        self.envs = [make_env(env, frame=frame, preset=preset, **dict(env_options or {}))
                     for _ in range(int(n_envs))]
        first = self.envs[0]
        self.env_name, self.frame = env, frame
        self.controller = first.controller  # compass actions are pairs, turn actions one int
        self.possible_agents = list(first.possible_agents)
        self.n_agents = len(self.possible_agents)
        self.n_copies = int(n_envs)
        self._slot = {a: k for k, a in enumerate(self.possible_agents)}
        obs_space = first.observation_space(self.possible_agents[0])
        act_space = first.action_space(self.possible_agents[0])
        super().__init__(self.n_copies * self.n_agents, obs_space, act_space)
        n = self.num_envs
        self._obs = np.zeros((n, *obs_space.shape), dtype=np.float32)
        self._alive = np.zeros(n, dtype=bool)
        self._ret = np.zeros(n, dtype=np.float64)  # the slot's return so far
        self._len = np.zeros(n, dtype=np.int64)
        self._team_ret = np.zeros(self.n_copies, dtype=np.float64)
        self._actions: np.ndarray | None = None
        self.team_episodes: list[dict] = []
        self.episodes = 0
        self.seed(seed)

    # -- seeding ----------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> list[int | None]:
        """Set the adapter's seed and restart every copy's episode counter (effective at the
        next reset; SB3 calls this with the algorithm's seed).

        Args:
            seed: a non-negative integer; ``None`` keeps the current seed.

        Returns:
            The seed of each slot (the adapter's seed for all of them).
        """
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed={seed!r} is not allowed; allowed: a non-negative "
                                 f"integer")
            self._seed = int(seed)
            self.episode_counters = [0] * self.n_copies
        return [self._seed] * self.num_envs

    def episode_seed(self, copy: int, episode: int) -> int:
        """The seed of episode ``episode`` of copy ``copy``: a hash of (adapter seed, copy,
        episode), so copies and episodes differ and a run replays exactly.

        Args:
            copy: index of the env copy.
            episode: the copy's episode counter.

        Returns:
            A non-negative integer below 2 ** 32.
        """
        seq = np.random.SeedSequence(self._seed, spawn_key=(int(copy), int(episode)))
        return int(seq.generate_state(1)[0])

    # -- reset / step -----------------------------------------------------------------------
    def _reset_copy(self, c: int) -> None:
        env = self.envs[c]
        seed = self.episode_seed(c, self.episode_counters[c])
        self.episode_counters[c] += 1
        obs, _ = env.reset(seed=seed)
        base = c * self.n_agents
        for agent, k in self._slot.items():
            self._obs[base + k] = obs[agent]
        self._alive[base:base + self.n_agents] = True
        self._ret[base:base + self.n_agents] = 0.0
        self._len[base:base + self.n_agents] = 0
        self._team_ret[c] = 0.0

    def reset(self) -> np.ndarray:
        """Start a new episode in every copy (the episode counters continue; :meth:`seed`
        restarts them).

        Returns:
            float32 ``(num_envs, channels, rows, cols)``.
        """
        for c in range(self.n_copies):
            self._reset_copy(c)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        """Store one action per slot for :meth:`step_wait` (those of padded slots are ignored).

        Args:
            actions: ``(num_envs, 2)`` with the compass controller (the world frame's),
                ``(num_envs,)`` with the turn controller (the ego frames').
        """
        self._actions = np.asarray(actions)

    def _action(self, a):
        if self.controller == "compass":
            return np.asarray(a, dtype=np.int64).reshape(2)
        return int(np.asarray(a).reshape(()))

    def step_wait(self):
        """Step every copy with the stored actions; reset the copies whose episode ended.

        Returns:
            ``(observations, rewards, dones, infos)`` of SB3's ``VecEnv``: the observations
            of a slot that is done are those of its next episode (or zeros while padded),
            its last one is ``infos[i]["terminal_observation"]``.
        """
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        actions, self._actions = self._actions, None
        n = self.n_agents
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for c, env in enumerate(self.envs):
            base = c * n
            live = list(env.agents)
            obs, rew, term, trunc, info = env.step(
                {a: self._action(actions[base + self._slot[a]]) for a in live})
            ended = not env.agents
            if live:
                self._team_ret[c] += float(info[live[0]]["group_reward"])
            for agent in live:
                i = base + self._slot[agent]
                r = float(rew[agent])
                rewards[i] = r
                self._ret[i] += r
                self._len[i] += 1
                self._obs[i] = obs[agent]
                if term[agent] or trunc[agent]:  # removed now, or the episode ended
                    dones[i] = True
                    infos[i]["terminal_observation"] = obs[agent].copy()
                    infos[i]["TimeLimit.truncated"] = bool(trunc[agent] and not term[agent])
                    infos[i]["episode"] = {"r": float(self._ret[i]), "l": int(self._len[i])}
                    self._alive[i] = False
                    self._obs[i] = 0.0  # black death until the copy's episode ends
            if not ended:
                continue
            for k in range(n):  # padded slots end too, as terminal (see the module docstring)
                i = base + k
                if not dones[i]:
                    dones[i] = True
                    infos[i]["terminal_observation"] = np.zeros_like(self._obs[i])
                    infos[i]["TimeLimit.truncated"] = False
                infos[i]["is_success"] = bool(env.success)
            self.team_episodes.append({"r": float(self._team_ret[c]), "l": int(env.num_steps),
                                       "success": bool(env.success)})
            self.episodes += 1
            self._reset_copy(c)
        return self._obs.copy(), rewards, dones, infos

    def pop_team_episodes(self) -> list[dict]:
        """Take the team episodes finished since the last call.

        Returns:
            ``[{"r": group return, "l": decisions, "success": bool}, ...]``.
        """
        done, self.team_episodes = self.team_episodes, []
        return done

    def live_mask(self) -> np.ndarray:
        """Which slots hold a live agent now (``False``: padded with zeros).

        Returns:
            bool ``(num_envs,)``.
        """
        return self._alive.copy()

    # -- the rest of SB3's VecEnv interface ---------------------------------------------------
    def close(self) -> None:
        """Close every copy."""
        for env in self.envs:
            env.close()

    def _copies(self, indices) -> list:
        return [self.envs[i // self.n_agents] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices=None) -> list:
        """An attribute of the copy behind each slot.

        Args:
            attr_name: the attribute's name.
            indices: slots (``None``: all).

        Returns:
            One value per slot.
        """
        return [getattr(env, attr_name) for env in self._copies(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an attribute of the copy behind each slot.

        Args:
            attr_name: the attribute's name.
            value: its new value.
            indices: slots (``None``: all).
        """
        for env in self._copies(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        """Call a method of the copy behind each slot.

        Args:
            method_name: the method's name.
            *method_args: its positional arguments.
            indices: slots (``None``: all).
            **method_kwargs: its keyword arguments.

        Returns:
            One result per slot.
        """
        return [getattr(env, method_name)(*method_args, **method_kwargs)
                for env in self._copies(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        """``False`` for every slot: the copies are hevbook envs, never Gymnasium wrappers.

        Args:
            wrapper_class: the wrapper asked about.
            indices: slots (``None``: all).
        """
        return [False] * len(self._get_indices(indices))


__all__ = ["AgentVecEnv"]
