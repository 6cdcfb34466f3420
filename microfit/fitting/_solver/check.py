"""The statistical convergence check in JAX: is the remaining Gauss-Newton step negligible?

The rule is :func:`microfit.solve.verdict.step_rule` (the verdict of every entry point),
evaluated inside the solver (one problem; vmapped in batch fits) or, with ``xp=numpy``, by the
host loop over row chunks.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ...solve.constants import resolution
from ...solve.verdict import step_rule

__all__ = ["resolution", "equilibrated_inv", "gauss_newton_check"]


def equilibrated_inv(a, xp=jnp):
    """Inverse of a symmetric positive definite ``a`` (over any leading axes) via its
    unit-diagonal scaling ``D^-1/2 a D^-1/2``: in float32 the plain inverse of ``J^T J``
    (condition ~1e6 here) lost the convergence check's step to rounding, the scaled one is a
    correlation matrix. ``xp``: ``jax.numpy`` inside a program, ``numpy`` in the host loop
    (where a singular matrix gives NaN entries, as XLA's inverse gives non-finite ones)."""
    d = xp.sqrt(xp.maximum(xp.diagonal(a, axis1=-2, axis2=-1), xp.finfo(a.dtype).tiny))
    dd = d[..., :, None] * d[..., None, :]
    if xp is jnp:
        return jnp.linalg.inv(a / dd) / dd
    scaled = a / dd
    try:
        return np.linalg.inv(scaled) / dd
    except np.linalg.LinAlgError:  # numpy raises for the whole stack: invert one by one
        flat = scaled.reshape((-1,) + scaled.shape[-2:])
        out = np.full_like(flat, np.nan)
        for k, m in enumerate(flat):
            try:
                out[k] = np.linalg.inv(m)
            except np.linalg.LinAlgError:
                pass
        return out.reshape(scaled.shape) / dd


def gauss_newton_check(z, jtj, g, rss, *, n_res, absolute, step_tol, bounded, xp=jnp):
    """Returns ``(ok, step)``: whether the remaining Gauss-Newton step is below ``step_tol``
    standard errors (or negligible) for every entry not held on a bound, and that step
    (over any leading axes of the arguments: one lane each).

    ``n_res`` is the number of residuals, ``absolute`` whether the residuals are in units of
    a known sigma (else the covariance is scaled by the residual variance), ``bounded`` per
    entry whether its transform has bounds (:attr:`~.._layout.Layout.bounded`).
    """
    p = z.shape[-1]
    bound = xp.asarray(bounded) & (xp.abs(xp.cos(z)) < 1e-3)
    keep = ~bound
    a = xp.where(keep[..., :, None] & keep[..., None, :], jtj, xp.eye(p, dtype=jtj.dtype))
    inv = equilibrated_inv(a, xp)
    step = -xp.einsum("...ij,...j->...i", inv, xp.where(keep, g, 0.0))
    diag = xp.diagonal(inv, axis1=-2, axis2=-1)
    n_res = xp.asarray(n_res)[..., None]
    rss_ = xp.asarray(rss)[..., None]
    var = diag / n_res if absolute else diag * rss_ / xp.maximum(n_res - p, 1)
    sd = xp.sqrt(xp.maximum(var, 0.0))
    ok, _, _ = step_rule(step, sd, z, bound, step_tol, z.dtype, xp=xp)
    return ok & xp.isfinite(rss), step
