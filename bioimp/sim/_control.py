"""The controller's part of a step, shared by both physics backends (paper Eqs. 7-11, Fig. 2).

Per step each backend computes the dynamics compensation its own way, then calls `command` (the
law of `bioimp.adaptation`, the motor torque, the external wrench's row), steps its physics, and
calls `account` (the metric sums of `bioimp.metrics` and, where traced, the compliant profile of
Eq. 15). Written once against an array namespace ``xp``: ``jax.numpy`` in the MJX scan body,
``numpy`` in the MuJoCo C loop.
"""

from __future__ import annotations

from typing import NamedTuple

from bioimp import adaptation, metrics

TRACE_FIELDS = ("q", "q_dot", "x_r", "x_r_dot", "k", "u", "tau_c", "tau")


def wrench_at_site(wrench, site_pos, body_com, xp):
    """xfrc_applied row for a wrench acting at ``site_pos``: MuJoCo applies it at the body's COM.

    The force f at point p is the force f with the torque (p - com) x f at the COM (Eq. 7's J^T F).
    """
    torque = wrench[..., 3:] + xp.cross(site_pos - body_com, wrench[..., :3])
    f = xp.broadcast_to(wrench[..., :3], torque.shape)
    return xp.concatenate([f, torque], axis=-1)


class Command(NamedTuple):
    """What the controller decided in a step (N m; e in rad)."""

    adapt: adaptation.AdaptState  # K and u after the law's update
    tau_c: object  # the controller's torque u + v (Eq. 8)
    v: object  # its feedback part K e + D e_dot (Eq. 9)
    e: object  # the angle error x_r - q (Eq. 10)
    tau: object  # compensation + tau_c clipped to the motors' limits: what the motors get


def command(
    gains, adapt_state, q, q_dot, x_r, x_r_dot, compensation_torque, limits, law, xp
) -> Command:
    """The controller's decision at the measured state (q, q_dot): the errors, the law's new K
    and u, and the motor torque (``limits``: the motors' (n, 2) torque range)."""
    e = x_r - q
    e_dot = x_r_dot - q_dot
    adapt_state, tau_c, v = adaptation.update(
        gains, adapt_state, e, e_dot, law=law, xp=xp
    )
    tau = xp.clip(compensation_torque + tau_c, limits[:, 0], limits[:, 1])
    return Command(adapt_state, tau_c, v, e, tau)


def account(
    acc,
    cmd: Command,
    *,
    q,
    q_dot,
    x_r,
    x_r_dot,
    q_next,
    q_dot_next,
    limits,
    opts,
    q_range,
    xp,
    record: bool = True,
):
    """After the physics step: ``(acc, trace)``, the metric sums with this step folded in
    (divergence judged on the new state q_next, q_dot_next) and, with ``record``, the step's
    values of `TRACE_FIELDS` (the state the controller saw), else None."""
    at_limit = (cmd.tau <= limits[:, 0]) | (cmd.tau >= limits[:, 1])
    acc = metrics.accumulate(
        acc,
        e=cmd.e,
        tau_c=cmd.tau_c,
        v=cmd.v,
        u=cmd.adapt.u,
        k=cmd.adapt.k,
        q=q_next,
        q_dot=q_dot_next,
        max_qvel=opts.max_qvel,
        q_range=q_range,
        saturated=xp.any(at_limit, axis=-1).astype(acc.saturated.dtype),
        xp=xp,
    )
    if not record:
        return acc, None
    values = dict(
        q=q,
        q_dot=q_dot,
        x_r=xp.broadcast_to(x_r, q.shape),
        x_r_dot=xp.broadcast_to(x_r_dot, q.shape),
        k=cmd.adapt.k,
        u=cmd.adapt.u,
        tau_c=cmd.tau_c,
        tau=cmd.tau,
    )
    return acc, {name: values[name] for name in TRACE_FIELDS}
