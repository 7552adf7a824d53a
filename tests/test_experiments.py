"""The experiment grids, their runner and their tables."""

import dataclasses
import importlib
import json
import os
import shutil
import sys

import numpy as np
import pytest

from hevbook import experiments
from hevbook.cli import main
from hevbook.experiments import tables
from hevbook.experiments.grid import (GROUNDED_GEOMETRY, LOOP_ENVS, grounded_grid,
                                   grounded_settings)
from hevbook.experiments.run_specs import ENV_ORDER
from hevbook.experiments.runner import _team_complete, execute_marl


@pytest.mark.parametrize("profile", ["ci", "book", "paper"])
def test_grids_list_every_cell_once_push_block_first_seed_by_seed(profile):
    loop = experiments.grid("loop", profile)
    assert {r.team.id for r in loop} <= {r.id for r in experiments.grid("marl", profile)}
    # one model per env of the loop and variant (the paper's, the grounded one), and one
    # grounded model for the teams trained with the arena fixed
    fixed = [r for r in loop if r.team.arena == "fixed"]
    grounded_envs, rotated_seeds, fixed_seeds = experiments.GROUNDED_LOOP[profile]
    team_seeds = sorted({r.seed for r in experiments.grid("marl", profile)})

    def first(count):  # the first team seeds, every one for None
        return team_seeds if count is None else team_seeds[:count]

    assert len({r.perception.id for r in loop}) == len(LOOP_ENVS[profile]) + len(
        set(grounded_envs) & set(LOOP_ENVS[profile])) + len({r.env for r in fixed})
    assert fixed and all(r.variant == "grounded" for r in fixed)
    assert {r.env for r in fixed} <= set(grounded_envs)
    assert sorted(r.team.seed for r in fixed if r.env == "push_block") == first(fixed_seeds)
    # the grounded loops in the rotated arena: the paper variant's teams, of the envs and first
    # seeds the profile gives them
    assert [r.id for r in loop if r.variant == "grounded" and r not in fixed] == [
        r.id.replace("/seed", "/grounded/seed") for r in loop if r.variant == "paper"
        and r.env in grounded_envs and r.team.seed in first(rotated_seeds)]
    assert len({r.id for r in loop}) == len(loop)
    assert all("shaping" not in r.perception.dataset.options for r in loop)
    grounded = grounded_grid(profile)
    assert experiments.grid("perception", profile)[-len(grounded):] == grounded
    for kind in ("perception", "grounded", "marl"):
        runs = (grounded if kind == "grounded" else  # the fair Table 3 is tested apart
                [r for r in experiments.grid(kind, profile)
                 if r not in grounded and getattr(r, "row", None) is None])
        if kind == "grounded":  # one id per cell across both perception grids
            every = [r.id for r in experiments.grid("perception", profile)]
            assert len(every) == len(set(every))
        ids = [r.id for r in runs]
        assert len(ids) == len(set(ids))
        envs = [r.env for r in runs]
        assert envs == sorted(envs, key=ENV_ORDER.index)  # Push Block, Dungeon Escape, Planar
        for env in ENV_ORDER:
            # seed 0 of every cell before seed 1 (in the grounded grid, of every dataset)
            for cell in {r.dataset.name if kind == "grounded" else env
                         for r in runs if r.env == env}:
                seeds = [r.seed for r in runs if r.env == env and (
                    kind != "grounded" or r.dataset.name == cell)]
                assert seeds == sorted(seeds)
            frames = {r.frame if kind == "marl" else r.target for r in runs if r.env == env}
            if kind == "grounded":  # every frame, but for the cells the profile leaves out
                specs = experiments.datasets(profile)
                left_out = experiments.GROUNDED_LEFT_OUT[profile]
                assert not {(r.dataset.name, r.target) for r in runs} & set(left_out)
                frames |= {t for n, t in left_out if specs[n].env == env}
            assert frames == set(experiments.FRAMES)
    if profile != "ci":  # enough seeds for an interval
        assert len({r.seed for r in experiments.grid("marl", profile)}) >= 5
        assert len({r.seed for r in experiments.grid("perception", profile)}) >= 3


def test_the_grids_hold_the_settings_the_tables_need():
    perception = experiments.grid("perception", "book")
    names = {r.dataset.name for r in perception}
    assert {"push_block-fixed", "push_block-rotated", "dungeon_escape",
            "planar_construction"} <= names
    fixed = next(r for r in perception if r.dataset.name == "push_block-fixed")
    assert fixed.dataset.options == {"rotate_arena": False}
    planar = next(r for r in perception if r.env == "planar_construction")
    assert planar.heldout is not None
    assert planar.dataset.options["color_hues"] != planar.heldout.options["color_hues"]
    marl = [r for r in experiments.grid("marl", "book") if r.row is None]
    assert {r.id for r in marl if r.arena == "fixed" and r.env == "push_block"} == {
        f"marl/push_block-fixed/world/seed{k}" for k in range(5)}
    paper = experiments.grid("marl", "paper")
    assert all(r.preset is None for r in paper) and min(r.steps for r in paper) >= 15_000_000
    # the estimate from measured run times: the first grids over the 20 CPU-hours planned, by
    # at most a quarter; the grounded grid and the grounded loop counted apart
    cost = experiments.grid_cost("book")
    assert cost["total_cpu_hours"] - cost["cpu_hours"]["grounded"] \
        - cost["cpu_hours"]["loop_grounded"] - cost["cpu_hours"]["marl_fair"] \
        <= 1.25 * experiments.BOOK_BUDGET_CPU_HOURS
    loop = experiments.grid("loop", "book")
    grounded_loop = [r for r in loop if r.variant == "grounded"]
    # the paper variant's 10 loops; the grounded loops on Push Block only: the rotated arena's
    # first team and the fixed arena's first three
    assert (cost["runs"]["loop"], cost["runs"]["loop_grounded"]) == (14, 4)
    models = {r.perception.id: r.perception for r in grounded_loop}
    # Push Block, arena rotated and fixed: trained once each
    assert len(models) == 2
    limits = {"push_block": 50, "dungeon_escape": 600}  # tiny's limit, the env's own
    samples = sum(d.episodes * d.decisions for m in models.values() for d in (m.dataset, m.report))
    assert samples == 2 * (2000 + 400) * 10
    pb, pc = (next(r for r in perception if r.env == e and r.steps == 3000)
              for e in ("push_block", "planar_construction"))
    measured = importlib.import_module("hevbook.experiments.cost")._COST
    visible_sample_s = measured["visibility_record_sample_s"]
    assert cost["cpu_hours"]["loop_grounded"] == pytest.approx((
        sum(experiments.training_cost(m) + experiments.scoring_cost(m) for m in models.values())
        + sum(r.episodes * limits[r.env] for r in grounded_loop) * measured["loop_decision_s"]
        + samples * visible_sample_s) / 3600)
    grounded = grounded_grid("book")
    assert cost["runs"]["grounded"] == len(grounded)
    sets = {d.name: d for r in grounded for d in (r.dataset, r.report, r.heldout) if d}
    assert cost["cpu_hours"]["grounded"] == pytest.approx((
        sum(experiments.training_cost(r) + experiments.scoring_cost(r) for r in grounded)
        + sum(d.episodes * d.decisions for d in sets.values()) * visible_sample_s) / 3600)
    # a grounded run: 4,000 steps at the measured step cost, and its report set scored
    lead = grounded[0]
    assert experiments.training_cost(lead) == pytest.approx(4000 * 0.78)
    assert experiments.scoring_cost(lead) == pytest.approx(4000 * measured["score_sample_s"])
    assert experiments.scoring_cost(pb) == 0.0  # the first grid scores during training
    # the grounded grids within their 25 CPU-hours by the cost model
    assert cost["cpu_hours"]["grounded"] + cost["cpu_hours"]["loop_grounded"] <= \
        experiments.GROUNDED_BUDGET_CPU_HOURS
    assert cost["cpu_hours"]["marl"] == pytest.approx(
        sum(map(experiments.training_cost, marl)) / 3600)
    assert experiments.training_cost(pc) > experiments.training_cost(pb)  # a larger map
    with pytest.raises(ValueError, match="PerceptionRun or a MarlRun"):
        experiments.training_cost(experiments.grid("loop", "book")[0])


