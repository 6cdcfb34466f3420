"""The fit report: what a fit says, in words and numbers (terminal text and a JSON-ready dict).

:func:`report` is the text ``FitResult.summary()`` returns and ``microfit fit`` prints;
:func:`report_dict` holds the same facts for a JSON document; :func:`fit_statistics` the
goodness-of-fit and model-selection numbers that :mod:`microfit.compare` ranks by.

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
* AIC, BIC and a Laplace-approximation log evidence (:func:`fit_statistics`);
* convergence and the assessment diagnostics that are present (identifiability, lack of fit);
* with a posterior: median and 5-95 % interval next to each Laplace value, the
  autocorrelation time tau and the number of independent samples.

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
(``fit_report``; AIC/BIC convention).
H. Akaike, "A new look at the statistical model identification", IEEE TAC 19(6), 1974.
G. Schwarz, "Estimating the dimension of a model", Ann. Statist. 6(2), 1978.
D. J. C. MacKay, *Information Theory, Inference, and Learning Algorithms*, CUP 2003, ch. 28.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..params import SPECS, parse_label

__all__ = ["FitStatistics", "ParameterRow", "Verdict", "fit_statistics", "model_words",
           "comparison_table", "parameter_rows", "report", "report_dict", "verdict"]

#: Correlations printed: |r| above this.
CORRELATION_THRESHOLD = 0.5

_NDF_WORDS = {"ggx": "GGX (Trowbridge-Reitz)", "beckmann": "Beckmann"}
_MASKING_WORDS = {
    "smith-correlated": "height-correlated Smith masking-shadowing",
    "smith-separable": "separable Smith masking-shadowing",
    "schlick-direct": "Schlick-k Smith masking (direct-lighting k)",
    "schlick-ibl": "Schlick-k Smith masking (image-based-lighting k)",
}
_FRESNEL_WORDS = {
    "schlick": "Schlick Fresnel (F0)",
    "conductor": "conductor Fresnel (complex IOR eta + i k)",
    "dielectric": "dielectric Fresnel (IOR eta)",
}
_CONVENTION_WORDS = {"squared": "alpha = r^2", "linear": "alpha = r"}

#: What the residual RMS of each loss means when the table has no sigma.
_RMS_WORDS = {
    "log": "RMS of log(f_fit / y): the typical relative scatter of the data about the fit",
    "relative": "RMS of (f_fit - y) / y: the typical relative deviation",
    "cosine": "RMS of (f_fit - y) cos(theta_i), in 1/sr",
    "sigma": "RMS of (f_fit - y) / sigma",
    "robust": "RMS of the Cauchy-damped log residual (log units)",
}

_ORDER = ("alpha", "alpha_x", "alpha_y", "rotation", "roughness", "roughness_x", "roughness_y",
          "f0", "f90", "eta", "k", "diffuse_albedo")
_TRUST_KEYS = ("identifiability", "lack_of_fit", "rank", "condition", "condition_number",
               "warnings")


def model_words(model) -> str:
    """The model configuration in words, e.g. ``"GGX (Trowbridge-Reitz), isotropic, ..."``."""
    parts = [
        _NDF_WORDS.get(model.ndf, model.ndf) + " microfacet",
        "anisotropic (alpha_x, alpha_y, rotation)" if model.anisotropic else "isotropic",
        _MASKING_WORDS.get(model.masking, model.masking),
        _FRESNEL_WORDS.get(model.fresnel, model.fresnel),
        "with a Lambertian diffuse lobe" if model.diffuse else "no diffuse lobe",
    ]
    if model.multiscatter:
        parts.append("Kulla-Conty multiple-scattering compensation")
    parts.append(f"perceptual roughness r: {_CONVENTION_WORDS.get(model.roughness_convention)}")
    return ", ".join(parts)


def _channel_names(result):
    channels = list(result.data.get("channels") or [])
    names = {"r": "R", "g": "G", "b": "B"}
    return [names.get(c, c) for c in channels]


def _label_words(label, channels):
    """``"f0[1]"`` -> ``"f0 G"``."""
    name, i = parse_label(label)
    if i is None:
        return name
    return f"{name} {channels[i] if i < len(channels) else i}"


@dataclass(frozen=True)
class ParameterRow:
    """One reported value: a scalar parameter or one channel of a colour parameter.

    ``value``/``stderr`` are in report units (``unit``: degrees for the rotation);
    ``posterior`` holds ``median``, ``q05``, ``q95`` in the same units when sampled.
    """

    name: str
    label: str
    value: float
    stderr: float | None
    unit: str
    fixed: bool
    at_bound: bool
    derived: bool
    posterior: dict | None

    @property
    def relative(self):
        """``stderr / |value|`` (None when undefined)."""
        if self.stderr is None or not math.isfinite(self.stderr) or self.value == 0:
            return None
        return abs(self.stderr / self.value)


def _shown_names(result):
    model = result.model
    names = [n for n in _ORDER if n in result.params]
    if not model.anisotropic:  # alpha_x = alpha_y = alpha: shown once
        names = [n for n in names if n not in ("alpha_x", "alpha_y")]
    return names


def parameter_rows(result):
    """The parameters as :class:`ParameterRow` (report units), in display order."""
    channels = _channel_names(result)
    bound = set(result.diagnostics.get("at_bound") or ())
    posterior = result.posterior or {}
    derived_from = {"roughness": "alpha", "roughness_x": "alpha_x", "roughness_y": "alpha_y"}
    if not result.model.anisotropic:
        derived_from.update(alpha_x="alpha", alpha_y="alpha")
    rows = []
    for name in _shown_names(result):
        scale = 180.0 / math.pi if name == "rotation" else 1.0
        unit = "deg" if name == "rotation" else "-"
        values = np.atleast_1d(np.asarray(result.params[name], dtype=np.float64))
        errs = result.stderr.get(name)
        errs = None if errs is None else np.atleast_1d(np.asarray(errs, dtype=np.float64))
        colour = name in SPECS and SPECS[name].colour
        source = derived_from.get(name)
        fixed = name in result.fixed or (source in result.fixed)
        for i, value in enumerate(values):
            label = f"{name}[{i}]" if colour else name
            err = None if errs is None or fixed else float(errs[min(i, len(errs) - 1)]) * scale
            post = posterior.get(name)
            if post is not None:
                post = {k: float(np.atleast_1d(post[k])[i if colour else 0]) * scale
                        for k in ("median", "q05", "q95") if k in post}
            rows.append(ParameterRow(
                name=name,
                label=_label_words(label, channels) if colour else name,
                value=float(value) * scale,
                stderr=err,
                unit=unit,
                fixed=fixed,
                at_bound=label in bound,
                derived=source is not None,
                posterior=post,
            ))
    return rows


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


def _correlations(result, threshold=CORRELATION_THRESHOLD):
    """``[(label_a, label_b, r)]`` with ``|r| > threshold``, largest first."""
    labels = list(result.covariance_names)
    if not labels:
        return []
    corr = np.asarray(result.correlation, dtype=np.float64)
    channels = _channel_names(result)
    out = []
    for i in range(len(labels)):
        for j in range(i + 1, len(labels)):
            r = corr[i, j]
            if np.isfinite(r) and abs(r) > threshold:
                out.append((_label_words(labels[i], channels), _label_words(labels[j], channels),
                            float(r)))
    return sorted(out, key=lambda item: -abs(item[2]))


def _posterior_facts(result):
    """Tau, chain length and independent samples of the posterior run (or None)."""
    d = result.diagnostics.get("posterior")
    if not d:
        return None
    tau = d.get("tau") or {}
    tau_max = d.get("tau_max")
    if tau_max is None and tau:
        tau_max = max(tau.values())
    n_steps, burn = d.get("n_steps", 0), d.get("burn_in", 0)
    walkers = d.get("walkers", 0)
    independent = None
    if tau_max and math.isfinite(tau_max) and tau_max > 0:
        independent = int(max(n_steps - burn, 0) * walkers / tau_max)
    return {
        "converged": bool(d.get("converged", False)),
        "walkers": walkers,
        "n_steps": n_steps,
        "burn_in": burn,
        "tau": tau,
        "tau_max": tau_max,
        "independent_samples": independent,
        "acceptance_fraction": d.get("acceptance_fraction"),
        "warnings": list(d.get("warnings") or []),
    }


def _trust(result):
    """The assessment diagnostics present in ``result.diagnostics`` (name -> value)."""
    return {k: result.diagnostics[k] for k in _TRUST_KEYS if result.diagnostics.get(k)}


def report_dict(result) -> dict:
    """The facts of :func:`report` as a JSON-ready dict (radians for the rotation).

    Keys: ``model`` (configuration and ``words``), ``parameters`` (list of rows with
    ``name``, ``label``, ``value``, ``stderr``, ``relative_error``, ``unit``, ``fixed``,
    ``at_bound``, ``derived``, ``posterior``), ``correlations`` (``[a, b, r]``, ``|r| > 0.5``),
    ``statistics`` (:class:`FitStatistics`), ``convergence``, ``assessment``, ``posterior``.
    """
    rows = []
    for row in parameter_rows(result):
        to_json = math.pi / 180.0 if row.unit == "deg" else 1.0
        rows.append({
            "name": row.name, "label": row.label, "value": row.value * to_json,
            "stderr": None if row.stderr is None else row.stderr * to_json,
            "relative_error": row.relative,
            "unit": "rad" if row.unit == "deg" else row.unit,
            "fixed": row.fixed, "at_bound": row.at_bound, "derived": row.derived,
            "posterior": None if row.posterior is None
            else {k: v * to_json for k, v in row.posterior.items()},
        })
    m = result.model
    d = result.diagnostics
    return {
        "model": {"ndf": m.ndf, "anisotropic": m.anisotropic, "masking": m.masking,
                  "fresnel": m.fresnel, "diffuse": m.diffuse, "multiscatter": m.multiscatter,
                  "roughness_convention": m.roughness_convention, "words": model_words(m)},
        "parameters": rows,
        "correlations": [list(c) for c in _correlations(result)],
        "statistics": asdict(fit_statistics(result)),
        "convergence": {"converged": bool(d.get("converged", False)),
                        "message": d.get("message"), "steps": d.get("steps"),
                        "solver": d.get("solver"), "loss": d.get("loss")},
        "assessment": dict(_trust(result), verdict=asdict(verdict(result))),
        "posterior": _posterior_facts(result),
    }


# ---------------------------------------------------------------------- text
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


def _hints(model):
    """What to try when ``model`` does not fit: the variants ``microfit compare`` ranks."""
    hints = []
    if not model.diffuse:
        hints.append("a diffuse lobe (--diffuse)")
    if not model.anisotropic:
        hints.append("anisotropy (--anisotropic)")
    hints.append(f"another NDF (--ndf {'beckmann' if model.ndf == 'ggx' else 'ggx'})")
    return ("try " + ", ".join(hints) + "; `microfit compare DATA.csv` fits these variants "
            "and ranks them by BIC")


@dataclass(frozen=True)
class Verdict:
    """The fit's outcome in words: ``kind`` is ``"converged"``, ``"solver"`` (the solver did
    not converge), ``"identifiability"`` (the data do not determine a parameter) or
    ``"lack of fit"`` (the solver converged, the model does not describe the data)."""

    kind: str
    text: str


def verdict(result) -> Verdict:
    """Split "not converged" into its causes, each with its reason and, where one exists, a
    hint (see :class:`Verdict`)."""
    d = result.diagnostics
    message = str(d.get("message") or "-")
    if d.get("converged"):
        return Verdict("converged", "fit converged")
    if message.startswith("lack of fit"):
        reason = message.partition(":")[2].strip()
        return Verdict("lack of fit", f"model does not fit the data (lack of fit): {reason}. "
                       f"Hint: {_hints(result.model)}")
    if message.startswith("not identifiable") or "singular" in message:
        return Verdict("identifiability", "the data do not determine every parameter: "
                       f"{message}. Hint: fix one of them (--fix NAME=VALUE) or measure more "
                       "directions")
    return Verdict("solver", f"solver did not converge: {message}")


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
    channels = _channel_names(result)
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
            convention = _CONVENTION_WORDS[result.model.roughness_convention]
            marks[-1] = f"derived: perceptual, {convention}"
        lines.append((line + ("  (" + ", ".join(marks) + ")" if marks else "")).rstrip())
    fixed = _fixed_summary(result, rows)
    if fixed:
        lines.append("    fixed: " + "; ".join(fixed))
    lines.append("    units: dimensionless unless marked; rotation in degrees here (radians in "
                 "the JSON); colours linear Rec.709")

    corr = _correlations(result)
    lines.append(f"[[Correlations]] (|r| > {CORRELATION_THRESHOLD})")
    if corr:
        lines += [f"    C({a}, {b}) = {r:+.3f}" for a, b, r in corr]
    else:
        lines.append("    none")

    facts = _posterior_facts(result)
    if facts:
        lines.append("[[Posterior]]")
        tau = ", ".join(f"{_label_words(k, _channel_names(result))} {v:.3g}"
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


# ---------------------------------------------------------------------- model comparison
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
