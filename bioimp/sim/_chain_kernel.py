"""The chain backend's closed loop as Pallas kernels: all the steps of a block of
configurations in one launch, their state held by the GPU's threads, forward and in reverse.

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
the XLA loop's to float rounding (tests/test_chain_kernel.py: 1e-12 relative in float64,
values and gradients).

Derivatives: reverse mode (`jax.grad`, `jax.vjp`) by a `jax.custom_vjp` rule. Its forward
pass is the same kernel, which also writes the carry a step needs (q, q_dot, K, u and the
running maximum error: 4n + 1 values a configuration a step, the XLA loop's memory with its
default checkpoint of every step) to the GPU's memory; the reverse kernel then runs the steps
backwards, each step's `jax.vjp` at its stored carry, traced inside the kernel, and sums the
gains' (and plants') cotangents in registers. The reference's cotangent, shared by the
batch, is written per block and summed outside, only where it is asked for; the wrench
profiles and their mixes are data to `bioimp.simulate` and get none. Truncated
backpropagation (`SimOptions.truncate_every`) cuts the state's cotangent where the XLA loop
cuts its gradient. Forward mode (`jax.jvp`) has no rule there (`bioimp.simulate` names the
error where `jax.jvp` is applied to it directly; under an outer `jax.jit` it is JAX's
TypeError about a custom_vjp function).

Forward mode is a second rule, ``kernel="pallas-jvp"`` (`jax.custom_jvp`): a tangent kernel
runs the steps with each step's `jax.jvp`, the tangent of the gains (and plants) carried beside
the state in registers, and writes the outputs and their tangent (the forward kernel runs only
where no tangent is asked for). Only the inputs with a tangent carry one (the gains a fit
moves: JAX's symbolic zeros mark the others), and the flag sums none. Under `jax.vmap` over
tangents (a fit's forward-mode gradient: one tangent a parameter) the tangent kernel is
batched, one program a tangent and block (a tangent and configuration, where the batch is one
block), and the values stay unbatched. Reverse mode through this rule is JAX's error (a
Pallas call has no transpose); a tangent of the reference is refused by name.
``kernel="auto"`` runs the XLA loop for every traced call.

A batch of one block (up to `BLOCK` configurations: a fit's starts) runs a program a
configuration instead, every value a scalar, read and written value by value
(`_Program.one_each`): Triton's coalescing pass walks the whole kernel from each load and store
of a tensor, in a time that grows faster than the kernel's size, so the large kernels (the
tangent and the reverse ones) compile in a fraction of the time (BENCHMARKS.md), while a few
configurations lose nothing, each step's latency being one thread's either way.

What it runs: no traces, and one reference for the whole batch (a DMP is rolled out once,
outside the kernel, as the loop would roll it out; a goal or tau per configuration is not
run here). `unsupported` names what keeps a call out. On a CPU the kernels run in Pallas's
interpreter (for tests; slow).
"""

from __future__ import annotations

import math

import jax
import jax.extend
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
_FLAGS = ("saturated", "diverged", "out_of_range")  # sums of comparisons: no tangent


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


# sincos_f32: pi/2 in four float32 parts (Cody-Waite), the first three of 8, 12 and 12
# significant bits, so that j times each is exact for |j| < 4096 with or without fused
# multiply-adds; and the minimax coefficients of sin and cos on [-pi/4, pi/4], highest order
# first
_HALF_PI_F32 = (
    1.5703125,
    0.0004838705062866211,
    -4.371395334601402e-08,
    2.5633440682570896e-12,
)
_SIN_F32 = (2.86567956e-6, -1.98559923e-4, 8.33338592e-3, -1.66666672e-1)
_COS_F32 = (2.44677067e-5, -1.38877297e-3, 4.16666567e-2, -5.0e-1)