@pytest.mark.parametrize("profile", ["ci", "book", "paper"])
def test_the_fair_table_plays_every_frame_on_one_arena_until_flat_first_row_first(profile):
    from hevbook.experiments.grid import FAIR_SETTINGS

    fair = experiments.fair_marl_grid(profile)
    assert fair == [r for r in experiments.grid("marl", profile) if r.row is not None]
    ids = [r.id for r in fair]
    assert len(ids) == len(set(ids))
    rows = [row.name for row in experiments.FAIR_ROWS[profile]]
    assert [r.row for r in fair] == sorted((r.row for r in fair), key=rows.index)
    first = [r for r in fair if r.row == rows[0]]
    # the first row's three frames, seed by seed, before its ablations
    assert [(r.seed, r.column) for r in first[:6]] == [
        (0, "world"), (0, "ego"), (0, "ego_forward"), (1, "world"), (1, "ego"),
        (1, "ego_forward")]
    for row in experiments.FAIR_ROWS[profile]:
        runs = [r for r in fair if r.row == row.name]
        assert {r.frame for r in runs} == set(experiments.FRAMES)
        plain = [r for r in runs if not r.variant]
        assert len(plain) == 3 * row.seeds
        for r in runs:
            settings = dict(r.settings)
            assert r.cap == row.cap >= r.steps == row.steps
            assert r.settings[:len(FAIR_SETTINGS[profile])] == FAIR_SETTINGS[profile]
            assert settings["lr_final"] > 0  # a floor: the tail after the steps learns
            # a curriculum ends on the row's preset, the one the teams are evaluated on
            assert settings.get("curriculum", (r.preset,))[-1] == r.preset
            o = r.env_options()
            assert o.get("rotate_arena") is (False if row.arena == "fixed" else None)
            if row.env == "dungeon_escape":  # the has-key signal in a channel of its own
                assert o["key_signal"] == "channel"
            if r.variant:
                frame, extra = experiments.ABLATIONS[r.variant]
                assert r.frame == frame and set(dict(extra).items()) <= set(o.items())
        if profile != "ci" and row.arena != "rotated":
            assert row.seeds == 5
        elif profile != "ci":  # a robustness row that can reach a verdict
            assert row.seeds >= experiments.verdicts.MIN_SEEDS
    ablated = {r.variant for r in fair if r.variant}
    for variant in ablated:  # the ablations get the row's first seeds
        assert [r.seed for r in fair if r.variant == variant] == list(
            range(min(experiments.ABLATION_SEEDS, len([r for r in fair if r.row == rows[0]
                                                       and r.column == "world"]))))
    if any(row == experiments.ABLATION_ROW for row in rows):
        assert ablated == set(experiments.ABLATIONS)
    assert not any(r.team.row for r in experiments.grid("loop", profile))
    if profile == "book":
        cost = experiments.grid_cost("book")
        assert cost["runs"]["marl_fair"] == len(fair)
        assert cost["cpu_hours"]["marl_fair"] == pytest.approx(
            sum(map(experiments.training_cost, fair)) / 3600)
        # the fair table's budget holds at the nominal steps; the caps bound it from above
        assert cost["cpu_hours"]["marl_fair"] <= experiments.FAIR_BUDGET_CPU_HOURS
        assert cost["marl_fair_at_cap_cpu_hours"] >= cost["cpu_hours"]["marl_fair"]
    with pytest.raises(ValueError, match="cap 10 is below its 100 steps"):
        dataclasses.replace(fair[0], steps=100, cap=10)


def test_a_fair_run_trains_until_flat_or_its_cap_and_reports_its_speed(tmp_path):
    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    run_id = "marl/push_block-coop-fixed/world-turn/seed0"
    run = experiments.find_run("marl", "ci", run_id)
    stored = experiments.execute("marl", "ci", run_id, work, results)
    assert stored["run"]["row"] == "push_block-coop-fixed" and stored["run"]["cap"] == run.cap
    assert run.steps <= stored["train"]["agent_steps"] <= run.cap + 2048
    conv = stored["train"]["convergence"]
    assert stored["train"]["capped"] is (not conv["converged"])
    assert set(stored["train"]["steps_to_success"]) == {"0.5", "0.8"}
    with open(os.path.join(work, run_id, "convergence.json")) as f:
        assert json.load(f)["tolerance"] == 0.02
    # the first grid's results keep their form: no fair fields where they keep their defaults
    first = experiments.find_run("marl", "ci", "marl/push_block/world/seed0")
    assert set(first.to_dict()) == {f.name for f in dataclasses.fields(first)} - {
        "row", "variant", "options", "cap"} | {"id"}
    table = tables.marl_table(tables.load_results(results, "marl"))
    assert table["rows"] == {} and table["fair"]["runs"] == 1
    cell = table["fair"]["rows"]["push_block-coop-fixed"]["cells"]["world-turn"]
    assert cell["capped"] == ([0] if stored["train"]["capped"] else [])
    assert cell["steps_to_success"]["0.5"]["of"] == 1
    assert "| push_block-coop-fixed | world-turn |" in tables.marl_markdown(table)


@pytest.mark.parametrize("profile", ["ci", "book", "paper"])
def test_every_run_of_every_grid_makes_its_env(profile):
    import hevbook

    for run in experiments.grid("marl", profile):
        env = hevbook.make_env(run.env, frame=run.frame, preset=run.preset, **run.env_options())
        assert env.frame == run.frame
    specs = list(experiments.datasets(profile).values()) + [
        r.perception.dataset for r in experiments.grid("loop", profile)]
    for spec in specs:
        env = hevbook.make_env(spec.env, **spec.record_options())
        # a short-episode recording keeps the env's own limit and records episode_steps of it
        assert env.max_steps == (spec.max_steps if spec.max_steps is not None
                                 else env.OPTIONS["max_steps"].default)
        assert spec.decisions <= env.max_steps


