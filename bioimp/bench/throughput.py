"""Throughput rows of the JAX backends and of `bioimp.simulate` end to end: the forward run
(`forward_row`, with XLA's memory analysis and the loop's kernels per step), `jax.grad` of the
fit's score (`gradient_row`) and one call of the public API (`simulate_row`, with or without
one simulated arm per configuration, `random_plants`)."""

from __future__ import annotations

import time

import jax
import numpy as np

from bioimp import sim
from bioimp.bench import profiling
from bioimp.bench._workload import forward_fn, gains, gradient_fn
from bioimp.bench.row import Row
from bioimp.bench.timing import (
    check_not_diverged,
    compiled_memory,
    peak_device_bytes,
    warm_runs,
)


def simulate_row(
    model, params, batch: int, steps: int, backend: str, plant: bool = False
) -> Row:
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
    check_not_diverged(metrics)
    mode = "forward-plant" if plant else "forward"
    return Row.timed(backend, mode, batch, steps, run_s, compile_s)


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


def forward_row(
    model, params, batch: int, steps: int, backend: str = "mjx", **options
) -> Row:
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
    check_not_diverged(metrics)
    compiled = fn.lower(g).compile()  # a compilation-cache hit
    mem = compiled_memory(compiled)
    kernels = profiling.loop_kernels(compiled.as_text(), steps)
    return Row.timed(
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
        peak_device_bytes=peak_device_bytes(),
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
) -> Row:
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
      (`profiling.loop_kernels`: the forward and the backward sweep); with ``run``
      also ``run_s``, ``runs_s``, ``steps_per_s``, ``gradient_finite`` and
      ``peak_device_bytes``.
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
    extra = dict(
        bytes_per_config_step=mem.get("temp_bytes", 0) / (batch * steps),
        memory=mem,
        kernels_per_step=kernels["kernels_per_step"],
        loops=kernels["loops"],
    )
    if not run:
        return Row(
            backend, "gradient", batch, steps, dict(options), compile_s, extra=extra
        )
    leaves = jax.tree.leaves(out)
    return Row.timed(
        backend,
        "gradient",
        batch,
        steps,
        run_s,
        compile_s,
        options,
        **extra,
        runs_s=runs,
        gradient_finite=all(bool(np.all(np.isfinite(v))) for v in leaves),
        peak_device_bytes=peak_device_bytes(),
    )
