"""Gain fitting (`bioimp.fit`, `bioimp fit`): bounds, specs refused by name, a tiny fit end to end."""

import dataclasses
import json
import os
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

import bioimp
from bioimp import _fields as fields
from bioimp import cli, params
from bioimp.errors import BioimpError
from bioimp.fit import bounds, loss, make_optimizer, run
from bioimp.fit import problem as fit_problem
from bioimp.fit import spec as fit_spec
from bioimp.sweep import spec as sweep_spec

from .conftest import SMALL_ARM_TASK

# one worker under -n: several fits compile the same programs (the tiny problem's reverse-mode
# step, its float64 evaluations), which then come from that process's compilation cache
pytestmark = pytest.mark.xdist_group("fit")

JOINTS = ("S0", "S1", "E0", "E1", "W0", "W1", "W2")

# 2 starts x 3 iterations x 200 steps of the pouring task: one gradient compile, then seconds
TINY = """
name = "tiny_fit"
task = "pouring"
duration = 0.1
starts = 2
iterations = 3
seed = 1
[parameters]
"alpha.S0" = { bounds = [1.0, 20.0], init = 5.0 }
"beta.S0" = { bounds = [0.05, 5.0] }
pi = { bounds = [0.5, 3.0], init = 1.2, scale = "linear" }
[loss]
effort = 0.005
[optimizer]
name = "adam"
learning_rate = 0.2
clip = 5.0
"""
# the same fit on the small arm (`SMALL_ARM_TASK`, joints j1-j3), for the tests that compile and
# run its gradient (its compile smaller than the pouring task's): j3's K stays at K_min over
# 0.1 s, as S0's does in pouring
SMALL = (
    TINY.replace('task = "pouring"', f"task = '{SMALL_ARM_TASK}'")
    .replace('"alpha.S0"', '"alpha.j3"')
    .replace('"beta.S0"', '"beta.j3"')
)


