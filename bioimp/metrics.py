"""Scores of a closed-loop run: tracking error and effort, reduced in the scan carry.

The simulator folds every control step into a `MetricsAcc` of running sums, so a rollout costs O(1)
memory per configuration; `finalize` turns the sums into the reported metrics. Like the law, these
functions take an array namespace ``xp`` so the MJX (jax.numpy) and MuJoCo C (numpy) backends
compute the same numbers. This module depends on nothing else in bioimp.

Metrics (per configuration; time means are over control steps):

- ``rmse``: sqrt(mean over joints and time of e^2), rad.
- ``max_abs_error``: max over joints and time of |e|, rad.
- ``effort``: mean over time of ||tau_c||^2, (N m)^2, with tau_c = u + v the controller's torque
  (Eq. 8, without the dynamics compensation).
- ``effort_feedback``, ``effort_feedforward``: the same for v and for u.
- ``stiffness_mean``, ``stiffness_final``: per joint, N m/rad.
- ``saturation``: the fraction of control steps at which some motor's torque was clipped at its
  limit (the controller then no longer acts as Eqs. 8-9 say; a run that saturates most of the time
  is bang-bang control, however small its effort looks). Sweeps use it in their failure rule.
- ``diverged``: a non-finite state, torque, K or u, or |q_dot| above the bound at any step. A
  diverged configuration's other metrics are NaN, so that it is reported, never averaged in.
- ``out_of_range``: some joint left its range [lower, upper] at some step (a flag, not a failure:
  the simulator may run without joint-limit constraints).
"""

from __future__ import annotations

import dataclasses

import jax
from jaxtyping import Array, Bool, Float

SCALAR_METRICS = (
    "rmse",
    "max_abs_error",
    "effort",
    "effort_feedback",
    "effort_feedforward",
    "saturation",
)
JOINT_METRICS = ("stiffness_mean", "stiffness_final")
FLAG_METRICS = ("diverged", "out_of_range")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MetricsAcc:
    """Running sums over control steps (shapes ``batch`` or ``batch + (n_joints,)``)."""

    sq_error: Float[Array, "*batch"]
    max_abs_error: Float[Array, "*batch"]
    sq_tau: Float[Array, "*batch"]
    sq_feedback: Float[Array, "*batch"]
    sq_feedforward: Float[Array, "*batch"]
    saturated: Float[Array, "*batch"]
    stiffness_sum: Float[Array, "*batch n_joints"]
    stiffness_last: Float[Array, "*batch n_joints"]
    diverged: Bool[Array, "*batch"]
    out_of_range: Bool[Array, "*batch"]
    steps: Float[Array, "*batch"]


def init(like, xp) -> MetricsAcc:
    """Zero sums shaped after ``like``, an (..., n_joints) array."""
    zeros = xp.zeros(like.shape[:-1], like.dtype)
    return MetricsAcc(
        sq_error=zeros,
        max_abs_error=zeros,
        sq_tau=zeros,
        sq_feedback=zeros,
        sq_feedforward=zeros,
        saturated=zeros,
        stiffness_sum=xp.zeros_like(like),
        stiffness_last=xp.zeros_like(like),
        diverged=xp.zeros(like.shape[:-1], bool),
        out_of_range=xp.zeros(like.shape[:-1], bool),
        steps=zeros,
    )


def accumulate(
    acc: MetricsAcc,
    *,
    e,
    tau_c,
    v,
    u,
    k,
    q,
    q_dot,
    max_qvel,
    q_range,
    saturated,
    xp,
) -> MetricsAcc:
    """Fold one control step into the sums. Inputs are (..., n_joints); q_range is (n_joints, 2);
    ``saturated`` is (...,), true where some motor's torque was clipped at its limit."""
    # NaN compares false and propagates through a sum, so one reduction per test suffices.
    # A NaN anywhere in the controller's output (the torque, the adapted K and u) counts too,
    # whether or not it has reached the state yet: a NaN run is never "not diverged".
    finite = xp.sum(q, axis=-1) + xp.sum(tau_c, axis=-1) + xp.sum(k + u, axis=-1)
    bad = ~(xp.max(xp.abs(q_dot), axis=-1) <= max_qvel) | ~xp.isfinite(finite)
    outside = xp.any((q < q_range[:, 0]) | (q > q_range[:, 1]), axis=-1)
    return MetricsAcc(
        sq_error=acc.sq_error + xp.mean(e**2, axis=-1),
        max_abs_error=xp.maximum(acc.max_abs_error, xp.max(xp.abs(e), axis=-1)),
        sq_tau=acc.sq_tau + xp.sum(tau_c**2, axis=-1),
        sq_feedback=acc.sq_feedback + xp.sum(v**2, axis=-1),
        sq_feedforward=acc.sq_feedforward + xp.sum(u**2, axis=-1),
        saturated=acc.saturated + saturated,
        stiffness_sum=acc.stiffness_sum + k,
        stiffness_last=k,
        diverged=acc.diverged | bad,
        out_of_range=acc.out_of_range | outside,
        steps=acc.steps + 1,
    )


def finalize(acc: MetricsAcc, xp) -> dict:
    """The metrics of the module docstring, NaN where ``diverged``."""
    n = acc.steps
    out = {
        "rmse": xp.sqrt(acc.sq_error / n),
        "max_abs_error": acc.max_abs_error,
        "effort": acc.sq_tau / n,
        "effort_feedback": acc.sq_feedback / n,
        "effort_feedforward": acc.sq_feedforward / n,
        "saturation": acc.saturated / n,
        "stiffness_mean": acc.stiffness_sum / n[..., None],
        "stiffness_final": acc.stiffness_last,
    }
    nan = xp.asarray(float("nan"), dtype=acc.sq_error.dtype)
    for name, value in out.items():
        mask = (
            acc.diverged if value.ndim == acc.diverged.ndim else acc.diverged[..., None]
        )
        out[name] = xp.where(mask, nan, value)
    out["diverged"] = acc.diverged
    out["out_of_range"] = acc.out_of_range
    return out
