"""The one record of many fits at once (leading axis: tables or texels).

:func:`microfit.fit_texels` returns it, :class:`microfit.BatchFitResult` holds it (both
engines), and the maps writer reads it: parameters and standard errors by the model's names,
the objective, the effective residual degrees of freedom, the verdict's masks, the steps and
the largest variance inflation factor (Belsley, Kuh and Welsch, *Regression Diagnostics*,
1980) of every fit.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["StackedFit", "FIELDS"]


class StackedFit(NamedTuple):
    """Per-fit results of many fits (leading axis: tables or texels).

    ``params`` and ``stderr`` map the model's parameter names (``alpha`` or ``alpha_x``,
    ``alpha_y``, ``rotation``; ``f0``; ``diffuse_albedo``; a batch's derived ones) to ``(T,)``
    or ``(T, C)`` arrays. ``objective`` is the objective at the solution (``r^T r``; the lane
    engine: the sum of squared log residuals), ``dof`` the effective residual count (samples
    under the log floor count by ``y / (y + eps)``) minus the free-parameter count,
    ``converged`` / ``identifiable`` the verdict's masks (a fit whose lack-of-fit test fails,
    far outside the noise, is not converged: the rule of ``fit``), ``max_vif`` the largest
    variance inflation factor of the equilibrated ``J^T J`` (1 = orthogonal parameters).
    """

    params: dict
    stderr: dict
    objective: object
    dof: object
    converged: object
    identifiable: object
    max_vif: object
    steps: object
    """Levenberg-Marquardt steps each fit took."""
    solver_converged: object = None
    """The convergence rule alone (``converged`` is it and no lack-of-fit failure)."""
    lack_of_fit: object = None
    """The lack-of-fit test of every fit (:class:`~.lackfit_batch.LackOfFit`: ratio,
    p-value, flag; the rules of :func:`~.lackfit.lack_of_fit`, as ``fit`` judges a table),
    where the engine ran it per lane (``fit_texels``); a batch's per table is in each
    :class:`~microfit.FitResult`'s diagnostics."""


#: The record's field names (what :class:`microfit.BatchFitResult` reads through).
FIELDS = tuple(StackedFit._fields)
