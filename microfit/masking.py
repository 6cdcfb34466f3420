"""Smith masking-shadowing functions ``G(wi, wo)`` for microfacet reflection.

For reflection about the half vector the microfacet side conditions ``chi+(w.m)`` always hold
(``wi.h = wo.h >= 0``), so every function here depends on the two directions only through
their elevations and azimuths. Directions are unit vectors in the local frame, with
``cos(theta) > 0`` (the model masks directions below the horizon).

References
----------
E. Heitz, "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", JCGT 3(2),
2014: separable form eq. 98, height-correlated form eq. 99.
C. Schlick, "An Inexpensive BRDF Model for Physically-based Rendering", Computer Graphics
Forum 13(3), 1994.
B. Karis, "Real Shading in Unreal Engine 4", SIGGRAPH 2013 course notes (``k = (r+1)^2/8`` for
direct lighting, ``k = alpha/2 = r^2/2`` for image-based lighting, ``r`` perceptual roughness).
"""

from __future__ import annotations


from . import ndf as _ndf
from ._numerics import clamp_cos
from .frames import components
from .choices import MASKINGS as MASKINGS  # the valid names (one home, import-free)

__all__ = [
    "MASKINGS",
    "G_smith_separable",
    "G_smith_correlated",
    "G1_schlick",
    "schlick_k",
    "G_schlick",
]


def G_smith_separable(wi, wo, alpha_x, alpha_y=None, *, ndf="ggx"):
    """Separable Smith ``G1(wi) G1(wo)`` with the exact Lambda (Heitz 2014 eq. 98)."""
    return _ndf.G1(wi, alpha_x, alpha_y, ndf=ndf) * _ndf.G1(wo, alpha_x, alpha_y, ndf=ndf)


def G_smith_correlated(wi, wo, alpha_x, alpha_y=None, *, ndf="ggx"):
    """Height-correlated Smith ``1 / (1 + Lambda(wi) + Lambda(wo))`` (Heitz 2014 eq. 99)."""
    lam_i = _ndf.Lambda(wi, alpha_x, alpha_y, ndf=ndf)
    lam_o = _ndf.Lambda(wo, alpha_x, alpha_y, ndf=ndf)
    return 1.0 / (1.0 + lam_i + lam_o)


def schlick_k(roughness, lighting="direct"):
    """Schlick-GGX ``k`` from perceptual roughness ``r`` (Karis 2013).

    ``lighting="direct"``: ``k = (r + 1)^2 / 8``; ``lighting="ibl"``: ``k = r^2 / 2``.
    """
    if lighting == "direct":
        return (roughness + 1.0) ** 2 / 8.0
    if lighting == "ibl":
        return roughness * roughness / 2.0
    raise ValueError(f"unknown lighting {lighting!r}; valid: 'direct', 'ibl'")


def G1_schlick(cos_theta, k):
    """Schlick's ``G1 = NdotV / (NdotV (1 - k) + k)`` (Schlick 1994, eq. 19)."""
    c = clamp_cos(cos_theta)
    return c / (c * (1.0 - k) + k)


def G_schlick(wi, wo, k):
    """Separable Smith-Schlick ``G1(wi) G1(wo)`` for a given ``k`` (see :func:`schlick_k`)."""
    return G1_schlick(components(wi)[2], k) * G1_schlick(components(wo)[2], k)
