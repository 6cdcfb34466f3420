"""What a fit says, as values: the facts the fit report (:func:`~.report.report`) prints.

The model in words (:func:`model_words`), each parameter as a :class:`ParameterRow` (report
units: the rotation in degrees), the correlations above :data:`CORRELATION_THRESHOLD`, the
posterior run's facts (tau, independent samples), the outcome in words (:func:`verdict`), and
all of them as a JSON-ready dict (:func:`report_dict`), after lmfit's ``fit_report``.

References
----------
M. Newville et al., LMFIT: Non-Linear Least-Squares Minimization and Curve-Fitting for Python
(``fit_report``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..params import SPECS, parse_label
from .statistics import fit_statistics

__all__ = ["CORRELATION_THRESHOLD", "CONVENTION_WORDS", "ParameterRow", "Verdict",
           "channel_names", "correlations", "label_words", "model_words", "parameter_rows",
           "posterior_facts", "report_dict", "verdict"]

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
#: The roughness conventions in words.
CONVENTION_WORDS = {"squared": "alpha = r^2", "linear": "alpha = r"}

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
    parts.append(f"perceptual roughness r: {CONVENTION_WORDS.get(model.roughness_convention)}")
    return ", ".join(parts)


def channel_names(result):
    """The result's channels as printed (``r`` -> ``R``)."""
    channels = list(result.data.get("channels") or [])
    names = {"r": "R", "g": "G", "b": "B"}
    return [names.get(c, c) for c in channels]


def label_words(label, channels):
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
    channels = channel_names(result)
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
                label=label_words(label, channels) if colour else name,
                value=float(value) * scale,
                stderr=err,
                unit=unit,
                fixed=fixed,
                at_bound=label in bound,
                derived=source is not None,
                posterior=post,
            ))
    return rows


def correlations(result, threshold=CORRELATION_THRESHOLD):
    """``[(label_a, label_b, r)]`` with ``|r| > threshold``, largest first."""
    labels = list(result.covariance_names)
    if not labels:
        return []
    corr = np.asarray(result.correlation, dtype=np.float64)
    channels = channel_names(result)
    out = []
    for i in range(len(labels)):
        for j in range(i + 1, len(labels)):
            r = corr[i, j]
            if np.isfinite(r) and abs(r) > threshold:
                out.append((label_words(labels[i], channels), label_words(labels[j], channels),
                            float(r)))
    return sorted(out, key=lambda item: -abs(item[2]))


def posterior_facts(result):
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
        "correlations": [list(c) for c in correlations(result)],
        "statistics": asdict(fit_statistics(result)),
        "convergence": {"converged": bool(d.get("converged", False)),
                        "message": d.get("message"), "steps": d.get("steps"),
                        "solver": d.get("solver"), "loss": d.get("loss")},
        "assessment": dict(_trust(result), verdict=asdict(verdict(result))),
        "posterior": posterior_facts(result),
    }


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
