"""MA-POCA, part 4: the lambda-returns with posthumous credit, a trained actor as a policy of
the hevbook envs, the rollout over several env copies and its collection in a second process
(:mod:`hevbook.marl.poca` gives the reading order)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from .config import POCAConfig, make_stage_env
from .networks import Actor, POCACritic, build_actor
from .run_files import load_actor


# ------------------------------------------------------------------------------------------------
# Lambda-returns with posthumous credit
# ------------------------------------------------------------------------------------------------
def lambda_returns(rewards: np.ndarray, next_values: np.ndarray, continues: np.ndarray,
                   gamma: float, lam: float) -> np.ndarray:
    """Every agent's lambda-return, walking back in time.

    ``G_t = r_t + gamma * (V_next + lam * c_t * (G_{t+1} - V_next))``: with ``c_t = 1`` (the
    agent acts again at ``t + 1`` in the same episode) that is
    ``r_t + gamma * ((1 - lam) V(s_{t+1}) + lam G_{t+1})``; with ``c_t = 0`` the agent's
    trajectory ends and it bootstraps from ``V_next`` alone: the group's value of the next state
    when the team goes on without it (posthumous credit), 0 at termination, the value of the
    final observation at truncation, the value of the current state at the end of a rollout.

    Args:
        rewards: ``(T, envs, agents)``, each agent's reward at each step.
        next_values: ``(T, envs)``, the bootstrap value ``V_next`` after each env step.
        continues: ``(T, envs, agents)``, 1 where the agent acts again at ``t + 1`` in the same
            episode (0 at the last step of the rollout).
        gamma: discount.
        lam: lambda.

    Returns:
        ``(T, envs, agents)`` float32 returns (meaningless where the agent did not act).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    next_values = np.asarray(next_values, dtype=np.float64)[..., None]
    continues = np.asarray(continues, dtype=np.float64)
    returns = np.zeros_like(rewards)
    following = np.zeros(rewards.shape[1:])
    for t in range(rewards.shape[0] - 1, -1, -1):
        nv = next_values[t]
        following = rewards[t] + gamma * (nv + lam * continues[t] * (following - nv))
        returns[t] = following
    return returns.astype(np.float32)


# ------------------------------------------------------------------------------------------------
# Acting: a trained actor as a policy of the hevbook envs
# ------------------------------------------------------------------------------------------------
def stack_observations(env, observations: dict) -> tuple[np.ndarray, list[int]]:
    """The live agents' observations as one array, with their slots in ``possible_agents``.

    Args:
        env: an hevbook env.
        observations: ``{agent: grid}`` as the env returned them.

    Returns:
        ``(float32 (live, C, H, W), [slot of each row])``.
    """
    slots = [env.agent_name_mapping[a] for a in env.agents]
    if not slots:
        return np.zeros((0, *env.observation_space(env.possible_agents[0]).shape),
                        np.float32), slots
    return np.stack([observations[a] for a in env.agents]).astype(np.float32, copy=False), slots


def to_env_actions(env, actions: np.ndarray) -> dict:
    """Rows of integer actions as the env's action dict.

    Args:
        env: an hevbook env.
        actions: ``(live agents, branches)`` integers, rows in the order of ``env.agents``.

    Returns:
        ``{agent: action}``: arrays with the compass controller (the world frame's), ints with
        the turn controller (the ego frames').
    """
    if env.controller == "compass":
        return {a: actions[i].astype(np.int64) for i, a in enumerate(env.agents)}
    return {a: int(actions[i, 0]) for i, a in enumerate(env.agents)}


class POCAPolicy:
    """A trained actor as a team policy ``policy(env, observations) -> {agent: action}``.

    Args:
        actor: the :class:`~hevbook.marl.poca.networks.Actor`.
        deterministic: take each branch's most likely action instead of sampling.
        seed: seeds the sampling stream.
    """

    def __init__(self, actor: Actor, deterministic: bool = False, seed: int = 0):
        self.actor = actor.eval()
        self.deterministic = deterministic
        self.generator = torch.Generator().manual_seed(int(seed))

    @classmethod
    def load(cls, run_dir: str, deterministic: bool = False, seed: int = 0) -> "POCAPolicy":
        """The actor of a run directory written by :func:`~hevbook.marl.poca.train.train_poca`.

        Args:
            run_dir: the run directory (``config.json``, and ``policy.pt`` or ``checkpoint.pt``).
            deterministic: see the class.
            seed: see the class.

        Returns:
            The policy.

        Raises:
            FileNotFoundError: the run has neither ``policy.pt`` nor ``checkpoint.pt``.
        """
        return cls(load_actor(run_dir)[1], deterministic, seed)

    def __call__(self, env, observations) -> dict:
        """Actions of the live agents of ``env``."""
        obs, _ = stack_observations(env, observations)
        with torch.inference_mode():
            dist = self.actor.distribution(torch.from_numpy(obs))
            acts = dist.mode() if self.deterministic else dist.sample(self.generator)
        return to_env_actions(env, acts.numpy())


