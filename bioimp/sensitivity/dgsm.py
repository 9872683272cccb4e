"""Derivative-based global sensitivity measures (DGSM), the derivatives by autodiff (a JAX backend).

Sobol' and Kucherenko (2009): for a parameter u_i uniform on [0, 1] (the study's unit cube:
linear in the value, or in its logarithm for a log-scaled parameter, `bioimp.sensitivity.methods`),

    vi_i   = E[(df/du_i)^2]                   (the mean squared derivative over the samples)
    dgsm_i = vi_i / (pi^2 Var f)              (an upper bound on Sobol's total index ST_i)

The samples are ``base_samples`` points of a scrambled Sobol' sequence (`SALib.sample.sobol`'s
generator family, here `scipy.stats.qmc.Sobol` seeded by the spec's seed), evaluated as a sweep of
points (chunked, vmapped, sharded, one verified Parquet file per chunk, resumable); each chunk's
derivatives are one forward-mode run (`jax.jvp`, one tangent per parameter, vmapped) through
`bioimp.simulate` on a JAX backend, written beside the metrics as columns ``d(<metric>)/d(<parameter>)``
(`column`, in unit-cube coordinates). The estimator is ours: SALib's `SALib.analyze.dgsm` takes
its derivatives by finite differences of its own perturbed sample (`SALib.sample.finite_diff`),
which is what autodiff replaces here; the formulas are those above. The 95 % half-widths are
bootstrap ones (resampling the samples, ``bootstrap`` times, seeded).

Parameters: gains, plant (``model.*``) parameters and the DMP's goal offsets and tau
(``task.goal_offset``, ``task.tau``), each held to central differences (tests); the force
profiles' weights (``task.force_scale``, ``task.payload_mass``) are refused by name. The score's derivative is that of tracking * rmse + effort * effort (no failure rule: a derivative has
no saturation threshold). Diverged samples (a non-finite metric or derivative) are counted; above
``max_diverged`` the metric is refused, at or below it they are left out of the means.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa

from bioimp import _xla, adaptation, params, sim
from bioimp.errors import BioimpError
from bioimp.sim import _devices
from bioimp.sweep import evaluate
from bioimp.sweep import plan as planning

CONF_Z = 1.959963984540054  # the 95 % two-sided normal quantile
KINDS = ("gain", "model", "condition")


def column(metric: str, name: str) -> str:
    """The samples' column of d(metric)/d(u) for parameter ``name``."""
    return f"d({metric})/d({name})"


def check_params(axes) -> None:
    for axis in axes:
        p = axis.param
        if p.kind not in KINDS or (
            p.kind == "condition" and p.target not in ("goal_offset", "tau")
        ):
            raise BioimpError(
                f"axes.{axis.name}: DGSM takes derivatives with respect to gains, plant "
                "(model.*) parameters, goal offsets and tau (task.goal_offset, task.tau) only, "
                "not along the force profiles' weights (task.force_scale, task.payload_mass); "
                'study those with method = "morris" or "sobol"'
            )


def unit_jacobian(axes, values: np.ndarray) -> np.ndarray:
    """(c, P) d(value)/d(u) of each parameter at ``values`` (c, P): the range's width, or the
    value times log(hi / lo) for a log-scaled one (`bioimp.sweep.design.from_unit`)."""
    out = np.empty_like(values, dtype=float)
    for i, axis in enumerate(axes):
        lo, hi = axis.range
        if axis.scale == "log":
            out[:, i] = values[:, i] * np.log(hi / lo)
        else:
            out[:, i] = hi - lo
    return out


