"""MA-POCA, part 2: the decentralised actor and the centralised critic with residual
self-attention, built to a config's sizes (:mod:`hevbook.marl.poca` gives the reading order)."""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ..networks import DEFAULT_CONV, GridEncoder, action_branches, init_layer, mlp
from .config import POCAConfig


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
