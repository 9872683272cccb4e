"""The gain fit's rows: its compiled step and its loop per gradient mode (`fit_rows`) and the
loop's own cost between steps (`fit_host_row`), on one problem (`fit_problem`)."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from bioimp import robots
from bioimp.bench.row import Row
from bioimp.bench.timing import warm_runs
from bioimp.errors import BioimpError

FIT_TASK = (
    "pouring"  # the fit rows' problem: fits/pouring.toml's 14 parameters and loss
)
FIT_BOUNDS = {"alpha": (1.0, 40.0), "beta": (0.05, 5.0)}
FIT_EFFORT_WEIGHT = 0.005
FIT_ITERATIONS = 3  # timed optimiser iterations after the first (compiling) one
FIT_GRADIENTS = ("reverse", "forward")


def check_steps(steps: int) -> None:
    """The fit rows run `FIT_TASK`: refuse a horizon longer than the task, before anything
    runs."""
    from bioimp import tasks

    longest = tasks.get(FIT_TASK).n_steps
    if steps > longest:
        raise BioimpError(
            f"steps: the fit rows run the {FIT_TASK} task, {longest} steps long; give "
            f"at most {longest}"
        )


def fit_problem(steps: int, gradient: str = "reverse", backend: str | None = None):
    """The fit rows' problem: alpha and beta of every joint of the pouring task (log scale in
    `FIT_BOUNDS`), from the published gains, scored as the quickstart sweep scores.

    Returns:
      ``(problem, init)``: a `bioimp.fit.Problem` and the published values, (P,).
    """
    from bioimp import params as named
    from bioimp import tasks
    from bioimp.fit import FitParam, Problem, loss

    task = tasks.get(FIT_TASK)
    joints = robots.joint_names(task.model())
    fit_params, init = [], []
    for field, (lo, hi) in FIT_BOUNDS.items():
        for i, joint in enumerate(joints):
            param = named.parse(f"{field}.{joint}", joints, "bench")
            fit_params.append(FitParam(param, lo, hi, "log"))
            init.append(float(np.asarray(task.gains[field])[i]))
    weights = loss.weights({"effort": FIT_EFFORT_WEIGHT})
    problem = Problem(
        task, tuple(fit_params), {}, weights, steps, gradient=gradient, backend=backend
    )
    return problem, np.asarray(init)


def fit_host_row(batch: int, iterations: int = 12) -> Row:
    """The fit loop's own cost between gradient steps (``fit-host``): its bookkeeping (history,
    zero-gradient and freeze checks) and the optax update, with a stand-in step that returns at
    once, so nothing but that is timed. ``run_s`` is the median seconds per iteration; a GPU fit
    loses this much per iteration to its step's time (`fit_rows`)."""
    from bioimp.fit import bounds, make_optimizer
    from bioimp.fit import fit as run_fit

    problem, published = fit_problem(1)
    jnp = jax.numpy

    @jax.jit
    def stand_in(z):
        per = jnp.sum(z**2, axis=1)
        m = {k: per for k in ("rmse", "effort", "max_abs_error", "saturation")}
        return (jnp.sum(per), (per, m, bounds.to_values(problem.fit_params, z))), 2 * z

    problem.__dict__["step"] = stand_in  # the cached compiled step, replaced
    result = run_fit(
        problem,
        np.tile(published, (batch, 1)),
        iterations=iterations,
        optimizer=make_optimizer("adam", {"learning_rate": 0.1}),
    )
    per_iteration = np.diff(np.unique(result.columns()["elapsed_s"]))
    run_s = float(np.median(per_iteration))
    # no rate: one step is a stand-in that does no simulation
    return Row(
        "host",
        "fit-host",
        batch,
        1,
        {},
        0.0,
        run_s,
        extra={"ms_per_iteration": 1e3 * run_s},
    )


def fit_rows(
    batch: int,
    steps: int,
    gradients: Sequence[str] = FIT_GRADIENTS,
    backend: str | None = None,
):
    """The gain fit's throughput, per gradient mode: the compiled step alone (``fit-gradient``:
    the loss and its gradient through `bioimp.simulate`, the program the fit runs) and the fit's
    loop (``fit``: that step, the host's bookkeeping and the optax update) over
    `FIT_ITERATIONS` iterations after the first, both in configuration-steps of gradient per
    second, ``batch`` starts near the published gains.

    Yields:
      Two rows per mode.
    """
    from bioimp.fit import bounds, make_optimizer
    from bioimp.fit import fit as run_fit

    for gradient in gradients:
        problem, published = fit_problem(steps, gradient, backend)
        rng = np.random.default_rng(0)
        init = published * np.exp(rng.uniform(-0.5, 0.5, (batch, len(published))))
        init = np.clip(
            init, [p.lo for p in problem.fit_params], [p.hi for p in problem.fit_params]
        )
        z = jax.numpy.asarray(bounds.to_z(problem.fit_params, init), jax.numpy.float32)
        _, compile_s, run_s, runs = warm_runs(problem.step, z)
        options = {"gradient": gradient, "task": FIT_TASK, "parameters": len(published)}
        yield Row.timed(
            problem.backend,
            "fit-gradient",
            batch,
            steps,
            run_s,
            compile_s,
            options,
            runs_s=runs,
        )
        result = run_fit(
            problem,
            init,
            iterations=1 + FIT_ITERATIONS,
            optimizer=make_optimizer("adam", {"learning_rate": 0.1}),
        )
        elapsed = np.unique(result.columns()["elapsed_s"])
        per_iteration = np.diff(elapsed)
        yield Row.timed(
            problem.backend,
            "fit",
            batch,
            steps,
            float(np.median(per_iteration)),
            0.0,
            options,
            runs_s=[float(t) for t in per_iteration],
        )
