"""The command line end to end: the quick-start job, the benchmark, and bad arguments."""

import ast
import json
import os
import pathlib

import pytest

from bioimp import bench, cli, sim
from bioimp.errors import BioimpError

from .conftest import fresh_python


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
    assert cli.main(["bench", "--backends", "mujoco,mujoco"]) == 2
    assert "--backends: mujoco given more than once" in capsys.readouterr().err
    assert not path.exists()
    assert cli.main(["demo", "--robot", "no_such_robot"]) == 2
    assert "neither a built-in robot" in capsys.readouterr().err


def test_reproduce_a_task_file_from_the_command_line(tmp_path, capsys):
    task = tmp_path / "hold.toml"
    task.write_text(
        "duration = 0.25\n[reference]\nposture = [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]\n"
        '[payload]\nmass = 1.0\n[gains]\nbase = "sawing"\n'
    )
    out = tmp_path / "out"
    assert (
        cli.main(["reproduce", str(task), "--out", str(out), "--backend", "mujoco"])
        == 0
    )
    text = capsys.readouterr().out
    assert "closed loop on mujoco" in text and "wrote" in text
    assert sorted(p.name for p in out.iterdir()) == [
        "figure.png",
        "metrics.json",
        "profile.csv",
    ]
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["task"]["payload"]["mass"] == 1.0 and meta["task"]["n_steps"] == 500
    # an earlier reproduction is replaced only when asked, and a directory holding anything
    # else is refused, each before the closed loop runs
    argv = ["reproduce", str(task), "--out", str(out), "--backend", "mujoco"]
    before = (out / "metrics.json").read_bytes()
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "holds an earlier reproduction" in err and "--overwrite" in err
    assert (out / "metrics.json").read_bytes() == before
    assert cli.main(argv + ["--overwrite"]) == 0
    assert "closed loop on mujoco" in capsys.readouterr().out
    (out / "notes.txt").write_text("mine")
    assert cli.main(argv + ["--overwrite"]) == 2
    captured = capsys.readouterr()
    assert "holds notes.txt, which a reproduction does not write" in captured.err
    assert "closed loop" not in captured.out + captured.err


def test_reproduce_unknown_task_fails_cleanly(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["reproduce", "juggling", "--out", str(out)]) == 2
    assert (
        "error: task: 'juggling' is neither a built-in task" in capsys.readouterr().err
    )
    assert not out.exists()


def test_tasks_lists_the_paper_experiments(capsys):
    assert cli.main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("pouring", "handover", "sawing"))


def test_bench_suite_writes_rows_json_and_markdown(tmp_path, capsys):
    path, md = tmp_path / "suite.json", tmp_path / "suite.md"
    argv = [
        "bench",
        "--suite",
        "--parts",
        "cpu,forward",  # run in the registry's order, whatever order they are given
        "--batches",
        "4",
        "--steps",
        "20",
        "--batch",
        "4",
        "--json",
        str(path),
        "--markdown",
        str(md),
    ]
    assert cli.main(argv) == 0
    rows = json.loads(path.read_text())["results"]
    assert [(r["backend"], r["mode"]) for r in rows] == [
        ("mjx", "forward"),
        ("mujoco", "forward"),
        ("rollout", "forward"),
        ("naive", "forward"),
        ("physics", "forward"),
    ]
    assert 0 < rows[1]["of_rollout"] and len(rows[1]["runs_s"]) == len(
        rows[2]["runs_s"]
    )
    assert rows[0]["bytes_per_config_step"] > 0 and rows[0]["memory"]["temp_bytes"] > 0
    assert all(r["steps_per_s"] > 0 and r["options"] == {} for r in rows)
    assert all("mjx_indexing" not in r for r in rows)
    if "XLA_FLAGS" in os.environ:  # XLA's settings, recorded per row
        assert all("XLA_FLAGS" in r["env"] for r in rows)
    assert "| mjx | forward | 4 | 20 |" in md.read_text()
    assert len((tmp_path / "suite.json.partial.jsonl").read_text().splitlines()) == 5
    out = capsys.readouterr().out
    assert "mjx      forward" in out and "of rollout" in out