def _write(tmp_path, text, name="f.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("scale, lo, hi", [("log", 0.05, 5.0), ("linear", -2.0, 3.0)])
def test_the_unconstrained_map_stays_in_the_bounds_and_inverts(scale, lo, hi):
    p = bounds.FitParam(
        params.parse("u_init.W2" if lo < 0 else "beta.W2", JOINTS), lo, hi, scale
    )
    values = bounds.random_values([p], 200, seed=0)
    assert values.min() >= lo and values.max() <= hi
    back = np.asarray(bounds.to_values([p], bounds.to_z([p], values)))
    np.testing.assert_allclose(back, values, rtol=1e-4)
    extreme = np.asarray(bounds.to_values([p], np.array([[-1e3], [1e3]], np.float32)))
    assert lo <= extreme.min() and extreme.max() <= hi


def test_loss_is_the_sweep_score_by_default():
    w = loss.weights({"effort": 0.005})
    m = {"rmse": np.array([0.1]), "effort": np.array([2.0])}
    np.testing.assert_allclose(loss.of(m, w, np), 0.1 + 0.005 * 2.0)


@pytest.mark.parametrize(
    "change, message",
    [
        (('"alpha.S0"', '"zeta"'), "parameters.zeta: 'zeta' is not a gain"),
        (
            ("init = 5.0", "init = 50.0"),
            r"parameters.alpha.S0.init: 50 is outside the bounds",
        ),
        (
            ("[1.0, 20.0]", "[20.0, 1.0]"),
            r"parameters.alpha.S0.bounds: needs finite lo < hi",
        ),
        (
            ("[0.05, 5.0]", "[0.0, 5.0]"),
            r"parameters.beta.S0.bounds: a log scale needs lo > 0",
        ),
        (("iterations = 3", "iterations = 0"), "iterations: must be >= 1"),
        (
            ('name = "adam"', 'name = "adamm"'),
            "optimizer.name: 'adamm' is not an optax",
        ),
        (
            ("learning_rate = 0.2", "learning_rate = 0.2\nmomentum = 1"),
            "optimizer: adam",
        ),
        (
            ("duration = 0.1", 'duration = 0.1\ninit = "nowhere"'),
            "init: .* is not a sweep",
        ),
        (("pi = {", '"task.tau" = {'), "parameters.task.tau: only gains are fitted"),
        (
            ("effort = 0.005", "effort = -1"),
            "loss.effort: must be a finite number >= 0",
        ),
        (("starts = 2", "starts = 0"), r"starts: must be in \[1,"),
        (
            ('"beta.S0" = {', "alpha = {"),
            "parameters.alpha: sets alpha of joint S0, which parameters.alpha.S0 sets",
        ),
        (("[loss]", "[fixed]\npi = 1.0\n[loss]"), "parameters.pi: replaces fixed.pi"),
        (
            ("learning_rate = 0.2", 'learning_rate = "0.2"'),
            "optimizer.learning_rate: must be a number",
        ),
        (
            ("learning_rate = 0.2", "learning_rate = -0.2"),
            "optimizer.learning_rate: must be > 0",
        ),
        (("effort = 0.005", "effort = inf"), "loss.effort: must be a finite number"),
        # optax builds these and runs them; each means another algorithm than asked for
        (
            ("learning_rate = 0.2", "learning_rate = 0.2\neps = -1.0"),
            r"optimizer.eps: adam's eps must be in \[0, inf\), got -1.0",
        ),
        (
            ("learning_rate = 0.2", "learning_rate = 0.2\nb1 = 5.0"),
            r"optimizer.b1: adam's b1 must be in \[0, 1\), got 5.0",
        ),
        (
            ("learning_rate = 0.2", "learning_rate = 0.2\nb2 = nan"),
            "optimizer.b2: must be finite",
        ),
        (  # negative only from step 2 on: inside the run's 3 iterations
            (
                "learning_rate = 0.2",
                "schedule = { name = 'linear_schedule', init_value = 0.2, "
                "end_value = -0.2, transition_steps = 3 }",
            ),
            r"optimizer.schedule: its learning rate is -0.0666667 at step 2; it must be >= 0 "
            "at every step of the run",
        ),
        (
            ("duration = 0.1", "duration = 100.0"),
            r"duration: 100 s is longer than the task",
        ),
    ],
)
def test_bad_fit_specs_are_refused_by_name(tmp_path, change, message):
    with pytest.raises(BioimpError, match=message):
        fit_spec.load(_write(tmp_path, TINY.replace(*change)))


def _tiny_sweep(tmp_path, name, body, stop_after=None, overwrite=False):
    """A few configurations of 0.01 s on the C engine (no compile): a sweep to start from."""
    from bioimp.sweep import execute

    path = _write(tmp_path, f'name = "{name}"\nduration = 0.01\n{body}', f"{name}.toml")
    out = tmp_path / name
    execute.run(
        sweep_spec.load(path),
        out,
        backend="mujoco",
        progress=False,
        stop_after=stop_after,
        chunk_size=2,
        overwrite=overwrite,
    )
    return out


def test_a_fit_starts_from_a_finished_sweep_of_its_task_or_says_why_not(tmp_path):
    """``init = DIR``: the starts are the sweep's best rows for the parameters it swept (the
    others random); a sweep not finished, of another task, or sweeping none of the fitted
    parameters is refused by name before anything runs."""
    from bioimp.sweep import results

    pouring = 'task = "pouring"\n[axes]\npi = { values = [0.6, 0.9, 1.5, 2.5] }\n'
    done = _tiny_sweep(tmp_path, "done", pouring)
    with_init = TINY.replace("duration = 0.1", f'duration = 0.1\ninit = "{done}"')
    # pi's own init and the sweep's rows would both set it: refused
    with pytest.raises(BioimpError, match="parameters.pi.init: the init sweep in"):
        fit_spec.load(_write(tmp_path, with_init))
    fit = with_init.replace(
        "pi = { bounds = [0.5, 3.0], init = 1.2,", "pi = { bounds = [0.5, 3.0],"
    )
    spec = fit_spec.load(_write(tmp_path, fit))
    # an unswept parameter's init still sets the first start
    assert fit_spec.initial_values(spec)[0, 0] == 5.0
    assert fit_spec.clamped_starts(spec) == {}
    narrow = fit_spec.load(
        _write(
            tmp_path,
            fit.replace("bounds = [0.5, 3.0]", "bounds = [0.5, 0.55]"),
            "n.toml",
        )
    )
    assert fit_spec.clamped_starts(narrow) == {
        "pi": 2
    }  # the fit says so before it runs
    assert np.all(fit_spec.initial_values(narrow)[:, 2] < 0.55)
    assert fit_spec.seeded_starts(spec) == {
        "sweep": str(done),
        "parameters": ["pi"],
        "starts": 2,
    }
    values = fit_spec.initial_values(spec)
    best = results.best(results.load(done), spec.starts)["pi"].to_numpy()
    np.testing.assert_array_equal(values[:, 2], np.clip(best, 0.5, 3.0))
    assert values[0, 2] != values[1, 2]  # two different rows, not one value repeated
    # OUT/spec.toml (as the fit writes it) names the sweep absolutely: it loads from anywhere
    (tmp_path / "elsewhere").mkdir()
    relative = fit.replace(f'init = "{done}"', 'init = "done"')
    spec = fit_spec.load(_write(tmp_path, relative))
    copy = fields.spec_copy(relative, {"task": spec.task, "init": spec.init})
    moved = fit_spec.load(_write(tmp_path / "elsewhere", copy, "spec.toml"))
    assert moved.init == spec.init == str(done) and moved.hash() == spec.hash()
    # the sweep replaced by another (another seed of its design, say) is another fit: its
    # checkpoint is not resumed from
    _tiny_sweep(
        tmp_path, "done", pouring.replace("0.6, 0.9", "0.7, 0.9"), overwrite=True
    )
    assert fit_spec.load(_write(tmp_path, relative)).hash() != spec.hash()

    partial = _tiny_sweep(tmp_path, "partial", pouring, stop_after=1)
    saw = _tiny_sweep(
        tmp_path, "saw", 'task = "sawing"\n[axes]\npi = { values = [1.0, 2.0] }\n'
    )
    other = _tiny_sweep(
        tmp_path, "other", 'task = "pouring"\n[axes]\na = { values = [0.04, 0.06] }\n'
    )
    for out, message in (
        (partial, "init: the sweep in .* is 'partial' \\(2 of 4 configurations\\)"),
        (saw, "init: the sweep in .* ran task 'sawing', not 'pouring'"),
        (other, "init: the sweep in .* swept a, none of the parameters fitted"),
    ):
        text = TINY.replace("duration = 0.1", f'duration = 0.1\ninit = "{out}"')
        with pytest.raises(BioimpError, match=message):
            fit_spec.load(_write(tmp_path, text))


def test_a_schedule_is_checked_over_the_run_it_serves():
    """A rate that turns negative only after the run's last step is the run's business; one
    that turns negative before it is refused, however late."""
    late = {
        "name": "linear_schedule",
        "init_value": 0.1,
        "end_value": -0.1,
        "transition_steps": 4000,
    }
    make_optimizer("adam", {}, schedule=late, iterations=2000)  # >= 0 up to step 1999
    with pytest.raises(BioimpError, match="at step 2001"):
        make_optimizer("adam", {}, schedule=late, iterations=3000)


def test_make_optimizer_takes_any_optax_optimizer_and_a_schedule():
    make_optimizer("sgd", {"learning_rate": 0.1, "momentum": 0.9})
    make_optimizer(
        "adamw",
        {},
        schedule={
            "name": "cosine_decay_schedule",
            "init_value": 0.1,
            "decay_steps": 10,
        },
    )
    with pytest.raises(BioimpError, match="optimizer.schedule.name"):
        make_optimizer("adam", {}, schedule={"name": "adam"})
    # a schedule that ascends, one optax refuses, one not a table, one beside a rate
    ascending = {"name": "constant_schedule", "value": -0.5}
    with pytest.raises(BioimpError, match="learning rate is -0.5 at step 0"):
        make_optimizer("adam", {}, schedule=ascending)
    no_steps = {"name": "cosine_decay_schedule", "init_value": 0.1, "decay_steps": 0}
    with pytest.raises(BioimpError, match="optimizer.schedule: .*positive decay_steps"):
        make_optimizer("adam", {}, schedule=no_steps)
    with pytest.raises(BioimpError, match="optimizer.schedule: must be a table"):
        make_optimizer("adam", {}, schedule="cosine_decay_schedule")
    with pytest.raises(BioimpError, match="learning_rate or schedule, not both"):
        make_optimizer("adam", {"learning_rate": 0.1}, schedule=ascending)
    # an optimiser whose update needs a line search's value function is refused when made,
    # not on the fit's first step
    with pytest.raises(
        BioimpError, match="optimizer: adam: "
    ):  # not blamed on a line search
        make_optimizer("adam", {"learning_rate": "0.1"})
    for name in ("lbfgs", "polyak_sgd"):
        with pytest.raises(
            BioimpError, match=f"optax.{name} needs more than the gradient"
        ):
            make_optimizer(name, {})


@pytest.mark.parametrize(
    "parameters, message",
    [
        (
            {"k_min": {"bounds": [250, 300]}},
            r"parameters.k_min: the corner \(k_min = 300\)",
        ),
        (
            {"k_max": {"bounds": [1, 300]}},
            r"parameters.k_max: the corner \(k_max = 1\)",
        ),
        ({"k_min.scale": {"bounds": [0.5, 200]}}, "k_min must be <= gains.k_max"),
        (
            {"k_init.W2": {"bounds": [1, 100]}, "k_min.W2": {"bounds": [1, 50]}},
            r"k_init.W2 = 1, k_min.W2 = 50\) gives k_init = 1 for joint W2",
        ),
        (
            {"k_init.W2": {"bounds": [1, 250]}, "k_min.W2": {"bounds": [0.5, 1]}},
            r"k_init.W2 = 250, k_min.W2 = 1\) gives k_init = 250",
        ),
    ],
)
def test_bounds_whose_corners_break_the_laws_cross_field_rules_are_refused(
    parameters, message
):
    """K_min <= K_max and K_min <= k_init <= K_max must hold everywhere inside the bounds;
    before the fit runs, not in the gains it ends with."""
    spec = fit_spec.from_dict(
        {"task": "pouring", "duration": 0.005, "starts": 1, "parameters": parameters}
    )
    with pytest.raises(BioimpError, match=message):
        run.problem_of(spec)
    inside = {"k_min": {"bounds": [1, 100]}, "k_init.W2": {"bounds": [100, 200]}}
    run.problem_of(fit_spec.from_dict({"task": "pouring", "parameters": inside}))


def test_a_problem_built_in_python_takes_partial_weights_and_checks_its_starts():
    """`fit.Problem` fills in the loss terms left out (as a spec's [loss] does), and `fit.fit`
    refuses starts of the wrong shape, non-finite, or outside the bounds before it compiles."""
    from bioimp import fit

    spec = fit_spec.from_dict(
        {
            "task": "pouring",
            "duration": 0.005,
            "parameters": {"pi": {"bounds": [0.5, 3]}},
        }
    )
    problem = fit.Problem(
        spec.loaded_task, spec.parameters, {}, {"tracking": 1.0, "effort": 0.005}, 10
    )
    assert problem.weights == loss.weights({"tracking": 1.0, "effort": 0.005})
    with pytest.raises(BioimpError, match="loss: unknown term"):
        fit.Problem(spec.loaded_task, spec.parameters, {}, {"speed": 1.0}, 10)
    numpy_weights = {"tracking": np.float32(1.0), "effort": np.int64(0)}
    got = fit.Problem(spec.loaded_task, spec.parameters, {}, numpy_weights, 10).weights
    assert got["tracking"] == 1.0 and type(got["tracking"]) is float
    for init, message in (
        ([[1.2, 1.0]], r"init: must have shape \(starts, 1\)"),
        ([1.2], r"init: must have shape \(starts, 1\)"),
        ([[10.0]], r"init: start 0 has pi = 10, outside its bounds \[0.5, 3\]"),
        ([[1.0], [np.nan]], "init: start 1 has pi = nan"),
        ([["a"]], "init: must be an"),
    ):
        with pytest.raises(BioimpError, match=message):
            fit.fit(problem, init, iterations=1)
    with pytest.raises(BioimpError, match="iterations: must be a positive integer"):
        fit.fit(problem, [[1.0]], iterations=np.int64(0))


def test_a_tiny_fit_end_to_end(tmp_path, capsys):
    """The CLI: the loss falls, every file is written, the fitted gains load back as a sweep's
    [fixed], every number reported is re-evaluated on MJX and on the C engine in float64, and
    the parameter whose joint stays at K_min is reported as having no gradient. With no
    compilation cache set, the fit compiles into $BIOIMP_CACHE_DIR's, as a sweep does."""
    path = _write(tmp_path, SMALL)
    out = tmp_path / "out"
    tests_cache = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert cli.main(["fit", str(path), "--out", str(out), "--no-progress"]) == 0
        assert jax.config.jax_compilation_cache_dir == os.environ["BIOIMP_CACHE_DIR"]
    finally:
        jax.config.update("jax_compilation_cache_dir", tests_cache)
    text = capsys.readouterr().out
    assert "fitted: loss" in text and "configuration-steps of gradient/s" in text
    for name in (
        "fit.json",
        "fitted.toml",
        "history.parquet",
        "loss.png",
        "before.png",
        "after.png",
        "spec.toml",
    ):
        assert (out / name).stat().st_size > 0, name
    assert not (out / "checkpoint.npz").exists()  # a finished fit keeps no checkpoint
    meta = json.loads((out / "fit.json").read_text())
    assert meta["loss"]["fitted"] <= meta["loss"]["initial"]
    assert meta["backend"] == bioimp.sim.jax_backend()  # chain on a GPU, MJX on a CPU
    for label in ("initial", "fitted"):
        fitted_on = meta["evaluation"][label][meta["backend"]]
        c = meta["evaluation"][label]["mujoco"]
        np.testing.assert_allclose(
            fitted_on["loss"], c["loss"], rtol=1e-3
        )  # float32 vs float64
    np.testing.assert_allclose(
        meta["evaluation"]["fitted"][meta["backend"]]["loss"],
        meta["loss"]["fitted"],
        rtol=1e-5,
    )
    assert meta["no_gradient"] == ["beta.j3"]  # j3's K stays at K_min over 0.1 s
    history = pq.read_table(out / "history.parquet")
    assert history.num_rows == 2 * meta["iterations"]
    # the two losses reported are the fit's own: the best start's at iteration 0, its best
    first = [
        r["loss"]
        for r in history.to_pylist()
        if r["iteration"] == 0 and r["start"] == meta["best_start"]
    ]
    assert meta["loss"]["initial"] == first[0]
    assert meta["iterations_this_run"] == meta["iterations"]
    assert {"loss", "alpha.j3", "grad.alpha.j3", "grad_norm", "rmse"} <= set(
        history.column_names
    )
    fitted = tomllib.loads((out / "fitted.toml").read_text())["fixed"]
    assert set(fitted) == {"alpha", "beta", "pi"} and len(fitted["alpha"]) == 3
    assert fitted["alpha"][2] == pytest.approx(
        meta["fitted_values"]["alpha.j3"], rel=1e-6
    )
    swept = _write(
        tmp_path,
        f"task = '{SMALL_ARM_TASK}'\nduration = 0.1\n[fixed]\n"
        + (out / "fitted.toml").read_text().split("[fixed]\n", 1)[1]
        + "[axes]\na = { values = [0.05] }\n",
        "sweep.toml",
    )
    assert sweep_spec.load(swept).fixed["pi"] == pytest.approx(fitted["pi"])
    # the directory rules: a second run is refused unless --overwrite, and only then replaced
    assert cli.main(["fit", str(path), "--out", str(out), "--no-progress"]) == 2
    (out / "notes.txt").write_text("mine")
    assert cli.main(["fit", str(path), "--out", str(out), "--overwrite"]) == 2
    assert (out / "notes.txt").read_text() == "mine"
    assert "not write" in capsys.readouterr().err
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "data.csv").write_text("1")
    assert cli.main(["fit", str(path), "--out", str(other)]) == 2
    assert os.listdir(other) == ["data.csv"]