def test_bad_grid_requests_say_what_is_allowed():
    with pytest.raises(ValueError, match=r"unknown experiment 'rl'; allowed: \['perception', "
                                         r"'marl', 'loop'\]"):
        experiments.grid("rl", "book")
    with pytest.raises(ValueError, match=r"unknown grid profile 'huge'; allowed"):
        experiments.grid("marl", "huge")
    with pytest.raises(ValueError, match=r"--only 'marl/chess/\*' matches no run"):
        experiments.grid("marl", "book", only="marl/chess/*")
    with pytest.raises(ValueError, match=r"no run 'marl/x' in the book marl grid"):
        experiments.find_run("marl", "book", "marl/x")
    assert [r.id for r in experiments.grid("marl", "book", only="marl/push_block/ego/*")] == [
        f"marl/push_block/ego/seed{k}" for k in range(5)]


def _perception_result(dataset, target, seed, pooled, agent, prior_agent=0.1):
    row = lambda p, a: {"iou@0.4": p, "iou@0.5": p, "iou@0.4/agent": a,  # noqa: E731
                        "iou@0.4/goal": 1.0}
    return {"id": f"perception/{dataset}/{target}/seed{seed}", "classes": ["agent", "goal"],
            "run": {"dataset": {"name": dataset, "env": "push_block", "options": {}},
                    "target": target, "seed": seed},
            "validation": {"model": row(pooled, agent), "prior": row(0.3, prior_agent),
                           "empty": row(0.0, 0.0)},
            "heldout": None, "train": {"seconds": 60.0}}


def test_perception_verdicts_need_separate_intervals_and_three_seeds():
    results = []
    for seed in range(3):
        results += [_perception_result("a", "world", seed, 0.8 + 0.01 * seed, 0.5 + 0.01 * seed),
                    _perception_result("a", "ego", seed, 0.5 + 0.01 * seed, 0.6 + 0.01 * seed),
                    _perception_result("a", "ego_forward", seed, 0.4, 0.3)]
    table = tables.perception_table(results)
    row = table["rows"]["a"]
    assert row["verdict"] == "reproduced" and table["claim"] == "reproduced"
    assert row["why"] == "the world-centric interval is better than ego, ego_forward, whole"
    assert row["p_world_better"] == {"ego": 1.0, "ego_forward": 1.0}
    # on agents, ego beats world: the moving-class verdict says so; the goal is static
    assert list(row["moving"]) == ["agent"]
    agent = row["moving"]["agent"]
    assert (agent["world_beats_prior"], agent["world_beats_ego"]) == ("reproduced",
                                                                      "not reproduced")
    assert agent["why_ego"] == "ego better than world-centric, whole intervals apart"
    assert table["moving_classes"] == "not reproduced"
    few = tables.perception_table([r for r in results if r["run"]["seed"] < 2])
    assert few["rows"]["a"]["verdict"] == "inconclusive"  # two seeds say nothing
    md = tables.perception_markdown(table)
    assert "| a |" in md and "reproduced" in md


def _marl_result(env, frame, seed, lengths, success, arena="rotated"):
    return {"id": f"marl/{env}/{frame}/seed{seed}", "limit": 50,
            "run": {"env": env, "frame": frame, "seed": seed, "preset": "tiny", "arena": arena,
                    "steps": 1000},
            "summary": {"success_rate": float(np.mean(success)),
                        "length_mean": float(np.mean(lengths)),
                        "delivered": float(np.mean(success))},
            "episodes": {"length": lengths, "success": success},
            "train": {"seconds": 30.0}}


def test_marl_verdicts_read_shorter_episodes_as_better():
    results = []
    for seed in range(3):
        results += [_marl_result("push_block", "world", seed, [20 + seed, 30], [True, True]),
                    _marl_result("push_block", "ego", seed, [40 + seed, 50], [True, False]),
                    _marl_result("push_block", "ego_forward", seed, [45, 50 - seed],
                                 [True, False]),
                    _marl_result("push_block", "world", seed, [25, 25], [True, True], "fixed")]
    table = tables.marl_table(results)
    row = table["rows"]["push_block"]
    assert row["verdict"] == "reproduced" and table["claim"] == "reproduced"
    assert row["why"] == "the world-centric interval is better than ego, ego_forward, whole"
    assert row["cells"]["ego"]["paper_style"]["episodes"] == 3  # successes only
    assert row["cells"]["ego"]["paper_style"]["mean"] == pytest.approx(41.0)
    assert table["rows"]["push_block-fixed"]["verdict"] is None  # a world-only row
    flipped = [dict(r, run=dict(r["run"], frame={"world": "ego", "ego": "world"}.get(
        r["run"]["frame"], r["run"]["frame"]))) for r in results]
    flipped_row = tables.marl_table(flipped)["rows"]["push_block"]
    assert flipped_row["verdict"] == "not reproduced"
    assert flipped_row["why"] == "ego better than world-centric, whole intervals apart"
    two = tables.marl_table([r for r in results if r["run"]["seed"] < 2])["rows"]["push_block"]
    assert two["why"] == "seeds below the 3 needed: world 2, ego 2, ego_forward 2"
    assert "push_block (tiny, rotated)" in tables.marl_markdown(table)
    assert row["cells"]["ego"]["delivered"]["iqm"] == pytest.approx(0.5)


def test_a_marl_run_trains_evaluates_stores_and_is_not_run_twice(tmp_path):
    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    run_id = "marl/push_block/ego/seed1"
    out = experiments.execute("marl", "ci", run_id, work, results)
    path = os.path.join(results, run_id + ".json")
    stored = json.loads(open(path).read())
    assert stored["id"] == run_id and stored["run"]["frame"] == "ego"
    assert stored["run"]["preset"] == "tiny" and stored["commit"] is not None
    assert stored["train"]["agent_steps"] >= stored["run"]["steps"]
    assert len(stored["episodes"]["length"]) == stored["run"]["eval_episodes"]
    assert 0.0 <= stored["summary"]["success_rate"] <= 1.0
    assert 1 <= stored["summary"]["length_mean"] <= stored["limit"]
    assert out["summary"] == stored["summary"]
    mtime = os.path.getmtime(path)
    again = experiments.execute("marl", "ci", run_id, work, results)
    assert again == stored and os.path.getmtime(path) == mtime
    # a stored result of another config is not taken for this run's
    stored["run"]["steps"] += 1
    open(path, "w").write(json.dumps(stored))
    assert experiments.read_result(results, experiments.find_run("marl", "ci", run_id)) is None


