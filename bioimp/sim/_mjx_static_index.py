"""A workaround for MJX's static tree indexing: slices, not gathers, under `jax.grad`.

The MJX behaviour it works around (mujoco-mjx 3.17.0): ``scan._take`` takes a static index array
as a slice only when it is one contiguous run starting above 0 (its test reads ``idx > 0``), so
each level of a serial chain, whose run starts at 0, becomes a gather; ``math.axis_angle_to_quat``
builds ``[cos, sin * axis]`` with ``jnp.insert``; and `scan.body_tree` sums children with a
scatter-add ``jax.ops.segment_sum`` even where the static ids are the identity. Under reverse
mode each gather's transpose is a scatter, a kernel XLA:GPU does not fuse. Here, for the code
traced inside `patched` only: static indices of a few ascending runs are taken as slices,
the quaternion is a concatenation, and the identity sum returns its input. Every other input goes
to MJX's own code; the values, order and dtypes are the same (a -0.0 stays -0.0 where MJX's
scatter-add gives +0.0). Measured gains are in BENCHMARKS.md.

Containment: only attributes of MJX's modules are replaced (`scan._take`, `math.axis_angle_to_quat`
and the ``jax`` name inside `scan`, which sees our ``segment_sum``), for the duration of a trace,
under a lock, and put back after. On any mujoco-mjx other than `CHECKED_MJX_VERSION`, or where a
replaced function is missing, MJX's own code runs and one warning says so. ``static_indexing``
(`bioimp.sim.SimOptions`): ``auto`` uses the slices unless JAX's default backend is the CPU (where
a scatter is a cheap loop and MJX's gathers measure faster), ``slices`` / ``gathers`` force one.
Remove this module when MJX's ``_take`` takes runs starting at 0 as slices.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import threading
import types
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import scan as mjx_scan

from bioimp import _checks

INDEXING = ("auto", "slices", "gathers")
# The replacements are checked (tests) against this release's private functions; on any other,
# MJX's own code runs. Remove this module once `scan._take` takes runs starting at 0 as slices.
CHECKED_MJX_VERSION = "3.17.0"
# more contiguous runs than this keep the gather (a choice, not measured: a chain needs 1 or 2)
MAX_RUNS = 4

_originals = {
    "take": getattr(mjx_scan, "_take", None),
    "axis_angle_to_quat": getattr(mjx_math, "axis_angle_to_quat", None),
    "segment_sum": jax.ops.segment_sum,
}
_lock = threading.RLock()
_depth = 0


def runs(idx: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` of the maximal runs of consecutive ascending values of a 1-D array."""
    breaks = np.nonzero(np.diff(idx) != 1)[0] + 1
    bounds = np.concatenate([[0], breaks, [idx.size]])
    return [
        (int(idx[a]), int(idx[b - 1]) + 1)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]


def take_rows(x: jax.Array, idx: np.ndarray) -> jax.Array | None:
    """``x.take(idx, axis=0)`` as slices of ``x``, or None where that would not be cheaper.

    ``idx`` is a static integer array of any shape; the result has shape
    ``idx.shape + x.shape[1:]``. Negative or out-of-range indices (which MJX's take wraps) and
    more than `MAX_RUNS` runs return None.
    """
    flat = np.asarray(idx).ravel()
    if flat.size == 0 or flat.min() < 0 or flat.max() >= x.shape[0]:
        return None
    spans = runs(flat)
    if len(spans) > MAX_RUNS:
        return None
    parts = [x[a:b] for a, b in spans]
    out = parts[0] if len(parts) == 1 else jnp.concatenate(parts)
    return out.reshape(np.shape(idx) + x.shape[1:])


def _take(obj, idx: np.ndarray):
    """`mujoco.mjx._src.scan._take` with static indices taken as slices where they allow.

    Numpy leaves and non-integer indices go to MJX's take (which keeps numpy numpy).
    """
    if (
        isinstance(obj, np.ndarray)
        or not isinstance(idx, np.ndarray)
        or not np.issubdtype(idx.dtype, np.integer)
    ):
        return _originals["take"](obj, idx)

    def take(x):
        if isinstance(x, np.ndarray) or not x.shape[0]:
            return _originals["take"](x, idx)
        out = take_rows(x, idx)
        return _originals["take"](x, idx) if out is None else out

    return jax.tree_util.tree_map(take, obj)


