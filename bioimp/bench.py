"""Throughput of the closed loop: controller-steps per second on each backend, on one machine.

A controller-step is one control period of one configuration (DMP step, law, torque, physics step);
throughput is batch x steps / wall time of a compiled run, with the compile time (first call minus
a second, warm call) reported apart. ``naive`` is the loop a user would otherwise write: one
configuration, a Python loop over ``mj_step1`` / law / ``mj_step2``.

Every result records the device, the versions and the sizes, so numbers can be compared only where
those match.
"""

from __future__ import annotations

import json
import os
import time

import jax
import mujoco
import numpy as np

from bioimp import adaptation, demos, dmp, provenance, robots, sim

BENCH_BACKENDS = ("mjx", "mujoco", "naive", "physics")
BENCH_DEMO_SECONDS = 3.0
BENCH_REACH = (
    0.6,
    0.3,
    -0.4,
    0.5,
    0.3,
    -0.4,
    0.8,
)  # rad, a reach that moves every Baxter joint


def workload(batch: int, seed: int = 0):
    """The benchmark's model, DMP reference and a batch of gains around the pouring set (Sec. 4.1)."""
    model = robots.load("baxter_left")
    dt = float(model.opt.timestep)
    start = np.asarray(model.key_qpos[0])
    demo = demos.reach_with_detour(
        start, start + np.asarray(BENCH_REACH), BENCH_DEMO_SECONDS, dt, amplitude=0.2
    )
    params = dmp.fit(demo, dt)
    rng = np.random.default_rng(seed)
    pour = adaptation.PAPER_GAINS["pouring"]
    scale = rng.uniform(0.5, 2.0, (batch, 1))
    gains = adaptation.make(
        model.nu,
        **{
            **pour,
            "beta": np.asarray(pour["beta"]) * scale,
            "pi": rng.uniform(1, 1.4, batch),
        },
    )
    return model, params, gains


def _time_simulate(model, params, gains, steps, backend):
    """(first call, one warm call) in seconds: the quick table's timing (`_warm_runs`)."""
    run = lambda: (
        sim.simulate(model, params, gains, n_steps=steps, backend=backend).metrics
    )
    metrics, compile_s, warm, _ = _warm_runs(run, reps=1)
    assert not np.any(np.asarray(metrics["diverged"])), "benchmark workload diverged"
    return compile_s + warm, warm


def _naive(model, params, gains, steps):
    """One configuration, the plain Python loop over MuJoCo C with the same law."""
    x_r, x_r_dot = (
        np.asarray(a, float) for a in dmp.rollout(params, steps, model.opt.timestep)
    )
    g = adaptation.Gains(**{k: np.asarray(v, float)[0] for k, v in vars(gains).items()})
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
    return time.perf_counter() - t0


def _timed_row(
    backend: str, batch: int, steps: int, run_s: float, compile_s=0.0
) -> dict:
    return dict(
        backend=backend,
        mode="forward",
        batch=batch,
        steps=steps,
        compile_s=compile_s,
        run_s=run_s,
        steps_per_s=batch * steps / run_s,
    )


def _physics(model, batch, steps):
    """The C engine alone: the same batch stepped with zero torque and no controller.

    The ceiling of the ``mujoco`` backend on this machine: its closed loop adds the numpy law
    and metrics to exactly these `mujoco.batch` steps.
    """
    from mujoco import batch as mj_batch

    from bioimp.sim._control import physics_model

    sims = mj_batch.Batch(physics_model(model, "off"), nsim=batch, persistent=True)
    sims.reset(keyframe=0)
    sims.step(stage=int(mujoco.mjtStage.mjSTAGE_VEL))
    t0 = time.perf_counter()
    for _ in range(steps):
        sims.step(stage=int(mujoco.mjtStage.mjSTAGE_VEL))
    return time.perf_counter() - t0


