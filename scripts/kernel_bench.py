"""The chain backend's Pallas kernel beside its XLA loop and MJX, one row per line of JSONL.

    python scripts/kernel_bench.py OUT.jsonl parity [--batch 64] [--steps 2000]
        the kernel, the XLA loop and MuJoCo C in float64 on the same configurations with a
        constant end-effector force: every metric's relative error, pairwise
    python scripts/kernel_bench.py OUT.jsonl forward [--batches 4096,32768] [--steps 2000]
        forward throughput (`bioimp.bench.throughput.forward_row`): at each size the kernel, the
        XLA loop and MJX one after the other
    python scripts/kernel_bench.py OUT.jsonl gradient [--batches 4096] [--steps 2000]
        `jax.grad` of the bench's mean score w.r.t. every gain: the kernels' reverse-mode rule,
        the XLA loop and MJX at each size, one after the other (configuration-steps/s);
        --block as for forward
    python scripts/kernel_bench.py OUT.jsonl gradient-parity [--batch 64] [--steps 2000]
        the same gradient in float64 by the kernels and by the XLA loop: relative error
    python scripts/kernel_bench.py OUT.jsonl tangent-parity [--batch 64] [--steps 2000]
        `jax.jvp` of the same score along a random direction of the gains in float64 by the
        kernels' forward-mode rule and by the XLA loop: relative error
    python scripts/kernel_bench.py OUT.jsonl reference [--batches 2000,10000]
        the DMP reference the kernel reads (`bioimp.dmp.rollout`, fused passes) beside the same
        rollout as `bioimp.dmp.step` after step, one scan step a control period, at each
        number of steps (--batches), float32: one warm call each; the rollout also with
        `bioimp.dmp.GPU_UNROLL` 1
    python scripts/kernel_bench.py OUT.jsonl forward --block 64 --backends pallas
        the same with blocks of 64 configurations a program (2 warps; under 32, one warp with
        idle lanes; one size per process, as the block is read when the kernel is built)

    python scripts/kernel_bench.py OUT.jsonl trig [--batch 8] [--steps 10000]
        the pouring fit's step in forward mode (the tangent kernel) and its values alone (the
        forward kernel), --batch starts, with the kernels' float32 sine and cosine
        (`_chain_kernel.sincos_f32`) and with JAX's (libdevice's sinf and cosf) in turn: what
        the shorter code is worth, in microseconds a control step

Each row is appended to OUT.jsonl (and printed) as soon as it is measured.
"""

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from bioimp import dmp, sim
from bioimp.bench import _workload, throughput, timing
from bioimp.bench.parity import relative_errors
from bioimp.sim import _chain_kernel

RUNS = {
    "pallas": dict(backend="chain", kernel="pallas"),
    "xla": dict(backend="chain", kernel="xla"),
    "mjx": dict(backend="mjx"),
}


def _emit(path, row):
    row = dict(
        row,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        triton_ptxas_flags=os.environ.get("JAX_TRITON_PTXAS_EXTRA_FLAGS", ""),
    )
    line = json.dumps(row, default=float)
    print(line, flush=True)
    with open(path, "a") as f:
        f.write(line + "\n")


def _float64_workload(batch):
    """The bench's model, DMP reference and ``batch`` gains in float64 (under x64)."""
    model, params = _workload.reference()
    f64 = lambda tree: jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float64), tree
    )
    return model, f64(params), f64(_workload.gains(model.nu, batch))


def parity(path, batch, steps):
    with jax.enable_x64(True):
        model, params, g = _float64_workload(batch)
        force = np.zeros((steps, 3))
        force[:, 2] = -15.0
        metrics, seconds = {}, {}
        for name, kw in (
            *((k, RUNS[k]) for k in ("pallas", "xla")),
            ("c", {"backend": "mujoco"}),
        ):
            t0 = time.perf_counter()
            metrics[name] = jax.block_until_ready(
                sim.simulate(model, params, g, n_steps=steps, force=force, **kw).metrics
            )
            seconds[name] = time.perf_counter() - t0
    worst = lambda a, b: max(relative_errors(metrics[a], metrics[b]).values())
    _emit(
        path,
        dict(
            mode="parity-float64",
            batch=batch,
            steps=steps,
            device=sim.device_name(),
            pallas_vs_c=worst("pallas", "c"),
            xla_vs_c=worst("xla", "c"),
            pallas_vs_xla=worst("pallas", "xla"),
            rel_error_pallas_vs_c=relative_errors(metrics["pallas"], metrics["c"]),
            first_call_s=seconds,
        ),
    )


