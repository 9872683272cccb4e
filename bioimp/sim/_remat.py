"""Reverse-mode memory policy of the MJX loop: a `jax.lax.scan` in `jax.checkpoint`ed blocks.

How many steps a block holds trades the memory `jax.grad` keeps per configuration-step against
recomputation (`bioimp.sim.SimOptions.checkpoint_every`; the default and its measurements are in
BENCHMARKS.md). The forward values never change.
"""

from __future__ import annotations

import jax


def checkpointed_scan(body, carry, xs, n_steps: int, every, unroll: int = 1):
    """``carry`` after ``n_steps`` of ``body(carry, x)`` over the rows of ``xs``.

    ``every`` is None (a plain scan: reverse mode stores every step's residuals), a block size,
    or block sizes outer to inner, e.g. ``(100, 10)``. Each block runs under `jax.checkpoint`:
    reverse mode stores the carry at block boundaries and recomputes a block while
    differentiating it. A block of 1 puts each step under its own checkpoint: the carry of every
    step is stored and each step is recomputed alone, so no block stacks per-step residuals.
    ``prevent_cse`` is off: every checkpoint sits inside a `jax.lax.scan`, which already keeps
    XLA from merging the recomputation with the forward pass. The values are unchanged.
    """
    sizes = () if not every else ((every,) if isinstance(every, int) else tuple(every))
    sizes = tuple(k for k in sizes if k < n_steps)

    def run(c, xs_, n, levels):
        size, inner = (levels[0], levels[1:]) if levels else (None, ())
        # a scan over single steps, each its own block at size 1
        if size is None or size == 1:
            step = lambda c_, x: (body(c_, x), None)
            if size == 1:
                step = jax.checkpoint(step, prevent_cse=False)
            return jax.lax.scan(step, c, xs_ or None, length=n, unroll=unroll)[0]
        n_blocks, rest = divmod(n, size)
        head = jax.tree_util.tree_map(
            lambda a: a[: n_blocks * size].reshape((n_blocks, size) + a.shape[1:]), xs_
        )
        block = jax.checkpoint(
            lambda c_, xb: (run(c_, xb, size, inner), None), prevent_cse=False
        )
        c, _ = jax.lax.scan(block, c, head or None, length=n_blocks)
        if rest:
            tail = jax.tree_util.tree_map(lambda a: a[n_blocks * size :], xs_)
            c = run(c, tail, rest, inner)
        return c

    return run(carry, xs, n_steps, sizes)
