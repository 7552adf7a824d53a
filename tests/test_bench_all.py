"""``hevbook bench all``: every registered benchmark in one JSON file, with the machine it ran
on, the date, the command and the commit."""

import json
import os

import pytest

import hevbook
from hevbook import bench
from hevbook.cli import main


def test_bench_all_writes_every_benchmark_with_the_machine(tmp_path, capsys):
    path = tmp_path / "all.json"
    argv = ["bench", "all", "--steps", "3", "--repeats", "1", "--env", "push_block",
            "--frame", "world", "--json", str(path)]
    assert main(argv) == 0
    result = json.loads(path.read_text())
    assert result["benchmark"] == "all" and result["format"] == 1
    assert result["command"] == "hevbook " + " ".join(argv)
    assert "commit" in result and result["date"] == result["machine"]["date"]
    machine = result["machine"]
    for key in ("cpu", "cores", "torch_threads", "python", "numpy", "pymunk", "torch",
                "hevbook", "date"):
        assert key in machine, key
    assert machine["hevbook"] == hevbook.__version__ and machine["torch_threads"] >= 1
    # every registered benchmark ran (or says why not), each in the layout of its own verb
    assert set(result["benchmarks"]) | set(result["skipped"]) == set(bench.BENCHMARKS)
    assert {"envs", "render"} <= set(bench.BENCHMARKS)
    envs, render = result["benchmarks"]["envs"], result["benchmarks"]["render"]
    assert envs["benchmark"] == "envs" and envs["steps"] == 3 and envs["seconds"] > 0
    (row,) = envs["rows"]
    assert (row["env"], row["frame"]) == ("push_block", "world") and row["steps_per_s"] > 0
    if envs["peer"] is not None:
        assert row["ratio"] == pytest.approx(row["steps_per_s"] / envs["peer"]["steps_per_s"])
    assert render["benchmark"] == "render" and render["frames"] == 3
    (row,) = render["rows"]
    assert row["env"] == "push_block" and row["rig_6_cameras_ms"] > 0
    out = capsys.readouterr().out
    assert "== bench envs" in out and "== bench render" in out and str(path) in out


def test_bench_all_default_path_and_bad_input(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(bench, "BENCHMARKS", {"envs": bench.BENCHMARKS["envs"]})
    assert main(["bench", "all", "--steps", "2", "--repeats", "1", "--env", "dungeon_escape",
                 "--frame", "ego"]) == 0
    (path,) = (tmp_path / "results" / "bench").glob("all-*.json")
    assert list(json.loads(path.read_text())["benchmarks"]) == ["envs"]
    capsys.readouterr()
    assert main(["bench", "all", "--steps", "0"]) == 2
    assert "--steps must be positive, got 0" in capsys.readouterr().err
    assert main(["bench", "everything"]) == 2
    assert "allowed: ['envs'], or all" in capsys.readouterr().err


def test_registry_refuses_a_taken_name():
    with pytest.raises(ValueError, match="is taken"):
        bench.register(bench.Benchmark("envs", lambda *a: {}, "again"))
    with pytest.raises(ValueError, match="is taken"):
        bench.register(bench.Benchmark("all", lambda *a: {}, "reserved"))


def test_spare_threads_stay_between_one_and_the_most_asked():
    from hevbook.provenance import idle_cpus, spare_threads

    idle = idle_cpus(0.05)
    assert 0.0 <= idle <= os.cpu_count()
    assert 1 <= spare_threads(most=2, window_s=0.05) <= 2
    assert spare_threads(most=1, window_s=0.05) == 1
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="most must be a positive integer"):
            spare_threads(most=bad)
    with pytest.raises(ValueError, match="window_s must be a positive"):
        idle_cpus(0)
