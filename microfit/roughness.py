"""Roughness conventions and anisotropy parameterisations.

microfit stores the GGX/Beckmann width ``alpha`` (``alpha_x`` along the tangent, ``alpha_y``
along the bitangent) and never perceptual roughness. This module converts from and to what
users bring. Every pair of functions is a round trip on its domain.

References
----------
B. Burley, "Physically-Based Shading at Disney", SIGGRAPH 2012 course notes, sec. 5.4
(``alpha = r^2``; ``aspect = sqrt(1 - 0.9 anisotropic)``, ``ax = alpha / aspect``,
``ay = alpha * aspect``).
Khronos, ``KHR_materials_anisotropy`` glTF extension (``at = mix(ab, 1, strength^2)``,
``ab = r^2``, ``anisotropyRotation`` counter-clockwise from the tangent).
Adobe & Autodesk, OpenPBR Surface specification v1.1, "Specular roughness anisotropy"
(``at = r^2 sqrt(2 / (1 + (1 - a)^2))``, ``ab = (1 - a) at``: the mean square slope is
``r^4`` for every ``a``).
C. Kulla, A. Conty, "Revisiting Physically Based Shading at Imageworks", SIGGRAPH 2017, and
Filament's "Anisotropic specular BRDF" (``at = alpha (1 + a)``, ``ab = alpha (1 - a)``).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from .choices import CONVENTIONS as CONVENTIONS  # the valid names (one home, import-free)

__all__ = [
    "CONVENTIONS",
    "roughness_to_alpha",
    "alpha_to_roughness",
    "gltf_to_alpha",
    "alpha_to_gltf",
    "openpbr_to_alpha",
    "alpha_to_openpbr",
    "disney_to_alpha",
    "alpha_to_disney",
    "kulla_to_alpha",
    "alpha_to_kulla",
]


def _check_convention(convention):
    if convention not in CONVENTIONS:
        raise ValueError(
            f"unknown roughness convention {convention!r}; valid: "
            + ", ".join(map(repr, CONVENTIONS))
        )


def roughness_to_alpha(roughness, convention="squared"):
    """Perceptual roughness ``r`` to ``alpha``: ``r^2`` (``"squared"``) or ``r`` (``"linear"``)."""
    _check_convention(convention)
    r = jnp.asarray(roughness)
    return r * r if convention == "squared" else r


def alpha_to_roughness(alpha, convention="squared", xp=jnp):
    """``alpha`` to perceptual roughness: ``sqrt(alpha)`` (``"squared"``) or ``alpha``
    (``xp``: the array namespace, ``jax.numpy`` or ``numpy``)."""
    _check_convention(convention)
    a = xp.asarray(alpha)
    return xp.sqrt(a) if convention == "squared" else a


def gltf_to_alpha(roughness, strength, rotation=0.0):
    """glTF ``KHR_materials_anisotropy`` to ``(alpha_x, alpha_y, rotation)``.

    ``roughness`` is glTF's perceptual roughness (``alpha = r^2``), ``strength`` in [0, 1]
    and ``rotation`` (radians, counter-clockwise from the tangent) the extension's
    ``anisotropyStrength`` and ``anisotropyRotation``: ``alpha_x = mix(r^2, 1, s^2)``
    along the rotated tangent, ``alpha_y = r^2``.
    """
    ab = jnp.asarray(roughness) ** 2
    s2 = jnp.asarray(strength) ** 2
    at = ab + (1.0 - ab) * s2
    return at, ab, jnp.asarray(rotation) * jnp.ones_like(at)


def alpha_to_gltf(alpha_x, alpha_y, rotation=0.0):
    """Inverse of :func:`gltf_to_alpha`: ``(roughness, strength, rotation)``.

    glTF stretches the lobe along its tangent only, so where ``alpha_y > alpha_x`` the axes
    are swapped and the rotation advanced by ``pi/2``. ``alpha_x = alpha_y = 1`` gives
    strength 0.
    """
    ax, ay = jnp.asarray(alpha_x), jnp.asarray(alpha_y)
    swap = ay > ax
    at = jnp.where(swap, ay, ax)
    ab = jnp.where(swap, ax, ay)
    rot = jnp.asarray(rotation) + jnp.where(swap, 0.5 * math.pi, 0.0)
    denom = 1.0 - ab
    s2 = jnp.where(denom > 0, (at - ab) / jnp.where(denom > 0, denom, 1.0), 0.0)
    return jnp.sqrt(ab), jnp.sqrt(s2), rot


def openpbr_to_alpha(specular_roughness, specular_roughness_anisotropy):
    """OpenPBR ``(specular_roughness, specular_roughness_anisotropy)`` to ``(alpha_x, alpha_y)``.

    ``alpha_x = r^2 sqrt(2 / (1 + (1 - a)^2))``, ``alpha_y = (1 - a) alpha_x``; the
    specification clamps ``alpha_x`` to 1, which this function leaves to the caller so that
    it stays invertible.
    """
    r = jnp.asarray(specular_roughness)
    a = jnp.asarray(specular_roughness_anisotropy)
    one_minus = 1.0 - a
    at = r * r * jnp.sqrt(2.0 / (1.0 + one_minus * one_minus))
    return at, one_minus * at


def alpha_to_openpbr(alpha_x, alpha_y):
    """Inverse of :func:`openpbr_to_alpha` (needs ``alpha_y <= alpha_x``)."""
    ax, ay = jnp.asarray(alpha_x), jnp.asarray(alpha_y)
    r = jnp.sqrt(jnp.sqrt(0.5 * (ax * ax + ay * ay)))
    return r, 1.0 - ay / ax


def disney_to_alpha(roughness, anisotropic):
    """Disney/Burley 2012: ``aspect = sqrt(1 - 0.9 anisotropic)``, ``ax = r^2/aspect``, ``ay = r^2 aspect``."""
    alpha = jnp.asarray(roughness) ** 2
    aspect = jnp.sqrt(1.0 - 0.9 * jnp.asarray(anisotropic))
    return alpha / aspect, alpha * aspect


def alpha_to_disney(alpha_x, alpha_y):
    """Inverse of :func:`disney_to_alpha`: ``(roughness, anisotropic)``."""
    ax, ay = jnp.asarray(alpha_x), jnp.asarray(alpha_y)
    aspect2 = ay / ax
    return jnp.sqrt(jnp.sqrt(ax * ay)), (1.0 - aspect2) / 0.9


def kulla_to_alpha(alpha, anisotropy):
    """Kulla & Conty 2017 / Filament: ``alpha_x = alpha (1 + a)``, ``alpha_y = alpha (1 - a)``."""
    alpha = jnp.asarray(alpha)
    a = jnp.asarray(anisotropy)
    return alpha * (1.0 + a), alpha * (1.0 - a)


def alpha_to_kulla(alpha_x, alpha_y):
    """Inverse of :func:`kulla_to_alpha`: ``(alpha, anisotropy)``."""
    ax, ay = jnp.asarray(alpha_x), jnp.asarray(alpha_y)
    alpha = 0.5 * (ax + ay)
    return alpha, (ax - ay) / (ax + ay)