def test_every_suite_part_is_registered_once_with_its_rows():
    """`bench.PARTS` holds exactly the parts the command line offers, each a function of the
    plan; a name outside them cannot be registered."""
    from bioimp.bench import runner

    assert sorted(bench.PARTS) == sorted(bench.SUITE_PARTS)
    assert list(bench.PARTS)[0] == "parity" and list(bench.PARTS)[-1] == "cpu"
    with pytest.raises(ValueError, match="'fast' is not a part"):
        runner._part("fast")
    with pytest.raises(ValueError, match="registered twice"):
        runner._part("forward")


def test_a_row_writes_its_common_fields_then_its_own():
    """`bench.Row.as_dict`: a timed row's rate from its run time, the fields it did not measure
    left out, its own fields after the common ones and never in their place."""
    timed = bench.Row.timed(
        "mjx", "forward", 4, 20, 0.5, 1.5, {"unroll": 2}, runs_s=[0.5]
    )
    assert list(timed.as_dict()) == [
        "backend",
        "mode",
        "batch",
        "steps",
        "options",
        "compile_s",
        "run_s",
        "steps_per_s",
        "runs_s",
    ]
    assert timed.as_dict()["steps_per_s"] == 4 * 20 / 0.5
    assert timed.with_extra(env={"XLA_FLAGS": "x"}).as_dict()["env"] == {
        "XLA_FLAGS": "x"
    }
    verdict = bench.Row("mjx", "parity", 2, 20, extra={"max_rel_error": 1e-6})
    assert list(verdict.as_dict()) == [
        "backend",
        "mode",
        "batch",
        "steps",
        "options",
        "max_rel_error",
    ]
    with pytest.raises(ValueError, match=r"\['run_s'\] are common fields"):
        bench.Row("mjx", "parity", 2, 20, extra={"run_s": 1.0}).as_dict()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--variants", "not json"], "--variants: not JSON"),
        (["--variants", '{"unroll": 2}'], "--variants: must be a list"),
        (["--variants", '[{"indexing": "gathers"}]'], "unknown simulate option"),
        (
            ["--variants", '[{"static_indexing": "scatter"}]'],
            "--variants: static_indexing: 'scatter' is not one of",
        ),
        (["--parts", "forward,fast"], "--parts: unknown ['fast']"),
        (["--parts", ","], "--parts: unknown (none given)"),
        (["--parts", "forward,forward"], "--parts: forward given more than once"),
        (["--parts", "fit", "--steps", "20000"], "steps: the fit rows run the pouring"),
        (["--batches", "4,x"], "--batches: invalid literal"),
        (["--parts", "profile", "--profile-steps", "0"], "--profile-steps: must be"),
    ],
)
def test_bench_suite_refuses_bad_flags_before_running(flags, message, capsys):
    assert cli.main(["bench", "--suite", *flags]) == 2
    assert message in capsys.readouterr().err


def test_suite_variants_are_simulate_options_recorded_in_the_rows():
    """An A/B such as MJX's gathers is a `--variants` option, and each row says which ran."""
    variants = bench.check_variants(
        [{"static_indexing": "gathers"}, {"checkpoint_every": [4, 2]}], 20
    )
    assert variants == ({"static_indexing": "gathers"}, {"checkpoint_every": (4, 2)})
    result = bench.suite(
        steps=20, variants=variants, variant_batch=4, parts=("forward-variants",)
    )
    # checkpoint blocks change reverse mode only: no forward row of their own
    (row,) = result["results"]
    assert row["mode"] == "forward" and row["batch"] == 4
    assert row["options"] == {"static_indexing": "gathers"}
    assert "static_indexing=gathers" in bench.row_line(row)
    with pytest.raises(BioimpError, match="parts: unknown"):
        bench.suite(parts=("fast",))


def test_bench_parity_row_compares_mjx_with_the_c_oracle():
    """The suite's parity part: MJX against the C backend on this device, per metric."""
    model, params, _ = bench.workload(1)
    row = bench.parity_row(model, params, 2, 2000).as_dict()  # 1 s, as the oracle tests
    assert row["within_tolerance"] and 0 < row["max_rel_error"] < bench.PARITY_RTOL
    assert set(row["rel_error"]) >= {"rmse", "effort"}
    assert row["device"] == sim.device_name()
    assert "within" in bench.row_line(row)


