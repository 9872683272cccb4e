"""The closed loop of the JAX backends, written once: reference, law, torque, physics, metrics.

Per step (paper Sec. 3.2-3.3, Fig. 2): the backend observes its state (the measured q and
q_dot, the dynamics compensation, the end-effector site's position and its body's centre of
mass), the reference advances (a DMP rolled out inside the loop, or a row of an explicit
trajectory), `bioimp.sim._control.command` decides the torque, the external wrench is moved to
the body's centre of mass (`wrench_at_site`), the backend advances its physics one step with
the torque, that wrench and the plant's smooth friction as an applied joint force, and
`bioimp.sim._control.account` folds the step into the metrics. The run is one `lax.scan`
(in `jax.checkpoint`ed blocks, `bioimp.sim._remat.checkpointed_scan`) or, with traces, a scan
over blocks of ``trace_every`` steps that records each block's first step.

A backend supplies a prepared plant (built once per model) with

- ``limits`` (n, 2) motor torque range, N m; ``q_range`` (n, 2) joint range, rad; ``site``
  the end-effector site's index or None; ``timestep`` the control period, s;
- ``physics(plant_params, dtype, opts)``: the physics of one configuration (``plant_params``
  None for the nominal model, else its unbatched `bioimp.sim._plant.PlantParams`; ``opts`` the
  run's `SimOptions`), an object with
  ``initial(q0) -> state`` (at rest at q0), ``observe(state, compensation) -> Observation``
  and ``advance(observation, tau, wrench, qfrc) -> (state, q_next, q_dot_next)``.

The state is a pytree of arrays: the scan's carry, cut by truncated backpropagation.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from bioimp import adaptation, dmp, metrics
from bioimp.errors import BioimpError
from bioimp.sim._control import account, command, wrench_at_site
from bioimp.sim._options import SimOptions
from bioimp.sim._plant import FRICTION_VELOCITY
from bioimp.sim._remat import checkpointed_scan


class Observation(NamedTuple):
    """What a backend measures at the start of a step.

    Attributes:
      q, q_dot: joint angles (rad) and velocities (rad/s), (n,).
      compensation: the controller's dynamics compensation (N m), (n,): the nominal model's at
        the measured state.
      site_pos: the end-effector site's world position (m), (3,), or None without a site.
      body_com: the site's body's centre of mass in the simulated arm (m), (3,), or None.
      aux: whatever the backend's ``advance`` reuses of the step's start (MJX's Data, the
        chain's kinematics).
    """

    q: Any
    q_dot: Any
    compensation: Any
    site_pos: Any
    body_com: Any
    aux: Any


def _batched_from_the_start(carry, inputs):
    """``carry``'s values, as a function of every floating-point array of ``inputs``.

    `jax.lax.scan` learns which parts of its carry vary under `jax.vmap` (over configurations,
    or over a fit's or a study's tangents) by a fixed point: it traces the step again each time
    a part turns out to vary that did not at the start (the state once the torque has moved it,
    the metrics once the state has). `jax.jvp`'s rule finds the non-zero tangents and
    `jax.grad`'s the carry it must differentiate the same way. The state, the adaptation and
    the metrics all come to depend on the gains within a few steps; an initial carry that
    depends on them from the start (through an exact zero) reaches every fixed point in one
    trace of the step instead of three (BENCHMARKS.md, "Tracing"). The values are unchanged: the
    zero is 0 * (a sum of the inputs) where that sum is finite, else 0, and a floating-point
    part gets it added; any other part (the divergence flags) is selected by a test of it.
    """
    leaves = [
        a
        for a in jax.tree_util.tree_leaves(inputs)
        if jnp.issubdtype(jnp.result_type(a), jnp.floating)
    ]
    if not leaves:
        return carry
    total = sum(jnp.sum(a) for a in leaves)
    zero = jnp.where(jnp.isfinite(total), total * 0, 0)

    def tie(a):
        if jnp.issubdtype(a.dtype, jnp.floating):
            return a + zero.astype(a.dtype)
        return jnp.where(zero == 0, a, a)

    return jax.tree_util.tree_map(tie, carry)


def rollout(
    plant, opts: SimOptions, gains, reference, force, force_weights, plant_params
):
    """One closed-loop run from rest at the reference's start, on ``plant`` (see the module
    docstring). Pure; vmap it over ``gains``.

    Args:
      plant: a backend's prepared plant.
      opts: static options.
      gains: `bioimp.adaptation.Gains` without a batch prefix.
      reference: a `bioimp.dmp.DMPParams` (rolled out inside the scan) or a pair (x_r, x_r_dot) of
        (n_steps, n) arrays.
      force: None or (n_steps, K, 6) world-frame wrench profiles at the end-effector site.
      force_weights: None (each profile at weight 1) or (K,) weights of the profiles' mix.
      plant_params: None (the plant is the nominal model), or the simulated arm's
        `bioimp.sim._plant.PlantParams`: the physics steps with them, the compensation stays the
        nominal model's at the measured state, and their friction acts at the joints.

    Returns:
      ``(metrics, traces)``: the dict of `bioimp.metrics.finalize` and, with ``opts.trace_every``,
      a dict of (n_steps / trace_every, n) arrays named as `TRACE_FIELDS` (else None).
    """
    dtype = gains.alpha.dtype
    limits = jnp.asarray(plant.limits, dtype)
    q_range = jnp.asarray(plant.q_range, dtype)
    physics = plant.physics(plant_params, dtype, opts)
    use_dmp = isinstance(reference, dmp.DMPParams)
    if use_dmp:
        ref_state = dmp.initial_state(reference)
        q0 = reference.x0
        xs = {}
    else:
        ref_state = None
        q0 = reference[0][0]
        xs = {
            "x_r": jnp.asarray(reference[0], dtype),
            "x_r_dot": jnp.asarray(reference[1], dtype),
        }
    if force is not None:
        if plant.site is None:
            raise BioimpError("force: the model has no site to apply it at")
        xs["force"] = jnp.asarray(force, dtype)
        mix = (
            jnp.ones(force.shape[1], dtype)
            if force_weights is None
            else jnp.asarray(force_weights, dtype)
        )
    if opts.truncate_every is not None:
        xs["k"] = jnp.arange(opts.n_steps, dtype=jnp.int32)
    state, adapt, acc = _batched_from_the_start(
        (
            physics.initial(q0),
            adaptation.initial_state(gains),
            metrics.init(gains.alpha, jnp),
        ),
        (gains, reference, force_weights, plant_params),
    )
    carry = (state, ref_state, adapt, acc)

    def step(carry, x):
        state, ref_state, adapt, acc = carry
        x = x or {}
        if (
            "k" in x
        ):  # truncated backpropagation: the state's gradient stops at a window start
            cut = (x["k"] % opts.truncate_every == 0) & (x["k"] > 0)
            state, adapt = jax.tree_util.tree_map(
                lambda a: jnp.where(cut, jax.lax.stop_gradient(a), a), (state, adapt)
            )
        obs = physics.observe(state, opts.compensation)
        if use_dmp:
            x_r, x_r_dot = ref_state.x, dmp.velocity(reference, ref_state)
            ref_state = dmp.step(
                reference, ref_state, plant.timestep, scheme=opts.dmp_scheme
            )
        else:
            x_r, x_r_dot = x["x_r"], x["x_r_dot"]
        qfrc = None
        if plant_params is not None:  # the plant's smooth Coulomb friction
            qfrc = -jnp.asarray(plant_params.friction, obs.q_dot.dtype) * jnp.tanh(
                obs.q_dot / FRICTION_VELOCITY
            )
        q, q_dot = obs.q, obs.q_dot
        cmd = command(
            gains,
            adapt,
            q,
            q_dot,
            x_r,
            x_r_dot,
            obs.compensation,
            limits,
            opts.law,
            jnp,
        )
        wrench = None
        if "force" in x:
            wrench = wrench_at_site(mix @ x["force"], obs.site_pos, obs.body_com, jnp)
        state, q_next, q_dot_next = physics.advance(obs, cmd.tau, wrench, qfrc)
        acc, record = account(
            acc,
            cmd,
            q=q,
            q_dot=q_dot,
            x_r=x_r,
            x_r_dot=x_r_dot,
            q_next=q_next,
            q_dot_next=q_dot_next,
            limits=limits,
            opts=opts,
            q_range=q_range,
            xp=jnp,
        )
        return (state, ref_state, cmd.adapt, acc), record

    if opts.trace_every is None:
        carry = checkpointed_scan(
            lambda c, x: step(c, x)[0],
            carry,
            xs,
            opts.n_steps,
            opts.checkpoint_every,
            opts.unroll,
        )
        traces = None
    else:
        every = opts.trace_every
        blocks = jax.tree_util.tree_map(
            lambda a: a.reshape((-1, every) + a.shape[1:]), xs
        )

        def block(carry, xb):
            first = jax.tree_util.tree_map(lambda a: a[0], xb)
            rest = jax.tree_util.tree_map(lambda a: a[1:], xb)
            carry, record = step(carry, first)
            carry, _ = jax.lax.scan(
                lambda c, x: (step(c, x)[0], None),
                carry,
                rest or None,
                length=every - 1,
            )
            return carry, record

        carry, traces = jax.lax.scan(
            block, carry, blocks or None, length=opts.n_steps // every
        )
    return metrics.finalize(carry[3], jnp), traces


def vmapped(fn, batch_ndim: int, reference_axes, weights_axis, plant_axis=None):
    """``fn(gains, reference, force, weights, plant_params)`` vmapped over ``batch_ndim``
    leading axes of the gains.

    ``reference_axes`` is None (one reference for the batch) or a `bioimp.dmp.DMPParams` of 0/None
    saying which of its leaves (goal, tau) carry the batch axes too; ``weights_axis`` is 0 when each
    configuration has its own force mix, else None; ``plant_axis`` is 0 when each configuration
    has its own plant (`PlantParams`, vmapped inputs of the one program), else None. The force
    profiles are always shared.
    """
    for _ in range(batch_ndim):
        fn = jax.vmap(fn, in_axes=(0, reference_axes, None, weights_axis, plant_axis))
    return fn
