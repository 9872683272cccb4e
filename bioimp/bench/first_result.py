"""One fresh process's first result: the child process of the compile-cache rows.

    python -m bioimp.bench.first_result --batch 4096 --steps 2000 --cache-dir DIR [--backend B]

turns on JAX's persistent compilation cache in ``DIR``, runs a JAX backend's (default MJX's)
forward of the benchmark
workload twice and prints one JSON line: when the first result was ready (``result_at``, the
epoch time, so the parent can count from the process launch), the first call and the second,
warm call. Run twice on one cache, the first process compiles and the second reads the cache.
This module is run, not imported by `bioimp.bench`, so ``-m`` finds it unloaded.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

import bioimp
from bioimp import sim
from bioimp.bench._workload import workload


def measure(batch: int, steps: int, cache_dir: str, backend: str = "mjx") -> dict:
    """Time the first and a second forward run of the workload in this process.

    Args:
      batch: configurations.
      steps: control steps.
      cache_dir: the persistent compilation cache's directory.
      backend: the JAX backend.

    Returns:
      ``result_at`` (epoch seconds when the first result was ready), ``first_call_s`` and
      ``run_s`` (the second call).
    """
    bioimp.enable_compilation_cache(cache_dir)
    model, params, gains = workload(batch)
    run = lambda: jax.block_until_ready(
        sim.simulate(model, params, gains, n_steps=steps, backend=backend).metrics
    )
    t0 = time.perf_counter()
    run()
    result_at = time.time()
    t1 = time.perf_counter()
    run()
    t2 = time.perf_counter()
    return dict(result_at=result_at, first_call_s=t1 - t0, run_s=t2 - t1)


def main(argv: list[str] | None = None) -> None:
    """Parse ``--batch``, ``--steps``, ``--cache-dir``, ``--backend``; print `measure`'s dict
    as JSON."""
    ap = argparse.ArgumentParser(
        prog="python -m bioimp.bench.first_result",
        description=__doc__.splitlines()[0],
    )
    ap.add_argument("--batch", type=int, required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--cache-dir", required=True)
    ap.add_argument("--backend", choices=sim.JAX_BACKENDS, default="mjx")
    args = ap.parse_args(argv)
    result = measure(args.batch, args.steps, args.cache_dir, args.backend)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
