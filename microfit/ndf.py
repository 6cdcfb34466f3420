"""Microfacet normal distributions: GGX (Trowbridge-Reitz) and Beckmann.

Every function broadcasts over leading axes. Directions and normals are unit vectors in the
local frame (last axis of size 3, z = normal), or tuples ``(x, y, z)`` of component arrays. Roughness ``alpha_x`` acts along the tangent
x, ``alpha_y`` along y; pass ``alpha_y=None`` for the isotropic form, which then contains no
anisotropic terms at all (the choice is static, made when the function is traced).

``D(m)`` is normalised so that the integral of ``D(m) cos(theta_m)`` over the hemisphere is 1;
``Lambda(w)`` is Smith's auxiliary function and ``G1(w) = 1 / (1 + Lambda(w))``.

References
----------
B. Walter, S. Marschner, H. Li, K. Torrance, "Microfacet Models for Refraction through Rough
Surfaces", EGSR 2007 (GGX: eqs. 33-34; Beckmann: eqs. 25-27).
E. Heitz, "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", JCGT 3(2),
2014 (anisotropic forms: sec. 5.2, eqs. 72, 80, 86).
T. S. Trowbridge, K. P. Reitz, "Average irregularity representation of a rough surface for
ray reflection", JOSA 65(5), 1975.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax.scipy.special import erfc

from ._numerics import COS_MIN, clamp_alpha, clamp_cos
from .frames import components
from .choices import NDFS as NDFS  # the valid names (one home, import-free)

__all__ = [
    "NDFS",
    "D",
    "Lambda",
    "G1",
    "D_ggx",
    "Lambda_ggx",
    "D_beckmann",
    "Lambda_beckmann",
    "Lambda_beckmann_walter",
    "projected_alpha_sq_tan_sq",
]


_INV_SQRT_PI = 1.0 / math.sqrt(math.pi)

#: Beckmann ``a = 1 / (alpha tan(theta))`` is capped here: ``Lambda(26) ~ exp(-676)`` is far
#: below the float64 resolution of ``1 + Lambda``, and the cap keeps ``1/sqrt(t)`` finite.
_BECKMANN_A_MAX = 26.0


def _slope_terms(m, alpha_x, alpha_y):
    """``(sum of squared scaled slopes * cos^2, cos^2)`` of a normal ``m``.

    Returns ``q = mx^2/ax^2 + my^2/ay^2`` and ``c2 = mz^2``, so that
    ``tan^2(theta_m) * (cos^2(phi)/ax^2 + sin^2(phi)/ay^2) = q / c2``.
    """
    mx, my, mz = components(m)
    # Scale the components first (mx / ax, not mx^2 / ax^2): the derivative of the latter
    # carries (ax^2)^-2 ~ 1e24 at alpha = ALPHA_MIN, which overflows float32 before it meets
    # mx^2 = 0 at the peak (inf * 0 = NaN in the gradient).
    ax = clamp_alpha(alpha_x)
    if alpha_y is None:
        ux, uy = mx / ax, my / ax
        axy = ax * ax
    else:
        ay = clamp_alpha(alpha_y)
        ux, uy = mx / ax, my / ay
        axy = ax * ay
    return ux * ux + uy * uy, mz * mz, axy, mz


def D_ggx(m, alpha_x, alpha_y=None):
    """GGX / Trowbridge-Reitz NDF (Walter 2007 eq. 33; Heitz 2014 eq. 85 anisotropic).

    ``D(m) = 1 / (pi ax ay cos^4(theta_m) (1 + tan^2(theta_m)(cos^2 phi/ax^2 + sin^2 phi/ay^2))^2)``,
    written as ``1 / (pi ax ay (mx^2/ax^2 + my^2/ay^2 + mz^2)^2)``, which needs no tangent.
    Zero for ``m`` below the horizon.
    """
    q, c2, axy, mz = _slope_terms(m, alpha_x, alpha_y)
    s = q + c2
    return jnp.where(mz > 0, 1.0 / (math.pi * axy * s * s), 0.0)


def D_beckmann(m, alpha_x, alpha_y=None):
    """Beckmann NDF (Walter 2007 eq. 25; Heitz 2014 eq. 83 anisotropic).

    ``D(m) = exp(-tan^2(theta_m)(cos^2 phi/ax^2 + sin^2 phi/ay^2)) / (pi ax ay cos^4(theta_m))``.
    Zero for ``m`` below the horizon.
    """
    q, c2, axy, mz = _slope_terms(m, alpha_x, alpha_y)
    c2_safe = jnp.where(mz > 0, jnp.maximum(c2, COS_MIN * COS_MIN), 1.0)
    # exp(-tan^2 ...) / cos^4 as one exponential: written as a quotient, the derivative of
    # an underflowed numerator over a tiny denominator is 0 * (1/den^2 = inf) = NaN in
    # float32 near grazing half vectors at small alpha. log(cos^2) ~ 0 wherever D matters,
    # so no accuracy is lost.
    value = jnp.exp(-q / c2_safe - 2.0 * jnp.log(c2_safe)) / (math.pi * axy)
    return jnp.where(mz > 0, value, 0.0)


def projected_alpha_sq_tan_sq(w, alpha_x, alpha_y=None):
    """``t = alpha(phi)^2 tan^2(theta)`` of a direction (Heitz 2014 eq. 80).

    ``alpha(phi)^2 = ax^2 cos^2(phi) + ay^2 sin^2(phi)`` is the roughness projected on the
    direction's azimuth, so ``t = (ax^2 wx^2 + ay^2 wy^2) / wz^2``. ``wz`` is clamped to
    ``COS_MIN``: callers mask directions below the horizon.
    """
    wx, wy, wz = components(w)
    ax = clamp_alpha(alpha_x)
    if alpha_y is None:
        num = ax * ax * (wx * wx + wy * wy)
    else:
        ay = clamp_alpha(alpha_y)
        num = ax * ax * wx * wx + ay * ay * wy * wy
    cz = clamp_cos(wz)
    return num / (cz * cz)


def Lambda_ggx(w, alpha_x, alpha_y=None):
    """Smith Lambda of GGX (Walter 2007 eq. 34 rearranged; Heitz 2014 eq. 86).

    ``Lambda = (-1 + sqrt(1 + t)) / 2 = t / (2 (1 + sqrt(1 + t)))`` with
    ``t = alpha(phi)^2 tan^2(theta)``; the second form keeps full relative accuracy for small
    ``t`` (the first loses all of it in float32).
    """
    t = projected_alpha_sq_tan_sq(w, alpha_x, alpha_y)
    return t / (2.0 * (1.0 + jnp.sqrt(1.0 + t)))


def Lambda_beckmann(w, alpha_x, alpha_y=None):
    """Smith Lambda of Beckmann, exact erf form (Walter 2007 eq. 27 context; Heitz 2014 eq. 72).

    ``Lambda(a) = (erf(a) - 1) / 2 + exp(-a^2) / (2 a sqrt(pi))`` with
    ``a = 1 / (alpha(phi) tan(theta))``, evaluated as ``(exp(-a^2) / (a sqrt(pi)) - erfc(a)) / 2``.
    """
    t = projected_alpha_sq_tan_sq(w, alpha_x, alpha_y)
    t = jnp.maximum(t, 1.0 / (_BECKMANN_A_MAX * _BECKMANN_A_MAX))
    inv_a = jnp.sqrt(t)
    a = 1.0 / inv_a
    return 0.5 * (jnp.exp(-a * a) * inv_a * _INV_SQRT_PI - erfc(a))


def Lambda_beckmann_walter(w, alpha_x, alpha_y=None):
    """Walter's rational approximation of the Beckmann Lambda (Walter 2007 eq. 27).

    ``Lambda ~ (1 - 1.259 a + 0.396 a^2) / (3.535 a + 2.181 a^2)`` for ``a < 1.6``, else 0;
    relative error of ``G1`` below 0.35 % (Walter 2007). Not used by the models, which use
    :func:`Lambda_beckmann`; offered for comparison with renderers that use it.
    """
    t = projected_alpha_sq_tan_sq(w, alpha_x, alpha_y)
    a = 1.0 / jnp.sqrt(jnp.maximum(t, 1.0 / (_BECKMANN_A_MAX * _BECKMANN_A_MAX)))
    a_safe = jnp.minimum(a, 1.6)
    approx = (1.0 - 1.259 * a_safe + 0.396 * a_safe * a_safe) / (
        3.535 * a_safe + 2.181 * a_safe * a_safe
    )
    return jnp.where(a < 1.6, approx, 0.0)


_D = {"ggx": D_ggx, "beckmann": D_beckmann}
_LAMBDA = {"ggx": Lambda_ggx, "beckmann": Lambda_beckmann}


def check_ndf(ndf):
    if ndf not in NDFS:
        raise ValueError(f"unknown ndf {ndf!r}; valid: {', '.join(map(repr, NDFS))}")


def D(m, alpha_x, alpha_y=None, *, ndf="ggx"):
    """The NDF ``D(m)`` named by ``ndf`` (``"ggx"`` or ``"beckmann"``)."""
    check_ndf(ndf)
    return _D[ndf](m, alpha_x, alpha_y)


def Lambda(w, alpha_x, alpha_y=None, *, ndf="ggx"):
    """Smith's ``Lambda(w)`` of the NDF named by ``ndf``."""
    check_ndf(ndf)
    return _LAMBDA[ndf](w, alpha_x, alpha_y)


def G1(w, alpha_x, alpha_y=None, *, ndf="ggx"):
    """Smith masking ``G1(w) = 1 / (1 + Lambda(w))`` (Heitz 2014 eq. 43)."""
    return 1.0 / (1.0 + Lambda(w, alpha_x, alpha_y, ndf=ndf))