@jax.custom_jvp
def sincos_f32(x):
    """(sin x, cos x) of a float32 scalar array in about 30 operations, within 2 ulp of the
    exact values for |x| <= 50 whether or not the compiler fuses its multiply-adds
    (tests/test_chain_kernel.py; numpy's own float32 sin is within 1.5).

    A kernel's step is one thread's instructions in sequence, and its time follows their
    number (BENCHMARKS.md): libdevice's sinf and cosf are two calls a joint, each with its own
    range reduction and a branch to a slow path for large arguments, about a ninth of the
    tangent kernel's loop. Here the angle is reduced once by the nearest multiple j of pi/2
    (four products, Cody-Waite), both polynomials are evaluated on the remainder, and j's
    quadrant picks and signs them. Beyond |x| of about 6,000 the reduction loses accuracy, and
    far beyond it (a diverged run's angles) the values leave [-1, 1]; a joint angle is a few
    radians. The derivative is (cos x, -sin x), not the polynomials'."""
    j = jnp.floor(x * (2.0 / math.pi) + 0.5)
    r = x
    for part in _HALF_PI_F32:
        r = r - j * part
    r2 = r * r
    p_sin, p_cos = _SIN_F32[0], _COS_F32[0]
    for a, b in zip(_SIN_F32[1:], _COS_F32[1:], strict=True):
        p_sin, p_cos = p_sin * r2 + a, p_cos * r2 + b
    s, c = r + (r * r2) * p_sin, p_cos * r2 + 1.0
    quadrant = j - 4.0 * jnp.floor(j * 0.25)  # 0, 1, 2 or 3
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin, cos = jnp.where(odd, c, s), jnp.where(odd, s, c)
    sin = jnp.where(quadrant >= 2.0, -sin, sin)
    cos = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos, cos)
    return sin, cos


@sincos_f32.defjvp
def _sincos_f32_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    sin, cos = sincos_f32(x)
    return (sin, cos), (cos * t, -sin * t)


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


