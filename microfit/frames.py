"""Directions in the local shading frame: z = normal, x = tangent, y = bitangent.

All directions point away from the surface; theta is measured from the normal, phi
counter-clockwise from the tangent, in radians. Vectors are arrays whose last axis has size
3; every function broadcasts over leading axes.

References
----------
S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF Representation",
Eurographics Workshop on Rendering, 1998.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ._numerics import safe_normalize

__all__ = [
    "components",
    "spherical_to_vector",
    "vector_to_spherical",
    "half_vector",
    "reflect",
    "rotate_z",
    "rusinkiewicz_from_vectors",
    "vectors_from_rusinkiewicz",
    "hemisphere_directions",
    "uniform_hemisphere",
]


def components(w, *, xp=jnp):
    """``(x, y, z)`` of a direction given as an ``(..., 3)`` array or as a tuple of arrays.

    The models work on the three components as separate arrays (structure of arrays):
    XLA:CPU vectorises 1-D arrays far better than a minor axis of size 3. ``xp``: the array
    namespace of an array given whole (``numpy`` keeps it on the host).
    """
    if isinstance(w, tuple):
        return w
    w = xp.asarray(w)
    return w[..., 0], w[..., 1], w[..., 2]


def spherical_to_vector(theta, phi, *, xp=jnp):
    """Unit vector ``(sin t cos p, sin t sin p, cos t)``; shape ``broadcast(theta, phi) + (3,)``.

    Parameters
    ----------
    theta, phi : array_like
        Polar angle from the normal and azimuth from the tangent, radians.
    xp : module
        The array namespace: ``jax.numpy`` (default, traceable) or ``numpy`` for host code
        (the CSV reader, data_synth), which then keeps numpy's dtype (float64).
    """
    theta, phi = xp.broadcast_arrays(xp.asarray(theta), xp.asarray(phi))
    sin_t = xp.sin(theta)
    return xp.stack([sin_t * xp.cos(phi), sin_t * xp.sin(phi), xp.cos(theta)], axis=-1)


def vector_to_spherical(w, *, xp=jnp):
    """``(theta, phi)`` of a unit vector, ``theta`` in [0, pi], ``phi`` in (-pi, pi].

    ``xp`` is the array namespace, as in :func:`spherical_to_vector`.
    """
    w = xp.asarray(w)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    theta = xp.arctan2(xp.hypot(x, y), z)
    phi = xp.arctan2(y, x)
    return theta, phi


def half_vector(wi, wo):
    """Normalised half vector ``(wi + wo) / |wi + wo|`` (Walter et al. 2007, eq. 13)."""
    return safe_normalize(jnp.asarray(wi) + jnp.asarray(wo))


def reflect(w, m):
    """Mirror ``w`` about the (unit) normal ``m``: ``2 (w.m) m - w``."""
    w, m = jnp.asarray(w), jnp.asarray(m)
    return 2.0 * jnp.sum(w * m, axis=-1, keepdims=True) * m - w


def rotate_z(w, angle, *, inverse=False):
    """Rotate ``w`` counter-clockwise about the normal by ``angle`` (radians).

    Parameters
    ----------
    w : array_like of shape (..., 3), or tuple of 3 arrays
        Directions; a tuple ``(x, y, z)`` of component arrays gives a tuple back (the
        models' structure of arrays).
    angle : array_like
        Radians, broadcast against the components.
    inverse : bool
        Rotate by ``-angle`` instead: express ``w`` in a tangent frame that is itself
        rotated by ``angle`` (the anisotropy orientation). Equal to ``rotate_z(w, -angle)``
        in value, written with the cosine and sine of ``angle`` itself.
    """
    c, s = jnp.cos(angle), jnp.sin(angle)
    if isinstance(w, tuple):
        x, y, z = w
    else:
        w = jnp.asarray(w)
        x, y, z = w[..., 0], w[..., 1], w[..., 2]
    if inverse:
        out = (c * x + s * y, c * y - s * x, z)
    else:
        out = (c * x - s * y, s * x + c * y, z)
    return out if isinstance(w, tuple) else jnp.stack(out, axis=-1)


def _rotate_y(w, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    x, z = w[..., 0], w[..., 2]
    return jnp.stack([c * x + s * z, w[..., 1], -s * x + c * z], axis=-1)


def rusinkiewicz_from_vectors(wi, wo):
    """Rusinkiewicz (1998) half/difference angles ``(theta_h, phi_h, theta_d, phi_d)``.

    ``h`` is the half vector; the difference vector ``d`` is ``wi`` expressed in the frame in
    which ``h`` is the north pole: ``d = R_y(-theta_h) R_z(-phi_h) wi``.
    """
    wi = jnp.asarray(wi)
    h = half_vector(wi, wo)
    theta_h, phi_h = vector_to_spherical(h)
    d = _rotate_y(rotate_z(wi, -phi_h), -theta_h)
    theta_d, phi_d = vector_to_spherical(d)
    return theta_h, phi_h, theta_d, phi_d


def vectors_from_rusinkiewicz(theta_h, phi_h, theta_d, phi_d):
    """Inverse of :func:`rusinkiewicz_from_vectors`: returns ``(wi, wo)``."""
    d = spherical_to_vector(theta_d, phi_d)
    d_mirror = d * jnp.asarray([-1.0, -1.0, 1.0], dtype=d.dtype)
    theta_h = jnp.broadcast_to(theta_h, d.shape[:-1])
    phi_h = jnp.broadcast_to(phi_h, d.shape[:-1])
    wi = rotate_z(_rotate_y(d, theta_h), phi_h)
    wo = rotate_z(_rotate_y(d_mirror, theta_h), phi_h)
    return wi, wo


def hemisphere_directions(n, rng, *, zmin=0.0, sampling="uniform"):
    """``n`` random unit directions with ``z >= zmin`` (host-side numpy, float64).

    Uniform in solid angle: ``z ~ U[zmin, 1]`` (Archimedes' hat-box theorem); cosine-weighted:
    ``z^2 ~ U[zmin^2, 1]`` (the density ``cos(theta) / pi`` restricted to the cap);
    ``phi ~ U[0, 2 pi)``. Draws ``rng.random(n)`` for ``z``, then ``rng.random(n)`` for ``phi``.

    Parameters
    ----------
    n : int
        Number of directions.
    rng : numpy.random.Generator
    zmin : float
        Lowest ``cos(theta)``, in [0, 1).
    sampling : {"uniform", "cosine"}

    Returns
    -------
    ndarray, shape (n, 3)
    """
    u1 = rng.random(n)
    u2 = rng.random(n)
    if sampling == "uniform":
        z = zmin + (1.0 - zmin) * u1
    elif sampling == "cosine":
        z = np.sqrt(zmin * zmin + (1.0 - zmin * zmin) * u1)
    else:
        raise ValueError(f"unknown sampling {sampling!r}; valid: 'uniform', 'cosine'")
    z = np.minimum(z, 1.0)
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = 2.0 * math.pi * u2
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def uniform_hemisphere(n, rng, min_elevation_deg=2.0):
    """``n`` directions uniform in solid angle above ``min_elevation_deg`` degrees, (n, 3).

    :func:`hemisphere_directions` with ``zmin = sin(min_elevation)``: the benchmarks' and the
    stress harness's table geometry.
    """
    return hemisphere_directions(n, rng, zmin=math.sin(math.radians(min_elevation_deg)))
