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

__all__ = ["cholesky", "cho_solve", "inverse", "Normal", "solve_arrow", "solve_damped",
           "diagonal", "quadratic", "inverse_diag", "inverse_parts", "Newton", "newton"]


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


def diagonal(nrm):
    """The diagonal of ``N``: the shared part (s) and each channel's colour part (k)."""
    return ([nrm.A[i][i] for i in range(len(nrm.A))],
            [[d[i][i] for i in range(len(d))] for d in nrm.D])


def quadratic(nrm, step_s, step_c):
    """``h^T N h + 2 h^T g`` for the step ``h = (step_s, step_c)``: minus the reduction of
    ``r^T r`` the linear model predicts for it."""
    s = len(nrm.A)
    out = sum((step_s[i] * (nrm.A[i][j] * step_s[j]) for i in range(s) for j in range(s)), 0.0)
    out = out + sum((2.0 * step_s[i] * nrm.gs[i] for i in range(s)), 0.0)
    for b, d, g, hc in zip(nrm.B, nrm.D, nrm.gc, step_c):
        k = len(d)
        out = out + sum((2.0 * step_s[i] * b[i][m] * hc[m] for i in range(s) for m in range(k)),
                        0.0)
        out = out + sum((hc[i] * d[i][j] * hc[j] for i in range(k) for j in range(k)), 0.0)
        out = out + sum((2.0 * hc[m] * g[m] for m in range(k)), 0.0)
    return out


def solve_arrow(nrm, lam):
    """Damped step ``-(N + lam diag N)^{-1} g`` by the Schur complement of the colour blocks."""
    ds, dc = diagonal(nrm)
    return solve_damped(nrm, ([lam * v for v in ds], [[lam * v for v in vc] for vc in dc]))


def _eliminate(nrm, add=None):
    """The Schur complement ``S = A - sum_c B_c D_c^-1 B_c^T`` of the colour blocks, the
    reduced right-hand side ``gs - sum_c B_c D_c^-1 gc`` and each channel's ``(D_c^-1,
    D_c^-1 B_c^T, D_c^-1 gc)``; ``add`` (optional): a diagonal added to ``N`` first (its
    shared part and each channel's colour part)."""
    s = len(nrm.A)

    def damped(m, extra):
        if extra is None:
            return m
        return [[m[i][j] + extra[i] if i == j else m[i][j] for j in range(len(m))]
                for i in range(len(m))]

    add_s, add_c = add if add is not None else (None, [None] * len(nrm.D))
    schur = [row[:] for row in damped(nrm.A, add_s)]
    rhs = list(nrm.gs)
    parts = []
    for b, d, gc, extra in zip(nrm.B, nrm.D, nrm.gc, add_c):
        di = inverse(damped(d, extra))
        k = len(d)
        dib = [[sum(di[i][m] * b[j][m] for m in range(k)) for j in range(s)] for i in range(k)]
        dig = [sum(di[i][m] * gc[m] for m in range(k)) for i in range(k)]
        for i in range(s):
            rhs[i] = rhs[i] - sum(b[i][m] * dig[m] for m in range(k))
            for j in range(s):
                schur[i][j] = schur[i][j] - sum(b[i][m] * dib[m][j] for m in range(k))
        parts.append((di, dib, dig))
    return schur, rhs, parts


def _colour_steps(parts, xs):
    """Each channel's colour step ``-(D^-1 gc - D^-1 B^T xs)`` given the shared ``xs``."""
    return [[-(dig[i] - sum(dib[i][j] * xs[j] for j in range(len(xs))))
             for i in range(len(dig))] for _, dib, dig in parts]


def solve_damped(nrm, add):
    """Damped step ``-(N + diag(add))^{-1} g`` by the Schur complement of the colour blocks
    (``add``: the shared part and each channel's colour part of the added diagonal)."""
    schur, rhs, parts = _eliminate(nrm, add)
    xs = cho_solve(cholesky(schur), rhs)
    return [-x for x in xs], _colour_steps(parts, xs)


def inverse_diag(nrm):
    """Diagonal of ``N^{-1}`` (shared part, per-channel colour parts) via the Schur complement."""
    out = newton(nrm)
    return out.var_s, out.var_c


def inverse_parts(nrm):
    """:func:`inverse_diag` and the whole shared block of ``N^{-1}`` (nested lists)."""
    out = newton(nrm)
    return out.var_s, out.var_c, out.shared_inv


class Newton(NamedTuple):
    """The undamped Gauss-Newton step ``-N^{-1} g`` and the parts of ``N^{-1}`` a verdict
    reads, from one elimination (:func:`newton`)."""

    step_s: list
    """The step's shared part (s)."""
    step_c: list
    """Its colour part, per channel (k each)."""
    var_s: list
    """The diagonal of ``N^{-1}``, shared part."""
    var_c: list
    """... and per channel."""
    shared_inv: list
    """The shared block of ``N^{-1}`` (s x s)."""


def newton(nrm):
    """:class:`Newton`: the Gauss-Newton step and the diagonal and shared block of ``N^{-1}``
    through one Schur complement of the colour blocks (:func:`_eliminate`)."""
    schur, rhs, parts = _eliminate(nrm)
    s = len(schur)
    s_inv = inverse(schur)
    xs = [sum(s_inv[i][j] * rhs[j] for j in range(s)) for i in range(s)]
    diag_s = [s_inv[i][i] for i in range(s)]
    # (D^-1 + D^-1 B^T S^-1 B D^-1)_ii
    diag_c = [[di[i][i] + sum(dib[i][p] * s_inv[p][q] * dib[i][q]
                              for p in range(s) for q in range(s)) for i in range(len(di))]
              for di, dib, _ in parts]
    return Newton([-x for x in xs], _colour_steps(parts, xs), diag_s, diag_c, s_inv)
