"""The chain backend's forward closed loop as one Pallas kernel: all the steps of a block of
configurations in one launch, their state held by the GPU's threads.

The XLA-fused loop (`bioimp.sim._loop` on `bioimp.sim._chain`) launches a few kernels per
control step, and between them the loop state and the step's intermediates go through the
GPU's memory; at a few thousand configurations the step is then bound by launch latency and
at tens of thousands by copy bandwidth (BENCHMARKS.md). Here one program of a
``jax.experimental.pallas`` kernel takes a block of `BLOCK` configurations, loads their gains
(and plants) once, and runs every control step in a loop inside the kernel: each thread keeps
one configuration's joint angles and velocities, the law's K and u and the metric sums in its
registers, reads the step's reference row (and wrench profiles) shared by the block, and
writes only the metric sums at the end.

The step is the XLA loop's, term for term, built from the same pieces: the chain's dynamics as
lists of scalars (`bioimp.sim._chain`'s ``*_entries``, the unrolled Cholesky solve of
`bioimp.sim._linalg`), the law of `bioimp.adaptation.update` called joint by joint, the
motors' clamps, the plant's smooth friction, the wrench moved to the body's centre of mass,
and the metric sums of `bioimp.metrics.accumulate` written out over the joints (a Triton
program has no small arrays to reduce: every value is a vector over the block's
configurations, one per joint). The sums finish in `bioimp.metrics.finalize`. Results equal
the XLA loop's to float rounding (tests/test_chain_kernel.py: 1e-12 relative in float64).

What it runs: forward values only (`jax.grad` or `jax.jvp` through it is a named error:
callers use the XLA loop for derivatives; `jax.jit` over it is fine), no traces, and one reference for the whole batch (a DMP is rolled out once,
outside the kernel, as the loop would roll it out; a goal or tau per configuration is not
run here). `unsupported` names what keeps a call out. On a CPU the kernel runs in Pallas's
interpreter (for tests; slow).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from bioimp import adaptation, dmp, metrics
from bioimp.errors import BioimpError
from bioimp.sim import _chain
from bioimp.sim._options import SimOptions
from bioimp.sim._plant import FRICTION_VELOCITY

BLOCK = 32  # configurations per program: one warp, one configuration a thread
NUM_WARPS = 1
# the law's per-configuration gains the kernel reads, by law (the others are unused there)
_LAW_SCALARS = {
    "biomimetic": ("pi", "delta", "a", "b"),
    "original": ("pi", "delta", "gamma", "mu"),
}
_ACC_SCALARS = (
    "sq_error",
    "max_abs_error",
    "sq_tau",
    "sq_feedback",
    "sq_feedforward",
    "saturated",
    "diverged",
    "out_of_range",
)


def unsupported(opts: SimOptions, ref_batched: bool) -> str | None:
    """Why the kernel does not run a call with these options, or None where it does."""
    if opts.trace_every is not None:
        return "traces (trace_every)"
    if ref_batched:
        return "a goal or tau per configuration"
    return None


class _Table:
    """Per-body or per-dof values indexed as `bioimp.sim._chain` reads a `ChainParams` field
    (``[b]`` or ``[b, k]``): Python floats (a model constant) or the block's vectors."""

    def __init__(self, values: dict):
        self.values = values

    def __getitem__(self, index):
        return self.values[index if isinstance(index, tuple) else (index,)]


class _Params:
    """A `ChainParams` of `_Table` fields (and the plant's friction)."""

    def __init__(self, fields: dict):
        for name, table in fields.items():
            setattr(self, name, table)


_PARAM_FIELDS = (
    "body_mass",
    "body_inertia",
    "body_ipos",
    "dof_damping",
    "dof_armature",
)


def _constant_params(chain) -> _Params:
    """The model's own parameters as Python floats: folded into the kernel as constants."""
    fields = {}
    for name, values in chain.nominal:
        a = np.array(values, np.float64)
        fields[name] = _Table({i: float(a[i]) for i in np.ndindex(a.shape)})
    return _Params(fields)


