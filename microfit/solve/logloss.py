"""The log loss, the residual every engine fits by default, written once.

``r = log(f + eps) - log(y + eps)``: the maximum-likelihood residual of multiplicative
log-normal noise ``y = f exp(e)`` (:mod:`microfit.fitting.losses` tabulates it with the other
losses); ``eps`` is the log floor (:data:`.constants.LOG_FLOOR` times the channel's peak).

It is evaluated as ``log1p((f - y) / (y + eps))`` (Goldberg 1991, section 1.4: ``log1p`` keeps
the relative accuracy of a small argument), not as the difference of two logs, which is exact
to about ``1e-16 |log(y + eps)|`` only: for a row far below the floor (``y << eps``) both logs
are ``log(eps)`` and their difference keeps none of ``f - y``. Without sigma that loss is
invisible (such a row carries no weight); with a known sigma the residual is scaled by
``(y + eps) / sigma``, about ``eps / sigma``, which magnifies the rounding to the size of the
residual itself (a Beckmann table whose tail falls to 1e-140, fitted with sigma, stopped
about 700 standard errors from the truth). Here ``f - y`` is formed first: the residual is
accurate to a few ulps of itself, and to a few ulps of ``(y + eps) / (f + eps)`` where the
model is far below the data (``1 + x`` small; at worst ``4e-10`` on a residual of
``log(1e-6)``, a model a million times below its data, far from any optimum). One
``log1p``, like the one ``log`` of the difference form (a second branch for ``1 + x``
small cost 3-4x the residual's time). ``xp`` is the array module (``jax.numpy`` or ``numpy``).

References
----------
D. Goldberg, "What every computer scientist should know about floating-point arithmetic",
ACM Computing Surveys 23(1), 1991.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["log_residual"]


def log_residual(f, y, eps, xp=jnp):
    """``log(f + eps) - log(y + eps)`` for model values ``f`` and data ``y``, accurate to a
    few ulps (see the module); broadcasts like the arithmetic."""
    if xp is jnp:
        return _log_residual(f, y, eps)
    return xp.log1p((f - y) / (y + eps))


@jax.custom_jvp
def _log_residual(f, y, eps):
    return jnp.log1p((f - y) / (y + eps))


@_log_residual.defjvp
def _log_residual_jvp(primals, tangents):
    """The exact derivatives, ``1 / (f + eps)`` and ``-1 / (y + eps)``: one division per
    tangent where the chain rule through ``log1p`` takes two (each Jacobian column is a
    tangent; 25 % of the residual's JVP time, measured)."""
    f, y, eps = primals
    df, dy, de = tangents
    a, b = 1.0 / (f + eps), 1.0 / (y + eps)
    return _log_residual(f, y, eps), a * df - b * dy + (a - b) * de