def evaluator(spec):
    """``(plan, chunk) -> rows``: the chunk's metrics as a sweep's rows (`bioimp.sweep.evaluate`)
    and, per metric of ``spec``, its derivative along each parameter's unit coordinate."""
    axes = spec.sweep.axes
    names = [a.name for a in axes]
    param_list = [a.param for a in axes]
    dtype = _xla.mjx_dtype()  # float32, or float64 under JAX_ENABLE_X64
    compiled = {}

    def program(plan):
        base = {**plan.task.gains, **plan.spec.fixed}
        weights = plan.spec.score

        def metrics_of(
            theta,
        ):  # (c, P) values -> (differentiated metrics, every metric)
            by_name = {n: theta[:, i] for i, n in enumerate(names)}
            fields = params.gain_fields(
                base, plan.base_gains, param_list, by_name, plan.joint_names, xp=jnp
            )
            gains = adaptation.Gains(
                **{k: jnp.asarray(v, dtype) for k, v in fields.items()}
            )
            kwargs = params.plant_inputs(param_list, by_name, plan.model, xp=jnp)
            plant = (
                sim.plant_params(
                    plan.model, (theta.shape[0],), **kwargs, xp=jnp, dtype=dtype
                )
                if kwargs
                else None
            )
            goal, tau, force_weights = planning.condition_inputs(plan, by_name, xp=jnp)
            m = sim.simulate(
                plan.model,
                plan.reference,
                gains,
                n_steps=plan.n_steps,
                backend=plan.backend,
                force=plan.profiles,
                force_weights=force_weights,
                goal=goal,
                tau=tau,
                plant=plant,
                checkpoint_every=None,  # forward mode keeps no residuals to checkpoint
            ).metrics
            out = {k: m[k] for k in spec.metrics if k != "score"}
            if "score" in spec.metrics:
                out["score"] = (
                    weights["tracking"] * m["rmse"] + weights["effort"] * m["effort"]
                )
            return out, m

        @jax.jit
        def pushed(theta, dtheta):
            eye = jnp.eye(len(names), dtype=theta.dtype)
            tangents = eye[:, None, :] * dtheta[None]  # (P, c, P): one parameter each

            def push(t):
                return jax.jvp(metrics_of, (theta,), (t,), has_aux=True)

            _, d, m = jax.vmap(push, out_axes=(None, 0, None))(tangents)
            return d, m

        return pushed

    def evaluate_chunk(plan, chunk):
        if plan.backend not in sim.JAX_BACKENDS:
            raise BioimpError(
                "backend: DGSM's derivatives come from autodiff through a JAX backend; give "
                f"--backend {' or '.join(sim.JAX_BACKENDS)} (or leave it out)"
            )
        ids = chunk.ids
        rows = ids
        if len(ids) < plan.chunk_size:
            rows = np.concatenate([ids, np.full(plan.chunk_size - len(ids), ids[-1])])
        values = np.stack([plan.values[n][rows] for n in names], axis=1)
        jac = unit_jacobian(axes, values)
        theta, dtheta = _devices.shard(
            (jnp.asarray(values, dtype), jnp.asarray(jac, dtype))
        )
        key = id(plan)
        if key not in compiled:
            compiled.clear()
            compiled[key] = program(plan)
        d, m = compiled[key](theta, dtheta)
        metrics = {k: np.asarray(v)[: len(ids)] for k, v in m.items()}
        table = evaluate.rows(plan, chunk, metrics)
        for metric in spec.metrics:
            grads = np.asarray(d[metric])[:, : len(ids)]  # (P, c)
            for i, name in enumerate(names):
                table = table.append_column(
                    column(metric, name), pa.array(grads[i].astype(float), pa.float64())
                )
        return table

    return evaluate_chunk


def estimate(names, y: np.ndarray, grads: np.ndarray, bootstrap: int, seed: int):
    """Rows ``{"parameter", "index": "vi" | "dgsm", "value", "conf"}`` from the metric ``y``
    (N,) and its derivatives ``grads`` (N, P) in unit coordinates (module doc)."""
    var = float(np.var(y))
    vi = np.mean(grads**2, axis=0)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(y), (bootstrap, len(y)))
    vi_b = np.mean(grads[picks] ** 2, axis=1)  # (B, P)
    var_b = np.var(y[picks], axis=1)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):  # a resample with no variance
        bound = vi / (np.pi**2 * var) if var > 0 else np.full_like(vi, np.nan)
        bound_b = vi_b / (np.pi**2 * var_b)
        bound_b = np.where(np.isfinite(bound_b), bound_b, np.nan)
    rows = []
    for i, name in enumerate(names):
        rows.append(
            {
                "parameter": name,
                "index": "vi",
                "value": float(vi[i]),
                "conf": float(CONF_Z * np.std(vi_b[:, i], ddof=1)),
            }
        )
        rows.append(
            {
                "parameter": name,
                "index": "dgsm",
                "value": float(bound[i]),
                "conf": float(CONF_Z * np.nanstd(bound_b[:, i], ddof=1)),
            }
        )
    return rows