def _layout(plant, opts: SimOptions, per_config_mix: int, has_plant: bool):
    """The rows of the per-configuration input, in order: (name, index) pairs."""
    n, nbody = plant.chain.nv, plant.chain.nbody
    rows = [(name, ()) for name in _LAW_SCALARS[opts.law]]
    for name in ("alpha", "beta", "k_min", "k_max", "k_init", "u_init"):
        rows += [(name, (j,)) for j in range(n)]
    rows += [("weights", (k,)) for k in range(per_config_mix)]
    if has_plant:
        rows += [("body_mass", (b,)) for b in range(nbody)]
        for name in ("body_inertia", "body_ipos"):
            rows += [(name, (b, k)) for b in range(nbody) for k in range(3)]
        for name in ("dof_damping", "dof_armature", "friction"):
            rows += [(name, (j,)) for j in range(n)]
    return rows


def _clamp(x, lo, hi):
    """x clamped to the constant [lo, hi]; an infinite bound forms no operation."""
    if np.isfinite(lo):
        x = jnp.maximum(x, lo)
    if np.isfinite(hi):
        x = jnp.minimum(x, hi)
    return x


def _scaled(c, x):
    return x if c == 1.0 else c * x


def _cross(u, v):
    return (
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    )


def _total(values):
    out = values[0]
    for v in values[1:]:
        out = out + v
    return out


def _maximum(values):
    out = values[0]
    for v in values[1:]:
        out = jnp.maximum(out, v)
    return out


