"""The assessment of a solve: identifiability, covariance, lack of fit, the convergence check,
the delta method.

Outside jit, in float64. The convergence check is independent of the solver's own flag: the
remaining Gauss-Newton step must be small against the standard errors (a solver that
rejects every step and reports success at its starting point is caught here). Before any
covariance is trusted, the assessment asks whether the data determine the free parameters at
all, and whether the residual is consistent with noise:

Identifiability
    ``J^T J`` of the free entries (those not held on a bound) is equilibrated to unit diagonal
    (``C = D^-1/2 J^T J D^-1/2``, invariant to the units of the parameters) and its eigenvalues
    are taken. Its numerical rank counts the eigenvalues above :data:`RANK_RTOL` (float64
    solutions; :data:`RANK_RTOL_F32` for float32 ones, whose ``J^T J`` carries float32
    rounding) times the largest; ``condition`` is the ratio of the largest to the smallest.
    Fewer residuals than free entries, a rank below their number, or (without a known sigma)
    no residual degree of freedom left to estimate the noise: the fit is **not converged**,
    the message names the cause and the undetermined combinations (eigenvectors of the
    negligible eigenvalues, in the equilibrated entries), and the standard errors of the
    entries involved are infinite (never a tiny number). A condition above
    :data:`ILL_CONDITION` is a warning (ill-determined but finite).

Residual variance under the log floor
    Without sigma the covariance is scaled by the residual variance ``rss / dof``. The floored
    residuals (``log(f + eps) - log(y + eps)``, and the floored relative loss) of rows far
    below the floor ``eps`` are zero whatever the noise: they are perfect fits by
    construction and carry no information on the noise. Each residual is weighted by
    ``w = y / (y + eps)`` (the factor by which the floor compresses a log residual; 1 above
    the floor, 0 far below), and ``dof = sum(w^2) - P`` (the *effective* number of residuals
    less the free entries). Counting the floored rows as perfect fits made a near-mirror
    table (alpha = 3e-4 on the gold goniometer geometry: 3 of 1,950 rows above the floor)
    report standard errors 30-80x too small.

Lack of fit
    With sigma given: the chi-square ``n_res rss`` against ``dof`` degrees of freedom, its
    reduced value and p-value (Wilson-Hilferty). Without sigma and with the fit's residuals
    at hand (:func:`assess` given ``model``): von Neumann's ratio of successive differences
    along the measurement order, ``eta = sum (r[i+1] - r[i])^2 / sum r^2`` (2 for independent
    noise, small when the residual is a smooth function of the geometry), with the local
    noise estimate ``sum (r[i+1] - r[i])^2 / 2`` against the residual's own ``sum r^2``.
    Either way ``ratio`` is the residual RMS over the noise level. ``p < LACK_OF_FIT_P``
    (1e-3) is a warning; ``ratio > LACK_OF_FIT_RATIO`` (2: the residual is more than twice
    the noise) with ``p < LACK_OF_FIT_P_FAIL`` (1e-6) is **not converged** (exit status 1).
    A measurement order that does not follow the geometry (random pairs) gives the
    successive-difference test no power; it then never fires.

Convergence in float32
    A float32 residual carries a rounding of about 1e-6 relative that is coherent over the
    table (the same operations on similar values), so a float32 solve cannot come closer to
    its float64 optimum than a fraction of a standard error that grows like ``sqrt(N)``:
    measured 0.0125 standard errors for the gold example (N = 1,950 x 3), where the float64
    check's ``step_tol`` (0.01) held it "not converged". Float32 solutions are checked
    against ``max(step_tol, FLOAT32_STEP_TOL)`` (0.05 standard errors).

References
----------
D. A. Belsley, E. Kuh, R. E. Welsch, "Regression Diagnostics", Wiley 1980 (scaled condition
numbers, collinearity); J. von Neumann, "Distribution of the ratio of the mean square
successive difference to the variance", Ann. Math. Statist. 12 (1941) 367-395;
E. B. Wilson, M. M. Hilferty, "The distribution of chi-square", PNAS 17 (1931) 684-688.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ..params import at_bound
from . import _compile
from ._problem import LOG_FLOOR, prepare
from ._residual import residual
from ._solver import MAX_STEPS_CODES, SUCCESS, message as solver_message
from ._solver.check import resolution

__all__ = ["Assessment", "FitQualityWarning", "assess", "delta_covariance",
           "RANK_RTOL", "RANK_RTOL_F32", "ILL_CONDITION", "LACK_OF_FIT_P", "LACK_OF_FIT_MIN_RMS",
           "LACK_OF_FIT_P_FAIL", "LACK_OF_FIT_RATIO", "FLOAT32_STEP_TOL"]

#: Relative eigenvalue of the equilibrated ``J^T J`` below which a direction is not
#: determined by the data (float64 solutions: rounding leaves ~1e-16).
RANK_RTOL = 1e-10
#: The same for float32 solutions (``J^T J`` summed in float32: rounding leaves ~1e-7).
RANK_RTOL_F32 = 1e-5
#: Condition of the equilibrated ``J^T J`` above which the fit warns (a combination of
#: parameters correlated beyond 0.999999).
ILL_CONDITION = 1e6
#: Lack-of-fit p-value below which the fit warns.
LACK_OF_FIT_P = 1e-3

#: Without sigma, a residual RMS below this (in the loss's units: 1e-6 is 1e-4 % in log
#: units, far below any measurement's noise) is the solver's or rounding's, not the
#: model's: its order along the table says nothing, and no lack-of-fit test is made
#: (noise-free tables fitted to 1e-12 had a von Neumann ratio far from 2).
LACK_OF_FIT_MIN_RMS = 1e-6
#: Lack of fit that makes a fit not converged: residual RMS over the noise above
#: ``LACK_OF_FIT_RATIO`` with a p-value below ``LACK_OF_FIT_P_FAIL``.
LACK_OF_FIT_RATIO = 2.0
LACK_OF_FIT_P_FAIL = 1e-6
#: The convergence check's step tolerance (standard errors) for float32 solutions.
FLOAT32_STEP_TOL = 0.05
#: Eigenvector components below this are left out of the name of an undetermined combination.
_COMPONENT_MIN = 0.1


class FitQualityWarning(UserWarning):
    """The fit converged, but the data determine a parameter poorly or the residual is
    larger than the noise (the message gives the figure)."""


@dataclass
class Assessment:
    """Covariance and convergence of one solver output (:class:`~._solver.SolveOutput`)."""

    z: np.ndarray
    """The unconstrained solution (float64)."""
    code: int
    """The solver's result code."""
    n_steps: int
    """Solver steps of this output."""
    rss: float
    """The objective ``r^T r`` (scaled residual)."""
    cov_z: np.ndarray
    """Laplace covariance of ``z`` (NaN rows/columns for entries held on a bound; infinite
    variance for entries the data do not determine)."""
    converged: bool
    message: str
    tiny: np.ndarray
    """Per entry: the remaining step is negligible (or the entry is on a bound)."""
    step_in_sd: np.ndarray
    """Per entry: the remaining Gauss-Newton step in standard errors."""
    absolute: bool
    """The covariance is absolute (sigma given), else scaled by the residual variance."""
    at_bound: list
    """Labels of the entries held on a bound."""
    n_residuals: int = 0
    """Residuals of the table (samples x channels)."""
    n_effective: float = 0.0
    """Residuals that carry noise: ``sum(w^2)``, ``w = y / (y + eps)`` (see the module)."""
    dof: float = 0.0
    """Degrees of freedom of the residual variance: ``n_effective`` less the free entries."""
    rank: int = 0
    """Numerical rank of the equilibrated ``J^T J`` of the free entries not on a bound."""
    condition: float = math.inf
    """Its condition number (largest / smallest eigenvalue; inf when singular)."""
    undetermined: list = field(default_factory=list)
    """The combinations of entries the data do not determine (empty when identified)."""
    lack_of_fit: dict | None = None
    """The lack-of-fit test (``test``, ``statistic``, ``ratio``, ``p_value``, ``flag``), or
    ``None`` when it could not be run."""
    warnings: list = field(default_factory=list)
    """Warnings of a fit that converged (ill-determined, lack of fit)."""

    @property
    def max_step_in_sd(self):
        """The largest remaining Gauss-Newton step (standard errors) of a non-tiny entry."""
        return float(np.max(np.where(self.tiny, 0, self.step_in_sd)))

    @property
    def identified(self):
        """Whether the data determine every free entry (not on a bound)."""
        return not self.undetermined

    @property
    def diagnostics(self):
        """The JSON-ready diagnostics of the assessment (``FitResult.diagnostics`` keys)."""
        return {
            "identifiability": {
                "n_residuals": int(self.n_residuals),
                "n_effective": float(self.n_effective),
                "n_free": int(len(self.z)),
                "dof": float(self.dof),
                "rank": int(self.rank),
                "condition": float(self.condition),
                "undetermined": list(self.undetermined),
            },
            "lack_of_fit": self.lack_of_fit,
            "warnings": list(self.warnings),
        }


