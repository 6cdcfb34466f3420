"""The ``microfit.fit/1`` JSON document of a fit: its JSON Schema, a validated reader, a writer.

This module maps a document to a ``dict`` and back, nothing more: the
:class:`~microfit.fitting.FitResult` <-> dict conversion lives in
:mod:`microfit.fitting.result`, and this module never imports :mod:`microfit.fitting`.
Layout (all values in the model's units: alpha, radians, linear RGB)::

    {
      "schema": "microfit.fit/1",
      "conventions": {"frame", "alpha_x_axis", "rotation_unit", "rotation_sense",
                      "colour_space", "colour_parameters", "brdf_unit"},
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

Conventions (written into every document as ``conventions``, and fixed by the schema): the
local frame has z = the surface normal, x = the tangent, y = the bitangent, and ``wi``, ``wo``
point away from the surface; ``alpha_x`` is the width along the tangent x *after* the
rotation; ``rotation`` is in radians, counter-clockwise from the tangent x about the normal z
(the BRDF is pi-periodic in it; written in (-pi/2, pi/2]); ``f0``, ``f90`` and
``diffuse_albedo`` are linear Rec.709 (sRGB primaries, no transfer curve); BRDF values are
in 1/sr, not multiplied by cos theta. Documents of ``microfit.fit/1`` written before the
``conventions`` field existed follow the same conventions and are read as well.

:func:`read_fit_document` trusts nothing it reads: a size limit on the file, on every array
and on the nesting depth, strict JSON (no ``NaN``/``Infinity``, no duplicate keys; the reader
it shares with the maps document, :mod:`microfit.io.strict_json`), the schema, then the
values (bounds, shapes, finite numbers, the model's parameter names, derived entries
consistent with their source, a square covariance over free entries). Every error is a
:class:`FitDocumentError` naming the file and the JSON path, e.g.
``fit.json: parameters.f0.value[1]: 5.0 outside [0, 1]``. The maps folder's ``maps.json``
has its own reader, :mod:`microfit.io.maps_json` (its names re-exported here).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ..params import SPECS
from .atomic import atomic_write
from .maps_json import MAPS_FORMAT as MAPS_FORMAT  # the maps document's reader, re-exported
from .maps_json import MAX_MAP_SIDE as MAX_MAP_SIDE
from .maps_json import read_maps_document as read_maps_document
from .maps_json import validate_maps_document as validate_maps_document
from .strict_json import MAX_ARRAY_LENGTH as MAX_ARRAY_LENGTH  # the strict reader, re-exported
from .strict_json import MAX_CHANNELS as MAX_CHANNELS
from .strict_json import MAX_DEPTH as MAX_DEPTH
from .strict_json import MAX_DOCUMENT_BYTES as MAX_DOCUMENT_BYTES
from .strict_json import FitDocumentError as FitDocumentError
from .strict_json import check_structure, json_path, read_strict_json

__all__ = [
    "CONVENTIONS",
    "FitDocumentError",
    "MAX_ARRAY_LENGTH",
    "MAX_DEPTH",
    "MAX_DOCUMENT_BYTES",
    "READABLE_SCHEMAS",
    "SCHEMA",
    "SCHEMA_PATH",
    "fit_document_text",
    "json_safe",
    "MAPS_FORMAT",
    "MAX_MAP_SIDE",
    "read_fit_document",
    "read_maps_document",
    "validate_fit_document",
    "validate_maps_document",
    "write_fit_document",
]

SCHEMA = "microfit.fit/1"
#: Schema tags the reader accepts.
READABLE_SCHEMAS = ("microfit.fit/1",)
SCHEMA_PATH = Path(__file__).with_name("fit.schema.json")

#: The conventions every document states (the schema fixes each value).
CONVENTIONS = {
    "frame": "z = surface normal, x = tangent, y = bitangent; wi and wo point away from the "
             "surface",
    "alpha_x_axis": "tangent x after rotation",
    "rotation_unit": "radians",
    "rotation_sense": "counter-clockwise from the tangent x about the normal z",
    "colour_space": "linear Rec.709",
    "colour_parameters": ["f0", "f90", "diffuse_albedo"],
    "brdf_unit": "1/sr",
}

#: Relative tolerance of a derived entry against its source (written from one float64).
_DERIVED_RTOL = 1e-9


# ---------------------------------------------------------------------- writing
def json_safe(value):
    """``value`` made JSON-safe: numpy to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def fit_document_text(doc):
    """The JSON text of the document ``doc`` (numpy values converted, non-finite as null)."""
    return json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n"


def write_fit_document(doc, path, *, force=False):
    """Write the document ``doc`` to ``path`` atomically; never overwrites unless ``force``."""
    atomic_write(path, fit_document_text(doc), force=force)


