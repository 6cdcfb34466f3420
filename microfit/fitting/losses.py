"""Residual definitions of the least-squares losses, and the noise model each one matches.

Every loss is a per-sample, per-channel residual ``r``; the solver minimises ``sum(r^2)``.
Each is the maximum-likelihood estimator for one noise model of the measured value ``y``
around the model ``f``:

===========  ===========================================  =====================================
loss         residual                                     maximum-likelihood match
===========  ===========================================  =====================================
``log``      ``log(f + eps) - log(y + eps)``              multiplicative log-normal noise,
                                                          ``y = f exp(e)``, ``e ~ N(0, s^2)``
                                                          (unbiased). Under Gaussian
                                                          *multiplicative* noise ``y = f(1+e)``
                                                          it is biased by about ``-s^2/2`` in
                                                          ``log f``.
``relative`` ``(f - y) / y``                              Gaussian relative noise with the
                                                          variance proportional to ``y^2``
                                                          (approximately; weighted by data).
``cosine``   ``(f - y) cos(theta_i)``                     additive Gaussian noise on the
                                                          measured radiance ``f cos(theta_i)``
                                                          (Ngan et al. 2005's cosine-weighted
                                                          L2).
``sigma``    ``(f - y) / sigma``                          additive Gaussian noise with known
                                                          per-sample ``sigma`` (chi-square).
``robust``   Cauchy ``rho`` of the log residual:          log-normal noise with a fraction of
             ``r sqrt(log1p(u)/u)``, ``u = (r/c)^2``      gross outliers (Cauchy/Lorentzian
                                                          errors of scale ``c``).
===========  ===========================================  =====================================

When the table carries ``sigma`` and the loss is ``log``/``relative``/``robust``, residuals
are divided by the propagated relative sigma ``sigma / y``; a table ``weight`` multiplies
residuals by ``sqrt(weight)``.

References
----------
A. Ngan, F. Durand, W. Matusik, "Experimental Analysis of BRDF Models", EGSR 2005.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..choices import LOSSES as LOSSES  # the valid names (one home, import-free)

__all__ = ["LOSSES", "residual"]


#: Cauchy scale as a multiple of the robust standard deviation (95 % efficiency).
CAUCHY_EFFICIENCY = 2.385


def data_term(loss, data, eps):
    """The parameter-independent part of the residual of ``loss`` for one channel.

    ``log(data + eps)`` for the log and robust losses, ``data`` otherwise: computed once
    per table, not at every solver step.
    """
    if loss in ("log", "robust"):
        return jnp.log(data + eps)
    return data


def residual_from_term(loss, model_values, term, eps, cos_i, scale, cauchy_c=None):
    """:func:`residual` with the data given as its :func:`data_term`."""
    if loss == "log":
        r = jnp.log(model_values + eps) - term
    elif loss == "relative":
        r = (model_values - term) / (term + eps)
    elif loss == "cosine":
        r = (model_values - term) * cos_i
    elif loss == "sigma":
        r = model_values - term
    elif loss == "robust":
        r = jnp.log(model_values + eps) - term
        u = (r / cauchy_c) ** 2
        small = u < 1e-8
        u_safe = jnp.where(small, 1.0, u)
        r = r * jnp.where(small, 1.0 - 0.25 * u, jnp.sqrt(jnp.log1p(u_safe) / u_safe))
    else:  # pragma: no cover - validated at the API edge
        raise ValueError(f"unknown loss {loss!r}; valid: {', '.join(map(repr, LOSSES))}")
    return r * scale


def residual(loss, model_values, data, eps, cos_i, scale, cauchy_c=None):
    """Per-sample residual of ``loss`` for one channel (all arguments 1-D or broadcastable).

    ``eps`` is the log floor, ``scale`` the per-sample factor (``1/sigma``-type or
    ``sqrt(weight)``, 1 if none), ``cauchy_c`` the scale of the robust loss.
    """
    term = data_term(loss, data, eps)
    return residual_from_term(loss, model_values, term, eps, cos_i, scale, cauchy_c)