def test_a_perception_run_records_trains_and_scores_against_both_baselines(tmp_path):
    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    run_id = "perception/planar_construction/world/seed0"
    out = experiments.execute("perception", "ci", run_id, work, results)
    assert out["classes"] == ["puck", "agent"]
    for who in ("model", "prior", "empty"):
        for key in ("iou@0.4", "iou@0.4/puck", "iou@0.4/agent"):
            assert 0.0 <= out["validation"][who][key] <= 1.0
    assert out["validation"]["empty"]["iou@0.4"] == 0.0
    assert out["heldout"]["dataset"] == "planar_construction-heldout-colours"
    assert out["heldout"]["samples"] > 0
    assert out["train"]["steps"] == 4
    # the datasets are recorded once, then shared
    manifests = [os.path.join(work, "data", name, "manifest.json") for name in
                 ("planar_construction", "planar_construction-heldout-colours")]
    assert all(os.path.isfile(m) for m in manifests)
    heldout = json.loads(open(manifests[1]).read())
    assert heldout["env_options"]["color_hues"] == [300.0, 360.0]
    # seed 0 stores its predictions of a few held-out scenes, and the scenes' camera images
    from hevbook.experiments import examples

    shown = examples.read_examples(results, "planar_construction")
    assert list(shown["frames"]) == ["world"]
    world = shown["frames"]["world"]
    n = examples.EXAMPLE_SAMPLES
    assert shown["images"].shape[:2] == (n, 6) and shown["images"].dtype == np.uint8
    assert world["probabilities"].shape == world["target"].shape == (n, 2, 64, 128)
    assert 0.0 <= world["probabilities"].min() and world["probabilities"].max() <= 1.0
    assert set(np.unique(world["target"])) <= {0.0, 1.0} and world["classes"] == out["classes"]
    assert shown["cameras_per_agent"] == 1
    # the backfill has nothing left to write; a run of another seed writes none
    assert experiments.runner.write_missing_examples("ci", work, results) == []
    with pytest.raises(ValueError, match="at least 3 validation samples"):
        examples.example_indices([1, 2])


def test_the_grounded_grid_answers_its_question_first_and_leaves_the_old_ids_alone():
    book = experiments.grid("perception", "book")
    ids = [r.id for r in book]
    # the first grid's ids and stored results are untouched
    assert ids[:2] == ["perception/push_block-fixed/world/seed0",
                       "perception/push_block-fixed/ego/seed0"]
    assert "perception/planar_construction/ego_forward/seed2" in ids
    stored = os.path.join(os.path.dirname(__file__), "..", "results", "experiments", "book")
    for run_id in ("perception/push_block-fixed/world/seed0",
                   "perception/dungeon_escape/ego/seed1"):
        if os.path.isfile(os.path.join(stored, run_id + ".json")):  # a checkout with results
            assert experiments.read_result(stored, experiments.find_run(
                "perception", "book", run_id)) is not None
    old = experiments.find_run("perception", "book", "perception/push_block-fixed/world/seed0")
    assert set(old.to_dict()) == {"profile", "dataset", "target", "seed", "steps", "batch_size",
                                  "backbone", "heldout", "kind", "id"}
    assert set(old.dataset.to_dict()) == {"name", "env", "options", "episodes", "max_steps",
                                          "seed", "image_size"}
    loop = experiments.grid("loop", "book")[0].to_dict()["perception"]
    assert "grounding" not in loop and "id" not in loop and "episode_steps" not in loop["dataset"]
    # the grounded grid: Push Block fixed, world and ego, then the ablations, then ego_forward
    grounded = grounded_grid("book")
    assert [r.id for r in grounded[:6]] == [
        "perception/push_block-fixed-short/world/grounded/seed0",
        "perception/push_block-fixed-short/ego/grounded/seed0",
        "perception/push_block-fixed-short/world/seed0",
        "perception/push_block-fixed-short/world/true-pose/seed0",
        "perception/push_block-fixed-short/ego_forward/grounded/seed0",
        "perception/push_block-fixed-short/world/grounded/seed1"]
    first = grounded[0]
    assert (first.grounding, first.geometry, first.steps, first.batch_size) == (
        "estimated", ("bearing", "range", "ipm"), 4000, 8)
    assert dict(first.settings) == {"sampler": "shuffle", "flip_east_west": 0.5}
    assert [r.grounding for r in grounded[2:4]] == ["none", "true"]
    assert all(r.settings == first.settings for r in grounded[:5])  # they differ in grounding
    # the lead's recordings of Push Block fixed are these specs, exactly
    spec, report = first.dataset, first.report
    assert (spec.name, spec.env, spec.record_options(), spec.episodes, spec.seed,
            spec.image_size, spec.episode_steps, spec.visibility, spec.occlusion) == (
        "push_block-fixed-short", "push_block", {"rotate_arena": False}, 2000, 10_000,
        (120, 56), 10, True, True)
    assert (report.name, report.episodes, report.seed, report.record_options()) == (
        "push_block-fixed-short-report", 400, 70_000, {"rotate_arena": False})
    # every dataset's episode seeds apart from every report set's
    specs = experiments.datasets("book")
    reports = [d for n, d in specs.items() if n.endswith("-report") or "heldout-colours-short" in n]
    for r in reports:
        for n, d in specs.items():
            if d is not r:
                assert r.seed + r.episodes <= d.seed or d.seed + d.episodes <= r.seed, (r, n)
    # no east-west flip where a mirrored scene is not one the env draws
    dungeon = [r for r in grounded_grid("ci") if r.env == "dungeon_escape"]
    assert {r.dataset.options["rotate_arena"] for r in dungeon} == {False, True}
    assert all("flip_east_west" not in dict(r.settings) for r in dungeon)
    planar = [r for r in grounded if r.env == "planar_construction"]
    assert all(r.heldout.name == "planar_construction-heldout-colours-short" for r in planar)
    assert planar[0].heldout.options["color_hues"] == [300.0, 360.0]
    # every seed for the cells Table 2 turns on, the first seed for the rest: 19 runs
    every = set(experiments.GROUNDED_EVERY_SEED)
    for r in grounded:
        assert r.seed == 0 or (r.dataset.name, r.target) in every, r.id
    for name, target in every:
        assert sorted(r.seed for r in grounded if (r.dataset.name, r.target) == (name, target)
                      and r.grounding == "estimated") == [0, 1, 2]
    # the book grid leaves out Dungeon Escape's rotated row and Planar Construction's
    # ego_forward frame (one seed each)
    assert {r.dataset.name for r in grounded} == {
        "push_block-fixed-short", "push_block-rotated-short", "dungeon_escape-fixed-short",
        "planar_construction-short"}
    assert {(r.dataset.name, r.target) for r in grounded_grid("ci")} - {
        (r.dataset.name, r.target) for r in grounded} == set(experiments.GROUNDED_LEFT_OUT["book"])
    assert len(grounded) == 5 + 2 * 3 + 1 + 5 + 2
    with pytest.raises(ValueError, match="unknown grounding 'gps'"):
        experiments.PerceptionRun("ci", spec, "world", 0, 4, grounding="gps")
    with pytest.raises(ValueError, match="needs episode_steps"):
        experiments.DatasetSpec("x", "push_block", {}, 2, None, 0, (120, 56))


