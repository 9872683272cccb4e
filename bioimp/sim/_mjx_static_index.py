"""Static indexing in MJX as slices, not gathers: the same values, fewer kernels under `jax.grad`.

MJX walks the kinematic tree with index arrays known when the model is built (numpy), but three
of its helpers turn them into gather or scatter operations, whose transposes under reverse mode
are scatter-adds: kernels XLA:GPU cannot fuse with their neighbours (round1's H100 gradient profile,
BENCHMARKS.md: 34 scatters, a third of the reverse step's time). For a serial arm every one of
these indexings is a slice or the identity:

- ``scan._take`` (every take of `scan.body_tree` and `scan.flat`) gathers unless the indices are
  one contiguous run starting above 0 (its own test reads ``idx > 0``), so the chain's
  ``[0]``-takes, one per tree level, are gathers. Here any static index array that splits into
  a few contiguous ascending runs is taken as slices (concatenated); others keep the gather.
- ``math.axis_angle_to_quat`` builds ``[cos, sin * axis]`` with ``jnp.insert`` (a scatter and a
  gather per joint); here it is a concatenation.
- `scan.body_tree`'s upward sums use ``jax.ops.segment_sum`` (a scatter-add) also where the
  static segment ids are ``0..n-1`` over ``n`` rows, i.e. the identity (every body of a chain has
  one child); here that case returns its input.

Each replacement returns the same elements as MJX's own code, in the same order, with the same
dtype (the identity sum skips only adding zeros, so a -0.0 stays -0.0 where MJX's scatter-add
gives +0.0), and hands every other input to MJX's code. `patched` installs them for the duration
of a trace (`bioimp.sim.mjx_backend.rollout`) and then puts back what it found. While installed
they are module attributes, so another thread tracing MJX at that moment sees them too (and any
caller of ``jax.ops.segment_sum``, which falls through to JAX's for every other input); traces
through `patched` take a lock, so they run one at a time.

Where (``BIOIMP_MJX_INDEXING``): ``auto`` (default) uses the slices where JAX's default backend is
a GPU or TPU and MJX's own gathers on the CPU; ``slices`` and ``gathers`` force one. Measured
(BENCHMARKS.md, fifth session): on an H100 1.17x on the gradient and 1.11x on the forward; on a
2-core CPU 0.71-0.95x over four A/Bs, where a scatter is a short loop, not a kernel launch.
Written against mujoco-mjx 3.17.0 (pinned); `patched` raises if the functions it replaces are
not there.
"""

from __future__ import annotations

import contextlib
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import scan as mjx_scan

from bioimp.errors import BioimpError

INDEXING_ENV = "BIOIMP_MJX_INDEXING"
INDEXING = ("auto", "slices", "gathers")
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


_SLOTS = (
    (mjx_scan, "_take", _take),
    (mjx_math, "axis_angle_to_quat", _axis_angle_to_quat),
    (jax.ops, "segment_sum", _segment_sum),
)
_found: list = []  # what `patched` replaced, put back when the outermost block ends


def wanted() -> bool:
    """Whether `patched` installs the slices: ``BIOIMP_MJX_INDEXING`` and the default backend.

    ``auto`` asks `jax.default_backend`, not the device a computation is later placed on.
    """
    if "BIOIMP_MJX_GATHERS" in os.environ:  # this module's first name for it
        raise BioimpError(
            f"BIOIMP_MJX_GATHERS is no longer read: set {INDEXING_ENV}=gathers (or slices, auto)"
        )
    mode = os.environ.get(INDEXING_ENV, "auto")
    if mode not in INDEXING:
        raise BioimpError(
            f"{INDEXING_ENV}={mode!r}: must be one of {', '.join(INDEXING)}"
        )
    if mode == "auto":
        return jax.default_backend() != "cpu"
    return mode == "slices"


@contextlib.contextmanager
def patched():
    """MJX with the static-index replacements above, for the code run inside the block.

    A no-op where `wanted` says MJX's own gathers (on the CPU by default).
    """
    if not wanted():
        yield
        return
    if _originals["take"] is None or _originals["axis_angle_to_quat"] is None:
        raise BioimpError(
            "mujoco-mjx: scan._take / math.axis_angle_to_quat not found; bioimp is written "
            f"against mujoco-mjx 3.17.0 (set {INDEXING_ENV}=gathers to run MJX's own indexing)"
        )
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
