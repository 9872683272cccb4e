"""The biomimetic adaptation law of impedance and feedforward torque (paper Sec. 3.3).

Per control step, in this order, for every joint (element-wise)::

    e = x_r - q,  e_dot = x_r_dot - q_dot                      (Eqs. 10-11)
    eps = pi (e + delta e_dot)                                  (Eq. 18)
    gamma = a / (1 + b |eps|)                                   (Eq. 25)
    K <- clip(K + beta |eps| - gamma, K_min, K_max)             (Eq. 22, clipped as Sec. 3.3.2 says)
    u <- u + alpha eps - u / exp(|eps|)                         (Eq. 26)
    D = 2 sqrt(K)                                               (Eq. 14)
    tau_c = u + K e + D e_dot                                   (Eqs. 8-9)

``law="original"`` is the law the paper starts from (Eqs. 22-23, [28]): a constant gamma in Eq. 22
and u <- u + alpha eps - (1 - mu) u with a constant relaxation mu in (0, 1).

Choices where the paper is ambiguous:

- The torque of a step uses the K and u just updated from that step's error (the order above), so
  the controller reacts within the same control period.
- Eq. 26's relaxation 1 / exp(|eps|) is element-wise, per joint, like Eq. 21's |eps|.
- alpha, beta, K_min and K_max are per-joint vectors (Sec. 3.3.2, modification i); pi, delta, a, b
  (and gamma, mu of the original law) are shared scalars, as in the paper's gain tables (Sec. 4).
- Initial stiffness is K_min and initial feedforward zero unless given. A run that starts on its
  reference (e = 0, as the simulator's do) relaxes u by exp(-|eps|) = 1 in its first step (Eq. 26),
  so u_init has no effect there; k_init does (tests: the gradient along every field).

The law is written once against an array namespace ``xp`` (``jax.numpy`` by default, ``numpy`` for
the MuJoCo C backend), so both physics backends drive the same equations.

Units: e in rad, e_dot in rad/s, K in N m/rad, D in N m s/rad, u and tau_c in N m.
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

LAWS = ("biomimetic", "original")
SCALAR_FIELDS = ("pi", "delta", "a", "b", "gamma", "mu")
JOINT_FIELDS = ("alpha", "beta", "k_min", "k_max", "k_init", "u_init")
DEFAULT_MU = (
    0.9  # relaxation of the original law, Eq. 23; not used by the paper's experiments
)

# The published gain sets, paper Sec. 4 (per-joint order S0 S1 E0 E1 W0 W1 W2).
PAPER_GAINS = {
    # Sec. 4.1, simulated water pouring
    "pouring": dict(
        pi=1.2,
        delta=0.008,
        beta=[0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.5],
        alpha=[5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 8.0],
        a=0.05,
        b=10.0,
        k_min=2.0,
        k_max=200.0,
    ),
    # Sec. 4.2, handover
    "handover": dict(
        pi=1.3,
        delta=0.008,
        beta=[4.0, 2.5, 1.0, 3.5, 0.3, 0.3, 0.3],
        alpha=5.0,
        a=0.8,
        b=10.0,
        k_min=15.0,
        k_max=200.0,
    ),
    # Sec. 4.3, collaborative sawing
    "sawing": dict(
        pi=1.3,
        delta=0.01,
        beta=[5.0, 2.0, 0.4, 0.75, 0.4, 0.6, 0.75],
        alpha=5.0,
        a=0.6,
        b=12.0,
        k_min=5.0,
        k_max=200.0,
    ),
}


@dataclasses.dataclass(frozen=True)
class Bound:
    """The values a gain field may take: ``lo`` and ``hi`` with open or closed ends."""

    lo: float = -np.inf
    hi: float = np.inf
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, value) -> np.ndarray:
        """Element-wise: does ``value`` lie in the bound (and is it finite)?"""
        v = np.asarray(value, float)
        ok = np.isfinite(v)
        ok &= (v > self.lo) if self.lo_open else (v >= self.lo)
        ok &= (v < self.hi) if self.hi_open else (v <= self.hi)
        return ok

    def describe(self) -> str:
        """The rule as the end of "must ...": "be > 0", "lie in (0, 1)", "be finite"."""
        if self.lo == -np.inf and self.hi == np.inf:
            return "be finite"
        if self.hi == np.inf:
            return f"be {'>' if self.lo_open else '>='} {self.lo:g}"
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"lie in {left}{self.lo:g}, {self.hi:g}{right}"


# Each field's own range (Sec. 3.3.2: positive coefficients, mu in (0, 1), stiffness >= 0);
# the cross-field rules K_min <= K_max and K_min <= k_init <= K_max are checked by `find_invalid`.
BOUNDS = {
    "pi": Bound(0.0, lo_open=True),
    "delta": Bound(0.0),
    "a": Bound(0.0),
    "b": Bound(0.0),
    "gamma": Bound(0.0),
    "mu": Bound(0.0, 1.0, lo_open=True, hi_open=True),
    "alpha": Bound(0.0),
    "beta": Bound(0.0),
    "k_min": Bound(0.0),
    "k_max": Bound(0.0),
    "k_init": Bound(0.0),
    "u_init": Bound(),
}
UNITS = {
    "pi": "",
    "delta": "s",
    "a": "N m/rad",
    "b": "",
    "gamma": "N m/rad",
    "mu": "",
    "alpha": "N m/rad",
    "beta": "N m/rad",
    "k_min": "N m/rad",
    "k_max": "N m/rad",
    "k_init": "N m/rad",
    "u_init": "N m",
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gains:
    """Gains of the adaptation law; every field is an array leaf with an optional batch prefix.

    Scalar fields have shape ``batch``; per-joint fields ``batch + (n_joints,)``. Build with `make`,
    which broadcasts and validates.
    """

    pi: Float[Array, "*batch"]
    delta: Float[Array, "*batch"]
    a: Float[Array, "*batch"]
    b: Float[Array, "*batch"]
    gamma: Float[Array, "*batch"]
    mu: Float[Array, "*batch"]
    alpha: Float[Array, "*batch n_joints"]
    beta: Float[Array, "*batch n_joints"]
    k_min: Float[Array, "*batch n_joints"]
    k_max: Float[Array, "*batch n_joints"]
    k_init: Float[Array, "*batch n_joints"]
    u_init: Float[Array, "*batch n_joints"]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.pi))

    @property
    def n_joints(self) -> int:
        return int(np.shape(self.alpha)[-1])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AdaptState:
    """The adapted quantities: stiffness K (N m/rad) and feedforward torque u (N m), per joint."""

    k: Float[Array, "*batch n_joints"]
    u: Float[Array, "*batch n_joints"]


def make(
    n_joints: int,
    *,
    pi,
    delta,
    alpha,
    beta,
    a,
    b,
    k_min,
    k_max,
    k_init=None,
    u_init=0.0,
    gamma=None,
    mu=DEFAULT_MU,
    batch_shape: tuple[int, ...] | None = None,
    dtype=None,
    xp=jnp,
) -> Gains:
    """Validate and broadcast gains into a `Gains` pytree.

    Each argument is a scalar, a per-joint vector (per-joint fields only), or either with a leading
    batch shape. Scalar fields: pi, delta, a, b, gamma, mu. Per-joint: alpha, beta, k_min, k_max,
    k_init (default k_min), u_init (default 0). gamma (the original law's constant, Eq. 22) defaults
    to a, the value Eq. 25 takes at eps = 0. ``xp=numpy`` gives numpy leaves (float64 by default).

    Raises:
      BioimpError: a field of the wrong shape, non-finite, or outside its range (pi, delta, a, b,
        alpha, beta >= 0 with pi > 0; 0 <= K_min <= K_max; K_min <= k_init <= K_max; mu in (0, 1)).
    """
    values = dict(
        pi=pi, delta=delta, a=a, b=b, gamma=a if gamma is None else gamma, mu=mu
    )
    values.update(alpha=alpha, beta=beta, k_min=k_min, k_max=k_max, u_init=u_init)
    values["k_init"] = k_min if k_init is None else k_init
    arrays = {}
    batch_shapes = [] if batch_shape is None else [tuple(batch_shape)]
    for name, value in values.items():
        arr = as_numbers(value, f"gains.{name}")
        if not np.all(np.isfinite(arr)):
            raise BioimpError(f"gains.{name}: must be finite, got {value!r}")
        if name in JOINT_FIELDS:
            if arr.ndim and arr.shape[-1] not in (1, n_joints):
                raise BioimpError(
                    f"gains.{name}: expected a scalar or {n_joints} values (one per joint), "
                    f"got shape {arr.shape}"
                )
            batch_shapes.append(arr.shape[:-1])
        else:
            batch_shapes.append(arr.shape)
        arrays[name] = arr
    try:
        batch = np.broadcast_shapes(*batch_shapes)
    except ValueError as err:
        shapes = {k: v.shape for k, v in arrays.items()}
        raise BioimpError(f"gains: batch shapes do not broadcast: {shapes}") from err
    for name, arr in arrays.items():
        if name in JOINT_FIELDS:
            arr = arr if arr.ndim else arr[None]
            arrays[name] = np.broadcast_to(arr, batch + (n_joints,))
        else:
            arrays[name] = np.broadcast_to(arr, batch)
    problem = find_invalid(arrays)
    if problem is not None:
        name, index, rule = problem
        raise BioimpError(f"gains.{name}: must {rule}, got {arrays[name][index]:g}")
    if (
        xp is np
    ):  # numpy leaves, float64 by default: for the C backend, exact whatever JAX's x64
        dtype = np.float64 if dtype is None else dtype
        return Gains(**{k: np.array(v, dtype) for k, v in arrays.items()})
    # cast on the host and copied: jnp.asarray(v, dtype) of a float64 array casts on the device,
    # a small XLA program per shape, which a GPU compiles anew in each process
    dtype = np.dtype(jnp.result_type(float) if dtype is None else dtype)
    return Gains(**{k: jax.device_put(np.asarray(v, dtype)) for k, v in arrays.items()})


def as_numbers(value, where: str) -> np.ndarray:
    """``value`` as a float array; strings, booleans and other non-numbers are refused by name."""

    def bad(v) -> bool:
        if isinstance(v, list | tuple):
            return any(bad(x) for x in v)
        return isinstance(v, str | bytes | bool | np.bool_ | dict | None.__class__)

    if bad(value):
        raise BioimpError(
            f"{where}: must be a number or a list of numbers, got {value!r}"
        )
    if isinstance(value, jax.core.Tracer):
        raise BioimpError(
            f"{where}: traced by JAX (jax.grad, jax.jit, jax.vmap); `make` checks concrete "
            "values, so build the gains outside and set the traced field with "
            f"dataclasses.replace(gains, {where.rsplit('.', 1)[-1]}=...)"
        )
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise BioimpError(
            f"{where}: must be a number or a list of numbers, got {value!r}"
        ) from None


def check_values(gains: Gains) -> None:
    """Raise naming the field if concrete ``gains`` break a rule of `find_invalid`: gains
    built by hand or edited with `dataclasses.replace` (a NaN, k_min > k_max) get the check
    `make` gives. Traced gains (under `jax.grad`, `jax.jit`) are left to the caller, who
    built them from checked values."""
    values = {}
    for name in SCALAR_FIELDS + JOINT_FIELDS:
        value = getattr(gains, name)
        if isinstance(value, jax.core.Tracer):
            return
        values[name] = np.asarray(value)
    problem = find_invalid(values)
    if problem is not None:
        name, index, rule = problem
        config = tuple(int(i) for i in (index[:-1] if name in JOINT_FIELDS else index))
        where = f" (configuration {config[0] if len(config) == 1 else config})"
        raise BioimpError(
            f"gains.{name}: must {rule}, got {values[name][index]:g}"
            + (where if values[name].ndim > (name in JOINT_FIELDS) else "")
        )


def find_invalid(fields: dict):
    """The first rule broken by broadcast gain ``fields`` (name -> array, batch first), or None.

    Returns ``(field, index, rule)``: the field, the index of an offending element (into the
    field's array) and the rule as the end of a "must ..." sentence. Checks `BOUNDS`, then K_min <= K_max, then
    K_min <= k_init <= K_max.
    """
    for name, bound in BOUNDS.items():
        if name in fields:
            bad = ~bound.holds(fields[name])
            if bad.any():
                return name, tuple(np.argwhere(bad)[0]), bound.describe()
    k_min, k_max = fields.get("k_min"), fields.get("k_max")
    if k_min is not None and k_max is not None:
        bad = np.asarray(k_min > k_max)
        if bad.any():
            return (
                "k_min",
                tuple(np.argwhere(bad)[0]),
                "be <= gains.k_max for every joint",
            )
        k_init = fields.get("k_init")
        if k_init is not None:
            bad = np.asarray((k_init < k_min) | (k_init > k_max))
            if bad.any():
                return "k_init", tuple(np.argwhere(bad)[0]), "lie in [k_min, k_max]"
    return None


def paper(name: str, n_joints: int = 7, **overrides) -> Gains:
    """A published gain set (``"pouring"``, ``"handover"``, ``"sawing"``; Sec. 4) with overrides."""
    if name not in PAPER_GAINS:
        raise BioimpError(
            f"gains: unknown paper gain set {name!r}; one of {sorted(PAPER_GAINS)}"
        )
    return make(n_joints, **{**PAPER_GAINS[name], **overrides})


def initial_state(gains: Gains) -> AdaptState:
    """K = k_init (default K_min), u = u_init (default 0)."""
    return AdaptState(k=gains.k_init, u=gains.u_init)


def update(
    gains: Gains,
    state: AdaptState,
    e,
    e_dot,
    *,
    law: Literal["biomimetic", "original"] = "biomimetic",
    xp=jnp,
):
    """One control step of the law: the new (K, u) and the control torque.

    Args:
      gains: the law's gains (no batch prefix beyond that of ``e``).
      state: K and u before the step.
      e: (..., n) angle error x_r - q, rad (Eq. 10).
      e_dot: (..., n) velocity error, rad/s (Eq. 11).
      law: ``"biomimetic"`` (Eqs. 22, 25, 26; the paper's) or ``"original"`` (Eqs. 22-23).
      xp: the array namespace, ``jax.numpy`` or ``numpy``.

    Returns:
      ``(new_state, tau_c, v)``: the adapted state, the control torque u + v (Eq. 8) and the
      feedback part v = K e + D e_dot (Eq. 9), both in N m.
    """
    # a shared gain against the joints' last axis; a 0-d one (a Pallas program's scalar)
    # broadcasts as it is
    scalar = lambda x: x[..., None] if jnp.ndim(x) else x
    eps = scalar(gains.pi) * (e + scalar(gains.delta) * e_dot)  # Eq. 18
    abs_eps = xp.abs(eps)
    if law == "biomimetic":
        gamma = scalar(gains.a) / (1.0 + scalar(gains.b) * abs_eps)  # Eq. 25
        relax = xp.exp(-abs_eps)  # Eq. 26
    elif law == "original":
        gamma = scalar(gains.gamma)  # Eq. 22
        relax = 1.0 - scalar(gains.mu)  # Eq. 23
    else:
        raise _checks.not_one_of(law, LAWS, "law", quoted=True)
    k = xp.clip(
        state.k + gains.beta * abs_eps - gamma, gains.k_min, gains.k_max
    )  # Eq. 22
    u = state.u + gains.alpha * eps - relax * state.u  # Eqs. 23 / 26
    v = k * e + 2.0 * xp.sqrt(k) * e_dot  # Eqs. 9, 14
    return AdaptState(k=k, u=u), u + v, v