def _grounded_copy(result, target, seed, scale, grounding="estimated"):
    """A copy of a grounded result for another frame and seed, its model's scores scaled."""
    import copy

    r = copy.deepcopy(result)
    r["run"].update(target=target, seed=seed, grounding=grounding)
    for cells in r["report"]["cells"]:
        block = r["report"]["model"][cells]
        for key in [k for k in block if k.startswith("iou@")]:
            block[key] = None if block[key] is None else min(1.0, scale * (1 + 0.01 * seed))
        prior = r["report"]["prior"][cells]
        for key in [k for k in prior if k.startswith("iou@")]:
            prior[key] = 0.1 + 0.01 * seed
    if grounding != "estimated":
        r["report"]["pose"] = None
    return r


def test_a_grounded_run_is_scored_by_one_rule_beside_its_baselines(tmp_path):
    from hevbook.experiments.storage import check_dataset_matches

    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    run_id = "perception/push_block-fixed-short/world/grounded/seed0"
    out = experiments.execute("perception", "ci", run_id, work, results)
    report = out["report"]
    assert report["dataset"] == "push_block-fixed-short-report"
    assert report["cells"] == ["all", "visible"]
    assert report["calibration_episodes"] == report["reported_episodes"] == 2
    for who in ("model", "prior", "empty"):
        for cells in ("all", "visible"):
            block = report[who][cells]
            assert set(block["thresholds"]) == {"agent", "goal", "block"}
            assert all(0.0 < t < 1.0 for t in block["thresholds"].values())
            for key in ("iou@0.4", "iou@cal", "iou@0.4/agent", "iou@cal/agent",
                        "iou@cal/block"):
                assert 0.0 <= block[key] <= 1.0, (who, cells, key)
    assert report["empty"]["all"]["iou@0.4/agent"] == 0.0
    assert report["prior"]["all"]["iou@cal/goal"] == 1.0  # the fixed arena's goal never moves
    assert report["pose"]["metres"] >= 0.0 and 0.0 <= report["pose"]["within_cell"] <= 1.0
    assert report["train_minutes"] > 0.0 and report["heldout"] is None
    assert out["validation"]["samples"] > 0 and out["train"]["steps"] == 4
    manifest = json.load(open(os.path.join(work, "data", "push_block-fixed-short",
                                           "manifest.json")))
    assert manifest["episode_steps"] == 3 and manifest["visibility"]["occlusion"] is True
    assert manifest["env_options"]["rotate_arena"] is False
    # a dataset placed in the work directory must be the spec's
    spec = experiments.find_run("perception", "ci", run_id).dataset
    check_dataset_matches(spec, manifest, "here")
    with pytest.raises(ValueError, match=r"seed: recorded 10000, the grid wants 5"):
        check_dataset_matches(dataclasses.replace(spec, seed=5), manifest, "here")
    # the true-pose ceiling reads the recorded poses, on the same datasets, and has no pose head
    ceiling = experiments.execute("perception", "ci",
                                  "perception/push_block-fixed-short/world/true-pose/seed0",
                                  work, results)
    assert ceiling["report"]["pose"] is None and 0.0 <= ceiling["report"]["model"]["visible"][
        "iou@cal"] <= 1.0
    # Table 2 again from such results: the first table holds none of them
    stored = tables.load_results(results, "perception")
    assert len(stored) == 2
    table = tables.perception_table(stored)
    assert table["rows"] == {} and table["report"]["runs"] == 2
    row = table["report"]["rows"]["push_block-fixed-short"]
    assert set(row["frames"]["world"]) == {"grounded", "true-pose"}
    assert row["frames"]["world"]["grounded"]["pose"]["metres"]["n"] == 1
    md = tables.perception_markdown(table)
    assert "HEV-CVT, true pose" in md and "visible cells, calibrated" in md
    # three seeds a frame: the grounded world frame wins whole, the verdicts say so
    grounded = [r for r in stored if r["run"]["grounding"] == "estimated"][0]
    many = [_grounded_copy(grounded, frame, seed, scale)
            for seed in range(3) for frame, scale in (("world", 0.6), ("ego", 0.3),
                                                      ("ego_forward", 0.2))]
    many.append(_grounded_copy(grounded, "world", 0, 0.2, grounding="none"))
    again = tables.report_table(many)
    verdicts = again["rows"]["push_block-fixed-short"]["verdicts"]
    assert set(verdicts) == {"all@0.4", "all@cal", "visible@0.4", "visible@cal"}
    assert verdicts["visible@cal"]["verdict"] == "reproduced"
    assert verdicts["all@0.4"]["moving"]["block"]["world_beats_prior"] == "reproduced"
    assert list(verdicts["all@0.4"]["moving"]) == ["agent", "block"]  # the goal is static
    assert again["claim"] == again["beats_prior"] == "reproduced"
    assert "HEV-CVT, paper's variant" in tables.report_markdown(again)
    # a row with the world frame alone (the book's rotated row) is weighed against the map prior
    # only: losing to it there, it leaves the frame claim as it was
    alone = [_grounded_copy(grounded, "world", seed, 0.05) for seed in range(3)]
    for r in alone:
        r["run"]["dataset"] = {**r["run"]["dataset"], "name": "push_block-rotated-short"}
    mixed = tables.report_table(many + alone)
    assert again["rows"]["push_block-fixed-short"]["compares_frames"] is True
    assert mixed["rows"]["push_block-rotated-short"]["compares_frames"] is False
    assert (mixed["claim"], mixed["moving_classes"]) == ("reproduced", "reproduced")
    assert mixed["beats_prior"] == "not reproduced"
    assert "push_block-rotated-short, all cells, at 0.4: world frame only" in \
        tables.report_markdown(mixed)
    # a frame the results' profile leaves out of its grid (the book's Planar Construction
    # ego_forward) is not waited for: the verdicts weigh the frames the grid holds, and say so
    held = [_grounded_copy(grounded, frame, seed, scale) for seed in range(3)
            for frame, scale in (("world", 0.6), ("ego", 0.3))]
    for r in held:
        r["run"]["dataset"] = {**r["run"]["dataset"], "name": "planar_construction-short"}
    waiting = tables.report_table(held)["rows"]["planar_construction-short"]  # ci: none left out
    assert waiting["left_out"] == [] and waiting["verdicts"]["all@0.4"]["verdict"] == \
        "inconclusive"
    assert waiting["verdicts"]["all@0.4"]["why"] == "no runs yet: ego_forward"
    for r in held:
        r["profile"] = "book"
    book = tables.report_table(held)
    assert book["rows"]["planar_construction-short"]["left_out"] == ["ego_forward"]
    assert book["rows"]["planar_construction-short"]["verdicts"]["all@0.4"]["verdict"] == \
        "reproduced"
    assert "planar_construction-short, all cells, at 0.4: ego_forward left out of the grid" in \
        tables.report_markdown(book)


