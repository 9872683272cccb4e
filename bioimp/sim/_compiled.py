"""The MuJoCo C backend's closed loop compiled with numba: the law beside MuJoCo's own step.

The numpy engine of `bioimp.sim.mujoco_backend` evaluates the controller over the whole batch once
per control step, so each step pays Python's and numpy's per-call costs on top of the physics. Here
each simulation runs all of its control steps inside one compiled function: ``mj_step1`` (the
position and velocity stages at the measured state, which give ``qfrc_bias`` and the end
effector's pose), the controller, ``mj_step2`` (actuation, acceleration, Euler integration),
the metric sums; the simulations are spread over threads in contiguous shares, each thread
running the compiled loop over its share with the GIL released, as `mujoco.rollout` spreads its
own. The loop itself is serial: numba compiles it in well under half the time its parallel
form took (a first call of 6-7 s against 14-15 s on the 2-core host, BENCHMARKS.md; once per
installation, the compile being cached on disk). MuJoCo's C functions are called through their
addresses in the ``libmujoco`` the ``mujoco`` package loads, on the ``mjModel`` / ``mjData``
that its Python objects own (``_address``, the bindings' pointer to the C struct).

The arithmetic is that of `bioimp.sim._control.command` and `bioimp.sim._control.account` (the
law of `bioimp.adaptation.update`, Eqs. 8-26, and the sums of `bioimp.metrics.accumulate`) in
the same order, element by element; the physics is MuJoCo's own. The loop's results equal the
numpy loop's except where numpy's vectorised ``exp`` and ``tanh`` round differently from the C
library's (a unit in the last place; `tests/test_compiled.py` holds both and states the
tolerance). This is the law's only second implementation.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import functools
import glob
import os

import mujoco
import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from bioimp import metrics
from bioimp.sim._control import TRACE_FIELDS
from bioimp.sim._plant import FRICTION_VELOCITY

# The mjData and mjModel fields the loop reads or writes, in the order of its address rows.
DATA_FIELDS = (
    "qpos",
    "qvel",
    "ctrl",
    "qfrc_bias",
    "qfrc_applied",
    "xfrc_applied",
    "site_xpos",
    "xipos",
)
QPOS, QVEL, CTRL, QFRC_BIAS, QFRC_APPLIED, XFRC_APPLIED, SITE_XPOS, XIPOS = range(8)
PLANT_FIELDS = ("body_mass", "body_inertia", "body_ipos", "dof_damping", "dof_armature")
# How the compensation torque is computed (`rollout`).
COMP_NONE, COMP_OWN_BIAS, COMP_AUX_BIAS, COMP_AUX_GRAVITY = range(4)
LAW_CODES = {"biomimetic": 0, "original": 1}
# MuJoCo's C API as the loop calls it, by name, in the order of `function_addresses`.
C_FUNCTIONS = (
    "mj_step1",  # void (const mjModel*, mjData*)
    "mj_step2",
    "mj_fwdPosition",
    "mj_fwdVelocity",
    "mj_resetData",
    "mj_setConst",  # void (mjModel*, mjData*)
    "mj_makeData",  # mjData* (const mjModel*)
    "mj_deleteData",  # void (mjData*)
    "mj_copyModel",  # mjModel* (mjModel* dest, const mjModel*)
    "mj_deleteModel",  # void (mjModel*)
    "mj_kinematics",  # void (const mjModel*, mjData*)
    "mj_comPos",
    "mj_comVel",
    "mj_rne",  # void (const mjModel*, mjData*, int flg_acc, mjtNum* result)
)
(F_STEP1, F_STEP2, F_POS, F_VEL, F_RESET, F_CONST, F_MAKE, F_DEL, F_COPY, F_DELM, F_KIN,
 F_COMPOS, F_COMVEL, F_RNE) = range(len(C_FUNCTIONS))  # fmt: skip


def _library_path() -> str:
    """The MuJoCo shared library inside the ``mujoco`` package (the one its bindings load)."""
    root = os.path.dirname(mujoco.__file__)
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco*.dll"):
        found = sorted(glob.glob(os.path.join(root, pattern)))
        if found:
            return found[0]
    raise OSError(f"no MuJoCo shared library in {root}")


@functools.cache
def function_addresses() -> np.ndarray:
    """The addresses of `C_FUNCTIONS` in the loaded ``libmujoco``, as int64."""
    lib = ctypes.CDLL(_library_path())
    return np.array(
        [
            ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
            for name in C_FUNCTIONS
        ],
        np.int64,
    )


def _pointer_offsets(struct, names) -> np.ndarray:
    """Byte offsets, inside the C struct behind ``struct`` (an MjData or MjModel), of the
    pointers to its array fields ``names``; -1 for an empty field (nothing to point at).

    Found by reading the struct a word at a time until every field's array address has been
    seen, so nothing past the struct's end is read, whatever MuJoCo's version lays out.
    """
    targets: dict[int, list[str]] = {}
    for name in names:
        array = getattr(struct, name)
        if array.size:
            targets.setdefault(array.ctypes.data, []).append(name)
    found = {name: -1 for name in names}
    word = 0
    while targets:
        value = ctypes.c_uint64.from_address(struct._address + 8 * word).value
        for name in targets.pop(value, ()):
            found[name] = 8 * word
        word += 1
        if word > 1 << 20:
            raise OSError(f"{type(struct).__name__}: fields {names} not found")
    return np.array([found[name] for name in names], np.int64)


@functools.cache
def _size_names() -> tuple[str, ...]:
    """mjModel's integer size fields (nq, nv, nbody, ...): together they fix where its and its
    data's arrays start."""
    probe = mujoco.MjModel.from_xml_string("<mujoco/>")
    return tuple(
        name
        for name in dir(mujoco.MjModel)
        if name.startswith("n") and isinstance(getattr(probe, name, None), int)
    )