# ------------------------------------------------------------------------------------------------
# Rollout over several env copies
# ------------------------------------------------------------------------------------------------


def _episode_seed(run_seed: int, copy: int, episode: int) -> int:
    """The reset seed of an env copy's episode: distinct per run, copy and episode."""
    return int(np.random.SeedSequence([run_seed, copy, episode]).generate_state(1)[0])


class VectorTeams:
    """``n`` copies of an env, stepped in lockstep, padded to ``possible_agents``.

    Observations come as ``(n, agents, C, H, W)`` with zeros for agents not present and an
    ``alive`` mask; a copy whose episode ends is reset at once (seeded by
    ``(seed, copy, episode)``), and the finished episode's return, length, success and blocks
    or events are kept in ``finished``.

    Args:
        make_env: a function making one env.
        n: copies.
        seed: the run's seed.
        start_episode: the episode counter to start from (a resumed run goes on from its count).
    """

    def __init__(self, make_env: Callable, n: int, seed: int, start_episode: int = 0):
        self.envs = [make_env() for _ in range(n)]
        env = self.envs[0]
        self.n, self.n_agents = n, len(env.possible_agents)
        self.obs_shape = env.observation_space(env.possible_agents[0]).shape
        self.seed = seed
        self.episodes = [start_episode] * n
        self.obs = np.zeros((n, self.n_agents, *self.obs_shape), np.float32)
        self.alive = np.zeros((n, self.n_agents), bool)
        self.returns = np.zeros(n)
        self.lengths = np.zeros(n, dtype=np.int64)
        self.events = [[] for _ in range(n)]
        self.finished: list[dict] = []
        for k in range(n):
            self._reset(k)

    def _reset(self, k: int) -> None:
        env = self.envs[k]
        obs, _ = env.reset(seed=_episode_seed(self.seed, k, self.episodes[k]))
        self.episodes[k] += 1
        self.obs[k] = 0.0
        self.alive[k] = False
        for a in env.agents:
            i = env.agent_name_mapping[a]
            self.obs[k, i] = obs[a]
            self.alive[k, i] = True
        self.returns[k], self.lengths[k], self.events[k] = 0.0, 0, []

    def step(self, actions: np.ndarray):
        """Step every copy.

        Args:
            actions: ``(n, agents, branches)`` integers; rows of absent agents are ignored.

        Returns:
            ``(rewards (n, agents), terminated (n,), truncated (n,), final_obs, final_alive)``:
            ``final_obs[k]`` / ``final_alive[k]`` are the last observations of a copy truncated
            at this step (``None`` otherwise), for the bootstrap; the copy is already reset.
        """
        rewards = np.zeros((self.n, self.n_agents), np.float32)
        terminated = np.zeros(self.n, bool)
        truncated = np.zeros(self.n, bool)
        final_obs: list = [None] * self.n
        final_alive: list = [None] * self.n
        for k, env in enumerate(self.envs):
            live = list(env.agents)
            idx = [env.agent_name_mapping[a] for a in live]
            acts = to_env_actions(env, actions[k, idx])
            obs, rew, terms, truncs, infos = env.step(acts)
            info = infos[live[0]]
            self.returns[k] += info["group_reward"]
            self.lengths[k] += 1
            self.events[k].extend(info["events"])
            self.obs[k] = 0.0
            self.alive[k] = False
            for a, i in zip(live, idx):
                rewards[k, i] = rew[a]
            if env.agents:
                for a in env.agents:
                    i = env.agent_name_mapping[a]
                    self.obs[k, i] = obs[a]
                    self.alive[k, i] = True
                continue
            # the episode ended: truncated at the limit, or terminated (done, failed, all gone)
            truncated[k] = any(truncs.values()) and not any(
                terms[a] and not truncs[a] for a in live)
            terminated[k] = not truncated[k]
            if truncated[k]:
                final = np.zeros((self.n_agents, *self.obs_shape), np.float32)
                alive = np.zeros(self.n_agents, bool)
                for a, i in zip(live, idx):
                    if not terms[a]:
                        final[i], alive[i] = obs[a], True
                final_obs[k], final_alive[k] = final, alive
            self.finished.append({
                "return": float(self.returns[k]), "length": int(self.lengths[k]),
                "success": bool(env.success), "terminated": bool(terminated[k]),
                "delivered": env.count_deliveries(self.events[k]),
                "events": len(self.events[k])})
            self._reset(k)
        return rewards, terminated, truncated, final_obs, final_alive


