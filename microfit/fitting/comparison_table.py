"""The ranking of :mod:`microfit.comparison` as text (``microfit compare`` prints it).

One row a variant, best first, with its BIC and AIC (Schwarz 1978, Akaike 1974) and their
differences to the best, the Laplace log evidence (MacKay 2003), all as
:func:`~.statistics.fit_statistics` defines them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["comparison_table"]


def _short_parameters(result):
    """The fitted values in one short cell: ``alpha 0.09; f0 (1, 0.78, 0.34)``."""
    parts = []
    for name in ("alpha", "alpha_x", "alpha_y", "rotation", "f0", "eta", "k", "diffuse_albedo"):
        if name not in result.params or name in result.fixed:
            continue
        if name in ("alpha_x", "alpha_y") and not result.model.anisotropic:
            continue
        if name == "alpha" and result.model.anisotropic:
            continue
        values = np.atleast_1d(np.asarray(result.params[name], np.float64))
        if name == "rotation":
            values = np.degrees(values)
        text = ", ".join(f"{v:.3g}" for v in values)
        parts.append(f"{name} {text if len(values) == 1 else '(' + text + ')'}"
                     + (" deg" if name == "rotation" else ""))
    return "; ".join(parts)


def _fixed_width(value):
    """Every criterion in one format: fixed point, thousands separated, one decimal."""
    return "-" if value is None or not math.isfinite(value) else f"{value:,.1f}"


def comparison_table(comparison) -> str:
    """The text of :meth:`microfit.comparison.Comparison.table`.

    One row a variant, best first: ``k`` (its free parameters), BIC and AIC with their
    differences to the best (all in one fixed-point format), the Laplace log evidence, whether
    it converged, its fitted parameters; a variant with a parameter on a bound is marked and
    named under the table (its criteria are those of the bounded fit, not of the variant's
    best fit, so its rank says little about the variant).
    """
    rows = [("rank", "variant", "k", "BIC", "dBIC", "AIC", "dAIC", "log Z", "converged",
             "parameters")]
    bounded = []
    for i, r in enumerate(comparison.ranking, 1):
        s = r.statistics
        at_bound = list(r.result.diagnostics.get("at_bound") or ())
        mark = " *" if at_bound else ""
        if at_bound:
            bounded.append(f"  * {r.name}: {', '.join(at_bound)} at a bound")
        rows.append((str(i), r.name + mark, str(s.n_free), _fixed_width(s.bic),
                     _fixed_width(r.delta_bic), _fixed_width(s.aic), _fixed_width(r.delta_aic),
                     _fixed_width(s.log_evidence), "yes" if r.result.converged else "no",
                     _short_parameters(r.result)))
    right = {2, 3, 4, 5, 6, 7}
    widths = [max(len(row[j]) for row in rows) for j in range(len(rows[0]))]
    lines = ["  ".join((c.rjust(w) if j in right or j == 0 else c.ljust(w))
                       for j, (c, w) in enumerate(zip(row, widths))).rstrip() for row in rows]
    for name, message in comparison.failed:
        lines.append(f"   -  {name}  failed: {message}")
    stats = comparison.ranking[0].statistics if comparison.ranking else None
    if stats is not None:
        basis = ("chi-square (the table's sigmas)" if stats.absolute else
                 f"n ln(RSS / n) of the {stats.loss} loss (no sigmas)")
        lines.append(f"k: free parameters; BIC = -2 log L + k ln n, AIC = -2 log L + 2 k on n = "
                     f"{stats.n} residuals, -2 log L from {basis}; dBIC, dAIC: difference to "
                     "the best; log Z: Laplace approximation, uniform priors within the bounds")
    if bounded:
        lines.append("variants with a parameter on its bound (the fit could not move it "
                     "further; treat their criteria with care):")
        lines += bounded
    lines.append(comparison.verdict())
    return "\n".join(lines)
