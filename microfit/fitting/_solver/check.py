"""The statistical convergence check in JAX: is the remaining Gauss-Newton step negligible?

The rule is :func:`microfit.solve.verdict.step_rule` (the verdict of every entry point),
evaluated inside the solver (one problem; vmapped in batch fits).
"""

from __future__ import annotations

import jax.numpy as jnp

from ...solve.constants import resolution
from ...solve.verdict import step_rule

__all__ = ["resolution", "equilibrated_inv", "gauss_newton_check"]


def equilibrated_inv(a):
    """Inverse of a symmetric positive definite ``a`` via its unit-diagonal scaling
    ``D^-1/2 a D^-1/2``: in float32 the plain inverse of ``J^T J`` (condition ~1e6 here) lost
    the convergence check's step to rounding, the scaled one is a correlation matrix."""
    d = jnp.sqrt(jnp.maximum(jnp.diagonal(a), jnp.finfo(a.dtype).tiny))
    return jnp.linalg.inv(a / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])


def gauss_newton_check(z, jtj, g, rss, *, n_res, absolute, step_tol, bounded):
    """Returns ``(ok, step)``: whether the remaining Gauss-Newton step is below ``step_tol``
    standard errors (or negligible) for every entry not held on a bound, and that step.

    ``n_res`` is the number of residuals, ``absolute`` whether the residuals are in units of
    a known sigma (else the covariance is scaled by the residual variance), ``bounded`` per
    entry whether its transform has bounds (:attr:`~.._layout.Layout.bounded`).
    """
    p = z.shape[0]
    bound = jnp.asarray(bounded) & (jnp.abs(jnp.cos(z)) < 1e-3)
    keep = ~bound
    a = jnp.where(keep[:, None] & keep[None, :], jtj, jnp.eye(p, dtype=jtj.dtype))
    inv = equilibrated_inv(a)
    step = -inv @ jnp.where(keep, g, 0.0)
    var = jnp.diag(inv) / n_res if absolute else jnp.diag(inv) * rss / jnp.maximum(n_res - p, 1)
    sd = jnp.sqrt(jnp.maximum(var, 0.0))
    ok, _, _ = step_rule(step, sd, z, bound, step_tol, z.dtype, xp=jnp)
    return ok & jnp.isfinite(rss), step