def assess(out, table, layout, step_tol, allow_max_steps=False, *, model=None, fixed=None,
           options=None, diagnostics=None):
    """The :class:`Assessment` of solver output ``out`` on ``table``.

    ``step_tol`` is the largest remaining Gauss-Newton step (in standard errors) of a
    converged fit; ``allow_max_steps`` accepts a solver stopped at its step cap. With
    ``model``, ``fixed`` and the fit's ``options`` (``loss``, ``log_floor``, ``cauchy_c``,
    ``dtype``), the fit's residuals are evaluated on ``table`` for the floor weights and the
    lack-of-fit test of a table without sigma, and the assessment's warnings are issued
    (:class:`FitQualityWarning`); without them the floor weights come from the data alone
    (the default floor) and that test is not run. ``diagnostics`` (a dict), if given, is
    updated with :attr:`Assessment.diagnostics`.
    """
    res = resolution(np.asarray(out.z).dtype)
    float32 = np.asarray(out.z).dtype == np.float32
    z, jtj, g, rss = (np.asarray(x, dtype=np.float64) for x in (out.z, out.jtj, out.g, out.rss))
    code, n_steps = int(out.code), int(out.steps)
    n_res = table.n_samples * table.n_channels
    absolute = table.sigma is not None
    labels = layout.labels
    # Entries on a bound (dp/dz = 0 there) are held at it: the Laplace approximation says
    # nothing about them, and the others' covariance is conditional on them.
    bound = np.array([bool(at_bound(name, zi)) for name, zi in zip(layout.entry_names, z)])
    keep = ~bound
    n_keep = int(keep.sum())

    rows = None
    if model is not None and options is not None:
        rows = _row_terms(out.z, table, layout, model, fixed or {}, options)
    if absolute:  # the covariance is absolute: no residual variance to estimate
        n_eff = float(n_res)
    else:
        weights = rows.weights if rows is not None else _floor_weights(table)
        n_eff = float(np.sum(weights * weights))
    dof = n_eff - n_keep

    ident = _identifiability(jtj, keep, labels, float32)
    causes = []
    if n_res < n_keep:
        causes.append(f"fewer residuals ({n_res}) than free parameters ({n_keep})")
    elif not absolute and dof <= 0:
        causes.append(
            f"no residual degree of freedom left to estimate the noise ({n_eff:.3g} "
            f"residuals carry noise, {n_keep} free parameters)")
    if ident.rank < n_keep:
        causes.append(
            f"J^T J has rank {ident.rank} < {n_keep} free parameters (condition "
            f"{ident.condition:.3g}): the data do not determine "
            + "; ".join(ident.undetermined))
    identified = not causes

    # Covariance of the free entries: the inverse of J^T J (absolute) or scaled by the
    # residual variance over the effective degrees of freedom.
    cov_z = np.full_like(jtj, np.nan)
    ok_inv = identified and n_keep > 0
    if ok_inv:
        try:
            sub = np.linalg.inv(jtj[np.ix_(keep, keep)])
            ok_inv = bool(np.all(np.isfinite(sub)))
        except np.linalg.LinAlgError:
            ok_inv = False
    if ok_inv:
        # Scaled residuals r_s = r / sqrt(n_res): J^T J = n_res J_s^T J_s, rss = n_res rss_s.
        cov_z[np.ix_(keep, keep)] = sub / n_res if absolute else sub * rss / dof
    else:
        involved = ident.involved if ident.rank < n_keep else keep
        for k in np.flatnonzero(involved & keep):
            cov_z[k, k] = np.inf

    step = np.full_like(g, np.nan)
    if ok_inv:
        step[:] = 0.0
        step[keep] = -sub @ g[keep]
    with np.errstate(invalid="ignore", divide="ignore"):
        sd_z = np.sqrt(np.clip(np.diag(cov_z), 0, None))
        step_in_sd = np.where(keep, np.abs(step) / np.maximum(sd_z, 1e-300), 0.0)
    tiny = (np.abs(step) <= res * (1.0 + np.abs(z))) | bound
    tol = max(step_tol, FLOAT32_STEP_TOL) if float32 else step_tol
    step_ok = bool(np.all((step_in_sd < tol) | tiny))
    solver_ok = code == SUCCESS or (allow_max_steps and code in MAX_STEPS_CODES)

    lack = _lack_of_fit(rss, n_res, dof, absolute, rows)
    lack_fails = bool(lack is not None and lack["flag"] == "far outside the noise")
    converged = bool(solver_ok and identified and ok_inv and step_ok and np.isfinite(rss)
                     and not lack_fails)
    if not solver_ok:
        message = solver_message(code)
    elif not identified:
        message = "not identifiable: " + "; ".join(causes)
    elif not ok_inv:
        message = "J^T J is singular at the solution (a parameter is not constrained by the data)"
    elif not step_ok:
        worst = int(np.argmax(np.where(tiny, 0, step_in_sd)))
        message = (
            f"the solver stopped, but a Gauss-Newton step would still move "
            f"{labels[worst]} by {step_in_sd[worst]:.3g} standard errors"
        )
    elif lack_fails:
        message = "lack of fit: " + _lack_text(lack)
    else:
        message = "converged"

    notes = []
    if identified and ident.condition > ILL_CONDITION:
        notes.append(f"ill-determined: J^T J has condition {ident.condition:.3g} (equilibrated); "
                     f"poorly determined: {'; '.join(ident.weakest)}")
    if lack is not None and lack["flag"] == "warning":
        notes.append("lack of fit: " + _lack_text(lack))
    assessment = Assessment(
        z=z, code=code, n_steps=n_steps, rss=float(rss), cov_z=cov_z, converged=converged,
        message=message, tiny=tiny, step_in_sd=step_in_sd, absolute=absolute,
        at_bound=[label for label, b in zip(labels, bound) if b], n_residuals=n_res,
        n_effective=n_eff, dof=dof, rank=ident.rank, condition=ident.condition,
        undetermined=list(ident.undetermined) if ident.rank < n_keep else [],
        lack_of_fit=lack, warnings=notes)
    if model is not None and converged:
        for note in notes:
            warnings.warn(note, FitQualityWarning, stacklevel=3)
    if diagnostics is not None:
        diagnostics.update(assessment.diagnostics)
    return assessment


