"""Discrete Dynamical Movement Primitives, paper Eqs. 1-6 (stage 1: learning the motion).

For each joint j, with one phase s shared by all joints (Eq. 3)::

    tau * y_dot = k (g - x) - d y - k (g - x0) s + k f(s)      (Eq. 1)
    tau * x_dot = y                                             (Eq. 2)
    tau * s_dot = -alpha_s s,   s(0) = 1                        (Eq. 3)
    f(s) = sum_i gamma_i psi_i(s) s / sum_i psi_i(s)            (Eq. 4)
    psi_i(s) = exp(-h_i (s - c_i)^2)                            (Eq. 5)

x is the joint angle (rad) and y = tau x_dot its scaled velocity; the reference velocity handed to the
controller is x_dot = y / tau (rad/s). d = 2 sqrt(k) by default (critical damping, Sec. 3.1.1). Paper
defaults (Sec. 4.1): tau = 1 s, alpha_s = 1, k = 100.

Choices where the paper is silent, each tested in tests/test_dmp.py:

- Basis centres (Sec. 3.1.1, "evenly distributed along the phase variable s"): by default evenly spaced
  in s over [s(T), 1], where T is the demonstration's duration; ``centres="time"`` spaces them evenly in
  time instead, c_i = s(t_i) with t_i evenly spaced over [0, T] (the movement_primitives convention).
- Widths (Eq. 5): neighbouring basis functions cross at height ``overlap``:
  h_i = -ln(overlap) / (c_{i+1} - c_i)^2, the last width equal to the one before it.
- Target forcing term (Eq. 6, second step): Eq. 1 solved for f,
  f_target = (tau^2 x_ddot - k (g - x) + d tau x_dot + k (g - x0) s) / k, with x_dot and x_ddot from
  second-order central differences (numpy.gradient) where the caller does not supply them.
- Regression (Eq. 6, third step): ``method="lwr"`` (default) is locally weighted regression, each gamma_i
  minimising sum_t psi_i(s_t) (f_target,t - gamma_i s_t)^2 (Ijspeert et al. 2013, Eq. 2.14);
  ``method="lstsq"`` solves the full linear least-squares problem of Eq. 6 on the normalised basis.
- Integration: one step per control period. The phase is advanced exactly,
  s <- s exp(-alpha_s dt / tau) (Eq. 3 is linear). Eqs. 1-2 are advanced by explicit Euler,
  ``scheme="euler"`` (the default: all right-hand sides at the start of the step, which is what a
  2000 Hz controller does), or by ``scheme="semi_implicit"`` (y first, then x with the new y, the
  symplectic form most DMP codes use).
- Goal and temporal scaling: a new goal g or tau is used as Eq. 1 states; the term -k (g - x0) s makes
  the start free of jumps, and with g = x0 the movement is the forcing term alone (no division by
  g - x0 anywhere, so start equal to goal is safe).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from bioimp import _checks
from bioimp.errors import BioimpError

PAPER_TAU = 1.0  # s, Sec. 4.1
PAPER_ALPHA_S = 1.0  # Sec. 4.1
PAPER_K = 100.0  # Sec. 4.1
DEFAULT_N_BASIS = 100
DEFAULT_OVERLAP = 0.5

SCHEMES = ("euler", "semi_implicit")
CENTRES = ("phase", "time")
METHODS = ("lwr", "lstsq")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DMPParams:
    """A fitted DMP for n joints with N basis functions. Every field is an array leaf.

    Attributes:
      weights: (n, N) gamma_i of Eq. 4, per joint.
      centres: (N,) c_i of Eq. 5, in phase units.
      widths: (N,) h_i of Eq. 5.
      x0: (n,) start angles, rad.
      goal: (n,) goal angles g, rad.
      k: (n,) spring constant of Eq. 1.
      d: (n,) damping of Eq. 1.
      alpha_s: () canonical-system constant of Eq. 3.
      tau: () temporal constant of Eqs. 1-3, s.
    """

    weights: Float[Array, "n_joints n_basis"]
    centres: Float[Array, " n_basis"]
    widths: Float[Array, " n_basis"]
    x0: Float[Array, " n_joints"]
    goal: Float[Array, " n_joints"]
    k: Float[Array, " n_joints"]
    d: Float[Array, " n_joints"]
    alpha_s: Float[Array, ""]
    tau: Float[Array, ""]

    @property
    def n_joints(self) -> int:
        return self.weights.shape[-2]

    @property
    def n_basis(self) -> int:
        return self.weights.shape[-1]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DMPState:
    """The integrated state: angle x (rad), scaled velocity y = tau x_dot (rad), phase s."""

    x: Float[Array, " n_joints"]
    y: Float[Array, " n_joints"]
    s: Float[Array, ""]


# ----------------------------------------------------------------------------------------------
# Basis (Eqs. 4-5)


def _basis_centres(n_basis, alpha_s, tau, duration, placement):
    s_end = np.exp(-alpha_s * duration / tau)
    if placement == "phase":
        return np.linspace(1.0, s_end, n_basis)
    return np.exp(-alpha_s * np.linspace(0.0, duration, n_basis) / tau)


def _basis_widths(centres, overlap):
    gaps = np.abs(np.diff(centres))
    widths = -np.log(overlap) / gaps**2
    return np.append(widths, widths[-1])


def _normalised_basis(xp, centres, widths, s):
    """psi_i(s) / sum_j psi_j(s), for s of any shape (...,) -> (..., N)."""
    log_psi = -widths * (s[..., None] - centres) ** 2
    # subtracting the largest exponent keeps the normalisation finite far from every centre
    psi = xp.exp(log_psi - xp.max(log_psi, axis=-1, keepdims=True))
    return psi / xp.sum(psi, axis=-1, keepdims=True)


def forcing(params: DMPParams, s: Float[Array, ""]) -> Float[Array, " n_joints"]:
    """f(s) of Eq. 4 for every joint."""
    basis = _normalised_basis(jnp, params.centres, params.widths, s)
    return params.weights @ basis * s


# ----------------------------------------------------------------------------------------------
# Fitting (Eq. 6)


def _check_demo(demo, dt, name="demo"):
    demo = np.asarray(demo, dtype=float)
    if demo.ndim != 2:
        raise BioimpError(
            f"{name}: must be a 2-D array (T samples, n joints), got shape {demo.shape}"
            + ("; for one joint pass demo[:, None]" if demo.ndim == 1 else "")
        )
    if demo.shape[0] < 3:
        raise BioimpError(
            f"{name}: needs at least 3 samples to differentiate, got {demo.shape[0]}"
        )
    if demo.shape[1] < 1:
        raise BioimpError(f"{name}: has no joint columns")
    if not np.all(np.isfinite(demo)):
        rows = np.flatnonzero(~np.all(np.isfinite(demo), axis=1))
        raise BioimpError(f"{name}: contains NaN or inf (first at sample {rows[0]})")
    dt_arr = np.asarray(dt, dtype=float)
    if dt_arr.ndim == 1:  # sample times
        if dt_arr.shape[0] != demo.shape[0]:
            raise BioimpError(
                f"dt: {dt_arr.shape[0]} sample times given for a demo of {demo.shape[0]} samples"
            )
        steps = np.diff(dt_arr)
        if np.any(steps <= 0) or not np.allclose(steps, steps[0], rtol=1e-6, atol=0):
            raise BioimpError("dt: sample times must be increasing and evenly spaced")
        dt_arr = steps[0]
    elif dt_arr.ndim != 0:
        raise BioimpError(
            f"dt: must be a scalar period in s or a 1-D array of times, got {dt_arr.shape}"
        )
    dt = float(dt_arr)
    if not np.isfinite(dt) or dt <= 0:
        raise BioimpError(f"dt: must be a positive sample period in s, got {dt}")
    return demo, dt


def _check_derivative(value, demo, name):
    if value is None:
        return None
    value = np.asarray(value, dtype=float)
    if value.shape != demo.shape:
        raise BioimpError(
            f"{name}: shape {value.shape} does not match demo shape {demo.shape}"
        )
    if not np.all(np.isfinite(value)):
        raise BioimpError(f"{name}: contains NaN or inf")
    return value


def _positive(name, value):
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise BioimpError(f"{name}: must be positive and finite, got {value!r}")
    return arr


def _per_joint(name, value, n_joints):
    """A scalar or one value per joint, as (n_joints,) floats."""
    if value.shape not in ((), (1,), (n_joints,)):
        raise BioimpError(
            f"{name}: a scalar or one value per joint ({n_joints}), got shape {value.shape}"
        )
    return np.broadcast_to(value, (n_joints,)).astype(float)


def fit(
    demo,
    dt,
    *,
    n_basis: int = DEFAULT_N_BASIS,
    k=PAPER_K,
    d=None,
    alpha_s: float = PAPER_ALPHA_S,
    tau: float = PAPER_TAU,
    centres: Literal["phase", "time"] = "phase",
    overlap: float = DEFAULT_OVERLAP,
    method: Literal["lwr", "lstsq"] = "lwr",
    regularization: float = 0.0,
    velocities=None,
    accelerations=None,
) -> DMPParams:
    """Fit a DMP to one demonstration by the three steps of Sec. 3.1.2 (Eq. 6).

    Args:
      demo: (T, n) joint angles in rad, sampled every ``dt``.
      dt: sample period in s, or the (T,) evenly spaced sample times.
      n_basis: N, the number of Gaussian basis functions per joint.
      k: spring constant of Eq. 1, a scalar or one per joint.
      d: damping of Eq. 1; default 2 sqrt(k).
      alpha_s: canonical-system constant of Eq. 3.
      tau: temporal constant of Eqs. 1-3, s.
      centres: ``"phase"`` (evenly in s, the paper's rule) or ``"time"`` (evenly in time).
      overlap: height in (0, 1) at which neighbouring basis functions cross.
      method: ``"lwr"`` (locally weighted regression) or ``"lstsq"`` (plain least squares).
      regularization: ridge term added to the least-squares normal equations (``"lstsq"`` only).
      velocities: optional (T, n) demo velocities, rad/s; numerical differentiation otherwise.
      accelerations: optional (T, n) demo accelerations, rad/s^2.

    Returns:
      The fitted `DMPParams`, as arrays of JAX's default float type.

    Raises:
      BioimpError: a demo that is not 2-D, has fewer than 3 samples or non-finite values, a dt that
        does not match it, or an option outside its allowed values.
    """
    demo, dt = _check_demo(demo, dt)
    velocities = _check_derivative(velocities, demo, "velocities")
    accelerations = _check_derivative(accelerations, demo, "accelerations")
    _checks.choice(centres, CENTRES, "centres", quoted=True)
    _checks.choice(method, METHODS, "method", quoted=True)
    if int(n_basis) != n_basis or n_basis < 2:
        raise BioimpError(f"n_basis: must be an integer >= 2, got {n_basis!r}")
    if not 0.0 < overlap < 1.0:
        raise BioimpError(f"overlap: must lie in (0, 1), got {overlap!r}")
    if not (np.isfinite(regularization) and regularization >= 0):
        raise BioimpError(
            f"regularization: must be a finite number >= 0, got {regularization!r}"
        )
    n_samples, n_joints = demo.shape
    k = _per_joint("k", _positive("k", k), n_joints)
    d = 2.0 * np.sqrt(k) if d is None else _per_joint("d", _positive("d", d), n_joints)
    alpha_s, tau = float(_positive("alpha_s", alpha_s)), float(_positive("tau", tau))

    # First step: the phase along the demonstration (Eq. 3, solved exactly).
    times = dt * np.arange(n_samples)
    s = np.exp(-alpha_s * times / tau)

    # Second step: the target forcing term from Eq. 1.
    xd = np.gradient(demo, dt, axis=0) if velocities is None else velocities
    xdd = np.gradient(xd, dt, axis=0) if accelerations is None else accelerations
    x0, goal = demo[0], demo[-1]
    f_target = (
        tau**2 * xdd - k * (goal - demo) + d * tau * xd + k * (goal - x0) * s[:, None]
    ) / k

    # Third step: regression of f_target on the basis.
    c = _basis_centres(int(n_basis), alpha_s, tau, times[-1], centres)
    h = _basis_widths(c, overlap)
    if method == "lwr":
        # each gamma_i is its own weighted fit, with psi_i as the sample weights (Ijspeert et al.)
        psi = np.exp(-h * (s[:, None] - c) ** 2)
        numer = (psi * s[:, None]).T @ f_target  # (N, n)
        denom = (psi * s[:, None] ** 2).sum(axis=0)[:, None]
        weights = (numer / np.maximum(denom, 1e-300)).T
    else:
        design = _normalised_basis(np, c, h, s) * s[:, None]  # (T, N), normalised psi
        gram = design.T @ design + regularization * np.eye(design.shape[1])
        weights = np.linalg.lstsq(gram, design.T @ f_target, rcond=None)[0].T

    # cast on the host and copied, so no XLA program runs (`adaptation.make`)
    dtype = np.dtype(jnp.result_type(float))
    as_jax = lambda a: jax.device_put(np.asarray(a, dtype))
    return DMPParams(
        weights=as_jax(weights),
        centres=as_jax(c),
        widths=as_jax(h),
        x0=as_jax(x0),
        goal=as_jax(goal),
        k=as_jax(k),
        d=as_jax(d),
        alpha_s=as_jax(alpha_s),
        tau=as_jax(tau),
    )


# ----------------------------------------------------------------------------------------------
# Integration (Eqs. 1-3)


def initial_state(params: DMPParams, x0=None) -> DMPState:
    """Rest at ``x0`` (default: the demonstration's start) with phase 1."""
    x = params.x0 if x0 is None else jnp.asarray(x0, params.x0.dtype)
    return DMPState(x=x, y=jnp.zeros_like(x), s=jnp.ones((), x.dtype))


def step(
    params: DMPParams,
    state: DMPState,
    dt,
    *,
    scheme: Literal["euler", "semi_implicit"] = "euler",
) -> DMPState:
    """Advance the DMP by one control period ``dt`` (s). Pure and jittable.

    The start ``params.x0``, goal ``params.goal`` and ``params.tau`` are read from ``params``, so a
    goal change or a temporal scaling is `dataclasses.replace` on the params (see `rollout`).
    """
    x_new, y_new = _transform(
        params,
        state.x,
        state.y,
        params.k * (params.goal - params.x0) * state.s,
        params.k * forcing(params, state.s),
        dt,
        scheme,
    )
    return DMPState(x=x_new, y=y_new, s=state.s * _decay(params, dt))


def _decay(params: DMPParams, dt):
    """The phase's factor over one step, exp(-alpha_s dt / tau): Eq. 3 solved exactly."""
    return jnp.exp(-params.alpha_s * dt / params.tau)


def _transform(params: DMPParams, x, y, start_term, forcing_term, dt, scheme):
    """Eqs. 1-2 advanced by one step from (x, y), given k (g - x0) s and k f(s) at the
    step's phase: ``(x_new, y_new)``."""
    tau = params.tau
    spring = params.k * (params.goal - x)
    y_dot = (spring - params.d * y - start_term + forcing_term) / tau
    y_new = y + dt * y_dot
    y_for_x = y if scheme == "euler" else y_new
    return x + dt * y_for_x / tau, y_new


def velocity(params: DMPParams, state: DMPState) -> Float[Array, " n_joints"]:
    """The reference joint velocity x_dot = y / tau (Eq. 2), rad/s."""
    return state.y / params.tau


def with_task(params: DMPParams, *, x0=None, goal=None, tau=None) -> DMPParams:
    """The same movement with another start, goal and/or temporal constant (None keeps the
    fit's). x0 and goal are a scalar or (n,); tau a scalar > 0. Concrete values are checked
    (finite, tau > 0); traced ones (under jax.vmap or jax.grad) only by shape."""
    changes = {}
    dtype = params.x0.dtype
    for name, value, shape in (
        ("x0", x0, params.x0.shape),
        ("goal", goal, params.goal.shape),
    ):
        if value is None:
            continue
        v = jnp.asarray(value, dtype)  # a list of tracers becomes one traced array
        if v.shape not in ((), shape):
            raise BioimpError(f"{name}: expected a scalar or {shape}, got {v.shape}")
        if not isinstance(v, jax.core.Tracer) and not np.all(np.isfinite(v)):
            raise BioimpError(f"{name}: must be finite")
        changes[name] = jnp.broadcast_to(v, shape)
    if tau is not None:
        t = jnp.asarray(tau, dtype)
        if t.shape != ():
            raise BioimpError(f"tau: expected a scalar, got shape {t.shape}")
        if not isinstance(t, jax.core.Tracer) and not (np.isfinite(t) and t > 0):
            raise BioimpError(f"tau: must be a finite number > 0 s, got {tau!r}")
        changes["tau"] = t
    return dataclasses.replace(params, **changes)


def rollout(
    params: DMPParams,
    n_steps: int,
    dt,
    x0=None,
    goal=None,
    tau=None,
    *,
    scheme: Literal["euler", "semi_implicit"] = "euler",
):
    """Integrate the DMP from rest for ``n_steps`` control periods. Pure, jittable and vmappable.

    Args:
      params: a fitted DMP.
      n_steps: number of samples returned (static under jit).
      dt: control period, s.
      x0, goal, tau: optional new start (n,), goal (n,) and temporal constant; these may be traced,
        so ``jax.vmap`` over a batch of goals or taus works.
      scheme: ``"euler"`` or ``"semi_implicit"`` (see the module docstring).

    Returns:
      ``(x, x_dot)``: reference angles (rad) and velocities (rad/s), each (n_steps, n), sample i at
      time i * dt; sample 0 is the start at rest.
    """
    _checks.choice(scheme, SCHEMES, "scheme", quoted=True)
    if not (_checks.is_integer(n_steps) and n_steps >= 1):
        raise BioimpError(f"n_steps: must be a positive integer, got {n_steps!r}")
    if not isinstance(dt, jax.core.Tracer) and not (np.isfinite(dt) and dt > 0):
        raise BioimpError(f"dt: must be a positive sample period in s, got {dt!r}")
    params = with_task(params, x0=x0, goal=goal, tau=tau)
    return _passes(params, int(n_steps), dt, scheme, _unroll())


def _passes(params: DMPParams, n_steps: int, dt, scheme, unroll: int):
    """`rollout`'s integration of ``params`` from rest, each sequential pass ``unroll`` steps
    an iteration."""
    state = initial_state(params)
    # The same arithmetic as `step` a step at a time, in three passes: the phase (a product
    # in sequence, as `step` forms it), Eq. 4 at every phase at once, then Eqs. 1-2 in
    # sequence. Each sequential pass is elementwise, so on a GPU XLA fuses `GPU_UNROLL` steps
    # of it into one kernel (`_unroll`): a few hundred small kernels rather than several a step.
    decay = _decay(params, dt)
    _, s = jax.lax.scan(
        lambda s, _: (s * decay, s), state.s, None, length=n_steps, unroll=unroll
    )
    basis = _normalised_basis(jnp, params.centres, params.widths, s)
    # elementwise products and a sum, not a matrix product: a GPU's float32 matrix units
    # round to fewer bits
    forcing_terms = params.k * (
        jnp.sum(basis[:, None, :] * params.weights, -1) * s[:, None]
    )
    start_terms = params.k * (params.goal - params.x0) * s[:, None]

    def body(carry, terms):
        x, y = carry
        return _transform(params, x, y, *terms, dt, scheme), (x, y / params.tau)

    _, (x, xd) = jax.lax.scan(
        body, (state.x, state.y), (start_terms, forcing_terms), unroll=unroll
    )
    return x, xd


# `rollout_f64`'s program, one per (n_steps, scheme, unroll)
_rollout_jit = jax.jit(_passes, static_argnums=(1, 3, 4))


def rollout_f64(
    params: DMPParams,
    n_steps: int,
    dt,
    *,
    scheme: Literal["euler", "semi_implicit"] = "euler",
) -> tuple[np.ndarray, np.ndarray]:
    """`rollout` from rest in float64 on the host's CPU, as numpy arrays: the parameters'
    values read as float64, the passes one step an iteration.

    Where a reference is rolled out once for many simulations (a fit's loss, the C backend's
    runs), this spares the GPU's compile of `rollout` (seconds: there its passes are unrolled
    `GPU_UNROLL` steps an iteration), and it is the float64 arithmetic the C backend runs in.
    Where JAX has no CPU device (``JAX_PLATFORMS`` without ``cpu``) it runs on the default one.

    Returns:
      ``(x, x_dot)``, each (n_steps, n) float64, as `rollout`'s under ``jax.enable_x64``.
    """
    _checks.choice(scheme, SCHEMES, "scheme", quoted=True)
    if not (_checks.is_integer(n_steps) and n_steps >= 1):
        raise BioimpError(f"n_steps: must be a positive integer, got {n_steps!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise BioimpError(f"dt: must be a positive sample period in s, got {dt!r}")
    try:
        device, unroll = jax.devices("cpu")[0], 1
    except RuntimeError:  # no CPU backend in this process
        device, unroll = None, _unroll()
    with jax.enable_x64(True):
        p = DMPParams(
            **{
                f.name: np.asarray(getattr(params, f.name), np.float64)
                for f in dataclasses.fields(DMPParams)
            }
        )
        x, xd = _rollout_jit(
            jax.device_put(p, device), int(n_steps), float(dt), scheme, unroll
        )
        return np.asarray(x), np.asarray(xd)


# steps of a sequential pass of `rollout` fused into one kernel on a GPU
GPU_UNROLL = 16


def _unroll() -> int:
    """Steps of `rollout`'s sequential passes in one loop iteration: on a GPU an iteration is
    a kernel launch, so `GPU_UNROLL`; XLA:CPU runs an iteration in about a microsecond and
    compiles an unrolled body several times slower, so 1."""
    return GPU_UNROLL if jax.default_backend() == "gpu" else 1