def run(
    batch: int = 64, steps: int = 2000, backends=BENCH_BACKENDS, naive_steps: int = 2000
):
    """Measure each backend; returns a JSON-ready dict with the environment and one row each."""
    model, params, gains = workload(batch)
    rows = []
    for backend in backends:
        if backend == "naive":
            wall = _naive(model, params, gains, naive_steps)
            rows.append(_timed_row("naive", 1, naive_steps, wall))
        elif backend == "physics":
            rows.append(
                _timed_row("physics", batch, steps, _physics(model, batch, steps))
            )
        else:
            first, warm = _time_simulate(model, params, gains, steps, backend)
            rows.append(_timed_row(backend, batch, steps, warm, max(first - warm, 0.0)))
    return {"environment": provenance.environment(), "results": rows}


def table(result: dict) -> str:
    env = result["environment"]
    lines = [
        f"device: {env['device']} ({env['jax_backend']}), {env['cpu_count']} CPUs, "
        f"jax {env['versions']['jax']}, mujoco {env['versions']['mujoco']}",
        f"{'backend':<8} {'batch':>7} {'steps':>6} {'compile s':>10} {'run s':>8} {'steps/s':>12}",
    ]
    for r in result["results"]:
        lines.append(
            f"{r['backend']:<8} {r['batch']:>7} {r['steps']:>6} {r['compile_s']:>10.2f} "
            f"{r['run_s']:>8.3f} {r['steps_per_s']:>12,.0f}"
        )
    return "\n".join(lines)


def write_json(result: dict, path: str) -> None:
    provenance.write_json(path, result)  # never a half-written file


# --- the issue-6 suite: forward over batch sizes, gradients, memory, compile cold/warm, C peers ---

ROW_ENV = ("XLA_FLAGS", "BIOIMP_MJX_LIBRARY_SOLVE", "BIOIMP_MJX_INDEXING")
SUITE_PARTS = (
    "parity",
    "compile",
    "forward",
    "gradient",
    "cpu",
    "forward-variants",
    "gradient-variants",
    "profile",
)
SUITE_BATCHES = (1024, 4096, 16384, 32768, 65536, 131072, 262144)
GRAD_BATCH = 4096
LOSS_EFFORT_WEIGHT = 1e-3
# 200 steps: a small trace in which every loop level of the programs runs
PROFILE_STEPS = 200


def _loss(model, params, steps, **options):
    """Mean score over the batch: the scalar a gain fit would minimise."""

    def loss(gains):
        m = sim.simulate(
            model, params, gains, n_steps=steps, backend="mjx", **options
        ).metrics
        return jax.numpy.mean(m["rmse"]) + LOSS_EFFORT_WEIGHT * jax.numpy.mean(
            m["effort"]
        )

    return loss


def _memory(compiled) -> dict:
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


WARM_RUNS = 3  # timed repeats of a compiled program; rows report their median
WARM_BUDGET_S = 20.0  # ... fewer where one run is long


