"""The derived roughness entries of a fit, in one place.

A result reports, besides the model's own parameters, ``alpha_x`` and ``alpha_y`` for an
isotropic model (equal to ``alpha``) and the perceptual roughness of every alpha
(``roughness``, or ``roughness_x``/``roughness_y`` when anisotropic) under the model's
``roughness_convention`` (:func:`microfit.roughness.alpha_to_roughness`).
"""

from __future__ import annotations


import numpy as np

from ..roughness import alpha_to_roughness

__all__ = ["derived_names", "derived_source", "derived_values", "add_derived"]


def derived_names(model):
    """The derived entries of ``model``'s results, in the order they are reported."""
    if model.anisotropic:
        return ("roughness_x", "roughness_y")
    return ("alpha_x", "alpha_y", "roughness")


def derived_source(model, name):
    """``(source parameter, roughness convention or None)`` of a derived ``name``, else
    ``None``. A convention of ``None`` means the entry equals its source."""
    if name not in derived_names(model):
        return None
    if name.startswith("roughness"):
        return ("alpha" + name[len("roughness"):]), model.roughness_convention
    return "alpha", None


def derived_values(model, name, source_values):
    """The derived entry ``name`` from (an array of) values of its source, as float64."""
    _, conv = derived_source(model, name)
    if conv is None:
        return np.asarray(source_values, dtype=np.float64)
    return np.asarray(alpha_to_roughness(np.asarray(source_values, np.float64), conv, xp=np),
                      dtype=np.float64)


def add_derived(model, params, stderr):
    """Add the derived entries to ``params`` and ``stderr`` (in place; standard errors by
    the delta method: ``d sqrt(alpha)/d alpha = 1 / (2 sqrt(alpha))`` for the squared
    convention). Scalars give floats; stacked ``(T,)`` arrays (a batch) give arrays."""
    for name in derived_names(model):
        src, conv = derived_source(model, name)
        a = params[src]
        if conv is None:
            params[name], stderr[name] = a, stderr[src]
            continue
        value = np.asarray(derived_values(model, name, a))
        with np.errstate(divide="ignore"):
            drda = 0.5 / np.sqrt(a) if conv == "squared" else np.ones_like(value)
        err = np.asarray(stderr[src] * drda)
        params[name], stderr[name] = (value, err) if value.ndim else (float(value), float(err))