class _Program:
    """The closed loop of one block of configurations as functions of (BLOCK, 1) vectors,
    shared by the kernels: the inputs ``theta`` (one value per `_layout` row: a (BLOCK,)
    vector for the law's scalars, else (BLOCK, 1)), the carry (a flat list: q, q_dot, K, u
    by joint, the metric sums of `_ACC_SCALARS`, the stiffness sums), one step, and the
    first state.

    A step reads the reference row and the force row of its time as lists of scalars, passed
    in (not read from a ref), so that `jax.vjp` of a step gives their cotangents too."""

    def __init__(
        self,
        plant,
        opts: SimOptions,
        layout,
        n_profiles,
        per_config_mix,
        has_plant,
        dtype,
        one_each: bool = False,
    ):
        # one_each: a program a configuration, every value a scalar (`_tangent_kernel`)
        self.one_each = one_each
        self.shape = () if one_each else (BLOCK, 1)
        self.plant, self.opts, self.layout = plant, opts, layout
        self.n_profiles, self.per_config_mix = n_profiles, per_config_mix
        self.has_plant, self.dtype = has_plant, dtype
        self.index = {row: i for i, row in enumerate(layout)}
        self.n = plant.chain.nv
        self.nominal = _constant_params(plant.chain)

    def load_theta(self, cfg_ref) -> list:
        """The block's inputs from the (BLOCK, rows) ref, in one load (`_columns`), or with
        ``one_each`` the configuration's from its (1, rows) ref, value by value."""
        if self.one_each:
            return [cfg_ref[0, j] for j in range(len(self.layout))]
        return self.theta_of(_columns(cfg_ref[...], len(self.layout)))

    def store(self, ref, values, at=()) -> None:
        """``values`` into ``ref[at]``: one store of the block (`_joined`), or with
        ``one_each`` value by value, in order."""
        if self.one_each:
            for j, v in enumerate(values):
                ref[(*at, 0, j)] = v
        else:
            ref[at if at else ...] = _joined(values)

    def theta_of(self, columns, rows=None) -> list:
        """The block's inputs at the `_layout` positions ``rows`` (all of them by default)
        from their (BLOCK, 1) columns, in that order (scalars with ``one_each``)."""
        if self.one_each:
            return list(columns)
        rows = range(len(self.layout)) if rows is None else rows
        law = _LAW_SCALARS[self.opts.law]
        return [
            c[:, 0] if self.layout[i][0] in law else c
            for i, c in zip(rows, columns, strict=True)
        ]

    def _inputs(self, theta):
        """(per-joint gains, plant params, mix weights) from ``theta``."""
        chain, n = self.plant.chain, self.n
        value = lambda name, *i: theta[self.index[(name, i)]]
        scalars = {name: value(name) for name in _LAW_SCALARS[self.opts.law]}
        gains = [
            adaptation.Gains(
                **{name: scalars.get(name) for name in adaptation.SCALAR_FIELDS},
                **{name: value(name, j) for name in adaptation.JOINT_FIELDS},
            )
            for j in range(n)
        ]
        if self.has_plant:
            params = _Params(
                {
                    "body_mass": _Table(
                        {(b,): value("body_mass", b) for b in range(chain.nbody)}
                    ),
                    **{
                        name: _Table(
                            {
                                (b, k): value(name, b, k)
                                for b in range(chain.nbody)
                                for k in range(3)
                            }
                        )
                        for name in ("body_inertia", "body_ipos")
                    },
                    **{
                        name: _Table({(j,): value(name, j) for j in range(n)})
                        for name in ("dof_damping", "dof_armature", "friction")
                    },
                }
            )
        else:
            params = self.nominal
        mix = [value("weights", k) for k in range(self.per_config_mix)]
        return gains, params, mix

    def init(self, theta, x0) -> list:
        """The carry before the first step: at rest at the reference's first row ``x0`` (n
        scalars), K and u at their initial gains, the sums at zero."""
        n = self.n
        zero = jnp.zeros(self.shape, self.dtype)
        gains, _, _ = self._inputs(theta)
        return [
            *[zero + x0[j] for j in range(n)],
            *[zero] * n,
            *[g.k_init for g in gains],
            *[g.u_init for g in gains],
            *[zero] * (len(_ACC_SCALARS) + n),
        ]

    def step(self, carry, theta, x_row, f_row) -> list:
        """The carry after one control step; ``x_row`` the reference row (x_r then x_r_dot,
        2n scalars), ``f_row`` the force row (6 scalars a profile, or the premixed 6)."""
        plant, opts, chain, n = self.plant, self.opts, self.plant.chain, self.n
        dtype, nominal = self.dtype, self.nominal
        limits, q_range = np.asarray(plant.limits), np.asarray(plant.q_range)
        gains, params, mix = self._inputs(theta)
        q, qd, k, u = (carry[i * n : (i + 1) * n] for i in range(4))
        sums = carry[4 * n : 4 * n + len(_ACC_SCALARS)]
        k_sum = carry[4 * n + len(_ACC_SCALARS) :]
        zero = jnp.zeros(self.shape, dtype)
        sincos = sincos_f32 if np.dtype(dtype) == np.float32 else None
        kin = _chain.kinematics(chain, q, sincos=sincos)
        if opts.compensation == "none":
            comp = [zero] * n
        else:
            comp = _chain.bias_entries(
                chain, nominal, kin, qd, velocity=opts.compensation == "bias"
            )
        x_r, x_r_dot = x_row[:n], x_row[n:]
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
                jnp.minimum(jnp.maximum(comp[j] + tau_c_j, limits[j, 0]), limits[j, 1])
            )
        # the physics step (`chain_backend._Physics.advance`)
        if self.has_plant:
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
            if self.has_plant:  # the plant's smooth Coulomb friction
                s = s + (-params.friction[j]) * jnp.tanh(qd[j] / FRICTION_VELOCITY)
            smooth.append(s + actuator)
        if self.n_profiles:
            if self.per_config_mix:
                w = [
                    _total([mix[p] * f_row[6 * p + c] for p in range(self.n_profiles)])
                    for c in range(6)
                ]
            else:
                w = list(f_row[:6])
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
        sq_error, max_abs, sq_tau, sq_fb, sq_ff, saturated, diverged, outside = sums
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
        sums = [
            sq_error + _total([x * x for x in e]) / n,
            jnp.maximum(max_abs, _maximum([jnp.abs(x) for x in e])),
            sq_tau + _total([x * x for x in tau_c]),
            sq_fb + _total([x * x for x in v]),
            sq_ff + _total([x * x for x in u_next]),
            saturated + flag(at_limit).astype(dtype),
            jnp.maximum(diverged, bad.astype(dtype)),
            jnp.maximum(outside, flag(out).astype(dtype)) if out else outside,
        ]
        k_sum = [k_sum[j] + k_next[j] for j in range(n)]
        return [*q_next, *qd_next, *k_next, *u_next, *sums, *k_sum]

    def outputs(self, carry) -> list:
        """The kernel's outputs from the last carry, at `output_positions`."""
        return [carry[c] for c in self.output_positions()]

    def output_positions(self) -> list[int]:
        """The carry index of each kernel output, in order: the metric sums, the stiffness
        sums, then the last K."""
        n = self.n
        return [*range(4 * n, 5 * n + len(_ACC_SCALARS)), *range(2 * n, 3 * n)]

    def residual_positions(self) -> list[int]:
        """The carry entries a reverse pass needs at each step: q, qd, K, u and the running
        maximum error (a maximum's derivative depends on its value). The other sums enter
        linearly or through comparisons only, so any value of them gives the same
        derivative, and the reverse pass sets them to zero."""
        n = self.n
        return [*range(4 * n), 4 * n + _ACC_SCALARS.index("max_abs_error")]

    def flag_positions(self) -> list[int]:
        """The carry index of each flag sum (`_FLAGS`): changed by comparisons only, so
        their derivative is zero everywhere it exists."""
        return [4 * self.n + _ACC_SCALARS.index(name) for name in _FLAGS]

    def rows(self, ref_ref, force_ref, t):
        """The step's reference row and force row (lists of scalars) at time ``t``."""
        n = self.n
        x_row = [ref_ref[t, j] for j in range(2 * n)]
        width = 6 * self.n_profiles if self.per_config_mix else 6
        f_row = [force_ref[t, c] for c in range(width)] if self.n_profiles else []
        return x_row, f_row


