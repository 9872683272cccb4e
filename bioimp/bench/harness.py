"""Timing of the benchmark workload: one row per measurement, and the suite that runs them.

A row is a JSON-ready dict with ``backend``, ``mode``, ``batch``, ``steps``, ``options`` (the
extra `bioimp.simulate` options it ran with), ``compile_s``, ``run_s`` and ``steps_per_s``
(configuration-steps per second: batch x steps / run_s), plus what its measurement adds.
A compiled program is timed by `warm_runs`: the first call compiles, the median of the next
ones is the run time. ``naive`` is the loop a user would otherwise write: one configuration, a
Python loop over ``mj_step1`` / law / ``mj_step2``; ``physics`` is the C engine alone.
"""

from __future__ import annotations

import atexit
import dataclasses
import gzip
import inspect
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence

import jax
import mujoco
import numpy as np
from mujoco import batch as mj_batch
from mujoco import rollout as mj_rollout

import bioimp
from bioimp import adaptation, dmp, provenance, robots, sim
from bioimp.bench import profiling
from bioimp.bench._workload import forward_fn, gains, gradient_fn, reference
from bioimp.bench.sizes import (  # noqa: E402  (the sizes the CLI's options default to)
    BENCH_BACKENDS,
    C_BATCH,
    CEILING_REPS,
    COMPILE_BATCH,
    DEFAULT_BATCH,
    DEFAULT_PARTS,
    DEFAULT_STEPS,
    GRAD_BATCH,
    PROFILE_STEPS,
    SUITE_BATCHES,
    SUITE_PARTS,
    VARIANT_BATCH,
)
from bioimp.errors import BioimpError

PARITY_BATCH = 64
# float32 MJX against float64 C over 1 s (2000 steps): tests/test_sim.py's tolerance
PARITY_RTOL = 1e-3
WARM_RUNS = 3  # timed repeats of a compiled program; rows report their median
WARM_BUDGET_S = 20.0  # ... fewer where one run is long
# run as a child process, so each compile-cache row starts from a fresh interpreter
FIRST_RESULT_MODULE = "bioimp.bench.first_result"
FIT_TASK = (
    "pouring"  # the fit rows' problem: fits/pouring.toml's 14 parameters and loss
)
FIT_BOUNDS = {"alpha": (1.0, 40.0), "beta": (0.05, 5.0)}
FIT_EFFORT_WEIGHT = 0.005
FIT_ITERATIONS = 3  # timed optimiser iterations after the first (compiling) one
FIT_GRADIENTS = ("reverse", "forward")
# simulate's arguments that a row fixes itself
_FIXED = {"model", "reference", "gains", "n_steps", "backend"}


def check_names(field: str, names: Sequence[str], allowed: Sequence[str]) -> tuple:
    """``names`` as a tuple, if it is non-empty and every name is one of ``allowed``.

    Args:
      field: what the names are called in the error message (e.g. ``"--parts"``).
      names: the chosen names.
      allowed: the known names.

    Returns:
      ``tuple(names)``.

    Raises:
      BioimpError: an unknown name, a name given twice, or none given.
    """
    unknown = [n for n in names if n not in allowed]
    if unknown or not names:
        raise BioimpError(
            f"{field}: unknown {unknown if unknown else '(none given)'}; "
            f"choose from {', '.join(allowed)}"
        )
    repeated = sorted({n for n in names if list(names).count(n) > 1})
    if repeated:  # the part or backend would run, and be reported, twice
        raise BioimpError(f"{field}: {', '.join(repeated)} given more than once")
    return tuple(names)


