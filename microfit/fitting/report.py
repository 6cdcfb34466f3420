"""The fit report: what a fit says, in words and numbers (terminal text and a JSON-ready dict).

:func:`report` is the text ``FitResult.summary()`` returns and ``microfit fit`` prints.
The facts it states have their homes beside it, and are importable from here too:
:mod:`.report_facts` (the parameter rows, the verdict, :func:`report_dict`: the same facts
for a JSON document), :mod:`.statistics` (:func:`fit_statistics`: the goodness-of-fit and
model-selection numbers, with the definitions of AIC, BIC and the Laplace evidence) and
:mod:`.comparison_table` (the ranking that :mod:`microfit.comparison` prints).

What is reported, after lmfit's ``fit_report`` (Newville et al.):

* the model in words;
* each parameter with value, standard error, relative error, unit and marks (``fixed``,
  ``at bound``, ``derived``); colour parameters per channel (R/G/B); an isotropic fit shows
  ``alpha`` once (not again as ``alpha_x``/``alpha_y``); the rotation in degrees (the JSON
  keeps radians);
* the correlations of the free parameters above 0.5 in magnitude;
* n (residuals: samples x channels), free parameters, degrees of freedom; chi-square and
  reduced chi-square when the table has sigmas, otherwise the residual RMS in the loss's
  units (for the default log loss: the typical relative scatter of data around the fit);
* AIC, BIC and a Laplace-approximation log evidence (:mod:`.statistics`);
* convergence and the assessment diagnostics that are present (identifiability, lack of fit);
* with a posterior: median and 5-95 % interval next to each Laplace value, the
  autocorrelation time tau and the number of independent samples.

References
----------
M. Newville et al., LMFIT: Non-Linear Least-Squares Minimization and Curve-Fitting for Python
(``fit_report``).
"""

from __future__ import annotations

import math

import numpy as np

from ..params import SPECS
from .comparison_table import comparison_table as comparison_table
from .report_facts import (CONVENTION_WORDS, channel_names, correlations, label_words,
                           posterior_facts)
from .report_facts import CORRELATION_THRESHOLD as CORRELATION_THRESHOLD
from .report_facts import ParameterRow as ParameterRow
from .report_facts import Verdict as Verdict
from .report_facts import model_words as model_words
from .report_facts import parameter_rows as parameter_rows
from .report_facts import report_dict as report_dict
from .report_facts import verdict as verdict
from .statistics import FitStatistics as FitStatistics
from .statistics import fit_statistics as fit_statistics

__all__ = ["FitStatistics", "ParameterRow", "Verdict", "fit_statistics", "model_words",
           "comparison_table", "parameter_rows", "report", "report_dict", "verdict"]

#: What the residual RMS of each loss means when the table has no sigma.
_RMS_WORDS = {
    "log": "RMS of log(f_fit / y): the typical relative scatter of the data about the fit",
    "relative": "RMS of (f_fit - y) / y: the typical relative deviation",
    "cosine": "RMS of (f_fit - y) cos(theta_i), in 1/sr",
    "sigma": "RMS of (f_fit - y) / sigma",
    "robust": "RMS of the Cauchy-damped log residual (log units)",
}


def _num(x, digits=6):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}"


def _fixed_summary(result, rows):
    """One line per fixed parameter: ``f0 = 0.04 (all channels)``, ``rotation = 0 deg``."""
    out = []
    for name in dict.fromkeys(r.name for r in rows if r.fixed and not r.derived):
        values = [r.value for r in rows if r.name == name]
        unit = " deg" if name == "rotation" else ""
        if len(values) > 1 and np.allclose(values, values[0]):
            out.append(f"{name} = {_num(values[0])}{unit} (all channels)")
        elif len(values) > 1:
            labels = [r.label for r in rows if r.name == name]
            out.append(f"{name} = " + ", ".join(f"{lab.split()[-1]} {_num(v)}"
                                                for lab, v in zip(labels, values)))
        else:
            out.append(f"{name} = {_num(values[0])}{unit}")
    return out


def _identifiability_text(ident):
    """The identifiability diagnostics in words."""
    k, rank = ident.get("n_free"), ident.get("rank")
    undetermined = list(ident.get("undetermined") or [])
    parts = []
    if undetermined:
        parts.append("not determined by the data: " + "; ".join(map(str, undetermined)))
    elif k is not None:
        parts.append(f"all {k} free parameters determined by the data")
    if rank is not None:
        parts.append(f"rank {rank}" + (f" of {k}" if k is not None else "")
                     + (" (entries on a bound not counted)" if k and rank < k and not undetermined
                        else ""))
    if ident.get("condition") is not None:
        parts.append(f"condition {_num(float(ident['condition']), 3)} (largest / smallest "
                     "eigenvalue of the equilibrated J^T J)")
    if ident.get("n_effective") is not None and ident.get("n_residuals"):
        parts.append(f"{ident['n_effective']:.0f} of {ident['n_residuals']} residuals carry "
                     "noise (n_effective: the rest sit under the log floor)")
    return "; ".join(parts)


