"""When a team has finished learning: the flat-success rule, the learning speed, and a run that
trains on past its nominal steps until the rule holds or its cap."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch

from hevbook.marl.convergence import ConvergenceRule, steps_to_success
from hevbook.marl.poca import POCAConfig, train_poca

torch.set_num_threads(1)
TINY = dict(n_envs=2, horizon=8, minibatch=16, hidden=32, embed=16, heads=2, layers=1)


def _rows(success, steps_per_update=100):
    return [{"agent_steps": (k + 1) * steps_per_update, "success": float(s)}
            for k, s in enumerate(success)]


def test_a_rising_run_is_not_converged_and_a_flat_noisy_one_is():
    rule = ConvergenceRule(window=0.2, tolerance=0.02)
    rising = rule.check(_rows(np.linspace(0.0, 0.9, 100)))
    assert not rising["converged"] and rising["why"] == "rising"
    # across the last 20 % the line rises 0.9 x 0.2 = 0.18 (to the spacing of the updates)
    assert rising["change"] == pytest.approx(0.18, abs=0.005)
    # the fit averages the noise of single updates away (a success over the last 100 episodes
    # moves by about 0.03 from one update to the next in a real run)
    noise = np.random.default_rng(0).normal(0.0, 0.02, 500)
    flat = rule.check(_rows(0.6 + noise))
    assert flat["converged"] and flat["why"] == "flat" and abs(flat["change"]) <= 0.02
    assert flat["window_rows"] == 101 and flat["success"] == pytest.approx(0.6, abs=0.01)
    falling = rule.check(_rows(np.linspace(0.9, 0.3, 100)))
    assert not falling["converged"] and falling["why"] == "falling"


def test_a_solved_run_converges_whatever_its_slope_and_too_few_updates_never_do():
    rule = ConvergenceRule()
    solved = rule.check(_rows(np.linspace(0.9, 1.0, 50)))
    assert solved["converged"] and solved["why"] == "solved"
    few = rule.check(_rows([0.5, 0.5, 0.5]))
    assert not few["converged"] and few["why"] == "too few updates"
    nothing = rule.check([{"agent_steps": 10, "success": math.nan}])
    assert not nothing["converged"] and nothing["window_rows"] == 0


def test_a_level_stretch_of_a_stage_that_began_inside_the_window_is_not_a_plateau():
    # a curriculum's last stage, begun at 1.6 M of a 2 M-step run: near zero and level, as a
    # team that has only begun the harder task (the first world-turn run stopped there)
    rule = ConvergenceRule()
    late = [r for r in _rows(np.full(200, 0.04), 10_000) if r["agent_steps"] > 1_600_000]
    recent = rule.check(late)
    assert not recent["converged"] and recent["why"] == "too recent"
    assert abs(recent["change"]) <= rule.tolerance
    # the same level success over a stage that began before the window is flat
    early = [r for r in _rows(np.full(200, 0.04), 10_000) if r["agent_steps"] > 1_000_000]
    assert rule.check(early)["why"] == "flat"
    # a stage solved inside the window is solved, however recent
    solved = [dict(r, success=0.97) for r in late]
    assert rule.check(solved)["why"] == "solved"


def test_the_default_rule_waits_for_a_plateau_of_two_fifths_of_the_run():
    # climbing for 80 % of the run, then level for its last fifth: a fifth-long window calls
    # it flat, the default (40 %) sees the climb in its first half
    success = np.concatenate([np.linspace(0.3, 0.6, 80), np.full(20, 0.6)])
    assert ConvergenceRule(window=0.2).check(_rows(success))["converged"]
    default = ConvergenceRule().check(_rows(success))
    assert ConvergenceRule().window == 0.4
    assert not default["converged"] and default["why"] == "rising" and default["change"] > 0.05


def test_steps_to_success_is_the_first_update_at_the_threshold():
    rows = _rows([math.nan, 0.1, 0.4, 0.55, 0.3, 0.8])
    assert steps_to_success(rows, 0.5) == 400
    assert steps_to_success(rows, 0.8) == 600
    assert steps_to_success(rows, 0.9) is None
    for bad in (0, 1.5, -0.1, True, "half"):
        with pytest.raises(ValueError, match="threshold must be a success rate"):
            steps_to_success(rows, bad)


def test_steps_to_success_skips_rows_over_too_few_episodes_of_their_stage():
    # a stage's first update: one lucky episode reads as success 1
    rows = [{"agent_steps": 100 * (i + 1), "success": s, "stage_episodes": e}
            for i, (s, e) in enumerate([(1.0, 1), (0.3, 40), (0.6, 90), (0.6, 120)])]
    assert steps_to_success(rows, 0.5) == 100
    assert steps_to_success(rows, 0.5, min_episodes=100) == 400
    assert steps_to_success(rows, 0.8, min_episodes=100) is None
    with pytest.raises(ValueError, match="stage_episodes"):
        steps_to_success([{"agent_steps": 1, "success": 1.0}], 0.5, min_episodes=100)
    with pytest.raises(ValueError, match="min_episodes must be"):
        steps_to_success(rows, 0.5, min_episodes=-1)


def test_a_runs_log_rows_count_the_episodes_of_their_own_stage():
    from hevbook.experiments.runner import _log_rows

    log = {"agent_steps": [10, 20, 30, 40], "success": [0.5, 0.9, 1.0, 0.4],
           "stage": [0, 0, 1, 1], "episodes": [50, 120, 121, 180]}
    rows = _log_rows(log, 2)
    assert [r["agent_steps"] for r in rows] == [30, 40]
    assert [r["stage_episodes"] for r in rows] == [1, 60]


@pytest.mark.parametrize("bad, match", [
    (dict(window=0.0), "window must be a number"), (dict(window=1.0), "window must be below 1"),
    (dict(tolerance=-0.1), "tolerance must be"), (dict(solved=1.5), "solved must be"),
    (dict(min_rows=1), "min_rows must be an integer"), (dict(window="all"), "window must be")])
def test_bad_rules_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        ConvergenceRule(**bad)


def test_a_run_trains_past_its_steps_until_the_rule_or_the_cap(tmp_path):
    config = POCAConfig(env="push_block", preset="book", lr_final=1e-4, **TINY)
    # no episode ends within the cap (the book preset's limit is longer), so no success is
    # measured and the rule cannot hold: the run stops at its cap
    never = ConvergenceRule(window=0.5, min_rows=2)
    out = str(tmp_path / "capped")
    row = train_poca(config, 40, out, progress=False, convergence=never, max_agent_steps=160)
    assert row["agent_steps"] == 160 and not row["convergence"]["converged"]
    assert row["convergence"]["why"] == "too few updates"
    assert json.loads(open(os.path.join(out, "convergence.json")).read())["window"] == 0.5
    # past the nominal steps the schedule holds its final values: a constant tail
    with open(os.path.join(out, "log.csv")) as f:
        lr = [float(line.split(",")[16]) for line in f.read().splitlines()[1:]]
    assert lr[0] == pytest.approx(3e-4) and lr[2:] == [pytest.approx(1e-4)] * (len(lr) - 2)
    # episodes of 4 decisions end in every rollout; a rule that holds at once stops the run
    # at its nominal steps
    short = POCAConfig(env="push_block", preset="book", lr_final=1e-4,
                       env_options={"max_steps": 4}, **TINY)
    always = ConvergenceRule(window=0.9, tolerance=1.0, min_rows=2)
    row = train_poca(short, 40, str(tmp_path / "flat"), progress=False, convergence=always,
                     max_agent_steps=160)
    assert row["agent_steps"] == 64 and row["convergence"]["converged"]
    # a resume keeps the rule it started with; bad input is refused by name
    with pytest.raises(ValueError, match="another convergence rule"):
        train_poca(config, 40, out, resume=True, progress=False, convergence=always,
                   max_agent_steps=160)
    # unless it is told to adopt the new one: a run the old rule stopped trains on under it
    flat = str(tmp_path / "flat")
    stricter = ConvergenceRule(window=0.5, min_rows=10_000)  # never enough updates to fit
    row = train_poca(short, 40, flat, resume=True, progress=False, convergence=stricter,
                     max_agent_steps=160, replace_rule=True)
    assert row["agent_steps"] == 160 and not row["convergence"]["converged"]
    assert json.loads(open(os.path.join(flat, "convergence.json")).read())["min_rows"] == 10_000
    with pytest.raises(ValueError, match="max_agent_steps must be an integer of at least"):
        train_poca(config, 40, str(tmp_path / "x"), progress=False, convergence=never,
                   max_agent_steps=20)
    with pytest.raises(ValueError, match="needs a convergence rule"):
        train_poca(config, 40, str(tmp_path / "y"), progress=False, max_agent_steps=80)


def test_a_curriculum_converges_only_in_its_last_stage(tmp_path):
    from hevbook.marl.poca import final_stage_rows

    rows = [{"agent_steps": k, "success": 1.0, "stage": 0} for k in range(5)] + [
        {"agent_steps": 5 + k, "success": 0.0, "stage": 1} for k in range(3)]
    assert final_stage_rows(rows, 2) == rows[5:] and final_stage_rows(rows, 3) == []
    # episodes of 4 decisions, flat at once, but the first stage never promotes (its window of
    # 10,000 episodes is more than the run plays): the rule that stopped the one-stage run at
    # its nominal steps now waits for the cap
    always = ConvergenceRule(window=0.9, tolerance=1.0, min_rows=2)
    staged = POCAConfig(env="push_block", curriculum=("book", "book_gap1"), lr_final=1e-4,
                        env_options={"max_steps": 4}, promote_window=10_000, **TINY)
    row = train_poca(staged, 40, str(tmp_path / "staged"), progress=False, convergence=always,
                     max_agent_steps=96)
    assert row["stage"] == 0 and row["agent_steps"] >= 96
    assert not row["convergence"]["converged"] and row["convergence"]["window_rows"] == 0
