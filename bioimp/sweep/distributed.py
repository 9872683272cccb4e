"""More than one machine: the same chunks as Ray tasks (optional extra ``bioimp[ray]``).

Each task rebuilds the plan from the spec (so it evaluates exactly what a local run would, with the
same chunk shapes and program), evaluates its chunk, and writes its own Parquet file into the
shared output directory. Tasks ask for one GPU each where the cluster has GPUs, and are retried.
"""

from __future__ import annotations

import dataclasses
import time

from bioimp.errors import BioimpError

MAX_RETRIES = 3


def _remote_chunk(spec, backend, chunk_size, index, out_dir):
    from bioimp.sweep import execute
    from bioimp.sweep import plan as planning

    t = time.perf_counter()
    plan = planning.make(spec, backend=backend, chunk_size=chunk_size)
    execute.write_chunk(out_dir, index, execute.evaluate_chunk(plan, index))
    return index, time.perf_counter() - t


def run_chunks(spec, plan, out_dir, todo, address, stop_after=None):
    """Yield (chunk index, wall s) as the Ray tasks finish."""
    try:
        import ray
    except ImportError:
        raise BioimpError(
            "--ray: Ray is not installed; pip install 'bioimp[ray]'"
        ) from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        gpus = ray.cluster_resources().get("GPU", 0)
        task = ray.remote(num_gpus=1 if gpus else 0, max_retries=MAX_RETRIES)(
            _remote_chunk
        )
        todo = todo if stop_after is None else todo[:stop_after]
        spec = dataclasses.replace(spec)  # a plain, picklable copy
        pending = [
            task.remote(spec, plan.backend, plan.chunk_size, i, out_dir) for i in todo
        ]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started_here:
            ray.shutdown()