def check_variants(variants, steps: int, field: str = "variants") -> tuple[dict, ...]:
    """Extra `bioimp.simulate` options, checked before anything runs.

    JSON has no tuples, so list values become tuples (nested checkpoint blocks).

    Args:
      variants: a sequence of dicts of simulate keyword options.
      steps: the control steps they will run (some options depend on it).
      field: what the variants are called in the error message.

    Returns:
      The variants as a tuple of dicts.

    Raises:
      BioimpError: a variant that is not a dict, an unknown option or a bad value.
    """
    params = inspect.signature(sim.simulate).parameters
    known = sorted(set(params) - _FIXED)
    fields = {f.name for f in dataclasses.fields(sim.SimOptions)}
    if isinstance(variants, dict | str) or not isinstance(variants, Sequence):
        raise BioimpError(f"{field}: must be a list of option dicts, got {variants!r}")
    out = []
    for v in variants:
        if not isinstance(v, dict):
            raise BioimpError(f"{field}: each variant must be a dict, got {v!r}")
        unknown = sorted(set(v) - set(known))
        if unknown:
            raise BioimpError(
                f"{field}: unknown simulate option {unknown}; choose from {', '.join(known)}"
            )
        v = {k: tuple(x) if isinstance(x, list) else x for k, x in v.items()}
        try:
            sim.SimOptions(n_steps=steps, **{k: x for k, x in v.items() if k in fields})
        except BioimpError as err:
            raise BioimpError(f"{field}: {err}") from None
        out.append(v)
    return tuple(out)


def warm_runs(fn: Callable, *args, reps: int = WARM_RUNS):
    """Time a compiled function: one first call, then up to ``reps`` timed calls.

    Fewer than ``reps`` calls are timed when they would take longer than `WARM_BUDGET_S`.

    Args:
      fn: the function (its first call compiles, allocates and autotunes).
      *args: its arguments.
      reps: the most timed calls.

    Returns:
      ``(output, compile_s, run_s, runs_s)``: the last output, the first call minus the
      median, the median of the timed calls and all of them, in seconds.
    """
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    while len(runs) < reps and (not runs or sum(runs) + runs[-1] <= WARM_BUDGET_S):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    run_s = float(np.median(runs))
    return out, max(first - run_s, 0.0), run_s, runs


def compiled_memory(compiled) -> dict:
    """XLA's memory analysis of a compiled program.

    Args:
      compiled: a ``jax.stages.Compiled`` (``fn.lower(...).compile()``).

    Returns:
      ``temp_bytes``, ``argument_bytes``, ``output_bytes``; empty where XLA has no analysis.
    """
    analysis = compiled.memory_analysis()
    if analysis is None:
        return {}
    return {
        "temp_bytes": int(analysis.temp_size_in_bytes),
        "argument_bytes": int(analysis.argument_size_in_bytes),
        "output_bytes": int(analysis.output_size_in_bytes),
    }


def _peak_device_bytes():
    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _row(backend, mode, batch, steps, run_s, compile_s=0.0, options=None, **extra):
    """A row's common fields; ``extra`` follows them."""
    return dict(
        backend=backend,
        mode=mode,
        batch=batch,
        steps=steps,
        options=dict(options or {}),
        compile_s=compile_s,
        run_s=run_s,
        steps_per_s=batch * steps / run_s,
        **extra,
    )


def _check_not_diverged(metrics) -> None:
    if np.any(np.asarray(metrics["diverged"])):
        raise RuntimeError("the benchmark workload diverged")


def simulate_row(
    model, params, batch: int, steps: int, backend: str, plant: bool = False
) -> dict:
    """`bioimp.simulate` end to end on one backend: a first call and one warm call.

    Args:
      model: the robot.
      params: the DMP reference.
      batch: configurations.
      steps: control steps.
      backend: ``"chain"``, ``"mjx"`` or ``"mujoco"``.
      plant: give every configuration its own simulated arm (`random_plants`), compensated
        with the nominal model (mode ``forward-plant``).

    Returns:
      A forward row.
    """
    g = gains(model.nu, batch)
    extra = {}
    if plant:
        dtype = np.float32 if backend in sim.JAX_BACKENDS else np.float64
        extra["plant"] = random_plants(model, batch, dtype)
    run = lambda: (
        sim.simulate(model, params, g, n_steps=steps, backend=backend, **extra).metrics
    )
    metrics, compile_s, run_s, _ = warm_runs(run, reps=1)
    _check_not_diverged(metrics)
    mode = "forward-plant" if plant else "forward"
    return _row(backend, mode, batch, steps, run_s, compile_s)


