"""Small dense algebra on lane arrays for :mod:`microfit.maps`: no LAPACK call.

Each matrix is a nested list of lane scalars (arrays of the batch shape), so every
operation is elementwise over texels. :class:`Normal` is the arrow-structured normal
matrix of one texel -- the roughness variables couple to every channel, each colour
parameter only to its own -- solved through the Schur complement of its colour blocks and
an unrolled Cholesky factor (:func:`solve_arrow`, :func:`inverse_parts`).

References
----------
G. H. Golub, C. F. Van Loan, *Matrix Computations*, 4th ed., 2013 (Cholesky, Schur
complement).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

__all__ = ["cholesky", "cho_solve", "inverse", "Normal", "solve_arrow", "inverse_diag",
           "inverse_parts"]


def cholesky(a):
    """Unrolled Cholesky factor of a small SPD matrix given as nested lists of lane scalars."""
    n = len(a)
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = a[i][j] - sum((low[i][k] * low[j][k] for k in range(j)), 0.0)
            if i == j:
                low[i][i] = jnp.sqrt(jnp.maximum(s, jnp.finfo(s.dtype).tiny))
            else:
                low[i][j] = s / low[j][j]
    return low


def cho_solve(low, b):
    """Solve ``L L^T x = b`` (unrolled forward and back substitution)."""
    n = len(b)
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((low[i][k] * y[k] for k in range(i)), 0.0)) / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), 0.0)) / low[i][i]
    return x


def inverse(a):
    """Inverse of a small SPD matrix (nested lists) through its unrolled Cholesky factor."""
    n = len(a)
    low = cholesky(a)
    one, zero = jnp.ones_like(a[0][0]), jnp.zeros_like(a[0][0])
    cols = [cho_solve(low, [one if i == j else zero for i in range(n)]) for j in range(n)]
    return [[cols[j][i] for j in range(n)] for i in range(n)]


class Normal(NamedTuple):
    """Arrow-structured normal equations of one lane: ``[[A, B], [B^T, D]]``, gradient ``g``.

    ``A`` (s x s) couples the shared variables; ``B[c]`` (s x k) and ``D[c]`` (k x k) are the
    blocks of channel ``c``; ``gs`` (s) and ``gc[c]`` (k) the halves of ``J^T r``.
    """

    A: list
    B: list
    D: list
    gs: list
    gc: list


def solve_arrow(nrm, lam):
    """Damped step ``-(N + lam diag N)^{-1} g`` by the Schur complement of the colour blocks."""
    s = len(nrm.A)
    damp = 1.0 + lam

    def damped(m):
        return [[m[i][j] * (damp if i == j else 1.0) for j in range(len(m))]
                for i in range(len(m))]

    a = damped(nrm.A)
    schur = [row[:] for row in a]
    rhs = list(nrm.gs)
    d_inv, dg = [], []
    for b, d, gc in zip(nrm.B, nrm.D, nrm.gc):
        di = inverse(damped(d))
        k = len(d)
        dib = [[sum(di[i][m] * b[j][m] for m in range(k)) for j in range(s)] for i in range(k)]
        dig = [sum(di[i][m] * gc[m] for m in range(k)) for i in range(k)]
        for i in range(s):
            rhs[i] = rhs[i] - sum(b[i][m] * dig[m] for m in range(k))
            for j in range(s):
                schur[i][j] = schur[i][j] - sum(b[i][m] * dib[m][j] for m in range(k))
        d_inv.append(di)
        dg.append((dib, dig))
    step_s = cho_solve(cholesky(schur), rhs)
    step_c = [[dig[i] - sum(dib[i][j] * step_s[j] for j in range(s)) for i in range(len(dig))]
              for dib, dig in dg]
    neg = lambda v: [-x for x in v]  # noqa: E731
    return neg(step_s), [neg(v) for v in step_c]


def inverse_diag(nrm):
    """Diagonal of ``N^{-1}`` (shared part, per-channel colour parts) via the Schur complement."""
    diag_s, diag_c, _ = inverse_parts(nrm)
    return diag_s, diag_c


def inverse_parts(nrm):
    """:func:`inverse_diag` and the whole shared block of ``N^{-1}`` (nested lists)."""
    s = len(nrm.A)
    schur = [row[:] for row in nrm.A]
    parts = []
    for b, d in zip(nrm.B, nrm.D):
        di = inverse(d)
        k = len(d)
        dib = [[sum(di[i][m] * b[j][m] for m in range(k)) for j in range(s)] for i in range(k)]
        for i in range(s):
            for j in range(s):
                schur[i][j] = schur[i][j] - sum(b[i][m] * dib[m][j] for m in range(k))
        parts.append((di, dib))
    s_inv = inverse(schur)
    diag_s = [s_inv[i][i] for i in range(s)]
    diag_c = []
    for di, dib in parts:
        k = len(di)
        # (D^-1 + D^-1 B^T S^-1 B D^-1)_ii
        diag_c.append([di[i][i] + sum(dib[i][p] * s_inv[p][q] * dib[i][q]
                                      for p in range(s) for q in range(s)) for i in range(k)])
    return diag_s, diag_c, s_inv