def _kernel_body(
    plant, opts: SimOptions, layout, n_profiles, per_config_mix, has_plant, dtype
):
    """The Pallas kernel: ``(cfg, ref, force?) -> out`` refs (see `batched`)."""
    chain = plant.chain
    n, steps = chain.nv, opts.n_steps
    index = {row: i for i, row in enumerate(layout)}
    nominal = _constant_params(chain)
    limits, q_range = np.asarray(plant.limits), np.asarray(plant.q_range)
    law_scalars = _LAW_SCALARS[opts.law]

    def kernel(cfg_ref, ref_ref, *rest):
        force_ref = rest[0] if n_profiles else None
        out_ref = rest[-1]
        row = lambda name, *i: cfg_ref[index[(name, i)], :][:, None]  # (BLOCK, 1)
        zero = jnp.zeros((BLOCK, 1), dtype)
        scalars = {name: cfg_ref[index[(name, ())], :] for name in law_scalars}
        gains = [
            adaptation.Gains(
                **{name: scalars.get(name) for name in adaptation.SCALAR_FIELDS},
                **{name: row(name, j) for name in adaptation.JOINT_FIELDS},
            )
            for j in range(n)
        ]
        if has_plant:
            params = _Params(
                {
                    "body_mass": _Table(
                        {(b,): row("body_mass", b) for b in range(chain.nbody)}
                    ),
                    **{
                        name: _Table(
                            {
                                (b, k): row(name, b, k)
                                for b in range(chain.nbody)
                                for k in range(3)
                            }
                        )
                        for name in ("body_inertia", "body_ipos")
                    },
                    **{
                        name: _Table({(j,): row(name, j) for j in range(n)})
                        for name in ("dof_damping", "dof_armature", "friction")
                    },
                }
            )
        else:
            params = nominal
        mix = [row("weights", k) for k in range(per_config_mix)]

        def step(t, carry):
            q, qd, k, u, acc = carry
            kin = _chain.kinematics(chain, q)
            if opts.compensation == "none":
                comp = [zero] * n
            else:
                comp = _chain.bias_entries(
                    chain, nominal, kin, qd, velocity=opts.compensation == "bias"
                )
            x_r = [ref_ref[t, j] for j in range(n)]
            x_r_dot = [ref_ref[t, n + j] for j in range(n)]
            # the law, joint by joint (Eqs. 8-26), and the motor torque clipped to its limits
            tau_c, v, e, tau, k_next, u_next = [], [], [], [], [], []
            for j in range(n):
                e_j, e_dot_j = x_r[j] - q[j], x_r_dot[j] - qd[j]
                state, tau_c_j, v_j = adaptation.update(
                    gains[j],
                    adaptation.AdaptState(k=k[j], u=u[j]),
                    e_j,
                    e_dot_j,
                    law=opts.law,
                    xp=jnp,
                )
                e.append(e_j)
                tau_c.append(tau_c_j)
                v.append(v_j)
                k_next.append(state.k)
                u_next.append(state.u)
                tau.append(
                    jnp.minimum(
                        jnp.maximum(comp[j] + tau_c_j, limits[j, 0]), limits[j, 1]
                    )
                )
            # the physics step (`chain_backend._Physics.advance`)
            if has_plant:
                bias = _chain.bias_entries(chain, params, kin, qd)
            elif opts.compensation == "bias":
                bias = comp
            else:
                bias = _chain.bias_entries(chain, nominal, kin, qd)
            smooth = []
            for j in range(n):
                ctrl = _clamp(tau[j], plant.ctrl_lo[j], plant.ctrl_hi[j])
                force = _clamp(
                    _scaled(float(plant.gain[j]), ctrl),
                    plant.force_lo[j],
                    plant.force_hi[j],
                )
                actuator = _scaled(float(plant.gear[j]), force)
                s = -params.dof_damping[j] * qd[j] - bias[j]
                if has_plant:  # the plant's smooth Coulomb friction
                    s = s + (-params.friction[j]) * jnp.tanh(qd[j] / FRICTION_VELOCITY)
                smooth.append(s + actuator)
            if n_profiles:
                if per_config_mix:
                    w = [
                        _total(
                            [
                                mix[p] * force_ref[t, 6 * p + c]
                                for p in range(n_profiles)
                            ]
                        )
                        for c in range(6)
                    ]
                else:
                    w = [force_ref[t, c] for c in range(6)]
                # the wrench at the site, moved to the body's centre of mass (`wrench_at_site`)
                site = kin.site_pos
                com = _chain.com_entries(chain, params, kin, chain.ee_body)
                arm = tuple(site[c] - com[c] for c in range(3))
                moment = _cross(arm, w[:3])
                wrench = (*w[:3], *(w[3 + c] + moment[c] for c in range(3)))
                applied = _chain.wrench_entries(chain, params, kin, wrench)
                smooth = [smooth[j] + applied[j] for j in range(n)]
            rows = _chain.mass_entries(chain, params, kin)
            q_next, qd_next = _chain.euler_entries(chain, params, rows, q, qd, smooth)
            # the metric sums (`bioimp.metrics.accumulate`, over the joints written out)
            (
                (sq_error, max_abs, sq_tau, sq_fb, sq_ff, saturated, diverged, outside),
                k_sum,
            ) = acc
            finite = (
                _total(q_next)
                + _total(tau_c)
                + _total([k_next[j] + u_next[j] for j in range(n)])
            )
            bad = ~(
                _maximum([jnp.abs(x) for x in qd_next]) <= opts.max_qvel
            ) | ~jnp.isfinite(finite)
            out = [
                (q_next[j] < q_range[j, 0]) | (q_next[j] > q_range[j, 1])
                for j in range(n)
                if np.isfinite(q_range[j]).any()
            ]
            at_limit = [
                (tau[j] <= limits[j, 0]) | (tau[j] >= limits[j, 1]) for j in range(n)
            ]
            flag = lambda conds: _total([c.astype(dtype) for c in conds]) > 0
            acc = (
                (
                    sq_error + _total([x * x for x in e]) / n,
                    jnp.maximum(max_abs, _maximum([jnp.abs(x) for x in e])),
                    sq_tau + _total([x * x for x in tau_c]),
                    sq_fb + _total([x * x for x in v]),
                    sq_ff + _total([x * x for x in u_next]),
                    saturated + flag(at_limit).astype(dtype),
                    jnp.maximum(diverged, bad.astype(dtype)),
                    jnp.maximum(outside, flag(out).astype(dtype)) if out else outside,
                ),
                [k_sum[j] + k_next[j] for j in range(n)],
            )
            return list(q_next), list(qd_next), k_next, u_next, acc

        q0 = [zero + ref_ref[0, j] for j in range(n)]
        carry = (
            q0,
            [zero] * n,
            [g.k_init for g in gains],
            [g.u_init for g in gains],
            (tuple([zero] * len(_ACC_SCALARS)), [zero] * n),
        )
        _, _, k, _, (sums, k_sum) = jax.lax.fori_loop(0, steps, step, carry)
        for i, value in enumerate((*sums, *k_sum, *k)):
            out_ref[i, :] = value[:, 0]

    return kernel


