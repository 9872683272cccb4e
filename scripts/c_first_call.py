"""The C backend's first call in a new process and its warm rate: numba's compile of the loop
(on an empty cache when NUMBA_CACHE_DIR names an empty folder) and controller-steps/s.

    NUMBA_CACHE_DIR=$(mktemp -d) python scripts/c_first_call.py OUT.jsonl [--batch 64]
        [--steps 2000]

One JSON row appended to OUT.jsonl (and printed): the first call (10 steps: the loop's compile,
or its read-back, and the run's set-up), the median of three warm calls of batch x steps on
the pouring task with per-configuration alpha, and the rate.
"""

import argparse
import json
import os
import statistics
import time

import numpy as np

import bioimp
from bioimp import adaptation, provenance, tasks


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=2000)
    a = p.parse_args()
    task = tasks.get("pouring")
    model, reference = task.model(), task.reference()
    scale = np.random.default_rng(0).uniform(0.5, 2.0, (a.batch, 1))
    gains = adaptation.make(
        7, **{**task.gains, "alpha": np.asarray(task.gains["alpha"]) * scale}
    )
    run = lambda n: bioimp.simulate(
        model, reference, gains, n_steps=n, backend="mujoco"
    )
    t0 = time.perf_counter()
    run(10)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(3):
        t0 = time.perf_counter()
        metrics = run(a.steps).metrics
        warm.append(time.perf_counter() - t0)
    median = statistics.median(warm)
    row = dict(
        batch=a.batch,
        steps=a.steps,
        numba_cache_dir=os.environ.get("NUMBA_CACHE_DIR"),
        first_call_s=first,
        warm_s=median,
        controller_steps_per_s=a.batch * a.steps / median,
        rmse_0=float(metrics["rmse"][0]),
        versions=provenance.versions(),
    )
    with open(a.out, "a") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps(row))


if __name__ == "__main__":
    main()