def test_a_resumed_fit_gives_what_an_unbroken_one_gives(tmp_path, tiny_problem):
    """The loop's state after iteration 1, resumed for iterations 2-3: the same values, losses
    and history as three iterations in one go (one compiled step serves both runs)."""
    from bioimp.fit import optimize, run

    spec, problem = tiny_problem
    init = fit_spec.initial_values(spec)
    opt = lambda: make_optimizer("adam", {"learning_rate": 0.2})
    states = []
    whole = optimize.fit(
        problem, init, iterations=3, optimizer=opt(), checkpoint=states.append
    )
    assert [s["iteration"] for s in states] == [1, 2, 3]
    resumed = optimize.fit(
        problem, init, iterations=3, optimizer=opt(), resume=states[0]
    )
    np.testing.assert_array_equal(resumed.values, whole.values)
    np.testing.assert_array_equal(resumed.losses, whole.losses)
    untimed = lambda h: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in h]
    assert untimed(resumed.history) == untimed(whole.history)
    assert resumed.iterations == 3
    elapsed = [r["elapsed_s"] for r in resumed.history]
    assert elapsed == sorted(elapsed) and elapsed[-1] > states[0]["elapsed_s"]
    assert (
        resumed.config_steps == 2 * 2 * problem.n_steps
    )  # two iterations computed here
    # a saved state of another spec is refused, a damaged one is said and dropped
    path = tmp_path / "checkpoint.npz"
    run._write_checkpoint(str(path), spec, states[0])
    # the file round-trips the state exactly (the same arrays, the same history)
    back = run._read_checkpoint(str(path), spec, print, shape=np.shape(init))
    assert len(back["history"]) == len(states[0]["history"])
    for got, want in zip(back["history"], states[0]["history"], strict=True):
        assert list(got) == list(want)
        for name in want:
            np.testing.assert_array_equal(got[name], want[name])
            assert got[name].dtype == want[name].dtype
    for key in ("z", "best_loss", "best_values"):
        np.testing.assert_array_equal(back[key], states[0][key])
    for a, b in zip(back["opt_state"], states[0]["opt_state"], strict=True):
        np.testing.assert_array_equal(a, b)
    assert back["frozen"] == states[0]["frozen"] and back["since"] == states[0]["since"]
    resumed_from_disk = optimize.fit(
        problem, init, iterations=3, optimizer=opt(), resume=back
    )
    np.testing.assert_array_equal(resumed_from_disk.values, whole.values)
    assert run._read_checkpoint(str(path), spec, print)["iteration"] == 1
    other = fit_spec.load(
        _write(tmp_path, SMALL.replace("seed = 1", "seed = 2"), "o.toml")
    )
    with pytest.raises(BioimpError, match="interrupted fit of another spec"):
        run._read_checkpoint(str(path), other, print)
    # nor is one of the other precision: its values and optimiser state are float32
    import jax

    with (
        jax.enable_x64(True),
        pytest.raises(
            BioimpError, match="interrupted fit in float32, and JAX runs in float64"
        ),
    ):
        run._read_checkpoint(str(path), spec, print)
    with jax.enable_x64(True):
        x64_hash = spec.hash()
    assert x64_hash != spec.hash()  # a float32 hash has no precision entry
    path.write_bytes(path.read_bytes()[:-40])
    assert run._read_checkpoint(str(path), spec, print) is None and not path.exists()


