"""Local elasticities by forward-mode autodiff through the closed loop (a JAX backend).

At the nominal point (the task's gains with the spec's [fixed] applied; a ``.scale`` factor at 1),
the elasticity of metric m to parameter p is d(log m) / d(log p) = (p / m) dm/dp: the relative
change of the metric per relative change of the parameter. Each parameter is one `jax.jvp`
tangent, p e_p, pushed through one run of a JAX backend (the chain where it runs the model); the P tangents are vmapped, so the nominal run is
computed once and no reverse pass or checkpoint is needed. Gains, and the plant parameters whose
nominal value is positive (``model.mass_scale`` at 1, ``model.damping`` and ``model.armature``
at the model's values): the plant differs from the compensated model by the tangent only. A task
condition, a payload or a friction (nominal 0) has no log scale to take elasticities in and is
refused by name.
The score's elasticity is that of tracking * rmse + effort * effort, the failure rule left out (a
derivative has no saturation threshold).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bioimp import _xla, adaptation, params, robots, sim, tasks
from bioimp.errors import BioimpError


def nominal_values(spec) -> dict:
    """Each axis's value at the nominal point (a gain's base value, a factor's 1, a plant
    parameter's nominal value)."""
    return _nominal(spec.sweep)


def check_nominal(sweep) -> None:
    """Refuse, by name, an axis a local study cannot take an elasticity along, and a range
    that does not hold the nominal value (the range is not sampled: it only states where the
    parameter may lie, and the elasticity is taken at the nominal point)."""
    nominal = _nominal(sweep)
    for axis in sweep.axes:
        lo, hi = axis.range
        value = nominal[axis.name]
        if not lo <= value <= hi:
            raise BioimpError(
                f"axes.{axis.name}.range: [{lo:g}, {hi:g}] does not hold the nominal value "
                f"{value:g} (the task's, with [fixed] applied), where a local study takes "
                "its elasticities; widen the range to hold it"
            )


def _nominal(sweep) -> dict:
    task = sweep.loaded_task
    model = task.model()
    joints = robots.joint_names(model)
    base = adaptation.make(len(joints), **{**task.gains, **sweep.fixed}, xp=np)
    plant_nominal = {
        "mass_scale": 1.0,
        "damping": np.asarray(model.dof_damping, float),
        "armature": np.asarray(model.dof_armature, float),
    }
    out = {}
    for axis in sweep.axes:
        p = axis.param
        if p.kind == "model" and p.target in plant_nominal:
            value = np.asarray(plant_nominal[p.target], float)
            if p.target == "mass_scale":
                out[p.name] = 1.0
                continue
        elif p.kind == "gain":
            if p.factor:
                out[p.name] = 1.0
                continue
            value = np.asarray(getattr(base, p.target), float)
        else:
            raise BioimpError(
                f"axes.{p.name}: local elasticities are taken for gains and for the plant's "
                "mass scale, damping and armature (a log scale around a positive nominal value)"
            )
        if p.joint is not None:
            value = value[joints.index(p.joint)]
        elif value.ndim:
            if not np.allclose(value, value[0]):
                raise BioimpError(
                    f"axes.{p.name}: the nominal {p.target} differs per joint; name one joint "
                    f"({p.name}.{joints[0]}) or a factor"
                )
            value = value[0]
        if not value > 0:
            raise BioimpError(
                f"axes.{p.name}: the nominal value {value:g} is not positive"
            )
        out[p.name] = float(value)
    return out


def jax_backend(spec, backend=None, model=None) -> str:
    """The JAX backend the derivatives go through: ``backend``, else the spec's, else the
    task model's own (`bioimp.sim.jax_backend`: the chain backend where it runs the model)."""
    chosen = backend or spec.sweep.backend
    if chosen is not None:
        return chosen
    task = spec.sweep.loaded_task
    if task is None:
        task = tasks.get(spec.sweep.task)
    return sim.jax_backend(model if model is not None else task.model())


def metric_function(spec, dtype=None, model=None, backend=None):
    """``theta (P,) -> {metric: value}`` at one configuration, differentiable (through
    ``backend``, default `jax_backend`), in ``dtype`` (default `bioimp._xla.mjx_dtype`:
    float32, or float64 under JAX_ENABLE_X64)."""
    dtype = dtype or _xla.mjx_dtype()
    sweep = spec.sweep
    task = sweep.loaded_task
    model = model if model is not None else task.model()
    backend = jax_backend(spec, backend, model)
    joints = robots.joint_names(model)
    reference = task.reference()
    if dtype == jnp.float64:
        reference = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), reference)
    base = {**task.gains, **sweep.fixed}
    base_gains = adaptation.make(len(joints), **base, xp=np)
    param_list = [a.param for a in sweep.axes]
    n_steps = (
        task.n_steps
        if sweep.duration is None
        else round(sweep.duration * task.control_rate)
    )
    wrench = task.wrench()
    if wrench is not None:
        wrench = wrench[:n_steps]
    weights = sweep.score

    def metrics_of(theta):
        by_name = {p.name: theta[i][None] for i, p in enumerate(param_list)}
        fields = params.gain_fields(
            base, base_gains, param_list, by_name, joints, xp=jnp
        )
        gains = adaptation.Gains(
            **{k: jnp.asarray(v, dtype) for k, v in fields.items()}
        )
        kwargs = params.plant_inputs(param_list, by_name, model, xp=jnp)
        plant = (
            sim.plant_params(model, (1,), **kwargs, xp=jnp, dtype=dtype)
            if kwargs
            else None
        )
        m = sim.simulate(
            model,
            reference,
            gains,
            n_steps=n_steps,
            backend=backend,
            force=wrench,
            plant=plant,
            checkpoint_every=None,  # forward mode keeps no residuals to checkpoint
        ).metrics
        out = {k: m[k][0] for k in spec.metrics if k != "score"}
        if "score" in spec.metrics:
            out["score"] = (
                weights["tracking"] * m["rmse"][0] + weights["effort"] * m["effort"][0]
            )
        return out

    return metrics_of, n_steps


def elasticities(spec, dtype=None, model=None, backend=None) -> tuple[list, dict]:
    """Rows ``{"metric", "parameter", "index": "elasticity", "value", "conf": None}`` and the
    nominal metric values, through ``backend`` (default `jax_backend`)."""
    dtype = dtype or _xla.mjx_dtype()
    nominal = nominal_values(spec)
    theta = jnp.asarray([nominal[n] for n in spec.names], dtype)
    fn, _ = metric_function(spec, dtype, model, backend)
    tangents = jnp.diag(theta)  # d/d(log p) = p d/dp

    @jax.jit
    def pushed(theta):
        return jax.vmap(lambda t: jax.jvp(fn, (theta,), (t,)), out_axes=(None, 0))(
            tangents
        )

    values, derivatives = pushed(theta)
    rows = []
    for metric in spec.metrics:
        m0 = float(values[metric])
        for i, name in enumerate(spec.names):
            d = float(derivatives[metric][i])
            rows.append(
                {
                    "metric": metric,
                    "parameter": name,
                    "index": "elasticity",
                    "value": d / m0 if m0 != 0 else float("nan"),
                    "conf": None,
                }
            )
    return rows, {k: float(v) for k, v in values.items()}
