"""The statistical convergence check in JAX: is the remaining Gauss-Newton step negligible?

The same rule as :func:`microfit.fitting._assess.assess`, evaluated inside the solver (one
problem; vmapped in batch fits).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["resolution", "equilibrated_inv", "gauss_newton_check"]


def resolution(dtype):
    """Relative size of a step too small to matter: ``1e-7``, or 16 ulps of ``dtype``
    (float32 cannot represent a point closer to the optimum than that)."""
    return max(1e-7, 16.0 * float(np.finfo(dtype).eps))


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
    in_sd = jnp.where(keep, jnp.abs(step) / jnp.maximum(sd, 1e-300), 0.0)
    tiny = (jnp.abs(step) <= resolution(z.dtype) * (1.0 + jnp.abs(z))) | bound
    ok = jnp.all((in_sd < step_tol) | tiny) & jnp.isfinite(rss) & jnp.all(jnp.isfinite(step))
    return ok, step
