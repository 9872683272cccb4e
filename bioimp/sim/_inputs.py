"""Checking and normalising what a caller passes to `bioimp.simulate`: the reference, the external
force profiles and their per-configuration weights."""

from __future__ import annotations

import jax
import numpy as np

from bioimp.dmp import DMPParams
from bioimp.errors import BioimpError


def traced(value) -> bool:
    """Whether any leaf of ``value`` (an array, a tuple or list, a dataclass of arrays) is a
    JAX tracer (inside jax.grad, jax.jit or jax.vmap)."""
    return any(
        isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value)
    )


def under_jit(value) -> bool:
    """Whether a traced leaf of ``value`` belongs to the trace of an outer `jax.jit` (under
    any `jax.jvp` or `jax.vmap` within it), rather than to an eager transformation.

    JAX has no public test for this: it walks each tracer's trace and the traces beneath it
    (their private ``_trace`` and ``parent_trace``), looking for the jit's ``DynamicJaxprTrace``
    by name. Where a JAX version lacks those attributes it answers False, which only costs a
    caller the faster path it guards."""
    for leaf in jax.tree_util.tree_leaves(value):
        trace = (
            getattr(leaf, "_trace", None) if isinstance(leaf, jax.core.Tracer) else None
        )
        while trace is not None:
            if type(trace).__name__ == "DynamicJaxprTrace":
                return True
            trace = getattr(trace, "parent_trace", None)
    return False


def explicit_reference(reference, n_joints: int, n_steps: int | None, dt: float):
    """Angles and velocities (n_steps, n) from an explicit reference.

    ``reference`` is a (n,) fixed posture (zero velocity, as in the sawing task, Sec. 4.3), a (T, n)
    array of angles (velocities by central differences), or a pair (angles, velocities).
    """
    if traced(reference):
        raise BioimpError(
            "reference: a posture or trajectory is read as numpy values, so JAX cannot trace "
            "it; trace a DMP reference's goal or tau, or the gains, instead"
        )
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
        try:
            x = np.asarray(reference, float)
        except (TypeError, ValueError):
            raise BioimpError(
                "reference: a posture (n,), joint angles (T, n), a pair (angles, velocities) "
                f"or a fitted DMP (bioimp.dmp.fit); got {type(reference).__name__} "
                f"{reference!r:.60}"
            ) from None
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