def _forward_kernel(program: _Program, store_residuals: bool):
    """``(cfg, ref, force?) -> out (, residuals)`` refs: every step of the block; with
    ``store_residuals`` the carry's `residual_positions` before each step too."""
    steps, n_profiles = program.opts.n_steps, program.n_profiles
    kept = program.residual_positions()

    def kernel(cfg_ref, ref_ref, *rest):
        force_ref = rest[0] if n_profiles else None
        outs = rest[1:] if n_profiles else rest
        out_ref = outs[0]
        theta = program.load_theta(cfg_ref)
        x0 = [ref_ref[0, j] for j in range(program.n)]

        def body(t, carry):
            if store_residuals:
                program.store(outs[1], [carry[c] for c in kept], (t,))
            x_row, f_row = program.rows(ref_ref, force_ref, t)
            return program.step(carry, theta, x_row, f_row)

        carry = jax.lax.fori_loop(0, steps, body, program.init(theta, x0))
        program.store(out_ref, program.outputs(carry))

    return kernel


def _backward_kernel(program: _Program, want_ref: bool):
    """``(cfg and g_out, ref, force?, residuals) -> d_cfg (, d_ref)`` refs: the steps in
    reverse, each step's `jax.vjp` at its stored carry. The block's rows and the outputs'
    cotangent come side by side in one table (`_side_by_side`), one load.

    With ``want_ref`` the reference's cotangent is written too, as this block's partial sum
    (its configurations' share), summed over the blocks outside; the force rows get none
    (data to `bioimp.simulate`). Truncated backpropagation (`SimOptions.truncate_every`)
    cuts the state's cotangent where the XLA loop stops its gradient: at the state entering
    every step ``k > 0`` with ``k % truncate_every == 0``."""
    opts, n, n_profiles = program.opts, program.n, program.n_profiles
    steps, every = opts.n_steps, opts.truncate_every
    kept, dtype = program.residual_positions(), program.dtype
    n_carry = 5 * n + len(_ACC_SCALARS)

    p_rows, n_out = _pow2(len(program.layout)), len(program.output_positions())

    def kernel(both_ref, ref_ref, *rest):
        force_ref = rest[0] if n_profiles else None
        rest = rest[1:] if n_profiles else rest
        res_ref, dcfg_ref, *dref = rest
        dref_ref = dref[0] if want_ref else None
        if program.one_each:
            n_rows = len(program.layout)
            theta = [both_ref[0, j] for j in range(n_rows)]
            g_out = [both_ref[0, p_rows + i] for i in range(n_out)]
        else:
            columns = _columns(both_ref[...], both_ref.shape[1])
            theta = program.theta_of(columns[: len(program.layout)])
            g_out = columns[p_rows : p_rows + n_out]
        zero = jnp.zeros(program.shape, dtype)
        g_carry = [zero] * n_carry
        for i, c in enumerate(program.output_positions()):
            g_carry[c] = g_carry[c] + g_out[i]
        g_theta = [jnp.zeros_like(a) for a in theta]
        block_sum = lambda a: jnp.sum(a)

        def body(i, state):
            g_carry, g_theta = state
            t = steps - 1 - i
            carry = [zero] * n_carry
            if program.one_each:
                for k, c in enumerate(kept):
                    carry[c] = res_ref[t, 0, k]
            else:
                # the row as `_joined` wrote it
                stored = _columns(res_ref[t], _pow2(len(kept)))
                for c, at in zip(kept, _joined_positions(len(kept)), strict=True):
                    carry[c] = stored[at]
            x_row, f_row = program.rows(ref_ref, force_ref, t)
            if want_ref:
                _, pull = jax.vjp(
                    lambda c, th, x: program.step(c, th, x, f_row), carry, theta, x_row
                )
                g_prev, g_th, g_x = pull(g_carry)
                for j in range(2 * n):
                    dref_ref[0, t, j] = block_sum(g_x[j])
            else:  # no cotangent formed for the reference (a sum over the block a value)
                _, pull = jax.vjp(
                    lambda c, th: program.step(c, th, x_row, f_row), carry, theta
                )
                g_prev, g_th = pull(g_carry)
            if every is not None:  # the state's gradient stops at a window start
                cut = (jax.lax.rem(t, jnp.asarray(every, t.dtype)) == 0) & (t > 0)
                g_prev = [
                    jnp.where(cut, jnp.zeros_like(g), g) if c < 4 * n else g
                    for c, g in enumerate(g_prev)
                ]
            return g_prev, [a + b for a, b in zip(g_theta, g_th, strict=True)]

        g_carry, g_theta = jax.lax.fori_loop(0, steps, body, (g_carry, g_theta))
        x0 = [ref_ref[0, j] for j in range(n)]
        _, pull = jax.vjp(program.init, theta, x0)
        g_th, g_x0 = pull(g_carry)
        totals = [a + b for a, b in zip(g_theta, g_th, strict=True)]
        if not program.one_each:  # the law's scalars are (BLOCK,) vectors in a block
            totals = [a if a.ndim == 2 else a[:, None] for a in totals]
        program.store(dcfg_ref, totals)
        if want_ref:
            for j in range(n):
                dref_ref[0, 0, j] = dref_ref[0, 0, j] + block_sum(g_x0[j])

    return kernel