_LAYOUTS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
# shares a thread: more shares than threads even out simulations that stop early (diverged)
SHARES_PER_THREAD = 4


def layout(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """Pointer offsets of `DATA_FIELDS` in the model's mjData and of `PLANT_FIELDS` in mjModel.

    Found on this model and a data of it, not a stand-in: where an array is empty, its pointer
    equals the next array's, so the first struct word holding an address names the field only
    for models with the same sizes (the cache's key).
    """
    key = tuple(getattr(model, name) for name in _size_names())
    if key not in _LAYOUTS:
        data = mujoco.MjData(model)
        _LAYOUTS[key] = (
            _pointer_offsets(data, DATA_FIELDS),
            _pointer_offsets(model, PLANT_FIELDS),
        )
    return _LAYOUTS[key]


def _fn_type(ret, n_args):
    return ir.FunctionType(ret, [cgutils.voidptr_t] * n_args)


@intrinsic
def _call(typingctx, function, args):
    """``function(*args)`` for a C function of pointer arguments returning void; the function
    and its arguments are int64 addresses (arguments, not constants, so the compiled loop can
    be cached on disk)."""
    sig = types.void(function, args)

    def codegen(context, builder, signature, llargs):
        values = cgutils.unpack_tuple(builder, llargs[1], len(signature.args[1]))
        fnty = _fn_type(ir.VoidType(), len(values))
        fn = builder.inttoptr(llargs[0], fnty.as_pointer())
        builder.call(fn, [builder.inttoptr(v, cgutils.voidptr_t) for v in values])
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _call_ptr(typingctx, function, args):
    """As `_call` for a C function that returns a pointer, given back as an int64."""
    sig = types.int64(function, args)

    def codegen(context, builder, signature, llargs):
        values = cgutils.unpack_tuple(builder, llargs[1], len(signature.args[1]))
        fnty = _fn_type(cgutils.voidptr_t, len(values))
        fn = builder.inttoptr(llargs[0], fnty.as_pointer())
        out = builder.call(fn, [builder.inttoptr(v, cgutils.voidptr_t) for v in values])
        return builder.ptrtoint(out, ir.IntType(64))

    return sig, codegen


@intrinsic
def _call_rne(typingctx, function, model, data, result):
    """``mj_rne(model, data, 0, result)``: the bias forces without acceleration."""
    sig = types.void(function, model, data, result)

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(
            ir.VoidType(),
            [cgutils.voidptr_t, cgutils.voidptr_t, i32, cgutils.voidptr_t],
        )
        fn = builder.inttoptr(args[0], fnty.as_pointer())
        ptrs = [builder.inttoptr(v, cgutils.voidptr_t) for v in args[1:]]
        builder.call(fn, [ptrs[0], ptrs[1], ir.Constant(i32, 0), ptrs[2]])
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _load(typingctx, address):
    """The int64 (a pointer field of a C struct) stored at ``address``."""
    sig = types.int64(address)

    def codegen(context, builder, signature, args):
        ptr = builder.inttoptr(args[0], ir.IntType(64).as_pointer())
        return builder.load(ptr)

    return sig, codegen


@intrinsic
def _f64_ptr(typingctx, address):
    """An int64 address as a float64 pointer, for `numba.carray`."""
    sig = types.CPointer(types.float64)(address)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

    return sig, codegen


@numba.njit(inline="always")
def _field(struct, offsets, index, size):
    """Field ``index`` of a C struct (its pointer at ``offsets[index]``) as a float64 array."""
    return numba.carray(_f64_ptr(_load(struct + offsets[index])), (size,))


@numba.njit(inline="always")
def _nanmax(m, x):
    """np.maximum's value: NaN wins."""
    return x if (x > m or x != x) else m


@numba.njit(inline="always")
def _clip(x, lo, hi):
    """np.clip's value, NaN kept."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@numba.njit(inline="always", cache=True)
def law_step(
    law, k, u, e, e_dot, pi, delta, a, b, gamma, mu, alpha, beta, k_min, k_max
):
    """`bioimp.adaptation.update` for one joint: ``(k, u, v)`` after the step (Eqs. 18, 22-26,
    9, 14), in its order of operations; ``law`` is a `LAW_CODES` value."""
    eps = pi * (e + delta * e_dot)  # Eq. 18
    abs_eps = abs(eps)
    if law == 0:
        gamma = a / (1.0 + b * abs_eps)  # Eq. 25
        relax = np.exp(-abs_eps)  # Eq. 26
    else:  # gamma as given (Eq. 22)
        relax = 1.0 - mu  # Eq. 23
    k = _clip(k + beta * abs_eps - gamma, k_min, k_max)  # Eq. 22
    u = u + alpha * eps - relax * u  # Eqs. 23 / 26
    v = k * e + 2.0 * np.sqrt(k) * e_dot  # Eqs. 9, 14
    return k, u, v


@numba.njit(nogil=True, cache=True)
def _loop(
    first,
    last,
    fns,
    model,
    data_offsets,
    model_offsets,
    plant,
    friction,
    compensation,
    full_bias,
    law,
    scalars,
    joints,
    x_r,
    x_r_dot,
    limits,
    q_range,
    max_qvel,
    force,
    mix,
    site,
    body,
    trace_every,
    acc_scalars,
    acc_joints,
    acc_flags,
    traces,
):
    """The control steps of simulations ``first`` to ``last - 1`` (see the module docstring);
    results in place, in those simulations' rows only.

    Shapes (B simulations, n joints, T steps): ``fns`` `C_FUNCTIONS`' addresses; ``model`` the
    physics model's address (the nominal model, which the compensation also uses);
    ``data_offsets``, ``model_offsets`` from `layout`; ``plant`` a tuple of `PLANT_FIELDS`,
    each (B, size) (a per-simulation copy of the model with them and its constants recomputed
    by ``mj_setConst``) or (0, size) for none; ``friction`` (B or 0, n); ``full_bias``: the
    compensation's data runs the whole position and velocity stages (a model with tendons, whose
    armature adds to qfrc_bias), else only kinematics, centres of mass, their velocities and the
    RNE; ``scalars`` (B, 6) pi,
    delta, a, b, gamma, mu; ``joints`` (B, 6, n) alpha, beta, k_min, k_max, k_init, u_init;
    ``x_r``, ``x_r_dot`` (T, 1 or B, n); ``limits``, ``q_range`` (n, 2); ``force`` (T or 0, K,
    6) and ``mix`` (1 or B, K); ``acc_scalars`` (B, 7) the sums sq_error, max_abs_error,
    sq_tau, sq_feedback, sq_feedforward, saturated, steps; ``acc_joints`` (B, 2, n)
    stiffness_sum, stiffness_last; ``acc_flags`` (B, 2) diverged, out_of_range; ``traces``
    (8, B, T // trace_every or 0, n), `TRACE_FIELDS` order.
    """
    n_steps, n = x_r.shape[0], x_r.shape[2]
    n_force = force.shape[1] if force.shape[0] else 0
    own_model = plant[0].shape[0] > 0
    for s in range(first, last):
        m = model
        if (
            own_model
        ):  # this simulation's plant: the model with its fields, then mj_setConst
            m = _call_ptr(fns[F_COPY], (np.int64(0), model))
            for f in range(len(PLANT_FIELDS)):
                size = plant[f].shape[1]
                dest = _field(m, model_offsets, f, size)
                for c in range(size):
                    dest[c] = plant[f][s, c]
        d = _call_ptr(fns[F_MAKE], (m,))
        if own_model:
            _call(fns[F_CONST], (m, d))
        _call(fns[F_RESET], (m, d))
        qpos = _field(d, data_offsets, QPOS, n)
        qvel = _field(d, data_offsets, QVEL, n)
        ctrl = _field(d, data_offsets, CTRL, n)
        bias = _field(d, data_offsets, QFRC_BIAS, n)
        applied = _field(d, data_offsets, QFRC_APPLIED, n)
        aux = 0
        comp = bias
        aux_qpos = aux_qvel = bias
        if (
            compensation >= COMP_AUX_BIAS
        ):  # the compensation's own data, of the nominal model
            aux = _call_ptr(fns[F_MAKE], (model,))
            _call(fns[F_RESET], (model, aux))
            aux_qpos = _field(aux, data_offsets, QPOS, n)
            aux_qvel = _field(aux, data_offsets, QVEL, n)
            comp = _field(aux, data_offsets, QFRC_BIAS, n)
        xfrc = site_pos = com = bias
        if n_force:
            xfrc = _field(d, data_offsets, XFRC_APPLIED, 6 * (body + 1))[6 * body :]
            site_pos = _field(d, data_offsets, SITE_XPOS, 3 * (site + 1))[3 * site :]
            com = _field(d, data_offsets, XIPOS, 3 * (body + 1))[3 * body :]
        pi, delta, a, b = scalars[s, 0], scalars[s, 1], scalars[s, 2], scalars[s, 3]
        gamma_c, mu = scalars[s, 4], scalars[s, 5]
        alpha, beta = joints[s, 0], joints[s, 1]
        k_min, k_max = joints[s, 2], joints[s, 3]
        k = joints[s, 4].copy()
        u = joints[s, 5].copy()
        q = np.empty(n)
        q_dot = np.empty(n)
        tau_c = np.empty(n)
        tau = np.empty(n)
        wrench = np.empty(6)
        stiffness_sum = np.zeros(n)
        r = s if x_r.shape[1] > 1 else 0
        w_row = s if mix.shape[0] > 1 else 0
        sq_error = sq_tau = sq_feedback = sq_feedforward = saturated = steps = 0.0
        max_abs_error = 0.0
        diverged = out_of_range = False
        for j in range(n):
            qpos[j] = x_r[0, r, j]
            qvel[j] = 0.0
        _call(fns[F_STEP1], (m, d))  # the stages at the first state
        for i in range(n_steps):
            for j in range(n):
                q[j] = qpos[j]
                q_dot[j] = qvel[j]
            if aux:  # the nominal model at the measured state
                for j in range(n):
                    aux_qpos[j] = q[j]
                    aux_qvel[j] = q_dot[j] if compensation == COMP_AUX_BIAS else 0.0
                if full_bias:
                    _call(fns[F_POS], (model, aux))
                    _call(fns[F_VEL], (model, aux))
                else:  # what qfrc_bias needs of those stages (mj_fwdVelocity's mj_rne)
                    _call(fns[F_KIN], (model, aux))
                    _call(fns[F_COMPOS], (model, aux))
                    _call(fns[F_COMVEL], (model, aux))
                    _call_rne(
                        fns[F_RNE], model, aux, _load(aux + data_offsets[QFRC_BIAS])
                    )
            # bioimp.sim._control.command with bioimp.adaptation.update (Eqs. 8-26)
            at_limit = False
            sq_e = sq_t = sq_v = sq_u = 0.0
            step_max = 0.0
            for j in range(n):
                e = x_r[i, r, j] - q[j]
                e_dot = x_r_dot[i, r, j] - q_dot[j]
                k_j, u_j, v_j = law_step(
                    law, k[j], u[j], e, e_dot, pi, delta, a, b, gamma_c, mu,
                    alpha[j], beta[j], k_min[j], k_max[j],
                )  # fmt: skip
                k[j] = k_j
                u[j] = u_j
                tau_c[j] = u_j + v_j  # Eq. 8
                c = comp[j] if compensation != COMP_NONE else 0.0
                tau[j] = _clip(c + tau_c[j], limits[j, 0], limits[j, 1])
                at_limit |= (tau[j] <= limits[j, 0]) | (tau[j] >= limits[j, 1])
                ctrl[j] = tau[j]
                sq_e += e * e
                sq_t += tau_c[j] * tau_c[j]
                sq_v += v_j * v_j
                sq_u += u_j * u_j
                step_max = _nanmax(step_max, abs(e))
            if friction.shape[0]:  # bioimp.sim._plant's smooth Coulomb friction
                for j in range(n):
                    applied[j] = -friction[s, j] * np.tanh(q_dot[j] / FRICTION_VELOCITY)
            if n_force:  # bioimp.sim._control.wrench_at_site of the mixed profiles
                for c6 in range(6):
                    w = 0.0
                    for kk in range(n_force):
                        w += mix[w_row, kk] * force[i, kk, c6]
                    wrench[c6] = w
                dx = site_pos[0] - com[0]
                dy = site_pos[1] - com[1]
                dz = site_pos[2] - com[2]
                xfrc[0], xfrc[1], xfrc[2] = wrench[0], wrench[1], wrench[2]
                xfrc[3] = wrench[3] + (dy * wrench[2] - dz * wrench[1])
                xfrc[4] = wrench[4] + (dz * wrench[0] - dx * wrench[2])
                xfrc[5] = wrench[5] + (dx * wrench[1] - dy * wrench[0])
            _call(fns[F_STEP2], (m, d))
            _call(fns[F_STEP1], (m, d))
            # bioimp.sim._control.account with bioimp.metrics.accumulate, on the new state
            vel_max = 0.0
            q_sum = 0.0
            outside = False
            for j in range(n):
                vel_max = _nanmax(vel_max, abs(qvel[j]))
                q_sum += qpos[j]
                outside |= (qpos[j] < q_range[j, 0]) | (qpos[j] > q_range[j, 1])
                stiffness_sum[j] += k[j]
            sq_error += sq_e / n
            max_abs_error = _nanmax(max_abs_error, step_max)
            sq_tau += sq_t
            sq_feedback += sq_v
            sq_feedforward += sq_u
            saturated += 1.0 if at_limit else 0.0
            diverged |= (not vel_max <= max_qvel) | (not np.isfinite(q_sum))
            out_of_range |= outside
            steps += 1.0
            if trace_every and i % trace_every == 0:
                t = i // trace_every
                for j in range(n):
                    traces[0, s, t, j] = q[j]
                    traces[1, s, t, j] = q_dot[j]
                    traces[2, s, t, j] = x_r[i, r, j]
                    traces[3, s, t, j] = x_r_dot[i, r, j]
                    traces[4, s, t, j] = k[j]
                    traces[5, s, t, j] = u[j]
                    traces[6, s, t, j] = tau_c[j]
                    traces[7, s, t, j] = tau[j]
        acc_scalars[s, 0] = sq_error
        acc_scalars[s, 1] = max_abs_error
        acc_scalars[s, 2] = sq_tau
        acc_scalars[s, 3] = sq_feedback
        acc_scalars[s, 4] = sq_feedforward
        acc_scalars[s, 5] = saturated
        acc_scalars[s, 6] = steps
        acc_joints[s, 0] = stiffness_sum
        acc_joints[s, 1] = k
        acc_flags[s, 0] = diverged
        acc_flags[s, 1] = out_of_range
        if aux:
            _call(fns[F_DEL], (aux,))
        _call(fns[F_DEL], (d,))
        if own_model:
            _call(fns[F_DELM], (m,))


def rollout(
    model: mujoco.MjModel,
    opts,
    gains,
    x_r: np.ndarray,
    x_r_dot: np.ndarray,
    force: np.ndarray | None,
    mix: np.ndarray | None,
    nthread: int,
    plant,
    *,
    q_range: np.ndarray,
    limits: np.ndarray,
    site: int | None,
):
    """`bioimp.sim.mujoco_backend.rollout`'s closed loop, compiled; its arguments, with
    ``model`` already the physics model and ``gains`` float64 numpy `Gains`.

    Returns:
      ``(acc, traces)``: the `bioimp.metrics.MetricsAcc` sums and, with ``opts.trace_every``,
      `TRACE_FIELDS` arrays (B, T // trace_every, n), else None.
    """
    # writable C-ordered float64 copies: one signature, so the loop compiles once
    f64 = lambda a: np.require(a, np.float64, ["C", "W"])
    n_sim, n = gains.batch_shape[0], gains.n_joints
    scalars = f64(
        np.stack([gains.pi, gains.delta, gains.a, gains.b, gains.gamma, gains.mu], 1)
    )
    joints = f64(
        np.stack(
            [
                gains.alpha,
                gains.beta,
                gains.k_min,
                gains.k_max,
                gains.k_init,
                gains.u_init,
            ],
            1,
        )
    )
    x_r, x_r_dot = (f64(a if a.ndim == 3 else a[:, None]) for a in (x_r, x_r_dot))
    x_r, x_r_dot = x_r[: opts.n_steps], x_r_dot[: opts.n_steps]
    if plant is None:
        fields = tuple(np.zeros((0, 1)) for _ in PLANT_FIELDS)
        friction = np.zeros((0, n))
    else:
        fields = tuple(f64(getattr(plant, f)).reshape(n_sim, -1) for f in PLANT_FIELDS)
        friction = f64(np.broadcast_to(plant.friction, (n_sim, n)))
    # a plant's bias comes from a data of the nominal model, else from the run's own data
    bias = COMP_OWN_BIAS if plant is None else COMP_AUX_BIAS
    comp = {"bias": bias, "gravity": COMP_AUX_GRAVITY, "none": COMP_NONE}[
        opts.compensation
    ]
    if force is None:
        force, mix, site, body = np.zeros((0, 1, 6)), np.ones((1, 1)), 0, 0
    else:
        body = int(model.site_bodyid[site])
        mix = np.ones((1, force.shape[1])) if mix is None else np.atleast_2d(mix)
        force, mix = f64(force), f64(mix)
    every = opts.trace_every or 0
    acc_scalars = np.zeros((n_sim, 7))
    acc_joints = np.zeros((n_sim, 2, n))
    acc_flags = np.zeros((n_sim, 2), np.bool_)
    traces = np.zeros((8, n_sim, opts.n_steps // every if every else 0, n))
    data_offsets, model_offsets = layout(model)
    args = (
        function_addresses(),
        model._address,
        data_offsets,
        model_offsets,
        fields,
        friction,
        comp,
        model.ntendon > 0,
        LAW_CODES[opts.law],
        scalars,
        joints,
        x_r,
        x_r_dot,
        f64(limits),
        f64(q_range),
        float(opts.max_qvel),
        force,
        mix,
        int(site),
        body,
        every,
        acc_scalars,
        acc_joints,
        acc_flags,
        traces,
    )
    threads = numba.config.NUMBA_NUM_THREADS  # the machine's CPUs, or NUMBA_NUM_THREADS
    threads = min(threads if nthread <= 0 else min(nthread, threads), n_sim)
    if threads == 1:
        _loop(0, n_sim, *args)
    else:
        bounds = np.linspace(0, n_sim, min(n_sim, threads * SHARES_PER_THREAD) + 1)
        shares = [
            (int(a), int(b))
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
            if int(b) > int(a)
        ]
        with concurrent.futures.ThreadPoolExecutor(threads) as pool:
            for done in [pool.submit(_loop, a, b, *args) for a, b in shares]:
                done.result()  # a share's error, raised here
    acc = metrics.MetricsAcc(
        sq_error=acc_scalars[:, 0],
        max_abs_error=acc_scalars[:, 1],
        sq_tau=acc_scalars[:, 2],
        sq_feedback=acc_scalars[:, 3],
        sq_feedforward=acc_scalars[:, 4],
        saturated=acc_scalars[:, 5],
        stiffness_sum=acc_joints[:, 0],
        stiffness_last=acc_joints[:, 1],
        diverged=acc_flags[:, 0],
        out_of_range=acc_flags[:, 1],
        steps=acc_scalars[:, 6],
    )
    out = None if not every else dict(zip(TRACE_FIELDS, traces, strict=True))
    return acc, out
