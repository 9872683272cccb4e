"""Sweep specs, designs, chunk inputs, and identical results across fresh / resumed / sharded / Ray runs."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pyarrow.parquet as pq
import pytest

import bioimp
from bioimp import adaptation, cli, tasks
from bioimp.errors import BioimpError
from bioimp.sweep import design, execute, plan, results, spec, store

from .conftest import SMALL_ARM_TASK

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _spec(tmp_path, body: str, name="s.toml"):
    path = tmp_path / name
    path.write_text(body)
    return spec.load(path)


SMALL = """
name = "small"
task = "handover"
design = "lhs"
samples = 12
seed = 3
duration = 0.25
chunk_size = 4
[axes]
pi = { range = [1.0, 1.6] }
"beta.S1" = { range = [0.5, 5.0], scale = "log" }
"task.payload_mass" = { range = [0.0, 1.0] }
"task.goal_offset.E1" = { values = [-0.05, 0.0, 0.05] }
[score]
effort = 0.001
"""


# `SMALL` on the small arm's task (`SMALL_ARM_TASK`): for the tests of how a sweep runs (devices,
# overlap) rather than of what the arm does; its MJX program is smaller than the Baxter arm's
SMALL_ARM = (
    SMALL.replace('task = "handover"', f"task = '{SMALL_ARM_TASK}'")
    .replace('"beta.S1"', '"beta.j2"')
    .replace('"task.goal_offset.E1"', '"task.goal_offset.j2"')
)


def _metric_columns(table):
    return {c: table[c].to_numpy(zero_copy_only=False) for c in table.column_names}


# --- specs --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "body, message",
    [
        ("design = 'grid'\n[axes]\npi = { values = [1] }", "task: required"),
        (
            "task = 'pouring'\ndesign = 'halton'\n[axes]\npi = { values = [1] }",
            "design: 'halton'",
        ),
        (
            "task = 'pouring'\n[axes]\nzeta = { values = [1] }",
            "axes.zeta: 'zeta' is not a gain",
        ),
        (
            "task = 'pouring'\n[axes]\n'beta.W9' = { values = [1] }",
            "unknown joint 'W9'",
        ),
        ("task = 'pouring'\n[axes]\n'pi.W2' = { values = [1] }", "pi is a scalar gain"),
        (
            "task = 'pouring'\n[axes]\npi = { range = [1, 2] }",
            "a grid axis needs values",
        ),
        ("task = 'pouring'\n[axes]\npi = { range = [2, 1], num = 3 }", "needs lo < hi"),
        (
            "task = 'pouring'\n[axes]\npi = { range = [0, 1], num = 3, scale = 'log' }",
            "log axis needs lo > 0",
        ),
        (
            "task = 'pouring'\n[axes]\npi = { values = [1], step = 2 }",
            "unknown key.*step",
        ),
        (
            "task = 'pouring'\ndesign = 'sobol'\n[axes]\npi = { range = [1, 2] }",
            "samples: required",
        ),
        (
            "task = 'pouring'\nsamples = 4\n[axes]\npi = { values = [1] }",
            "samples: a grid's size",
        ),
        (
            "task = 'pouring'\ncolour = 1\n[axes]\npi = { values = [1] }",
            "spec: unknown key.*colour",
        ),
        (
            "task = 'pouring'\n[fixed]\nk_min = -1\n[axes]\npi = { values = [1] }",
            "fixed.k_min",
        ),
        (
            "task = 'pouring'\n[axes]\n'task.force_scale' = { values = [1] }",
            "has no external force",
        ),
        (
            "task = 'sawing'\n[axes]\n'task.tau' = { values = [1] }",
            "holds a fixed posture",
        ),
        (
            "task = 'pouring'\n[axes]\n'task.wind' = { values = [1] }",
            "unknown task condition",
        ),
        (
            "task = 'pouring'\n[axes]\npi = { values = [1] }\n[score]\nspeed = 1",
            "score: unknown",
        ),
        ("task = 'pouring'\n[axes]\n", "axes: at least one axis"),
        (
            "task = 'pouring'\nduration = 1e9\n[axes]\npi = { values = [1] }",
            "duration: 1e.09 s is 2,000,000,000,000 control steps at 2000 Hz, more than",
        ),
        (
            "task = 'pouring'\nduration = 1.0\n[axes]\n'task.tau' = { values = [1, 1e6] }",
            "axes.task.tau: a tau of 1e.06 s makes every run 2,000,000,000 control steps",
        ),
        (
            "task = 'pouring'\n[axes]\npi = { values = [1, 2], num = 3 }",
            "axes.pi.num: a values axis takes its points from the list",
        ),
        (
            "task = 'pouring'\ndesign = 'sobol'\nsamples = 8\n[axes]\n"
            "pi = { range = [1, 2], num = 3 }",
            "axes.pi.num: a sobol design draws its own 8 points",
        ),
        (  # one joint's value set twice: the later axis would silently win
            "task = 'pouring'\n[axes]\n'beta.W2' = { values = [1] }\n"
            "beta = { values = [0.5, 0.6] }",
            "axes.beta: sets beta of joint W2, which axes.beta.W2 sets too",
        ),
        (
            "task = 'pouring'\n[axes]\n'model.damping' = { values = [1] }\n"
            "'model.damping.W2' = { values = [2] }",
            "axes.model.damping.W2: sets damping of joint W2, which axes.model.damping",
        ),
        (
            "task = 'pouring'\n[fixed]\npi = 2.0\n[axes]\npi = { values = [1] }",
            "axes.pi: replaces fixed.pi in every configuration",
        ),
    ],
)
def test_bad_specs_name_the_field(tmp_path, body, message):
    with pytest.raises(BioimpError, match=message):
        _spec(tmp_path, body)


def test_factors_offsets_and_one_joint_over_fixed_compose(tmp_path):
    """What composes is accepted: a factor on what is set, goal offsets that add, a plant's
    mass factors that multiply, and one joint of a gain whose other joints [fixed] sets."""
    _spec(
        tmp_path,
        "task = 'pouring'\n[fixed]\nbeta = 0.5\n[axes]\n'beta.W2' = { values = [1] }\n"
        "'beta.scale' = { values = [1, 2] }\n'task.goal_offset' = { values = [0.1] }\n"
        "'task.goal_offset.W2' = { values = [0.1] }\n'model.mass_scale' = { values = [1] }\n"
        "'model.mass_scale.left_hand' = { values = [2] }",
    )


def test_missing_spec_file():
    with pytest.raises(BioimpError, match="no such sweep spec"):
        spec.load("nope.toml")


# --- designs ------------------------------------------------------------------------------------


def test_grid_is_the_cartesian_product_in_order(tmp_path):
    s = _spec(
        tmp_path,
        "task = 'pouring'\n[axes]\npi = { values = [1.0, 1.2] }\n"
        "a = { range = [0.01, 1.0], num = 3, scale = 'log' }",
    )
    v = design.expand(s)
    np.testing.assert_allclose(v["pi"], [1, 1, 1, 1.2, 1.2, 1.2])
    np.testing.assert_allclose(v["a"], [0.01, 0.1, 1.0] * 2)
    assert design.n_configs(s) == 6


@pytest.mark.parametrize("kind", ["random", "sobol", "lhs"])
def test_sampled_designs_are_seeded_and_in_range(tmp_path, kind):
    body = (
        f"task = 'pouring'\ndesign = '{kind}'\nsamples = 64\nseed = 7\n[axes]\n"
        "pi = { range = [1.0, 2.0] }\nb = { range = [1.0, 100.0], scale = 'log' }\n"
        "alpha = { values = [3.0, 5.0] }"
    )
    one, two = (
        design.expand(_spec(tmp_path, body)),
        design.expand(_spec(tmp_path, body)),
    )
    for name in one:
        np.testing.assert_array_equal(one[name], two[name])
    assert one["pi"].min() >= 1.0 and one["pi"].max() < 2.0
    assert one["b"].min() >= 1.0 and one["b"].max() < 100.0
    assert set(np.unique(one["alpha"])) == {3.0, 5.0}
    other = design.expand(_spec(tmp_path, body.replace("seed = 7", "seed = 8")))
    assert not np.array_equal(one["pi"], other["pi"])
    if kind == "lhs":  # one sample per stratum
        strata = np.floor((one["pi"] - 1.0) * 64).astype(int)
        assert sorted(strata) == list(range(64))


# --- chunk inputs -------------------------------------------------------------------------------


def test_chunk_inputs_apply_each_axis_kind(tmp_path):
    s = _spec(
        tmp_path,
        "task = 'handover'\nduration = 0.5\n[fixed]\na = 0.4\n[axes]\n"
        "'beta.W2' = { values = [0.7, 0.9] }\n'alpha.scale' = { values = [2.0] }\n"
        "k_min = { values = [20.0] }\n'task.goal_offset.E1' = { values = [0.1] }\n"
        "'task.tau' = { values = [1.0, 1.5] }\n'task.payload_mass' = { values = [2.0] }",
    )
    p = plan.make(s, backend="mujoco")
    ids, g, goal, tau, w, _ = plan.chunk_inputs(p, p.chunks()[0], pad=False)
    assert len(ids) == 4 and g.batch_shape == (4,)
    paper = adaptation.PAPER_GAINS["handover"]
    np.testing.assert_allclose(
        g.beta[:, :6], np.broadcast_to(paper["beta"][:6], (4, 6))
    )
    np.testing.assert_allclose(g.beta[:, 6], [0.7, 0.7, 0.9, 0.9])
    np.testing.assert_allclose(g.alpha, 10.0)  # 2 x the paper's 5
    np.testing.assert_allclose(g.a, 0.4)
    np.testing.assert_allclose(g.k_init, 20.0)  # K starts at the swept K_min
    base_goal = np.asarray(p.reference.goal)
    np.testing.assert_allclose(goal[:, 3], base_goal[3] + 0.1)
    np.testing.assert_allclose(goal[:, :3], np.broadcast_to(base_goal[:3], (4, 3)))
    np.testing.assert_allclose(tau, [1.0, 1.5, 1.0, 1.5])
    assert p.n_steps == 1500  # the horizon grows with the largest tau
    assert p.profile_axes == ("task.payload_mass",)
    np.testing.assert_allclose(w, 2.0)


def test_padding_keeps_chunk_shapes_equal(tmp_path):
    s = _spec(tmp_path, SMALL.replace("samples = 12", "samples = 10"))
    p = plan.make(s, backend="mjx")
    assert len(p.chunks()) == 3
    ids, g, *_ = plan.chunk_inputs(p, p.chunks()[2], pad=True)
    assert list(ids) == [8, 9] and g.batch_shape == (4,)


# --- runs ---------------------------------------------------------------------------------------


def test_an_mjx_sweep_under_jax_enable_x64_runs_in_float64_and_is_another_identity(
    tmp_path,
):
    """With JAX in double precision MJX's model is float64, so the sweep's inputs are too (the
    loop refuses a mix of float32 and float64); its results are not exchangeable with a float32
    run's, so the precision is part of the identity and a float32 resume is refused. A float32
    run's identity has no precision entry."""
    import jax

    s = _spec(
        tmp_path,
        f"task = '{SMALL_ARM_TASK}'\nduration = 0.002\n[axes]\npi = {{ values = [1, 1.2] }}",
    )
    out = tmp_path / "out"
    with jax.enable_x64(True):
        meta = execute.run(s, out, backend="mjx", progress=False)
    assert meta["status"] == "complete" and meta["identity"]["precision"] == "float64"
    assert np.all(np.isfinite(results.load(out)["rmse"].to_numpy()))
    with pytest.raises(BioimpError, match="the spec differs in precision"):
        execute.run(s, out, backend="mjx", progress=False)
    assert "precision" not in s.identity("mjx") and "precision" not in s.identity(
        "mujoco"
    )