def delta_covariance(layout, z, cov_z):
    """The covariance of the constrained parameters from that of ``z`` (delta method: the
    transforms act element-wise, so ``J = diag(dp/dz)``)."""
    dpdz = np.asarray(layout.jacobian_diag(jnp.asarray(z)))
    with np.errstate(invalid="ignore"):
        cov = cov_z * np.outer(dpdz, dpdz)
    # An undetermined entry stays undetermined whatever its transform's slope.
    inf = np.isinf(np.diag(cov_z))
    cov[inf, inf] = np.inf
    return cov


# ---------------------------------------------------------------------- identifiability
@dataclass
class _Identifiability:
    rank: int
    condition: float
    undetermined: list
    """Names of the undetermined combinations."""
    involved: np.ndarray
    """Per entry: part of an undetermined combination."""
    weakest: list
    """Name of the least determined combination."""


def _identifiability(jtj, keep, labels, float32):
    """Rank and condition of the equilibrated ``J^T J`` of the entries ``keep``."""
    idx = np.flatnonzero(keep)
    p = idx.size
    involved = np.zeros(len(labels), bool)
    if p == 0:
        return _Identifiability(0, math.inf, [], involved, [])
    a = jtj[np.ix_(idx, idx)]
    diag = np.diag(a)
    finite = bool(np.all(np.isfinite(a)))
    if not finite:
        involved[idx] = True
        return _Identifiability(0, math.inf, ["every parameter (J^T J is not finite)"],
                                involved, [])
    dead = diag <= 0
    d = np.sqrt(np.where(dead, 1.0, diag))
    c = a / np.outer(d, d)
    c[dead, :] = 0.0
    c[:, dead] = 0.0
    lam, vec = np.linalg.eigh(c)
    top = max(float(lam[-1]), 0.0)
    rtol = RANK_RTOL_F32 if float32 else RANK_RTOL
    small = lam <= rtol * top if top > 0 else np.ones_like(lam, bool)
    rank = int(p - small.sum())
    condition = math.inf if small.any() or lam[0] <= 0 else float(lam[-1] / lam[0])
    names = []
    for k in np.flatnonzero(small):
        v = vec[:, k]
        names.append(_combination(v, [labels[i] for i in idx]))
        involved[idx[np.abs(v) >= _COMPONENT_MIN]] = True
    weakest = [_combination(vec[:, 0], [labels[i] for i in idx])]
    return _Identifiability(rank, condition, names, involved, weakest)


