"""What both physics backends share: options, the reference, and one controller evaluation.

The controller of a step (paper Eqs. 7-11 and the law of `bioimp.adaptation`) is written once,
against an array namespace, and called by the MJX scan body and by the MuJoCo C loop alike.
"""

from __future__ import annotations

import copy
import dataclasses

import mujoco
import numpy as np

from bioimp import adaptation, metrics
from bioimp.dmp import DMPParams
from bioimp.errors import BioimpError

COMPENSATIONS = ("bias", "gravity", "none")
JOINT_LIMITS = ("off", "on")
STATIC_INDEXING = ("auto", "slices", "gathers")
DAMPING_SOLVES = ("unrolled", "mjx")
# Steps per `jax.checkpoint`ed block of the MJX scan under reverse mode: each step alone stores
# the loop state every step and recomputes each step without stacking its residuals (the fastest
# gradient measured, within the memory goal; BENCHMARKS.md).
DEFAULT_CHECKPOINT_EVERY = 1
DEFAULT_MAX_QVEL = 50.0  # rad/s; far beyond Baxter's 1.5-4 rad/s joint speed limits


@dataclasses.dataclass(frozen=True)
class SimOptions:
    """Static settings of a closed-loop run (hashable: one compilation per distinct value).

    Attributes:
      n_steps: control steps (= physics steps; the model's timestep is the control period).
      compensation: dynamics compensation added to tau_c: ``"bias"`` (MuJoCo's qfrc_bias, gravity +
        Coriolis/centrifugal at the current state; the default, as the paper assumes the arm
        dynamics known, Sec. 3.2), ``"gravity"`` (gravity only) or ``"none"``.
      law: ``"biomimetic"`` or ``"original"`` (`bioimp.adaptation`).
      trace_every: record the compliant profile (Eq. 15) every this many steps; None for no traces.
      max_qvel: |q_dot| bound, rad/s, beyond which a run counts as diverged.
      dmp_scheme: integration scheme of a DMP reference (`bioimp.dmp.step`).
      joint_limits: ``"off"`` (default) simulates without the model's joint-limit constraints and
        flags any run whose joints leave their range (metric ``out_of_range``); ``"on"`` keeps them,
        so MJX runs MuJoCo's iterative constraint solver, whose while-loop `jax.grad` cannot
        differentiate. The paper's movements stay inside the limits, where both agree exactly.
      checkpoint_every: MJX only, without traces: run the scan in `jax.checkpoint`ed blocks of this
        many steps (a tuple nests blocks, outer to inner), so `jax.grad` stores the loop state once
        per block instead of every step's residuals; None stores all. A block of 1 stores the
        state every step and recomputes each step alone, without stacking its residuals (see
        `bioimp.sim.mjx_backend._checkpointed_scan`). Forward values unchanged.
      unroll: MJX only: steps per iteration of the compiled loop (`jax.lax.scan`'s ``unroll``).
      static_indexing: MJX only: how MJX's static tree indexing is traced (`_mjx_static_index`):
        ``"slices"``, ``"gathers"`` (MJX's own) or ``"auto"`` (slices unless JAX's default backend
        is the CPU). The same values either way.
      damping_solve: MJX only: Euler's implicit-damping solve ``"unrolled"`` here for small arms
        (`bioimp.sim._linalg`) or MJX's own (``"mjx"``). The same values to rounding.
    """

    n_steps: int
    compensation: str = "bias"
    law: str = "biomimetic"
    trace_every: int | None = None
    max_qvel: float = DEFAULT_MAX_QVEL
    dmp_scheme: str = "euler"
    joint_limits: str = "off"
    checkpoint_every: int | tuple[int, ...] | None = DEFAULT_CHECKPOINT_EVERY
    unroll: int = 1
    static_indexing: str = "auto"
    damping_solve: str = "unrolled"

    def __post_init__(self):
        if int(self.unroll) != self.unroll or self.unroll < 1:
            raise BioimpError(
                f"unroll: must be a positive integer, got {self.unroll!r}"
            )
        if int(self.n_steps) != self.n_steps or self.n_steps < 1:
            raise BioimpError(
                f"n_steps: must be a positive integer, got {self.n_steps!r}"
            )
        if self.compensation not in COMPENSATIONS:
            raise BioimpError(
                f"compensation: {self.compensation!r} is not one of {', '.join(COMPENSATIONS)}"
            )
        if self.law not in adaptation.LAWS:
            raise BioimpError(
                f"law: {self.law!r} is not one of {', '.join(adaptation.LAWS)}"
            )
        if self.trace_every is not None:
            every = self.trace_every
            if int(every) != every or every < 1 or self.n_steps % every:
                raise BioimpError(
                    f"trace_every: must be a positive divisor of n_steps={self.n_steps}, "
                    f"got {every!r}"
                )
        if self.joint_limits not in JOINT_LIMITS:
            raise BioimpError(
                f"joint_limits: {self.joint_limits!r} is not one of {', '.join(JOINT_LIMITS)}"
            )
        every = self.checkpoint_every
        sizes = (every,) if isinstance(every, int) else (every or ())
        if not isinstance(sizes, tuple) or any(
            not isinstance(k, int) or k < 1 for k in sizes
        ):
            raise BioimpError(
                "checkpoint_every: must be None, a positive integer or a tuple of them "
                f"(outer to inner), got {every!r}"
            )
        if self.static_indexing not in STATIC_INDEXING:
            raise BioimpError(
                f"static_indexing: {self.static_indexing!r} is not one of "
                f"{', '.join(STATIC_INDEXING)}"
            )
        if self.damping_solve not in DAMPING_SOLVES:
            raise BioimpError(
                f"damping_solve: {self.damping_solve!r} is not one of "
                f"{', '.join(DAMPING_SOLVES)}"
            )
        if not self.max_qvel > 0:
            raise BioimpError(f"max_qvel: must be positive, got {self.max_qvel!r}")