def _warm_runs(fn, *args, reps: int = WARM_RUNS):
    """``(output, compile_s, median_run_s, runs_s)`` of a jitted ``fn``.

    The first call compiles, allocates and autotunes; up to ``reps`` more are timed (fewer
    when they would take longer than `WARM_BUDGET_S`) and their median is the run time.
    ``compile_s`` is the first call minus that median.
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


def _forward_fn(model, params, steps, **options):
    return jax.jit(
        lambda g: (
            sim.simulate(
                model, params, g, n_steps=steps, backend="mjx", **options
            ).metrics
        )
    )


def _gradient_fn(model, params, steps, **options):
    return jax.jit(jax.grad(_loss(model, params, steps, **options)))


def forward_row(model, params, batch, steps, **options) -> dict:
    """MJX forward throughput, with the compiled program's memory (XLA's analysis)."""
    _, _, gains = workload(batch)
    fn = _forward_fn(model, params, steps, **options)
    metrics, compile_s, run_s, runs = _warm_runs(fn, gains)
    compiled = fn.lower(
        gains
    ).compile()  # for XLA's memory analysis (a persistent-cache hit)
    assert not np.any(np.asarray(metrics["diverged"])), "benchmark workload diverged"
    mem = _memory(compiled)
    return dict(
        backend="mjx",
        mode="forward",
        batch=batch,
        steps=steps,
        options=options,
        compile_s=compile_s,
        run_s=run_s,
        runs_s=runs,
        steps_per_s=batch * steps / run_s,
        bytes_per_config_step=mem.get("temp_bytes", 0) / (batch * steps),
        memory=mem,
        peak_device_bytes=_peak_device_bytes(),
    )


def gradient_row(model, params, batch, steps, run: bool = True, **options) -> dict:
    """jax.grad of the mean score w.r.t. every gain: configuration-steps/s and saved bytes.

    ``bytes_per_config_step`` is XLA's temporary buffer size of the compiled gradient program per
    configuration-step: an upper bound on the reverse-mode state it keeps (residuals, checkpoints).
    With ``run=False`` the program is only compiled and analysed (for settings that would not fit).
    """
    _, _, gains = workload(batch)
    grad = _gradient_fn(model, params, steps, **options)
    if run:
        g, compile_s, run_s, runs = _warm_runs(grad, gains)
    else:
        t0 = time.perf_counter()
        grad.lower(gains).compile()
        compile_s = time.perf_counter() - t0
    mem = _memory(grad.lower(gains).compile())
    row = dict(
        backend="mjx",
        mode="gradient",
        batch=batch,
        steps=steps,
        options=options,
        compile_s=compile_s,
        bytes_per_config_step=mem.get("temp_bytes", 0) / (batch * steps),
        memory=mem,
    )
    if run:
        finite = all(
            np.all(np.isfinite(np.asarray(v))) for v in jax.tree_util.tree_leaves(g)
        )
        row.update(
            run_s=run_s,
            runs_s=runs,
            steps_per_s=batch * steps / run_s,
            gradient_finite=bool(finite),
            peak_device_bytes=_peak_device_bytes(),
        )
    return row


PARITY_BATCH = 64
PARITY_RTOL = (
    1e-3  # float32 MJX against float64 C over 1 s: tests/test_sim.py's tolerance
)


def relative_errors(got: dict, ref: dict) -> dict:
    """Per metric: the largest |got - ref| over the batch over the largest |ref|.

    Infinite where one side is non-finite and the other is not (one backend diverged alone),
    and under ``"workload"`` when the reference diverged at all (a benchmark must not).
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


def parity_row(model, params, batch, steps) -> dict:
    """MJX on this device against the MuJoCo C oracle (float64) on the same configurations.

    The test suite checks parity on the CPU; this row checks it where the numbers are made (a
    GPU's arithmetic differs: fused multiply-adds, reduction order, library kernels). For each
    metric, the largest difference over the batch relative to the metric's largest magnitude.
    """
    _, _, gains = workload(batch)
    runs = {
        backend: sim.simulate(
            model, params, gains, n_steps=steps, backend=backend
        ).metrics
        for backend in ("mjx", "mujoco")
    }
    rel = relative_errors(runs["mjx"], runs["mujoco"])
    worst = max(rel.values())
    return dict(
        backend="mjx",
        mode="parity",
        batch=batch,
        steps=steps,
        device=sim.mjx_backend.device_name(),
        max_rel_error=worst,
        rel_error=rel,
        within_tolerance=bool(worst <= PARITY_RTOL),
        tolerance=PARITY_RTOL,
    )


def profile_rows(model, params, batch, steps, log_dir, **options) -> list[dict]:
    """Kernel-level profiles (`bioimp.profiling`) of the forward and the gradient program."""
    from bioimp import profiling

    _, _, gains = workload(batch)
    rows = []
    for mode, make in (("forward", _forward_fn), ("gradient", _gradient_fn)):
        path = profiling.trace(make(model, params, steps, **options), (gains,), log_dir)
        rows.append(
            dict(
                backend="mjx",
                mode=f"profile-{mode}",
                batch=batch,
                steps=steps,
                options=options,
                trace=path,
                profile=profiling.summarize(path, steps),
            )
        )
    return rows