def _lack_of_fit_text(lack):
    """The lack-of-fit test in words: the ratio is the residual over the noise level."""
    flag = lack.get("flag", "none")
    head = {"none": "none", "warning": "possible (a warning)",
            "far outside the noise": "yes, far outside the noise"}.get(flag, flag)
    noise = "the given sigma" if "reduced_chi2" in lack else (
        "the local noise estimated from successive rows")
    ratio = lack.get("ratio")
    text = f"{head}: the residual RMS is {ratio:.2f}x {noise}" if ratio is not None else head
    return text + f" (test: {lack.get('test')}, p = {_num(lack.get('p_value'), 2)})"


def _stderr_note(result, verdict_kind):
    """The stated choice for standard errors under lack of fit: conditional on the model."""
    lack = result.diagnostics.get("lack_of_fit") or {}
    if verdict_kind != "lack of fit" and lack.get("flag", "none") == "none":
        return None
    ratio = lack.get("ratio")
    scaled = f" (scaled by that ratio they would be {ratio:.3g}x larger)" if ratio else ""
    return ("standard errors below are conditional on this model: they assume it describes "
            "the data, which the lack-of-fit test doubts, so they understate the uncertainty"
            + scaled)


def _bounds(name, scale):
    spec = SPECS.get(name)
    if spec is None:
        return ""
    return f"  bounds [{_num(spec.lower * scale, 4)}, {_num(spec.upper * scale, 4)}]"


def _init_value(result, row, scale):
    init = (result.diagnostics.get("init") or {}).get(row.name)
    if init is None:
        return ""
    values = np.atleast_1d(np.asarray(init, np.float64))
    i = _channel_index(result, row)
    return f"  init {_num(float(values[min(i, len(values) - 1)]) * scale, 4)}"


def _channel_index(result, row):
    if " " not in row.label:
        return 0
    channels = channel_names(result)
    tail = row.label.split()[-1]
    return channels.index(tail) if tail in channels else int(tail)


