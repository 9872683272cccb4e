"""More than one machine: the same chunks as Ray tasks (optional extra ``bioimp[ray]``).

Each task rebuilds the plan from the spec (so it evaluates exactly what a local run would, with the
same chunk shapes and program, and checks that it reads the same task files), evaluates its chunk,
and writes its own verified Parquet file into the shared output directory. Tasks ask for one GPU
each where the cluster has GPUs, and are retried.

`connect` is called before anything is written and before JAX starts its threads: a cluster that
does not answer is a named error within `CONNECT_TIMEOUT_S`, and a local Ray instance is started
while this process still has a single thread (Ray forks its processes from it).
"""

from __future__ import annotations

import dataclasses
import socket
import time

from bioimp import _xla
from bioimp.errors import BioimpError
from bioimp.sweep.spec import JAX_BACKENDS

MAX_RETRIES = 3
CONNECT_TIMEOUT_S = 10.0


def _remote_chunk(spec, backend, chunk_size, chunk, out_dir, spec_hash, precision=None):
    """One chunk on a worker; ``spec_hash`` and ``precision`` (`bioimp._xla.mjx_precision`)
    are the driver's, so that a worker whose rows would not mix with the driver's refuses."""
    from bioimp.sweep import plan as planning
    from bioimp.sweep import store
    from bioimp.sweep.evaluate import evaluate_chunk

    t = time.perf_counter()
    plan = planning.make(spec, backend=backend, chunk_size=chunk_size)
    if plan.spec_hash != spec_hash:
        here = _xla.mjx_precision() if backend in JAX_BACKENDS else None
        if here != precision:  # float32 is None: MJX's default
            raise BioimpError(
                f"--ray: a worker on {socket.gethostname()} runs "
                f"{'MJX' if backend == 'mjx' else backend} in {here or 'float32'}, "
                f"the driver in {precision or 'float32'}; set JAX_ENABLE_X64 alike on every "
                "node (its rows would not mix with the driver's)"
            )
        raise BioimpError(  # another bioimp on this node: its rows would not mix
            f"--ray: a worker on {socket.gethostname()} computes spec hash {plan.spec_hash}, "
            f"the driver {spec_hash}; install the same bioimp on every node"
        )
    table = evaluate_chunk(plan, chunk)
    store.write_chunk(out_dir, chunk.start, table, plan.spec_hash)
    return chunk, time.perf_counter() - t


def _check_reachable(address: str) -> None:
    """A TCP connection to a ``host:port`` (or ``ray://host:port``) address, or a named error."""
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise BioimpError(
            f"--ray-address: {address!r} is not host:port, ray://host:port or auto"
        )
    try:
        with socket.create_connection(
            (host or "127.0.0.1", int(port)), CONNECT_TIMEOUT_S
        ):
            pass
    except OSError as err:
        raise BioimpError(
            f"--ray-address: nothing answers at {address} ({err.strerror or err}); is a Ray "
            "head running there (ray start --head)?"
        ) from None


@dataclasses.dataclass
class Cluster:
    """A connection to Ray, started here (``started_here``) or joined."""

    started_here: bool

    def run_chunks(self, plan, out_dir, chunks):
        """Yield (chunk, wall s) as the Ray tasks finish."""
        import ray

        gpus = ray.cluster_resources().get("GPU", 0)
        task = ray.remote(num_gpus=1 if gpus else 0, max_retries=MAX_RETRIES)(
            _remote_chunk
        )

        spec = dataclasses.replace(plan.spec)  # a plain, picklable copy
        precision = _xla.mjx_precision() if plan.backend in JAX_BACKENDS else None
        pending = [
            task.remote(
                spec,
                plan.backend,
                plan.chunk_size,
                c,
                out_dir,
                plan.spec_hash,
                precision,
            )
            for c in chunks
        ]
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                yield ray.get(ready[0])
        finally:
            for ref in pending:  # interrupted: stop what has not finished
                ray.cancel(ref, force=True)

    def close(self) -> None:
        import ray

        if self.started_here:
            ray.shutdown()


def connect(address: str | None) -> Cluster:
    """Join the Ray cluster at ``address`` (``"auto"``: the one this machine belongs to), or
    start a local Ray instance for ``None``.

    Raises:
      BioimpError: Ray is not installed, or the cluster does not answer.
    """
    try:
        import ray
    except ImportError:
        raise BioimpError(
            "--ray: Ray is not installed; pip install 'bioimp[ray]'"
        ) from None
    if ray.is_initialized():
        return Cluster(started_here=False)
    if address not in (None, "auto"):
        _check_reachable(address)
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    except (ConnectionError, RuntimeError, TimeoutError) as err:
        raise BioimpError(
            f"--ray-address: could not join Ray at {address}: {err}"
        ) from None
    return Cluster(started_here=True)
