"""The assessment of one solve: the verdict of :mod:`microfit.solve.verdict` with its messages.

Outside jit, in float64. The rules (entries on a bound, identifiability by the rank and
condition of the equilibrated ``J^T J``, the effective degrees of freedom under the log floor,
the Laplace covariance, the convergence rule on the remaining Gauss-Newton step, float32
tolerances) are :func:`microfit.solve.judge`'s, written once for every entry point; the
lack-of-fit test is :mod:`microfit.solve.lackfit` (geometric neighbours, never the row
order). This module evaluates the fit's residuals on its table for that test, names the
undetermined combinations of parameters, counts exact duplicate rows, and words the
messages and warnings (:class:`FitQualityWarning`) of :class:`Assessment`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ..params import at_bound
from ..solve.constants import floor_eps
from ..solve.lackfit import (FAIL, LACK_OF_FIT_MIN_RATIO, LACK_OF_FIT_MIN_RMS, LACK_OF_FIT_P,
                             LACK_OF_FIT_P_FAIL, LACK_OF_FIT_RATIO, duplicate_rows, lack_of_fit,
                             lack_text)
from ..solve.verdict import (COMPONENT_MIN, FLOAT32_STEP_TOL, ILL_CONDITION, RANK_RTOL,
                             RANK_RTOL_F32, delta_covariance, floor_weights, judge, keep_eig,
                             take)
from .. import cache
from ._problem import host_terms, prepare_chunks
from ._residual import residual
from ._solver import message as solver_message
from .diagnostics import FitDiagnostics

__all__ = ["Assessment", "FitQualityWarning", "assess", "on_bound", "delta_covariance",
           "RANK_RTOL", "RANK_RTOL_F32", "ILL_CONDITION", "LACK_OF_FIT_P", "LACK_OF_FIT_MIN_RMS",
           "LACK_OF_FIT_P_FAIL", "LACK_OF_FIT_RATIO", "LACK_OF_FIT_MIN_RATIO", "FLOAT32_STEP_TOL"]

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
        """The assessment's fields of :class:`~.diagnostics.FitDiagnostics` (a record with
        ``identifiability``, ``lack_of_fit`` and ``warnings`` set)."""
        return verdict_diagnostics(self.n_residuals, self.n_effective, len(self.z), self.dof,
                                   self.rank, self.condition, self.undetermined,
                                   self.lack_of_fit, self.warnings)


def verdict_diagnostics(n_residuals, n_effective, n_free, dof, rank, condition, undetermined,
                        lack_of_fit, notes):
    """The verdict's fields of :class:`~.diagnostics.FitDiagnostics` (every entry point's):
    a record with ``identifiability``, ``lack_of_fit`` and ``warnings`` set."""
    return FitDiagnostics(
        identifiability={
            "n_residuals": int(n_residuals),
            "n_effective": float(n_effective),
            "n_free": int(n_free),
            "dof": float(dof),
            "rank": int(rank),
            "condition": float(condition),
            "undetermined": list(undetermined),
        },
        lack_of_fit=lack_of_fit,
        warnings=list(notes),
    )


#: :func:`assess`'s ``lack`` default: the test computed from ``rows`` (a record of its own
#: is a dict or ``None``).
FROM_ROWS = object()


def assess(out, table, layout, step_tol, allow_max_steps=False, *, model=None, fixed=None,
           options=None, diagnostics=None, rows=None, verdict=None, lack=FROM_ROWS):
    """The :class:`Assessment` of solver output ``out`` on ``table``.

    ``step_tol`` is the largest remaining Gauss-Newton step (in standard errors) of a
    converged fit; ``allow_max_steps`` accepts a solver stopped at its step cap. With
    ``model``, ``fixed`` and the fit's ``options`` (``loss``, ``log_floor``, ``cauchy_c``,
    ``dtype``), the fit's residuals are evaluated on ``table`` for the floor weights and the
    lack-of-fit test of a table without sigma, and the assessment's warnings are issued
    (:class:`FitQualityWarning`); without them the floor weights come from the data alone
    (the default floor) and that test is not run, unless ``rows`` gives the residuals
    (:func:`batch_row_terms`: a batch's). ``diagnostics`` (a
    :class:`~.diagnostics.FitDiagnostics`), if given, gets the fields of
    :attr:`Assessment.diagnostics`. The rules are :func:`microfit.solve.judge`'s
    (the verdict of every entry point); this adds the messages. ``verdict``: this table's
    row of a :func:`~microfit.solve.judge` of many (a batch's, :func:`stacked_verdict`),
    instead of judging it alone; ``lack``: this table's lack-of-fit record of a batched test
    (:meth:`~microfit.solve.lackfit_batch.LackOfFit.record`), instead of testing ``rows``.
    """
    z = np.asarray(out.z)
    n_res = table.n_samples * table.n_channels
    absolute = table.sigma is not None
    labels = layout.labels
    bound = on_bound(layout, z[None])[0]
    if rows is None and model is not None and options is not None:
        rows = _row_terms(out, table, layout, model, fixed or {}, options)
    weights = None if absolute else (rows.weights if rows is not None else _floor_weights(table))
    n_eff = _n_effective(n_res, absolute, weights)
    if verdict is None:
        verdict = take(_judge_outputs([out], layout, n_res, absolute, [n_eff], step_tol,
                                      allow_max_steps), 0)
    v = verdict
    code, n_steps = int(out.code), int(out.steps)
    keep = ~bound
    n_keep = int(v.n_keep)
    dof = float(v.dof)
    rank, condition = int(v.rank), float(v.condition)
    undetermined, weakest = _names(v, keep, labels)
    causes = []
    if n_res < n_keep:
        causes.append(f"fewer residuals ({n_res}) than free parameters ({n_keep})")
    elif not absolute and dof <= 0:
        causes.append(
            f"no residual degree of freedom left to estimate the noise ({n_eff:.3g} "
            f"residuals carry noise, {n_keep} free parameters)")
    if rank < n_keep:
        causes.append(
            f"J^T J has rank {rank} < {n_keep} free parameters (condition "
            f"{condition:.3g}): the data do not determine " + "; ".join(undetermined))

    if lack is FROM_ROWS:
        lack = lack_of_fit(float(out.rss), n_res, dof, absolute, rows)
    lack_fails = bool(lack is not None and lack["flag"] == FAIL)
    converged = bool(v.converged and not lack_fails)
    if not v.solver_ok:
        message = solver_message(code)
    elif not v.identified:
        message = "not identifiable: " + "; ".join(causes)
    elif not v.ok_inv:
        message = "J^T J is singular at the solution (a parameter is not constrained by the data)"
    elif not v.step_ok:
        worst = int(np.argmax(np.where(v.tiny, 0, v.step_in_sd)))
        message = (
            f"the solver stopped, but a Gauss-Newton step would still move "
            f"{labels[worst]} by {v.step_in_sd[worst]:.3g} standard errors"
        )
    elif not np.isfinite(float(out.rss)):
        message = "the objective is not finite at the solution"
    elif lack_fails:
        message = "lack of fit: " + lack_text(lack)
    else:
        message = "converged"

    notes = []
    if v.identified and condition > ILL_CONDITION:
        notes.append(f"ill-determined: J^T J has condition {condition:.3g} (equilibrated); "
                     f"poorly determined: {'; '.join(weakest)}")
    if lack is not None and lack["flag"] == "warning":
        notes.append("lack of fit: " + lack_text(lack))
    if rows is not None:
        copies, unique = duplicate_rows(table.wi, table.wo, table.values)
        if copies:
            notes.append(
                f"{copies} of {table.n_samples} rows are exact copies of other rows "
                f"({unique} distinct): the standard errors treat every copy as a new "
                f"measurement and are up to {math.sqrt(table.n_samples / unique):.3g}x too small")
    assessment = Assessment(
        z=np.asarray(z, np.float64), code=code, n_steps=n_steps, rss=float(out.rss),
        cov_z=v.cov_z, converged=converged, message=message, tiny=v.tiny,
        step_in_sd=v.step_in_sd, absolute=absolute,
        at_bound=[label for label, b in zip(labels, bound) if b], n_residuals=n_res,
        n_effective=n_eff, dof=dof, rank=rank, condition=condition,
        undetermined=list(undetermined) if rank < n_keep else [],
        lack_of_fit=lack, warnings=notes)
    if model is not None and converged:
        for note in notes:
            warnings.warn(note, FitQualityWarning, stacklevel=3)
    if diagnostics is not None:
        diagnostics.update(assessment.diagnostics)
    return assessment


def stacked_verdict(outs, tables, layout, step_tol, rows, allow_max_steps=True):
    """:func:`microfit.solve.judge` of many solutions at once (``outs``, one solver output a
    table, with their :class:`RowTerms` ``rows``), for :func:`assess`'s ``verdict``: the
    batch's tables judged in one call, each then given its messages by :func:`assess`."""
    table = tables[0]
    n_res = table.n_samples * table.n_channels
    absolute = table.sigma is not None
    n_eff = [_n_effective(n_res, absolute, r.weights) for r in rows]
    return _judge_outputs(outs, layout, n_res, absolute, n_eff, step_tol, allow_max_steps)


def on_bound(layout, z):
    """``(B, P)``: whether each entry of each solution ``z`` (``(B, P)``) is on its bound
    (:func:`microfit.params.at_bound` of the entry's parameter)."""
    z = np.asarray(z, np.float64)
    bound = np.zeros(z.shape, bool)
    for k, name in enumerate(layout.entry_names):
        bound[:, k] = at_bound(name, z[:, k])
    return bound


def _n_effective(n_res, absolute, weights):
    """Residuals that carry noise: all of them with sigma, else ``sum(w^2)`` of the floor
    weights."""
    return float(n_res) if absolute else float(np.sum(weights * weights))


def _judge_outputs(outs, layout, n_res, absolute, n_eff, step_tol, allow_max_steps):
    """:func:`microfit.solve.judge` of the solver outputs ``outs`` (tables of ``n_res``
    residuals, ``n_eff`` of them carrying noise), one call for all (in the solutions' own
    dtype, which decides judge's float32 tolerances)."""
    z = np.stack([np.asarray(o.z) for o in outs])
    return judge(z, np.stack([np.asarray(o.jtj) for o in outs]),
                 np.stack([np.asarray(o.g) for o in outs]),
                 np.array([np.asarray(o.rss) for o in outs]),
                 np.array([int(o.code) for o in outs]), on_bound(layout, z), n_res=n_res,
                 n_effective=np.asarray(n_eff, np.float64), absolute=absolute,
                 step_tol=step_tol, allow_max_steps=allow_max_steps)


def _names(v, keep, labels):
    """The undetermined combinations and the least determined one, named."""
    if not np.any(keep):
        return [], []
    if not v.finite:
        return ["every parameter (J^T J is not finite)"], []
    names = [_combination(v.vec[:, k], labels) for k in np.flatnonzero(v.small)]
    own = keep_eig(v.vec[None], keep[None])[0]
    k0 = int(np.flatnonzero(own)[np.argmin(v.lam[own])]) if own.any() else 0
    return names, [_combination(v.vec[:, k0], labels)]


# ---------------------------------------------------------------------- names
def _combination(v, names):
    """A readable linear combination, e.g. ``0.71 alpha - 0.70 f0[0]`` (largest first)."""
    v = v / (np.max(np.abs(v)) or 1.0) * np.sign(v[np.argmax(np.abs(v))])
    v = v / np.linalg.norm(v)
    order = [i for i in np.argsort(-np.abs(v)) if abs(v[i]) >= COMPONENT_MIN]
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
class RowTerms:
    residuals: np.ndarray
    """``(N, C)`` residuals of the fit in the loss's units (not scaled by ``1/sqrt(N C)``)."""
    weights: np.ndarray
    """``(N, C)`` floor weights ``y / (y + eps)`` (1 for losses without a floor)."""
    wi: np.ndarray
    wo: np.ndarray
    """``(N, 3)`` the rows' directions (the lack-of-fit test pairs geometric neighbours)."""
    values: np.ndarray
    """``(N, C)`` the data (exact duplicate rows are tested once)."""


def _floor_weights(table, eps=None):
    """``w = y / (y + eps)`` per sample and channel (``eps``: the default floor,
    ``LOG_FLOOR`` times each channel's largest value)."""
    y = np.asarray(table.values, np.float64)
    if eps is None:
        peak = np.array([y[:, k].max() for k in range(y.shape[1])])  # faster than axis=0
        eps = floor_eps(peak)
    return floor_weights(y, np.asarray(eps, np.float64))


def _residuals_impl(z, problem, *, model, layout, loss):
    return jnp.stack(residual(model, layout, loss, z, problem), axis=-1) / problem.norm


_residuals_jit = jax.jit(_residuals_impl, static_argnames=("model", "layout", "loss"))


def batch_row_terms(residuals, table, loss, eps):
    """The :class:`RowTerms` of one table of a batch from its residuals ``(N, C)`` and its log
    floor ``eps`` (:func:`~._solver.stacked_terms_at`): the batch's own lack-of-fit test."""
    w = (_floor_weights(table, np.asarray(eps, np.float64))
         if loss in ("log", "relative", "robust") else np.ones(table.values.shape))
    return RowTerms(np.asarray(residuals, np.float64)[: table.n_samples], w,
                    np.asarray(table.wi), np.asarray(table.wo), np.asarray(table.values))


def _row_terms(out, table, layout, model, fixed, options):
    """The fit's residuals on ``table`` (the solver output's own, else by row chunks) and the
    floor weights of its loss."""
    r = getattr(out, "residuals", None)
    if r is None:
        chunks = prepare_chunks(table, options.loss, fixed, options.log_floor,
                                options.cauchy_c, options.dtype)
        static = dict(model=model, layout=layout, loss=options.loss)
        z = np.asarray(out.z, options.dtype)
        program = cache.compiled(_residuals_jit, static, z, chunks.parts[0])  # every chunk
        r = np.concatenate(jax.device_get([program(z, part) for part in chunks.parts]))
    r = np.asarray(r)[: table.n_samples]
    eps, _ = host_terms(table, options.loss, options.log_floor)
    if options.loss in ("log", "relative", "robust"):
        w = _floor_weights(table, np.asarray(eps, np.float64))
    else:
        w = np.ones(table.values.shape)
    return RowTerms(np.asarray(r, np.float64), w, np.asarray(table.wi), np.asarray(table.wo),
                    np.asarray(table.values))
