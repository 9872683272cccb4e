"""Sensitivity studies (`bioimp.sensitivity`, `bioimp sensitivity`): SALib through the sweep path."""

import json
import tomllib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bioimp import cli, rundir, sensitivity, tasks
from bioimp import metrics as loop_metrics
from bioimp.errors import BioimpError
from bioimp.sensitivity import spec as sens_spec
from bioimp.sweep import evaluate, results

from .conftest import SMALL_ARM_TASK

# x1..x3 of the Ishigami function on three unbounded task conditions (rad added to DMP goals)
ISHIGAMI = """
name = "ishigami"
task = "pouring"
duration = 0.01
method = "sobol"
seed = 0
metrics = ["rmse"]
[axes]
"task.goal_offset.S0" = { range = [-3.141592653589793, 3.141592653589793] }
"task.goal_offset.S1" = { range = [-3.141592653589793, 3.141592653589793] }
"task.goal_offset.E0" = { range = [-3.141592653589793, 3.141592653589793] }
[sobol]
base_samples = 1024
bootstrap = 200
"""
ISHIGAMI_S1 = (0.3139, 0.4424, 0.0)
ISHIGAMI_ST = (0.5576, 0.4424, 0.2437)


def _zero_metrics(plan, chunk) -> dict:
    """Every metric of a simulated chunk, zero (a stand-in evaluator fills in the ones it
    models)."""
    c, n = len(chunk.ids), len(plan.joint_names)
    m = {k: np.zeros(c) for k in loop_metrics.SCALAR_METRICS}
    m.update({k: np.zeros(c, bool) for k in loop_metrics.FLAG_METRICS})
    m.update(stiffness_mean=np.zeros((c, n)), stiffness_final=np.zeros((c, n)))
    return m


def _ishigami(plan, chunk):
    """The model function in place of the simulator: rmse = Ishigami(x1, x2, x3) (a = 7, b = 0.1),
    every other metric zero, the rows built as a simulated chunk's are."""
    x1, x2, x3 = (
        plan.values[f"task.goal_offset.{j}"][chunk.ids] for j in ("S0", "S1", "E0")
    )
    f = np.sin(x1) + 7.0 * np.sin(x2) ** 2 + 0.1 * x3**4 * np.sin(x1)
    m = _zero_metrics(plan, chunk)
    m["rmse"] = f
    return evaluate.rows(plan, chunk, m)


def _write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_ishigami_through_the_study_path_gives_its_analytic_indices(tmp_path):
    """spec -> SALib samples -> chunked evaluation (a sweep of points, Parquet) -> SALib: the
    analytic S1 and ST of the Ishigami function lie within the reported 95 % intervals."""
    spec = sens_spec.load(_write(tmp_path, ISHIGAMI))
    assert len(spec.unit) == 1024 * 5
    meta = sensitivity.run(
        spec, tmp_path / "out", backend="mujoco", progress=False, evaluator=_ishigami
    )
    table = pq.read_table(tmp_path / "out" / "indices.parquet").to_pylist()
    got = {(r["parameter"], r["index"]): (r["value"], r["conf"]) for r in table}
    for j, (s1, st) in enumerate(zip(ISHIGAMI_S1, ISHIGAMI_ST, strict=True)):
        name = spec.names[j]
        for index, want in (("S1", s1), ("ST", st)):
            value, conf = got[(name, index)]
            assert abs(value - want) <= conf, (name, index, value, want, conf)
    assert meta["metrics"]["rmse"] == {
        "non_finite": 0,
        "samples": 5120,
        "status": "analysed",
    }


def test_the_diverged_policy():
    """Above max_diverged the metric is refused; at or below, non-finite values are capped at the
    largest finite one; NaN never reaches SALib."""
    y = np.array([1.0, np.nan, 3.0, np.inf])
    values, count, refused = sensitivity.run_module.prepared(y, 0.25)
    assert values is None and count == 2 and "2 of 4 samples" in refused
    values, count, refused = sensitivity.run_module.prepared(y, 0.5)
    assert refused is None and count == 2
    np.testing.assert_array_equal(values, [1.0, 3.0, 3.0, 3.0])
    # one value in every sound sample, some failed: the failures are named in the reason
    assert "and 2 that did (not finite)" in sensitivity.run_module._constant(
        np.zeros(4), 2
    )
    assert sensitivity.run_module._constant(np.arange(3.0)) is None


MORRIS = """
name = "tiny_morris"
task = "pouring"
duration = 0.1
method = "morris"
metrics = ["rmse", "effort", "score"]
[axes]
pi = { range = [0.8, 1.6] }
"beta.scale" = { range = [0.25, 4.0], scale = "log" }
a = { range = [0.01, 0.2], scale = "log" }
[morris]
trajectories = 4
[score]
effort = 0.005
"""


