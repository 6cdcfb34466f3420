"""Every numerical guard of microfit, in one place.

Each guard keeps values *and* gradients finite. In JAX an early ``return`` becomes a
``jnp.where``; a masked branch additionally needs the *double where*: the unsafe input is
replaced before the unsafe operation, so the discarded branch never produces ``inf``/``nan``
whose cotangent (``0 * inf``) would poison the gradient.

References
----------
JAX FAQ, "Gradients contain NaN where using where".
M. Pharr, W. Jakob, G. Humphreys, *Physically Based Rendering*, 4th ed. (pbrt-v4),
``SafeSqrt``/``SafeASin`` in ``src/pbrt/util/math.h``.
"""

from __future__ import annotations

import jax.numpy as jnp

#: Smallest roughness alpha the models evaluate. ``alpha = 0`` (a perfect mirror, a Dirac
#: NDF) is clamped to this, so it gives a finite, very peaked value rather than NaN.
#: Chosen so that float32 stays finite for anisotropy ratios of 100 at alpha = 1e-4.
ALPHA_MIN = 1e-6

#: Smallest cosine of a direction that still counts as above the horizon. Directions with
#: ``cos(theta) <= 0`` are below the horizon (BRDF = 0); ``0 < cos < COS_MIN`` is clamped.
COS_MIN = 1e-7


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` with a finite (zero) gradient at and below 0."""
    positive = x > 0
    x_safe = jnp.where(positive, x, jnp.ones_like(x))
    return jnp.where(positive, jnp.sqrt(x_safe), jnp.zeros_like(x))


def safe_div(num, den, fill=0.0):
    """``num / den`` where ``den != 0``, else ``fill``; NaN-free gradients."""
    nonzero = den != 0
    den_safe = jnp.where(nonzero, den, jnp.ones_like(den))
    return jnp.where(nonzero, num / den_safe, fill)


def safe_normalize(v, axis=-1):
    """``v / |v|`` along ``axis``; the zero vector maps to zero (gradient finite)."""
    norm2 = jnp.sum(v * v, axis=axis, keepdims=True)
    return v * safe_div(1.0, safe_sqrt(norm2))


def clamp_alpha(alpha):
    """Roughness clamped to ``[ALPHA_MIN, inf)``."""
    return jnp.maximum(alpha, ALPHA_MIN)


def clamp_cos(cos, xp=jnp):
    """A cosine clamped to ``[COS_MIN, 1]`` (use only where the direction is known valid)."""
    return xp.clip(cos, COS_MIN, 1.0)
