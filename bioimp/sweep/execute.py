"""Running a plan: one compiled, vmapped call per chunk, one Parquet file per chunk, resumable.

Layout of an output directory::

    OUT/spec.toml             the spec as given (a copy)
    OUT/sweep.json            resolved spec, spec hash, seed, versions, backend, device, timings
    OUT/results/chunk-00000.parquet ...   one row per configuration

Chunk files are written to a temporary name and renamed, and carry the spec hash in their Parquet
metadata; a rerun skips every chunk whose file is there with the same hash (resume), and refuses a
directory that holds another spec's results. On the MJX backend every chunk has the same shape
(the last is padded), so the program compiles once; JAX's persistent compilation cache is on, so a
second run does not compile at all; and with several local devices each chunk's configuration axis
is sharded over all of them (`jax.sharding`).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bioimp import _xla, provenance, sim
from bioimp import metrics as loop_metrics
from bioimp.errors import BioimpError
from bioimp.sweep import plan as planning
from bioimp.sweep.spec import SweepSpec

RESULTS = "results"
HASH_KEY = b"bioimp.spec_hash"
CHUNK_KEY = b"bioimp.chunk"
SCALAR_METRICS = (
    loop_metrics.SCALAR_METRICS + loop_metrics.FLAG_METRICS
)  # a column each


def chunk_path(out_dir: str, index: int) -> str:
    return os.path.join(out_dir, RESULTS, f"chunk-{index:05d}.parquet")


def _shard(tree):
    """Put the configuration axis of every leaf across all local devices (no-op with one)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.local_devices()
    if len(devices) == 1:
        return tree
    mesh = Mesh(np.array(devices), ("config",))
    sharding = NamedSharding(mesh, PartitionSpec("config"))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, sharding), tree)


def evaluate_chunk(plan: planning.Plan, index: int) -> pa.Table:
    """Simulate chunk ``index`` and return its rows (real configurations only)."""
    pad = plan.backend == "mjx"
    ids, gains, goal, tau, weights = planning.chunk_inputs(plan, index, pad=pad)
    if plan.backend == "mjx":
        gains, goal, tau, weights = _shard((gains, goal, tau, weights))
    result = sim.simulate(
        plan.model,
        plan.reference,
        gains,
        n_steps=plan.n_steps,
        backend=plan.backend,
        force=plan.profiles,
        force_weights=weights,
        goal=goal,
        tau=tau,
    )
    metrics = {k: np.asarray(v)[: len(ids)] for k, v in result.metrics.items()}
    return rows(plan, index, ids, metrics)


def rows(plan: planning.Plan, index: int, ids: np.ndarray, metrics: dict) -> pa.Table:
    cols = {
        "config_id": pa.array(ids, pa.int64()),
        "chunk_id": pa.array(np.full(len(ids), index), pa.int32()),
    }
    for name, values in plan.values.items():
        cols[name] = pa.array(values[ids], pa.float64())
    for name in SCALAR_METRICS:
        v = metrics[name]
        cols[name] = pa.array(v, pa.bool_() if v.dtype == bool else pa.float64())
    for name in ("stiffness_mean", "stiffness_final"):
        for j, joint in enumerate(plan.joint_names):
            cols[f"{name}.{joint}"] = pa.array(metrics[name][:, j], pa.float64())
    w = plan.spec.score
    score = w["tracking"] * metrics["rmse"].astype(float) + w["effort"] * metrics[
        "effort"
    ].astype(float)
    score = np.where(metrics["diverged"] | ~np.isfinite(score), np.inf, score)
    cols["score"] = pa.array(score, pa.float64())
    table = pa.table(cols)
    return table.replace_schema_metadata(
        {HASH_KEY: plan.spec_hash.encode(), CHUNK_KEY: str(index).encode()}
    )


def write_chunk(out_dir: str, index: int, table: pa.Table) -> str:
    path = chunk_path(out_dir, index)
    tmp = f"{path}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, path)  # atomic: a chunk file is complete or absent
    return path


def chunk_done(out_dir: str, index: int, spec_hash: str) -> bool:
    path = chunk_path(out_dir, index)
    if not os.path.exists(path):
        return False
    try:
        meta = pq.read_schema(path).metadata or {}
    except (pa.ArrowInvalid, OSError):
        return False  # unreadable: compute it again
    if meta.get(HASH_KEY, b"").decode() != spec_hash:
        raise BioimpError(
            f"out: {path} belongs to another sweep spec (hash {meta.get(HASH_KEY, b'?').decode()}"
            f", this one is {spec_hash}); use another --out or --overwrite"
        )
    return True