# ---------------------------------------------------------------------- reading
def _schema_error(doc, source):
    """The first JSON Schema violation of ``doc`` (best match), as a FitDocumentError."""
    import jsonschema

    schema = json.loads(SCHEMA_PATH.read_text())
    validator = jsonschema.Draft202012Validator(schema)
    error = jsonschema.exceptions.best_match(validator.iter_errors(doc))
    if error is None:
        return None
    where = json_path(error.absolute_path)
    if error.validator in ("required", "additionalProperties", "propertyNames", "const",
                           "enum"):
        message = error.message if len(error.message) <= 200 else error.message[:197] + "..."
        return FitDocumentError(source, where, message)
    instance = error.instance
    if isinstance(instance, (dict, list)):
        kind = "object" if isinstance(instance, dict) else "list"
        shown = f"{kind} of {len(instance)} entr{'y' if len(instance) == 1 else 'ies'}"
    else:
        shown = json.dumps(instance)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
    rule = json.dumps(error.validator_value)
    rule = rule if len(rule) <= 60 else rule[:57] + "..."
    return FitDocumentError(source, where,
                            f"{shown} does not match the schema ({error.validator}: {rule})")


def _expected_names(model):
    """The parameter entries of a document of ``model``: (free or fixed, derived)."""
    names = list(model.param_names)
    derived = ["roughness_x", "roughness_y"] if model.anisotropic else \
        ["alpha_x", "alpha_y", "roughness"]
    return names, derived


def _derived_value(model, name, params):
    source = "alpha" + name[len("roughness"):] if name.startswith("roughness") else "alpha"
    a = params[source]["value"]
    if a is None or not name.startswith("roughness") or model.roughness_convention == "linear":
        return source, a
    return source, math.sqrt(a)


def _check_values(doc, source, finite=False):
    """The checks the schema cannot make: bounds, shapes, names, consistency; with
    ``finite``, no parameter value may be ``null`` (a non-finite number when written)."""
    from ..model import Model

    try:
        model = Model(**doc["model"])
    except ValueError as err:
        raise FitDocumentError(source, "model", str(err)) from None
    channels = doc["data"]["channels"]
    n_channels = len(channels)
    if n_channels > MAX_CHANNELS:
        raise FitDocumentError(source, "data.channels", f"{n_channels} channels (at most "
                               f"{MAX_CHANNELS})")
    params = doc["parameters"]
    required, derived = _expected_names(model)
    allowed = set(required) | set(derived) | set(model.optional_param_names)
    for name in required + derived:
        if name not in params:
            raise FitDocumentError(source, "parameters", f"{name!r} missing (a {model!r} has "
                                   "parameters " + ", ".join(required + derived) + ")")
    for name in params:
        if name not in allowed:
            raise FitDocumentError(source, f"parameters.{name}", f"not a parameter of {model!r}")
    for name, entry in params.items():
        base = "alpha" + name[len("roughness"):] if name.startswith("roughness") else name
        spec = SPECS[base]
        lower, upper = spec.lower, spec.upper
        if name.startswith("roughness") and model.roughness_convention == "squared":
            lower, upper = math.sqrt(lower), math.sqrt(upper)
        for key in ("value", "stderr"):
            value = entry[key]
            values = value if isinstance(value, list) else [value]
            if spec.colour and len(values) != n_channels:
                raise FitDocumentError(source, f"parameters.{name}.{key}",
                                       f"{len(values)} entries for {n_channels} channels "
                                       f"({', '.join(channels)})")
            for i, v in enumerate(values):
                at = f"parameters.{name}.{key}" + (f"[{i}]" if spec.colour else "")
                if v is None:
                    if finite and key == "value":
                        raise FitDocumentError(source, at, "null is not a number (the fit "
                                               "wrote a non-finite value here)")
                    continue
                if key == "stderr" and v < 0:
                    raise FitDocumentError(source, at, f"{v!r} is negative")
                if key == "value" and not lower <= v <= upper:
                    raise FitDocumentError(source, at, f"{v!r} outside [{lower:g}, {upper:g}]")
        for bound, expected in (("lower", spec.lower), ("upper", spec.upper)):
            if bound in entry and not name.startswith("roughness") and entry[bound] != expected:
                raise FitDocumentError(source, f"parameters.{name}.{bound}",
                                       f"{entry[bound]!r}, but {name}'s {bound} bound is "
                                       f"{expected!r}")
        if "posterior" in entry:
            for stat, value in entry["posterior"].items():
                n = len(value) if isinstance(value, list) else None
                if (n is None) == spec.colour or (spec.colour and n != n_channels):
                    raise FitDocumentError(source, f"parameters.{name}.posterior.{stat}",
                                           f"shape does not match {name}'s value")
    for name in derived:
        src, expected = _derived_value(model, name, params)
        got = params[name]["value"]
        if expected is None or got is None:
            if (expected is None) != (got is None):
                raise FitDocumentError(source, f"parameters.{name}.value",
                                       f"{got!r}, but {src} is {params[src]['value']!r}")
            continue
        if not math.isclose(got, expected, rel_tol=_DERIVED_RTOL, abs_tol=1e-300):
            rule = (f" ({model.roughness_convention} roughness convention)"
                    if name.startswith("roughness") else " (an isotropic model's axes equal it)")
            raise FitDocumentError(source, f"parameters.{name}.value",
                                   f"{got!r} disagrees with {src} = {params[src]['value']!r}"
                                   + rule)
    _check_covariance(doc, source, required, params, n_channels)
    fit = doc["fit"]
    if fit["steps"] < 0:
        raise FitDocumentError(source, "fit.steps", f"{fit['steps']} is negative")
    rms = fit["residual_rms"]
    if rms is not None and rms < 0:
        raise FitDocumentError(source, "fit.residual_rms", f"{rms!r} is negative")