def test_a_morris_study_end_to_end_on_the_simulator(tmp_path, capsys):
    path = _write(tmp_path, MORRIS)
    out = tmp_path / "out"
    argv = [
        "sensitivity",
        str(path),
        "--out",
        str(out),
        "--backend",
        "mujoco",
        "--no-progress",
    ]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "rmse mu_star" in text and "effort mu_star" in text
    for name in (
        "indices.parquet",
        "indices.csv",
        "sensitivity.json",
        "morris.png",
        "heatmap.png",
        "tornado.png",
        "spec.toml",
    ):
        assert (out / name).stat().st_size > 0, name
    meta = json.loads((out / "sensitivity.json").read_text())
    assert meta["samples"] == 4 * 4 and meta["parameters"] == ["pi", "beta.scale", "a"]
    assert meta["environment"]["versions"]["SALib"] and meta["ended"]
    # bioimp plot of the study points to its samples, which it draws as a sweep
    assert cli.main(["plot", str(out)]) == 2
    assert f"bioimp plot {out / 'samples'}" in capsys.readouterr().err
    assert meta["oat_points"] == 1 + 2 * 3
    # the one-at-a-time points follow the method's: the task's own gains, then each alone at
    # the ends of its range; the tornado rows are their differences from the nominal one
    samples = results.load(out / "samples").to_pylist()
    nominal, pi_low = samples[16], samples[17]
    gains = tasks.get("pouring").gains
    assert (nominal["pi"], nominal["beta.scale"]) == (gains["pi"], 1.0)
    assert nominal["a"] == pytest.approx(float(np.ravel(gains["a"])[0]))
    assert pi_low["pi"] == 0.8 and pi_low["beta.scale"] == 1.0
    oat = {
        (r["parameter"], r["index"]): r["value"]
        for r in pq.read_table(out / "indices.parquet").to_pylist()
        if r["metric"] == "rmse"
    }
    assert oat[("pi", "oat_low")] == pytest.approx(pi_low["rmse"] - nominal["rmse"])
    assert oat[("pi", "oat_low")] != 0
    rows = pq.read_table(out / "indices.parquet").to_pylist()
    mu_star = {
        r["parameter"]: r["value"]
        for r in rows
        if r["metric"] == "rmse" and r["index"] == "mu_star"
    }
    assert set(mu_star) == {"pi", "beta.scale", "a"} and max(mu_star.values()) > 0
    # the samples are a sweep directory: a rerun is refused, --overwrite replaces
    assert cli.main(argv) == 2
    assert "finished sensitivity study" in capsys.readouterr().err
    assert cli.main(argv + ["--overwrite"]) == 0
    # a replaced study leaves none of its figures beside the new one's tables, and the run
    # names only what it wrote
    capsys.readouterr()
    assert cli.main(argv + ["--overwrite", "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert not list(out.glob("*.png")) and ".png" not in text
    assert f"wrote {out / 'indices.parquet'}" in text
    assert json.loads((out / "sensitivity.json").read_text())["files"] == [
        "indices.parquet",
        "indices.csv",
        "spec.toml",
        "sensitivity.json",
    ]


def test_a_replacing_study_stopped_midway_leaves_no_old_indices_beside_its_samples(
    tmp_path,
):
    """--overwrite: the old study's tables and figures go once the new samples directory is
    accepted, before its samples change; a study stopped then resumes without --overwrite,
    and one refused before that leaves the old study whole."""
    out = tmp_path / "out"
    text = ISHIGAMI.replace("base_samples = 1024", "base_samples = 64")
    text = text.replace("seed = 0", "seed = 0\nchunk_size = 64")
    old = sens_spec.load(_write(tmp_path, text))
    sensitivity.run(old, out, backend="mujoco", progress=False, evaluator=_ishigami)
    assert (out / "sensitivity.json").exists() and (out / "sobol.png").exists()
    new = sens_spec.load(
        _write(tmp_path, text.replace("seed = 0", "seed = 1"), "n.toml")
    )
    # refused before it runs (the C backend has no gradients): the old study stays whole
    dgsm_text = text.replace('method = "sobol"', 'method = "dgsm"').replace(
        "[sobol]", "[dgsm]"
    )
    dgsm_spec = sens_spec.load(_write(tmp_path, dgsm_text, "d.toml"))
    with pytest.raises(BioimpError, match="backend: DGSM's derivatives"):
        sensitivity.run(
            dgsm_spec, out, backend="mujoco", overwrite=True, progress=False
        )
    assert (out / "sensitivity.json").exists() and (out / "sobol.png").exists()
    calls, stop_at = [], [2]

    def stopped_after_one_chunk(plan, chunk):
        calls.append(chunk.start)
        if len(calls) == stop_at[0]:
            raise KeyboardInterrupt
        return _ishigami(plan, chunk)

    with pytest.raises(KeyboardInterrupt, match="run the same command again"):
        sensitivity.run(
            new,
            out,
            backend="mujoco",
            overwrite=True,
            progress=False,
            evaluator=stopped_after_one_chunk,
        )
    assert sorted(p.name for p in out.iterdir()) == ["samples"]
    assert (
        json.loads((out / "samples" / "sweep.json").read_text())["status"] == "partial"
    )
    # not finished, so no --overwrite is needed to go on; the chunk computed is kept
    calls.clear()
    stop_at[0] = None
    meta = sensitivity.run(
        new, out, backend="mujoco", progress=False, evaluator=stopped_after_one_chunk
    )
    assert meta["seed"] == 1 and 0 not in calls and len(calls) > 0
    written = json.loads((out / "sensitivity.json").read_text())["spec_hash"]
    assert written == new.hash("mujoco") != new.hash("mjx")


def test_a_study_directory_has_one_writer(tmp_path):
    """A study into a directory another bioimp process is writing is refused, naming that
    process (here a study, then a fit), and the running one's files are untouched."""

    out = tmp_path / "out"
    spec = sens_spec.load(_write(tmp_path, ISHIGAMI.replace("1024", "64")))
    out.mkdir()
    with rundir.Lock(str(out), "sensitivity study"):
        with pytest.raises(
            BioimpError, match="being written by another bioimp sensitivity study"
        ):
            sensitivity.run(
                spec, out, backend="mujoco", progress=False, evaluator=_ishigami
            )
        assert sorted(p.name for p in out.iterdir()) == [".lock"]
    with rundir.Lock(str(out), "fit"):
        with pytest.raises(BioimpError, match="being written by another bioimp fit"):
            sensitivity.run(
                spec, out, backend="mujoco", progress=False, evaluator=_ishigami
            )


def test_a_refused_metric_is_reported_and_the_figures_still_drawn(tmp_path):
    """One failed sample makes the score infinite there; with max_diverged = 0 the score is
    refused, the other metrics analysed, and every figure drawn (the refused metric's panels
    say so)."""
    spec = sens_spec.load(_write(tmp_path, MORRIS))

    def one_failure(plan, chunk):
        m = _zero_metrics(plan, chunk)
        m["rmse"] = plan.values["pi"][chunk.ids] ** 2
        m["effort"] = plan.values["a"][chunk.ids]
        m["diverged"] = chunk.ids == 3
        return evaluate.rows(plan, chunk, m)

    meta = sensitivity.run(
        spec, tmp_path / "out", backend="mujoco", progress=False, evaluator=one_failure
    )
    assert meta["metrics"]["score"]["status"] == "refused"
    assert meta["metrics"]["rmse"]["status"] == "analysed"
    for name in ("morris.png", "heatmap.png", "tornado.png", "sensitivity.json"):
        assert (tmp_path / "out" / name).stat().st_size > 0, name


@pytest.mark.parametrize(
    "change, message",
    [
        (
            ('method = "morris"', ""),
            "method: required, one of morris, sobol, dgsm, local",
        ),
        (('method = "morris"', 'method = "fast"'), "method: 'fast' is not one of"),
        (("trajectories = 4", "trajectories = 4\nwalks = 3"), "morris: unknown key"),
        (
            ('method = "morris"', 'design = "grid"\nmethod = "morris"'),
            "design: a sensitivity spec's samples",
        ),
        (
            ('a = { range = [0.01, 0.2], scale = "log" }', "a = { values = [0.05] }"),
            "axes.a: a sensitivity parameter needs range",
        ),
        (
            ('metrics = ["rmse", "effort", "score"]', 'metrics = ["speed"]'),
            "metrics: unknown speed",
        ),
        (
            ("pi = { range = [0.8, 1.6] }", "pi = { range = [0.0, 1.6] }"),
            "axes.pi.range: 0 is not allowed",
        ),
        (
            ('metrics = ["rmse", "effort", "score"]', 'metrics = ["rmse", "rmse"]'),
            "metrics: rmse given more than once",
        ),
        (
            ("trajectories = 4", "trajectories = 4\nbootstrap = 1"),
            "morris.bootstrap: must be >= 2, got 1",
        ),
        (  # every resample is drawn at once: bounded by the memory it takes
            ("trajectories = 4", "trajectories = 4\nbootstrap = 1000000000"),
            r"morris.bootstrap: 1,000,000,000 resamples of 4 samples hold 59.6 GiB at once "
            r"per parameter; at most 16,777,216 here \(1 GiB\)",
        ),
    ],
)
def test_bad_studies_are_refused_by_name(tmp_path, change, message):
    with pytest.raises(BioimpError, match=message):
        sens_spec.load(_write(tmp_path, MORRIS.replace(*change)))


@pytest.mark.parametrize(
    "method, table",
    [
        ("sobol", "[sobol]\nbase_samples = 4194304"),
        ("dgsm", "[dgsm]\nbase_samples = 16777216"),
        ("morris", "[morris]\ntrajectories = 3000000"),
    ],
)
def test_a_study_too_large_is_refused_before_sampling(tmp_path, method, table):
    text = MORRIS.replace('method = "morris"', f'method = "{method}"')
    text = text.replace("[morris]\ntrajectories = 4", table)
    size = "trajectories" if method == "morris" else "base_samples"
    with pytest.raises(BioimpError, match=rf"{method}\.{size}: the study would run"):
        sens_spec.load(_write(tmp_path, text))


def test_sobol_needs_a_power_of_two(tmp_path):
    text = ISHIGAMI.replace("base_samples = 1024", "base_samples = 1000")
    with pytest.raises(BioimpError, match="sobol.base_samples: must be a power of 2"):
        sens_spec.load(_write(tmp_path, text))


LOCAL = f"""
name = "tiny_local"
task = '{SMALL_ARM_TASK}'
duration = 0.3
method = "local"
metrics = ["rmse", "effort", "score"]
[axes]
pi = {{ range = [0.8, 1.6] }}
"beta.scale" = {{ range = [0.25, 4.0], scale = "log" }}
"alpha.j3" = {{ range = [1.0, 40.0], scale = "log" }}
"model.mass_scale" = {{ range = [0.8, 1.25] }}
[fixed]
beta = [30.0, 30.0, 50.0]   # K leaves K_min early: beta has an effect
[score]
effort = 0.005
"""


def test_local_elasticities_match_central_differences(tmp_path):
    """Forward mode through the loop (float64) against central differences in log p of the
    same metrics: d log m / d log p to 1e-4 relative (1e-8 absolute for the near-zero ones)."""
    import jax
    import jax.numpy as jnp

    from bioimp.sensitivity import local

    spec = sens_spec.load(_write(tmp_path, LOCAL))
    with jax.enable_x64(True):
        model = tasks.get(SMALL_ARM_TASK).model()  # a fresh model: a float64 plant
        rows, nominal = local.elasticities(spec, jnp.float64, model)
        fn, _ = local.metric_function(spec, jnp.float64, model)
        fn = jax.jit(fn)
        theta = np.array([local.nominal_values(spec)[n] for n in spec.names])
        h = 1e-6  # at 1e-5 a clip that switches inside +-h (mass scale) costs 2e-4
        for i, name in enumerate(spec.names):
            up, down = theta.copy(), theta.copy()
            up[i] *= np.exp(h)
            down[i] *= np.exp(-h)
            m_up, m_down = fn(jnp.asarray(up)), fn(jnp.asarray(down))
            for metric in spec.metrics:
                fd = (float(m_up[metric]) - float(m_down[metric])) / (
                    2 * h * nominal[metric]
                )
                got = next(
                    r["value"]
                    for r in rows
                    if r["metric"] == metric and r["parameter"] == name
                )
                np.testing.assert_allclose(
                    got, fd, rtol=1e-4, atol=1e-8, err_msg=f"{metric} {name}"
                )
    for name in ("beta.scale", "model.mass_scale"):
        assert any(abs(r["value"]) > 1e-3 for r in rows if r["parameter"] == name)


def test_a_local_study_replaces_a_sampled_ones_samples_only_with_overwrite(tmp_path):
    """A local study takes no samples: into a directory with a sampled study's samples (even an
    unfinished one's) it needs --overwrite; and before it computes anything it is refused, the
    old study left whole, if those samples are being written or hold files a sweep did not
    write. (The replacement itself: `test_a_local_study_writes_its_indices`.)"""

    out = tmp_path / "out"
    sampled = sens_spec.load(_write(tmp_path, ISHIGAMI.replace("1024", "64")))
    sensitivity.run(sampled, out, backend="mujoco", progress=False, evaluator=_ishigami)
    local = sens_spec.load(_write(tmp_path, LOCAL, "l.toml"))
    with pytest.raises(BioimpError, match="holds a finished sensitivity study"):
        sensitivity.run(local, out, progress=False)
    before = sorted(p.name for p in out.iterdir())
    with rundir.Lock(str(out / "samples")):
        with pytest.raises(BioimpError, match="being written by another bioimp sweep"):
            sensitivity.run(local, out, progress=False, overwrite=True)
    (out / "samples" / "notes.txt").write_text("mine")
    with pytest.raises(BioimpError, match=r"samples also holds notes.txt"):
        sensitivity.run(local, out, progress=False, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == before
    (out / "samples" / "notes.txt").unlink()
    (
        out / "sensitivity.json"
    ).unlink()  # as a study stopped before its indices leaves it
    with pytest.raises(BioimpError, match="holds the samples of a sampled study"):
        sensitivity.run(local, out, progress=False)
    assert (out / "samples" / "sweep.json").exists()


def test_a_local_study_writes_its_indices(tmp_path, capsys):
    """`bioimp sensitivity` of a local study over a sampled one's directory: replaced with
    --overwrite, its elasticities written and plotted. 20 steps: the cost is the one
    forward-mode compile, and nothing here depends on the horizon."""
    out = tmp_path / "out"
    path = _write(tmp_path, LOCAL.replace("duration = 0.3", "duration = 0.01"))
    sampled = sens_spec.load(_write(tmp_path, ISHIGAMI.replace("1024", "64"), "i.toml"))
    sensitivity.run(sampled, out, backend="mujoco", progress=False, evaluator=_ishigami)
    argv = ["sensitivity", str(path), "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 2  # a finished sampled study is there
    assert cli.main([*argv, "--overwrite"]) == 0
    assert not (out / "samples").exists()  # the replaced study's samples went with it
    assert "rmse elasticity" in capsys.readouterr().out
    meta = json.loads((out / "sensitivity.json").read_text())
    assert meta["nominal_values"] == {
        "pi": 1.2,
        "beta.scale": 1.0,
        "alpha.j3": 4.0,
        "model.mass_scale": 1.0,
    }
    assert (out / "heatmap.png").stat().st_size > 0
    rows = pq.read_table(out / "indices.parquet").to_pylist()
    assert len(rows) == 3 * 4 and {r["index"] for r in rows} == {"elasticity"}
    bad = LOCAL.replace('"alpha.j3" = { range', '"task.tau" = { range')
    with pytest.raises(
        BioimpError, match="axes.task.tau: local elasticities are taken for gains"
    ):
        sensitivity.run(sens_spec.load(_write(tmp_path, bad, "b.toml")), tmp_path / "b")


DGSM_ISHIGAMI = """
name = "ishigami_dgsm"
task = "pouring"
duration = 0.01
method = "dgsm"
seed = 0
metrics = ["rmse"]
[axes]
pi = { range = [0.8, 1.6] }
"beta.scale" = { range = [0.25, 4.0] }
a = { range = [0.01, 0.2] }
[dgsm]
base_samples = 1024
bootstrap = 200
"""


def _ishigami_with_gradients(spec):
    """The Ishigami function of x = -pi + 2 pi u on the three axes' unit coordinates u, with
    its analytic derivatives d f / d u as the DGSM columns, in place of the simulator."""
    from bioimp.sensitivity import dgsm

    def evaluate_chunk(plan, chunk):
        u = [
            (plan.values[a.name][chunk.ids] - a.range[0]) / (a.range[1] - a.range[0])
            for a in spec.sweep.axes
        ]
        x1, x2, x3 = (-np.pi + 2 * np.pi * v for v in u)
        m = _zero_metrics(plan, chunk)
        m["rmse"] = np.sin(x1) + 7.0 * np.sin(x2) ** 2 + 0.1 * x3**4 * np.sin(x1)
        grads = (
            np.cos(x1) * (1 + 0.1 * x3**4),
            7.0 * np.sin(2 * x2),
            0.4 * x3**3 * np.sin(x1),
        )
        table = evaluate.rows(plan, chunk, m)
        for name, g in zip(spec.names, grads, strict=True):
            table = table.append_column(
                dgsm.column("rmse", name), pa.array(2 * np.pi * g)
            )
        return table

    return evaluate_chunk


def test_dgsm_through_the_study_path_gives_the_ishigami_functions_measures(tmp_path):
    """spec -> Sobol' points -> chunked evaluation with derivative columns -> the estimator:
    the analytic vi = E[(df/du_i)^2] of the Ishigami function (a = 7, b = 0.1) lie within the
    reported 95 % intervals, and each DGSM bound is at least the analytic ST."""
    spec = sens_spec.load(_write(tmp_path, DGSM_ISHIGAMI))
    assert len(spec.unit) == 1024
    sensitivity.run(
        spec, tmp_path / "out", progress=False, evaluator=_ishigami_with_gradients(spec)
    )
    table = pq.read_table(tmp_path / "out" / "indices.parquet").to_pylist()
    got = {(r["parameter"], r["index"]): (r["value"], r["conf"]) for r in table}
    a, b, w = 7.0, 0.1, (2 * np.pi) ** 2
    vi = (
        w * 0.5 * (1 + 2 * b * np.pi**4 / 5 + b**2 * np.pi**8 / 9),
        w * a**2 / 2,
        w * 8 * b**2 * np.pi**6 / 7,
    )
    for name, want, st in zip(spec.names, vi, ISHIGAMI_ST, strict=True):
        value, conf = got[(name, "vi")]
        assert abs(value - want) <= conf, (name, value, want, conf)
        assert got[(name, "dgsm")][0] >= st, name
    assert (tmp_path / "out" / "dgsm.png").stat().st_size > 0


DGSM_POURING = f"""
name = "tiny_dgsm"
task = '{SMALL_ARM_TASK}'
duration = 0.05
method = "dgsm"
metrics = ["rmse", "effort", "score"]
[axes]
"beta.scale" = {{ range = [0.25, 4.0], scale = "log" }}
a = {{ range = [0.01, 0.2] }}
"model.mass_scale" = {{ range = [0.8, 1.25] }}
"task.goal_offset.j2" = {{ range = [-0.2, 0.2] }}
"task.tau" = {{ range = [0.8, 1.25] }}
[fixed]
beta = [30.0, 30.0, 50.0]   # K leaves K_min early: beta has an effect
[dgsm]
base_samples = 2
bootstrap = 10
[score]
effort = 0.005
"""


@pytest.mark.parametrize("precision, tolerance", [("float32", 1e-2), ("float64", 1e-5)])
def test_dgsm_derivatives_match_central_differences_of_the_c_backend(
    tmp_path, precision, tolerance
):
    """The forward-mode derivatives a DGSM study writes (MJX in float32, or in float64 under
    JAX_ENABLE_X64; gains, a plant parameter, a goal offset and tau) against central
    differences in the unit coordinate of the same sweep points on the C backend (float64,
    h = 1e-4): within 1e-2 (float32) or 1e-5 (float64) of each metric's largest derivative."""
    import dataclasses

    import jax

    from bioimp.sensitivity import dgsm
    from bioimp.sweep import execute

    spec = sens_spec.load(_write(tmp_path, DGSM_POURING))
    with jax.enable_x64(precision == "float64"):
        meta = sensitivity.run(spec, tmp_path / "out", progress=False, plots=False)
    assert meta["environment"]["jax_precision"] == precision
    got = results.load(tmp_path / "out" / "samples").to_pylist()[: len(spec.unit)]
    axes, h = spec.sweep.axes, 1e-4
    points = {a.name: [] for a in axes}
    for row in got:
        for moved in axes:
            u = _unit(moved, row[moved.name])
            for sign in (1, -1):
                for a in axes:
                    value = row[a.name]
                    if a is moved:
                        value = _from_unit(a, u + sign * h)
                    points[a.name].append(value)
    n = len(points[axes[0].name])
    for (
        a
    ) in axes:  # the study's own points too: the horizon stretches with the largest tau
        points[a.name] += list(spec.sweep.points[a.name])
    fd_spec = dataclasses.replace(
        spec.sweep,
        points={k: np.asarray(v) for k, v in points.items()},
        samples=len(points[axes[0].name]),
        backend="mujoco",
        chunk_size=n,
        extra_columns=(),
    )
    with jax.enable_x64(
        precision == "float64"
    ):  # the DMP's reference is rolled out in JAX
        execute.run(fd_spec, tmp_path / "fd", backend="mujoco", progress=False)
    fd_rows = results.load(tmp_path / "fd").to_pylist()[:n]
    for metric in spec.metrics:
        auto = np.array([[r[dgsm.column(metric, a.name)] for a in axes] for r in got])
        values = np.array([r[metric] for r in fd_rows]).reshape(len(got), len(axes), 2)
        central = (values[..., 0] - values[..., 1]) / (2 * h)
        scale = np.max(np.abs(central))
        assert scale > 0
        np.testing.assert_allclose(
            auto, central, atol=tolerance * scale, err_msg=metric
        )


def _unit(axis, value):
    lo, hi = axis.range
    if axis.scale == "log":
        return np.log(value / lo) / np.log(hi / lo)
    return (value - lo) / (hi - lo)


def _from_unit(axis, u):
    lo, hi = axis.range
    if axis.scale == "log":
        return float(np.exp(np.log(lo) + u * np.log(hi / lo)))
    return lo + u * (hi - lo)


def test_a_dgsm_studys_derivative_columns_are_part_of_its_samples_identity(tmp_path):
    """The derivative columns depend on the metrics: a study resumed with other metrics must
    not verify the earlier chunks as its own (their rows lack the new columns)."""
    one = sens_spec.load(_write(tmp_path, DGSM_POURING))
    other = sens_spec.load(
        _write(
            tmp_path,
            DGSM_POURING.replace('["rmse", "effort", "score"]', '["rmse", "effort"]'),
            "b.toml",
        )
    )
    assert len(one.sweep.extra_columns) == len(one.metrics) * len(one.names) > 0
    assert one.sweep.hash("mjx") != other.sweep.hash("mjx")
    morris = sens_spec.load(_write(tmp_path, MORRIS, "m.toml"))
    assert morris.sweep.extra_columns == ()
    assert "extra_columns" not in morris.sweep.to_json()


@pytest.mark.parametrize("method", ["morris", "sobol"])
def test_bootstrap_intervals_repeat_for_every_seed_including_zero(method):
    """The same samples, outputs and seed give the same confidence intervals (SALib's Sobol
    estimator ignores a seed of 0, so the spec's seed reaches it shifted by one)."""
    from bioimp.sensitivity import methods

    names = ["pi", "a", "b"]
    settings = {"levels": 4, "trajectories": 10, "bootstrap": 50, "base_samples": 64,
                "second_order": False}  # fmt: skip
    u = methods.sample(method, names, settings, seed=0)
    y = np.sin(3 * u[:, 0]) + u[:, 1] ** 2 + 0.1 * u[:, 2]
    confs = [
        [r["conf"] for r in methods.analyze(method, names, settings, u, y, seed)]
        for seed in (0, 0, 1)
    ]
    assert confs[0] == confs[1]
    assert confs[0] != confs[2]


@pytest.mark.parametrize("text", [LOCAL, DGSM_ISHIGAMI])
@pytest.mark.parametrize("where", ["argument", "spec"])
def test_the_gradient_methods_refuse_the_c_backend_before_anything_runs(
    tmp_path, text, where
):
    """Elasticities and DGSM need a JAX backend's autodiff: the C backend, asked for by
    argument or in the spec, is refused rather than silently replaced, naming the JAX
    backends, and nothing is written."""
    out = tmp_path / "out"
    message = (
        "backend: .* come from autodiff through a JAX backend; .*use 'chain' or 'mjx'"
    )
    if where == "spec":  # refused as the spec loads
        text = text.replace('method = "', 'backend = "mujoco"\nmethod = "')
        with pytest.raises(BioimpError, match=message):
            sens_spec.load(_write(tmp_path, text))
    else:
        spec = sens_spec.load(_write(tmp_path, text))
        with pytest.raises(BioimpError, match=message):
            sensitivity.run(spec, out, backend="mujoco", progress=False)
    assert not out.exists()


def test_the_spec_copy_names_a_relative_task_file_absolutely(tmp_path):
    """OUT/spec.toml of a study whose task file is named relative to the spec points at that
    same file from wherever the copy lies (as a sweep's copy does)."""
    (tmp_path / "tasks").mkdir()
    (tmp_path / "specs").mkdir()
    (tmp_path / "tasks" / "hold.toml").write_text(
        "duration = 0.25\n[reference]\nposture = [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]\n"
        '[gains]\nbase = "sawing"\n'
    )
    text = MORRIS.replace('task = "pouring"', 'task = "../tasks/hold.toml"')
    spec = sens_spec.load(_write(tmp_path / "specs", text))

    def pi_squared(plan, chunk):
        m = _zero_metrics(plan, chunk)
        m["rmse"] = plan.values["pi"][chunk.ids] ** 2
        return evaluate.rows(plan, chunk, m)

    out = tmp_path / "out"
    sensitivity.run(spec, out, progress=False, plots=False, evaluator=pi_squared)
    copy = tomllib.loads((out / "spec.toml").read_text())
    assert copy["task"] == str(tmp_path / "tasks" / "hold.toml")
    assert sens_spec.load(out / "spec.toml").sweep.task == spec.sweep.task


def test_dgsm_refuses_a_force_weight_axis_and_names_the_methods_that_take_it(tmp_path):
    text = DGSM_POURING.replace(
        '"task.tau" = { range = [0.8, 1.25] }',
        '"task.payload_mass" = { range = [0.1, 1.0] }',
    )
    with pytest.raises(
        BioimpError,
        match=r'axes.task.payload_mass: DGSM .* method = "morris" or "sobol"',
    ):
        sens_spec.load(_write(tmp_path, text))


def test_a_bad_backend_from_code_leaves_a_finished_study_whole(tmp_path):
    """The backend is checked before the samples directory is accepted: a misspelt one with
    overwrite neither deletes the finished study nor leaves a manifest naming it."""
    spec = sens_spec.load(_write(tmp_path, ISHIGAMI.replace("1024", "64")))
    out = tmp_path / "out"
    sensitivity.run(spec, out, backend="mujoco", progress=False, evaluator=_ishigami)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(
        BioimpError, match="backend: 'MuJoCo' is not one of chain, mjx, mujoco"
    ):
        sensitivity.run(spec, out, backend="MuJoCo", overwrite=True, progress=False)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    fresh = tmp_path / "fresh"
    with pytest.raises(BioimpError, match="backend: 'bogus'"):
        sensitivity.run(spec, fresh, backend="bogus", progress=False)
    assert not fresh.exists()


def test_indices_come_only_from_the_studys_own_complete_samples(tmp_path):
    """`analyze` refuses the samples of another seed (same size, other values) and a table
    missing rows, saying which."""
    text = ISHIGAMI.replace("base_samples = 1024", "base_samples = 64")
    spec = sens_spec.load(_write(tmp_path, text))
    other = sens_spec.load(
        _write(tmp_path, text.replace("seed = 0", "seed = 7"), "o.toml")
    )
    out = tmp_path / "out"
    sensitivity.run(spec, out, backend="mujoco", progress=False, evaluator=_ishigami)
    table = results.load(out / "samples")
    rows, _ = sensitivity.analyze(spec, table)
    assert rows
    with pytest.raises(BioimpError, match="values of task.goal_offset.S0 are not this"):
        sensitivity.analyze(other, table)
    with pytest.raises(
        BioimpError, match="holds 10 rows, and this study has 327 samples"
    ):
        sensitivity.analyze(spec, table.slice(0, 10))


def test_failed_and_constant_metrics_are_named_as_such(tmp_path):
    """Saturated (not diverged) samples make the score infinite: counted as non-finite, not as
    diverged; a metric equal in every sample gets no indices (status constant), and a
    one-at-a-time point that failed is counted in its row. The figures still draw."""
    text = MORRIS.replace(
        'metrics = ["rmse", "effort", "score"]',
        'metrics = ["rmse", "max_abs_error", "score"]',
    ).replace('method = "morris"', 'method = "morris"\nmax_diverged = 0.5')
    spec = sens_spec.load(_write(tmp_path, text))
    n = len(spec.unit)

    def saturating(plan, chunk):
        m = _zero_metrics(plan, chunk)
        m["rmse"] = plan.values["pi"][chunk.ids] ** 2
        m["saturation"] = np.where(
            (chunk.ids < n) & (chunk.ids % 4 == 0), 1.0, 0.0
        )  # fails the score
        m["saturation"][chunk.ids == n + 2] = 1.0  # pi at its high end
        return evaluate.rows(plan, chunk, m)

    meta = sensitivity.run(
        spec, tmp_path / "out", backend="mujoco", progress=False, evaluator=saturating
    )
    report = meta["metrics"]
    assert (
        report["score"]["status"] == "analysed" and report["score"]["non_finite"] == 4
    )
    assert report["rmse"] == {"non_finite": 0, "samples": n, "status": "analysed"}
    assert report["max_abs_error"]["status"] == "constant"
    assert "the same value (0) in every sample" in report["max_abs_error"]["reason"]
    rows = meta["indices"].to_pylist()
    assert not [
        r for r in rows if r["metric"] == "max_abs_error" and r["index"] == "mu_star"
    ]
    high = [r for r in rows if r["metric"] == "score" and r["index"] == "oat_high"]
    assert [r["non_finite"] for r in high] == [1, 0, 0]
    for name in ("morris.png", "heatmap.png", "tornado.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0, name


def test_the_study_hash_holds_the_backend_and_the_precision(tmp_path):
    import jax

    spec = sens_spec.load(_write(tmp_path, MORRIS))
    with jax.enable_x64(True):
        x64 = spec.hash("mjx")
    assert len({spec.hash("mjx"), spec.hash("mujoco"), x64}) == 3
    assert spec.hash("mujoco") == spec.hash("mujoco")


def test_a_local_studys_ranges_must_hold_the_nominal_point(tmp_path):
    with pytest.raises(
        BioimpError,
        match=r"axes.pi.range: \[5, 6\] does not hold the nominal value 1.2",
    ):
        sens_spec.load(
            _write(
                tmp_path,
                LOCAL.replace(
                    "pi = { range = [0.8, 1.6] }", "pi = { range = [5.0, 6.0] }"
                ),
            )
        )
    with pytest.raises(
        BioimpError, match="axes.task.tau: local elasticities are taken"
    ):
        sens_spec.load(
            _write(
                tmp_path,
                LOCAL.replace(
                    '"model.mass_scale" = { range = [0.8, 1.25] }',
                    '"task.tau" = { range = [0.8, 1.25] }',
                ),
            )
        )


def test_the_heatmap_names_why_a_metric_column_is_empty(tmp_path, monkeypatch):
    """A metric whose indices are all NaN though it was analysed (a local study at a nominal
    value of 0) is labelled "no finite index"; a refused one carries its report's status; one
    the report does not know says "no indices"; a metric with indices is not marked."""
    import types

    from bioimp.sensitivity import plots

    texts = []

    def keep_texts(fig, path, dpi=110):
        texts.extend(t.get_text() for t in fig.axes[0].texts)
        plots.figures.close(fig)
        return path

    monkeypatch.setattr(plots.figures, "save", keep_texts)
    names = ["pi", "a"]
    columns = {"metric": [], "parameter": [], "index": [], "value": [], "conf": []}
    for metric, values in [("rmse", [0.5, -0.2]), ("effort", [np.nan, np.nan])]:
        for name, value in zip(names, values, strict=True):
            for key, item in zip(
                columns, (metric, name, "elasticity", value, None), strict=True
            ):
                columns[key].append(item)
    columns["metric"] += ["saturation", "jerk"]
    columns["parameter"] += ["pi", "pi"]
    columns["index"] += ["sigma", "sigma"]  # rows of another index: no elasticity
    columns["value"] += [1.0, 1.0]
    columns["conf"] += [None, None]
    spec = types.SimpleNamespace(
        method="local", names=names, sweep=types.SimpleNamespace(name="study")
    )
    report = {
        "rmse": {"status": "analysed"},
        "effort": {"status": "analysed"},
        "saturation": {"status": "constant"},
    }
    plots.heatmap(spec, pa.table(columns), str(tmp_path / "heatmap.png"), report)
    labels = [t for t in texts if t.startswith("not analysed")]
    assert sorted(labels) == sorted(
        [
            "not analysed\n(no finite index)",
            "not analysed\n(constant)",
            "not analysed\n(no indices)",
        ]
    )
    assert "0.50" in texts and "-0.20" in texts  # the analysed metric's cells