def _tangent_kernel(program: _Program, live: tuple[int, ...]):
    """``(cfg and t_cfg, ref, force?) -> out and t_out`` refs: every step with the tangent of
    its inputs carried beside the carry (`jax.jvp` of each step, traced inside the kernel),
    and at the end the outputs and their tangent side by side.

    Only the `_layout` rows at ``live`` carry a tangent (``t_cfg`` holds theirs, in that
    order): the others' is zero by construction (a fit's fixed gains), so their terms are left
    out of the traced step rather than multiplied by zero, and their registers are free. The
    carry's flags (`_FLAGS`) have no tangent either: they change by comparisons only.

    A program runs one configuration (``program.one_each``) or a block of `BLOCK`, as every
    kernel here (the module docstring).

    The reference and the force rows carry no tangent (`_differentiable` refuses one for the
    reference; the force profiles are data to `bioimp.simulate`). Truncated backpropagation
    (`SimOptions.truncate_every`) zeroes the state's tangent where the XLA loop stops its
    gradient: at the state entering every step ``k > 0`` with ``k % truncate_every == 0``."""
    opts, n, n_profiles = program.opts, program.n, program.n_profiles
    steps, every = opts.n_steps, opts.truncate_every
    rows = len(program.layout)
    width = _pow2(rows)
    flags = program.flag_positions()
    n_carry = 5 * n + len(_ACC_SCALARS)
    moving = [c for c in range(n_carry) if c not in flags]

    def kernel(both_ref, ref_ref, *rest):
        force_ref = rest[0] if n_profiles else None
        t_out_ref = rest[-1]
        if program.one_each:
            columns = [both_ref[0, j] for j in range(width + len(live))]
        else:  # the rows and their tangents side by side, one load (`_columns`)
            columns = _columns(both_ref[...], both_ref.shape[1])
        theta = program.theta_of(columns[:rows])
        t_live = program.theta_of(columns[width : width + len(live)], live)

        def with_live(values):
            """``theta`` with the live rows' values replaced by ``values``."""
            out = list(theta)
            for i, v in zip(live, values, strict=True):
                out[i] = v
            return out

        def merged(moved, fixed):
            """The whole carry from its entries with a tangent and the flags."""
            carry = [None] * n_carry
            for c, v in zip(moving, moved, strict=True):
                carry[c] = v
            for c, v in zip(flags, fixed, strict=True):
                carry[c] = v
            return carry

        def step(moved, fixed, values, x_row, f_row):
            """The step over the entries with a tangent, and the flags' next values."""
            out = program.step(merged(moved, fixed), with_live(values), x_row, f_row)
            return [out[c] for c in moving], [out[c] for c in flags]

        x0 = [ref_ref[0, j] for j in range(n)]
        th_live = [theta[i] for i in live]
        start = program.init(theta, x0)
        moved, t_moved = jax.jvp(
            lambda values: [program.init(with_live(values), x0)[c] for c in moving],
            (th_live,),
            (t_live,),
        )
        fixed = [start[c] for c in flags]

        def body(t, state):
            moved, fixed, t_moved = state
            if every is not None:  # the state's tangent stops at a window start
                cut = (jax.lax.rem(t, jnp.asarray(every, t.dtype)) == 0) & (t > 0)
                t_moved = [
                    jnp.where(cut, jnp.zeros_like(g), g) if c < 4 * n else g
                    for c, g in zip(moving, t_moved, strict=True)
                ]
            x_row, f_row = program.rows(ref_ref, force_ref, t)
            (moved, fixed), (t_moved, _) = jax.jvp(
                lambda m, v: step(m, fixed, v, x_row, f_row),
                (moved, th_live),
                (t_moved, t_live),
            )
            return moved, fixed, t_moved

        moved, fixed, t_moved = jax.lax.fori_loop(
            0, steps, body, (moved, fixed, t_moved)
        )
        zero = jnp.zeros(program.shape, program.dtype)
        carry = merged(moved, fixed)
        t_carry = merged(t_moved, [zero] * len(flags))
        program.store(t_out_ref, program.outputs(carry) + program.outputs(t_carry))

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
        columns = tuple(c.astype(dtype) for c in columns)
        n_out = len(_ACC_SCALARS) + 2 * n
        # the force operand's profiles: each mixed in the kernel, or the one premixed wrench
        profiles = 0 if force is None else (n_profiles if per_config_mix else 1)
        # a batch of one block runs a program a configuration (`_Program.one_each`)
        program = _Program(
            plant,
            opts,
            layout,
            profiles,
            mix_rows,
            has_plant,
            dtype,
            one_each=padded == BLOCK,
        )
        mode = "forward" if opts.kernel == "pallas-jvp" else "reverse"
        out = _differentiable(program, n_out, padded, interpret, mode, size)(
            columns, ref, *operands
        )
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

    return fn