def _check_covariance(doc, source, required, params, n_channels):
    """Names: unique labels of free entries; matrix (and correlation): square over them."""
    labels = []
    for name in required:
        if params[name]["fixed"]:
            continue
        labels += [f"{name}[{i}]" for i in range(n_channels)] if SPECS[name].colour else [name]
    cov = doc["covariance"]
    names = cov["names"]
    if len(set(names)) != len(names):
        raise FitDocumentError(source, "covariance.names", "a name appears twice")
    for i, label in enumerate(names):
        if label not in labels:
            raise FitDocumentError(source, f"covariance.names[{i}]",
                                   f"{label!r} is not a free parameter entry (free: "
                                   + (", ".join(labels) or "none") + ")")
    for key in ("matrix", "correlation"):
        if key not in cov:
            continue
        rows = cov[key]
        if len(rows) != len(names):
            raise FitDocumentError(source, f"covariance.{key}", f"{len(rows)} rows for "
                                   f"{len(names)} names")
        for i, row in enumerate(rows):
            if len(row) != len(names):
                raise FitDocumentError(source, f"covariance.{key}[{i}]", f"{len(row)} entries "
                                       f"for {len(names)} names")
        for i in range(len(names)):
            diagonal = rows[i][i]
            if key == "matrix" and diagonal is not None and diagonal < 0:
                raise FitDocumentError(source, f"covariance.matrix[{i}][{i}]",
                                       f"variance {diagonal!r} is negative")


def validate_fit_document(doc, source="<document>", *, finite=False):
    """Check a parsed document (see the module notes); returns it unchanged.

    ``finite``: refuse a ``null`` parameter value too (what a renderer export or a preview
    needs; :func:`microfit.load_fit` reads one back as NaN).

    Raises
    ------
    FitDocumentError
        Naming ``source`` and the JSON path of the first problem found.
    """
    check_structure(doc, source)
    if not isinstance(doc, dict):
        raise FitDocumentError(source, "", f"a JSON {type(doc).__name__}, not an object")
    if doc.get("schema") not in READABLE_SCHEMAS:
        found = doc.get("schema")
        shown = json.dumps(found) if isinstance(found, (str, int, float, bool, type(None))) \
            else type(found).__name__
        raise FitDocumentError(source, "schema", f"{shown[:60]}: not a {SCHEMA} document "
                               f"(readable: {', '.join(READABLE_SCHEMAS)})")
    error = _schema_error(doc, source)
    if error is not None:
        raise error
    _check_values(doc, source, finite)
    return doc


def read_fit_document(path, *, finite=False):
    """The validated ``microfit.fit/1`` document at ``path``, as a dict.

    Parameters
    ----------
    path : str or os.PathLike
    finite : bool
        Refuse a ``null`` parameter value (``parameters.NAME.value``): for a consumer that
        needs numbers (an export, a preview). Without it ``null`` stays ``None``.

    Returns
    -------
    dict
        The document as parsed (``null`` stays ``None``).

    Raises
    ------
    FitDocumentError
        The file is too large, not UTF-8, not strict JSON or not a valid document (see the
        module notes); the message names the file and the JSON path.
    OSError
        The file cannot be read (missing, a folder, a FIFO or device:
        :func:`microfit.io.inputs.read_input`).
    """
    source = os.fspath(path)
    return validate_fit_document(read_strict_json(path, source), source, finite=finite)