def random_plants(model, batch: int, dtype=np.float64, seed: int = 0):
    """One simulated arm per configuration: every body's mass and inertia scaled by U(0.8, 1.25),
    joint damping U(0.3, 1.5) N m s/rad, armature U(0.01, 0.06) kg m^2, friction U(0, 0.5) N m,
    a payload U(0, 1) kg (`bioimp.sim.plant_params`)."""
    rng = np.random.default_rng(seed)
    return sim.plant_params(
        model,
        (batch,),
        mass_scale=rng.uniform(0.8, 1.25, (batch, model.nbody)),
        damping=rng.uniform(0.3, 1.5, (batch, model.nv)),
        armature=rng.uniform(0.01, 0.06, (batch, model.nv)),
        friction=rng.uniform(0.0, 0.5, (batch, model.nv)),
        payload_mass=rng.uniform(0.0, 1.0, batch),
        dtype=dtype,
    )


def naive_row(model, params, steps: int) -> dict:
    """One configuration in a plain Python loop over MuJoCo C, with the same law.

    Args:
      model: the robot.
      params: the DMP reference.
      steps: control steps.

    Returns:
      A ``naive`` forward row (batch 1).
    """
    x_r, x_r_dot = (
        np.asarray(a, float) for a in dmp.rollout(params, steps, model.opt.timestep)
    )
    g = adaptation.Gains(
        **{k: np.asarray(v, float)[0] for k, v in vars(gains(model.nu, 1)).items()}
    )
    data = mujoco.MjData(model)
    data.qpos[:] = x_r[0]
    limits = robots.torque_limits(model)
    state = adaptation.initial_state(g)
    t0 = time.perf_counter()
    for i in range(steps):
        mujoco.mj_step1(model, data)
        e = x_r[i] - data.qpos
        e_dot = x_r_dot[i] - data.qvel
        state, tau_c, _ = adaptation.update(g, state, e, e_dot, xp=np)
        data.ctrl[:] = np.clip(data.qfrc_bias + tau_c, limits[:, 0], limits[:, 1])
        mujoco.mj_step2(model, data)
    return _row("naive", "forward", 1, steps, time.perf_counter() - t0)


def physics_row(model, batch: int, steps: int) -> dict:
    """The C engine alone: the batch stepped with zero torque and no controller.

    The ceiling of the ``mujoco`` backend on this machine: its closed loop adds the numpy law
    and the metrics to exactly these `mujoco.batch` steps.

    Args:
      model: the robot.
      batch: simulations.
      steps: physics steps.

    Returns:
      A ``physics`` forward row.
    """
    sims = mj_batch.Batch(sim.physics_model(model, "off"), nsim=batch, persistent=True)
    sims.reset(keyframe=0)
    stage = int(mujoco.mjtStage.mjSTAGE_VEL)
    sims.step(stage=stage)
    t0 = time.perf_counter()
    for _ in range(steps):
        sims.step(stage=stage)
    return _row("physics", "forward", batch, steps, time.perf_counter() - t0)


def forward_row(
    model, params, batch: int, steps: int, backend: str = "mjx", **options
) -> dict:
    """A JAX backend's forward throughput (median of `warm_runs`), with XLA's memory analysis
    and the compiled loop's kernels per step (`profiling.loop_kernels`).

    Args:
      model: the robot.
      params: the DMP reference.
      batch: configurations.
      steps: control steps.
      backend: ``"mjx"`` or ``"chain"``.
      **options: extra `bioimp.simulate` options.

    Returns:
      A forward row with ``runs_s``, ``bytes_per_config_step`` (XLA's temporary bytes per
      configuration-step), ``memory``, ``peak_device_bytes``, ``kernels_per_step`` and
      ``loops``.
    """
    g = gains(model.nu, batch)
    fn = forward_fn(model, params, steps, backend, **options)
    metrics, compile_s, run_s, runs = warm_runs(fn, g)
    _check_not_diverged(metrics)
    compiled = fn.lower(g).compile()  # a compilation-cache hit
    mem = compiled_memory(compiled)
    kernels = profiling.loop_kernels(compiled.as_text(), steps)
    return _row(
        backend,
        "forward",
        batch,
        steps,
        run_s,
        compile_s,
        options,
        runs_s=runs,
        bytes_per_config_step=mem.get("temp_bytes", 0) / (batch * steps),
        memory=mem,
        peak_device_bytes=_peak_device_bytes(),
        kernels_per_step=kernels["kernels_per_step"],
        loops=kernels["loops"],
    )