def _differentiable(
    program: _Program,
    n_out: int,
    padded: int,
    interpret: bool,
    mode: str = "reverse",
    size: int | None = None,
):
    """``(columns, ref, force?) -> out`` by the forward kernel, with one derivative rule;
    ``columns`` the `_layout` rows, each (size,), stacked and padded to the kernels' table.

    ``mode="reverse"``: a reverse-mode rule (`jax.custom_vjp`), the forward kernel that also
    stores each step's carry, then the reverse kernel; forward mode (`jax.jvp`) through it is
    JAX's TypeError, which `bioimp.simulate` names where it sees it. ``mode="forward"``: a
    forward-mode rule (`jax.custom_jvp`), the tangent kernel (`_tangent_kernel`) for the
    values and the tangent of ``cfg`` in one launch (`_forward_mode`); reverse mode
    through it is JAX's error (a Pallas call has no transpose). ``kernel="auto"`` runs traced
    calls on the XLA loop."""
    size = size or padded
    # a program a configuration (the batch's, not the block's padding) or a block
    block = 1 if program.one_each else BLOCK
    grid = size if program.one_each else padded // BLOCK
    n_rows = len(program.layout)
    n_kept = len(program.residual_positions())
    steps, dtype = program.opts.n_steps, program.dtype
    # in the kernels a block's rows are one (BLOCK, 2^k) load or store (`_columns`, `_joined`)
    p_rows, p_out, p_kept = _pow2(n_rows), _pow2(n_out), _pow2(n_kept)
    res_shape = jax.ShapeDtypeStruct((steps, padded, p_kept), dtype)
    res_spec = pl.BlockSpec((steps, block, p_kept), lambda i: (0, i, 0))

    def table(columns):
        """The (rows, padded) table of ``columns``, the padding's copies of the last."""
        return jnp.pad(jnp.stack(columns), ((0, 0), (0, padded - size)), mode="edge")

    def rows_of(table, count):
        """What a kernel stored, (padded, 2^k) -> (count, padded); the padding's rows, which a
        program a configuration never writes, as zeros."""
        if program.one_each:
            return jnp.pad(table[:size, :count].T, ((0, 0), (0, padded - size)))
        return _by_row(table, count)

    def run(store, cfg, ref, *operands):
        kernel = _forward_kernel(program, store)
        shapes = [jax.ShapeDtypeStruct((padded, p_out), dtype)]
        specs = [_block(p_out, block)]
        if store:
            shapes.append(res_shape)
            specs.append(res_spec)
        outs = pl.pallas_call(
            kernel,
            out_shape=tuple(shapes),
            grid=(grid,),
            in_specs=[
                _block(p_rows, block),
                _whole(ref),
                *(_whole(a) for a in operands),
            ],
            out_specs=tuple(specs),
            interpret=interpret,
            compiler_params=_compiler_params(),
            name="bioimp_chain_loop",
        )(_by_config(cfg, p_rows), ref, *operands)
        return (rows_of(outs[0], n_out), *outs[1:])

    if mode == "forward":
        return _forward_mode(
            program, run, n_out, padded, interpret, (block, grid, rows_of, table)
        )

    @jax.custom_vjp
    def fn(columns, ref, *operands):
        return run(False, table(columns), ref, *operands)[0]

    def fwd(columns, ref, *operands):
        values = [table([p.value for p in columns])]
        values += [p.value for p in (ref, *operands)]
        out, res = run(True, *values)
        return out, (values, res, ref.perturbed)

    def bwd(saved, g_out):
        (cfg, ref, *operands), res, want_ref = saved
        if isinstance(g_out, jax.custom_derivatives.SymbolicZero):
            g_out = jnp.zeros(g_out.shape, g_out.dtype)
        kernel = _backward_kernel(program, want_ref)
        shapes = [jax.ShapeDtypeStruct((padded, p_rows), dtype)]
        specs = [_block(p_rows, block)]
        if want_ref:  # each program's share, summed below
            shapes.append(jax.ShapeDtypeStruct((grid, *ref.shape), dtype))
            specs.append(pl.BlockSpec((1, *ref.shape), lambda i: (i, 0, 0)))
        both = _side_by_side(_by_config(cfg, p_rows), _by_config(g_out, p_out))
        grads = pl.pallas_call(
            kernel,
            out_shape=tuple(shapes),
            grid=(grid,),
            in_specs=[
                _block(both.shape[1], block),
                _whole(ref),
                *(_whole(a) for a in operands),
                res_spec,
            ],
            out_specs=tuple(specs),
            interpret=interpret,
            compiler_params=_compiler_params(),
            name="bioimp_chain_loop_reverse",
        )(both, ref, *operands, res)
        d_ref = grads[1].sum(axis=0) if want_ref else None
        d_cfg = rows_of(grads[0], n_rows)[:, :size]
        return (tuple(d_cfg), d_ref, *(None for _ in operands))

    fn.defvjp(fwd, bwd, symbolic_zeros=True)
    return fn