def batched(
    plant,
    opts: SimOptions,
    batch_ndim: int,
    per_config_mix: bool,
    has_plant: bool,
    interpret: bool,
):
    """``fn(gains, reference, force, weights, plant_params) -> (metrics, None)`` over
    ``batch_ndim`` leading axes of the gains, as `bioimp.sim.chain_backend.batched` (a shared
    reference; see the module docstring), run by the kernel; jit it."""
    chain = plant.chain
    n = chain.nv

    def fn(gains, reference, force, weights, plant_params):
        dtype = gains.alpha.dtype
        batch_shape = gains.pi.shape[:batch_ndim]
        size = math.prod(batch_shape)
        padded = -(-size // BLOCK) * BLOCK
        if isinstance(
            reference, dmp.DMPParams
        ):  # as the loop rolls it out, step by step
            x_r, x_r_dot = dmp.rollout(
                reference, opts.n_steps, plant.timestep, scheme=opts.dmp_scheme
            )
        else:
            x_r, x_r_dot = reference
        ref = jnp.concatenate([x_r, x_r_dot], axis=1).astype(dtype)
        n_profiles = 0 if force is None else force.shape[1]
        mix_rows = n_profiles if (force is not None and per_config_mix) else 0
        operands = []
        if force is not None:
            if per_config_mix:
                operands.append(
                    force.reshape(opts.n_steps, 6 * n_profiles).astype(dtype)
                )
            else:  # one mix for the batch: the step's wrench formed once, as the loop forms it
                mix = (
                    jnp.ones(n_profiles, dtype)
                    if weights is None
                    else weights.astype(dtype)
                )
                with jax.default_matmul_precision("highest"):
                    operands.append(jax.vmap(lambda f: mix @ f)(force).astype(dtype))
        layout = _layout(plant, opts, mix_rows, has_plant)
        flat = lambda a, tail: jnp.reshape(a, (size,) + a.shape[a.ndim - tail :])
        columns = []
        for name, i in layout:
            if name == "weights":
                columns.append(flat(weights, 1)[:, i[0]])
            elif name in adaptation.SCALAR_FIELDS or name in adaptation.JOINT_FIELDS:
                a = getattr(gains, name)
                columns.append(flat(a, 1)[:, i[0]] if i else flat(a, 0))
            else:
                a = getattr(plant_params, name)
                columns.append(flat(a, len(i))[(slice(None), *i)])
        cfg = jnp.stack([c.astype(dtype) for c in columns])
        cfg = jnp.pad(cfg, ((0, 0), (0, padded - size)), mode="edge")
        n_out = len(_ACC_SCALARS) + 2 * n
        # the force operand's profiles: each mixed in the kernel, or the one premixed wrench
        profiles = 0 if force is None else (n_profiles if per_config_mix else 1)
        kernel = _kernel_body(plant, opts, layout, profiles, mix_rows, has_plant, dtype)
        whole = lambda a: pl.BlockSpec(a.shape, lambda i: (0,) * a.ndim)
        out = pl.pallas_call(
            kernel,
            out_shape=jax.ShapeDtypeStruct((n_out, padded), dtype),
            grid=(padded // BLOCK,),
            in_specs=[
                pl.BlockSpec((len(layout), BLOCK), lambda i: (0, i)),
                whole(ref),
                *(whole(a) for a in operands),
            ],
            out_specs=pl.BlockSpec((n_out, BLOCK), lambda i: (0, i)),
            interpret=interpret,
            compiler_params=_compiler_params(),
            name="bioimp_chain_loop",
        )(cfg, ref, *operands)
        out = out[:, :size].reshape((n_out,) + tuple(batch_shape))
        sums = dict(zip(_ACC_SCALARS, out[: len(_ACC_SCALARS)], strict=True))
        joints = lambda a: jnp.moveaxis(a, 0, -1)
        acc = metrics.MetricsAcc(
            **{name: sums[name] for name in _ACC_SCALARS[:6]},
            stiffness_sum=joints(out[len(_ACC_SCALARS) : len(_ACC_SCALARS) + n]),
            stiffness_last=joints(out[len(_ACC_SCALARS) + n :]),
            diverged=sums["diverged"] > 0,
            out_of_range=sums["out_of_range"] > 0,
            steps=jnp.full(batch_shape, opts.n_steps, dtype),
        )
        return metrics.finalize(acc, jnp), None

    # the kernel has no derivative rule: jax.grad or jax.jvp through it is a named error
    fn = jax.custom_jvp(fn)

    @fn.defjvp
    def _no_derivative(primals, tangents):
        raise BioimpError(
            'kernel: "pallas" runs forward values only; differentiate simulate with '
            'kernel="xla" (or "auto", which runs the XLA loop under jax.grad and jax.jvp)'
        )

    return fn


def _compiler_params():
    from jax.experimental.pallas import triton as plgpu

    return plgpu.CompilerParams(num_warps=NUM_WARPS, num_stages=1)