def gradient_row(
    model,
    params,
    batch: int,
    steps: int,
    run: bool = True,
    backend: str = "mjx",
    **options,
) -> dict:
    """`jax.grad` of the mean score w.r.t. every gain: configuration-steps/s and memory.

    ``bytes_per_config_step`` is XLA's temporary buffer size of the compiled gradient program
    per configuration-step: an upper bound on the reverse-mode state it keeps (residuals,
    checkpoints).

    Args:
      model: the robot.
      params: the DMP reference.
      batch: configurations.
      steps: control steps.
      run: False to only compile and analyse the program (for settings that would not fit).
      backend: ``"mjx"`` or ``"chain"``.
      **options: extra `bioimp.simulate` options.

    Returns:
      A gradient row with the compiled loops' ``kernels_per_step`` and ``loops``
      (`profiling.loop_kernels`: the forward and the backward sweep); with ``run`` also ``run_s``, ``runs_s``, ``steps_per_s``,
      ``gradient_finite`` and ``peak_device_bytes``.
    """
    g = gains(model.nu, batch)
    grad = gradient_fn(model, params, steps, backend, **options)
    if run:
        out, compile_s, run_s, runs = warm_runs(grad, g)
        compiled = grad.lower(g).compile()  # a compilation-cache hit
    else:
        t0 = time.perf_counter()
        compiled = grad.lower(g).compile()
        compile_s = time.perf_counter() - t0
    mem = compiled_memory(compiled)
    kernels = profiling.loop_kernels(compiled.as_text(), steps)
    row = dict(
        backend=backend,
        mode="gradient",
        batch=batch,
        steps=steps,
        options=dict(options),
        compile_s=compile_s,
        bytes_per_config_step=mem.get("temp_bytes", 0) / (batch * steps),
        memory=mem,
        kernels_per_step=kernels["kernels_per_step"],
        loops=kernels["loops"],
    )
    if run:
        leaves = jax.tree.leaves(out)
        row.update(
            run_s=run_s,
            runs_s=runs,
            steps_per_s=batch * steps / run_s,
            gradient_finite=all(bool(np.all(np.isfinite(v))) for v in leaves),
            peak_device_bytes=_peak_device_bytes(),
        )
    return row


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