def test_a_ray_worker_in_another_precision_than_the_driver_is_refused_by_name(tmp_path):
    """A worker computes its own plan's hash: one whose JAX precision differs from the driver's
    says so, rather than blaming another bioimp install; any other difference says that."""
    import jax

    from bioimp.sweep import distributed
    from bioimp.sweep import plan as planning

    s = _spec(
        tmp_path, "task = 'pouring'\nduration = 0.002\n[axes]\npi = { values = [1] }"
    )
    with jax.enable_x64(True):
        driver = planning.make(s, backend="mjx")
    chunk = driver.chunks()[0]
    with pytest.raises(BioimpError, match="runs MJX in float32, the driver in float64"):
        distributed._remote_chunk(
            s,
            "mjx",
            driver.chunk_size,
            chunk,
            str(tmp_path),
            driver.spec_hash,
            "float64",
        )
    with pytest.raises(BioimpError, match="install the same bioimp on every node"):
        distributed._remote_chunk(
            s, "mjx", driver.chunk_size, chunk, str(tmp_path), "0" * 16, None
        )
    assert not list(tmp_path.glob("*.parquet"))


def test_a_sweep_writes_parquet_metadata_and_resumes(tmp_path):
    s = _spec(tmp_path, SMALL)
    out = tmp_path / "out"
    meta = execute.run(s, out, backend="mujoco", progress=False, stop_after=1)
    assert meta["status"] == "partial" and meta["events"][-1]["chunks_computed"] == 1
    meta = execute.run(s, out, backend="mujoco", progress=False)
    assert meta["status"] == "complete"
    last = meta["events"][-1]
    assert (last["chunks_computed"], last["chunks_verified"]) == (2, 1)
    table = results.load(out)
    assert table.num_rows == 12 and table["config_id"].to_pylist() == list(range(12))
    for column in (
        "pi",
        "beta.S1",
        "task.payload_mass",
        "rmse",
        "effort",
        "diverged",
        "stiffness_final.W2",
        "score",
        "chunk_id",
        "saturation",
        "failed",
    ):
        assert column in table.column_names
    score = table["score"].to_numpy()
    np.testing.assert_allclose(
        score, table["rmse"].to_numpy() + 0.001 * table["effort"].to_numpy()
    )
    file_meta = pq.read_schema(store.chunk_path(str(out), 0)).metadata
    assert file_meta[b"bioimp.spec_hash"].decode() == meta["spec_hash"]
    saved = json.loads((out / "sweep.json").read_text())
    assert saved["seed"] == 3 and saved["environment"]["versions"]["mujoco"] == "4.0.1"
    assert (out / "spec.toml").read_text() == SMALL
    assert not list((out / "results").glob("*.tmp"))
    # a different spec may not mix its chunks into this directory
    other = _spec(tmp_path, SMALL.replace("seed = 3", "seed = 4"), name="other.toml")
    with pytest.raises(BioimpError, match="another sweep spec"):
        execute.run(other, out, backend="mujoco", progress=False)