def test_scene_dependence_tells_a_model_that_reads_its_scene_from_one_that_does_not():
    from hevbook.experiments.examples import scene_dependence

    rng = np.random.default_rng(0)
    target = (rng.random((3, 2, 8, 8)) < 0.2).astype(float)
    target[:, 1] = 0.0
    target[:, 1, :, -2:] = 1.0  # the same strip in every scene
    reads = scene_dependence({"probabilities": 0.8 * target + 0.1, "target": target,
                              "classes": ["agent", "goal"]})
    assert reads["agent"]["own"] == pytest.approx(1.0)
    assert reads["agent"]["other"] < 0.5
    assert reads["goal"]["own"] == reads["goal"]["other"] == pytest.approx(1.0)
    same = np.broadcast_to(target.mean(0), target.shape)  # one map whatever the scene
    blind = scene_dependence({"probabilities": same, "target": target,
                              "classes": ["agent", "goal"]})
    assert abs(blind["agent"]["own"] - blind["agent"]["other"]) < 0.1
    assert np.isnan(scene_dependence({"probabilities": np.zeros_like(target), "target": target,
                                      "classes": ["agent", "goal"]})["agent"]["own"])
    with pytest.raises(ValueError, match="at least 2 examples, got 1"):
        scene_dependence({"probabilities": target[:1], "target": target[:1],
                          "classes": ["agent", "goal"]})
    with pytest.raises(ValueError, match="must both be"):
        scene_dependence({"probabilities": target[:, :1], "target": target,
                          "classes": ["agent", "goal"]})


def _loop_result(seed, lengths, env="dungeon_escape"):
    return {"id": f"loop/{env}/seed{seed}", "limit": 600, "model": "m",
            "run": {"team": {"env": env, "arena": "random", "preset": "book", "seed": seed}},
            "variants": {v: {"summary": {"success_rate": 0.5, "length_mean": length},
                             **({"map_iou": {"iou@0.4": 0.2}} if v == "predicted" else {})}
                         for v, length in zip(("ground_truth", "predicted", "blind"), lengths)}}


def test_the_loop_reading_says_what_the_map_is_worth_only_when_the_intervals_say_so():
    # predicted slower than both, blind no slower than the ground truth (as if the team ignored
    # the map), over five seeds
    runs = [_loop_result(s, (300 + 5 * s, 450 + 3 * s, 300 + 5 * s + (-4, 3, 0, 2, -1)[s]))
            for s in range(5)]
    row = tables.loop_table(runs)["rows"]["dungeon_escape"]
    assert row["length_cost"]["low"] > 0 and row["predicted_vs_blind"]["low"] > 0
    assert row["blind_cost"]["low"] <= 0 <= row["blind_cost"]["high"]
    reading = row["reading"]
    assert reading[0].startswith("acting on the predicted map costs decisions")
    assert reading[1].startswith("the team is no slower blind")
    assert reading[2].startswith("the predicted map is worse than none")
    markdown = tables.loop_markdown(tables.loop_table(runs))
    assert "acting blind" in markdown and "a wrong map misleads" in markdown
    # a team that uses its map, and a map worth more than none
    runs = [_loop_result(s, (30 + s, 35 + s, 45 + s)) for s in range(5)]
    reading = tables.loop_table(runs)["rows"]["dungeon_escape"]["reading"]
    assert reading[1].startswith("the team uses the map")
    assert reading[2].startswith("the predicted map is worth more than none")
    # two seeds read nothing, however far apart
    reading = tables.loop_table(runs[:2])["rows"]["dungeon_escape"]["reading"]
    assert reading == ["2 team seeds, below the 3 needed for a reading"]


def test_a_closed_loop_run_trains_its_team_and_model_once_and_plays_three_variants(tmp_path):
    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    run = experiments.find_run("loop", "ci", "loop/push_block/seed0")
    assert run.team.frame == "world" and run.perception.target == "world"
    assert run.perception.dataset.options["n_agents"] == 2  # the team's own preset
    out = experiments.execute("loop", "ci", run.id, work, results)
    assert set(out["variants"]) == {"ground_truth", "predicted", "blind"}
    for variant in out["variants"].values():
        assert len(variant["episodes"]["length"]) == run.episodes
    team = json.loads(open(os.path.join(results, run.team.id + ".json")).read())
    assert team["id"] == run.team.id  # the team's own result, stored as a MARL run's
    model = os.path.join(results, "loop-models", run.perception.id + ".json")
    assert os.path.isfile(model)  # kept apart from Table 2
    assert "perception" not in os.listdir(results)
    table = tables.loop_table(tables.load_results(results, "loop"))
    assert table["rows"]["push_block"]["length_cost"]["n"] == 1
    assert not out["team"]["retrained"] and not out["model"]["retrained"]
    assert out["retrain_seconds"] == 0


def test_a_closed_loop_run_trains_again_what_the_work_directory_lost(tmp_path):
    work, results = tmp_path / "work", tmp_path / "results"
    run = experiments.find_run("loop", "ci", "loop/push_block/seed0")
    experiments.execute("loop", "ci", run.id, str(work), str(results))
    # a new machine: the results came along, the work directory (teams, models) did not
    shutil.rmtree(work)
    (results / (run.id + ".json")).unlink()
    stored = {p: p.read_bytes() for p in results.rglob("*.json") if "table" not in p.name}
    out = experiments.execute("loop", "ci", run.id, str(work), str(results))
    assert out["team"]["retrained"] and out["model"]["retrained"]
    assert out["retrain_seconds"] > 0
    assert (work / run.team.id / "checkpoint.pt").is_file()
    for path, data in stored.items():  # the team's and the model's stored results stand
        assert path.read_bytes() == data, path
    # the seeded team trained again plays its stored evaluation episodes again
    team = json.loads((results / (run.team.id + ".json")).read_text())
    assert out["team"]["summary"] == team["summary"]
    # nothing to train again while the work directory holds both
    assert not execute_marl(run.team, str(work), str(results), need_team=True).get("retrained")


