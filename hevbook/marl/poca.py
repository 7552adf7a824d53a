"""MA-POCA (Cohen et al. 2022, "On the Use and Misuse of Absorbing States in Multi-agent
Reinforcement Learning"), as in Unity ML-Agents, in one file of PyTorch.

Read it top to bottom: the config, the networks (a decentralised actor, a centralised critic with
residual self-attention), the lambda-returns with posthumous credit, the rollout over several env
copies, the update, and the training loop with checkpoints, logs and a curriculum.

**Actor.** One network shared by all agents: :class:`~hevbook.marl.networks.GridEncoder` (conv
16@8x8/4, conv 32@4x4/2, dense), an MLP, one categorical head per action branch, so the same code
drives ``Discrete(7)`` (ego frames) and ``MultiDiscrete([3, 3])`` (world frame).

**Critic.** Every agent's observation is encoded and embedded as one *entity*; a residual
self-attention block (4 heads, layer norm) mixes the entities of the agents present and a masked
mean pools them, so the critic takes any number of live agents. The value ``V(s)`` reads the
entities ``g(o_i)`` of all live agents. The counterfactual baseline of agent ``j`` reads ``g(o_j)``
and, for every other live agent ``i``, ``f(o_i, a_i)`` (observation *with* action): it answers
"how well does the team do, given what the others did, whatever ``j`` does". Removed agents are
masked out of the attention, never padded in as absorbing states.

**Returns and credit.** Every agent's reward is its own reward plus the group reward (in the
hevbook envs the env gives each agent the group reward). The lambda-return of agent ``j`` follows
its own steps; at its last step it bootstraps from the group's value of the next state when the
team goes on without it (*posthumous credit*: the team's later reward still reaches an agent that
was removed early), from 0 when the episode terminated, and from the value of the final
observation when the step limit truncated it. The advantage of ``j`` is its lambda-return minus
its baseline; the value and the baselines regress on the same lambda-returns.

**Losses.** PPO's clipped surrogate, clipped value and baseline losses;
``loss = policy + value_coef * (value + baseline_coef * baseline) - beta * entropy``; one Adam
optimiser; the learning rate, the clip epsilon and beta decay linearly over the run
(:ref:`design notes <design-ma-poca>`).

Stock ML-Agents hyperparameters are the defaults of :class:`POCAConfig` (batch 1024; buffer about
10,240; lr 3e-4; beta 0.01; epsilon 0.2; lambda 0.95; gamma 0.99; 3 epochs; 256 x 2; horizon 64).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..data.format import write_atomic
from .convergence import ConvergenceRule
from .networks import DEFAULT_CONV, GridEncoder, action_branches, init_layer, mlp


# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------
@dataclass
class POCAConfig:
    """Every hyperparameter of an MA-POCA run (printed at the start, saved with checkpoints).

    Attributes:
        env: env name (``hevbook.ENV_NAMES``).
        frame: ``world``, ``ego`` or ``ego_forward``.
        preset: the env preset (``None``: the paper's task); ignored when ``curriculum`` is set.
        env_options: extra env options, applied after the preset (or after every stage's).
        curriculum: presets to train on in order; the run moves to the next stage when the
            success rate of the last ``promote_window`` episodes reaches ``promote_success``.
        promote_success: success rate that promotes to the next curriculum stage.
        promote_window: finished episodes the success rate is measured over.
        seed: seeds the networks, the sampling and every env reset.
        n_envs: env copies stepped in lockstep, with one batched forward pass per step.
        horizon: decisions per env copy per rollout (the buffer holds
            ``n_envs * horizon`` env steps, ``x agents`` agent steps).
        epochs: passes over each rollout.
        minibatch: agent steps per gradient step (rounded to whole env steps).
        lr: initial Adam learning rate; ``lr_final`` at the end of the run (linear).
        lr_final: final learning rate.
        beta: initial entropy bonus; ``beta_final`` at the end.
        beta_final: final entropy bonus.
        epsilon: initial PPO clip; ``epsilon_final`` at the end.
        epsilon_final: final PPO clip.
        gamma: discount.
        lam: lambda of the lambda-returns.
        hidden: width of the encoders' dense layer and of the MLPs.
        layers: dense layers of the MLPs after the encoder.
        conv: ``(filters, kernel, stride)`` of the grid encoder's convolutions.
        embed: width of the critic's entity embeddings.
        heads: attention heads of the critic.
        value_coef: weight of the value and baseline losses.
        baseline_coef: weight of the baseline loss within them.
        max_grad_norm: gradient clipping norm.
        normalize_advantages: standardise advantages per minibatch.
        threads: torch threads.
        collector_process: play the rollouts in a second process (one more core) while the
            learner updates on the previous rollout (:class:`AsyncCollector`); the data is then
            one update old. The process is started with ``spawn``, so a script that trains
            this way needs the usual ``if __name__ == "__main__":`` guard.
    """

    env: str = "push_block"
    frame: str = "world"
    preset: str | None = None
    env_options: dict = field(default_factory=dict)
    curriculum: tuple = ()
    promote_success: float = 0.8
    promote_window: int = 100
    seed: int = 0
    n_envs: int = 16
    horizon: int = 64
    epochs: int = 3
    minibatch: int = 1024
    lr: float = 3e-4
    lr_final: float = 0.0
    beta: float = 0.01
    beta_final: float = 1e-5
    epsilon: float = 0.2
    epsilon_final: float = 0.1
    gamma: float = 0.99
    lam: float = 0.95
    hidden: int = 256
    layers: int = 2
    conv: tuple = DEFAULT_CONV
    embed: int = 128
    heads: int = 4
    value_coef: float = 0.5
    baseline_coef: float = 0.5
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    threads: int = 1
    collector_process: bool = False

    def __post_init__(self):
        import hevbook

        self.curriculum = tuple(self.curriculum)
        try:  # as JSON would give them back, so a saved config compares equal to the given one
            self.env_options = json.loads(json.dumps(dict(self.env_options)))
        except (TypeError, ValueError) as err:
            raise ValueError(f"env_options must be a dict of JSON values, got "
                             f"{self.env_options!r}") from err
        self.conv = tuple(tuple(int(v) for v in c) for c in self.conv)
        if self.env not in hevbook.ENV_NAMES:
            raise ValueError(f"unknown env {self.env!r}; allowed: {list(hevbook.ENV_NAMES)}")
        if self.frame not in hevbook.FRAMES:
            raise ValueError(f"unknown frame {self.frame!r}; allowed: {list(hevbook.FRAMES)}")
        positive = ("n_envs", "horizon", "epochs", "minibatch", "hidden", "embed", "heads",
                    "threads", "promote_window")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.layers < 0:
            raise ValueError(f"layers must be >= 0, got {self.layers!r}")
        for name in ("gamma", "lam", "promote_success"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("lr", "lr_final", "beta", "beta_final", "epsilon", "epsilon_final",
                     "value_coef", "baseline_coef", "max_grad_norm"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.lr <= 0 or self.epsilon <= 0:
            raise ValueError(f"lr and epsilon must be positive, got lr={self.lr!r}, "
                             f"epsilon={self.epsilon!r}")
        if self.embed % self.heads:
            raise ValueError(f"embed ({self.embed}) must be a multiple of heads ({self.heads})")
        envs = hevbook.envs.ENVS[self.env]
        for preset in self.stages():
            envs.resolve_options(preset, self.env_options)  # raises for a bad preset / option

    def stages(self) -> tuple:
        """The presets trained on, in order: the curriculum, or ``(preset,)``."""
        return self.curriculum or (self.preset,)

    def to_json(self) -> str:
        """The config as JSON (for the run directory)."""
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "POCAConfig":
        """The config saved by :meth:`to_json`.

        Args:
            text: the JSON text.

        Returns:
            The config (checked again).

        Raises:
            ValueError: unknown keys or bad values.
        """
        data = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown POCAConfig keys {unknown}; allowed: {sorted(known)}")
        return cls(**data)


# ------------------------------------------------------------------------------------------------
# Networks
# ------------------------------------------------------------------------------------------------
class Actor(nn.Module):
    """The decentralised policy shared by all agents: grid -> one categorical per branch.

    Args:
        obs_shape: ``(channels, rows, cols)``.
        branches: sizes of the action branches (:func:`~hevbook.marl.networks.action_branches`).
        hidden: width of the encoder output and the MLP.
        layers: MLP layers after the encoder.
        conv: the encoder's convolutions.
    """

    def __init__(self, obs_shape, branches: Sequence[int], hidden: int = 256, layers: int = 2,
                 conv=DEFAULT_CONV):
        super().__init__()
        self.branches = tuple(int(b) for b in branches)
        self.encoder = GridEncoder(obs_shape, hidden, conv)
        self.body = mlp(hidden, hidden, layers)
        # a small gain: the first policy is close to uniform in every branch
        self.heads = nn.ModuleList(init_layer(nn.Linear(hidden, n), 0.01) for n in self.branches)

    def forward(self, obs: torch.Tensor) -> list[torch.Tensor]:
        """Logits of every branch.

        Args:
            obs: ``(batch, channels, rows, cols)``.

        Returns:
            One ``(batch, n_branch)`` tensor per branch.
        """
        h = self.body(self.encoder(obs))
        return [head(h) for head in self.heads]

    def distribution(self, obs: torch.Tensor) -> "MultiCategorical":
        """The action distribution for a batch of observations.

        Args:
            obs: ``(batch, channels, rows, cols)``.

        Returns:
            A :class:`MultiCategorical`.
        """
        return MultiCategorical(self(obs))


class MultiCategorical:
    """Independent categorical branches; log-probabilities and entropies are summed.

    Args:
        logits: one ``(batch, n)`` tensor per branch.
    """

    def __init__(self, logits: list[torch.Tensor]):
        # no argument checks: they cost more than the arithmetic at these sizes, and the actions
        # come from the same distributions
        self.dists = [torch.distributions.Categorical(logits=lg, validate_args=False)
                      for lg in logits]

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """Sample actions.

        Args:
            generator: the random stream (``None``: torch's global one).

        Returns:
            ``(batch, branches)`` integer actions.
        """
        return torch.stack([torch.multinomial(d.probs, 1, generator=generator).squeeze(-1)
                            for d in self.dists], dim=-1)

    def mode(self) -> torch.Tensor:
        """The most likely action of every branch, ``(batch, branches)``."""
        return torch.stack([d.probs.argmax(-1) for d in self.dists], dim=-1)

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        """Summed log-probability of actions.

        Args:
            actions: ``(batch, branches)`` integers.

        Returns:
            ``(batch,)``.
        """
        return sum(d.log_prob(actions[..., k]) for k, d in enumerate(self.dists))

    def entropy(self) -> torch.Tensor:
        """Summed entropy, ``(batch,)``."""
        return sum(d.entropy() for d in self.dists)


class ResidualSelfAttention(nn.Module):
    """Self-attention over a set of entities with a residual, layer norm and masked mean pool.

    Args:
        dim: entity width.
        heads: attention heads.
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.pre_norm = nn.LayerNorm(dim)
        # the projections of torch's multi-head attention (and so its checkpoint keys); the
        # attention itself is written out in forward
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.out = nn.Linear(dim, dim)
        self.post_norm = nn.LayerNorm(dim)

    def forward(self, entities: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """Pool a batch of entity sets.

        The arithmetic of ``nn.MultiheadAttention`` with a key padding mask, written with
        broadcast products: the sets hold 2 to 6 agents, and for sets that small the products
        cost less CPU time than torch's fused attention kernel (forward and backward on one
        thread: 42 against 55 ms for 1,536 sets of 2, 44 against 50 ms for 1,024 sets of 3,
        the same for sets of 6).

        Args:
            entities: ``(batch, n, dim)``.
            present: bool ``(batch, n)``; every set needs at least one present entity. Absent
                entities are neither attended to nor pooled.

        Returns:
            ``(batch, dim)``.
        """
        h = self.pre_norm(entities)
        b, n, dim = h.shape
        heads = self.attention.num_heads
        qkv = F.linear(h, self.attention.in_proj_weight, self.attention.in_proj_bias)
        q, k, v = qkv.view(b, n, 3, heads, dim // heads).unbind(2)  # each (b, n, heads, d)
        scores = (q[:, :, None] * k[:, None]).sum(-1) / math.sqrt(dim // heads)  # (b, q, k, h)
        scores = scores.masked_fill(~present[:, None, :, None], float("-inf"))
        attended = (scores.softmax(2)[..., None] * v[:, None]).sum(2).reshape(b, n, dim)
        out = self.post_norm(entities + self.out(self.attention.out_proj(attended)))
        weight = present.unsqueeze(-1).to(out.dtype)
        return (out * weight).sum(1) / weight.sum(1).clamp(min=1.0)


class POCACritic(nn.Module):
    """The centralised critic: the group value ``V(s)`` and each agent's baseline ``b_j``.

    Args:
        obs_shape: ``(channels, rows, cols)``.
        branches: sizes of the action branches.
        hidden: width of the encoder and the value MLP.
        layers: layers of the value MLP.
        embed: entity width.
        heads: attention heads.
        conv: the encoder's convolutions.
    """

    def __init__(self, obs_shape, branches: Sequence[int], hidden: int = 256, layers: int = 2,
                 embed: int = 128, heads: int = 4, conv=DEFAULT_CONV):
        super().__init__()
        self.branches = tuple(int(b) for b in branches)
        self.encoder = GridEncoder(obs_shape, hidden, conv)
        self.obs_entity = init_layer(nn.Linear(hidden, embed), 1.0)  # g(o)
        self.obs_action_entity = init_layer(nn.Linear(hidden + sum(self.branches), embed),
                                            1.0)  # f(o, a)
        self.attention = ResidualSelfAttention(embed, heads)
        self.head = nn.Sequential(mlp(embed, hidden, layers), init_layer(nn.Linear(hidden, 1),
                                                                          1.0))

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """Encode every agent's observation.

        Args:
            obs: ``(batch, agents, C, H, W)``.

        Returns:
            ``(batch, agents, hidden)``.
        """
        b, a = obs.shape[:2]
        return self.encoder(obs.reshape(b * a, *obs.shape[2:])).reshape(b, a, -1)

    def one_hot(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions as concatenated one-hot vectors.

        Args:
            actions: ``(..., branches)`` integers.

        Returns:
            ``(..., sum of branch sizes)`` floats.
        """
        return torch.cat([F.one_hot(actions[..., k].long(), n).float()
                          for k, n in enumerate(self.branches)], dim=-1)

    def value(self, features: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """The group value of each state.

        Args:
            features: ``(batch, agents, hidden)`` from :meth:`encode`.
            present: bool ``(batch, agents)``, the live agents.

        Returns:
            ``(batch,)``.
        """
        return self.head(self.attention(self.obs_entity(features), present)).squeeze(-1)

    def baselines(self, features: torch.Tensor, actions: torch.Tensor,
                  present: torch.Tensor) -> torch.Tensor:
        """The counterfactual baseline of every agent.

        Agent ``j``'s entity set is its own observation alone and every other live agent's
        observation with its action; ``j``'s own action is never read.

        Args:
            features: ``(batch, agents, hidden)`` from :meth:`encode`.
            actions: ``(batch, agents, branches)`` integer actions.
            present: bool ``(batch, agents)``.

        Returns:
            ``(batch, agents)``; entries of absent agents are meaningless.
        """
        b, a, _ = features.shape
        entities, present_j = self._baseline_sets(self.obs_entity(features), features, actions,
                                                  present)
        pooled = self.attention(entities.reshape(b * a, a, -1), present_j.reshape(b * a, a))
        return self.head(pooled).squeeze(-1).reshape(b, a)

    def value_and_baselines(self, features: torch.Tensor, actions: torch.Tensor,
                            present: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`value` and :meth:`baselines` in one pass of the attention and the head.

        The state's entity set and every agent's baseline set go through as one batch: the
        same numbers as the two calls, in half as many (and larger) matrix products.

        Args:
            features: ``(batch, agents, hidden)`` from :meth:`encode`.
            actions: ``(batch, agents, branches)`` integer actions.
            present: bool ``(batch, agents)``.

        Returns:
            ``(value (batch,), baselines (batch, agents))``.
        """
        b, a, _ = features.shape
        own = self.obs_entity(features)
        entities, present_j = self._baseline_sets(own, features, actions, present)
        sets = torch.cat([own[:, None], entities], 1)  # (b, 1 + a, a, e): the state, then each j
        masks = torch.cat([present[:, None], present_j], 1)
        pooled = self.attention(sets.reshape(b * (1 + a), a, -1), masks.reshape(b * (1 + a), a))
        out = self.head(pooled).squeeze(-1).reshape(b, 1 + a)
        return out[:, 0], out[:, 1:]

    def _baseline_sets(self, own: torch.Tensor, features: torch.Tensor, actions: torch.Tensor,
                       present: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every agent ``j``'s entity set: ``g(o_j)`` at ``j``, ``f(o_i, a_i)`` at every other
        ``i``; ``(b, a, a, e)`` entities and their ``(b, a, a)`` presence (``j`` always)."""
        b, a, _ = features.shape
        with_action = self.obs_action_entity(torch.cat([features, self.one_hot(actions)], -1))
        eye = torch.eye(a, dtype=torch.bool, device=features.device)  # [j, i]: i is j itself
        entities = torch.where(eye[None, :, :, None], own[:, None], with_action[:, None])
        present_j = present[:, None, :].expand(b, a, a) | eye[None]  # j itself always present
        return entities, present_j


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
        actor: the :class:`Actor`.
        deterministic: take each branch's most likely action instead of sampling.
        seed: seeds the sampling stream.
    """

    def __init__(self, actor: Actor, deterministic: bool = False, seed: int = 0):
        self.actor = actor.eval()
        self.deterministic = deterministic
        self.generator = torch.Generator().manual_seed(int(seed))

    @classmethod
    def load(cls, run_dir: str, deterministic: bool = False, seed: int = 0) -> "POCAPolicy":
        """The actor of a run directory written by :func:`train_poca`.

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
def make_stage_env(config: POCAConfig, preset):
    """One env of a curriculum stage (or of the run's preset).

    Args:
        config: the run's config (env, frame, env options).
        preset: the stage's preset.

    Returns:
        The env.
    """
    import hevbook

    return hevbook.make_env(config.env, frame=config.frame, preset=preset, **config.env_options)


def build_actor(config: POCAConfig, env) -> Actor:
    """The actor for an env's spaces with a config's sizes.

    Args:
        config: the run's config.
        env: an env of the run.

    Returns:
        A new :class:`Actor`.
    """
    agent = env.possible_agents[0]
    return Actor(env.observation_space(agent).shape, action_branches(env.action_space(agent)),
                 config.hidden, config.layers, config.conv)


def build_critic(config: POCAConfig, env) -> POCACritic:
    """The critic for an env's spaces with a config's sizes.

    Args:
        config: the run's config.
        env: an env of the run.

    Returns:
        A new :class:`POCACritic`.
    """
    agent = env.possible_agents[0]
    return POCACritic(env.observation_space(agent).shape,
                      action_branches(env.action_space(agent)), config.hidden, config.layers,
                      config.embed, config.heads, config.conv)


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


# ------------------------------------------------------------------------------------------------
# Update
# ------------------------------------------------------------------------------------------------
def poca_update(actor: Actor, critic: POCACritic, optimizer: torch.optim.Optimizer,
                rollout: Rollout, config: POCAConfig, epsilon: float, beta: float,
                generator: torch.Generator) -> dict:
    """PPO epochs over a rollout with the POCA losses.

    Args:
        actor: the policy.
        critic: the critic.
        optimizer: one Adam over both.
        rollout: from :func:`collect_rollout`.
        config: epochs, minibatch, coefficients.
        epsilon: the clip of this update.
        beta: the entropy bonus of this update.
        generator: shuffles the minibatches.

    Returns:
        Mean ``policy_loss``, ``value_loss``, ``baseline_loss``, ``entropy``, ``approx_kl``,
        ``clip_fraction`` over the minibatches.
    """
    T, n, a = rollout.alive.shape
    # the minibatches are drawn from the env steps where some agent acted
    rows = torch.from_numpy(np.flatnonzero(rollout.alive.reshape(T * n, a).any(1)))
    flat = lambda x: torch.from_numpy(x.reshape(T * n, *x.shape[2:]))  # noqa: E731
    # the observations as rows of one contiguous channels-last array (no copy when the rollout
    # was played into a channels_last_view): every minibatch's gather copies whole rows, and
    # its (b, a, C, H, W) is a permuted view that the convolutions read without a copy
    obs = flat(rollout.obs).permute(0, 1, 3, 4, 2).contiguous()
    alive, actions = flat(rollout.alive), flat(rollout.actions)
    old_logp, old_values = flat(rollout.logp), flat(rollout.values)
    old_baselines, returns = flat(rollout.baselines), flat(rollout.returns)
    advantages = returns - old_baselines
    steps = len(rows)
    per_batch = max(1, config.minibatch // a)
    stats: dict[str, list] = {k: [] for k in ("policy_loss", "value_loss", "baseline_loss",
                                              "entropy", "approx_kl", "clip_fraction")}
    params = list(actor.parameters()) + list(critic.parameters())
    for _ in range(config.epochs):
        order = rows[torch.randperm(steps, generator=generator)]
        for start in range(0, steps, per_batch):
            idx = order[start:start + per_batch]
            m = alive[idx]
            # index_select copies whole rows: three times faster than indexing obs[idx]
            o = obs.index_select(0, idx).permute(0, 1, 4, 2, 3)  # (b, a, C, H, W)
            # the actor reads every slot (absent ones are zeros) and the absent are dropped after:
            # cheaper than copying out the live observations
            logits = actor(o.reshape(-1, *o.shape[2:]))
            dist = MultiCategorical([lg[m.reshape(-1)] for lg in logits])
            logp = dist.log_prob(actions[idx][m])
            entropy = dist.entropy().mean()
            adv = advantages[idx][m]
            if config.normalize_advantages and adv.numel() > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            ratio = torch.exp(logp - old_logp[idx][m])
            policy_loss = -torch.min(ratio * adv,
                                     ratio.clamp(1 - epsilon, 1 + epsilon) * adv).mean()
            # one encoding of the observations for the value and every baseline
            value, baseline = critic.value_and_baselines(critic.encode(o), actions[idx], m)
            target = returns[idx]
            # the group value regresses on every live agent's return
            value_b = value[:, None].expand_as(target)
            value_loss = _clipped_mse(value_b, old_values[idx][:, None].expand_as(target),
                                      target, epsilon, m)
            baseline_loss = _clipped_mse(baseline, old_baselines[idx], target, epsilon, m)
            loss = (policy_loss + config.value_coef * (value_loss + config.baseline_coef *
                                                        baseline_loss) - beta * entropy)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, config.max_grad_norm, foreach=True)
            optimizer.step()
            with torch.no_grad():
                log_ratio = logp - old_logp[idx][m]
                stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                stats["clip_fraction"].append(float(((ratio - 1).abs() > epsilon).float().mean()))
            stats["policy_loss"].append(float(policy_loss.detach()))
            stats["value_loss"].append(float(value_loss.detach()))
            stats["baseline_loss"].append(float(baseline_loss.detach()))
            stats["entropy"].append(float(entropy.detach()))
    return {k: float(np.mean(v)) for k, v in stats.items()}


def _clipped_mse(pred, old, target, epsilon, mask):
    """PPO's clipped value loss over the masked entries."""
    clipped = old + (pred - old).clamp(-epsilon, epsilon)
    loss = torch.max((pred - target) ** 2, (clipped - target) ** 2)
    return loss[mask].mean()


# ------------------------------------------------------------------------------------------------
# Training loop: checkpoints, logs, curriculum
# ------------------------------------------------------------------------------------------------
CHECKPOINT = "checkpoint.pt"
#: the actor alone, written beside every checkpoint: all a trained team needs to play.
POLICY = "policy.pt"
CONFIG = "config.json"
#: the convergence rule of a run that trains until flat (``train_poca(convergence=...)``).
CONVERGENCE = "convergence.json"
LOG = "log.csv"
#: the commands that made a run, with their commits (written by ``hevbook train``).
COMMANDS = "commands.json"
LOG_FIELDS = ("update", "agent_steps", "env_steps", "episodes", "stage", "preset", "return",
              "length", "success", "delivered", "policy_loss", "value_loss", "baseline_loss",
              "entropy", "approx_kl", "clip_fraction", "lr", "beta", "epsilon",
              "agent_steps_per_s", "wall_s")


def save_checkpoint(path: str, state: dict) -> None:
    """Write a checkpoint (a dict of ``state_dict`` objects, tensors and numbers) atomically.

    Args:
        path: the file.
        state: what :func:`train_poca` keeps: ``actor``, ``critic``, ``optimizer``, counters.
    """
    write_atomic(path, lambda f: torch.save(state, f))


def load_run(run_dir: str) -> tuple[POCAConfig, dict]:
    """The config and latest checkpoint of a run directory.

    Args:
        run_dir: a directory written by :func:`train_poca`.

    Returns:
        ``(config, state)``; the state was loaded with ``weights_only=True``.

    Raises:
        FileNotFoundError: no config or checkpoint in ``run_dir``.
    """
    config_path, ckpt_path = os.path.join(run_dir, CONFIG), os.path.join(run_dir, CHECKPOINT)
    for p in (config_path, ckpt_path):
        if not os.path.exists(p):
            raise FileNotFoundError(f"{p} does not exist: {run_dir!r} is not an MA-POCA run "
                                    f"directory with a checkpoint")
    with open(config_path) as f:
        config = POCAConfig.from_json(f.read())
    state = torch.load(ckpt_path, weights_only=True)
    return config, state


def load_actor(run_dir: str) -> tuple[POCAConfig, Actor]:
    """The config and trained actor of a run: from ``policy.pt`` (the actor alone, what a
    shipped team needs) or else from ``checkpoint.pt``.

    Args:
        run_dir: a directory written by :func:`train_poca`, or a copy of its ``config.json``
            and ``policy.pt``.

    Returns:
        ``(config, actor)``, the actor in eval mode.

    Raises:
        FileNotFoundError: no config, or neither file.
    """
    config_path = os.path.join(run_dir, CONFIG)
    if not os.path.exists(config_path):
        raise FileNotFoundError(f"{config_path} does not exist: {run_dir!r} is not an MA-POCA "
                                f"run directory")
    with open(config_path) as f:
        config = POCAConfig.from_json(f.read())
    for name in (POLICY, CHECKPOINT):
        path = os.path.join(run_dir, name)
        if os.path.exists(path):
            state = torch.load(path, weights_only=True)["actor"]
            break
    else:
        raise FileNotFoundError(f"{run_dir!r} has neither {POLICY} nor {CHECKPOINT}")
    actor = build_actor(config, make_stage_env(config, config.stages()[-1]))
    actor.load_state_dict(state)
    return config, actor.eval()


def _schedule(start: float, end: float, progress: float) -> float:
    return start + (end - start) * min(max(progress, 0.0), 1.0)


def _read_log(path: str, upto: int) -> list[dict]:
    if not os.path.exists(path):
        return []
    def typed(value: str):
        for kind in (int, float):
            try:
                return kind(value)
            except ValueError:
                pass
        return value

    with open(path, newline="") as f:
        rows = [{k: typed(v) for k, v in row.items()} for row in csv.DictReader(f)]
    return [row for row in rows if row["update"] <= upto]


def _write_log(path: str, rows: list[dict]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, LOG_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(path, lambda f: f.write(text.getvalue().encode()))


def train_poca(config: POCAConfig, total_agent_steps: int, out: str, resume: bool = False,
               progress: bool = True, checkpoint_every: int = 10,
               on_update: Callable[[dict], None] | None = None,
               convergence: ConvergenceRule | None = None,
               max_agent_steps: int | None = None, replace_rule: bool = False) -> dict:
    """Train MA-POCA until ``total_agent_steps`` agent steps, checkpointing into ``out``; with
    a ``convergence`` rule, on past them until the training success is flat or
    ``max_agent_steps`` is reached.

    ``out`` holds ``config.json``, ``checkpoint.pt`` (actor, critic and optimiser
    ``state_dict`` objects, counters and random states, written atomically every
    ``checkpoint_every`` updates, at the end and when interrupted), ``policy.pt`` (the actor
    alone) and ``log.csv`` (one row per update; TensorBoard scalars too when ``tensorboard``
    is installed). With
    ``resume`` the run continues from the checkpoint: the networks, optimiser, counters,
    curriculum stage and random streams are restored; the env copies start new episodes (the
    episodes in flight are not saved).

    The learning rate, beta and epsilon go from their first to their final values over
    ``total_agent_steps``. A run with a ``convergence`` rule then keeps training at the final
    values (a constant tail: give ``lr_final`` a floor above 0), checking the rule after every
    update on the rows of the curriculum's last stage (:func:`final_stage_rows`; a run still in
    an earlier stage has not converged), and stops when it holds or at ``max_agent_steps``; the
    rule is saved as ``convergence.json`` beside the config.

    Args:
        config: the run's hyperparameters.
        total_agent_steps: stop after this many agent steps (decisions of live agents).
        out: the run directory: new or empty, or the run to resume.
        resume: continue the run in ``out``.
        progress: show a progress bar.
        checkpoint_every: updates between checkpoints.
        on_update: called with each update's log row.
        convergence: train on past ``total_agent_steps`` until this rule holds
            (:class:`~hevbook.marl.convergence.ConvergenceRule`); ``None``: stop there.
        max_agent_steps: with ``convergence``, the cap (at least ``total_agent_steps``).
        replace_rule: on ``resume``, a run saved with another convergence rule adopts
            ``convergence`` (and says so) instead of refusing; a run the old rule stopped goes
            on until the new one holds or the cap.

    Returns:
        The last log row; with ``convergence``, also ``"convergence"``: the rule's
        :meth:`~hevbook.marl.convergence.ConvergenceRule.check` at the end (its
        ``converged`` is false for a run stopped by the cap).

    Raises:
        ValueError: bad arguments, a non-empty ``out`` without ``resume``, or a ``resume``
            whose saved config (other than in ``threads``) or, without ``replace_rule``,
            convergence rule differs.
    """
    from tqdm import tqdm

    if isinstance(total_agent_steps, bool) or not isinstance(total_agent_steps, int) \
            or total_agent_steps < 1:
        raise ValueError(f"total_agent_steps must be a positive integer, got "
                         f"{total_agent_steps!r}")
    if convergence is None:
        if max_agent_steps is not None:
            raise ValueError(f"max_agent_steps ({max_agent_steps!r}) needs a convergence "
                             f"rule; without one the run stops at total_agent_steps")
        cap = total_agent_steps
    else:
        if not isinstance(convergence, ConvergenceRule):
            raise ValueError(f"convergence must be a ConvergenceRule or None, got "
                             f"{convergence!r}")
        if isinstance(max_agent_steps, bool) or not isinstance(max_agent_steps, int) \
                or max_agent_steps < total_agent_steps:
            raise ValueError(f"max_agent_steps must be an integer of at least "
                             f"total_agent_steps ({total_agent_steps}), got "
                             f"{max_agent_steps!r}")
        cap = max_agent_steps
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be positive, got {checkpoint_every!r}")
    torch.set_num_threads(config.threads)
    os.makedirs(out, exist_ok=True)
    ckpt_path, log_path = os.path.join(out, CHECKPOINT), os.path.join(out, LOG)
    state = None
    if resume and os.path.exists(ckpt_path):
        saved, state = load_run(out)
        diff = {f.name: (getattr(saved, f.name), getattr(config, f.name))
                for f in dataclasses.fields(config)
                if f.name != "threads" and getattr(saved, f.name) != getattr(config, f.name)}
        if diff:  # the thread count may change between runs of a resume; nothing else may
            raise ValueError(f"--resume with a config that differs from the run in {out!r}: "
                             f"{diff} (saved, given)")
    elif resume is False and set(os.listdir(out)) - {COMMANDS}:
        raise ValueError(f"run directory {out!r} is not empty; allowed: a new or empty "
                         f"directory, or resume=True to continue the run in it")
    rule_path = os.path.join(out, CONVERGENCE)
    rule_text = convergence.to_json() if convergence is not None else None
    if state is not None:
        saved_rule = open(rule_path).read() if os.path.exists(rule_path) else None
        if saved_rule != rule_text:
            if not (replace_rule and saved_rule is not None and rule_text is not None):
                raise ValueError(f"--resume with another convergence rule than the run in "
                                 f"{out!r}: {saved_rule} (saved), {rule_text} (given); "
                                 "replace_rule=True adopts the given one")
            print(f"train_poca: {out}: the convergence rule {saved_rule} is replaced by "
                  f"{rule_text}; the run goes on until the new rule holds or its cap")
    write_atomic(os.path.join(out, CONFIG), lambda f: f.write(config.to_json().encode()))
    if rule_text is not None:
        write_atomic(rule_path, lambda f: f.write(rule_text.encode()))

    torch.manual_seed(config.seed)
    stages = config.stages()
    env0 = make_stage_env(config, stages[0])
    shape0, space0 = env0.observation_space(env0.possible_agents[0]).shape, \
        env0.action_space(env0.possible_agents[0])
    for preset in stages[1:]:
        e = make_stage_env(config, preset)
        if (e.observation_space(e.possible_agents[0]).shape != shape0
                or e.action_space(e.possible_agents[0]) != space0
                or len(e.possible_agents) != len(env0.possible_agents)):
            raise ValueError(f"curriculum stage {preset!r} has other spaces or agents than "
                             f"stage {stages[0]!r}; allowed: stages with the same spaces")
    actor, critic = build_actor(config, env0), build_critic(config, env0)
    # fused: one kernel for every parameter's step, a third of the time of the default loop
    optimizer = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()),
                                 lr=config.lr, fused=True)
    generator = torch.Generator().manual_seed(config.seed)
    counters = {"update": 0, "agent_steps": 0, "env_steps": 0, "episodes": 0, "stage": 0,
                "wall_s": 0.0}
    recent: list[dict] = []
    if state is not None:
        actor.load_state_dict(state["actor"])
        critic.load_state_dict(state["critic"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        counters.update({k: (float(v) if k == "wall_s" else int(v))
                         for k, v in state["counters"].items()})
        recent = json.loads(state["recent"])
    rows = _read_log(log_path, counters["update"])

    collector = (AsyncCollector(config, shape0, len(env0.possible_agents))
                 if config.collector_process else None)
    teams = None

    def start_stage():
        """New env copies of the current stage; with a collector, its first rollout starts."""
        nonlocal teams
        preset = stages[counters["stage"]]
        seed, first = config.seed * 1000 + counters["stage"], counters["update"] * 1000
        if collector is None:
            teams = VectorTeams(lambda: make_stage_env(config, preset), config.n_envs, seed,
                                start_episode=first)
        else:
            collector.reset_teams(preset, seed, first, config.seed * 7919 + counters["update"])
            collector.request(actor)

    def next_experience() -> Experience:
        if collector is None:
            return play(actor, teams, config.horizon, generator)
        exp = collector.receive()
        collector.request(actor)  # the next rollout plays while this one trains
        return exp

    def checkpoint():
        save_checkpoint(ckpt_path, {
            "actor": actor.state_dict(), "critic": critic.state_dict(),
            "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
            "torch_rng": torch.get_rng_state(), "counters": dict(counters),
            "recent": json.dumps(recent)})
        save_checkpoint(os.path.join(out, POLICY), {"actor": actor.state_dict()})
        _write_log(log_path, rows)

    writer = None
    try:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(os.path.join(out, "tensorboard"))
    except ImportError:  # TensorBoard is optional
        pass

    def done() -> bool:
        if counters["agent_steps"] >= cap:
            return True
        if counters["agent_steps"] < total_agent_steps:
            return False
        # past the nominal steps a rule is set; it reads the last stage of a curriculum only
        return convergence.check(final_stage_rows(rows, len(stages)))["converged"]

    bar = tqdm(total=total_agent_steps, initial=min(counters["agent_steps"], total_agent_steps),
               disable=not progress, unit=" agent steps", dynamic_ncols=True)
    row = rows[-1] if rows else {}
    try:
        start_stage()
        while not done():
            start = time.perf_counter()
            frac = counters["agent_steps"] / total_agent_steps
            lr = _schedule(config.lr, config.lr_final, frac)
            beta = _schedule(config.beta, config.beta_final, frac)
            epsilon = _schedule(config.epsilon, config.epsilon_final, frac)
            for group in optimizer.param_groups:
                group["lr"] = lr
            actor.eval(), critic.eval()
            exp = next_experience()
            rollout = score(critic, exp, config.gamma, config.lam)
            actor.train(), critic.train()
            losses = poca_update(actor, critic, optimizer, rollout, config, epsilon, beta,
                                 generator)
            steps = int(rollout.alive.sum())
            counters["update"] += 1
            counters["agent_steps"] += steps
            counters["env_steps"] += int(rollout.alive.any(2).sum())
            finished = exp.finished
            counters["episodes"] += len(finished)
            recent = (recent + finished)[-config.promote_window:]
            elapsed = time.perf_counter() - start
            counters["wall_s"] += elapsed
            mean = lambda k: (float(np.mean([e[k] for e in recent]))  # noqa: E731
                              if recent else float("nan"))
            row = {**{k: counters[k] for k in ("update", "agent_steps", "env_steps",
                                               "episodes", "stage")},
                   "preset": stages[counters["stage"]], "return": mean("return"),
                   "length": mean("length"), "success": mean("success"),
                   "delivered": mean("delivered"), **losses, "lr": lr, "beta": beta,
                   "epsilon": epsilon, "agent_steps_per_s": steps / elapsed,
                   "wall_s": counters["wall_s"]}
            rows.append(row)
            if writer is not None:
                for k, v in row.items():
                    if isinstance(v, (int, float)):
                        writer.add_scalar(k, v, counters["agent_steps"])
            if on_update is not None:
                on_update(row)
            bar.update(max(0, min(steps, total_agent_steps - bar.n)))
            bar.set_postfix(success=f"{row['success']:.2f}", ret=f"{row['return']:.2f}",
                            stage=counters["stage"])
            promote = (counters["stage"] + 1 < len(stages)
                       and len(recent) >= config.promote_window
                       and row["success"] >= config.promote_success)
            if promote:
                counters["stage"] += 1
                recent = []
                if collector is not None:
                    collector.receive()  # a rollout of the finished stage: not trained on
                start_stage()
            if counters["update"] % checkpoint_every == 0 or promote:
                checkpoint()
    except KeyboardInterrupt:
        checkpoint()  # the last complete update is kept; run again with resume=True
        raise
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        if collector is not None:
            collector.close()
    checkpoint()
    if convergence is not None:
        row = {**row, "convergence": convergence.check(final_stage_rows(rows, len(stages)))}
    return row


def final_stage_rows(rows: list[dict], stages: int) -> list[dict]:
    """The log rows of a run's last curriculum stage (all of them without a curriculum): what
    its convergence and learning speed are read from, since an earlier stage's success is
    another task's.

    Args:
        rows: log rows in order, each with ``stage``.
        stages: how many stages the run has (1 without a curriculum).

    Returns:
        The rows whose ``stage`` is the last one.
    """
    return [r for r in rows if int(r.get("stage", 0)) == stages - 1]
