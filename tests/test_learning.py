"""Learning is shown, not assumed: a short MA-POCA run must beat its untrained self and the
constant policy by a clear margin on fixed evaluation seeds.

This is the one slow unit test (a few minutes on two cores): it trains a world-frame team on
Push Block's ``book_gap1`` preset (the first stage of the book's curriculum: blocks start at
most 1 from the goal), with the collector process on the second core. The run is seeded, so
it gives the same team every time on the same machine and library versions, but not across
CPUs: on an AVX2-only machine 800 k agent steps gave a team that delivered 0.90 blocks an episode
against the constant policy's 0.87, and 1.2 M steps 1.63 (success 0.67 against 0.30), so the test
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
EPISODES = 30
EVAL_SEED = 1_000_000


@pytest.mark.learning
@pytest.mark.skipif(os.environ.get("HEVBOOK_SKIP_LEARNING") == "1",
                    reason="HEVBOOK_SKIP_LEARNING=1")
def test_a_short_run_beats_the_untrained_team_and_the_constant_policy(tmp_path):
    torch.set_num_threads(1)
    config = POCAConfig(env="push_block", frame="world", preset="book_gap1", n_envs=32,
                        lr=2.5e-4, beta=0.03, seed=0, collector_process=True)
    out = str(tmp_path / "run")
    train_poca(config, STEPS, out, progress=False)
    env = hevbook.make_env("push_block", preset="book_gap1")

    def score(make):
        return evaluate_policy_factory(env, make, EPISODES, EVAL_SEED)["summary"]

    torch.manual_seed(config.seed)
    untrained = POCAPolicy(build_actor(config, env))
    trained = POCAPolicy(load_actor(out)[1])
    figures = {
        "untrained": score(lambda s: untrained),
        "constant": score(baseline_policies("push_block")["constant"]),
        "trained": score(lambda s: trained),
    }
    delivered = {k: v["delivered"] for k, v in figures.items()}
    print(delivered, {k: v["success_rate"] for k, v in figures.items()})
    assert delivered["trained"] >= delivered["untrained"] + 0.5, delivered
    assert delivered["trained"] >= 1.2 * delivered["constant"], delivered