@pytest.fixture(scope="module")
def tiny_problem(tmp_path_factory):
    """The small arm's tiny spec (`SMALL`) and its problem, shared: its reverse-mode step is traced once for the
    tests that run it in this process (tracing the loop's gradient takes seconds)."""
    from bioimp.fit import run

    spec = fit_spec.load(_write(tmp_path_factory.mktemp("fit"), SMALL))
    return spec, run.problem_of(spec)


def test_a_later_fit_of_the_same_problem_reads_its_step_back_untraced(
    tiny_problem, monkeypatch
):
    """A fit keeps its compiled step on disk (with the tests' compilation cache set): a
    later process's fit of the same problem runs it to the same values without tracing the
    loop. The step's identity leaves out what the step does not depend on (the starting
    values, the optimiser, the iterations, the name) and follows what it does (a bound, a
    truncation, a task gain)."""
    from bioimp.fit import run

    spec, problem = tiny_problem
    z = jnp.asarray(
        bounds.to_z(problem.fit_params, fit_spec.initial_values(spec)), jnp.float32
    )
    first = problem.step(z)
    later = run.problem_of(spec)  # as a new process builds it

    def no_trace(*args, **kwargs):
        raise AssertionError("the loop was traced")

    with monkeypatch.context() as patched:
        patched.setattr(fit_problem.sim, "simulate", no_trace)
        again = later.step(z)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    identity = lambda text: fit_problem._step_identity(
        run.problem_of(fit_spec.from_dict(tomllib.loads(text)))
    )
    ours = fit_problem._step_identity(problem)
    other = SMALL.replace("learning_rate = 0.2", "learning_rate = 0.05")
    other = other.replace("iterations = 3", "iterations = 7").replace(
        "seed = 1", "seed = 4"
    )
    assert identity(other.replace('name = "tiny_fit"', 'name = "b"')) == ours
    assert identity(SMALL.replace("[1.0, 20.0]", "[1.0, 25.0]")) != ours
    assert identity(SMALL.replace("[loss]", "[fixed]\ndelta = 0.01\n[loss]")) != ours
    cut = dataclasses.replace(problem, truncate_every=50)
    assert fit_problem._step_identity(cut) != ours


