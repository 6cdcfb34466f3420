"""Fresnel reflectance: Schlick's approximation, exact dielectric, exact conductor.

``cos_theta`` is the cosine between the incident direction and the microfacet normal
(``wi . h``); colour arguments broadcast against it, so ``cos_theta[..., None]`` with an
RGB ``f0`` of shape ``(3,)`` gives ``(..., 3)``. Colours are linear RGB.

References
----------
C. Schlick, "An Inexpensive BRDF Model for Physically-based Rendering", CGF 13(3), 1994.
B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007, eq. 22.
M. Born, E. Wolf, *Principles of Optics*, 7th ed., sec. 14.4 (absorbing media);
the real-arithmetic form of the conductor Fresnel follows S. Lagarde, "Memo on Fresnel
equations", 2013, as used in Mitsuba 3 (``fresnel_conductor``).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._numerics import safe_div, safe_sqrt
from .choices import FRESNELS as FRESNELS  # the valid names (one home, import-free)

__all__ = [
    "FRESNELS",
    "schlick",
    "dielectric",
    "conductor",
    "f0_from_ior",
    "ior_from_f0",
    "f0_from_conductor",
    "evaluate",
]


def schlick(cos_theta, f0, f90=1.0):
    """Schlick's approximation ``F0 + (F90 - F0) (1 - cos)^5`` (Schlick 1994, eq. 15)."""
    c = jnp.clip(cos_theta, 0.0, 1.0)
    one_minus = 1.0 - c
    w2 = one_minus * one_minus
    w5 = w2 * w2 * one_minus
    return f0 + (f90 - f0) * w5


def dielectric(cos_theta, eta):
    """Unpolarised Fresnel reflectance of a dielectric interface (Walter 2007, eq. 22).

    ``eta`` is the relative index ``n_t / n_i``. Total internal reflection (possible for
    ``eta < 1``) gives 1.
    """
    c = jnp.clip(cos_theta, 0.0, 1.0)
    g2 = eta * eta - 1.0 + c * c
    tir = g2 <= 0
    g = safe_sqrt(g2)
    a = g - c
    b = g + c
    # b > 0 wherever not TIR, since g > 0 there.
    b_safe = jnp.where(tir, 1.0, b)
    r1 = (a / b_safe) ** 2
    num = c * b - 1.0
    den = c * a + 1.0
    r2 = safe_div(num, den) ** 2
    return jnp.where(tir, 1.0, 0.5 * r1 * (1.0 + r2))


def conductor(cos_theta, eta, k):
    """Unpolarised Fresnel reflectance of a conductor with complex IOR ``eta + i k``.

    Exact for an interface from a medium of index 1 (Born & Wolf sec. 14.4), in the
    real-arithmetic form (Lagarde 2013): with ``t0 = eta^2 - k^2 - sin^2``,
    ``a^2 + b^2 = sqrt(t0^2 + 4 eta^2 k^2)`` and ``a = sqrt((a^2 + b^2 + t0) / 2)``,
    ``Rs = (a^2+b^2 - 2 a cos + cos^2) / (a^2+b^2 + 2 a cos + cos^2)`` and
    ``Rp = Rs (cos^2 (a^2+b^2) - 2 a cos sin^2 + sin^4) / (cos^2 (a^2+b^2) + 2 a cos sin^2 + sin^4)``.
    """
    c = jnp.clip(cos_theta, 0.0, 1.0)
    c2 = c * c
    s2 = 1.0 - c2
    eta2 = eta * eta
    k2 = k * k
    t0 = eta2 - k2 - s2
    a2b2 = safe_sqrt(t0 * t0 + 4.0 * eta2 * k2)
    a = safe_sqrt(0.5 * (a2b2 + t0))
    t1 = a2b2 + c2
    t2 = 2.0 * a * c
    rs = safe_div(t1 - t2, t1 + t2, fill=1.0)
    t3 = c2 * a2b2 + s2 * s2
    t4 = t2 * s2
    rp = rs * safe_div(t3 - t4, t3 + t4, fill=1.0)
    return 0.5 * (rs + rp)


def f0_from_ior(eta):
    """Normal-incidence reflectance of a dielectric: ``((eta - 1) / (eta + 1))^2``."""
    return ((eta - 1.0) / (eta + 1.0)) ** 2


def ior_from_f0(f0):
    """Inverse of :func:`f0_from_ior` for ``eta >= 1``: ``(1 + sqrt F0) / (1 - sqrt F0)``."""
    s = jnp.sqrt(f0)
    return (1.0 + s) / (1.0 - s)


def f0_from_conductor(eta, k):
    """Normal-incidence reflectance of a conductor: ``((n-1)^2 + k^2) / ((n+1)^2 + k^2)``."""
    return ((eta - 1.0) ** 2 + k * k) / ((eta + 1.0) ** 2 + k * k)


def evaluate(kind, cos_theta, params):
    """The Fresnel term ``kind`` (one of :data:`FRESNELS`) with its parameters from a dict.

    ``params`` holds ``f0`` (and optionally ``f90``) for ``"schlick"``, ``eta`` and ``k`` for
    ``"conductor"``, ``eta`` for ``"dielectric"``: the names of :class:`microfit.Model`.
    """
    if kind == "schlick":
        return schlick(cos_theta, params["f0"], params.get("f90", 1.0))
    if kind == "conductor":
        return conductor(cos_theta, params["eta"], params["k"])
    if kind == "dielectric":
        return dielectric(cos_theta, params["eta"])
    raise ValueError(f"unknown fresnel {kind!r}; valid: {', '.join(map(repr, FRESNELS))}")
