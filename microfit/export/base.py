"""What every target shares: the unsupported-combination error, roughness axes, normal-incidence
reflectance, and the edge tint of the fitted Fresnel curve.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel

__all__ = ["Plan", "UnsupportedExport", "axes", "reflectance", "f0_f90", "edge_tint", "rgb",
           "channels", "target_dict"]

#: The angle of Hoffman's F82-tint model (OpenPBR, Blender's Principled metals): 82 degrees.
F82_COS = math.cos(math.radians(82.0))


class UnsupportedExport(ValueError):
    """A fit the target cannot represent (without ``--refit``); the message is one line."""


def channels(result) -> int:
    """The channel count of a fit (1 or 3 are exportable); colours may carry leading texel
    axes (``(..., C)``)."""
    n = 1
    for name in ("f0", "eta", "k", "diffuse_albedo", "f90"):
        if name in result.params:
            n = max(n, np.atleast_1d(result.params[name]).shape[-1])
    return n


def axes(model, p):
    """``(alpha_x, alpha_y, rotation)`` of a parameter dict (isotropic: ``alpha, alpha, 0``)."""
    if model.anisotropic:
        return p["alpha_x"], p["alpha_y"], p["rotation"]
    return p["alpha"], p["alpha"], jnp.zeros_like(p["alpha"])


def reflectance(model, p, cos_theta):
    """The fitted Fresnel curve ``F(cos_theta)`` per channel (``(C,)`` for a scalar cosine)."""
    return _fresnel.evaluate(model.fresnel, cos_theta, p)


def f0_f90(model, p):
    """Normal-incidence and grazing reflectance ``(F0, F90)`` of the fitted Fresnel term."""
    f0 = reflectance(model, p, jnp.asarray(1.0))
    f90 = p.get("f90", jnp.ones_like(f0)) if model.fresnel == "schlick" else jnp.ones_like(f0)
    return f0, f90 * jnp.ones_like(f0)


def edge_tint(model, p):
    """Hoffman's F82 tint of the fitted curve: ``F(82 deg) / Schlick(F0, 1)(82 deg)``.

    1 for a Schlick fit with ``F90 = 1`` (Schlick is then exactly the F82-tint model with a
    white tint). N. Hoffman, "Generalization of Adobe's Fresnel Model", 2023; OpenPBR v1.1,
    "metal" section.
    """
    f0, _ = f0_f90(model, p)
    schlick82 = _fresnel.schlick(jnp.asarray(F82_COS), f0, 1.0)
    return reflectance(model, p, jnp.asarray(F82_COS)) / schlick82


def rgb(value):
    """A colour of 1 or 3 channels as 3 channels (``jnp``)."""
    value = jnp.atleast_1d(jnp.asarray(value))
    return jnp.broadcast_to(value, (3,)) if value.shape[-1] == 1 else value


class Plan(NamedTuple):
    """A target's static decisions for one fit: its model and the choices made from the fit.

    Attributes
    ----------
    target : TargetModel
        The BRDF the target renders (for the fidelity statement and ``--refit``).
    choices : dict
        Decisions taken once on the host (e.g. ``{"metal": True}``); never traced.
    """

    target: object
    choices: dict


def target_dict(**values) -> dict:
    """A parameter dict for :meth:`microfit.Model.eval` without :meth:`Model.params`' range
    check (a target may hold values outside microfit's fitting bounds, e.g. ``eta = 78`` for
    a Schlick F0 of 0.95); colours as 1-d float64 arrays, scalars 0-d."""
    out = {}
    for name, value in values.items():
        arr = jnp.asarray(np.asarray(value, dtype=np.float64))
        out[name] = jnp.atleast_1d(arr) if name in _COLOURS else arr
    return out


_COLOURS = ("f0", "f90", "eta", "k", "diffuse_albedo")