def test_the_sweep_matches_single_simulations(tmp_path):
    """A sweep row equals bioimp.simulate run alone with that configuration's gains and conditions."""
    import bioimp

    s = _spec(tmp_path, SMALL)
    out = tmp_path / "out"
    execute.run(s, out, backend="mujoco", progress=False)
    table = results.load(out)
    task = tasks.get("handover")
    row = table.slice(5, 1).to_pylist()[0]
    model = task.model()
    ref = task.reference()
    gains = task.make_gains(
        7, pi=row["pi"], beta=[4.0, row["beta.S1"], 1.0, 3.5, 0.3, 0.3, 0.3]
    )
    goal = np.asarray(ref.goal).copy()
    goal[3] += row["task.goal_offset.E1"]
    t = np.arange(500) * task.dt
    result = bioimp.simulate(
        model,
        ref,
        gains,
        n_steps=500,
        backend="mujoco",
        goal=goal,
        force=task.payload.weight(t, mass=row["task.payload_mass"]),
    )
    np.testing.assert_allclose(float(result.metrics["rmse"]), row["rmse"], rtol=1e-6)
    np.testing.assert_allclose(
        float(result.metrics["effort"]), row["effort"], rtol=1e-6
    )


def _sweep_cmd(spec_path, out, *extra):
    return [
        sys.executable,
        "-m",
        "bioimp.cli",
        "sweep",
        str(spec_path),
        "--out",
        str(out),
        "--no-progress",
        "--no-plots",
        *extra,
    ]


