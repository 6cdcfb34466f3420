"""The ``microfit.fit/1`` JSON export of a fit, its JSON Schema, and the reader.

Layout (all values in the model's units: alpha, radians, linear RGB)::

    {
      "schema": "microfit.fit/1",
      "model": {"ndf", "anisotropic", "masking", "fresnel", "diffuse", "multiscatter",
                "roughness_convention"},
      "parameters": {NAME: {"value", "stderr", "fixed", "derived", "lower", "upper",
                            "posterior"?: {"median", "mean", "std", "q05", "q16", "q84", "q95"}}},
      "covariance": {"names": [...], "matrix": [[...]], "correlation": [[...]]},
      "fit": {...diagnostics: converged, message, steps, residual_rms, wall_time_s, ...},
      "data": {"path", "sha256", "n_samples", "channels"},
      "software": {"microfit", "jax", "optimistix", "numpy", "python"}
    }

``NAME`` is one of ``alpha`` (isotropic), ``alpha_x``, ``alpha_y`` (always present, equal for
isotropic models), ``roughness`` (perceptual, isotropic) or ``roughness_x``/``roughness_y``
(anisotropic), ``rotation``, ``f0``/``f90``/``eta``/``k``/``diffuse_albedo`` (lists, one entry
per channel). Non-finite numbers are written as ``null``. The schema file ships beside this
module as ``fit.schema.json``.
"""

from __future__ import annotations

import json
import math
import platform
from importlib import metadata
from pathlib import Path

import numpy as np

from ..params import SPECS
from ._atomic import atomic_write

__all__ = ["SCHEMA", "SCHEMA_PATH", "fit_to_dict", "write_fit", "load_fit"]

SCHEMA = "microfit.fit/1"
SCHEMA_PATH = Path(__file__).with_name("fit.schema.json")

_DERIVED = ("alpha_x", "alpha_y", "roughness", "roughness_x", "roughness_y")


def _clean(value):
    """JSON-safe: numpy to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def _number(value):
    """A JSON number or list of numbers as float / float64 array; null (non-finite) is NaN."""
    if isinstance(value, list):
        return np.array([np.nan if v is None else v for v in value], dtype=float)
    return np.nan if value is None else float(value)


def _versions():
    import microfit

    # The running code's own version (installed metadata can be stale in a source checkout).
    out = {"python": platform.python_version(), "microfit": microfit.__version__}
    for package in ("jax", "jaxlib", "optimistix", "numpy"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = None
    return out


def fit_to_dict(result):
    """The JSON document of a :class:`~microfit.fitting.FitResult` as a dict."""
    model = result.model
    params = {}
    iso_derived = () if model.anisotropic else ("alpha_x", "alpha_y")
    # A derived entry is fixed when the parameter it is derived from is.
    source = {"roughness_x": "alpha_x", "roughness_y": "alpha_y"}
    source.update({n: "alpha" for n in ("alpha_x", "alpha_y", "roughness")}
                  if not model.anisotropic else {})
    for name, value in result.params.items():
        base = "alpha" if name.startswith("roughness") else name.split("[")[0]
        base = base if base in SPECS else "alpha"
        spec = SPECS[base]
        entry = {
            "value": value,
            "stderr": result.stderr.get(name),
            "fixed": name in result.fixed or source.get(name) in result.fixed,
            "derived": name in iso_derived or name.startswith("roughness"),
        }
        if not name.startswith("roughness"):
            entry["lower"], entry["upper"] = spec.lower, spec.upper
        if result.posterior and name in result.posterior:
            entry["posterior"] = result.posterior[name]
        params[name] = entry
    doc = {
        "schema": SCHEMA,
        "model": {
            "ndf": model.ndf,
            "anisotropic": model.anisotropic,
            "masking": model.masking,
            "fresnel": model.fresnel,
            "diffuse": model.diffuse,
            "multiscatter": model.multiscatter,
            "roughness_convention": model.roughness_convention,
        },
        "parameters": params,
        "covariance": {
            "names": list(result.covariance_names),
            "matrix": result.covariance,
            "correlation": result.correlation,
        },
        "fit": dict(result.diagnostics),
        "data": dict(result.data),
        "software": _versions(),
    }
    return _clean(doc)


def write_fit(result, path, force=False):
    """Write ``result`` as ``microfit.fit/1`` JSON, atomically; never overwrites unless ``force``."""
    text = json.dumps(fit_to_dict(result), indent=2, allow_nan=False) + "\n"
    atomic_write(path, text, force=force)


def load_fit(path):
    """Read a fit JSON back into a :class:`~microfit.fitting.FitResult` (model + parameters).

    Raises ``ValueError`` naming the file for a document that is not ``microfit.fit/1``.
    """
    from ..fitting.result import FitResult
    from ..model import Model

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON (line {err.lineno}, column {err.colno})") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        found = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{path}: not a {SCHEMA} document (schema: {found!r})")
    try:
        model = Model(**doc["model"])
        params, stderr = {}, {}
        for name, entry in doc["parameters"].items():
            params[name] = _number(entry["value"])
            stderr[name] = _number(entry.get("stderr"))
        cov = doc.get("covariance", {})
        matrix = np.array(cov.get("matrix", []), dtype=float).reshape(
            len(cov.get("names", [])), len(cov.get("names", []))
        )
        fixed = tuple(n for n, e in doc["parameters"].items()
                      if e.get("fixed") and not e.get("derived"))
        posterior = {n: e["posterior"] for n, e in doc["parameters"].items() if "posterior" in e}
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: malformed {SCHEMA} document ({err})") from None
    return FitResult(
        model=model,
        params=params,
        stderr=stderr,
        covariance=matrix,
        covariance_names=tuple(cov.get("names", [])),
        fixed=fixed,
        diagnostics=doc.get("fit", {}),
        data=doc.get("data", {}),
        posterior=posterior or None,
    )