TRACE_FIELDS = ("q", "q_dot", "x_r", "x_r_dot", "k", "u", "tau_c", "tau")


def physics_model(model, joint_limits: str):
    """The model the physics runs.

    With ``"off"`` a copy without joint-limit constraints. When nothing is left for MuJoCo's
    constraint pipeline to do (no limits, contacts disabled, no equality constraints, no
    friction loss) it is switched off too (``mjDSBL_CONSTRAINT``): the dynamics are the same and
    the C step is about a tenth cheaper.
    """
    limited = model.jnt_limited.any() and joint_limits == "on"
    no_contact = bool(model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT)
    idle = (
        not limited
        and no_contact
        and model.neq == 0
        and not np.any(model.dof_frictionloss)
        and model.ntendon == 0
    )
    if not idle and (joint_limits == "on" or not model.jnt_limited.any()):
        return model
    free = copy.deepcopy(model)
    if joint_limits == "off":
        free.jnt_limited[:] = 0
    if idle:
        free.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return free


def joint_range(model) -> np.ndarray:
    """(n, 2) joint range in rad, +-inf for unlimited joints."""
    rng = np.array(model.jnt_range, dtype=float)
    rng[~np.asarray(model.jnt_limited, bool)] = (-np.inf, np.inf)
    return rng


def explicit_reference(reference, n_joints: int, n_steps: int | None, dt: float):
    """Angles and velocities (n_steps, n) from an explicit reference.

    ``reference`` is a (n,) fixed posture (zero velocity, as in the sawing task, Sec. 4.3), a (T, n)
    array of angles (velocities by central differences), or a pair (angles, velocities).
    """
    if isinstance(reference, tuple):
        if len(reference) != 2:
            raise BioimpError("reference: a tuple must be (angles, velocities)")
        x = np.asarray(reference[0], float)
        xd = np.asarray(reference[1], float)
        if xd.shape != x.shape:
            raise BioimpError(
                f"reference: velocities shape {xd.shape} does not match angles {x.shape}"
            )
    else:
        x = np.asarray(reference, float)
        xd = None
    if x.ndim == 1:
        x = x[None, :]
        xd = np.zeros_like(x) if xd is None else xd.reshape(x.shape)
        if n_steps is None:
            raise BioimpError("n_steps: required with a fixed-posture reference")
        x, xd = np.repeat(x, n_steps, axis=0), np.repeat(xd, n_steps, axis=0)
    if x.ndim != 2:
        raise BioimpError(
            f"reference: must be (n,) or (T, n) joint angles, got shape {x.shape}"
        )
    if x.shape[1] != n_joints:
        raise BioimpError(
            f"reference: has {x.shape[1]} joints but the model has {n_joints}"
        )
    if not (np.all(np.isfinite(x)) and (xd is None or np.all(np.isfinite(xd)))):
        raise BioimpError("reference: contains NaN or inf")
    if xd is None:
        if len(x) < 2:
            raise BioimpError("reference: needs at least 2 samples to differentiate")
        xd = np.gradient(x, dt, axis=0)
    n_steps = len(x) if n_steps is None else n_steps
    if n_steps > len(x):
        raise BioimpError(
            f"n_steps: {n_steps} is longer than the reference ({len(x)} samples)"
        )
    return x[:n_steps], xd[:n_steps]


def check_dmp_reference(params: DMPParams, n_joints: int) -> None:
    if params.n_joints != n_joints:
        raise BioimpError(
            f"reference: the DMP has {params.n_joints} joints but the model has {n_joints}"
        )