def test_killed_then_resumed_equals_fresh_bitwise(tmp_path):
    """Kill a real sweep process after its first chunk file lands, rerun, compare with a fresh run:
    the same compiled program per chunk, so every metric column is bitwise equal."""
    body = SMALL.replace("duration = 0.25", "duration = 1.0").replace(
        "samples = 12", "samples = 24"
    )
    path = tmp_path / "s.toml"
    path.write_text(body)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        _sweep_cmd(path, killed, "--backend", "mujoco"),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    first = killed / "results" / store.chunk_name(0)
    deadline = time.time() + 120
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(list((killed / "results").glob("chunk-*.parquet")))
    assert 1 <= n_before < 6, n_before
    subprocess.run(
        _sweep_cmd(path, killed, "--backend", "mujoco"),
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    meta = json.loads((killed / "sweep.json").read_text())
    last = meta["events"][-1]
    assert last["chunks_verified"] == n_before and meta["status"] == "complete"
    fresh = tmp_path / "fresh"
    execute.run(spec.load(path), fresh, backend="mujoco", progress=False)
    a, b = _metric_columns(results.load(fresh)), _metric_columns(results.load(killed))
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_overlapped_chunks_write_what_the_serial_loop_writes(tmp_path, monkeypatch):
    """MJX, three chunks: dispatching chunk i+1 before chunk i is read and written (the
    default) gives the same Parquet files, row for row and bit for bit, as one chunk after the
    other; and the overlap is real: each chunk is dispatched before the one before it is read."""
    s = _spec(tmp_path, SMALL_ARM.replace("duration = 0.25", "duration = 0.05"))
    events = []
    launch = execute.launch

    def traced(plan, chunk):
        events.append(("dispatch", chunk.start))
        finish = launch(plan, chunk)

        def read():
            events.append(("read", chunk.start))
            return finish()

        return read

    monkeypatch.setattr(execute, "launch", traced)
    # a cache directory the caller chose is the one the sweep compiles into
    tests_cache = jax.config.jax_compilation_cache_dir
    mine = bioimp.enable_compilation_cache(str(tmp_path / "my-cache"))
    monkeypatch.delenv("BIOIMP_CACHE_DIR")
    try:
        execute.run(s, tmp_path / "overlap", backend="mjx", progress=False)
        assert jax.config.jax_compilation_cache_dir == mine
    finally:
        jax.config.update("jax_compilation_cache_dir", tests_cache)
    assert events.index(("dispatch", 4)) < events.index(("read", 0))
    assert events.index(("dispatch", 8)) < events.index(("read", 4))
    execute.run(s, tmp_path / "serial", backend="mjx", progress=False, pipeline=False)
    files = sorted(p.name for p in (tmp_path / "serial" / "results").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "overlap" / "results").iterdir())
    assert len(files) == 3
    for name in files:
        a = pq.read_table(tmp_path / "serial" / "results" / name)
        b = pq.read_table(tmp_path / "overlap" / "results" / name)
        assert a.equals(b), name