def report(result) -> str:
    """The fit report as text (what ``FitResult.summary()`` returns and the CLI prints).

    In lmfit's vocabulary (``fit_report``): chi-square and reduced chi-square, each value as
    ``value +/- stderr (relative %)`` with its initial value and bounds, AIC/BIC with their
    definitions; the assessment in words (:func:`verdict`).

    Parameters
    ----------
    result : FitResult

    Returns
    -------
    str
    """
    rows = parameter_rows(result)
    stats = fit_statistics(result)
    d = result.diagnostics
    lines = ["[[Model]]", f"    {model_words(result.model)}"]
    if result.data.get("path"):
        lines.append(f"    data: {result.data['path']}")
    lines += ["[[Fit statistics]]",
              f"    fitting method     = {d.get('solver', '-')}, loss {stats.loss}; "
              f"{d.get('steps', '-')} solver steps",
              f"    # data points      = {stats.n} (residuals: {stats.n_samples} samples x "
              f"{stats.n_channels} channels)",
              f"    # variables        = {stats.n_free} (free parameters, k)",
              f"    degrees of freedom = {stats.dof:.6g}"]
    if stats.absolute:
        lines += [f"    chi-square         = {stats.chi2:.6g} (sum of the squared residuals, "
                  "each divided by its sigma)",
                  f"    reduced chi-square = {stats.reduced_chi2:.6g} (chi-square / degrees of "
                  "freedom: 1 when the model and the sigmas are right)"]
        like = "-2 log L = chi-square"
    else:
        lines += [f"    chi-square         = {stats.rss:.6g} (sum of the squared residuals in "
                  "the loss's units: no sigmas in the table)",
                  f"    reduced chi-square = {stats.rss / stats.dof:.6g} (chi-square / degrees "
                  "of freedom: the residual variance; the standard errors are scaled by it)",
                  f"    residual RMS       = {stats.residual_rms:.6g} "
                  f"({_RMS_WORDS.get(stats.loss, 'in the loss units')})"]
        like = "-2 log L = n ln(chi-square / n)"
    lines += [f"    AIC                = {stats.aic:.6g} (Akaike: -2 log L + 2 k; {like})",
              f"    BIC                = {stats.bic:.6g} (Bayesian: -2 log L + k ln n, n = "
              f"{stats.n}; AIC/BIC: only differences between fits of one table mean something)",
              f"    log evidence       = {stats.log_evidence:.6g} (Laplace approximation, "
              "uniform priors within the bounds)"]
    if stats.loss == "robust" and d.get("robust_scale") is not None:
        down = d.get("robust_downweighted")
        lines.append(f"    robust loss        = Cauchy scale c = {_num(d['robust_scale'], 4)} "
                     "(2.385 x the MAD-based sd of the trimmed fit's normalised residuals)"
                     + ("" if down is None else f"; {down} of {stats.n_samples} samples "
                        "down-weighted as outliers (|residual| > 2 c: weight < 1/5)"))
    converged = bool(d.get("converged", False))
    v = verdict(result)
    lines.append(f"    converged          = {converged} ({d.get('message', '-')})")
    lines.append(f"    assessment         = {v.text}")
    ident = d.get("identifiability")
    if ident:
        text = _identifiability_text(ident) if isinstance(ident, dict) else _trust_text(ident)
        lines.append(f"    identifiability    = {text}")
    lack = d.get("lack_of_fit")
    if lack:
        lines.append(f"    lack of fit        = {_lack_of_fit_text(lack)}")
    for key in ("rank", "condition", "condition_number"):
        if d.get(key):
            lines.append(f"    {key:<18} = {_trust_text(d[key])}")
    for message in d.get("warnings") or ():
        lines.append(f"    warning            = {message}")
    if d.get("wall_time_s") is not None:
        lines.append(f"    time               = {d['wall_time_s']:.3f} s (compile "
                     f"{d.get('compile_time_s', float('nan')):.3f} s)")

    post = result.posterior is not None
    lines.append("[[Parameters]]")
    lines.append("    (value +/- standard error (relative); init: the solver's start; bounds"
                 + ("; posterior: median [5 %, 95 %]" if post else "") + ")")
    note = _stderr_note(result, v.kind)
    if note:
        lines.append(f"    {note}")
    for row in rows:
        if row.fixed and not row.derived:
            continue
        scale = 180.0 / math.pi if row.unit == "deg" else 1.0
        unit = " deg" if row.unit == "deg" else ""
        rel = "" if row.relative is None else f" ({100 * row.relative:.2g}%)"
        known = row.stderr is not None and math.isfinite(row.stderr)
        err = f" +/- {_num(row.stderr, 4)}{unit}" if known else ""
        line = f"    {row.label:<10} = {_num(row.value)}{unit if not err else ''}{err}{rel}"
        if post:
            p = row.posterior or {}
            line += (f"  posterior {_num(p.get('median'))} [{_num(p.get('q05'))}, "
                     f"{_num(p.get('q95'))}]")
        if not row.derived:
            line += _init_value(result, row, scale) + _bounds(row.name, scale)
        marks = [m for m, on in (("at bound", row.at_bound), ("fixed", row.fixed),
                                 ("derived", row.derived)) if on]
        if row.derived and row.name.startswith("roughness"):
            convention = CONVENTION_WORDS[result.model.roughness_convention]
            marks[-1] = f"derived: perceptual, {convention}"
        lines.append((line + ("  (" + ", ".join(marks) + ")" if marks else "")).rstrip())
    fixed = _fixed_summary(result, rows)
    if fixed:
        lines.append("    fixed: " + "; ".join(fixed))
    lines.append("    units: dimensionless unless marked; rotation in degrees here (radians in "
                 "the JSON); colours linear Rec.709")

    corr = correlations(result)
    lines.append(f"[[Correlations]] (|r| > {CORRELATION_THRESHOLD})")
    if corr:
        lines += [f"    C({a}, {b}) = {r:+.3f}" for a, b, r in corr]
    else:
        lines.append("    none")

    facts = posterior_facts(result)
    if facts:
        lines.append("[[Posterior]]")
        tau = ", ".join(f"{label_words(k, channel_names(result))} {v:.3g}"
                        for k, v in facts["tau"].items())
        lines.append(f"    converged = {facts['converged']}; {facts['walkers']} walkers x "
                     f"{facts['n_steps']} steps, burn-in {facts['burn_in']}")
        lines.append(f"    autocorrelation time tau (steps): {tau or '-'}")
        lines.append(f"    independent samples ~ {facts['independent_samples'] or '-'} "
                     f"(walkers x (steps - burn-in) / max tau); acceptance "
                     f"{_num(facts['acceptance_fraction'], 3)}")
        for message in facts["warnings"]:
            lines.append(f"    warning: {message}")
    return "\n".join(lines)


def _trust_text(value):
    if isinstance(value, dict):
        return "; ".join(f"{k} {_trust_text(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return "; ".join(_trust_text(v) for v in value)
    if isinstance(value, float):
        return _num(value, 4)
    return str(value)
