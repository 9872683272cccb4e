"""Small dense linear algebra as plain arithmetic, for the fused loop's per-configuration solves.

Under `jax.vmap` over thousands of configurations, `jax.scipy.linalg.cho_factor`/`cho_solve` of a
7x7 matrix become batched library calls (cuSOLVER's potrf and cuBLAS's trsm on a GPU, each with
its own launches and set-up, and more of them in reverse mode). Written out entry by entry, the
same Cholesky factorisation and the two triangular solves are a few hundred scalar operations per
configuration that XLA fuses, forward and backward, into a handful of elementwise kernels.
Worth it only for small matrices: the operation count grows as n^3, so `UNROLL_MAX_N` bounds it.
"""

from __future__ import annotations

import jax.numpy as jnp

UNROLL_MAX_N = 16  # 16^3 / 3 ~ 1.4k scalar operations; beyond that, the library calls


def solve_spd(a, b):
    """x with ``a @ x = b`` for a symmetric positive definite ``a`` (n, n) and ``b`` (n,): the
    entries of `solve_spd_entries` stacked into one (n,) array."""
    return jnp.stack(solve_spd_entries(a, b))


def solve_spd_entries(a, b) -> list:
    """The entries of x with ``a @ x = b`` (a list of n scalars) for a symmetric positive
    definite ``a`` (n, n) and ``b`` (n,), each indexable by ``[i, j]`` and ``[i]``.

    Cholesky ``a = L L^T`` (lower triangle of ``a`` read), then ``L y = b`` and ``L^T x = y``: the
    algorithm `jax.scipy.linalg.cho_solve` runs, unrolled over the static size n. No pivoting,
    as for any SPD matrix; a non-SPD ``a`` gives NaN (the square root of a negative pivot).
    """
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        pivot = a[j, j] - sum((low[j][k] * low[j][k] for k in range(j)), 0.0)
        low[j][j] = jnp.sqrt(pivot)
        inv_diag[j] = 1.0 / low[j][j]
        for i in range(j + 1, n):
            s = a[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), 0.0)
            low[i][j] = s * inv_diag[j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((low[i][k] * y[k] for k in range(i)), 0.0)) * inv_diag[i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (
            y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), 0.0)
        ) * inv_diag[i]
    return x