def test_the_loop_compiles_its_update_once(tiny_problem):
    """The optimiser's update takes the starts fresh at the first iteration and as its own
    outputs after: it compiles once, not once for each (committed and uncommitted arrays), and
    in a thread of its own while the step compiles, for the step's outputs as they come (the
    update's first call finds it compiled)."""
    import threading

    from bioimp.fit import optimize

    spec, problem = tiny_problem
    compiled = []

    def listen(name, secs, **kwargs):
        if name.endswith("backend_compile_duration") and "apply" in str(
            kwargs.get("fun_name")
        ):
            compiled.append(threading.current_thread().name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        optimize.fit(problem, fit_spec.initial_values(spec), iterations=3)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiled == ["bioimp-update"]


def _frozen_problem(tmp_path, losses_of, text=TINY):
    """The tiny problem (or ``text``'s) with its compiled step replaced by ``losses_of(iteration)
    -> (S,)``: the fit loop's bookkeeping without a simulation."""
    import jax.numpy as jnp

    from bioimp.fit import run

    problem = run.problem_of(fit_spec.load(_write(tmp_path, text)))
    calls = []

    def step(z):
        per_start = jnp.asarray(losses_of(len(calls)), z.dtype)
        calls.append(1)
        grad = jnp.where(jnp.isfinite(per_start)[:, None], jnp.ones_like(z), jnp.nan)
        m = {
            k: jnp.zeros(len(z))
            for k in ("rmse", "effort", "max_abs_error", "saturation")
        }
        values = bounds.to_values(problem.fit_params, z)
        return (jnp.sum(per_start), (per_start, m, values)), grad

    problem.__dict__["step"] = step  # the cached compiled step, replaced
    return problem


def test_a_loss_not_finite_at_the_start_for_every_start_is_a_named_error(tmp_path):
    from bioimp.fit import optimize

    problem = _frozen_problem(tmp_path, lambda it: [np.nan, np.inf])
    init = np.array([[5.0, 0.3, 1.2], [6.0, 0.4, 1.0]])
    with pytest.raises(BioimpError, match="not finite at the start for every start"):
        optimize.fit(problem, init, iterations=3)


def test_a_start_that_goes_non_finite_is_frozen_and_never_updated(tmp_path):
    from bioimp.fit import optimize

    problem = _frozen_problem(
        tmp_path, lambda it: [1.0 / (it + 1), np.nan if it >= 1 else 0.5]
    )
    init = np.array([[5.0, 0.3, 1.2], [6.0, 0.4, 1.0]])
    result = optimize.fit(problem, init, iterations=4)
    assert result.frozen == {1: 1}
    rows = [r for r in result.history if r["start"] == 1]
    assert [r["frozen"] for r in rows] == [False, True, True, True]
    # its best values are those of iteration 0, and it was not moved after it froze
    np.testing.assert_allclose(result.values[1], init[1], rtol=1e-6)
    assert {r["alpha.S0"] for r in rows[1:]} == {rows[1]["alpha.S0"]}
    assert result.losses[1] == 0.5 and result.best == 0


def test_a_stop_whose_exception_python_dropped_still_stops_the_fit(tmp_path):
    """A Ctrl-C lost in a callback whose exceptions Python ignores (`bioimp.errors`) stops
    the fit loop at the next iteration: the checkpoint holds the last finished one."""
    from bioimp import errors
    from bioimp.fit import optimize

    problem = _frozen_problem(tmp_path, lambda it: [1.0 / (it + 1), 0.5])
    init = np.array([[5.0, 0.3, 1.2], [6.0, 0.4, 1.0]])
    states = []

    def checkpoint(state):
        states.append(state)
        if state["iteration"] == 2:
            try:
                errors.request_stop()
            except KeyboardInterrupt:
                pass  # dropped, as such a callback drops it

    try:
        with pytest.raises(KeyboardInterrupt):
            optimize.fit(problem, init, iterations=5, checkpoint=checkpoint)
    finally:
        errors.clear_stop()
    assert [s["iteration"] for s in states] == [1, 2]
    assert optimize.fit(problem, init, iterations=2).iterations == 2  # cleared


@pytest.fixture(scope="module")
def tiny_gradients(tiny_problem):
    """The tiny problem (200 steps): its z, and the reverse-mode gradient and losses. It is the
    program `test_a_tiny_fit_end_to_end` compiles, so in the same process (the module's
    xdist_group) it comes from the compilation cache."""
    import jax.numpy as jnp

    spec, problem = tiny_problem
    z = jnp.asarray(
        bounds.to_z(problem.fit_params, fit_spec.initial_values(spec)), jnp.float32
    )
    (_, (per_start, _, _)), grad = problem.step(z)
    return problem, z, np.asarray(per_start), np.asarray(grad)


# the losses of two compiled programs over the same float32 rollout (forward- against reverse-
# mode, truncated against whole): XLA may fuse and round them differently (one ulp seen on an AMD
# EPYC host); 16 ulps leave room for a few of the 200 steps to round the other way
F32_LOSS_RTOL = 16 * np.finfo(np.float32).eps


def test_forward_mode_gives_the_reverse_mode_gradient(tiny_gradients):
    """`gradient = "forward"` (one jvp per parameter) against reverse mode, float32: the same
    losses and the same gradient, each to float32 rounding of the other program."""
    import dataclasses

    problem, z, losses, grad = tiny_gradients
    forward = dataclasses.replace(problem, gradient="forward")
    (_, (per_start, _, _)), got = forward.step(z)
    np.testing.assert_allclose(
        np.asarray(per_start), losses, rtol=F32_LOSS_RTOL, atol=0
    )
    assert np.count_nonzero(grad) > grad.size // 2
    np.testing.assert_allclose(
        np.asarray(got), grad, rtol=1e-4, atol=1e-6 * abs(grad).max()
    )


def test_truncated_backpropagation_keeps_the_values_and_cuts_the_gradient(
    tiny_gradients,
):
    """A window of 50 steps (4 windows over 200): the losses are unchanged (to float32 rounding
    of the other program); the gradient is finite and another one. (How far it is from the full
    gradient depends on the window against the horizon; BENCHMARKS.md has the measured
    cosines.)"""
    import dataclasses

    problem, z, losses, grad = tiny_gradients
    cut = dataclasses.replace(problem, truncate_every=50)
    (_, (per_start, _, _)), got = cut.step(z)
    got = np.asarray(got)
    np.testing.assert_allclose(
        np.asarray(per_start), losses, rtol=F32_LOSS_RTOL, atol=0
    )
    assert np.all(np.isfinite(got)) and np.count_nonzero(got) > got.size // 2
    assert not np.allclose(got, grad, rtol=0.05)


@pytest.mark.slow
def test_the_starts_split_over_two_devices_give_one_devices_fit(tmp_path):
    """3 starts on 2 simulated CPU devices (padded to 4) against one device: the same losses
    and fitted values to float32 rounding of the differently partitioned program."""
    import subprocess
    import sys

    text = TINY.replace("duration = 0.1", "duration = 0.02").replace(
        "starts = 2", "starts = 3"
    )
    path = _write(tmp_path, text)
    got = {}
    for n_dev in (1, 2):
        env = dict(os.environ)
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "")
            + f" --xla_force_host_platform_device_count={n_dev}"
        )
        out = tmp_path / f"dev{n_dev}"
        subprocess.run(
            [
                sys.executable,
                "-m",
                "bioimp.cli",
                "fit",
                str(path),
                "--out",
                str(out),
                "--no-progress",
                "--no-plots",
            ],
            env=env,
            check=True,
            capture_output=True,
        )
        meta = json.loads((out / "fit.json").read_text())
        assert meta["environment"]["n_devices"] == n_dev
        got[n_dev] = pq.read_table(out / "history.parquet")
    assert got[2].num_rows == got[1].num_rows == 3 * 3
    for column in ("loss", "alpha.S0", "beta.S0", "pi", "grad.pi"):
        np.testing.assert_allclose(
            got[2][column].to_numpy(),
            got[1][column].to_numpy(),
            rtol=1e-4,
            atol=1e-7,
            err_msg=column,
        )