#: env steps per batch of the critic's pass over a rollout.
CRITIC_CHUNK = 512


@dataclass
class Rollout:
    """One rollout: ``T`` steps of ``n`` env copies of ``A`` agent slots.

    Args:
        obs: ``(T, n, A, C, H, W)`` observations (zeros for absent agents).
        alive: ``(T, n, A)`` bool, the agents that acted.
        actions: ``(T, n, A, branches)``.
        logp: ``(T, n, A)`` log-probabilities of the actions under the behaviour policy.
        values: ``(T, n)`` group values.
        baselines: ``(T, n, A)`` counterfactual baselines.
        rewards: ``(T, n, A)``.
        next_values: ``(T, n)`` the bootstrap value after each step.
        returns: ``(T, n, A)`` lambda-returns.
    """

    obs: np.ndarray  # (T, n, A, C, H, W)
    alive: np.ndarray  # (T, n, A) bool
    actions: np.ndarray  # (T, n, A, branches)
    logp: np.ndarray  # (T, n, A)
    values: np.ndarray  # (T, n)
    baselines: np.ndarray  # (T, n, A)
    rewards: np.ndarray  # (T, n, A)
    next_values: np.ndarray  # (T, n): the bootstrap value after each step
    returns: np.ndarray  # (T, n, A)


@dataclass
class Experience:
    """What the env copies gave in one rollout, before the critic has seen it.

    Args:
        obs: ``(T, n, A, C, H, W)`` observations (zeros for absent agents).
        alive: ``(T, n, A)`` bool, the agents that acted.
        actions: ``(T, n, A, branches)``.
        logp: ``(T, n, A)`` log-probabilities under the policy that acted.
        rewards: ``(T, n, A)``.
        ended: ``(T, n)`` bool, the copy's episode ended at this step.
        truncated: ``[(t, k, final_obs, final_alive)]`` for every copy truncated at the limit.
        last_obs: ``(n, A, C, H, W)``, the observations after the last step.
        last_alive: ``(n, A)``.
        finished: the figures of every episode that ended (see :class:`VectorTeams`).
    """

    obs: np.ndarray
    alive: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    rewards: np.ndarray
    ended: np.ndarray
    truncated: list
    last_obs: np.ndarray
    last_alive: np.ndarray
    finished: list


def channels_last_view(grids: np.ndarray) -> np.ndarray:
    """An array of ``(..., H, W, C)`` grids seen as ``(..., C, H, W)``, without a copy.

    The rollout's observations are stored this way: channels last is the layout the
    convolutions run fastest on (:class:`~hevbook.marl.networks.GridEncoder`), so the update
    and the critic read them without converting, and the collector pays the strided writes
    one step at a time.

    Args:
        grids: ``(..., H, W, C)``.

    Returns:
        The ``(..., C, H, W)`` view.
    """
    return np.moveaxis(grids, -1, -3)


