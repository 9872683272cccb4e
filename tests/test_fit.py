"""Gain fitting (`bioimp.fit`, `bioimp fit`): bounds, specs refused by name, a tiny fit end to end."""

import json
import os
import tomllib

import numpy as np
import pyarrow.parquet as pq
import pytest

from bioimp import cli, params
from bioimp.errors import BioimpError
from bioimp.fit import bounds, loss, make_optimizer
from bioimp.fit import spec as fit_spec
from bioimp.sweep import spec as sweep_spec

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
        (("effort = 0.005", "effort = -1"), "loss.effort: must be a number >= 0"),
        (("starts = 2", "starts = 0"), r"starts: must be in \[1,"),
    ],
)
def test_bad_fit_specs_are_refused_by_name(tmp_path, change, message):
    with pytest.raises(BioimpError, match=message):
        fit_spec.load(_write(tmp_path, TINY.replace(*change)))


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


def test_a_tiny_fit_end_to_end(tmp_path, capsys):
    """The CLI: the loss falls, every file is written, the fitted gains load back as a sweep's
    [fixed], every number reported is re-evaluated on MJX and on the C engine in float64, and
    the parameter whose joint stays at K_min is reported as having no gradient."""
    path = _write(tmp_path, TINY)
    out = tmp_path / "out"
    assert cli.main(["fit", str(path), "--out", str(out), "--no-progress"]) == 0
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
    assert not (out / "checkpoint.pkl").exists()  # a finished fit keeps no checkpoint
    meta = json.loads((out / "fit.json").read_text())
    assert meta["loss"]["fitted"] <= meta["loss"]["initial"]
    for label in ("initial", "fitted"):
        mjx, c = meta["evaluation"][label]["mjx"], meta["evaluation"][label]["mujoco"]
        np.testing.assert_allclose(
            mjx["loss"], c["loss"], rtol=1e-3
        )  # float32 vs float64
    np.testing.assert_allclose(
        meta["evaluation"]["fitted"]["mjx"]["loss"], meta["loss"]["fitted"], rtol=1e-5
    )
    assert meta["no_gradient"] == ["beta.S0"]  # S0's K stays at K_min over 0.1 s
    history = pq.read_table(out / "history.parquet")
    assert history.num_rows == 2 * meta["iterations"]
    assert {"loss", "alpha.S0", "grad.alpha.S0", "grad_norm", "rmse"} <= set(
        history.column_names
    )
    fitted = tomllib.loads((out / "fitted.toml").read_text())["fixed"]
    assert set(fitted) == {"alpha", "beta", "pi"} and len(fitted["alpha"]) == 7
    assert fitted["alpha"][0] == pytest.approx(
        meta["fitted_values"]["alpha.S0"], rel=1e-6
    )
    swept = _write(
        tmp_path,
        "task = 'pouring'\nduration = 0.1\n[fixed]\n"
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


def test_a_resumed_fit_gives_what_an_unbroken_one_gives(tmp_path):
    """The loop's state after iteration 1, resumed for iterations 2-3: the same values, losses
    and history as three iterations in one go (one compiled step serves both runs)."""
    from bioimp.fit import optimize, run

    spec = fit_spec.load(_write(tmp_path, TINY))
    problem = run.problem_of(spec)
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
    assert resumed.history == whole.history and resumed.iterations == 3
    assert (
        resumed.config_steps == 2 * 2 * problem.n_steps
    )  # two iterations computed here
    # a saved state of another spec is refused, a damaged one is said and dropped
    path = tmp_path / "checkpoint.pkl"
    run._write_checkpoint(str(path), spec, states[0])
    assert run._read_checkpoint(str(path), spec, print)["iteration"] == 1
    other = fit_spec.load(
        _write(tmp_path, TINY.replace("seed = 1", "seed = 2"), "o.toml")
    )
    with pytest.raises(BioimpError, match="interrupted fit of another spec"):
        run._read_checkpoint(str(path), other, print)
    path.write_bytes(path.read_bytes()[:-40])
    assert run._read_checkpoint(str(path), spec, print) is None and not path.exists()
