"""Learning is shown, not assumed: MA-POCA runs must beat their untrained selves, and the long
one the constant policy too, by a clear margin on fixed evaluation seeds.

Both train a world-frame team on Push Block's ``book_gap1`` preset (the first stage of the
book's curriculum: blocks start at most 1 from the goal), with the collector process on the
second core. The runs are seeded, so they give the same team every time on the same machine and
library versions, but not across CPUs.

- The quick check, in the default run: the settings of chapter 4's live run, on its first stage,
  for QUICK_STEPS agent steps (about two minutes on two cores), with minibatches of 256 (four
  gradient steps where the stock 1,024 takes one, for about the same compute, as the experiment
  grid trains). Measured on QUICK_EPISODES evaluation episodes, against the untrained team's
  0.17 blocks an episode: 0.42 after 131,072 steps, 0.30 after 98,304, and with seed 1 (114,688
  steps of chapter 4's curriculum) 0.32 against 0.15, hence a margin of 0.1. At 98,304 steps, with the
  stock minibatch the run learned nothing (0.17 on 30 episodes), nor with a learning rate four
  times higher and an entropy bonus of 0.01 (0.17). With the learning rate at 1e-12 (the config
  refuses 0) the check fails: the trained team is then the untrained one.
- The slow check (marked ``slow``: ``pytest -m slow tests``, a stage of its own in
  ``.ci/run``) trains with the book's settings until the team also beats the constant policy. On
  an AVX2-only machine 800 k agent steps gave a team that delivered 0.90 blocks an episode
  against the constant policy's 0.87, and 1.2 M steps 1.63 (success 0.67 against 0.30), so it
  trains for 1.2 M.
"""

from __future__ import annotations

import os

import pytest
import torch

import hevbook
from hevbook.marl.evaluate import baseline_policies, evaluate_policy_factory
from hevbook.marl.poca import POCAConfig, POCAPolicy, build_actor, load_actor, train_poca

STEPS = int(os.environ.get("HEVBOOK_LEARNING_TEST_STEPS", "1200000"))
QUICK_STEPS = 131_072  # 32 updates of 32 env copies x 64 decisions x 2 agents
QUICK_MARGIN = 0.1  # blocks an episode above the untrained team
QUICK_EPISODES = 60
EPISODES = 30
EVAL_SEED = 1_000_000
PRESET = "book_gap1"


def train_and_score(config: POCAConfig, steps: int, out: str, policies=("untrained", "trained"),
                    episodes: int = EPISODES):
    """Train ``config`` for ``steps`` agent steps into ``out``; the evaluation summaries, over
    ``episodes`` episodes, of the named policies (``untrained``: the same actor before training,
    ``trained``, ``constant``)."""
    torch.set_num_threads(1)
    train_poca(config, steps, out, progress=False)
    env = hevbook.make_env("push_block", preset=PRESET)
    torch.manual_seed(config.seed)  # the actor train_poca started from
    untrained = POCAPolicy(build_actor(config, env))
    trained = POCAPolicy(load_actor(out)[1])
    makers = {"untrained": lambda seed: untrained, "trained": lambda seed: trained,
              "constant": baseline_policies("push_block")["constant"]}
    return {name: evaluate_policy_factory(env, makers[name], episodes, EVAL_SEED)["summary"]
            for name in policies}


def quick_config(**changes) -> POCAConfig:
    """The quick check's settings (``changes``: fields to override, e.g. ``lr=1e-12``)."""
    settings = dict(env="push_block", frame="world", preset=PRESET, n_envs=32, minibatch=256,
                    lr=2.5e-4, beta=0.03, seed=0, collector_process=True)
    return POCAConfig(**{**settings, **changes})


def test_two_minutes_of_training_beat_the_untrained_team(tmp_path):
    figures = train_and_score(quick_config(), QUICK_STEPS, str(tmp_path / "run"),
                              episodes=QUICK_EPISODES)
    delivered = {k: v["delivered"] for k, v in figures.items()}
    print(delivered, {k: v["success_rate"] for k, v in figures.items()})
    assert delivered["trained"] >= delivered["untrained"] + QUICK_MARGIN, delivered


@pytest.mark.slow
def test_a_short_run_beats_the_untrained_team_and_the_constant_policy(tmp_path):
    config = POCAConfig(env="push_block", frame="world", preset=PRESET, n_envs=32,
                        lr=2.5e-4, beta=0.03, seed=0, collector_process=True)
    figures = train_and_score(config, STEPS, str(tmp_path / "run"),
                              ("untrained", "constant", "trained"))
    delivered = {k: v["delivered"] for k, v in figures.items()}
    print(delivered, {k: v["success_rate"] for k, v in figures.items()})
    assert delivered["trained"] >= delivered["untrained"] + 0.5, delivered
    assert delivered["trained"] >= 1.2 * delivered["constant"], delivered