def test_the_robust_aggregates():
    from bioimp.fit import robust

    per = np.array([[1.0, 4.0, 2.0, 3.0], [0.5, 0.5, 0.5, 0.7]])
    np.testing.assert_allclose(robust.reduce(per, "mean", 0.25, np), [2.5, 0.55])
    np.testing.assert_allclose(robust.reduce(per, "worst", 0.25, np), [4.0, 0.7])
    np.testing.assert_allclose(robust.reduce(per, "cvar", 0.5, np), [3.5, 0.6])
    np.testing.assert_allclose(robust.reduce(per, "cvar", 0.1, np), [4.0, 0.7])
    # ceil(alpha M) of alpha as written: 0.28 of 25 plants is 7 (0.28 * 25 is 7.000000000000001)
    losses = np.arange(25.0)[None]
    np.testing.assert_allclose(robust.reduce(losses, "cvar", 0.28, np), [21.0])
    assert robust.worst_count(0.07, 100) == 7 and robust.worst_count(0.5, 3) == 2
    assert robust.worst_count(0.001, 8) == 1


def test_the_worst_plant_is_differentiated_through_its_own_loss():
    """ "worst" takes the maximum by an index and a gather: its derivative is the worst plant's
    tangent, with no comparison against the maximum (`jnp.max`'s rule compares each loss with
    the maximum for equality, which fails where XLA rounds the two differently and leaves
    0 / 0)."""
    from bioimp.fit import robust

    per = jnp.array([[1.0, 4.0, 2.0], [0.5, 0.75, 0.75]])
    tangent = jnp.array([[10.0, 20.0, 30.0], [1.0, 2.0, 3.0]])
    worst = lambda p: robust.reduce(p, "worst", 0.25, jnp)
    value, d = jax.jvp(worst, (per,), (tangent,))
    np.testing.assert_array_equal(value, [4.0, 0.75])
    np.testing.assert_array_equal(
        d, [20.0, 2.0]
    )  # ties: the first worst plant's tangent
    jaxpr = jax.make_jaxpr(lambda p, t: jax.jvp(worst, (p,), (t,)))(per, tangent)
    assert "eq" not in {e.primitive.name for e in jaxpr.eqns}
    np.testing.assert_array_equal(
        robust.reduce(np.asarray(per), "worst", 0.25, np), [4.0, 0.75]
    )


@pytest.mark.parametrize(
    "table, message",
    [
        (
            'plants = 0\n"model.mass_scale" = { range = [0.8, 1.2] }',
            r"robust.plants: must be in \[1,",
        ),
        (
            'aggregate = "median"\n"model.mass_scale" = { range = [0.8, 1.2] }',
            "robust.aggregate: 'median' is not one of",
        ),
        (
            '"model.mass_scale" = { range = [0.0, 1.2] }',
            "robust.model.mass_scale.range: 0 is not allowed",
        ),
        (
            "pi = { range = [1, 2] }",
            r"robust.pi: unknown key; the table takes aggregate, cvar_alpha, plants",
        ),
        (
            'plant = 8\n"model.mass_scale" = { range = [0.8, 1.2] }',
            r"robust.plant: unknown key; the table takes .* plant parameters \(model.\*",
        ),
        ("plants = 2", "robust: name at least one plant parameter"),
        (
            '"model.friction.W2" = { range = [0, 1] }\n'
            '"model.friction" = { range = [0, 1] }',
            "robust.model.friction: sets friction of joint W2",
        ),
        (
            'aggregate = "cvar"\ncvar_alpha = 0\n"model.armature" = { range = [0.01, 0.05] }',
            r"robust.cvar_alpha: must be in \(0, 1\]",
        ),
        (  # the mean ignores it: a value given there would be silently dropped
            'cvar_alpha = 0.5\n"model.armature" = { range = [0.01, 0.05] }',
            r"robust.cvar_alpha: applies to aggregate = .cvar. only, and aggregate is 'mean'",
        ),
        (  # absurd but finite: refused with the bound and its reason
            '"model.mass_scale" = { range = [1.0, 1e30] }',
            r"robust.model.mass_scale.range: 1e\+30 is not allowed; the values must lie in "
            r"\(0, 100\] \(plant parameters are bounded",
        ),
    ],
)
def test_bad_robust_tables_are_refused_by_name(tmp_path, table, message):
    with pytest.raises(BioimpError, match=message):
        fit_spec.load(_write(tmp_path, TINY + "[robust]\n" + table + "\n"))