def forward(path, batches, steps, backends, block):
    if block:
        _chain_kernel.BLOCK, _chain_kernel.NUM_WARPS = block, max(1, block // 32)
    model, params = _workload.reference()
    for batch in batches:
        for name in backends:
            kw = dict(RUNS[name])
            row = throughput.forward_row(
                model, params, batch, steps, kw.pop("backend"), **kw
            ).as_dict()
            row.update(
                kernel=name, block=_chain_kernel.BLOCK if name == "pallas" else None
            )
            _emit(path, row)


def gradient(path, batches, steps, backends, block):
    if block:
        _chain_kernel.BLOCK, _chain_kernel.NUM_WARPS = block, max(1, block // 32)
    model, params = _workload.reference()
    for batch in batches:
        g = _workload.gains(model.nu, batch)
        for name in backends:
            kw = dict(RUNS[name])
            grad = _workload.gradient_fn(model, params, steps, kw.pop("backend"), **kw)
            out, compile_s, run_s, runs = timing.warm_runs(grad, g)
            leaves = jax.tree.leaves(out)
            _emit(
                path,
                dict(
                    mode="gradient",
                    kernel=name,
                    block=_chain_kernel.BLOCK if name == "pallas" else None,
                    batch=batch,
                    steps=steps,
                    device=sim.device_name(),
                    compile_s=compile_s,
                    run_s=run_s,
                    runs_s=runs,
                    steps_per_s=batch * steps / run_s,
                    gradient_finite=all(bool(np.all(np.isfinite(v))) for v in leaves),
                    peak_device_bytes=timing.peak_device_bytes(),
                ),
            )


def gradient_parity(path, batch, steps):
    with jax.enable_x64(True):
        model, params, g = _float64_workload(batch)
        grads = {}
        for name in ("pallas", "xla"):
            kw = dict(RUNS[name])
            grad = _workload.gradient_fn(model, params, steps, kw.pop("backend"), **kw)
            grads[name] = jax.block_until_ready(grad(g))
    errors = {}
    for field in grads["xla"].__dataclass_fields__:
        a = np.asarray(getattr(grads["pallas"], field), float)
        b = np.asarray(getattr(grads["xla"], field), float)
        if b.size:
            scale = np.abs(b).max()
            errors[field] = float(np.abs(a - b).max() / scale) if scale else 0.0
    _emit(
        path,
        dict(
            mode="gradient-parity-float64",
            batch=batch,
            steps=steps,
            device=sim.device_name(),
            pallas_vs_xla=max(errors.values()),
            rel_error_by_field=errors,
        ),
    )


def tangent_parity(path, batch, steps):
    """`jax.jvp` of the bench's mean score along one random direction of every gain, in
    float64, by the kernels' forward-mode rule (``kernel="pallas-jvp"``) and by the XLA
    loop."""
    with jax.enable_x64(True):
        model, params, g = _float64_workload(batch)
        rng = np.random.default_rng(0)
        t = jax.tree_util.tree_map(
            lambda a: jnp.asarray(0.01 * rng.normal(size=np.shape(a)) * np.abs(a)), g
        )
        out, seconds = {}, {}
        for name in ("pallas-jvp", "xla"):
            score = _workload.loss(model, params, steps, "chain", kernel=name)
            t0 = time.perf_counter()
            out[name] = [
                float(v)
                for v in jax.jit(lambda g, t, f=score: jax.jvp(f, (g,), (t,)))(g, t)
            ]
            seconds[name] = time.perf_counter() - t0
    (v_k, d_k), (v_x, d_x) = out["pallas-jvp"], out["xla"]
    _emit(
        path,
        dict(
            mode="tangent-parity-float64",
            batch=batch,
            steps=steps,
            device=sim.device_name(),
            value_rel_error=abs(v_k - v_x) / abs(v_x),
            tangent_rel_error=abs(d_k - d_x) / abs(d_x),
            tangent=d_x,
            first_call_s=seconds,
        ),
    )


def trig(path, batch, steps):
    from bioimp.bench import fitting
    from bioimp.fit import problem as fit_problem

    problem, published = fitting.fit_problem(steps, "forward", "chain")
    z = jnp.zeros((batch, len(published)), jnp.float32)
    own = _chain_kernel.sincos_f32
    jax_sincos = lambda angle: (jnp.sin(angle), jnp.cos(angle))
    for variant, sincos in (("sincos_f32", own), ("jax", jax_sincos)):
        _chain_kernel.sincos_f32 = sincos  # read when the kernel is traced
        try:
            losses = fit_problem._per_start_losses(problem)
            for part, fn in (
                ("step", fit_problem._setup(problem)),
                ("values", lambda z, f=losses: f(z)[0]),
            ):
                _, compile_s, run_s, runs = timing.warm_runs(jax.jit(fn), z)
                _emit(
                    path,
                    dict(
                        mode="trig",
                        variant=variant,
                        part=part,
                        starts=batch,
                        steps=steps,
                        device=sim.device_name(),
                        compile_s=compile_s,
                        run_s=run_s,
                        runs_s=runs,
                        us_per_step=run_s / steps * 1e6,
                    ),
                )
        finally:
            _chain_kernel.sincos_f32 = own


def reference(path, step_counts):
    model, params = _workload.reference()
    dt = model.opt.timestep

    def by_step(p, n):
        def body(state, _):
            return dmp.step(p, state, dt), (state.x, dmp.velocity(p, state))

        return jax.lax.scan(body, dmp.initial_state(p), None, length=n)[1]

    for n in step_counts:
        row = dict(mode="reference", steps=n, device=sim.device_name())
        outs = {}
        default = dmp.GPU_UNROLL
        for name, fn, unroll in (
            ("rollout", lambda p, n=n: dmp.rollout(p, n, dt), default),
            ("rollout_unroll_1", lambda p, n=n: dmp.rollout(p, n, dt), 1),
            ("step_by_step", lambda p, n=n: by_step(p, n), default),
        ):
            dmp.GPU_UNROLL = unroll  # read when the call is traced
            out, compile_s, run_s, runs = timing.warm_runs(jax.jit(fn), params)
            dmp.GPU_UNROLL = default
            outs[name] = out
            row[name] = dict(compile_s=compile_s, run_s=run_s, runs_s=runs)
        row["gpu_unroll"] = default
        a, b = (np.asarray(outs[k][0], float) for k in ("rollout", "step_by_step"))
        row["max_abs_difference_rad"] = float(np.abs(a - b).max())
        _emit(path, row)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument(
        "what",
        choices=(
            "parity",
            "forward",
            "gradient",
            "gradient-parity",
            "tangent-parity",
            "reference",
            "trig",
        ),
    )
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--batches", default="4096,32768")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--backends", default="pallas,xla,mjx")
    p.add_argument("--block", type=int, default=0)
    a = p.parse_args()
    if a.what == "parity":
        parity(a.out, a.batch, a.steps)
    elif a.what == "gradient-parity":
        gradient_parity(a.out, a.batch, a.steps)
    elif a.what == "tangent-parity":
        tangent_parity(a.out, a.batch, a.steps)
    elif a.what == "trig":
        trig(a.out, a.batch, a.steps)
    elif a.what == "reference":
        reference(a.out, [int(b) for b in a.batches.split(",")])
    elif a.what == "gradient":
        batches = [int(b) for b in a.batches.split(",")]
        gradient(a.out, batches, a.steps, a.backends.split(","), a.block)
    else:
        batches = [int(b) for b in a.batches.split(",")]
        forward(a.out, batches, a.steps, a.backends.split(","), a.block)


if __name__ == "__main__":
    main()