def prepare_dir(
    out_dir: str, spec: SweepSpec, plan: planning.Plan, overwrite: bool
) -> None:
    meta_path = os.path.join(out_dir, "sweep.json")
    if overwrite and os.path.isdir(out_dir):
        shutil.rmtree(out_dir)
    if os.path.exists(meta_path):
        with open(meta_path) as fh:
            old = json.load(fh).get("spec_hash")
        if old != plan.spec_hash:
            raise BioimpError(
                f"out: {out_dir} holds the results of another sweep spec (hash {old}, this one "
                f"is {plan.spec_hash}); use another --out or --overwrite"
            )
    os.makedirs(os.path.join(out_dir, RESULTS), exist_ok=True)
    if spec.source:
        shutil.copyfile(spec.source, os.path.join(out_dir, "spec.toml"))


def metadata(plan: planning.Plan, status: str, **extra) -> dict:
    return {
        "status": status,
        "spec_hash": plan.spec_hash,
        "spec": plan.spec.to_json(),
        "seed": plan.spec.seed,
        "task": plan.task.settings(),
        "backend": plan.backend,
        "n_configs": plan.n_configs,
        "n_steps": plan.n_steps,
        "chunk_size": plan.chunk_size,
        "n_chunks": plan.n_chunks,
        "environment": provenance.environment(),
        **extra,
    }


def run(
    spec: SweepSpec,
    out_dir,
    *,
    backend: str | None = None,
    chunk_size: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    ray_address: str | None | bool = False,
    stop_after: int | None = None,
) -> dict:
    """Run (or resume) a sweep into ``out_dir``; returns the metadata written to sweep.json.

    Args:
      spec: a loaded spec (`bioimp.sweep.spec.load`).
      out_dir: the output directory.
      backend, chunk_size: override the spec's.
      overwrite: delete ``out_dir`` first instead of resuming.
      progress: show a progress bar (on stderr).
      ray_address: False for a local run; None or ``"auto"``/an address to run the chunks as Ray
        tasks (None starts a local Ray instance).
      stop_after: stop after computing this many chunks (used to test resuming).
    """
    out_dir = os.fspath(out_dir)
    plan = planning.make(spec, backend=backend, chunk_size=chunk_size)
    if plan.backend == "mjx":
        _xla.enable_compilation_cache()
    prepare_dir(out_dir, spec, plan, overwrite)
    todo = [
        i for i in range(plan.n_chunks) if not chunk_done(out_dir, i, plan.spec_hash)
    ]
    done_before = plan.n_chunks - len(todo)
    provenance.write_json(
        os.path.join(out_dir, "sweep.json"), metadata(plan, "running")
    )
    bar = _progress_bar(plan, done_before, progress)
    t0 = time.perf_counter()
    timings = []
    if ray_address is False:
        for count, index in enumerate(todo):
            if stop_after is not None and count >= stop_after:
                break
            t = time.perf_counter()
            write_chunk(out_dir, index, evaluate_chunk(plan, index))
            timings.append(time.perf_counter() - t)
            _advance(bar, plan, index, timings)
    else:
        from bioimp.sweep import distributed

        for index, wall in distributed.run_chunks(
            spec, plan, out_dir, todo, ray_address, stop_after
        ):
            timings.append(wall)
            _advance(bar, plan, index, timings)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    complete = all(os.path.exists(chunk_path(out_dir, i)) for i in range(plan.n_chunks))
    computed = sum(len(plan.chunk_ids(i)) for i in todo[: len(timings)])
    steps = computed * plan.n_steps
    meta = metadata(
        plan,
        "complete" if complete else "partial",
        chunks_computed=len(timings),
        chunks_resumed=done_before,
        wall_s=wall,
        first_chunk_s=timings[0] if timings else None,
        steps_per_s=steps / wall if wall > 0 and steps else None,
        steps_per_s_after_first=(
            (steps - len(plan.chunk_ids(todo[0])) * plan.n_steps) / sum(timings[1:])
            if len(timings) > 1
            else None
        ),
        runner="ray" if ray_address is not False else "local",
    )
    provenance.write_json(os.path.join(out_dir, "sweep.json"), meta)
    return meta


def _progress_bar(plan, done_before: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    initial = sum(len(plan.chunk_ids(i)) for i in range(done_before))
    return tqdm(
        total=plan.n_configs,
        initial=initial,
        unit="cfg",
        desc=f"{plan.spec.name} [{plan.backend}, {plan.n_chunks} chunks]",
        file=sys.stderr,
        dynamic_ncols=True,
    )


def _advance(bar, plan, index: int, timings: list) -> None:
    if bar is None:
        return
    n = len(plan.chunk_ids(index))
    bar.update(n)
    bar.set_postfix_str(
        f"chunk {index + 1}/{plan.n_chunks}, "
        f"{n * plan.n_steps / timings[-1] / 1e3:,.0f}k steps/s"
    )
