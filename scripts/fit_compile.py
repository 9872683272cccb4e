"""Where a fit's compile goes: the bench's fit problem (`bioimp.bench.fitting.fit_problem`),
its compiled step (`bioimp.fit.Problem.step`) traced, lowered and compiled, each stage timed,
with JAX's own compile events (tracing, lowering to MLIR, the backend's compile) summed.

    python scripts/fit_compile.py OUT.jsonl [--gradient forward,reverse] [--starts 8]
        [--steps 10000] [--backend chain] [--kernel] [--trace-only]

One JSON row per gradient mode, appended to OUT.jsonl (and printed) as it is measured; run
each in a fresh process (no persistent compilation cache is set here). The step is the one
`bioimp.fit.Problem.step` runs, jitted here without its kept program. ``--kernel`` traces
the chain backend's Pallas kernels' rule of each mode (``"pallas-jvp"`` forward,
``"pallas"`` reverse) on any host, as a GPU runs them, by replacing the private
`bioimp.fit.problem._kernel`; with ``--trace-only`` the row holds the trace alone (a CPU host
cannot lower those kernels).
"""

import argparse
import collections
import json
import os
import time

import jax

from bioimp import sim
from bioimp.bench import fitting
from bioimp.fit import problem as fit_problem


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--gradient", default="forward,reverse")
    p.add_argument("--starts", type=int, default=8)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--backend", default="chain")
    p.add_argument("--kernel", action="store_true")
    p.add_argument("--trace-only", action="store_true")
    a = p.parse_args()
    events = collections.Counter()
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: events.__setitem__(name, events[name] + secs)
    )
    for gradient in a.gradient.split(","):
        events.clear()
        if a.kernel:
            rule = "pallas-jvp" if gradient == "forward" else "pallas"
            fit_problem._kernel = lambda problem, rule=rule: rule
        problem, published = fitting.fit_problem(a.steps, gradient, a.backend)
        z = jax.numpy.zeros((a.starts, len(published)), jax.numpy.float32)
        _ = problem.reference  # the DMP fit and its rollout, outside the trace's time
        t0 = time.perf_counter()
        traced = jax.jit(fit_problem._setup(problem)).trace(z)
        t1 = time.perf_counter()
        if a.trace_only:
            row = dict(
                gradient=gradient,
                backend=problem.backend,
                kernel=fit_problem._kernel(problem),
                starts=a.starts,
                steps=a.steps,
                device=sim.device_name(),
                trace_s=t1 - t0,
            )
            _emit(a.out, row)
            continue
        lowered = traced.lower()
        t2 = time.perf_counter()
        compiled = lowered.compile()
        t3 = time.perf_counter()
        jax.block_until_ready(compiled(z))
        t4 = time.perf_counter()
        text = lowered.as_text()
        row = dict(
            gradient=gradient,
            backend=problem.backend,
            starts=a.starts,
            steps=a.steps,
            device=sim.device_name(),
            trace_s=t1 - t0,
            lower_s=t2 - t1,
            compile_s=t3 - t2,
            first_run_s=t4 - t3,
            triton_calls=text.count("__gpu$xla.gpu.triton"),
            events_s={k.rsplit("/", 1)[-1]: v for k, v in events.items()},
            triton_ptxas_flags=os.environ.get("JAX_TRITON_PTXAS_EXTRA_FLAGS", ""),
        )
        _emit(a.out, row)
        del compiled, lowered, traced


def _emit(path, row):
    line = json.dumps(row, default=float)
    print(line, flush=True)
    with open(path, "a") as f:
        f.write(line + "\n")


if __name__ == "__main__":
    main()
