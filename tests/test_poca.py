"""MA-POCA: the parts that are easy to get wrong, checked on small known cases."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import hevbook
from hevbook.marl.networks import GridEncoder, action_branches
from hevbook.marl.poca import (POCACritic, POCAConfig, POCAPolicy, ResidualSelfAttention,
                               VectorTeams, build_actor, build_critic, collect_rollout,
                               lambda_returns, load_run, poca_update, to_env_actions,
                               train_poca)
from hevbook.envs.rollout import run_episode

torch.set_num_threads(1)
TINY = dict(n_envs=2, horizon=8, minibatch=16, hidden=32, embed=16, heads=2, layers=1)


def test_lambda_returns_match_a_hand_computed_case():
    # one env, one agent, three steps; the trajectory ends at the last step
    rewards = np.array([1.0, 0.0, 2.0]).reshape(3, 1, 1)
    next_values = np.array([0.5, 0.4, 0.3]).reshape(3, 1)
    continues = np.array([1.0, 1.0, 0.0]).reshape(3, 1, 1)
    g = lambda_returns(rewards, next_values, continues, gamma=0.9, lam=0.5)[:, 0, 0]
    g2 = 2 + 0.9 * 0.3
    g1 = 0 + 0.9 * (0.5 * 0.4 + 0.5 * g2)
    g0 = 1 + 0.9 * (0.5 * 0.5 + 0.5 * g1)
    np.testing.assert_allclose(g, [g0, g1, g2], rtol=1e-6)


def test_lambda_one_is_the_discounted_return_and_zero_is_td():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(5, 1, 1))
    v = rng.normal(size=(5, 1))
    c = np.ones((5, 1, 1))
    c[-1] = 0
    mc = lambda_returns(r, v, c, 0.9, 1.0)[:, 0, 0]
    expected = [sum(0.9 ** (k - t) * r[k, 0, 0] for k in range(t, 5)) + 0.9 ** (5 - t) * v[-1, 0]
                for t in range(5)]
    np.testing.assert_allclose(mc, expected, rtol=1e-5)
    td = lambda_returns(r, v, c, 0.9, 0.0)[:, 0, 0]
    np.testing.assert_allclose(td, r[:, 0, 0] + 0.9 * v[:, 0], rtol=1e-5)


def test_posthumous_credit_bootstraps_from_the_groups_next_value():
    # two agents; agent 1 is removed after step 0 while agent 0 goes on and the team later
    # scores: agent 1's return is its reward plus the group's value of the next state
    rewards = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]).reshape(3, 1, 2)
    next_values = np.array([0.8, 0.9, 0.0]).reshape(3, 1)  # terminated after step 2
    continues = np.array([[1, 0], [1, 0], [0, 0]], dtype=float).reshape(3, 1, 2)
    g = lambda_returns(rewards, next_values, continues, gamma=0.5, lam=0.5)[:, 0]
    assert g[0, 1] == pytest.approx(0.0 + 0.5 * 0.8)
    assert g[2, 0] == pytest.approx(1.0)
    assert g[0, 0] > 0  # the team's reward reaches agent 0 through its own trajectory


def test_rollout_gives_removed_agents_the_group_value_of_the_next_state():
    config = POCAConfig(env="dungeon_escape", frame="world", **TINY)
    env = hevbook.make_env("dungeon_escape")
    actor, critic = build_actor(config, env), build_critic(config, env)
    teams = VectorTeams(lambda: hevbook.make_env("dungeon_escape"), 3, seed=0)
    found = 0
    for _ in range(20):
        r = collect_rollout(actor, critic, teams, 40, 0.99, 0.95, torch.Generator().manual_seed(0))
        alive = r.alive
        for t in range(alive.shape[0] - 1):
            for k in range(alive.shape[1]):
                # the env went on (someone still alive at t + 1) but this agent did not
                if alive[t + 1, k].any():
                    for i in np.flatnonzero(alive[t, k] & ~alive[t + 1, k]):
                        found += 1
                        # its return = its reward + gamma * the group's value at t + 1
                        assert r.next_values[t, k] == r.values[t + 1, k]
                        assert r.returns[t, k, i] == pytest.approx(
                            r.rewards[t, k, i] + 0.99 * r.values[t + 1, k], abs=1e-5)
        if found:
            break
    assert found, "no agent was removed mid-episode in 20 rollouts of Dungeon Escape"


@torch.no_grad()
def test_an_absent_agent_changes_nothing_in_the_attention():
    attention = ResidualSelfAttention(16, 2).eval()
    x = torch.randn(4, 3, 16)
    present = torch.tensor([[1, 1, 0], [1, 0, 1], [1, 1, 1], [0, 1, 0]], dtype=torch.bool)
    out = attention(x, present)
    y = x.clone()
    y[~present] = torch.randn(int((~present).sum()), 16) * 10
    torch.testing.assert_close(attention(y, present), out)
    # and a present agent does change it
    z = x.clone()
    z[2, 0] += torch.randn(16)
    assert not torch.allclose(attention(z, present)[2], out[2])


@torch.no_grad()
def test_the_critic_handles_a_changing_number_of_agents():
    critic = POCACritic((5, 32, 32), (7,), hidden=32, embed=16, heads=2).eval()
    obs = torch.rand(2, 3, 5, 32, 32)
    features = critic.encode(obs)
    full = critic.value(features, torch.tensor([[1, 1, 0], [1, 1, 0]], dtype=torch.bool))
    two = critic.value(critic.encode(obs[:, :2]), torch.ones(2, 2, dtype=torch.bool))
    torch.testing.assert_close(full, two)


@torch.no_grad()
def test_the_baseline_reads_the_others_actions_but_not_its_own():
    critic = POCACritic((5, 32, 32), (3, 3), hidden=32, embed=16, heads=2).eval()
    obs = torch.rand(1, 3, 5, 32, 32)
    features = critic.encode(obs)
    present = torch.ones(1, 3, dtype=torch.bool)
    actions = torch.tensor([[[0, 1], [2, 2], [1, 0]]])
    base = critic.baselines(features, actions, present)
    other = actions.clone()
    other[0, 0] = torch.tensor([2, 0])  # change agent 0's action only
    changed = critic.baselines(features, other, present)
    assert changed[0, 0] == pytest.approx(float(base[0, 0]), abs=1e-6)  # not its own
    assert abs(float(changed[0, 1] - base[0, 1])) > 1e-6  # but the others' baselines
    assert abs(float(changed[0, 2] - base[0, 2])) > 1e-6
    # an absent agent's action reaches nobody's baseline
    present[0, 2] = False
    b1 = critic.baselines(features, actions, present)
    other = actions.clone()
    other[0, 2] = torch.tensor([0, 0])
    torch.testing.assert_close(critic.baselines(features, other, present)[0, :2], b1[0, :2])


@torch.no_grad()
def test_value_and_baselines_in_one_pass_match_the_two_calls():
    critic = POCACritic((5, 32, 32), (3, 3), hidden=32, embed=16, heads=2).eval()
    features = critic.encode(torch.rand(4, 3, 5, 32, 32))
    actions = torch.randint(0, 3, (4, 3, 2))
    present = torch.tensor([[1, 1, 1], [1, 0, 1], [0, 1, 0], [1, 1, 0]], dtype=torch.bool)
    value, baselines = critic.value_and_baselines(features, actions, present)
    torch.testing.assert_close(value, critic.value(features, present))
    torch.testing.assert_close(baselines, critic.baselines(features, actions, present))


@pytest.mark.parametrize("name", hevbook.ENV_NAMES)
@pytest.mark.parametrize("frame", hevbook.FRAMES)
def test_one_update_on_every_env_and_frame(name, frame):
    config = POCAConfig(env=name, frame=frame, **TINY)
    env = hevbook.make_env(name, frame=frame)
    actor, critic = build_actor(config, env), build_critic(config, env)
    assert actor.branches == action_branches(env.action_space("agent_0"))
    teams = VectorTeams(lambda: hevbook.make_env(name, frame=frame), 2, seed=1)
    gen = torch.Generator().manual_seed(0)
    rollout = collect_rollout(actor, critic, teams, 6, 0.99, 0.95, gen)
    assert rollout.obs.shape[:3] == (6, 2, env.n_agents)
    assert np.isfinite(rollout.returns[rollout.alive]).all()
    optimizer = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()), 1e-3)
    before = [p.detach().clone() for p in actor.parameters()]
    stats = poca_update(actor, critic, optimizer, rollout, config, 0.2, 0.01, gen)
    assert all(np.isfinite(v) for v in stats.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, actor.parameters()))


def test_same_seed_same_rollout():
    def rollout():
        torch.manual_seed(0)
        config = POCAConfig(env="push_block", preset="book", **TINY)
        env = hevbook.make_env("push_block", preset="book")
        actor, critic = build_actor(config, env), build_critic(config, env)
        teams = VectorTeams(lambda: hevbook.make_env("push_block", preset="book"), 2, seed=5)
        return collect_rollout(actor, critic, teams, 10, 0.99, 0.95,
                               torch.Generator().manual_seed(3))
    a, b = rollout(), rollout()
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.obs, b.obs)


def test_train_checkpoint_resume_and_policy(tmp_path):
    out = str(tmp_path / "run")
    config = POCAConfig(env="push_block", preset="book", **TINY)
    row = train_poca(config, 40, out, progress=False, checkpoint_every=1)
    assert row["update"] == 2 and row["agent_steps"] == 64  # 2 envs x 8 steps x 2 agents
    state = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=True)
    assert set(state) >= {"actor", "critic", "optimizer", "counters"}
    saved, _ = load_run(out)
    assert saved == config
    with pytest.raises(ValueError, match="not empty"):
        train_poca(config, 40, out, progress=False)
    with pytest.raises(ValueError, match="differs"):
        train_poca(POCAConfig(env="push_block", preset="book", **{**TINY, "horizon": 4}), 80,
                   out, resume=True, progress=False)
    row = train_poca(config, 100, out, resume=True, progress=False)
    assert row["update"] == 4 and row["agent_steps"] == 128
    with open(os.path.join(out, "log.csv")) as f:
        assert [line.split(",")[0] for line in f.read().splitlines()[1:]] == ["1", "2", "3", "4"]
    policy = POCAPolicy.load(out, seed=0)
    env = hevbook.make_env("push_block", preset="book", max_steps=20)
    result = run_episode(env, policy, seed=0)
    assert result.length == 20


def test_curriculum_promotes_and_checks_spaces(tmp_path):
    config = POCAConfig(env="planar_construction", curriculum=("stage0", "stage1"),
                        promote_success=0.0, promote_window=1, env_options={"max_steps": 10},
                        **TINY)
    rows = []
    train_poca(config, 600, str(tmp_path / "c"), progress=False, on_update=rows.append)
    stages = [r["stage"] for r in rows]
    assert stages[0] == 0 and stages[-1] == 1 and rows[-1]["preset"] == "stage1"
    assert stages == sorted(stages)
    with pytest.raises(ValueError, match="other spaces"):
        train_poca(POCAConfig(env="push_block", curriculum=("book", "small"), **TINY), 10,
                   str(tmp_path / "d"), progress=False)


@pytest.mark.parametrize("bad, match", [
    (dict(env="pushblock"), "unknown env"), (dict(frame="bev"), "unknown frame"),
    (dict(n_envs=0), "n_envs must be a positive integer"), (dict(gamma=1.5), "gamma"),
    (dict(lr=-1.0), "lr must be"), (dict(embed=30, heads=4), "multiple of heads"),
    (dict(preset="huge"), "unknown preset"), (dict(env_options={"n_agent": 2}), "unknown option"),
    (dict(seed=-1), "seed"),
])
def test_bad_configs_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        POCAConfig(**bad)


def test_grid_encoder_refuses_a_grid_too_small():
    with pytest.raises(ValueError, match="too small"):
        GridEncoder((5, 6, 6))
    assert GridEncoder((5, 32, 32), hidden=64)(torch.zeros(2, 5, 32, 32)).shape == (2, 64)


def test_the_collector_process_trains_and_resumes(tmp_path):
    out = str(tmp_path / "async")
    config = POCAConfig(env="dungeon_escape", collector_process=True, **TINY)
    rows = []
    row = train_poca(config, 100, out, progress=False, on_update=rows.append)
    assert row["update"] >= 2 and all(np.isfinite(r["value_loss"]) for r in rows)
    assert rows[-1]["agent_steps"] > rows[0]["agent_steps"]
    row2 = train_poca(config, 200, out, resume=True, progress=False)
    assert row2["update"] > row["update"] and row2["agent_steps"] >= 200


def test_bench_train_measures_both_trainers_in_one_run():
    from hevbook.marl.benchmark import bench_train

    result = bench_train(agent_steps=64, threads=1, preset="tiny", progress=False, n_envs=2,
                         horizon=16, minibatch=32)
    trainers = [r["trainer"] for r in result["rows"]]
    assert trainers == ["poca", "sb3_ppo", "poca"]
    assert all(r["agent_steps_per_s"] > 0 for r in result["rows"])
    poca = min(r["agent_steps_per_s"] for r in result["rows"] if r["trainer"] == "poca")
    assert result["ratio"] == pytest.approx(poca / result["sb3_agent_steps_per_s"])


@pytest.mark.parametrize("frame, controller", [("world", "turn"), ("ego", "compass")])
def test_a_team_trains_with_the_controller_swapped(tmp_path, frame, controller):
    """The controller ablation: actions take the controller's format, not the frame's."""
    config = POCAConfig(env="push_block", frame=frame, preset="tiny", n_envs=2, horizon=8,
                        minibatch=16, epochs=1,
                        env_options={"controller": controller, "heading_channels": True,
                                     "rotate_arena": False})
    row = train_poca(config, 64, str(tmp_path / "run"), progress=False)
    assert row["agent_steps"] >= 64, row
    env = hevbook.make_env("push_block", frame=frame, preset="tiny", controller=controller)
    env.reset(seed=0)
    actions = to_env_actions(env, np.ones((len(env.agents), 2), dtype=np.int64))
    for agent, action in actions.items():
        assert env.action_space(agent).contains(action), (controller, action)
        assert isinstance(action, int) == (controller == "turn"), (controller, action)