def test_a_robust_evaluation_reports_each_plants_loss_and_their_aggregate(tmp_path):
    """The C engine's evaluation of a robust problem (no compile): one loss per sampled plant
    and start, the aggregate their worst, the plants the spec drew."""
    from bioimp.fit import evaluate, run

    text = (
        TINY.replace("duration = 0.1", "duration = 0.05")
        + '[robust]\nplants = 3\naggregate = "worst"\n'
        + '"model.mass_scale" = { range = [1.0, 1.3] }\n'
        + '"model.payload_mass" = { range = [0.2, 1.0] }\n'
    )
    spec = fit_spec.load(_write(tmp_path, text))
    problem = run.problem_of(spec)
    values = fit_spec.initial_values(spec)
    got = evaluate(problem, values, "mujoco")
    per = got["loss_per_plant"]
    assert per.shape == (len(values), 3) and np.unique(per[0]).size == 3
    np.testing.assert_array_equal(got["loss"], per.max(axis=1))
    assert problem.robust.plants.batch_shape == (3,)


def test_a_robust_fit_end_to_end(tmp_path, capsys):
    """Two sampled plants (heavier links, an unmodelled payload), the worst case: the CLI fits,
    fit.json records the draws, and every reported loss is the worst of its per-plant losses, on
    MJX and on the C engine alike. 40 steps: the cost is the one forward-mode compile."""
    text = (
        SMALL.replace("duration = 0.1", "duration = 0.02").replace(
            "iterations = 3", 'iterations = 2\ngradient = "forward"'
        )
        + '[robust]\nplants = 2\naggregate = "worst"\n'
        + '"model.mass_scale" = { range = [1.0, 1.3] }\n'
        + '"model.payload_mass" = { range = [0.2, 1.0] }\n'
    )
    out = tmp_path / "out"
    args = [
        "fit",
        str(_write(tmp_path, text)),
        "--out",
        str(out),
        "--no-progress",
        "--no-plots",
    ]
    assert cli.main(args) == 0
    # the worst plant's gradient moved the fit (one iteration's, float32, against the C
    # engine's central difference in float64 in pi: 9.4e-6 at the first start)
    history = pq.read_table(out / "history.parquet").to_pydict()
    first = [i for i, it in enumerate(history["iteration"]) if it == 0]
    assert all(np.isfinite(history["grad.pi"][i]) for i in first)
    assert abs(history["grad.pi"][first[0]]) > 1e-6
    meta = json.loads((out / "fit.json").read_text())
    drawn = meta["spec"]["robust"]["values"]
    assert len(drawn["model.payload_mass"]) == 2 and 0.2 <= min(
        drawn["model.payload_mass"]
    )
    for label in ("initial", "fitted"):
        for backend in (meta["backend"], "mujoco"):
            got = meta["evaluation"][label][backend]
            per = np.asarray(got["loss_per_plant"])
            assert per.shape == (2,) and per[0] != per[1]
            np.testing.assert_allclose(got["loss"], per.max())
        np.testing.assert_allclose(
            meta["evaluation"][label][meta["backend"]]["loss"],
            meta["evaluation"][label]["mujoco"]["loss"],
            rtol=1e-3,
        )
    np.testing.assert_allclose(
        meta["evaluation"]["fitted"][meta["backend"]]["loss"],
        meta["loss"]["fitted"],
        rtol=1e-5,
    )


def test_a_fit_under_jax_enable_x64_runs_its_jax_backend_in_float64(tmp_path):
    """With JAX in double precision a fit builds its inputs in float64 (the model's), says
    so, and its re-evaluation on its JAX backend then agrees with the C engine's to float64
    rounding."""
    import jax

    from bioimp.fit import run

    text = SMALL.replace("duration = 0.1", "duration = 0.02").replace(
        "iterations = 3", "iterations = 2"
    )
    spec = fit_spec.load(_write(tmp_path, text))
    with jax.enable_x64(True):
        meta = run.run(spec, tmp_path / "out", progress=False, plots=False)
    assert meta["environment"]["jax_precision"] == "float64"
    assert np.isfinite(meta["loss"]["fitted"])
    for label in ("initial", "fitted"):
        ev = meta["evaluation"][label]
        np.testing.assert_allclose(
            ev[meta["backend"]]["loss"], ev["mujoco"]["loss"], rtol=1e-6
        )


def test_fitted_toml_carries_the_specs_own_fixed_gains(tmp_path):
    """The fit evaluates the task's gains with its [fixed] table and the fitted values on top:
    fitted.toml holds both, so a sweep's [fixed] (or a task's [gains]) built from it alone
    gives those gains."""
    from bioimp.fit import run

    text = TINY.replace("[parameters]", "[fixed]\nb = 5.0\nk_min = 3.0\n[parameters]")
    spec = fit_spec.load(_write(tmp_path, text))
    problem = run.problem_of(spec)
    values = fit_spec.initial_values(spec)[0]
    fitted = run.fitted_fields(problem, values)
    meta = {"spec_hash": spec.hash(), "loss": {"initial": 1.0, "fitted": 0.5}}
    table = tomllib.loads(run.fitted_toml(spec, meta, fitted))["fixed"]
    assert table["b"] == 5.0 and table["k_min"] == 3.0
    assert table["pi"] == pytest.approx(values[2]) and len(table["alpha"]) == 7

    want = fit_problem.gains_for(problem, values[None, :])
    from bioimp import adaptation

    got = adaptation.make(7, **{**spec.loaded_task.gains, **table}, xp=np)
    for name in ("b", "k_min", "pi", "alpha", "beta"):
        np.testing.assert_allclose(
            np.ravel(getattr(got, name)), np.ravel(getattr(want, name)[0]), rtol=1e-9
        )