def test_the_grounded_loop_acts_on_a_model_of_short_episodes_of_the_teams_own_preset():
    loop = experiments.grid("loop", "book")
    paper = {r.id: r for r in loop if r.variant == "paper"}
    grounded = [r for r in loop if r.variant == "grounded" and r.team.arena != "fixed"]
    fixed = [r for r in loop if r.team.arena == "fixed"]
    # seed by seed, the paper variant's run first (its ids as before)
    assert [r.id for r in loop[:3]] == ["loop/push_block/seed0", "loop/push_block/grounded/seed0",
                                        "loop/push_block/seed1"]
    # the book grid: Push Block only, the rotated arena's first team (GROUNDED_LOOP)
    assert [r.id for r in grounded] == ["loop/push_block/grounded/seed0"]
    first, twin = grounded[0], paper["loop/push_block/seed0"]
    assert first.team == twin.team and first.episodes == twin.episodes  # the same teams
    model, spec, report = first.perception, first.perception.dataset, first.perception.report
    assert (model.grounding, model.geometry, model.target, model.seed, model.steps,
            model.backbone) == ("estimated", GROUNDED_GEOMETRY, "world", 0, 4000, "cnn")
    assert model.settings == grounded_settings("book", "push_block") and model.heldout is None
    assert model.id == "perception/push_block-tiny-short/world/grounded/seed0"
    assert (spec.name, spec.episodes, spec.episode_steps, spec.visibility, spec.occlusion,
            spec.image_size) == ("push_block-tiny-short", 2000, 10, True, True,
                                 twin.perception.dataset.image_size)
    # the team's own preset (2 agents, rotated arena, its decision limit), shaping left out
    assert spec.options == twin.perception.dataset.options and spec.options["n_agents"] == 2
    assert spec.max_steps == 50 and "rotate_arena" not in spec.options
    assert (report.name, report.episodes, report.options, report.episode_steps) == (
        "push_block-tiny-short-report", 400, spec.options, 10)
    # the fixed-arena teams (Table 3's push_block-fixed row) on a model of fixed-arena scenes
    assert [r.id for r in fixed] == [f"loop/push_block-fixed/grounded/seed{k}" for k in range(3)]
    assert all(r.team.arena == "fixed" and r.team.frame == "world" for r in fixed)
    fixed_model = fixed[0].perception
    assert fixed_model.id == "perception/push_block-tiny-fixed-short/world/grounded/seed0"
    assert fixed_model.dataset.options == {**spec.options, "rotate_arena": False}
    assert fixed_model.report.options == fixed_model.dataset.options
    assert (fixed_model.steps, fixed_model.geometry) == (model.steps, model.geometry)
    dungeon = next(r for r in experiments.grid("loop", "paper")  # every env, every seed
                   if r.variant == "grounded" and r.env == "dungeon_escape").perception
    assert "shaping" not in dungeon.dataset.options and dungeon.dataset.max_steps is None
    assert "flip_east_west" not in dict(dungeon.settings)
    # seeds apart from every other dataset's, in every profile
    for profile in ("ci", "book", "paper"):
        runs = experiments.grid("loop", profile)
        new = [d for r in runs if r.variant == "grounded" and r.seed == 0
               for d in (r.perception.dataset, r.perception.report)]
        others = list(experiments.datasets(profile).values()) + [
            r.perception.dataset for r in runs if r.variant == "paper" and r.seed == 0]
        for d in new:
            for o in others + [x for x in new if x is not d]:
                assert d.seed + d.episodes <= o.seed or o.seed + o.episodes <= d.seed, (
                    profile, d.name, o.name)
    # the old runs: the same keys, their stored results (where the checkout has them) match
    assert set(twin.to_dict()) == {"profile", "team", "perception", "episodes", "kind", "id"}
    assert "grounding" not in twin.to_dict()["perception"]
    assert first.to_dict()["perception"]["grounding"] == "estimated"
    stored = os.path.join(os.path.dirname(__file__), "..", "results", "experiments", "book")
    for run in paper.values():
        if os.path.isfile(experiments.storage.result_path(stored, run)):
            assert experiments.read_result(stored, run) is not None, run.id
    # a loop run's model sees images only: no true-pose ceiling, no other frame's maps
    with pytest.raises(ValueError, match="grounding='true'.*allowed: 'none', 'estimated'"):
        experiments.LoopRun("book", first.team, dataclasses.replace(model, grounding="true"))
    with pytest.raises(ValueError, match="acts on a world-centric map.*predicts 'ego'"):
        experiments.LoopRun("book", first.team, dataclasses.replace(model, target="ego"))


def test_a_grounded_closed_loop_run_plays_the_same_team_and_reports_what_its_maps_scored(
        tmp_path):
    from hevbook.experiments import cluster

    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    run = experiments.find_run("loop", "ci", "loop/push_block/grounded/seed0")
    out = experiments.execute("loop", "ci", run.id, work, results)
    assert set(out["variants"]) == {"ground_truth", "predicted", "blind"}
    for variant in out["variants"].values():
        assert len(variant["episodes"]["length"]) == run.episodes
    assert 0.0 <= out["variants"]["predicted"]["map_iou"]["iou@0.4"] <= 1.0
    model = out["model"]
    assert (model["id"], model["grounding"]) == (
        "perception/push_block-tiny-short/world/grounded/seed0", "estimated")
    report = model["report"]  # score_predictor on the preset's report set, and the pose errors
    assert report["dataset"] == "push_block-tiny-short-report"
    assert report["cells"] == ["all", "visible"] and report["reported_samples"] > 0
    for who in ("model", "prior", "empty"):
        assert 0.0 <= report[who]["visible"]["iou@0.4"] <= 1.0
    assert {"metres", "degrees", "within_cell"} <= set(report["pose"])
    stored = json.loads(open(os.path.join(results, "loop-models",
                                          run.perception.id + ".json")).read())
    assert stored["report"] == report and stored["run"]["grounding"] == "estimated"
    for name in cluster.result_files(run):  # what a Ray task sends back: all written
        assert os.path.isfile(os.path.join(results, name)), name
    assert experiments.execute("loop", "ci", run.id, work, results) == out  # stored, not rerun
    # the paper variant's run of the same team: the team is not trained again, and the two
    # are rows of their own in the loop table
    paper = experiments.execute("loop", "ci", "loop/push_block/seed0", work, results)
    assert not paper["team"]["retrained"] and paper["team"]["summary"] == out["team"]["summary"]
    assert "report" not in paper["model"]
    rows = tables.loop_table(tables.load_results(results, "loop"))["rows"]
    assert set(rows) == {"push_block", "push_block-grounded"}
    assert (rows["push_block"]["grounding"], rows["push_block-grounded"]["grounding"]) == (
        "none", "estimated")
    assert rows["push_block-grounded"]["model"]["report"] == report
    assert "push_block-grounded (tiny)" in tables.loop_markdown(tables.loop_table(
        tables.load_results(results, "loop")))


def test_a_team_is_complete_only_with_its_checkpoint_and_all_its_steps_logged(tmp_path):
    assert not _team_complete(str(tmp_path), 100)
    (tmp_path / "log.csv").write_text("update,agent_steps\n1,60\n2,120\n")
    assert not _team_complete(str(tmp_path), 100)  # no checkpoint
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    assert _team_complete(str(tmp_path), 100) and _team_complete(str(tmp_path), 120)
    assert not _team_complete(str(tmp_path), 121)
    (tmp_path / "log.csv").write_text("update,agent_steps\n")
    assert not _team_complete(str(tmp_path), 100)