def test_sharded_over_4_cpu_devices_equals_one_device(tmp_path):
    """MJX backend, float32: one device vs the configuration axis sharded over 4 simulated CPU
    devices, on the small arm (`SMALL` on its task: the sharding is the property, not the arm).
    The partitioned program runs 1 configuration per device instead of 4 in one, so XLA fuses
    and vectorises the float32 arithmetic differently; over 500 steps the metrics agree to 1e-5
    relative (seen: up to 2e-6), not bitwise. The design columns are bitwise equal."""
    path = tmp_path / "s.toml"
    path.write_text(SMALL_ARM)
    outs = {}
    for n_dev in (1, 4):
        env = dict(os.environ)
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "")
            + f" --xla_force_host_platform_device_count={n_dev}"
        )
        out = tmp_path / f"dev{n_dev}"
        subprocess.run(
            _sweep_cmd(path, out, "--backend", "mjx"),
            cwd=REPO,
            env=env,
            check=True,
            capture_output=True,
        )
        meta = json.loads((out / "sweep.json").read_text())
        assert meta["environment"]["n_devices"] == n_dev
        outs[n_dev] = _metric_columns(results.load(out))
    for name, one in outs[1].items():
        four = outs[4][name]
        if name in (
            "config_id",
            "chunk_id",
            "pi",
            "beta.j2",
            "task.payload_mass",
            "task.goal_offset.j2",
            "diverged",
            "out_of_range",
        ):
            np.testing.assert_array_equal(one, four, err_msg=name)
        else:
            np.testing.assert_allclose(four, one, rtol=1e-5, atol=1e-9, err_msg=name)