def test_the_python_api_refuses_bad_problems_and_loop_settings_by_name():
    from bioimp import params, robots, tasks
    from bioimp.fit import optimize

    task = tasks.get("pouring")
    joints = robots.joint_names(task.model())
    pi = bounds.FitParam(params.parse("pi", joints), 0.5, 3.0, "linear")
    for kwargs, message in (
        ({"fixed": {"alhpa": 3.0}}, "fixed: unknown gain.s. alhpa"),
        ({"fit_params": ("pi",)}, "fit_params: must be a non-empty sequence"),
        ({"fit_params": ()}, "fit_params: must be a non-empty sequence"),
        ({"fit_params": (pi, pi)}, "fit_params.pi: sets pi, which fit_params.pi"),
        ({"n_steps": task.n_steps + 1}, r"n_steps: must be an integer in \[1, 10000\]"),
    ):
        args = {"fit_params": (pi,), "fixed": {}, "n_steps": 20, **kwargs}
        with pytest.raises(BioimpError, match=message):
            fit_problem.Problem(
                task, args["fit_params"], args["fixed"], {}, args["n_steps"]
            )
    problem = fit_problem.Problem(task, (pi,), {}, {}, 20)
    for kwargs, message in (
        ({"clip": -1.0}, "clip: must be a number > 0"),
        ({"clip": 0.0}, "clip: must be a number > 0"),
        ({"patience": 0}, "patience: must be an integer >= 1"),
        ({"min_delta": -1.0}, "min_delta: must be a number >= 0"),
    ):
        with pytest.raises(BioimpError, match=message):
            optimize.fit(problem, [[1.0]], iterations=1, **kwargs)
    with pytest.raises(BioimpError, match=r"values: must have shape \(starts, 1\)"):
        fit_problem.evaluate(problem, np.array([5.0]), "mujoco")


def test_starts_are_reported_where_the_fit_starts_them():
    """A start within EDGE of a bound (in the unit interval) is where the map into the bounds
    puts it, in what the fit reports too; one inside is left as it is."""
    from bioimp import params, robots, tasks

    joints = robots.joint_names(tasks.get("pouring").model())
    k = bounds.FitParam(params.parse("k_min.W2", joints), 0.0, 1e7, "linear")
    got = bounds.inside((k,), np.array([[2.0], [5e6], [1e7]]))
    np.testing.assert_allclose(got[:, 0], [10.0, 5e6, 1e7 - 10.0])
    z = bounds.to_z((k,), got)
    np.testing.assert_allclose(
        np.asarray(bounds.to_values((k,), z))[:, 0], got[:, 0], rtol=1e-5
    )


def test_values_driven_onto_a_bound_are_reported_inside_it(tmp_path):
    """A start pushed onto its lower bounds ends where float32 puts them, which may lie just
    beyond them in float64: the values reported are clipped into the bounds, so that their
    re-evaluation accepts them."""
    from bioimp.fit import optimize

    text = TINY.replace(
        "bounds = [0.5, 3.0]", "bounds = [0.7, 3.0]"
    )  # float32(0.7) < 0.7
    problem = _frozen_problem(
        tmp_path, lambda it: [1.0 / (it + 1), 2.0 / (it + 1)], text
    )
    init = np.array([[5.0, 0.3, 1.2], [6.0, 0.4, 1.0]])
    down = optimize.fit(
        problem,
        init,
        iterations=40,
        optimizer=make_optimizer("sgd", {"learning_rate": 1.0}),
    )
    for j, p in enumerate(problem.fit_params):
        assert np.all((down.values[:, j] >= p.lo) & (down.values[:, j] <= p.hi))
    fit_problem._check_init(problem, down.values, "values")  # evaluate's check
    np.testing.assert_allclose(down.values[0], [1.0, 0.05, 0.7], rtol=1e-5)


def test_an_interrupted_fit_says_what_is_saved_and_keeps_when_it_began(
    tmp_path, monkeypatch
):
    """The loop (`optimize.fit`) replaced by one that saves a state and is then stopped: the
    checkpoint holds when the fit began, a resume keeps that start, and a stop before the first
    checkpoint says nothing is saved and leaves no empty directory."""
    from bioimp.errors import Interrupted
    from bioimp.fit import optimize, run

    spec = fit_spec.load(_write(tmp_path, TINY))
    out = tmp_path / "out"
    seen = []

    def stopped(problem, init, *, checkpoint=None, resume=None, **kwargs):
        seen.append(resume)
        n, p = np.shape(init)
        checkpoint(
            {
                "iteration": len(seen),
                "z": np.zeros((n, p), np.float32),
                "best_loss": np.zeros(n),
                "best_values": np.asarray(init, float),
            }
        )
        raise KeyboardInterrupt

    clock = iter(f"2026-01-01T00:00:0{i}+00:00" for i in range(10))
    monkeypatch.setattr(run.rundir, "now", lambda: next(clock))
    monkeypatch.setattr(optimize, "fit", stopped)
    path = str(out / "checkpoint.npz")
    with pytest.raises(Interrupted, match="1 of 3 iterations are saved in"):
        run.run(spec, out, progress=False, plots=False, log=lambda m: None)
    began = run._read_checkpoint(path, spec, print)["started"]
    with pytest.raises(Interrupted, match="2 of 3 iterations are saved in"):
        run.run(spec, out, progress=False, plots=False, log=lambda m: None)
    again = run._read_checkpoint(path, spec, print)
    assert (
        again["iteration"] == 2 and again["started"] == began
    )  # the fit's first start
    fresh = tmp_path / "fresh"
    spec_later = fit_spec.load(
        _write(
            tmp_path,
            TINY.replace("iterations = 3", "iterations = 3\ncheckpoint_every = 2"),
        )
    )

    def stopped_at_once(problem, init, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optimize, "fit", stopped_at_once)
    with pytest.raises(
        Interrupted,
        match="before the first checkpoint .every 2 iterations.: nothing is saved",
    ):
        run.run(spec_later, fresh, progress=False, plots=False, log=lambda m: None)
    assert not fresh.exists()  # it made the directory, and leaves none behind