def _combination(v, names):
    """A readable linear combination, e.g. ``0.71 alpha - 0.70 f0[0]`` (largest first)."""
    v = v / (np.max(np.abs(v)) or 1.0) * np.sign(v[np.argmax(np.abs(v))])
    v = v / np.linalg.norm(v)
    order = [i for i in np.argsort(-np.abs(v)) if abs(v[i]) >= _COMPONENT_MIN]
    if len(order) == 1:
        return names[order[0]]
    parts = []
    for j, i in enumerate(order):
        sign = "-" if v[i] < 0 else ("+" if j else "")
        parts.append(f"{sign} {abs(v[i]):.2f} {names[i]}".strip() if j else
                     f"{sign}{abs(v[i]):.2f} {names[i]}")
    return " ".join(parts)


# ---------------------------------------------------------------------- residual terms
@dataclass
class _RowTerms:
    residuals: np.ndarray
    """``(N, C)`` residuals of the fit in the loss's units (not scaled by ``1/sqrt(N C)``)."""
    weights: np.ndarray
    """``(N, C)`` floor weights ``y / (y + eps)`` (1 for losses without a floor)."""


def _floor_weights(table, eps=None):
    """``w = y / (y + eps)`` per sample and channel (``eps``: the default floor,
    ``LOG_FLOOR`` times each channel's largest value)."""
    y = np.asarray(table.values, np.float64)
    if eps is None:
        peak = np.array([y[:, k].max() for k in range(y.shape[1])])  # faster than axis=0
        eps = LOG_FLOOR * np.where(peak > 0, peak, 1.0)
    y = np.clip(y, 0.0, None)  # the reader refuses negative values; eps > 0: w in [0, 1)
    return y / (y + np.asarray(eps, np.float64))