def test_cli_sweep_prints_the_best_and_plots(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text(
        "name = 'g'\ntask = 'sawing'\nduration = 0.2\n[axes]\npi = { values = [1.0, 1.3] }\n"
        "'task.force_scale' = { values = [0.5, 1.0, 2.0] }\n[score]\neffort = 0.01\n"
    )
    out = tmp_path / "out"
    assert (
        cli.main(
            [
                "sweep",
                str(path),
                "--out",
                str(out),
                "--backend",
                "mujoco",
                "--no-progress",
                "--top",
                "3",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "best by score" in text and "task.force_scale" in text
    assert len([line for line in text.splitlines() if line.strip()[:1].isdigit()]) == 3
    names = sorted(p.name for p in (out / "plots").iterdir())
    assert names == ["heatmap-pi-task.force_scale.png", "pareto.png", "responses.png"]
    assert cli.main(["plot", str(out)]) == 0
    assert cli.main(["plot", str(tmp_path / "nothing")]) == 2


def test_pareto_front():
    x = np.array([1.0, 2.0, 3.0, 1.5, np.inf])
    y = np.array([5.0, 2.0, 1.0, 4.0, 0.0])
    assert results.pareto_front(x, y).tolist() == [0, 3, 1, 2]


def test_a_sampled_designs_response_curve_has_a_point_per_value_or_per_bin():
    """A values axis in a sampled design (three values among 16 samples) gets one mean per
    value, at the value; a continuous axis gets one per non-empty bin; failed configurations
    are left out of the means."""
    from bioimp.sweep import plots

    x = np.repeat([1.0, 1.2, 1.5], [5, 6, 5])
    y = x**2
    finite = np.ones(16, bool)
    finite[0] = False
    y[0] = np.inf
    xs, ys = plots.response_curve(x, y, finite, log_x=False)
    np.testing.assert_allclose(xs, [1.0, 1.2, 1.5])
    np.testing.assert_allclose(ys, [1.0, 1.44, 2.25])
    x = np.linspace(0.5, 2.0, 64)
    xs, ys = plots.response_curve(x, x, np.ones(64, bool), log_x=True)
    assert len(xs) == 8 and np.all(np.isfinite(ys)) and np.all(np.diff(xs) > 0)


def test_a_heatmap_cell_whose_every_configuration_failed_is_hatched_and_named(tmp_path):
    """Two grid axes of 2 x 2 values, the others averaged: a cell with one sound configuration
    of two shows that one's score; a cell with none is NaN, hatched, and in the legend."""
    import pyarrow as pa

    from bioimp.sweep import plots

    a = np.repeat([1.0, 2.0], 4)
    b = np.tile(np.repeat([10.0, 20.0], 2), 2)
    score = np.array([1.0, 3.0, 5.0, np.inf, np.inf, np.inf, 2.0, 2.0])
    table = pa.table({"a": a, "b": b, "score": score})
    va, vb, grid, failed = plots.score_grid(table, "a", "b")
    assert va.tolist() == [1.0, 2.0] and vb.tolist() == [10.0, 20.0]
    np.testing.assert_array_equal(grid, [[2.0, np.nan], [5.0, 2.0]])
    np.testing.assert_array_equal(failed, [[0, 2], [1, 0]])
    meta = {
        "spec": {"name": "t", "design": "grid", "axes": [{"name": "a"}, {"name": "b"}]},
        "n_configs": 8,
    }
    drawn = []
    save = plots.figures.save

    def keep(fig, path, **kwargs):
        ax = fig.axes[0]
        drawn.append(
            (
                [p.get_hatch() for p in ax.patches],
                [t.get_text() for t in ax.get_legend().get_texts()],
                ax.get_title(),
            )
        )
        return save(fig, path, **kwargs)

    plots.figures.save = keep
    try:
        paths = plots.heatmaps(table, meta, tmp_path)
    finally:
        plots.figures.save = save
    assert [os.path.basename(p) for p in paths] == ["heatmap-a-b.png"]
    hatches, legend, title = drawn[0]
    assert hatches == ["xx"]  # the one dead cell
    assert legend == ["every configuration failed"] and "(3 failed)" in title
