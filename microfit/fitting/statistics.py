"""Goodness of fit and model selection of one fit: :func:`fit_statistics`.

The numbers the fit report prints (:func:`microfit.fitting.report.report`) and
:mod:`microfit.comparison` ranks by: n (residuals: samples x channels), free parameters,
degrees of freedom, chi-square or the residual RMS, AIC, BIC and a Laplace log evidence.

Information criteria
--------------------
With per-sample sigmas the likelihood is Gaussian in the loss's residual ``r`` (already divided
by sigma), so ``-2 log L = chi2`` up to a constant; without sigmas the residual scale is
estimated too and ``-2 log L = n log(RSS / n)`` up to a constant (lmfit's convention). Then
``AIC = -2 log L + 2 k`` (Akaike 1974) and ``BIC = -2 log L + k log n`` (Schwarz 1978), with
``k`` the free parameters and ``n`` the residuals. The constants are the same for every model
fitted to one table with one loss, so differences are meaningful, absolute values are not.
The Laplace evidence (MacKay 2003, ch. 28) is
``log Z = log L + log prior + k/2 log(2 pi) + 1/2 log det C`` with the fit's covariance ``C``
and the sampler's default prior, uniform within each parameter's bounds.

References
----------
M. Newville et al., LMFIT: Non-Linear Least-Squares Minimization and Curve-Fitting for Python
(AIC/BIC convention).
H. Akaike, "A new look at the statistical model identification", IEEE TAC 19(6), 1974.
G. Schwarz, "Estimating the dimension of a model", Ann. Statist. 6(2), 1978.
D. J. C. MacKay, *Information Theory, Inference, and Learning Algorithms*, CUP 2003, ch. 28.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..params import SPECS, parse_label

__all__ = ["FitStatistics", "fit_statistics"]


@dataclass(frozen=True)
class FitStatistics:
    """Goodness of fit and model-selection numbers of one fit (see the module docstring).

    ``chi2``/``reduced_chi2`` are set only when the table has sigmas (``absolute``);
    ``residual_rms`` always (in the loss's units). ``dof`` is the assessment's
    (``diagnostics["identifiability"]["dof"]``: residuals under the log floor not counted)
    when the fit has one, else ``n - n_free``.
    """

    n: int
    n_samples: int
    n_channels: int
    n_free: int
    dof: float
    rss: float
    residual_rms: float
    absolute: bool
    chi2: float | None
    reduced_chi2: float | None
    neg2_log_likelihood: float
    aic: float
    bic: float
    log_evidence: float
    loss: str


def _log_prior_volume(labels):
    """``log`` of the volume of the default (uniform-within-bounds) prior of these entries."""
    total = 0.0
    for label in labels:
        spec = SPECS[parse_label(label).name]
        total += math.log(spec.upper - spec.lower)
    return total


def fit_statistics(result) -> FitStatistics:
    """n, degrees of freedom, chi-square or residual RMS, AIC, BIC and the Laplace evidence.

    Parameters
    ----------
    result : FitResult

    Returns
    -------
    FitStatistics
    """
    d = result.diagnostics
    n_samples = int(d.get("n_samples", result.data.get("n_samples", 0)) or 0)
    n_channels = int(d.get("n_channels", len(result.data.get("channels") or [1])) or 1)
    n = max(n_samples * n_channels, 1)
    k = int(d.get("n_free", len(result.covariance_names)))
    # The assessment's degrees of freedom when present (residuals under the log floor carry
    # no noise and are not counted there), else n - k.
    ident = d.get("identifiability") or {}
    dof = ident.get("dof") or (n - k)
    dof = max(float(dof), 1.0)
    mean_square = d.get("objective")
    if mean_square is None:
        mean_square = float(d.get("residual_rms", float("nan"))) ** 2
    rss = float(mean_square) * n
    absolute = str(d.get("covariance", "")).startswith("absolute")
    if absolute:
        chi2, reduced = rss, rss / dof
        neg2 = rss
        log_like = -0.5 * rss
    else:
        chi2 = reduced = None
        neg2 = n * math.log(max(rss / n, 1e-300))
        log_like = -0.5 * n * (math.log(2 * math.pi * max(rss / n, 1e-300)) + 1.0)
    # Entries on a bound have no Laplace covariance (NaN): they count as held there (their
    # Occam factor is left out of log Z; the AIC/BIC count them as free).
    kc = len(result.covariance_names)
    cov = np.asarray(result.covariance, dtype=np.float64).reshape(kc, kc)
    finite = np.isfinite(np.diag(cov))
    sub = cov[np.ix_(finite, finite)]
    sign, logdet = np.linalg.slogdet(sub) if sub.size else (1.0, 0.0)
    kk = int(np.sum(finite))
    free = [lab for lab, ok in zip(result.covariance_names, finite) if ok]
    log_z = (log_like - _log_prior_volume(free) + 0.5 * kk * math.log(2 * math.pi)
             + 0.5 * logdet) if sign > 0 else float("nan")
    return FitStatistics(
        n=n, n_samples=n_samples, n_channels=n_channels, n_free=k, dof=dof, rss=rss,
        residual_rms=math.sqrt(rss / n), absolute=absolute, chi2=chi2, reduced_chi2=reduced,
        neg2_log_likelihood=neg2, aic=neg2 + 2 * k, bic=neg2 + k * math.log(n),
        log_evidence=float(log_z), loss=str(d.get("loss", "log")),
    )