def _forward_mode(
    program: _Program, run, n_out: int, padded: int, interpret: bool, programs
):
    """`_differentiable`'s ``mode="forward"``: ``run`` (the forward kernel's launch) for the
    values, with a `jax.custom_jvp` rule that launches `_tangent_kernel` alone: it computes
    the values beside their tangent, so a tangent costs one kernel and one compile.
    ``programs`` is `_differentiable`'s ``(block, grid, rows_of, table)``: a program a
    configuration or a block, how many, what a kernel's stored table holds, and the table of
    the rows.

    The rule's tangent kernel carries the tangent of the rows that have one (JAX's symbolic
    zeros mark the others: a fit's fixed gains), one kernel for each such set of rows.

    Under `jax.vmap` over tangents (a fit's forward-mode gradient: one tangent a parameter)
    the tangent kernel runs one program a tangent and configuration or block, and each
    computes the values; the rule (`jax.custom_batching.custom_vmap`) returns the first
    tangent's as the values, unbatched, where nothing but the tangent is batched, as the
    values of `jax.jvp` are (``jax.vmap(push, out_axes=(None, 0))`` holds)."""
    block, grid, rows_of, table = programs
    p_rows, p_both = _pow2(len(program.layout)), _pow2(2 * n_out)
    SymbolicZero = jax.custom_derivatives.SymbolicZero
    rules = {}

    def tangent_of(live: tuple[int, ...]):
        """The tangent kernel's launch for the rows at ``live``, with its batching rule."""
        if live in rules:
            return rules[live]

        traced = {}  # input shapes -> the launch's jaxpr

        def launch(cfg, t_cfg, ref, *operands):
            """`launch_kernel` from its jaxpr, traced once for these input shapes: the batching
            rule's `jax.vmap` of it then batches the traced Pallas call instead of tracing the
            kernel's body a second time (`jax.custom_batching.custom_vmap` traces the
            unbatched function first)."""
            args = (cfg, t_cfg, ref, *operands)
            shapes = tuple((jnp.shape(a), jnp.result_type(a)) for a in args)
            if shapes not in traced:
                specs = [jax.ShapeDtypeStruct(*shape) for shape in shapes]
                traced[shapes] = jax.make_jaxpr(launch_kernel)(*specs)
            jaxpr = traced[shapes]
            return tuple(jax.extend.core.jaxpr_as_fun(jaxpr)(*args))

        def launch_kernel(cfg, t_cfg, ref, *operands):
            """``(out, t_out)``, each (n_out, padded): the tangent kernel's one launch."""
            both = _side_by_side(
                _by_config(cfg, p_rows), _by_config(t_cfg, _pow2(len(live)))
            )
            stored = pl.pallas_call(
                _tangent_kernel(program, live),
                out_shape=jax.ShapeDtypeStruct((padded, p_both), program.dtype),
                grid=(grid,),
                in_specs=[
                    _block(both.shape[1], block),
                    _whole(ref),
                    *(_whole(a) for a in operands),
                ],
                out_specs=_block(p_both, block),
                interpret=interpret,
                compiler_params=_compiler_params(),
                name="bioimp_chain_loop_tangent",
            )(both, ref, *operands)
            rows = rows_of(stored, 2 * n_out)
            return rows[:n_out], rows[n_out:]

        tangent = jax.custom_batching.custom_vmap(launch)

        @tangent.def_vmap
        def _batched(axis_size, in_batched, cfg, t_cfg, ref, *operands):
            values_batched = any(b for i, b in enumerate(in_batched) if i != 1)
            in_axes = [0 if b else None for b in in_batched]
            out, t_out = jax.vmap(launch, in_axes=in_axes, axis_size=axis_size)(
                cfg, t_cfg, ref, *operands
            )
            if not values_batched:  # every program computed the same values
                out = out[0]
            return (out, t_out), (values_batched, True)

        rules[live] = tangent
        return tangent

    @jax.custom_jvp
    def fn(columns, ref, *operands):
        return run(False, table(columns), ref, *operands)[0]

    def jvp(primals, tangents):
        columns, ref, *operands = primals
        t_columns, t_ref = tangents[:2]  # the force profiles' are left out: data
        if not isinstance(t_ref, SymbolicZero):
            raise BioimpError(
                'kernel: "pallas-jvp" carries the tangents of the gains and plants, not of '
                'the reference (a DMP goal or tau); give kernel="xla" or "auto"'
            )
        live = tuple(
            i for i, t in enumerate(t_columns) if not isinstance(t, SymbolicZero)
        )
        if not live:
            out = run(False, table(columns), ref, *operands)[0]
            return out, jnp.zeros_like(out)
        t_cfg = table([t_columns[i] for i in live])
        return tangent_of(live)(table(columns), t_cfg, ref, *operands)

    fn.defjvp(jvp, symbolic_zeros=True)
    return fn


