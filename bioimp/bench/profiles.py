"""The profile rows: kernel-level traces of the forward and gradient programs
(`bioimp.bench.profiling`), each with its step's memory traffic against the device's
bandwidth."""

from __future__ import annotations

import gzip
import os

from bioimp.bench import profiling
from bioimp.bench._workload import forward_fn, gains, gradient_fn
from bioimp.bench.row import Row


def profile_rows(
    model,
    params,
    batch: int,
    steps: int,
    log_dir: str,
    forward_batch=None,
    backend: str = "mjx",
    **options,
) -> list[Row]:
    """Kernel-level profiles (`bioimp.bench.profiling`) of the forward and gradient programs,
    each with its step's memory traffic against the device's bandwidth.

    Args:
      model: the robot.
      params: the DMP reference.
      batch: the gradient's configurations.
      steps: control steps of the traced programs.
      log_dir: where the traces go.
      forward_batch: the forward's configurations (default ``batch``).
      backend: ``"mjx"`` or ``"chain"``.
      **options: extra `bioimp.simulate` options.

    Returns:
      Two rows, ``profile-forward`` and ``profile-gradient``, with ``trace`` (its path),
      ``hlo`` (the program's optimised HLO text beside it, gzipped) and ``profile``
      (`profiling.summarize` with the HLO's kernel bytes, and ``traffic``: `profiling.traffic`).
    """
    bandwidth = profiling.copy_bandwidth()
    rows = []
    for mode, make, size in (
        ("forward", forward_fn, forward_batch or batch),
        ("gradient", gradient_fn, batch),
    ):
        g = gains(model.nu, size)
        compiled = make(model, params, steps, backend, **options).lower(g).compile()
        path = profiling.trace(compiled, (g,), log_dir)
        hlo = compiled.as_text()
        hlo_path = os.path.join(os.path.dirname(path), profiling.HLO_FILE)
        with gzip.open(hlo_path, "wt") as f:
            f.write(hlo)
        summary = profiling.summarize(path, steps, hlo=hlo)
        summary["loops"] = profiling.loop_kernels(hlo, steps)
        cost = profiling.step_cost(
            lambda unroll, make=make: make(
                model, params, steps, backend, **{**options, "unroll": unroll}
            ),
            (g,),
        )
        summary["traffic"] = profiling.traffic(
            cost, summary["us_per_step"], bandwidth, size
        )
        rows.append(
            Row(
                backend,
                f"profile-{mode}",
                size,
                steps,
                dict(options),
                extra=dict(trace=path, hlo=hlo_path, profile=summary),
            )
        )
    return rows