def test_the_command_lists_runs_estimates_and_refuses_bad_input(tmp_path, capsys):
    assert main(["experiment", "marl", "--profile", "book", "--list", "--results", str(tmp_path),
                 "--only", "marl/push_block/world/*"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == ("hevbook experiment marl --profile book --run "
                        f"marl/push_block/world/seed0 --results {tmp_path}")
    assert len(lines) == 5 and not any("# done" in line for line in lines)
    assert main(["experiment", "perception", "--profile", "book", "--cost"]) == 0
    assert "CPU-hours" in capsys.readouterr().out
    assert main(["experiment", "marl", "--profile", "ci", "--run", "marl/nope"]) == 2
    assert "no run 'marl/nope'" in capsys.readouterr().err
    assert main(["experiment", "marl", "--profile", "ci", "--jobs", "0", "--results",
                 str(tmp_path)]) == 2
    assert "jobs must be a positive integer, got 0" in capsys.readouterr().err
    assert main(["experiment", "marl", "--summary", "--results", str(tmp_path)]) == 0
    assert (tmp_path / "table3.md").is_file()
    assert main(["experiment", "marl", "--examples", "--results", str(tmp_path)]) == 2
    assert "--examples is for the perception grid, not 'marl'" in capsys.readouterr().err
    assert main(["experiment", "perception", "--profile", "ci", "--examples", "--work",
                 str(tmp_path / "work"), "--results", str(tmp_path)]) == 0
    assert "wrote 0 example files" in capsys.readouterr().out


# -- the grid on Ray: the parts that need no cluster (tests/test_cluster.py runs one) ----------


def _store_finished(results, run):
    """A result file that read_result takes for ``run``'s."""
    from hevbook.experiments.storage import plain_json, result_path

    path = result_path(results, run)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump({"id": run.id, "run": plain_json(run.to_dict())}, f)


def test_ray_submits_the_unfinished_runs_with_a_cpu_a_thread_or_a_gpu_in_paper(tmp_path):
    from hevbook.experiments import cluster
    from hevbook.experiments.runner import unfinished_runs

    results = str(tmp_path)
    runs = experiments.grid("marl", "ci", "marl/push_block/*")
    _store_finished(results, runs[1])
    pending, done = unfinished_runs("marl", "ci", results, "marl/push_block/*")
    assert [r.id for r in pending] == [r.id for r in runs if r is not runs[1]]  # grid order
    assert done == [runs[1].id]
    assert cluster.task_resources(runs[0]) == {"num_cpus": 1, "num_gpus": 0}
    assert cluster.task_resources(runs[0], threads=4) == {"num_cpus": 4, "num_gpus": 0}
    for kind, gpus in (("perception", 1), ("loop", 1), ("marl", 0)):
        assert cluster.task_resources(experiments.grid(kind, "paper")[0])["num_gpus"] == gpus
        assert cluster.task_resources(experiments.grid(kind, "book")[0])["num_gpus"] == 0
    with pytest.raises(ValueError, match="threads must be a positive integer, got 0"):
        cluster.task_resources(runs[0], threads=0)
    # what a closed-loop run reads before it decides what to write: its own result, and its
    # team's and its model's (under loop-models/, with the seed-0 model's examples)
    loop = experiments.grid("loop", "ci")[0]
    assert cluster.result_files(loop) == [
        loop.id + ".json", loop.team.id + ".json",
        os.path.join("loop-models", loop.perception.id + ".json"),
        os.path.join("loop-models", loop.perception.id + "-examples.npz")]


def test_ray_results_are_written_here_unless_another_run_wrote_them_first(tmp_path):
    from hevbook.experiments.cluster import store_files

    results = tmp_path / "results"
    (results / "old").mkdir(parents=True)
    (results / "old" / "stale.json").write_bytes(b"stale")
    (results / "theirs.json").write_bytes(b"written by another run meanwhile")
    before = {"old/stale.json": b"stale"}  # what the task was given; theirs.json was missing
    files = {"marl/a/seed0.json": b"new", "old/stale.json": b"fresh", "theirs.json": b"mine"}
    assert store_files(str(results), files, before) == ["marl/a/seed0.json", "old/stale.json"]
    assert (results / "marl" / "a" / "seed0.json").read_bytes() == b"new"
    assert (results / "old" / "stale.json").read_bytes() == b"fresh"
    assert (results / "theirs.json").read_bytes() == b"written by another run meanwhile"
    assert not [p for p in results.rglob("*") if p.name.startswith(".")]  # no temporary left
    for bad in ("../outside.json", "/etc/x.json", "."):
        with pytest.raises(ValueError, match="relative path inside the results directory"):
            store_files(str(results), {bad: b"x"}, {})
    assert not (tmp_path / "outside.json").exists()


def test_a_ray_task_runs_into_its_own_results_and_sends_back_what_it_wrote(tmp_path):
    from hevbook.experiments.cluster import read_files, result_files, run_task, store_files

    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    run = experiments.find_run("marl", "ci", "marl/dungeon_escape/world/seed0")
    out = run_task("marl", "ci", run.id, work, {}, attempt=1)
    assert out["found"] == {"agent_steps": 0} and out["attempt"] == 1
    assert list(out["files"]) == [run.id + ".json"]
    assert experiments.read_result(results, run) is None  # nothing written here by the task
    assert not os.path.exists(os.path.join(work, "ray-results", run.id))  # nor left behind
    assert store_files(results, out["files"], {}) == [run.id + ".json"]
    stored = experiments.read_result(results, run)
    assert stored["command"] == f"hevbook experiment marl --profile ci --run {run.id} --work {work}"
    assert stored["train"]["agent_steps"] >= run.steps
    with open(os.path.join(work, "logs", run.id.replace("/", "_") + ".log")) as f:
        header = json.loads(f.readline()[len("# ray "):])
    assert header["pid"] == os.getpid() and header["found"] == {"agent_steps": 0}
    # given its stored result, a second attempt finds the team trained and writes nothing
    again = run_task("marl", "ci", run.id, work, read_files(results, result_files(run)),
                     attempt=2)
    assert again["found"] == {"agent_steps": stored["train"]["agent_steps"]}
    assert again["files"] == {}


def test_the_ray_option_says_what_it_does_not_go_with(tmp_path, capsys, monkeypatch):
    base = ["experiment", "marl", "--profile", "ci", "--results", str(tmp_path)]
    for extra, named in ((["--jobs", "2"], "--jobs"), (["--list"], "--list"),
                         (["--summary"], "--summary"), (["--run", "marl/x"], "--run"),
                         (["--cost"], "--cost")):
        assert main(base + ["--ray", "127.0.0.2:6379"] + extra) == 2
        err = capsys.readouterr().err
        assert f"--ray does not go with {named}: it runs every unfinished run" in err
    assert main(base + ["--ray", "--jobs", "1", "--list"]) == 2
    assert "--ray does not go with --jobs or --list" in capsys.readouterr().err
    assert main(base + ["--retries", "1"]) == 2
    assert "--retries 1 is for --ray" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # as where the extra is not installed
    assert main(base + ["--ray"]) == 2
    assert "--ray needs Ray, an optional extra of hevbook: pip install 'hevbook[cluster]'" in \
        capsys.readouterr().err
    # the local pool and --list are as they were
    assert main(base + ["--list", "--only", "marl/push_block/world/seed0"]) == 0
    assert capsys.readouterr().out.startswith(
        "hevbook experiment marl --profile ci --run marl/push_block/world/seed0 --results")
