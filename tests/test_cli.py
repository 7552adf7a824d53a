"""The hevbook command: envs, bench envs, baselines, and clear errors for bad input."""

import json

import pytest

import hevbook
from hevbook.cli import main


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and hevbook.__version__ in capsys.readouterr().out
    assert main([]) == 0 and "envs" in capsys.readouterr().out


def test_envs_lists_every_env_frame_and_option(capsys):
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for name in hevbook.ENV_NAMES:
        assert name in out
    assert "MultiDiscrete([3 3])" in out and "Discrete(7)" in out and "max_steps=" in out


def test_bench_envs_writes_rates_beside_the_peer(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert main(["bench", "envs", "--steps", "30", "--repeats", "1", "--env", "push_block",
                 "--frame", "world", "--json", str(path)]) == 0
    result = json.loads(path.read_text())
    (row,) = result["rows"]
    assert row["env"] == "push_block" and row["frame"] == "world" and row["steps_per_s"] > 0
    assert result["machine"]["cores"] >= 1 and "date" in result["machine"]
    if result["peer"] is not None:
        assert row["ratio"] == pytest.approx(row["steps_per_s"] / result["peer"]["steps_per_s"])
    assert "push_block" in capsys.readouterr().out


def test_baselines_prints_random_and_heuristic(capsys):
    assert main(["baselines", "--episodes", "1", "--env", "dungeon_escape", "--frame",
                 "world"]) == 0
    out = capsys.readouterr().out
    assert "random" in out and "heuristic" in out


def test_bad_input_exits_2_with_the_value(capsys):
    assert main(["bench", "renderer"]) == 2
    from hevbook.bench import BENCHMARKS  # every registered benchmark is offered
    assert (f"unknown benchmark 'renderer'; allowed: {list(BENCHMARKS)}"
            in capsys.readouterr().err)
    assert main(["bench", "envs", "--steps", "0"]) == 2
    assert "--steps must be positive, got 0" in capsys.readouterr().err
    assert main(["baselines", "--episodes", "0"]) == 2
    with pytest.raises(SystemExit) as stop:
        main(["bench", "envs", "--env", "pushblock"])
    assert stop.value.code == 2 and "invalid choice: 'pushblock'" in capsys.readouterr().err


def test_train_resume_and_evaluate(tmp_path, capsys):
    out = str(tmp_path / "run")
    args = ["train", "--env", "push_block", "--preset", "tiny", "--steps", "60", "--out", out,
            "--set", "n_envs=2", "--set", "horizon=8", "--set", "hidden=32", "--set", "embed=16",
            "--no-progress"]
    assert main(args) == 0
    assert "hevbook train: poca config" in capsys.readouterr().out
    assert main(args) == 2  # not empty, no --resume
    assert "not empty" in capsys.readouterr().err
    assert main(args[:6] + ["120"] + args[7:] + ["--resume"]) == 0
    with open(f"{out}/commands.json") as f:
        commands = json.load(f)
    assert len(commands) == 2 and "--resume" in commands[1]["command"]
    path = tmp_path / "eval.json"
    assert main(["evaluate", out, "--episodes", "2", "--json", str(path)]) == 0
    result = json.loads(path.read_text())
    assert set(result["baselines"]) == {"random", "constant", "heuristic"}
    assert result["runs"][out]["summary"]["episodes"] == 2
    assert result["preset"] == "tiny" and result["limit"] == 50
    assert main(["train", "--env", "push_block", "--steps", "10", "--out", str(tmp_path / "x"),
                 "--set", "horizon=0"]) == 2
    assert "horizon must be a positive integer" in capsys.readouterr().err
    assert main(["train", "--env", "push_block", "--steps", "10", "--out", str(tmp_path / "y"),
                 "--set", "horizn=3"]) == 2
    assert "unknown MA-POCA settings ['horizn']" in capsys.readouterr().err


def test_collect_and_train_perception_take_the_grounding_flags(tmp_path, capsys,
                                                               one_torch_thread):
    data = str(tmp_path / "d")
    assert main(["collect", "--env", "push_block", "--episodes", "2", "--out", data,
                 "--occlusion", "--no-progress"]) == 2
    assert "visibility" in capsys.readouterr().err  # record_dataset's own refusal
    assert main(["collect", "--env", "push_block", "--episodes", "2", "--out", data,
                 "--visibility-range", "6", "--no-progress"]) == 2
    assert "visibility_range or visibility_occlusion" in capsys.readouterr().err
    assert main(["collect", "--env", "push_block", "--episodes", "2", "--out", data,
                 "--episode-steps", "3", "--visibility", "--visibility-range", "6",
                 "--occlusion", "--no-progress"]) == 0
    assert "6 samples, 2 episodes" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert manifest["samples"] == 6
    assert main(["collect", "--env", "push_block", "--episodes", "1", "--out",
                 str(tmp_path / "big"), "--episode-steps", "1", "--image-size", "64x32",
                 "--no-progress"]) == 0
    big = json.loads((tmp_path / "big" / "manifest.json").read_text())
    assert list(big["image_size"]) == [64, 32]
    assert main(["collect", "--env", "push_block", "--episodes", "1", "--out",
                 str(tmp_path / "bad"), "--image-size", "64by32", "--no-progress"]) == 2
    assert "'64by32'" in capsys.readouterr().err
    out = tmp_path / "run"
    assert main(["train-perception", "--data", data, "--out", str(out), "--steps", "2",
                 "--batch-size", "2", "--width", "8", "--dim", "32", "--val-fraction", "0.5",
                 "--grounding", "estimated", "--geometry", "bearing,cvt", "--no-agent-splat",
                 "--pose-weight", "0.5", "--loss-cells", "visible", "--sampler", "shuffle",
                 "--flip-east-west", "0.25", "--ray-centres", "cell", "--no-progress"]) == 0
    saved = json.loads((out / "config.json").read_text())["train"]
    assert (saved["loss_cells"], saved["sampler"], saved["flip_east_west"],
            saved["pose_weight"]) == ("visible", "shuffle", 0.25, 0.5)
    model = saved["model"]
    assert (model["grounding"], model["geometry"], model["agent_splat"],
            model["ray_centres"]) == ("estimated", ["bearing", "cvt"], False, "cell")
    assert "pose/metres" in json.loads((out / "metrics.json").read_text())["validation"]
    assert main(["train-perception", "--data", data, "--out", str(tmp_path / "bad"),
                 "--grounding", "estimated", "--geometry", "bearing,slope"]) == 2
    assert "'slope'" in capsys.readouterr().err