def play(actor: Actor, teams: VectorTeams, horizon: int, generator: torch.Generator,
         obs: np.ndarray | None = None) -> Experience:
    """Play ``horizon`` steps of every copy, one batched forward pass of the actor per step.

    Args:
        actor: the policy.
        teams: the env copies (their episodes carry over between rollouts).
        horizon: steps per copy.
        generator: the sampling stream.
        obs: a ``(horizon, n, A, C, H, W)`` float32 array to write the observations into (a
            shared buffer); when ``None``, a new one laid out channels last
            (:func:`channels_last_view`).

    Returns:
        An :class:`Experience`.
    """
    n, a = teams.n, teams.n_agents
    branches = len(actor.branches)
    if obs is None:
        c, h, w = teams.obs_shape
        obs = channels_last_view(np.zeros((horizon, n, a, h, w, c), np.float32))
    alive = np.zeros((horizon, n, a), bool)
    actions = np.zeros((horizon, n, a, branches), np.int64)
    logp = np.zeros((horizon, n, a), np.float32)
    rewards = np.zeros((horizon, n, a), np.float32)
    ended = np.zeros((horizon, n), bool)
    truncated: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    with torch.inference_mode():
        for t in range(horizon):
            obs[t], alive[t] = teams.obs, teams.alive
            dist = actor.distribution(torch.from_numpy(obs[t][alive[t]]))
            act = dist.sample(generator)
            actions[t][alive[t]] = act.numpy()  # absent agents keep zeros
            logp[t][alive[t]] = dist.log_prob(act).numpy()
            r, term, trunc, final_obs, final_alive = teams.step(actions[t])
            rewards[t] = r
            ended[t] = term | trunc
            for k in np.flatnonzero(trunc):
                truncated.append((t, int(k), final_obs[k], final_alive[k]))
    finished, teams.finished = teams.finished, []
    return Experience(obs, alive, actions, logp, rewards, ended, truncated, teams.obs.copy(),
                      teams.alive.copy(), finished)


