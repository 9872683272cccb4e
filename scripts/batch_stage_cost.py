"""What one control step of the C backend's batch costs, by call (BENCHMARKS.md, plants).

    python scripts/batch_stage_cost.py [--nsim 64] [--calls 500]

Times, for ``nsim`` simulations of the Baxter arm on all CPUs (`mujoco.batch`), one ``step`` to
the velocity stage (what the closed loop does every control step) and one ``forward`` to the
velocity stage (what the nominal model's compensation costs when the plant differs), in
microseconds per call for the whole batch.
"""

import argparse
import time

import mujoco
from mujoco import batch as mj_batch

import bioimp


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nsim", type=int, default=64)
    ap.add_argument("--calls", type=int, default=500)
    args = ap.parse_args()
    model = bioimp.sim.physics_model(bioimp.robots.load("baxter_left"), "off")
    vel = int(mujoco.mjtStage.mjSTAGE_VEL)
    sims = mj_batch.Batch(model, nsim=args.nsim, nthread=0, persistent=True)
    sims.reset()
    for name, call in (
        ("step to the velocity stage", lambda: sims.step(stage=vel)),
        ("forward to the velocity stage", lambda: sims.forward(stage=vel)),
    ):
        call()
        t0 = time.perf_counter()
        for _ in range(args.calls):
            call()
        us = (time.perf_counter() - t0) / args.calls * 1e6
        print(f"{name}: {us:.0f} us for {args.nsim} simulations")


if __name__ == "__main__":
    main()
