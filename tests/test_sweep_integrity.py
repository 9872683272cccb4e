"""The output directory holds a user's results: nothing may destroy them, mix them or trust a
damaged file; every bad spec is refused (exit 2, a named field) before a byte is written."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bioimp import cli, rundir
from bioimp.errors import BioimpError
from bioimp.sweep import execute, results, spec, store

from .test_sweep import _sweep_cmd

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# 12 configurations of 0.05 s (100 steps) of the handover task on the C backend: a run is ~1 s
TINY = """
name = "tiny"
task = "handover"
design = "lhs"
samples = 12
seed = 3
duration = 0.05
chunk_size = 4
backend = "mujoco"
[axes]
pi = { range = [1.0, 1.6] }
"beta.S1" = { range = [0.5, 5.0], scale = "log" }
"""


def _write(path, text):
    path.write_text(text)
    return path


def _sweep(spec_path, out, *extra):
    return cli.main(
        [
            "sweep",
            str(spec_path),
            "--out",
            str(out),
            "--no-plots",
            "--no-progress",
            *extra,
        ]
    )


def _tree(root):
    """Every file under ``root`` with its bytes: to show a refused run left it as it was."""
    out = {}
    for folder, _, files in os.walk(root):
        for name in files:
            path = os.path.join(folder, name)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, root)] = fh.read()
    return out


def _columns(table, drop=("chunk_id",)):
    return {
        c: table[c].to_numpy(zero_copy_only=False)
        for c in table.column_names
        if c not in drop
    }


def _assert_same_rows(a, b):
    a, b = _columns(results.load(a)), _columns(results.load(b))
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# a user task file: the neutral posture held for 0.05 s with the sawing gains
POSTURE_TASK = (
    "duration = 0.05\n[reference]\n"
    "posture = [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]\n[gains]\nbase = 'sawing'\n"
)


@pytest.fixture
def tiny(tmp_path):
    return _write(tmp_path / "tiny.toml", TINY)


@pytest.fixture
def finished(tmp_path, tiny):
    out = tmp_path / "out"
    assert _sweep(tiny, out) == 0
    return out


# --- 1. --overwrite deletes only what a sweep wrote, only in a sweep directory ------------------


def test_overwrite_refuses_a_directory_that_is_not_a_sweep(tmp_path, tiny, capsys):
    precious = tmp_path / "thesis"
    precious.mkdir()
    (precious / "chapter1.tex").write_text("years of work")
    before = _tree(precious)
    assert _sweep(tiny, precious, "--overwrite") == 2
    assert "not a bioimp sweep directory" in capsys.readouterr().err
    assert _tree(precious) == before


def test_overwrite_refuses_a_sweep_directory_holding_other_files(
    finished, tiny, capsys
):
    (finished / "notes.txt").write_text("keep me")
    (finished / "results" / "my_analysis.csv").write_text("1,2")
    before = _tree(finished)
    assert _sweep(tiny, finished, "--overwrite") == 2
    err = capsys.readouterr().err
    assert "notes.txt" in err and "results/my_analysis.csv" in err
    assert _tree(finished) == before


def test_overwrite_replaces_only_the_sweeps_files(finished, tmp_path):
    other = _write(tmp_path / "other.toml", TINY.replace("seed = 3", "seed = 4"))
    assert _sweep(other, finished, "--overwrite") == 0
    meta = results.metadata(finished)
    assert meta["spec"]["seed"] == 4 and len(meta["events"]) == 1
    assert results.load(finished).num_rows == 12
    assert (finished / "spec.toml").read_text() == other.read_text()


# --- 2. resuming from the copy of the spec --------------------------------------------------


def test_resume_and_overwrite_from_the_copied_spec(tmp_path, tiny):
    out = tmp_path / "out"
    execute.run(spec.load(tiny), out, progress=False, stop_after=1)
    copy = out / "spec.toml"
    assert _sweep(copy, out) == 0  # resume from the copy
    assert results.load(out).num_rows == 12
    assert _sweep(copy, out, "--overwrite") == 0  # and overwrite with it
    assert copy.read_text() == TINY
    assert results.load(out).num_rows == 12


def test_the_copy_of_a_spec_with_a_relative_task_path_resumes(tmp_path):
    work = tmp_path / "project"
    work.mkdir()
    _write(work / "task.toml", POSTURE_TASK)
    spec_path = _write(
        work / "s.toml", TINY.replace('task = "handover"', 'task = "task.toml"')
    )
    out = tmp_path / "elsewhere" / "out"
    execute.run(spec.load(spec_path), out, progress=False, stop_after=1)
    assert _sweep(out / "spec.toml", out) == 0
    assert results.metadata(out)["status"] == "complete"


# --- 3. the chunking is not part of a run's identity ----------------------------------------


@pytest.mark.parametrize("resume_chunk", [3, 5, 12])
def test_resume_with_another_chunk_size_gives_each_configuration_once(
    tmp_path, tiny, resume_chunk
):
    killed, fresh = tmp_path / "killed", tmp_path / "fresh"
    s = spec.load(tiny)
    execute.run(s, killed, progress=False, stop_after=2)  # chunks of 4: ids 0-7
    meta = execute.run(s, killed, progress=False, chunk_size=resume_chunk)
    assert meta["status"] == "complete" and meta["configs_done"] == 12
    assert meta["events"][-1]["configs_computed"] == 4
    table = results.load(killed)
    assert table["config_id"].to_pylist() == list(range(12))
    execute.run(s, fresh, progress=False)
    _assert_same_rows(fresh, killed)  # the C backend: bitwise, whatever the chunking


# --- 4. a run's identity covers the content of every file it reads --------------------------


@pytest.mark.parametrize("changed", ["task file", "demonstration"])
def test_a_changed_input_file_is_refused_naming_it(tmp_path, changed, capsys):
    demo = np.loadtxt(
        os.path.join(REPO, "bioimp/tasks/data/handover.csv"), delimiter=",", skiprows=1
    )
    np.savetxt(tmp_path / "demo.csv", demo, delimiter=",")
    task = _write(
        tmp_path / "task.toml",
        "[demonstration]\nfile = 'demo.csv'\nrate = 100\n[gains]\nbase = 'handover'\n",
    )
    spec_path = _write(tmp_path / "s.toml", TINY.replace('"handover"', '"task.toml"'))
    out = tmp_path / "out"
    execute.run(spec.load(spec_path), out, progress=False, stop_after=1)
    before = _tree(out)
    if changed == "task file":
        task.write_text(task.read_text().replace("rate = 100", "rate = 101"))
        name = "task.toml"
    else:
        np.savetxt(tmp_path / "demo.csv", demo + 1e-3, delimiter=",")
        name = "demo.csv"
    assert _sweep(spec_path, out) == 2
    err = capsys.readouterr().err
    noun = changed if changed.endswith("file") else f"{changed} file"  # not "file file"
    assert f"the {noun} {tmp_path}" in err and name in err
    assert _tree(out) == before


# --- 5. nothing is written before the directory is accepted ---------------------------------


def test_a_refused_directory_keeps_its_spec_copy(finished, tmp_path):
    (finished / "sweep.json").unlink()
    before = _tree(finished)
    other = _write(tmp_path / "other.toml", TINY.replace("seed = 3", "seed = 4"))
    with pytest.raises(BioimpError, match="another sweep spec"):
        execute.run(spec.load(other), finished, progress=False)
    assert _tree(finished) == before


def test_a_sweep_directory_without_its_manifest_resumes_its_own_spec(finished, tiny):
    (finished / "sweep.json").unlink()
    meta = execute.run(spec.load(tiny), finished, progress=False)
    assert meta["status"] == "complete" and meta["events"][-1]["configs_computed"] == 0


# --- 6. a rerun keeps the first run's record ------------------------------------------------


def test_rerunning_a_finished_sweep_adds_an_event(finished, tiny, capsys):
    first = results.metadata(finished)
    assert _sweep(tiny, finished) == 0
    assert "already complete" in capsys.readouterr().out
    meta = results.metadata(finished)
    for key in ("wall_s", "steps_per_s", "first_chunk_s", "created", "environment"):
        assert meta[key] == first[key], key
    assert [e["configs_computed"] for e in meta["events"]] == [12, 0]
    assert meta["events"][0] == first["events"][0]


# --- 7. a damaged chunk is found, said and recomputed -----------------------------------------


def _damage(path):
    """Flip bytes in the middle of the file: the data pages, the footer intact."""
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 24):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))


def test_a_corrupt_chunk_is_recomputed_and_said(finished, tiny, tmp_path, capsys):
    victim = finished / "results" / store.chunk_name(4)
    good = victim.read_bytes()
    _damage(victim)
    assert (
        cli.main(["plot", str(finished)]) == 2
    )  # a named error, not a thrift traceback
    assert "is corrupt" in capsys.readouterr().err
    meta = execute.run(spec.load(tiny), finished, progress=False, log=print)
    out = capsys.readouterr().out
    assert store.chunk_name(4) in out and "computing its configurations again" in out
    event = meta["events"][-1]
    assert event["chunks_recomputed_corrupt"] == [f"results/{store.chunk_name(4)}"]
    assert event["configs_computed"] == 4
    assert victim.read_bytes() == good  # the same rows, bitwise, the same file


def test_a_chunk_with_altered_values_but_valid_encoding_is_caught(finished):
    import pyarrow.parquet as pq

    path = finished / "results" / store.chunk_name(0)
    table = pq.read_table(path)
    rmse = table["rmse"].to_numpy().copy()
    rmse[0] *= 2
    forged = table.set_column(table.column_names.index("rmse"), "rmse", [rmse])
    pq.write_table(forged.replace_schema_metadata(table.schema.metadata), path)
    with pytest.raises(BioimpError, match="do not match the checksum"):
        results.load(finished)


# --- one writer at a time ---------------------------------------------------------------------


def test_a_second_writer_is_refused_naming_the_first(finished, tiny, capsys):
    before = _tree(finished)
    with rundir.Lock(str(finished)):
        assert _sweep(tiny, finished) == 2
    err = capsys.readouterr().err
    assert (
        "being written by another bioimp sweep" in err and f"pid {os.getpid()}" in err
    )
    assert not (finished / ".lock").exists()
    assert _tree(finished) == before


def test_a_lock_file_left_by_a_killed_run_does_not_block(finished, tiny):
    (finished / ".lock").write_text('{"pid": 999999, "host": "gone", "since": "then"}')
    assert _sweep(tiny, finished) == 0


def test_two_sweeps_started_at_once_compute_once(tmp_path, tiny):
    out = tmp_path / "out"
    cmd = _sweep_cmd(tiny, out)
    procs = [
        subprocess.Popen(
            cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    refused = [err for _, err in outs if "being written by another" in err]
    computed = results.metadata(out)["configs_computed"]
    # either the second was refused while the first ran, or it started after and found it done
    assert codes in ([0, 0], [0, 2]) and computed == 12
    assert len(refused) == codes.count(2)


# --- refused before any compute or any file -----------------------------------------------------

BAD_SPECS = [
    ("[axes]\nmu = { values = [0.5, 1.5] }", "axes.mu.values: 1.5"),
    ("[axes]\nbeta = { range = [-1.0, 1.0] }", "axes.beta.range: -1"),
    (
        "[axes]\nk_min = { values = [100.0, 300.0] }",
        r"axes.k_min: configuration 1 \(k_min = 300\)",
    ),
    ("[axes]\n'beta.scale' = { values = [-1.0] }", "axes.beta.scale.values: -1"),
    ("[axes]\npi = { values = [nan] }", "axes.pi.values: must be finite"),
    ("[axes]\npi = { values = [inf] }", "axes.pi.values: must be finite"),
    (
        "[axes]\npi = { values = [1.0, 1.5, 1.0] }",
        "axes.pi.values: 1 given more than once",
    ),
    ("[axes]\n'task.tau' = { values = [0.0, 1.0] }", "axes.task.tau.values: 0"),
    (
        "[axes]\n'task.payload_mass' = { values = [-0.5] }",
        "axes.task.payload_mass.values: -0.5",
    ),
    (
        "duration = 0.0001\n[axes]\npi = { values = [1.0] }",
        "shorter than one control step",
    ),
    ("duration = inf\n[axes]\npi = { values = [1.0] }", "duration: must be finite"),
    ("seed = -1\n[axes]\npi = { values = [1.0] }", "seed: must be an integer in"),
    (
        "score = 'low'\n[axes]\npi = { values = [1.0] }",
        "score: must be a .score. table",
    ),
    (
        "[fixed]\npi = 'abc'\n[axes]\nb = { values = [1.0] }",
        "fixed.pi: must be a number",
    ),
    (
        "[fixed]\npi = '1.0'\n[axes]\nb = { values = [1.0] }",
        "fixed.pi: must be a number",
    ),
    (
        "[fixed]\nbeta = [1.0, 2.0]\n[axes]\nb = { values = [1.0] }",
        "fixed.beta: give one number or 7",
    ),
    ("name = '../../escape'\n[axes]\npi = { values = [1.0] }", "name: '../../escape'"),
    ("name = '.hidden'\n[axes]\npi = { values = [1.0] }", "name: '.hidden'"),
    (
        "[axes]\npi = { range = [1.0, 2.0], num = 1000000 }\nb = { range = [1.0, 2.0], num = 1000000 }",
        "the grid has 1,000,000,000,000 configurations",
    ),
    (
        "design = 'sobol'\nsamples = 1e12\n[axes]\npi = { range = [1.0, 2.0] }",
        "samples: 1,000,000,000,000",
    ),
    ("design = 7\n[axes]\npi = { values = [1.0] }", "design: must be a string"),
    (
        "[score]\nmax_saturation = 2\n[axes]\npi = { values = [1.0] }",
        "score.max_saturation",
    ),
    (  # a fit refuses the same: the task's reference and force end with the task
        "duration = 100.0\n[axes]\npi = { values = [1.0] }",
        r"duration: 100 s is longer than the task \(\d",
    ),
    (
        "name = '" + "n" * 300 + "'\n[axes]\npi = { values = [1.0] }",
        r"name: 300 characters \(nnnn.*at most 200",
    ),
    (
        "[axes]\n'model.mass_scale' = { values = [1e30] }",
        r"axes.model.mass_scale.values: 1e\+30 is not allowed; the values must lie in "
        r"\(0, 100\] \(plant parameters are bounded",
    ),
]


@pytest.mark.parametrize("body, message", BAD_SPECS)
def test_bad_specs_are_refused_before_any_file(tmp_path, body, message, capsys):
    path = _write(tmp_path / "bad.toml", "task = 'handover'\n" + body)
    out = tmp_path / "out"
    assert _sweep(path, out) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert __import__("re").search(message, err), err
    assert not out.exists()


def test_a_design_value_error_leaves_an_existing_directory_untouched(
    finished, tmp_path
):
    before = _tree(finished)
    bad = _write(
        tmp_path / "bad.toml",
        TINY.replace("pi = { range = [1.0, 1.6] }", "mu = { values = [0.5, 1.5] }"),
    )
    assert _sweep(bad, finished) == 2
    assert _tree(finished) == before


def test_a_bench_json_path_in_no_directory_is_refused_before_the_benchmark(
    tmp_path, capsys
):
    target = tmp_path / "missing" / "rows.json"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", "--backends", "mujoco", "--json", str(target)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "is not an existing directory" in err
    assert "--json" in err and not target.parent.exists()
    # the suite's markdown table, written after the whole suite: refused before it too
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", "--suite", "--markdown", str(target)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "--markdown" in err and "not an existing" in err


def test_non_utf8_spec_and_a_directory_as_spec(tmp_path, capsys):
    path = tmp_path / "latin1.toml"
    path.write_bytes("task = 'handover' # caf\xe9\n".encode("latin-1"))
    assert _sweep(path, tmp_path / "out") == 2
    assert "is not UTF-8 text" in capsys.readouterr().err
    assert _sweep(tmp_path, tmp_path / "out") == 2
    assert "is a directory, not a sweep spec file" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--chunk-size", "0"], "--chunk-size: must be a positive integer"),
        (["--chunk-size", "-1"], "--chunk-size: must be a positive integer"),
        (["--top", "-1"], "--top: must be a positive integer"),
        (["--out", " "], "--out: must be a path, got an empty string"),
    ],
)
def test_bad_flags_are_named(tiny, tmp_path, flags, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        _sweep(tiny, tmp_path / "out", *flags)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_out_that_is_a_file_is_refused_first(tmp_path, tiny, capsys):
    target = _write(tmp_path / "file.txt", "mine")
    assert _sweep(tiny, target) == 2
    assert cli.main(["reproduce", "sawing", "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("exists and is not a directory") == 2
    assert "closed loop" not in err and target.read_text() == "mine"


@pytest.mark.parametrize(
    "axis",
    ["u_init", "u_init.W2", "u_init.scale", "k_init", "k_init.W2", "k_init.scale"],
)
def test_every_documented_gain_axis_runs(tmp_path, axis):
    values = {
        "k_init": "[20.0, 30.0]",
        "k_init.W2": "[20.0, 30.0]",
        "k_init.scale": "[1.0, 2.0]",
    }
    values = values.get(axis, "[0.5, 1.0]")
    body = TINY.replace(
        '"beta.S1" = { range = [0.5, 5.0], scale = "log" }',
        f'"{axis}" = {{ values = {values} }}',
    )
    meta = execute.run(
        spec.load(_write(tmp_path / "s.toml", body)), tmp_path / "out", progress=False
    )
    assert meta["status"] == "complete"
    assert not any(results.load(tmp_path / "out")["diverged"].to_pylist())


# --- other defects --------------------------------------------------------------------------


def test_saturated_configurations_fail_and_all_failed_is_reported(tmp_path, capsys):
    body = TINY.replace("pi = { range = [1.0, 1.6] }", "pi = { range = [1e6, 2e6] }")
    path = _write(tmp_path / "s.toml", body)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "all 12 configurations failed" in text
    table = results.load(out)
    assert all(table["failed"].to_pylist()) and np.all(
        np.isinf(table["score"].to_numpy())
    )
    assert np.all(table["saturation"].to_numpy() > 0.5)
    assert (out / "plots" / "pareto.png").stat().st_size > 0
    assert cli.main(["plot", str(out)]) == 0


def test_max_saturation_is_the_documented_rule(tmp_path):
    body = TINY.replace("pi = { range = [1.0, 1.6] }", "pi = { range = [1e6, 2e6] }")
    path = _write(tmp_path / "s.toml", body + "[score]\nmax_saturation = 1.0\n")
    execute.run(spec.load(path), tmp_path / "out", progress=False)
    table = results.load(tmp_path / "out")
    assert not any(table["failed"].to_pylist()) and np.all(np.isfinite(table["score"]))


def test_interrupt_prints_one_line_exits_130_and_resumes(tmp_path):
    path = _write(
        tmp_path / "s.toml",
        TINY.replace("duration = 0.05", "duration = 0.5").replace(
            "samples = 12", "samples = 40"
        ),
    )
    out = tmp_path / "out"
    cmd = _sweep_cmd(path, out)
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.time() + 120
    while (
        not list((out / "results").glob("chunk-*.parquet")) and time.time() < deadline
    ):
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted: ") and "run the same command again" in last
    meta = results.metadata(out)
    assert meta["status"] == "partial" and meta["events"][-1]["status"] == "interrupted"
    assert not (out / ".lock").exists()
    assert subprocess.run(cmd, cwd=REPO, capture_output=True).returncode == 0
    assert results.load(out)["config_id"].to_pylist() == list(range(40))


def test_a_stop_whose_exception_python_dropped_still_stops_the_run(tiny, tmp_path):
    """A Ctrl-C that lands in a callback whose exceptions Python ignores (JAX's garbage
    collector callback prints "Exception ignored" and goes on) is remembered by the CLI's
    handler: the run stops at the next chunk, as an interrupted one, and resumes."""
    from bioimp import errors

    try:
        errors.request_stop()
    except KeyboardInterrupt:
        pass  # dropped, as such a callback drops it
    s = spec.load(tiny)
    out = tmp_path / "out"
    try:
        with pytest.raises(errors.Interrupted, match="run the same command again"):
            execute.run(s, out, backend="mujoco", progress=False)
    finally:
        errors.clear_stop()
    meta = results.metadata(out)
    assert meta["status"] == "partial" and meta["events"][-1]["status"] == "interrupted"
    assert meta["events"][-1]["chunks_computed"] == 0
    assert execute.run(s, out, backend="mujoco", progress=False)["status"] == "complete"


def test_a_dropped_stop_prints_no_traceback_and_other_lost_errors_still_do():
    """The CLI's unraisable hook while a command runs: the KeyboardInterrupt of a recorded
    stop that Python dropped (it would print "Exception ignored ... Traceback" between the
    run's lines) is silent; any other dropped exception, or an interrupt with no stop
    recorded, reaches the previous hook."""
    import types

    from bioimp import errors

    seen = []
    hook = errors.ignore_lost_interrupts(seen.append)
    lost = lambda exc: types.SimpleNamespace(exc_value=exc, object=None)
    hook(lost(KeyboardInterrupt()))  # no stop recorded: not ours to drop
    try:
        errors.request_stop()
    except KeyboardInterrupt as err:
        hook(lost(err))
    finally:
        errors.clear_stop()
    hook(lost(ValueError("a real bug")))
    assert [type(u.exc_value) for u in seen] == [KeyboardInterrupt, ValueError]


def test_results_of_two_specs_are_not_loaded_as_one_even_without_a_manifest(
    finished, tmp_path
):
    """A directory whose sweep.json is gone holds chunks and nothing says whose: `results.load`
    still refuses a chunk of another spec copied in, rather than ranking its rows with these."""
    import shutil

    other = tmp_path / "other"
    assert (
        _sweep(_write(tmp_path / "o.toml", TINY.replace("seed = 3", "seed = 4")), other)
        == 0
    )
    (finished / "sweep.json").unlink()
    assert results.load(finished).num_rows == 12
    chunk = "chunk-000000004.parquet"
    shutil.copy(other / "results" / chunk, finished / "results" / chunk)
    with pytest.raises(BioimpError, match="belongs to another sweep spec"):
        results.load(finished)
    with pytest.raises(BioimpError, match="k: must be a positive integer, got -1"):
        results.best(results.load(other), k=-1)


def test_a_closed_pipe_ends_quietly():
    proc = subprocess.Popen(
        [sys.executable, "-m", "bioimp.cli", "tasks"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # the reader is gone before the first line is written
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert proc.returncode == 141 and "Traceback" not in err and "Exception" not in err


def test_ray_address_nothing_listening_is_a_named_error(tiny, tmp_path, capsys):
    pytest.importorskip("ray")
    t = time.perf_counter()
    assert _sweep(tiny, tmp_path / "out", "--ray-address", "127.0.0.1:1") == 2
    assert time.perf_counter() - t < 30
    assert "nothing answers at 127.0.0.1:1" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_ray_flag_does_not_swallow_the_spec():
    args = cli.build_parser().parse_args(["sweep", "--ray", "s.toml"])
    assert args.spec == "s.toml" and args.ray and args.ray_address is None


def test_progress_without_a_terminal_is_a_line_per_chunk(tiny, tmp_path, capsys):
    execute.run(spec.load(tiny), tmp_path / "out", progress=True)
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [line for line in err.splitlines() if "configurations (configs" in line]
    assert [line.split()[1] for line in lines] == ["4/12", "8/12", "12/12"]


def test_plot_of_a_killed_sweep_says_how_much_is_there(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    execute.run(spec.load(tiny), out, progress=False, stop_after=1)
    assert cli.main(["plot", str(out)]) == 0
    assert "partial results: 4 of 12 configurations" in capsys.readouterr().out


def test_manifest_records_the_inputs_and_every_invocation(finished):
    meta = json.loads((finished / "sweep.json").read_text())
    assert set(meta["inputs"]) == {"robot", "robot model", "demonstration"}
    assert all(len(f["sha256"]) == 64 for f in meta["inputs"].values())
    event = meta["events"][0]
    for key in (
        "started",
        "ended",
        "host",
        "pid",
        "chunk_size",
        "environment",
        "status",
    ):
        assert key in event, key


def test_the_spec_chunk_size_is_not_part_of_the_identity(tmp_path, tiny):
    out = tmp_path / "out"
    execute.run(spec.load(tiny), out, progress=False, stop_after=1)
    _write(tiny, TINY.replace("chunk_size = 4", "chunk_size = 5"))
    meta = execute.run(spec.load(tiny), out, progress=False)
    assert meta["status"] == "complete" and meta["events"][-1]["configs_computed"] == 8
    assert results.load(out)["config_id"].to_pylist() == list(range(12))


# the tiny sweep with task axes too: a payload and a goal offset travel in Ray's chunk specs
RAY_SPEC = (
    TINY
    + """"task.payload_mass" = { range = [0.0, 1.0] }
"task.goal_offset.E1" = { values = [-0.05, 0.0, 0.05] }
"""
)


@pytest.mark.xdist_group("ray")
def test_a_local_ray_run_starts_without_forking_a_jax_process_and_equals_the_local_run(
    tmp_path,
):
    """`bioimp sweep --ray` on a local Ray instance: Ray is started before JAX starts its
    threads, so JAX's os.fork warning never shows, and the chunks as Ray tasks give bitwise the
    rows of the same sweep run locally."""
    pytest.importorskip("ray")
    path = _write(tmp_path / "ray.toml", RAY_SPEC)
    out = tmp_path / "ray"
    cmd = _sweep_cmd(path, out, "--ray")
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "os.fork" not in done.stderr
    meta = results.metadata(out)
    assert meta["events"][-1]["runner"] == "ray" and meta["status"] == "complete"
    local = tmp_path / "local"
    assert _sweep(path, local) == 0
    assert results.metadata(local)["events"][-1]["runner"] != "ray"
    _assert_same_rows(local, out)


def test_a_changed_mjcf_include_is_refused(tmp_path, capsys):
    """The identity covers the compiled robot, so a file the MJCF includes counts too."""
    import mujoco

    from bioimp import robots

    xml = open(robots.source_file("baxter_left")).read()
    start, end = xml.index("<actuator>"), xml.index("</actuator>") + len("</actuator>")
    (tmp_path / "act.xml").write_text(f"<mujoco>{xml[start:end]}</mujoco>")
    (tmp_path / "robot.xml").write_text(
        xml[:start] + '<include file="act.xml"/>' + xml[end:]
    )
    assert mujoco.MjModel.from_xml_path(str(tmp_path / "robot.xml")).nu == 7
    _write(tmp_path / "task.toml", "robot = 'robot.xml'\n" + POSTURE_TASK)
    spec_path = _write(tmp_path / "s.toml", TINY.replace('"handover"', '"task.toml"'))
    out = tmp_path / "out"
    execute.run(spec.load(spec_path), out, progress=False, stop_after=1)
    act = tmp_path / "act.xml"
    act.write_text(act.read_text().replace('ctrlrange="-50', 'ctrlrange="-5', 1))
    assert _sweep(spec_path, out) == 2
    assert "the robot model file" in capsys.readouterr().err


def test_overwrite_never_follows_a_symbolic_link_out_of_the_directory(
    finished, tmp_path, tiny
):
    keep = tmp_path / "keep"
    (finished / "results").rename(keep)
    (finished / "results").symlink_to(keep)
    before = _tree(keep)
    assert _sweep(tiny, finished, "--overwrite") == 2
    assert _tree(keep) == before


def test_the_refusal_says_exactly_what_differs(finished, tmp_path, capsys):
    other = _write(tmp_path / "other.toml", TINY.replace("seed = 3", "seed = 4"))
    assert _sweep(other, finished) == 2
    assert "(the spec differs in seed)" in capsys.readouterr().err


def test_the_copy_resumes_with_a_quoted_task_key(tmp_path):
    work = tmp_path / "project"
    work.mkdir()
    _write(work / "task.toml", POSTURE_TASK)
    spec_path = _write(
        work / "s.toml", TINY.replace('task = "handover"', '"task" = "task.toml"')
    )
    out = tmp_path / "out"
    execute.run(spec.load(spec_path), out, progress=False, stop_after=1)
    assert _sweep(out / "spec.toml", out) == 0


def test_an_explicit_chunk_size_is_capped_at_the_design(tiny):
    from bioimp.sweep import plan

    for backend in ("mujoco", "mjx"):
        p = plan.make(spec.load(tiny), backend=backend, chunk_size=100_000)
        assert p.chunk_size == 12
        _, gains, *_ = plan.chunk_inputs(p, p.chunks()[0], pad=True)
        assert gains.batch_shape == (12,)


def test_a_killed_run_is_marked_so_by_the_next(tmp_path, tiny):
    out = tmp_path / "out"
    execute.run(spec.load(tiny), out, progress=False, stop_after=1)
    meta = json.loads((out / "sweep.json").read_text())
    meta["events"][-1]["status"] = "running"  # as a SIGKILL leaves it
    (out / "sweep.json").write_text(json.dumps(meta))
    meta = execute.run(spec.load(tiny), out, progress=False)
    assert [e["status"] for e in meta["events"]] == ["killed", "complete"]


def test_outputs_follow_the_umask(finished):
    mask = os.umask(0)
    os.umask(mask)
    for path in (finished / "sweep.json", finished / "results" / store.chunk_name(0)):
        assert path.stat().st_mode & 0o777 == 0o666 & ~mask


def test_k_init_of_one_joint_keeps_the_others_at_the_swept_k_min(tmp_path):
    body = TINY.replace(
        '"beta.S1" = { range = [0.5, 5.0], scale = "log" }',
        'k_min = { values = [20.0, 30.0] }\n"k_init.W2" = { values = [40.0] }',
    )
    from bioimp.sweep import plan

    p = plan.make(spec.load(_write(tmp_path / "s.toml", body)), backend="mujoco")
    fields = plan.gain_fields(p, np.arange(p.n_configs))
    np.testing.assert_array_equal(fields["k_init"][:, :6], fields["k_min"][:, :6])
    np.testing.assert_array_equal(fields["k_init"][:, 6], 40.0)


def test_a_users_hidden_tmp_file_is_not_the_sweeps(finished, tiny):
    (finished / ".draft.tmp").write_text("mine")
    assert _sweep(tiny, finished, "--overwrite") == 2
    assert (finished / ".draft.tmp").read_text() == "mine"


def test_a_directory_with_another_specs_copy_only_is_refused(tmp_path, tiny):
    out = tmp_path / "out"
    out.mkdir()
    (out / "spec.toml").write_text("name = 'someone else'\n")
    assert _sweep(tiny, out) == 2
    assert (out / "spec.toml").read_text() == "name = 'someone else'\n"


def test_a_dangling_symbolic_link_as_out_is_named(tmp_path, tiny, capsys):
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    assert _sweep(tiny, tmp_path / "dangling") == 2
    assert "symbolic link to nothing" in capsys.readouterr().err


def test_values_from_code_may_be_a_tuple_or_a_1d_array_and_hash_as_the_list():
    def spec_of(values):
        return spec.from_dict({"task": "handover", "axes": {"pi": {"values": values}}})

    listed = spec_of([1.0, 1.25])
    for same in ((1.0, 1.25), np.array([1.0, 1.25])):
        other = spec_of(same)
        assert other.axes[0].values == (1.0, 1.25)
        assert other.hash("mujoco") == listed.hash("mujoco")
    with pytest.raises(BioimpError, match="axes.pi.values: must be a non-empty list"):
        spec_of(np.ones((2, 1)))


def test_an_unreadable_manifest_is_named_and_only_a_writer_is_told_to_move(
    finished, tiny, capsys
):
    """A damaged sweep.json: a sweep into the directory is refused and told to use another
    --out (the directory untouched); `bioimp plot`, which writes nothing there but plots/, is
    told what is wrong without that advice."""
    manifest = finished / "sweep.json"
    manifest.write_text(manifest.read_text()[:40])
    before = _tree(finished)
    assert _sweep(tiny, finished) == 2
    err = capsys.readouterr().err
    assert "is not a readable bioimp sweep manifest" in err and "another --out" in err
    assert _tree(finished) == before
    assert cli.main(["plot", str(finished)]) == 2
    err = capsys.readouterr().err
    assert "is not a readable bioimp sweep manifest" in err and "--out" not in err
