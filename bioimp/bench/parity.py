"""The parity row: a JAX backend on this device against the MuJoCo C oracle (float64)."""

from __future__ import annotations

import numpy as np

from bioimp import sim
from bioimp.bench._workload import gains
from bioimp.bench.row import Row
from bioimp.bench.sizes import DEFAULT_STEPS

PARITY_BATCH = 64
# float32 MJX against float64 C over 1 s (2000 steps): tests/test_sim.py's tolerance
PARITY_RTOL = 1e-3


def relative_errors(got: dict, ref: dict) -> dict:
    """Per metric: the largest |got - ref| over the batch over the largest |ref|.

    Args:
      got: metric name -> array, the backend under test.
      ref: metric name -> array, the reference backend.

    Returns:
      Metric name -> relative error; infinite where one side is non-finite and the other is
      not (one backend diverged alone), and under ``"workload"`` when the reference diverged
      at all (a benchmark must not).
    """
    rel = {}
    for name, r in ref.items():
        r = np.asarray(r, float)
        g = np.asarray(got[name], float)
        if not np.array_equal(np.isfinite(r), np.isfinite(g)):
            rel[name] = float("inf")
            continue
        ok = np.isfinite(r)
        diff = np.abs(g[ok] - r[ok]).max(initial=0.0)
        scale = np.abs(r[ok]).max(initial=0.0)
        rel[name] = float(diff / scale) if scale > 0 else float(diff)
    if "diverged" in ref and np.any(np.asarray(ref["diverged"])):
        rel["workload"] = float("inf")
    return rel


def parity_row(
    model,
    params,
    batch: int = PARITY_BATCH,
    steps: int = DEFAULT_STEPS,
    backend: str = "mjx",
) -> Row:
    """A JAX backend (``backend``) on this device against the MuJoCo C oracle (float64) on the
    same configurations.

    The test suite checks parity on the CPU; this row checks it where the numbers are made (a
    GPU's arithmetic differs: fused multiply-adds, reduction order, library kernels).

    Args:
      model: the robot.
      params: the DMP reference.
      batch: configurations.
      steps: control steps.
      backend: ``"mjx"`` or ``"chain"``.

    Returns:
      A parity row: ``device``, ``rel_error`` (`relative_errors` per metric), its maximum
      ``max_rel_error``, ``tolerance`` (`PARITY_RTOL`) and ``within_tolerance``.
    """
    g = gains(model.nu, batch)
    runs = {
        name: sim.simulate(model, params, g, n_steps=steps, backend=name).metrics
        for name in (backend, "mujoco")
    }
    rel = relative_errors(runs[backend], runs["mujoco"])
    worst = max(rel.values())
    return Row(
        backend,
        "parity",
        batch,
        steps,
        extra=dict(
            device=sim.device_name(),
            max_rel_error=worst,
            rel_error=rel,
            within_tolerance=bool(worst <= PARITY_RTOL),
            tolerance=PARITY_RTOL,
        ),
    )