def score(critic: POCACritic, exp: Experience, gamma: float, lam: float) -> Rollout:
    """The critic's values and baselines over a rollout, the bootstraps and the returns.

    The critic runs once over the whole rollout (large batches are cheaper than one small batch
    per step). The bootstrap after each step is the value of the next state of the same
    episode, of the final observation of a truncated episode, of the current state after the
    last step, and 0 after termination.

    Args:
        critic: the critic.
        exp: from :func:`play`.
        gamma: discount.
        lam: lambda.

    Returns:
        A :class:`Rollout`.
    """
    horizon, n, a = exp.alive.shape
    obs_shape = exp.obs.shape[3:]
    branches = exp.actions.shape[-1]
    values = np.zeros((horizon, n), np.float32)
    baselines = np.zeros((horizon, n, a), np.float32)
    next_values = np.zeros((horizon, n), np.float32)
    step = max(1, CRITIC_CHUNK // n)
    with torch.inference_mode():
        for t0 in range(0, horizon, step):
            sl = slice(t0, t0 + step)
            o = torch.from_numpy(exp.obs[sl].reshape(-1, a, *obs_shape))
            m = torch.from_numpy(exp.alive[sl].reshape(-1, a))
            act = torch.from_numpy(exp.actions[sl].reshape(-1, a, branches))
            value, baseline = critic.value_and_baselines(critic.encode(o), act, m)
            values[sl] = value.numpy().reshape(-1, n)
            baselines[sl] = baseline.numpy().reshape(-1, n, a)
        next_values[:-1] = values[1:]
        o, m = torch.from_numpy(exp.last_obs), torch.from_numpy(exp.last_alive)
        next_values[-1] = critic.value(critic.encode(o), m).numpy()
        next_values[exp.ended] = 0.0
        if exp.truncated:
            fo = torch.from_numpy(np.stack([x[2] for x in exp.truncated]))
            fm = torch.from_numpy(np.stack([x[3] for x in exp.truncated]))
            has_agent = fm.any(1)
            v = torch.zeros(len(exp.truncated))
            if has_agent.any():
                v[has_agent] = critic.value(critic.encode(fo[has_agent]), fm[has_agent])
            for (t, k, _, _), value in zip(exp.truncated, v.numpy()):
                next_values[t, k] = value
    continues = np.zeros((horizon, n, a), np.float32)
    continues[:-1] = exp.alive[1:] & exp.alive[:-1] & ~exp.ended[:-1, :, None]
    returns = lambda_returns(exp.rewards, next_values, continues, gamma, lam)
    return Rollout(exp.obs, exp.alive, exp.actions, exp.logp, values, baselines, exp.rewards,
                   next_values, returns)


def collect_rollout(actor: Actor, critic: POCACritic, teams: VectorTeams, horizon: int,
                    gamma: float, lam: float, generator: torch.Generator) -> Rollout:
    """Play ``horizon`` steps of every copy and score them: :func:`play`, then :func:`score`.

    The episodes that ended are left in ``teams.finished``.

    Args:
        actor: the policy.
        critic: the critic (values and baselines of the behaviour policy).
        teams: the env copies (their state carries over between rollouts).
        horizon: steps per copy.
        gamma: discount.
        lam: lambda.
        generator: the sampling stream.

    Returns:
        A :class:`Rollout`.
    """
    exp = play(actor, teams, horizon, generator)
    teams.finished = exp.finished
    return score(critic, exp, gamma, lam)


# ------------------------------------------------------------------------------------------------
# Collecting in a second process, while the learner updates
# ------------------------------------------------------------------------------------------------
def _collector_main(config: POCAConfig, buffers: list, pipe) -> None:
    """The collector process: env copies and a copy of the actor, playing on request."""
    torch.set_num_threads(1)
    env = make_stage_env(config, config.stages()[0])
    actor = build_actor(config, env)
    generator = torch.Generator()
    teams = None
    while True:
        message = pipe.recv()
        if message[0] == "stop":
            return
        if message[0] == "teams":  # (preset, seed, start_episode, sampling seed)
            _, preset, seed, start_episode, sampling_seed = message
            teams = VectorTeams(lambda: make_stage_env(config, preset), config.n_envs, seed,
                                start_episode)
            generator.manual_seed(sampling_seed)
            continue
        _, index, state = message  # "play"
        actor.load_state_dict(state)
        exp = play(actor, teams, config.horizon, generator,
                   obs=channels_last_view(buffers[index].numpy()))
        exp.obs = None  # it is in the shared buffer
        pipe.send(exp)


class AsyncCollector:
    """Plays rollouts in a second process while the learner updates on the previous one.

    The collector acts with the weights it was sent when the rollout began, one update behind
    the learner; PPO's ratio is taken against the log-probabilities of the policy that acted, so
    the update stays correct, a little off-policy (as in asynchronous PPO). Observations travel
    through two shared buffers, used in turn, so nothing large is copied between processes.

    Args:
        config: the run's config (env, sizes, horizon, n_envs).
        obs_shape: ``(C, H, W)``.
        n_agents: agent slots per env copy.
    """

    def __init__(self, config: POCAConfig, obs_shape, n_agents: int):
        import torch.multiprocessing as mp

        ctx = mp.get_context("spawn")
        c, h, w = obs_shape  # the buffers hold the grids channels last (channels_last_view)
        shape = (config.horizon, config.n_envs, n_agents, h, w, c)
        self.buffers = [torch.zeros(shape).share_memory_() for _ in range(2)]
        self.pipe, child = ctx.Pipe()
        self.process = ctx.Process(target=_collector_main,
                                   args=(config, self.buffers, child),
                                   daemon=True)
        self.process.start()
        self.next_index = 0
        self.pending: list[int] = []

    def reset_teams(self, preset, seed: int, start_episode: int, sampling_seed: int) -> None:
        """Start new env copies of ``preset`` (at the start, and at a curriculum promotion).

        Args:
            preset: the stage's preset.
            seed: the reset seed of the copies.
            start_episode: the episode counter to start from.
            sampling_seed: seeds the collector's sampling stream.
        """
        self.pipe.send(("teams", preset, seed, start_episode, sampling_seed))

    def request(self, actor: Actor) -> None:
        """Start a rollout with the actor's current weights.

        Args:
            actor: the learner's actor.
        """
        state = {k: v.detach().clone() for k, v in actor.state_dict().items()}
        self.pipe.send(("play", self.next_index, state))
        self.pending.append(self.next_index)
        self.next_index = 1 - self.next_index

    def receive(self) -> Experience:
        """Wait for the oldest requested rollout.

        Returns:
            Its :class:`Experience`, the observations a view of a shared buffer that stays
            valid until the rollout after the next is requested.
        """
        exp = self.pipe.recv()
        exp.obs = channels_last_view(self.buffers[self.pending.pop(0)].numpy())
        return exp

    def close(self) -> None:
        """Stop the collector process (a rollout in flight is dropped)."""
        if self.process.is_alive():
            if self.pending:
                self.process.terminate()
            else:
                self.pipe.send(("stop",))
            self.process.join(timeout=10)
            if self.process.is_alive():
                self.process.kill()
        self.pipe.close()
