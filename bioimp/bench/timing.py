"""How a compiled program is timed and measured: `warm_runs` (a first call, then the median of
warm ones), XLA's memory analysis and the device's peak memory."""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

WARM_RUNS = 3  # timed repeats of a compiled program; rows report their median
WARM_BUDGET_S = 20.0  # ... fewer where one run is long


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


def peak_device_bytes():
    """The device's peak bytes in use so far, None where it does not report them."""
    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def check_not_diverged(metrics) -> None:
    """Refuse a timing of a workload that diverged: its rate would not be the loop's."""
    if np.any(np.asarray(metrics["diverged"])):
        raise RuntimeError("the benchmark workload diverged")
