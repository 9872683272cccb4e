"""Small dense linear algebra as plain arithmetic, for the fused loop's per-configuration solves.

Under `jax.vmap` over thousands of configurations, `jax.scipy.linalg.cho_factor`/`cho_solve` of a
7x7 matrix become batched library calls (cuSOLVER's potrf and cuBLAS's trsm on a GPU, each with
its own launches and set-up, and more of them in reverse mode). Written out entry by entry, the
same Cholesky factorisation and the two triangular solves are a few hundred scalar operations per
configuration that XLA fuses, forward and backward, into a handful of elementwise kernels.
Worth it only for small matrices: the operation count grows as n^3, so `UNROLL_MAX_N` bounds it.
"""

from __future__ import annotations

import jax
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

    The derivative is the solve's own (`_solve_lower`'s rule): ``dx = a^-1 (db - da x)``, with
    ``da`` symmetric from the lower triangle's tangent, by the two triangular solves again with
    the same factor, rather than the tangent of every step of the factorisation.
    """
    n = a.shape[-1]
    low = [[a[i, j] for j in range(i + 1)] for i in range(n)]
    return list(_solve_lower(low, [b[i] for i in range(n)]))


def _cholesky(low):
    """The factor L of the lower triangle ``low`` (rows of scalars) and 1 / diag(L)."""
    n = len(low)
    factor = [[None] * (i + 1) for i in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        pivot = low[j][j] - sum((factor[j][k] * factor[j][k] for k in range(j)), 0.0)
        factor[j][j] = jnp.sqrt(pivot)
        inv_diag[j] = 1.0 / factor[j][j]
        for i in range(j + 1, n):
            s = low[i][j] - sum((factor[i][k] * factor[j][k] for k in range(j)), 0.0)
            factor[i][j] = s * inv_diag[j]
    return factor, inv_diag


def _substitute(factor, inv_diag, b) -> list:
    """x with ``L L^T x = b``: ``L y = b``, then ``L^T x = y``."""
    n = len(b)
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((factor[i][k] * y[k] for k in range(i)), 0.0)) * inv_diag[i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (
            y[i] - sum((factor[k][i] * x[k] for k in range(i + 1, n)), 0.0)
        ) * inv_diag[i]
    return x


@jax.custom_jvp
def _solve_lower(low, b):
    """x with ``A x = b``, A the symmetric matrix of the lower triangle ``low``."""
    return _substitute(*_cholesky(low), b)


@_solve_lower.defjvp
def _solve_lower_jvp(primals, tangents):
    (low, b), (t_low, t_b) = primals, tangents
    factor, inv_diag = _cholesky(low)
    x = _substitute(factor, inv_diag, b)
    n = len(b)
    t_a = lambda i, j: t_low[i][j] if j <= i else t_low[j][i]
    rhs = [t_b[i] - sum((t_a(i, j) * x[j] for j in range(n)), 0.0) for i in range(n)]
    return x, _substitute(factor, inv_diag, rhs)
