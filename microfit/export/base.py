"""What every target shares: the unsupported-combination and maps errors, roughness axes,
normal-incidence reflectance, and the edge tint of the fitted Fresnel curve.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel
from .. import roughness as _roughness

__all__ = ["Plan", "UnsupportedExport", "ExportValueError", "MapsExportError", "Range",
           "check_values", "ETA_MAX", "F0_ETA_MAX", "param_ranges", "conductor_from_f0_tint",
           "disney_axes", "axes", "reflectance", "f0_f90", "edge_tint", "rgb", "channels",
           "target_dict"]

#: The angle of Hoffman's F82-tint model (OpenPBR, Blender's Principled metals): 82 degrees.
F82_COS = math.cos(math.radians(82.0))


class UnsupportedExport(ValueError):
    """A fit the target cannot represent (without ``--refit``); the message is one line."""


class MapsExportError(ValueError):
    """A maps folder that cannot be exported; the message is one line naming the file."""


class ExportValueError(UnsupportedExport):
    """A value bound for a renderer file that is not finite or outside the target's documented
    range; the message is one line naming the target and the parameter."""


#: No exported index of refraction (a dielectric's ``ior``, a conductor's ``eta``) exceeds this:
#: an ``eta`` from a Schlick F0 near 1 diverges (``(1 + sqrt F0) / (1 - sqrt F0)``: 3994.5 for
#: F0 = 0.999), and viewers clamp large values. Conversions stay below it by construction.
ETA_MAX = 10.0
#: The largest dielectric F0 a conversion carries in an index (``ior <= ETA_MAX`` after
#: rounding; ``(9/11)^2 = 0.669``); the rest goes to the target's specular colour.
F0_ETA_MAX = float(((ETA_MAX - 1.0) / (ETA_MAX + 1.0)) ** 2) * (1.0 - 1e-9)


class Range(NamedTuple):
    """A target's documented range of one exported value (closed interval; ``inf`` allowed).

    Attributes
    ----------
    low, high : float
    source : str
        Where the range is documented (for the error message and the fidelity report).
    """

    low: float
    high: float
    source: str = ""

    def text(self):
        return f"[{self.low:g}, {self.high:g}]"


def check_values(target, values, ranges, *, where=None):
    """Refuse values that a renderer file must not hold: every value of ``values`` that has a
    range in ``ranges`` must be finite and inside it (per element: colours, per-texel maps).

    Runs on the host, once, at the edge (after the conversion, before anything is written).

    Parameters
    ----------
    target : str
        The target's name (for the message).
    values : dict
        Exported value name -> scalar or array.
    ranges : dict
        Exported value name -> :class:`Range`; values without a range are only checked finite.
    where : callable, optional
        ``where(name, flat_index) -> str``, e.g. ``" at row 3, column 7"`` for maps.

    Raises
    ------
    ExportValueError
        One line: the target, the parameter, the first offending value and the range.
    """
    for name, value in values.items():
        arr = np.asarray(value, dtype=np.float64)
        rng = ranges.get(name, Range(-math.inf, math.inf))
        bad = ~np.isfinite(arr) | (arr < rng.low) | (arr > rng.high)
        if not bad.any():
            continue
        flat = int(np.flatnonzero(bad.ravel())[0])
        got = float(arr.ravel()[flat])
        at = where(name, flat) if where is not None and arr.ndim else ""
        count = f" ({int(bad.sum())} of {arr.size} values)" if arr.size > 1 else ""
        what = "not finite" if not math.isfinite(got) else f"outside {rng.text()}"
        source = f" ({rng.source})" if rng.source else ""
        raise ExportValueError(f"{target}: {name} = {got:g}{at} is {what}{source}{count}; "
                               "nothing written")


def param_ranges(names) -> dict:
    """Ranges of microfit parameters (:data:`microfit.params.SPECS`' bounds; ``rotation`` is
    pi-periodic and only checked finite), for :func:`check_values` on a fit or maps."""
    from ..params import SPECS

    return {n: Range(SPECS[n].lower, SPECS[n].upper, "microfit's bounds")
            for n in names if n in SPECS and n != "rotation"}


def conductor_from_f0_tint(f0, g):
    """A conductor's complex index ``(eta, k)`` from its normal-incidence reflectance ``r``
    and edge tint ``g`` (Gulbrandsen 2014, "Artist Friendly Metallic Fresnel", JCGT 3(4),
    eqs. 5-6): ``n = g (1 - r)/(1 + r) + (1 - g)(1 + sqrt r)/(1 - sqrt r)``,
    ``k = sqrt((r (n + 1)^2 - (n - 1)^2) / (1 - r))``. ``g = 0`` is the dielectric of the same
    F0 (``k = 0``); ``g = 1`` the smallest ``n``. ``r`` must be below 1."""
    r = jnp.asarray(f0)
    s = jnp.sqrt(r)
    n = g * (1.0 - r) / (1.0 + r) + (1.0 - g) * (1.0 + s) / (1.0 - s)
    k2 = (r * (n + 1.0) ** 2 - (n - 1.0) ** 2) / (1.0 - r)
    return n, jnp.sqrt(jnp.maximum(k2, 0.0))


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


def disney_axes(ax, ay, rotation):
    """``(roughness, anisotropic, rotation)`` of Burley's parametrisation (Blender's and
    Mitsuba's ``principled``) for GGX widths ``(ax, ay)`` along the tangent turned by
    ``rotation`` (:func:`microfit.roughness.alpha_to_disney`: ``alpha_x = r^2 / aspect``
    along the tangent, ``aspect = sqrt(1 - 0.9 a)``; Burley 2012). Burley's lobe is wider
    along its tangent only, so where ``ay > ax`` the axes are swapped and a quarter turn
    added; ``a`` reaches 1 at ``alpha_x / alpha_y = 10``, a stronger anisotropy is clamped.
    """
    swap = ay > ax
    at, ab = jnp.where(swap, ay, ax), jnp.where(swap, ax, ay)
    r, a = _roughness.alpha_to_disney(at, ab)
    return r, jnp.minimum(a, 1.0), rotation + jnp.where(swap, 0.5 * math.pi, 0.0)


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