def external_force(force, n_steps: int):
    """(n_steps, K, 6) world-frame wrench profiles [force N, torque N m] at the end effector, or None.

    ``force`` is one profile, (T, 3) forces or (T, 6) wrenches, or a stack of K of them, (K, T, 3|6):
    each configuration then feels the mix sum_k w_k F_k(t) with its own weights (``force_weights``),
    so a sweep over force amplitudes or payload masses never stores one profile per configuration.
    """
    if force is None:
        return None
    f = np.asarray(force, float)
    if f.ndim == 2:
        f = f[None]
    if f.ndim != 3 or f.shape[2] not in (3, 6):
        raise BioimpError(
            "force: must be (T, 3) forces or (T, 6) wrenches in the world frame, or a stack "
            f"(K, T, 3|6) of such profiles, got {np.shape(force)}"
        )
    if f.shape[1] < n_steps:
        raise BioimpError(f"force: has {f.shape[1]} samples but n_steps is {n_steps}")
    if not np.all(np.isfinite(f)):
        raise BioimpError("force: contains NaN or inf")
    if f.shape[2] == 3:
        f = np.concatenate([f, np.zeros_like(f)], axis=2)
    return np.ascontiguousarray(f[:, :n_steps].transpose(1, 0, 2))


def check_force_weights(weights, n_profiles: int | None, batch_shape):
    """None (every profile at weight 1) or weights of shape (K,) or batch_shape + (K,)."""
    if weights is None:
        return None
    if n_profiles is None:
        raise BioimpError("force_weights: given without a force")
    w = np.asarray(weights, float)
    if w.shape not in ((n_profiles,), tuple(batch_shape) + (n_profiles,)):
        allowed = " or ".join(
            str(s)
            for s in dict.fromkeys([(n_profiles,), tuple(batch_shape) + (n_profiles,)])
        )
        raise BioimpError(
            f"force_weights: expected {allowed} for {n_profiles} force profile(s), "
            f"got {w.shape}"
        )
    if not np.all(np.isfinite(w)):
        raise BioimpError("force_weights: contains NaN or inf")
    return w


def wrench_at_site(wrench, site_pos, body_com, xp):
    """xfrc_applied row for a wrench acting at ``site_pos``: MuJoCo applies it at the body's COM.

    The force f at point p is the force f with the torque (p - com) x f at the COM (Eq. 7's J^T F).
    """
    torque = wrench[..., 3:] + xp.cross(site_pos - body_com, wrench[..., :3])
    f = xp.broadcast_to(wrench[..., :3], torque.shape)
    return xp.concatenate([f, torque], axis=-1)


def fold_metrics(acc, *, e, tau_c, v, adapt, q, q_dot, tau, limits, opts, q_range, xp):
    """Fold a step into the metric sums; q and q_dot are the state after the physics step, tau
    the (clipped) motor torque of the step and limits the motors' (n, 2) range."""
    at_limit = (tau <= limits[:, 0]) | (tau >= limits[:, 1])
    return metrics.accumulate(
        acc,
        e=e,
        tau_c=tau_c,
        v=v,
        u=adapt.u,
        k=adapt.k,
        q=q,
        q_dot=q_dot,
        max_qvel=opts.max_qvel,
        q_range=q_range,
        saturated=xp.any(at_limit, axis=-1).astype(acc.saturated.dtype),
        xp=xp,
    )


def trace_record(*, q, q_dot, x_r, x_r_dot, adapt, tau_c, tau, xp) -> dict:
    """One step's values of `TRACE_FIELDS` (q, q_dot: the state the controller saw)."""
    values = dict(
        q=q,
        q_dot=q_dot,
        x_r=xp.broadcast_to(x_r, q.shape),
        x_r_dot=xp.broadcast_to(x_r_dot, q.shape),
        k=adapt.k,
        u=adapt.u,
        tau_c=tau_c,
        tau=tau,
    )
    return {name: values[name] for name in TRACE_FIELDS}


def control(
    gains, adapt_state, q, q_dot, x_r, x_r_dot, compensation_torque, limits, law, xp
):
    """One controller evaluation: errors, the law, the total torque.

    Returns:
      ``(adapt_state, tau_c, v, e, tau)``: the adapted state, the controller torque u + v (Eq. 8),
      its feedback part v (Eq. 9), the angle error e (Eq. 10) and the torque sent to the motors,
      compensation + tau_c clipped to the actuator limits (N m).
    """
    e = x_r - q
    e_dot = x_r_dot - q_dot
    adapt_state, tau_c, v = adaptation.update(
        gains, adapt_state, e, e_dot, law=law, xp=xp
    )
    tau = xp.clip(compensation_torque + tau_c, limits[:, 0], limits[:, 1])
    return adapt_state, tau_c, v, e, tau
