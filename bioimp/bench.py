"""Throughput of the closed loop: controller-steps per second on each backend, on one machine.

A controller-step is one control period of one configuration (DMP step, law, torque, physics step);
throughput is batch x steps / wall time of a compiled run, with the compile time (first call minus
a second, warm call) reported apart. ``naive`` is the loop a user would otherwise write: one
configuration, a Python loop over ``mj_step1`` / law / ``mj_step2``.

Every result records the device, the versions and the sizes, so numbers can be compared only where
those match.
"""

from __future__ import annotations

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
    run = lambda: jax.block_until_ready(
        sim.simulate(model, params, gains, n_steps=steps, backend=backend).metrics
    )
    t0 = time.perf_counter()
    run()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics = run()
    warm = time.perf_counter() - t0
    assert not np.any(np.asarray(metrics["diverged"])), "benchmark workload diverged"
    return first, warm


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
            rows.append(
                dict(
                    backend="naive",
                    batch=1,
                    steps=naive_steps,
                    compile_s=0.0,
                    run_s=wall,
                    steps_per_s=naive_steps / wall,
                )
            )
            continue
        if backend == "physics":
            wall = _physics(model, batch, steps)
            rows.append(
                dict(
                    backend="physics",
                    batch=batch,
                    steps=steps,
                    compile_s=0.0,
                    run_s=wall,
                    steps_per_s=batch * steps / wall,
                )
            )
            continue
        first, warm = _time_simulate(model, params, gains, steps, backend)
        rows.append(
            dict(
                backend=backend,
                batch=batch,
                steps=steps,
                compile_s=max(first - warm, 0.0),
                run_s=warm,
                steps_per_s=batch * steps / warm,
            )
        )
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
