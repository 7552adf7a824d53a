"""MA-POCA (Cohen et al. 2022, "On the Use and Misuse of Absorbing States in Multi-agent
Reinforcement Learning"), as in Unity ML-Agents, in PyTorch.

Read its five parts in order, each top to bottom:

1. :mod:`~hevbook.marl.poca.config`: every hyperparameter in one dataclass, and the envs it makes;
2. :mod:`~hevbook.marl.poca.networks`: the decentralised actor and the centralised critic with
   residual self-attention;
3. :mod:`~hevbook.marl.poca.run_files`: a run directory's checkpoints, config, policy and log;
4. :mod:`~hevbook.marl.poca.rollout`: the lambda-returns with posthumous credit, a trained actor
   as a policy of the envs, the rollout over several env copies and its second process;
5. :mod:`~hevbook.marl.poca.train`: the update, and the training loop with its curriculum and
   convergence rule.

Every name in ``__all__`` is importable from here (``from hevbook.marl.poca import train_poca``).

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

Stock ML-Agents hyperparameters are the defaults of
:class:`~hevbook.marl.poca.config.POCAConfig` (batch 1024; buffer about 10,240; lr 3e-4; beta
0.01; epsilon 0.2; lambda 0.95; gamma 0.99; 3 epochs; 256 x 2; horizon 64).
"""

from .config import POCAConfig, make_stage_env
from .networks import (Actor, MultiCategorical, POCACritic, ResidualSelfAttention, build_actor,
                       build_critic)
from .rollout import (CRITIC_CHUNK, AsyncCollector, Experience, POCAPolicy, Rollout, VectorTeams,
                      channels_last_view, collect_rollout, lambda_returns, play, score,
                      stack_observations, to_env_actions)
from .run_files import (CHECKPOINT, COMMANDS, CONFIG, CONVERGENCE, LOG, LOG_FIELDS, POLICY,
                        load_actor, load_run, read_log_rows, save_checkpoint,
                        write_log_rows)
from .train import final_stage_rows, poca_update, train_poca

__all__ = ["Actor", "AsyncCollector", "CHECKPOINT", "COMMANDS", "CONFIG", "CONVERGENCE",
           "CRITIC_CHUNK", "Experience", "LOG", "LOG_FIELDS", "MultiCategorical", "POCACritic",
           "POCAConfig", "POCAPolicy", "POLICY", "ResidualSelfAttention", "Rollout",
           "VectorTeams", "build_actor", "build_critic", "channels_last_view", "collect_rollout",
           "final_stage_rows", "lambda_returns", "load_actor", "load_run", "make_stage_env",
           "play", "poca_update", "read_log_rows", "save_checkpoint", "score",
           "stack_observations", "to_env_actions", "train_poca", "write_log_rows"]