def _residuals_impl(z, problem, *, model, layout, loss):
    return jnp.stack(residual(model, layout, loss, z, problem), axis=-1) / problem.norm


_residuals_jit = jax.jit(_residuals_impl, static_argnames=("model", "layout", "loss"))


def _row_terms(z, table, layout, model, fixed, options):
    """The fit's residuals on ``table`` and the floor weights of its loss."""
    # Padded to the fit's row bucket, so a new row count inside the bucket compiles nothing.
    problem = prepare(table, options.loss, fixed, options.log_floor, options.cauchy_c,
                      options.dtype, pad=True)
    r = _compile.call(_residuals_jit, dict(model=model, layout=layout, loss=options.loss),
                      jnp.asarray(z, options.dtype), problem)[: table.n_samples]
    if options.loss in ("log", "relative", "robust"):
        w = _floor_weights(table, np.asarray(problem.eps, np.float64))
    else:
        w = np.ones(table.values.shape)
    return _RowTerms(np.asarray(r, np.float64), w)


# ---------------------------------------------------------------------- lack of fit
def _chi2_sf(x, k):
    """Upper tail of the chi-square distribution with ``k`` degrees of freedom
    (Wilson-Hilferty cube-root normal approximation)."""
    if k <= 0:
        return math.nan
    t = ((x / k) ** (1.0 / 3.0) - (1.0 - 2.0 / (9.0 * k))) / math.sqrt(2.0 / (9.0 * k))
    return 0.5 * math.erfc(t / math.sqrt(2.0))


