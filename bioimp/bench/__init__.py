"""Throughput of the closed loop: controller-steps per second on each backend, on one machine.

A controller-step is one control period of one configuration (DMP step, law, torque, physics
step); throughput is batch x steps / wall time of a compiled run, with the compile time (first
call minus a warm one) reported apart. Every result records the device, the versions and the
sizes, so numbers can be compared only where those match.

Modules: `workload` (what is measured), `harness` (how it is timed: rows, `run`, `suite`),
`profiling` (kernel summaries of profiler traces), `report` (text, markdown, JSON) and
`first_result` (the compile-cache rows' child process). The package re-exports the function
`workload`, so ``bioimp.bench.workload`` names it, not its module; import the module's other
names with ``from bioimp.bench.workload import ...``.
"""

from bioimp.bench import profiling
from bioimp.bench.harness import (
    BENCH_BACKENDS,
    DEFAULT_BATCH,
    DEFAULT_PARTS,
    DEFAULT_STEPS,
    GRAD_BATCH,
    PARITY_RTOL,
    PROFILE_STEPS,
    SUITE_BATCHES,
    SUITE_PARTS,
    check_names,
    check_variants,
    compiled_memory,
    fit_problem,
    fit_rows,
    forward_row,
    gradient_row,
    parity_row,
    relative_errors,
    run,
    suite,
)
from bioimp.bench.report import (
    append_row,
    markdown,
    row_line,
    table,
    write_json,
    write_markdown,
)
from bioimp.bench.workload import Workload, forward_fn, gradient_fn, workload

__all__ = [
    "BENCH_BACKENDS",
    "DEFAULT_BATCH",
    "DEFAULT_PARTS",
    "DEFAULT_STEPS",
    "GRAD_BATCH",
    "PARITY_RTOL",
    "PROFILE_STEPS",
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
    "relative_errors",
    "row_line",
    "run",
    "suite",
    "table",
    "workload",
    "write_json",
    "write_markdown",
]
