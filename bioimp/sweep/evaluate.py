"""One chunk of a sweep: its configurations simulated in one call, scored, as a table of rows.

Used by the local loop (`bioimp.sweep.execute`) and by Ray tasks (`bioimp.sweep.distributed`)
alike, so both compute every row the same way.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from bioimp import metrics as loop_metrics
from bioimp import params, sim
from bioimp.sim import _devices
from bioimp.sweep import plan as planning

SCALAR_METRICS = (
    loop_metrics.SCALAR_METRICS + loop_metrics.FLAG_METRICS
)  # a column each


def evaluate_chunk(plan: planning.Plan, chunk: planning.Chunk) -> pa.Table:
    """Simulate ``chunk`` and return its rows (real configurations only)."""
    return launch(plan, chunk)()


def launch(plan: planning.Plan, chunk: planning.Chunk):
    """Start simulating ``chunk``; returns ``finish() -> rows``. On a JAX backend the call
    returns once the program is dispatched and ``finish`` waits for its results, so a caller
    can prepare and dispatch the next chunk before it writes this one (`bioimp.sweep.execute`); on the C backend
    the work is done before it returns."""
    pad = plan.backend in sim.JAX_BACKENDS
    ids, gains, goal, tau, weights, plant = planning.chunk_inputs(plan, chunk, pad=pad)
    if pad:
        gains, goal, tau, weights, plant = _devices.shard(
            (gains, goal, tau, weights, plant)
        )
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
        plant=plant,
    )

    def finish() -> pa.Table:
        metrics = {k: np.asarray(v)[: len(ids)] for k, v in result.metrics.items()}
        return rows(plan, chunk, metrics)

    return finish


def failed(metrics: dict, max_saturation: float) -> np.ndarray:
    """The sweeps' failure rule: diverged, or a motor at its torque limit in more than
    ``max_saturation`` of the steps (`bioimp.metrics`' ``saturation``). A failed configuration
    scores inf."""
    return np.asarray(metrics["diverged"]) | ~(
        np.asarray(metrics["saturation"]) <= max_saturation
    )


def rows(plan: planning.Plan, chunk: planning.Chunk, metrics: dict) -> pa.Table:
    ids = chunk.ids
    cols = {
        "config_id": pa.array(ids, pa.int64()),
        "chunk_id": pa.array(np.full(len(ids), chunk.start), pa.int64()),
    }
    for name, values in plan.values.items():
        cols[name] = pa.array(values[ids], pa.float64())
    effective = params.effective_columns(
        planning.gain_fields(plan, ids),
        [a.param for a in plan.spec.axes],
        plan.joint_names,
    )
    for (
        name,
        values,
    ) in effective.items():  # the gains simulated, e.g. beta after beta.scale
        cols[name] = pa.array(values, pa.float64())
    for name in SCALAR_METRICS:
        v = metrics[name]
        cols[name] = pa.array(v, pa.bool_() if v.dtype == bool else pa.float64())
    for name in ("stiffness_mean", "stiffness_final"):
        for j, joint in enumerate(plan.joint_names):
            cols[f"{name}.{joint}"] = pa.array(metrics[name][:, j], pa.float64())
    w = plan.spec.score
    bad = failed(metrics, w["max_saturation"])
    score = w["tracking"] * metrics["rmse"].astype(float) + w["effort"] * metrics[
        "effort"
    ].astype(float)
    score = np.where(bad | ~np.isfinite(score), np.inf, score)
    cols["failed"] = pa.array(bad, pa.bool_())
    cols["score"] = pa.array(score, pa.float64())
    return pa.table(cols)