def test_parity_errors_flag_divergence_on_one_side():
    """A NaN on one backend only, or a diverged workload, can never read as parity."""
    import numpy as np

    ref = {"rmse": np.array([1.0, 2.0]), "diverged": np.array([False, False])}
    close = {"rmse": np.array([1.0, 2.002]), "diverged": ref["diverged"]}
    assert abs(bench.relative_errors(close, ref)["rmse"] - 0.001) < 1e-12
    nan = {"rmse": np.array([1.0, np.nan]), "diverged": np.array([False, True])}
    assert bench.relative_errors(nan, ref)["rmse"] == float("inf")
    both = bench.relative_errors(nan, nan)
    assert both["rmse"] == 0.0 and both["workload"] == float("inf")


PRIVATE_ALLOWED: set[str] = (
    set()
)  # the bench package is a client of the public API only


def _bioimp_names(tree: ast.Module):
    """Every bioimp module or name an import statement reaches, dotted."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("bioimp"))
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
            "bioimp"
        ):
            yield from (f"{node.module}.{a.name}" for a in node.names)


def test_bench_package_uses_only_public_bioimp():
    """No `bioimp.sim._...`, `bioimp._...` (but the allowed list) and nothing of `bioimp.sim`
    outside its `__all__`, imported or reached as ``sim.<attribute>``."""
    folder = pathlib.Path(bench.__file__).parent
    modules = sorted(folder.glob("*.py"))
    assert {p.stem for p in modules} >= {
        "__init__",
        "_workload",
        "sizes",
        "row",
        "timing",
        "runner",
        "throughput",
        "host",
        "parity",
        "compile_cache",
        "profiles",
        "fitting",
        "profiling",
        "report",
    }
    bad = []
    for path in modules:
        tree = ast.parse(path.read_text())
        for name in _bioimp_names(tree):
            parts = name.split(".")
            if name.startswith("bioimp.bench."):
                continue  # the package's own modules
            private = any(p.startswith("_") for p in parts)
            if name.startswith("bioimp.sim."):
                private |= parts[2] not in sim.__all__
            if private and name not in PRIVATE_ALLOWED:
                bad.append(f"{path.name}: import {name}")
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id == "sim"
                and node.attr not in sim.__all__
            ):
                bad.append(f"{path.name}:{node.lineno}: sim.{node.attr}")
    assert not bad, bad


@pytest.mark.parametrize("argv", [["--help"], ["tasks"], ["sweep", "--help"]])
def test_commands_that_compute_nothing_do_not_load_the_simulator(argv):
    """Listing and help import neither JAX nor MuJoCo (a fresh interpreter); the time they
    take is measured by scripts/startup_time.py, not here."""

    code = (
        "import sys\n"
        "from bioimp import cli\n"
        "try:\n"
        f"    cli.main({argv!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        "heavy = sorted(m for m in ('jax', 'mujoco', 'scipy') if m in sys.modules)\n"
        "print('loaded:', heavy)\n"
    )
    out = fresh_python(code)
    assert out.strip().endswith("loaded: []"), out


def test_every_public_subpackage_is_reached_from_the_package():
    """``import bioimp`` then ``bioimp.tasks.get(...)`` (as the docstrings write it), for each
    public module, in a fresh interpreter; none of them is loaded before it is reached."""

    import bioimp

    code = (
        "import sys, bioimp\n"
        "early = [m for m in bioimp._SUBMODULES if 'bioimp.' + m in sys.modules]\n"
        "print('early:', early)\n"
        "for name in bioimp._SUBMODULES:\n"
        "    assert getattr(bioimp, name).__name__ == 'bioimp.' + name, name\n"
        "print(bioimp.tasks.get('pouring').name)\n"
    )
    out = fresh_python(code)
    assert "early: []" in out and out.strip().endswith("pouring"), out
    assert {"tasks", "fit", "sweep", "sensitivity", "params"} <= set(bioimp._SUBMODULES)
    assert set(bioimp._SUBMODULES) <= set(bioimp.__all__)


def test_the_suite_removes_its_own_compilation_caches_when_the_process_ends(tmp_path):
    """`bench.suite` compiles into temporary caches of its own (never the user's); they are
    removed at exit, so repeated benchmarks do not fill the temporary folder."""
    import subprocess
    import sys

    code = (
        "import glob, os, tempfile\n"
        "from bioimp import bench\n"
        "bench.suite(parts=('cpu',), steps=5, c_batch=2)\n"
        "print(len(glob.glob(os.path.join(tempfile.gettempdir(), 'bioimp-*cache-*'))))\n"
    )
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    ).stdout
    assert out.strip() == "1", out  # there while the suite runs
    assert not list(tmp_path.glob("bioimp-*cache-*"))
