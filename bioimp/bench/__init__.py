"""Throughput of the closed loop: controller-steps per second on each backend, on one machine.

A controller-step is one control period of one configuration (DMP step, law, torque, physics
step); throughput is batch x steps / wall time of a compiled run, with the compile time (first
call minus a warm one) reported apart. Every result records the device, the versions and the
sizes, so numbers can be compared only where those match.

Modules: `sizes` (names and default sizes), `_workload` (what is measured: the package's
`workload` function), `row` (`Row`, one measurement), `timing` (how a compiled program is
timed), one module per kind of row (`throughput`, `host`, `parity`, `compile_cache`,
`profiles`, `fitting`), `runner` (`run`, the quick table, and `suite` over its registry of
parts), `profiling` (kernel summaries of profiler traces), `report` (text, markdown, JSON) and
`first_result` (the compile-cache rows' child process). Only `sizes` loads with the package; every other name loads
on first use, so the command line's options get their defaults without importing JAX.
"""

import importlib

from bioimp.bench.sizes import (
    BENCH_BACKENDS,
    DEFAULT_BATCH,
    DEFAULT_PARTS,
    DEFAULT_STEPS,
    GRAD_BATCH,
    JAX_BENCH_BACKENDS,
    PROFILE_STEPS,
    SUITE_BACKENDS,
    SUITE_BATCHES,
    SUITE_PARTS,
)

# the rest loads on first use (PEP 562)
_LAZY = {
    "profiling": None,
    **{
        name: "runner"
        for name in ("PARTS", "check_names", "check_variants", "run", "suite")
    },
    "Row": "row",
    **{name: "throughput" for name in ("forward_row", "gradient_row", "random_plants")},
    **{name: "parity" for name in ("PARITY_RTOL", "parity_row", "relative_errors")},
    **{name: "fitting" for name in ("fit_problem", "fit_rows")},
    "compiled_memory": "timing",
    "warm_runs": "timing",
    **{
        name: "report"
        for name in (
            "append_row",
            "markdown",
            "row_line",
            "table",
            "write_json",
            "write_markdown",
        )
    },
    **{
        name: "_workload"
        for name in ("Workload", "forward_fn", "gradient_fn", "workload")
    },
}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'bioimp.bench' has no attribute {name!r}")
    module = _LAZY[name]
    if module is None:
        return importlib.import_module(f"bioimp.bench.{name}")
    value = getattr(importlib.import_module(f"bioimp.bench.{module}"), name)
    globals()[name] = value
    return value


__all__ = [
    "BENCH_BACKENDS",
    "DEFAULT_BATCH",
    "DEFAULT_PARTS",
    "DEFAULT_STEPS",
    "GRAD_BATCH",
    "JAX_BENCH_BACKENDS",
    "PARITY_RTOL",
    "PARTS",
    "PROFILE_STEPS",
    "Row",
    "SUITE_BACKENDS",
    "SUITE_BATCHES",
    "SUITE_PARTS",
    "Workload",
    "append_row",
    "check_names",
    "check_variants",
    "compiled_memory",
    "fit_problem",
    "fit_rows",
    "forward_fn",
    "forward_row",
    "gradient_fn",
    "gradient_row",
    "markdown",
    "parity_row",
    "profiling",
    "random_plants",
    "relative_errors",
    "row_line",
    "run",
    "suite",
    "table",
    "warm_runs",
    "workload",
    "write_json",
    "write_markdown",
]
