"""Angles of the figures: spherical angles of directions, incidences of a table, in-plane
rows, Rusinkiewicz half/difference coordinates (S. Rusinkiewicz, EGWR 1998)."""

from __future__ import annotations

import numpy as np


def spherical_angles(w):
    theta = np.degrees(np.arccos(np.clip(w[:, 2], -1.0, 1.0)))
    phi = np.degrees(np.arctan2(w[:, 1], w[:, 0]))
    return theta, phi


def to_direction(theta_deg, phi_deg):
    from ..frames import spherical_to_vector

    return spherical_to_vector(np.radians(theta_deg), np.radians(phi_deg), xp=np)


def wrap180(deg):
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def incidences(table, decimals=1):
    """Distinct incidence directions ``(theta_i, phi_i)`` (degrees) and their row counts."""
    theta, phi = spherical_angles(table.wi)
    phi = np.where(theta < 1e-6, 0.0, phi)
    keys = np.round(np.stack([theta, phi], axis=1), decimals)
    uniq, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return uniq, inverse.ravel(), counts


def in_plane_rows(table, theta_i, phi_i, tol):
    """Rows at this incidence with ``wo`` in its plane; signed theta_o (specular side > 0)."""
    th_i, ph_i = spherical_angles(table.wi)
    th_o, ph_o = spherical_angles(table.wo)
    normal_incidence = theta_i < 1e-6
    same = np.abs(th_i - theta_i) < tol
    if not normal_incidence:
        same &= np.abs(wrap180(ph_i - phi_i)) < tol
    back = np.abs(wrap180(ph_o - phi_i)) < tol  # the light's side
    spec = np.abs(wrap180(ph_o - phi_i - 180.0)) < tol
    near_pole = th_o < tol
    rows = same & (back | spec | near_pole)
    signed = np.where(back & ~near_pole, -th_o, th_o)
    return np.flatnonzero(rows), signed[rows]



def rusinkiewicz(table):
    with x64():
        return [np.degrees(np.asarray(v)) for v in
                jitted_frames("rusinkiewicz_from_vectors")(table.wi, table.wo)]



def x64():
    import jax

    return jax.enable_x64(True)


_JITTED = {}


def jitted_frames(name):
    """A jitted function of :mod:`microfit.frames` (one compilation, not one per eager op)."""
    if name not in _JITTED:
        import jax

        from .. import frames

        _JITTED[name] = jax.jit(getattr(frames, name))
    return _JITTED[name]