def compile_cache_rows(batch: int, steps: int, cache_dir: str) -> list[dict]:
    """Time to a first result in two fresh processes sharing one persistent cache: cold, then warm."""
    import subprocess
    import sys

    code = (
        "import time; t0 = time.perf_counter(); import bioimp, jax, json, numpy as np; "
        f"from bioimp import _xla, bench, sim; _xla.enable_compilation_cache({cache_dir!r}); "
        f"m, p, g = bench.workload({batch}); t1 = time.perf_counter(); "
        f"jax.block_until_ready(sim.simulate(m, p, g, n_steps={steps}, backend='mjx').metrics); "
        "t2 = time.perf_counter(); "
        f"jax.block_until_ready(sim.simulate(m, p, g, n_steps={steps}, backend='mjx').metrics); "
        "t3 = time.perf_counter(); "
        "print(json.dumps(dict(start_to_result_s=t2 - t0, first_call_s=t2 - t1, run_s=t3 - t2)))"
    )
    rows = []
    for label in ("cold", "warm"):
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(
            dict(
                backend="mjx",
                mode=f"compile-{label}",
                batch=batch,
                steps=steps,
                compile_s=r["first_call_s"] - r["run_s"],
                start_to_result_s=r["start_to_result_s"],
                run_s=r["run_s"],
                steps_per_s=batch * steps / r["run_s"],
            )
        )
    return rows


def suite(
    batches=SUITE_BATCHES,
    steps: int = 2000,
    grad_batch: int = GRAD_BATCH,
    c_batch: int = 1024,
    variants=(),
    variant_batch: int = 32768,
    parts=(
        "parity",
        "compile",
        "forward",
        "gradient",
        "cpu",
    ),  # + forward-variants, gradient-variants, profile
    cache_dir: str | None = None,
    profile_dir: str | None = None,
    profile_steps: int = PROFILE_STEPS,
    log=lambda row: print(_row_line(row), flush=True),
) -> dict:
    """Everything issue 6 asks for in one process on one machine (see BENCHMARKS.md).

    ``variants`` are extra `simulate` options (e.g. ``{"unroll": 2}``) measured forward at
    ``variant_batch`` and with gradients at ``grad_batch``, beside the defaults. ``profile``
    traces the forward and gradient programs of ``profile_steps`` steps at ``grad_batch`` into
    ``profile_dir``: with each variant, or with the defaults where there is none.
    """
    import tempfile

    from bioimp import _xla

    # a private persistent cache, so the memory analyses re-use the timed runs' compilations
    _xla.enable_compilation_cache(tempfile.mkdtemp(prefix="bioimp-suite-cache-"))
    model, params, _ = workload(1)
    rows = []

    def add(row):
        # the settings that change a row's program without being simulate options
        flags = {k: os.environ[k] for k in ROW_ENV if k in os.environ}
        if flags:
            row["env"] = flags
        if row.get("backend") == "mjx":  # what BIOIMP_MJX_INDEXING resolved to here
            row["mjx_indexing"] = sim.mjx_backend.static_indexing()
        rows.append(row)
        log(row)

    cache_dir = cache_dir or tempfile.mkdtemp(prefix="bioimp-cache-")
    if "parity" in parts:
        add(parity_row(model, params, PARITY_BATCH, steps))
    if "compile" in parts:
        for row in compile_cache_rows(min(batches[0], 4096), steps, cache_dir):
            add(row)
    if "forward" in parts:
        for batch in batches:
            add(forward_row(model, params, batch, steps))
    if "forward-variants" in parts:
        for options in variants:
            if set(options) != {"checkpoint_every"}:  # blocks change reverse mode only
                add(forward_row(model, params, variant_batch, steps, **options))
    if "gradient" in parts:
        add(gradient_row(model, params, grad_batch, steps))
        add(
            gradient_row(
                model, params, grad_batch, steps, checkpoint_every=None, run=False
            )
        )
    if "gradient-variants" in parts:
        for options in variants:
            add(gradient_row(model, params, grad_batch, steps, **options))
    if "profile" in parts:
        profile_dir = profile_dir or tempfile.mkdtemp(prefix="bioimp-profile-")
        for options in variants or ({},):
            for row in profile_rows(
                model, params, grad_batch, profile_steps, profile_dir, **options
            ):
                add(row)
    if "cpu" not in parts:
        return {"environment": provenance.environment(), "results": rows}
    # the same host's CPUs: MuJoCo C with the same controller, the naive loop, the engine alone
    _, _, gains = workload(c_batch)
    first, warm = _time_simulate(model, params, gains, steps, "mujoco")
    add(_timed_row("mujoco", c_batch, steps, warm, first - warm))
    add(_timed_row("naive", 1, steps, _naive(model, params, gains, steps)))
    add(_timed_row("physics", c_batch, steps, _physics(model, c_batch, steps)))
    return {"environment": provenance.environment(), "results": rows}


