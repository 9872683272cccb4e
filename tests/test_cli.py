"""The command line end to end: the quick-start job, the benchmark, and bad arguments."""

import json

from bioimp import cli


def test_demo_runs_stage_1_and_the_closed_loop(capsys):
    assert cli.main(["demo", "--duration", "1.0", "--backend", "mujoco"]) == 0
    out = capsys.readouterr().out
    assert "overall RMSE" in out
    assert "closed loop, pouring gains" in out and "diverged False" in out


def test_bench_writes_json(tmp_path, capsys):
    path = tmp_path / "bench.json"
    argv = [
        "bench",
        "--batch",
        "3",
        "--steps",
        "50",
        "--backends",
        "mujoco,naive,physics",
        "--json",
        str(path),
    ]
    assert cli.main(argv) == 0
    result = json.loads(path.read_text())
    rows = {r["backend"]: r for r in result["results"]}
    assert set(rows) == {"mujoco", "naive", "physics"}
    assert rows["mujoco"]["batch"] == 3 and rows["mujoco"]["steps_per_s"] > 0
    assert result["environment"]["versions"]["mujoco"] == "4.0.1"
    assert "steps/s" in capsys.readouterr().out
    assert not list(tmp_path.glob("*.tmp"))


def test_bad_arguments_exit_2_with_a_message(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert cli.main(["bench", "--backends", "gpu", "--json", str(path)]) == 2
    assert "--backends: unknown ['gpu']" in capsys.readouterr().err
    assert not path.exists()
    assert cli.main(["demo", "--robot", "no_such_robot"]) == 2
    assert "neither a built-in robot" in capsys.readouterr().err
