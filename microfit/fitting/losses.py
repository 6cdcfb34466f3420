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
``robust``   Cauchy ``rho`` of the normalised log         log-normal noise with a fraction of
             residual ``t``: ``t sqrt(log1p(u)/u)``,      gross outliers (Cauchy/Lorentzian
             ``u = (t/c)^2``                              errors of scale ``c``).
===========  ===========================================  =====================================

When the table carries ``sigma`` and the loss is ``log``/``relative``/``robust``, residuals
are divided by the propagated relative sigma ``sigma / y``; a table ``weight`` multiplies
residuals by ``sqrt(weight)``. The robust loss damps the residual *after* that normalisation,
so its scale ``c`` is in the units of the normalised residual (standard deviations where sigma
is given, log units otherwise) and a sample's weight, ``1 / (1 + (t/c)^2)``, is the same rule
with or without sigma columns.

The robust fit's start and scale (:func:`robust_start`) are robust themselves: a non-robust
preliminary fit is pulled by the outliers (on gold with 2 % gross outliers the log fit's alpha
is 0.14 against 0.09), and a scale from its residuals is inflated with it, so the Cauchy loss
started there keeps the outliers. Instead, least trimmed squares' concentration steps
(Rousseeuw & Van Driessen 2006) refit the log loss on the ``KEEP`` fraction of rows with the
smallest normalised residuals until that set stops changing; ``c`` is then ``2.385`` times the
MAD-based standard deviation (``1.4826 MAD``) of the normalised residuals of all rows around that
fit (Holland & Welsch 1977: 95 % efficiency under Gaussian errors).

References
----------
A. Ngan, F. Durand, W. Matusik, "Experimental Analysis of BRDF Models", EGSR 2005.
P. W. Holland, R. E. Welsch, "Robust regression using iteratively reweighted least-squares",
Communications in Statistics - Theory and Methods 6(9), 1977.
P. J. Rousseeuw, K. Van Driessen, "Computing LTS Regression for Large Data Sets", Data Mining
and Knowledge Discovery 12, 2006.
"""

from __future__ import annotations

import warnings
from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from ..choices import LOSSES as LOSSES  # the valid names (one home, import-free)
from ..solve.logloss import log_residual

__all__ = ["LOSSES", "residual", "RobustStart", "robust_start", "downweighted"]


#: Cauchy scale as a multiple of the robust standard deviation (95 % efficiency).
CAUCHY_EFFICIENCY = 2.385
#: Standard deviation of a normal distribution per unit of its median absolute deviation.
MAD_TO_SD = 1.4826
#: Rows kept by each trimmed (concentration) step of :func:`robust_start`.
KEEP = 0.75
#: Cauchy weight ``1 / (1 + (t/c)^2)`` below which a sample counts as down-weighted.
OUTLIER_WEIGHT = 0.2
#: Concentration steps at most (they stop as soon as the kept rows repeat).
TRIM_STEPS = 6


class RobustStart(NamedTuple):
    """Start and scale of a robust fit (:func:`robust_start`)."""

    init: dict
    """Parameters of the trimmed log fit (keyword arguments of ``Model.params``)."""
    scale: float
    """The Cauchy scale ``c``, in units of the normalised residual."""
    steps: int
    """Trimmed refits done."""


def normalised_log_residuals(table, model, params, log_floor=None):
    """``t = (log(f + eps) - log(y + eps)) * scale``, shape (N, C): the residual the robust loss
    damps (``scale`` as the solver's: ``(y + eps) / sigma`` with sigma, ``sqrt(weight)``)."""
    from ._problem import host_terms

    eps, scale = host_terms(table, "robust", log_floor)
    f = np.asarray(model.eval(model.params(**params), table.wi, table.wo))
    t = log_residual(f, table.values, eps, xp=np)
    return t if scale is None else t * scale


def _mad_sd(t):
    return MAD_TO_SD * float(np.median(np.abs(t - np.median(t))))


def robust_start(table, model, fit_log: Callable, log_floor=None):
    """A start and a Cauchy scale for the robust loss that the outliers do not set.

    Parameters
    ----------
    table : MeasurementTable
    model : Model
    fit_log : callable
        ``fit_log(rows, init)`` fits the log loss to the table ``rows`` (from ``init``, a
        parameter dict or ``None``) and returns its parameters as ``Model.params`` keywords.
    log_floor : optional
        As :func:`microfit.fit`'s.

    Returns
    -------
    RobustStart
    """
    n = table.n_samples
    h = max(int(np.ceil(KEEP * n)), 1)
    with warnings.catch_warnings():  # a log fit to data with outliers may not converge
        warnings.simplefilter("ignore")
        params = fit_log(table, None)
        kept, steps = None, 0
        for steps in range(1, TRIM_STEPS + 1):
            t = normalised_log_residuals(table, model, params, log_floor)
            sd = np.array([max(_mad_sd(t[:, k]), 1e-300) for k in range(t.shape[1])])
            score = np.max(np.abs(t - np.median(t, axis=0)) / sd, axis=1)
            new = np.sort(np.argpartition(score, h - 1)[:h])
            if kept is not None and np.array_equal(new, kept):
                steps -= 1
                break
            kept = new
            params = fit_log(table.select(kept), None)
    t = normalised_log_residuals(table, model, params, log_floor)
    scale = CAUCHY_EFFICIENCY * max(_mad_sd(t.ravel()), 1e-12)
    return RobustStart(params, scale, steps)


def downweighted(table, model, params, scale, log_floor=None):
    """Samples (rows) the robust loss treats as outliers: some channel weighed below
    :data:`OUTLIER_WEIGHT`, i.e. ``|t| > 2 c`` (for Gaussian noise about 2e-6 of the samples:
    ``2 c`` is 4.8 standard deviations)."""
    t = normalised_log_residuals(table, model, params, log_floor)
    limit = scale * np.sqrt(1.0 / OUTLIER_WEIGHT - 1.0)
    return int(np.count_nonzero(np.any(np.abs(t) > limit, axis=1)))


def residual(loss, model_values, data, eps, cos_i, scale, cauchy_c=None):
    """Per-sample residual of ``loss`` for one channel (all arguments 1-D or broadcastable).

    ``data`` is the measured ``y``, ``eps`` the log floor, ``scale`` the per-sample
    factor (``1/sigma``-type or ``sqrt(weight)``, 1 if none), ``cauchy_c`` the scale of the
    robust loss.
    """
    if loss == "log":
        r = log_residual(model_values, data, eps)
    elif loss == "relative":
        r = (model_values - data) / (data + eps)
    elif loss == "cosine":
        r = (model_values - data) * cos_i
    elif loss == "sigma":
        r = model_values - data
    elif loss == "robust":  # damped after the normalisation: c is in its units
        r = log_residual(model_values, data, eps) * scale
        u = (r / cauchy_c) ** 2
        small = u < 1e-8
        u_safe = jnp.where(small, 1.0, u)
        return r * jnp.where(small, 1.0 - 0.25 * u, jnp.sqrt(jnp.log1p(u_safe) / u_safe))
    else:  # pragma: no cover - validated at the API edge
        raise ValueError(f"unknown loss {loss!r}; valid: {', '.join(map(repr, LOSSES))}")
    return r * scale