def _row_line(r: dict) -> str:
    env = " ".join(f"{k}={v}" for k, v in (r.get("env") or {}).items())
    if env:
        return _row_line({k: v for k, v in r.items() if k != "env"}) + f"  [{env}]"
    if r["mode"] == "parity":
        verdict = "within" if r["within_tolerance"] else "OUTSIDE"
        return (
            f"parity   {r['batch']} x {r['steps']} on {r['device']}: max relative error "
            f"{r['max_rel_error']:.2e} ({verdict} {r['tolerance']:g}) vs the C backend"
        )
    if "profile" in r:
        from bioimp import profiling

        opts = ",".join(f"{k}={v}" for k, v in (r.get("options") or {}).items())
        return (
            f"{r['mode']} batch {r['batch']} x {r['steps']} steps {opts}\n"
            + profiling.format_summary(r["profile"])
        )
    opts = ",".join(f"{k}={v}" for k, v in (r.get("options") or {}).items())
    rate = r.get("steps_per_s")
    bpcs = r.get("bytes_per_config_step")
    return (
        f"{r['backend']:<8} {r['mode']:<14} {r['batch']:>7} {r['steps']:>5} "
        f"{r.get('compile_s', 0.0):>8.2f} {'' if rate is None else f'{rate:,.0f}':>14} "
        f"{'' if bpcs is None else f'{bpcs:,.1f}':>10} {opts}"
    )


def markdown(result: dict) -> str:
    env = result["environment"]
    lines = [
        f"device: {env['device']} ({env['jax_backend']}), {env['cpu_count']} CPUs, "
        f"jax {env['versions']['jax']}, mujoco {env['versions']['mujoco']}, "
        f"mjx {env['versions']['mujoco-mjx']}",
        "",
        "| backend | mode | batch | steps | compile s | steps/s | B per config-step | options |",
        "|---|---|---|---|---|---|---|---|",
    ]
    profiles = [r for r in result["results"] if "profile" in r]
    parity = [r for r in result["results"] if r["mode"] == "parity"]
    for r in result["results"]:
        if "profile" in r or r["mode"] == "parity":
            continue
        rate = r.get("steps_per_s")
        bpcs = r.get("bytes_per_config_step")
        opts = ", ".join(f"{k}={v}" for k, v in (r.get("options") or {}).items())
        lines.append(
            f"| {r['backend']} | {r['mode']} | {r['batch']:,} | {r['steps']} | "
            f"{r.get('compile_s', 0.0):.2f} | {'' if rate is None else f'{rate:,.0f}'} | "
            f"{'' if bpcs is None else f'{bpcs:,.1f}'} | {opts} |"
        )
    for r in parity:
        lines += ["", _row_line(r)]
    for r in profiles:
        opts = ", ".join(f"{k}={v}" for k, v in (r.get("options") or {}).items())
        lines += ["", f"{r['mode']}, {r['batch']:,} x {r['steps']} steps {opts}", "```"]
        lines += [_row_line(r).split("\n", 1)[1], "```"]
    return "\n".join(lines)
