"""Parameter specifications: names, shapes, bounds.

A model's parameters are a plain ``dict`` pytree of JAX arrays, keyed by the names below.
Scalars are 0-d arrays; colours are 1-d arrays of one entry per channel (1 for monochrome,
3 for linear RGB). Which names a model has depends only on its static configuration (see
:meth:`microfit.Model.param_names`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

__all__ = ["ParamSpec", "SPECS", "Label", "parse_label"]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its name, whether it has one value per colour channel, its bounds."""

    name: str
    colour: bool
    lower: float
    upper: float
    doc: str


SPECS = {
    spec.name: spec
    for spec in (
        ParamSpec("alpha", False, 1e-4, 1.0, "isotropic GGX/Beckmann width (not perceptual)"),
        ParamSpec("alpha_x", False, 1e-4, 1.0, "width along the (rotated) tangent"),
        ParamSpec("alpha_y", False, 1e-4, 1.0, "width along the (rotated) bitangent"),
        ParamSpec(
            "rotation",
            False,
            -0.5 * math.pi,
            0.5 * math.pi,
            "angle of the anisotropy tangent from the frame's x axis, radians, CCW",
        ),
        ParamSpec("f0", True, 0.0, 1.0, "Schlick normal-incidence reflectance, linear RGB"),
        ParamSpec("f90", True, 0.0, 1.0, "Schlick grazing reflectance (optional; default 1)"),
        ParamSpec("eta", True, 1e-3, 10.0, "real part of the relative IOR"),
        ParamSpec("k", True, 0.0, 20.0, "imaginary part of the conductor IOR"),
        ParamSpec("diffuse_albedo", True, 0.0, 1.0, "Lambertian albedo, linear RGB"),
    )
}


# ---------------------------------------------------------------------- transforms
# The solver works on unconstrained reals z; bounds are enforced by the smooth, periodic map
# of MINUIT (F. James, "MINUIT Function Minimization and Error Analysis", CERN D506, sec. 1.3):
#   s = (sin(z) + 1) / 2 in [0, 1], then
#   widths and IOR parts (alpha*, eta, k): log scale, p = lo * (hi/lo) ** s (k: lo = 1e-4);
#   unit-interval colours (f0, f90, diffuse_albedo): p = lo + (hi - lo) s;
#   rotation: identity (the BRDF is pi-periodic in it; results are wrapped afterwards).
# Unlike a logistic map, a value on a bound is reached at a finite z (where dp/dz = 0), so a
# fit whose optimum lies on a bound (gold's red F0 = 1) converges in a few steps instead of
# walking z towards infinity; such parameters are reported as "at bound".

_LOG_SCALED = ("alpha", "alpha_x", "alpha_y", "eta", "k")


def _log_bounds(name):
    spec = SPECS[name]
    lo = max(spec.lower, 1e-4)
    return math.log(lo), math.log(spec.upper)


def _unit(name, value, xp):
    spec = SPECS[name]
    if name in _LOG_SCALED:
        llo, lhi = _log_bounds(name)
        return (xp.log(value) - llo) / (lhi - llo)
    return (xp.asarray(value) - spec.lower) / (spec.upper - spec.lower)


def to_unconstrained(name, value, xp=None):
    """Map a parameter value (inside its bounds) to the solver's unconstrained variable."""
    import jax.numpy as jnp

    xp = jnp if xp is None else xp
    if name == "rotation":
        return xp.asarray(value)
    s = xp.clip(_unit(name, value, xp), 0.0, 1.0)
    return xp.arcsin(2.0 * s - 1.0)


def from_unconstrained(name, z):
    """Inverse of :func:`to_unconstrained` (differentiable; used inside the solver)."""
    import jax.numpy as jnp

    if name == "rotation":
        return z
    spec = SPECS[name]
    s = 0.5 * (jnp.sin(z) + 1.0)
    if name in _LOG_SCALED:
        llo, lhi = _log_bounds(name)
        return jnp.exp(llo + (lhi - llo) * s)
    return spec.lower + (spec.upper - spec.lower) * s


def d_from_unconstrained(name, z):
    """Derivative ``dp/dz`` of :func:`from_unconstrained` (for the delta method)."""
    import jax.numpy as jnp

    if name == "rotation":
        return jnp.ones_like(z)
    spec = SPECS[name]
    ds = 0.5 * jnp.cos(z)
    if name in _LOG_SCALED:
        llo, lhi = _log_bounds(name)
        return from_unconstrained(name, z) * (lhi - llo) * ds
    return (spec.upper - spec.lower) * ds


def at_bound(name, z, tol=1e-3):
    """Whether the unconstrained ``z`` sits on a bound (``|cos z| < tol``)."""
    import numpy as np

    if name == "rotation":
        return np.zeros(np.shape(z), dtype=bool)
    return np.abs(np.cos(np.asarray(z))) < tol


class Label(NamedTuple):
    """One entry of a parameter vector: the parameter and, for a colour, its channel index
    (``str(Label("f0", 1))`` is ``"f0[1]"``, the form results and JSON documents carry)."""

    name: str
    index: int | None = None

    def __str__(self):
        return self.name if self.index is None else f"{self.name}[{self.index}]"

    @property
    def position(self):
        """The entry's index in its parameter's values (0 for a scalar)."""
        return 0 if self.index is None else self.index


def parse_label(text):
    """The :class:`Label` of an entry label such as ``"alpha"`` or ``"f0[2]"`` (the one
    parser of the form)."""
    name, _, idx = str(text).partition("[")
    return Label(name, int(idx[:-1]) if idx else None)
