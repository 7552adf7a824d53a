"""The experiment grids, their runner and their tables."""

import json
import os
import shutil
import sys

import numpy as np
import pytest

from hevbook import experiments
from hevbook.cli import main
from hevbook.experiments import tables
from hevbook.experiments.grid import ENV_ORDER, LOOP_ENVS
from hevbook.experiments.runner import _team_complete, execute_marl


@pytest.mark.parametrize("profile", ["ci", "book", "paper"])
def test_grids_list_every_cell_once_push_block_first_seed_by_seed(profile):
    loop = experiments.grid("loop", profile)
    assert {r.team.id for r in loop} <= {r.id for r in experiments.grid("marl", profile)}
    # one model per env of the loop
    assert len({r.perception.id for r in loop}) == len(LOOP_ENVS[profile])
    assert all("shaping" not in r.perception.dataset.options for r in loop)
    for kind in ("perception", "marl"):
        runs = experiments.grid(kind, profile)
        ids = [r.id for r in runs]
        assert len(ids) == len(set(ids))
        envs = [r.env for r in runs]
        assert envs == sorted(envs, key=ENV_ORDER.index)  # Push Block, Dungeon Escape, Planar
        for env in ENV_ORDER:
            seeds = [r.seed for r in runs if r.env == env]
            assert seeds == sorted(seeds)  # seed 0 of every cell before seed 1
            frames = {r.target if kind == "perception" else r.frame for r in runs if r.env == env}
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
    marl = experiments.grid("marl", "book")
    assert {r.id for r in marl if r.arena == "fixed" and r.env == "push_block"} == {
        f"marl/push_block-fixed/world/seed{k}" for k in range(5)}
    paper = experiments.grid("marl", "paper")
    assert all(r.preset is None for r in paper) and min(r.steps for r in paper) >= 15_000_000
    # the estimate from measured run times: over the 20 CPU-hours planned, by at most a quarter
    cost = experiments.grid_cost("book")
    assert cost["total_cpu_hours"] <= 1.25 * experiments.BOOK_BUDGET_CPU_HOURS
    assert cost["cpu_hours"]["marl"] == pytest.approx(
        sum(map(experiments.training_cost, marl)) / 3600)
    pb, pc = (next(r for r in perception if r.env == e and r.steps == 3000)
              for e in ("push_block", "planar_construction"))
    assert experiments.training_cost(pc) > experiments.training_cost(pb)  # a larger map
    with pytest.raises(ValueError, match="PerceptionRun or a MarlRun"):
        experiments.training_cost(experiments.grid("loop", "book")[0])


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
        assert env.max_steps == spec.max_steps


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
    from hevbook.experiments.runner import _plain, result_path

    path = result_path(results, run)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump({"id": run.id, "run": _plain(run.to_dict())}, f)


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