def _whole(a) -> pl.BlockSpec:
    """The whole array ``a`` in every program."""
    return pl.BlockSpec(a.shape, lambda i: (0,) * a.ndim)


def _block(width: int, block: int = BLOCK) -> pl.BlockSpec:
    """Program ``i``'s ``block`` configurations of a (padded, width) table."""
    return pl.BlockSpec((block, width), lambda i: (i, 0))


def _by_config(a, width: int):
    """(rows, padded) -> (padded, width): the rows in order, zeros after them."""
    return jnp.pad(a, ((0, width - a.shape[0]), (0, 0))).T


def _by_row(a, rows: int):
    """What a kernel stored with `_joined`, (padded, 2^k) -> (rows, padded)."""
    return a[:, _joined_positions(rows)].T


def _side_by_side(a, b):
    """Two (padded, width) tables as one, zero columns after them to a power of two: a kernel
    reads both in one load (`_columns`), as each memory access of a tensor costs Triton's
    coalescing pass a walk over the whole kernel."""
    width = a.shape[1] + b.shape[1]
    pad = jnp.zeros((a.shape[0], _pow2(width) - width), a.dtype)
    return jnp.concatenate([a, b, pad], axis=1)


def _pow2(n: int) -> int:
    """The least power of two >= n."""
    return 1 << max(0, (n - 1).bit_length())


def _columns(x, count: int) -> list:
    """The first ``count`` columns of a (BLOCK, 2^k) value, each (BLOCK, 1).

    A block's rows are read in one load and split in registers: Triton's coalescing pass
    walks the whole kernel from every load and store of a tensor (its time grows with their
    number times the kernel's size squared), so a kernel with one memory access a table
    compiles in seconds where one a row took minutes."""
    width = x.shape[1]
    return (jnp.split(x, width, axis=1) if width > 1 else [x])[:count]


def _joined(values: list):
    """(BLOCK, 1) values as one (BLOCK, 2^k) value (zeros after them) for one store; value
    ``i`` lands in column ``_joined_positions(len(values))[i]``. Triton joins two tensors
    at a time along a new last axis, so the columns come in a shuffled order."""
    parts = list(values) + [values[0] * 0] * (_pow2(len(values)) - len(values))
    while len(parts) > 1:
        parts = [
            _stack_last(a, b).reshape(a.shape[0], -1)
            for a, b in zip(parts[::2], parts[1::2], strict=True)
        ]
    return parts[0]


def _stack_last(a, b):
    xp = np if isinstance(a, np.ndarray) else jnp
    return xp.stack([a, b], axis=-1)


def _joined_positions(count: int) -> np.ndarray:
    """The column of each of ``count`` values in `_joined`'s result."""
    order = _joined([np.array([[i]]) for i in range(_pow2(count))])[0]
    positions = np.empty(order.size, int)
    positions[order] = np.arange(order.size)
    return positions[:count]


def _compiler_params():
    from jax.experimental.pallas import triton as plgpu

    return plgpu.CompilerParams(num_warps=NUM_WARPS, num_stages=1)