def _flag(ratio, p):
    if not (p < LACK_OF_FIT_P):
        return "none"
    if ratio > LACK_OF_FIT_RATIO and p < LACK_OF_FIT_P_FAIL:
        return "far outside the noise"
    return "warning"


def _lack_of_fit(rss, n_res, dof, absolute, rows):
    """The lack-of-fit test (see the module docstring), or ``None``."""
    if absolute:
        if dof <= 0:
            return None
        chi2 = float(rss) * n_res
        reduced = chi2 / dof
        p = _chi2_sf(chi2, dof)
        return dict(test="chi-square (sigma given)", statistic=chi2, reduced_chi2=reduced,
                    dof=float(dof), ratio=math.sqrt(reduced), p_value=p,
                    flag=_flag(math.sqrt(reduced), p))
    if rows is None:
        return None
    r, w = rows.residuals, rows.weights
    n_eff = float(np.sum(w * w))
    if n_eff < 8 or r.shape[0] < 8:
        return None
    ss = float(np.sum(r * r))
    succ = float(np.sum(np.diff(r, axis=0) ** 2))
    if not (ss > 0 and succ > 0):
        return None
    if math.sqrt(ss / max(n_eff, 1.0)) < LACK_OF_FIT_MIN_RMS:
        return None  # a residual at rounding level: nothing to say about the model
    eta = succ / ss
    # Under independent noise eta ~ N(2, 4 / n) (von Neumann 1941); n: effective residuals.
    zscore = (2.0 - eta) / (2.0 / math.sqrt(n_eff))
    p = 0.5 * math.erfc(zscore / math.sqrt(2.0))
    ratio = math.sqrt(2.0 / eta)
    return dict(test="successive differences along the measurement order (von Neumann)",
                statistic=eta, ratio=ratio, p_value=p, n_effective=n_eff,
                residual_rms=math.sqrt(ss / max(n_eff, 1.0)),
                noise_rms=math.sqrt(succ / 2.0 / max(n_eff, 1.0)),
                flag=_flag(ratio, p))


def _lack_text(lack):
    if "reduced_chi2" in lack:
        return (f"reduced chi-square {lack['reduced_chi2']:.3g} on {lack['dof']:.0f} degrees "
                f"of freedom (p = {lack['p_value']:.2g}): the residual RMS is "
                f"{lack['ratio']:.3g}x the given sigma")
    return (f"the residual RMS is {lack['ratio']:.3g}x the local noise estimated from "
            f"successive rows ({lack['residual_rms']:.3g} vs {lack['noise_rms']:.3g}; von "
            f"Neumann ratio {lack['statistic']:.3g}, p = {lack['p_value']:.2g}): the model "
            f"does not describe the data")