def _axis_angle_to_quat(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """`mujoco.mjx._src.math.axis_angle_to_quat` by concatenation (MJX: ``jnp.insert``)."""
    if jnp.ndim(axis) != 1 or jnp.ndim(angle) != 0:
        return _originals["axis_angle_to_quat"](axis, angle)
    s, c = jnp.sin(angle * 0.5), jnp.cos(angle * 0.5)
    return jnp.concatenate([jnp.reshape(c, (1,)), axis * s])


def _segment_sum(data, segment_ids, num_segments=None, *args, **kwargs):
    """`jax.ops.segment_sum`, returning ``data`` where the static ids are ``0..n-1`` over n rows."""
    if (
        not args
        and not kwargs
        and isinstance(segment_ids, np.ndarray)
        and segment_ids.ndim == 1
        and isinstance(data, jax.Array | np.ndarray)
        and np.ndim(data) >= 1
        and num_segments == segment_ids.size == np.shape(data)[0]
        and np.array_equal(segment_ids, np.arange(num_segments))
    ):
        data = jnp.asarray(data)
        return jax.lax.convert_element_type(
            data, data.dtype
        )  # strongly typed, like a sum
    return _originals["segment_sum"](data, segment_ids, num_segments, *args, **kwargs)


class _Forward(types.ModuleType):
    """A stand-in for a module inside MJX's `scan` module only: every attribute is the real
    module's but those given, so ``jax.ops.segment_sum`` is ours for MJX's tree sums and JAX's
    everywhere else."""

    def __init__(self, target: types.ModuleType, **overrides):
        super().__init__(target.__name__)
        self._target = target
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(self._target, name)


_SCAN_JAX = _Forward(jax, ops=_Forward(jax.ops, segment_sum=_segment_sum))
_SLOTS = (
    (mjx_scan, "_take", _take),
    (mjx_math, "axis_angle_to_quat", _axis_angle_to_quat),
    (mjx_scan, "jax", _SCAN_JAX),
)
_found: list = []  # what `patched` replaced, put back when the outermost block ends
_warned: list = []


def _fallback_reason() -> str | None:
    """Why MJX's own code must run: another mujoco-mjx, or a function this module replaces gone."""
    try:
        version = importlib.metadata.version("mujoco-mjx")
    except importlib.metadata.PackageNotFoundError:
        version = None
    if version != CHECKED_MJX_VERSION:
        return f"mujoco-mjx {version} is installed, the replacements are checked against {CHECKED_MJX_VERSION}"
    missing = [
        f"{module.__name__}.{name}"
        for module, name, _ in _SLOTS
        if not hasattr(module, name)
    ]
    if (
        missing
        or _originals["take"] is None
        or _originals["axis_angle_to_quat"] is None
    ):
        return f"{', '.join(missing) or 'a replaced function'} not found in mujoco-mjx"
    return None


def wanted(mode: str = "auto") -> bool:
    """Whether `patched` installs the slices for ``mode`` (``"auto"``, ``"slices"``, ``"gathers"``).

    ``auto`` asks `jax.default_backend`, not the device a computation is later placed on. Where
    `_fallback_reason` finds one, MJX's own code runs, with one warning per process.
    """
    _checks.choice(mode, INDEXING, "static_indexing")
    if mode == "gathers" or (mode == "auto" and jax.default_backend() == "cpu"):
        return False
    reason = _fallback_reason()
    if reason is not None:
        if not _warned:
            _warned.append(reason)
            warnings.warn(
                f"bioimp: MJX's static indexing stays MJX's own gathers ({reason}); results "
                "are the same, gradients on a GPU slower",
                RuntimeWarning,
                stacklevel=3,
            )
        return False
    return True


@contextlib.contextmanager
def patched(mode: str = "auto"):
    """MJX with the static-index replacements above, for the code run inside the block.

    A no-op where `wanted` says MJX's own gathers (on the CPU by default).
    """
    if not wanted(mode):
        yield
        return
    global _depth
    with _lock:
        if _depth == 0:
            _found[:] = [getattr(module, name) for module, name, _ in _SLOTS]
            for module, name, ours in _SLOTS:
                setattr(module, name, ours)
        _depth += 1
        try:
            yield
        finally:
            _depth -= 1
            if _depth == 0:
                for (module, name, _), theirs in zip(_SLOTS, _found, strict=True):
                    setattr(module, name, theirs)