def fit_host_row(batch: int, iterations: int = 12) -> dict:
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
    row = _row("host", "fit-host", batch, 1, float(np.median(per_iteration)), 0.0)
    row.pop("steps_per_s")
    row["ms_per_iteration"] = 1e3 * row["run_s"]
    return row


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
        yield _row(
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
        yield _row(
            problem.backend,
            "fit",
            batch,
            steps,
            float(np.median(per_iteration)),
            0.0,
            options,
            runs_s=[float(t) for t in per_iteration],
        )


def relative_errors(got: dict, ref: dict) -> dict:
    """Per metric: the largest |got - ref| over the batch over the largest |ref|.

    Args:
      got: metric name -> array, the backend under test.
      ref: metric name -> array, the reference backend.

    Returns:
      Metric name -> relative error; infinite where one side is non-finite and the other is
      not (one backend diverged alone), and under ``"workload"`` when the reference diverged
      at all (a benchmark must not).
    """
    rel = {}
    for name, r in ref.items():
        r = np.asarray(r, float)
        g = np.asarray(got[name], float)
        if not np.array_equal(np.isfinite(r), np.isfinite(g)):
            rel[name] = float("inf")
            continue
        ok = np.isfinite(r)
        diff = np.abs(g[ok] - r[ok]).max(initial=0.0)
        scale = np.abs(r[ok]).max(initial=0.0)
        rel[name] = float(diff / scale) if scale > 0 else float(diff)
    if "diverged" in ref and np.any(np.asarray(ref["diverged"])):
        rel["workload"] = float("inf")
    return rel


def parity_row(
    model,
    params,
    batch: int = PARITY_BATCH,
    steps: int = DEFAULT_STEPS,
    backend: str = "mjx",
):
    """A JAX backend (``backend``) on this device against the MuJoCo C oracle (float64) on the
    same configurations.

    The test suite checks parity on the CPU; this row checks it where the numbers are made (a
    GPU's arithmetic differs: fused multiply-adds, reduction order, library kernels).

    Args:
      model: the robot.
      params: the DMP reference.
      batch: configurations.
      steps: control steps.
      backend: ``"mjx"`` or ``"chain"``.

    Returns:
      A parity row: ``device``, ``rel_error`` (`relative_errors` per metric), its maximum
      ``max_rel_error``, ``tolerance`` (`PARITY_RTOL`) and ``within_tolerance``.
    """
    g = gains(model.nu, batch)
    runs = {
        name: sim.simulate(model, params, g, n_steps=steps, backend=name).metrics
        for name in (backend, "mujoco")
    }
    rel = relative_errors(runs[backend], runs["mujoco"])
    worst = max(rel.values())
    return dict(
        backend=backend,
        mode="parity",
        batch=batch,
        steps=steps,
        options={},
        device=sim.device_name(),
        max_rel_error=worst,
        rel_error=rel,
        within_tolerance=bool(worst <= PARITY_RTOL),
        tolerance=PARITY_RTOL,
    )


def profile_rows(
    model,
    params,
    batch: int,
    steps: int,
    log_dir: str,
    forward_batch=None,
    backend: str = "mjx",
    **options,
):
    """Kernel-level profiles (`bioimp.bench.profiling`) of the forward and gradient programs,
    each with its step's memory traffic against the device's bandwidth.

    Args:
      model: the robot.
      params: the DMP reference.
      batch: the gradient's configurations.
      steps: control steps of the traced programs.
      log_dir: where the traces go.
      forward_batch: the forward's configurations (default ``batch``).
      backend: ``"mjx"`` or ``"chain"``.
      **options: extra `bioimp.simulate` options.

    Returns:
      Two rows, ``profile-forward`` and ``profile-gradient``, with ``trace`` (its path),
      ``hlo`` (the program's optimised HLO text beside it, gzipped) and ``profile``
      (`profiling.summarize` with the HLO's kernel bytes, and ``traffic``: `profiling.traffic`).
    """
    bandwidth = profiling.copy_bandwidth()
    rows = []
    for mode, make, size in (
        ("forward", forward_fn, forward_batch or batch),
        ("gradient", gradient_fn, batch),
    ):
        g = gains(model.nu, size)
        compiled = make(model, params, steps, backend, **options).lower(g).compile()
        path = profiling.trace(compiled, (g,), log_dir)
        hlo = compiled.as_text()
        hlo_path = os.path.join(os.path.dirname(path), profiling.HLO_FILE)
        with gzip.open(hlo_path, "wt") as f:
            f.write(hlo)
        summary = profiling.summarize(path, steps, hlo=hlo)
        summary["loops"] = profiling.loop_kernels(hlo, steps)
        cost = profiling.step_cost(
            lambda unroll, make=make: make(
                model, params, steps, backend, **{**options, "unroll": unroll}
            ),
            (g,),
        )
        summary["traffic"] = profiling.traffic(
            cost, summary["us_per_step"], bandwidth, size
        )
        rows.append(
            dict(
                backend=backend,
                mode=f"profile-{mode}",
                batch=size,
                steps=steps,
                options=dict(options),
                trace=path,
                hlo=hlo_path,
                profile=summary,
            )
        )
    return rows


def _temporary_dir(prefix: str) -> str:
    """A new temporary folder, removed when the process ends."""
    path = tempfile.mkdtemp(prefix=prefix)
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def compile_cache_rows(
    batch: int, steps: int, cache_dir: str, backend: str = "mjx"
) -> list[dict]:
    """Time to a first result of two fresh processes on one persistent cache: cold, then warm.

    Each process runs `bioimp.bench.first_result`; ``start_to_result_s`` counts from its
    launch (interpreter start and imports included) to its first result.

    Args:
      batch: configurations.
      steps: control steps.
      cache_dir: the persistent compilation cache the two processes share (empty at first;
        a folder per backend below it).
      backend: the JAX backend.

    Returns:
      A ``compile-cold`` and a ``compile-warm`` row.

    Raises:
      RuntimeError: a child process failed (its stderr's end in the message).
    """
    argv = [sys.executable, "-m", FIRST_RESULT_MODULE, "--batch", str(batch)]
    cache_dir = os.path.join(cache_dir, backend)
    argv += ["--steps", str(steps), "--cache-dir", cache_dir, "--backend", backend]
    rows = []
    for label in ("cold", "warm"):
        launched = time.time()
        out = subprocess.run(argv, capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(
                f"{FIRST_RESULT_MODULE} exited with {out.returncode}: {out.stderr[-2000:]}"
            )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(
            _row(
                backend,
                f"compile-{label}",
                batch,
                steps,
                r["run_s"],
                r["first_call_s"] - r["run_s"],
                start_to_result_s=r["result_at"] - launched,
            )
        )
    return rows


def _result(rows: list[dict]) -> dict:
    return {"environment": provenance.environment(), "results": rows}


def engine_row(model, params, batch: int, steps: int) -> dict:
    """MuJoCo's own threaded rollout (`mujoco.rollout`) of the batch with zero controls.

    The ceiling the ``mujoco`` backend is measured against: the same physics model, batch and
    start (the reference's first posture, at rest) on all of this host's CPUs, with no
    controller and nothing computed between MuJoCo's steps.

    Args:
      model: the robot.
      params: the DMP reference (its first posture is the start).
      batch: simulations.
      steps: physics steps.

    Returns:
      A ``rollout`` forward row.
    """
    physics = sim.physics_model(model, "off")
    datas = [mujoco.MjData(physics) for _ in range(os.cpu_count() or 1)]
    start = mujoco.MjData(physics)
    start.qpos[:] = np.asarray(dmp.rollout(params, 1, model.opt.timestep)[0])[0]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(physics, spec))
    mujoco.mj_getState(physics, start, state, spec)
    state = np.tile(state, (batch, 1))
    control = np.zeros((batch, steps, physics.nu))
    t0 = time.perf_counter()
    mj_rollout.rollout(physics, datas, state, control)
    return _row("rollout", "forward", batch, steps, time.perf_counter() - t0)


def ceiling_rows(model, params, batch: int, steps: int, reps: int = CEILING_REPS):
    """The ``mujoco`` backend beside MuJoCo's own rollout (`engine_row`), timed in turns.

    The two alternate ``reps`` times after one untimed call each, so that a noisy host slows
    both alike; each row's run time is its median, and the ``mujoco`` row's ``of_rollout`` is
    the median over the turns of its rate over the rollout's.

    Args:
      model: the robot.
      params: the DMP reference.
      batch: configurations.
      steps: control steps.
      reps: timed turns.

    Returns:
      ``[mujoco row, rollout row]``.
    """
    g = gains(model.nu, batch)
    run = lambda: sim.simulate(model, params, g, n_steps=steps, backend="mujoco")
    t0 = time.perf_counter()
    _check_not_diverged(run().metrics)
    first = time.perf_counter() - t0
    engine_row(model, params, batch, steps)
    ours, theirs = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        run()
        ours.append(time.perf_counter() - t0)
        theirs.append(engine_row(model, params, batch, steps)["run_s"])
    ratio = float(np.median(np.asarray(theirs) / np.asarray(ours)))
    run_s, engine_s = float(np.median(ours)), float(np.median(theirs))
    return [
        _row(
            "mujoco",
            "forward",
            batch,
            steps,
            run_s,
            max(first - run_s, 0.0),
            runs_s=ours,
            of_rollout=ratio,
        ),
        _row("rollout", "forward", batch, steps, engine_s, runs_s=theirs),
    ]


def run(
    batch: int = DEFAULT_BATCH,
    steps: int = DEFAULT_STEPS,
    backends: Sequence[str] = BENCH_BACKENDS,
    naive_steps: int = DEFAULT_STEPS,
) -> dict:
    """The quick table: one forward row per backend.

    Args:
      batch: configurations (``mjx``, ``mujoco``, ``physics``).
      steps: control steps (``mjx``, ``mujoco``, ``physics``).
      backends: from `BENCH_BACKENDS`.
      naive_steps: control steps of the ``naive`` loop (batch 1).

    Returns:
      ``{"environment": provenance.environment(), "results": [row, ...]}``.

    Raises:
      BioimpError: an unknown backend.
    """
    backends = check_names("backends", backends, BENCH_BACKENDS)
    model, params = reference()
    rows = []
    for backend in backends:
        if backend == "naive":
            rows.append(naive_row(model, params, naive_steps))
        elif backend == "physics":
            rows.append(physics_row(model, batch, steps))
        elif backend == "rollout":
            rows.append(engine_row(model, params, batch, steps))
        else:
            rows.append(simulate_row(model, params, batch, steps, backend))
    return _result(rows)


def _suite_rows(
    model,
    params,
    *,
    parts,
    batches,
    steps,
    grad_batch,
    c_batch,
    variants,
    variant_batch,
    cache_dir,
    profile_dir,
    profile_steps,
    jax_backends,
) -> Iterator[dict]:
    """The suite's rows in order, each as soon as it is measured; the JAX backends' rows of a
    size one after the other."""
    if "parity" in parts:
        for backend in jax_backends:
            yield parity_row(model, params, PARITY_BATCH, steps, backend)
    if "compile" in parts:
        for backend in jax_backends:
            yield from compile_cache_rows(
                min(batches[0], COMPILE_BATCH), steps, cache_dir, backend
            )
    if "forward" in parts:
        for batch in batches:
            for backend in jax_backends:
                yield forward_row(model, params, batch, steps, backend)
    if "forward-variants" in parts:
        for options in variants:
            if set(options) != {"checkpoint_every"}:  # blocks change reverse mode only
                for backend in jax_backends:
                    yield forward_row(
                        model, params, variant_batch, steps, backend, **options
                    )
    if "gradient" in parts:
        for backend in jax_backends:
            yield gradient_row(model, params, grad_batch, steps, backend=backend)
            yield gradient_row(
                model,
                params,
                grad_batch,
                steps,
                run=False,
                backend=backend,
                checkpoint_every=None,
            )
    if "gradient-variants" in parts:
        for options in variants:
            for backend in jax_backends:
                yield gradient_row(
                    model, params, grad_batch, steps, backend=backend, **options
                )
    if "profile" in parts:
        for options in variants or ({},):
            for backend in jax_backends:
                yield from profile_rows(
                    model,
                    params,
                    grad_batch,
                    profile_steps,
                    profile_dir,
                    forward_batch=batches[0],
                    backend=backend,
                    **options,
                )
    if "fit" in parts:
        for backend in jax_backends:
            yield from fit_rows(grad_batch, steps, backend=backend)
    if "fit-host" in parts:
        yield fit_host_row(grad_batch)
    if "plant" in parts:  # nominal and per-configuration plants, each beside the other
        sizes = [("mujoco", c_batch)] + [(b, batches[0]) for b in jax_backends]
        for backend, batch in sizes:
            yield simulate_row(model, params, batch, steps, backend)
            yield simulate_row(model, params, batch, steps, backend, plant=True)
    if "cpu" in parts:  # this host's CPUs: MuJoCo C with the controller, naive, engine
        yield from ceiling_rows(model, params, c_batch, steps)
        yield naive_row(model, params, steps)
        yield physics_row(model, c_batch, steps)


def suite(
    batches: Sequence[int] = SUITE_BATCHES,
    steps: int = DEFAULT_STEPS,
    grad_batch: int = GRAD_BATCH,
    c_batch: int = C_BATCH,
    variants: Sequence[dict] = (),
    variant_batch: int = VARIANT_BATCH,
    parts: Sequence[str] = DEFAULT_PARTS,
    cache_dir: str | None = None,
    profile_dir: str | None = None,
    profile_steps: int = PROFILE_STEPS,
    log: Callable[[dict], None] | None = None,
    jax_backends: Sequence[str] = ("mjx",),
) -> dict:
    """The full benchmark in one process on one machine (see BENCHMARKS.md).

    Parts (`SUITE_PARTS`), each over ``jax_backends`` where it times a JAX backend:
    ``parity`` (the JAX backend against the C oracle), ``compile`` (cold and warm
    persistent cache in fresh processes), ``forward`` (MJX over ``batches``), ``gradient``
    (at ``grad_batch``, and the program without checkpoints compiled only), ``cpu`` (the C
    backend, the naive loop and the engine alone at ``c_batch``), ``forward-variants`` and
    ``gradient-variants`` (each of ``variants`` at ``variant_batch`` and ``grad_batch``),
    ``profile`` (kernel profiles and each step's memory traffic: the forward at the first of
    ``batches``, the gradient at ``grad_batch``; per variant or with the defaults),
    ``fit`` (the gain fit's gradient and loop at ``grad_batch`` starts, `fit_rows`),
    ``fit-host`` (the fit loop's own time per iteration at ``grad_batch`` starts, `fit_host_row`),
    ``plant`` (the C backend at ``c_batch`` and MJX at the first of ``batches``, each with the
    nominal plant and with one random plant per configuration, `random_plants`).

    Besides its ``options``, each row records ``XLA_FLAGS`` under ``env`` where it is set: XLA
    settings change the program without being simulate options. The process's JAX gets a
    private persistent compilation cache, so the memory analyses re-use the timed runs'
    compilations.

    Args:
      batches: MJX forward batch sizes; the first is the profiled forward's, and (at most
        `COMPILE_BATCH`) the compile rows' batch.
      steps: control steps of every row but the profiles.
      grad_batch: the gradient batch (and the profiled gradient's).
      c_batch: the ``cpu`` part's batch.
      variants: extra `bioimp.simulate` options, e.g. ``{"unroll": 2}`` or
        ``{"static_indexing": "gathers"}``.
      variant_batch: the ``forward-variants`` batch.
      parts: which parts to run, from `SUITE_PARTS`.
      cache_dir: the compile rows' persistent cache (default: a new temporary folder).
      profile_dir: where the profiles' traces go (default: a new temporary folder).
      profile_steps: control steps of the profiled programs.
      log: called with each row as soon as it is measured.
      jax_backends: the JAX backends whose rows the parts measure (``"mjx"``, ``"chain"``),
        each size's rows one backend after the other.

    Returns:
      ``{"environment": provenance.environment(), "results": [row, ...]}``.

    Raises:
      BioimpError: an unknown part or a bad variant.
    """
    parts = check_names("parts", parts, SUITE_PARTS)
    variants = check_variants(variants, steps)
    if "fit" in parts:  # its problem runs the fit task, no longer than the task
        from bioimp import tasks

        longest = tasks.get(FIT_TASK).n_steps
        if steps > longest:
            raise BioimpError(
                f"steps: the fit rows run the {FIT_TASK} task, {longest} steps long; give "
                f"at most {longest}"
            )
    # the suite compiles into a cache of its own (never the user's), removed when the process ends
    bioimp.enable_compilation_cache(_temporary_dir("bioimp-suite-cache-"))
    if "compile" in parts:
        cache_dir = cache_dir or _temporary_dir("bioimp-cache-")
    if "profile" in parts:
        profile_dir = profile_dir or tempfile.mkdtemp(prefix="bioimp-profile-")
    model, params = reference()
    rows = []
    rows_in_order = _suite_rows(
        model,
        params,
        parts=parts,
        batches=tuple(batches),
        steps=steps,
        grad_batch=grad_batch,
        c_batch=c_batch,
        variants=variants,
        variant_batch=variant_batch,
        cache_dir=cache_dir,
        profile_dir=profile_dir,
        profile_steps=profile_steps,
        jax_backends=jax_backends,
    )
    for row in rows_in_order:
        if "XLA_FLAGS" in os.environ:
            row["env"] = {"XLA_FLAGS": os.environ["XLA_FLAGS"]}
        rows.append(row)
        if log is not None:
            log(row)
    return _result(rows)
