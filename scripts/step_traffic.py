"""XLA's count of one MJX step's memory traffic and flops, forward and gradient, per
configuration-step (`bioimp.bench.profiling.step_cost`), for this tree's bioimp or another's.

    python scripts/step_traffic.py --batch 64 [--bioimp DIR] [--json out.json]

``--stages`` instead counts the MJX physics step stage by stage, as the loop runs them (each
stage's count is that of the program up to it less the program before it; every program returns
MJX's whole Data, so fields the loop never reads, such as geom poses, count here though XLA drops
them from the loop). It calls MJX's stage functions from ``mujoco.mjx._src`` (reading, not
patching them).

``--bioimp DIR`` imports the bioimp package under DIR instead (an earlier revision:
``git archive REV bioimp | tar -x -C DIR``), so two revisions' programs compare on one machine.
The counts are those of this machine's XLA backend: XLA:CPU fuses differently from XLA:GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def stage_rows(model, batch: int) -> list[dict]:
    """Bytes and flops per configuration of each stage of the MJX physics step."""
    import jax
    import jax.numpy as jnp
    from mujoco.mjx._src import passive, smooth

    from bioimp.sim import mjx_backend

    mjx = mjx_backend.mjx
    plant = mjx_backend.Plant(model)
    mx = plant.mx
    stages = [
        ("kinematics", lambda d: smooth.kinematics(mx, d)),
        ("com_pos", lambda d: smooth.com_pos(mx, d)),
        ("crb", lambda d: smooth.crb(mx, d)),
        ("transmission", lambda d: smooth.transmission(mx, d)),
        ("com_vel", lambda d: smooth.com_vel(mx, d)),
        ("passive", lambda d: passive.passive(mx, d)),
        ("rne", lambda d: smooth.rne(mx, d)),
        ("fwd_actuation", lambda d: mjx.fwd_actuation(mx, d)),
        (
            "smooth force, M, damped solve, euler",
            lambda d: mjx_backend._physics_step(
                plant, mx, plant.mx_advance, d, d.ctrl, None, None
            ),
        ),
    ]
    qpos = jnp.tile(plant.d0.qpos, (batch, 1))
    data = jax.vmap(lambda q: plant.d0.replace(qpos=q))(qpos)

    def counted(n):
        def run(d):
            for _, stage in stages[:n]:
                d = stage(d)
            return d

        with jax.default_matmul_precision(mjx_backend.MATMUL_PRECISION):
            cost = jax.jit(jax.vmap(run)).lower(data).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        return cost.get("bytes accessed", 0.0) / batch, cost.get("flops", 0.0) / batch

    rows, before = [], counted(0)
    for n, (name, _) in enumerate(stages, 1):
        now = counted(n)
        row = dict(
            stage=name,
            batch=batch,
            bytes_per_configuration=now[0] - before[0],
            flops_per_configuration=now[1] - before[1],
        )
        print(
            f"{name:38s} {row['bytes_per_configuration'] / 1e3:7.1f} kB "
            f"{row['flops_per_configuration'] / 1e3:7.1f} kflop per configuration",
            flush=True,
        )
        rows.append(row)
        before = now
    return rows


def program(mode: str, model, params, args):
    """``make(unroll)`` for `profiling.step_cost`: the benchmark's forward or gradient, or the
    forward with one random plant per configuration (``forward-plant``, compensation
    ``bias`` or ``none``: ``forward-plant-none``), as `bioimp bench`'s plant part runs it."""
    import jax
    import numpy as np

    from bioimp import sim
    from bioimp.bench import _workload, throughput

    if mode in ("forward", "gradient"):
        make = {"forward": _workload.forward_fn, "gradient": _workload.gradient_fn}[
            mode
        ]
        return lambda unroll: make(model, params, args.steps, unroll=unroll)
    if mode not in ("forward-plant", "forward-plant-none", "forward-none"):
        raise SystemExit(f"--modes: unknown {mode!r}")
    extra = {}
    if "plant" in mode:
        extra["plant"] = throughput.random_plants(model, args.batch, np.float32)
    if mode.endswith("none"):
        extra["compensation"] = "none"
    return lambda unroll: jax.jit(
        lambda g: (
            sim.simulate(
                model,
                params,
                g,
                n_steps=args.steps,
                backend="mjx",
                unroll=unroll,
                **extra,
            ).metrics
        )
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument(
        "--steps", type=int, default=100, help="loop length (the count is per step)"
    )
    p.add_argument(
        "--modes",
        default="forward,gradient",
        help="comma-separated: forward, gradient, forward-none, forward-plant, forward-plant-none",
    )
    p.add_argument("--bioimp", help="a folder holding the bioimp package to measure")
    p.add_argument(
        "--stages", action="store_true", help="the physics step stage by stage"
    )
    p.add_argument("--json")
    args = p.parse_args()
    if args.bioimp:
        sys.path.insert(0, os.path.abspath(args.bioimp))
    import bioimp
    from bioimp.bench import _workload, profiling

    model, params = _workload.reference()
    gains = _workload.gains(model.nu, args.batch)
    rows = stage_rows(model, args.batch) if args.stages else []
    for mode in [] if args.stages else args.modes.split(","):
        cost = profiling.step_cost(program(mode, model, params, args), (gains,))
        row = dict(
            mode=mode,
            batch=args.batch,
            bioimp=os.path.dirname(os.path.dirname(bioimp.__file__)),
            bytes_per_configuration_step=cost["bytes_per_step"] / args.batch,
            flops_per_configuration_step=cost["flops_per_step"] / args.batch,
        )
        print(
            f"{mode:18s} {row['bytes_per_configuration_step'] / 1e3:8.1f} kB "
            f"{row['flops_per_configuration_step'] / 1e3:8.1f} kflop per configuration-step",
            flush=True,
        )
        rows.append(row)
    if args.json:
        from bioimp import provenance

        with open(args.json, "w") as f:
            json.dump(
                {"environment": provenance.environment(), "results": rows}, f, indent=1
            )


if __name__ == "__main__":
    main()
