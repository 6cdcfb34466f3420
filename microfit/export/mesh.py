"""The UV sphere every export ships with: positions, normals, tangents, texture coordinates.

Orientation (glTF's, y up): the poles lie on the y axis, ``theta`` is measured from +y and the
azimuth ``phi`` from +z towards +x, so ``p = (sin theta sin phi, cos theta, sin theta cos phi)``.
The tangent is ``dp/dphi`` normalised (the direction of increasing ``u``), the bitangent
``n x t``: seen from +z the centre of the sphere has tangent +x (right), bitangent +y (up),
normal +z (towards the viewer) -- microfit's shading frame, so a fitted ``rotation`` turns the
anisotropy counter-clockwise on screen. :func:`preview <microfit.export.preview>` shades with
the same frame.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["Sphere", "uv_sphere", "frame_at", "mercator_uv"]


class Sphere(NamedTuple):
    """A triangulated unit sphere (float32 vertex arrays, uint32 indices)."""

    positions: np.ndarray  # (V, 3)
    normals: np.ndarray  # (V, 3)
    tangents: np.ndarray  # (V, 4), w = +1: bitangent = n x t
    uv: np.ndarray  # (V, 2): u = phi / 2 pi, v = theta / pi (glTF: v grows downwards)
    theta: np.ndarray  # (V,)
    phi: np.ndarray  # (V,)
    indices: np.ndarray  # (T * 3,)


def frame_at(theta, phi):
    """Normal, tangent and bitangent of the sphere at ``(theta, phi)`` (arrays ``(..., 3)``)."""
    st, ct = np.sin(theta), np.cos(theta)
    sp, cp = np.sin(phi), np.cos(phi)
    n = np.stack([st * sp, ct, st * cp], axis=-1)
    t = np.stack([cp, np.zeros_like(cp), -sp], axis=-1)
    b = np.cross(n, t)
    return n, t, b


def uv_sphere(n_lat=48, n_lon=96) -> Sphere:
    """A UV sphere of ``n_lat`` bands and ``n_lon`` segments (the seam's vertices doubled).

    The pole rows hold one vertex per segment (with that segment's tangent), and each pole
    band has one triangle per segment, so no triangle is degenerate.
    """
    theta = np.linspace(0.0, math.pi, n_lat + 1)
    phi = np.linspace(0.0, 2.0 * math.pi, n_lon + 1)
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    n, t, _ = frame_at(tt, pp)
    positions = n.reshape(-1, 3)
    normals = n.reshape(-1, 3)
    tangents = np.concatenate([t.reshape(-1, 3), np.ones((positions.shape[0], 1))], axis=1)
    uv = np.stack([pp / (2.0 * math.pi), tt / math.pi], axis=-1).reshape(-1, 2)
    # The pole rows: place each vertex mid-segment in u so the fan's texture is not sheared.
    uv[: n_lon + 1, 0] += 0.5 / n_lon
    uv[-(n_lon + 1):, 0] += 0.5 / n_lon
    tris = []
    row = n_lon + 1
    for i in range(n_lat):
        for j in range(n_lon):
            a, b = i * row + j, i * row + j + 1
            c, d = (i + 1) * row + j, (i + 1) * row + j + 1
            # Counter-clockwise seen from outside (glTF front faces).
            if i != 0:
                tris.append((a, c, b))
            if i != n_lat - 1:
                tris.append((b, c, d))
    indices = np.asarray(tris, dtype=np.uint32).reshape(-1)
    return Sphere(positions.astype(np.float32), normals.astype(np.float32),
                  tangents.astype(np.float32), uv.astype(np.float32), tt.reshape(-1),
                  pp.reshape(-1), indices)


def mercator_uv(sphere: Sphere, rotation: float, max_lat_deg: float = 89.5) -> np.ndarray:
    """Texture coordinates whose ``u`` direction is the tangent turned by ``rotation``.

    A renderer that takes its tangent from ``dp/du`` (Mitsuba 3, Cycles' UV tangents) and
    has no rotation parameter gets the rotation through the UV frame: with the conformal
    Mercator coordinates ``(phi, y = ln tan(pi/4 + lat/2))``, ``dp/dphi`` and ``dp/dy`` are
    orthogonal and of equal length (``sin theta``), so rotating the coordinates by
    ``rotation``, ``U = cos(r) phi + sin(r) y``, gives ``dp/dU`` along
    ``cos(r) t + sin(r) b`` exactly. Latitudes are clamped to ``max_lat_deg`` (the pole
    triangles' tangents are approximate).
    """
    lat = np.clip(0.5 * math.pi - sphere.theta, -math.radians(max_lat_deg),
                  math.radians(max_lat_deg))
    y = np.log(np.tan(0.25 * math.pi + 0.5 * lat))
    c, s = math.cos(rotation), math.sin(rotation)
    u = c * sphere.phi + s * y
    w = -s * sphere.phi + c * y
    return np.stack([u, w], axis=-1)
