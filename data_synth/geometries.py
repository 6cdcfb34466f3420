"""Measurement geometries: which ``(wi, wo)`` pairs a synthetic campaign measures.

Directions are unit vectors in microfit's local frame (z = normal, x = tangent), both pointing
away from the surface; ``theta`` from the normal, ``phi`` counter-clockwise from the tangent.
Every geometry keeps only pairs whose two directions lie at least ``min_elevation`` (degrees)
above the horizon, i.e. ``theta <= 90 - min_elevation``, so ``cos(theta) >= sin(min_elevation)``.

=============  ===================================================================================
name           what it measures
=============  ===================================================================================
goniometer     a list of incidence directions, and for each an exitant (theta_o, phi_o) grid
in-plane       the same incidence list, exitant directions in the plane of incidence only
random         independent pairs, uniform in solid angle or cosine-weighted
merl           the MERL half/difference grid (theta_h, theta_d, phi_d), theta_h non-linear;
               ``anisotropic=true`` adds phi_h (theta_h, phi_h, theta_d, phi_d)
specular       pairs concentrated around the mirror direction, plus a uniform background
=============  ===================================================================================

Grid geometries round ``samples`` to a whole grid; the returned :class:`Geometry` holds the
actual count (``n``), and ``params`` every value that produced it, for the sidecar.

References
----------
W. Matusik, H. Pfister, M. Brand, L. McMillan, "A Data-Driven Reflectance Model", ACM TOG
22(3), 2003 (the MERL grid: 90 x 90 x 180 cells, ``theta_h`` index
``sqrt(theta_h / (pi/2)) * 90``).
S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF Representation", EGWR 1998.
M. Pharr, W. Jakob, G. Humphreys, *Physically Based Rendering*, 4th ed., sec. A.5
(uniform and cosine-weighted hemisphere sampling).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from microfit.frames import hemisphere_directions, spherical_to_vector, vector_to_spherical

__all__ = [
    "GEOMETRIES",
    "Geometry",
    "make_geometry",
    "goniometer",
    "in_plane",
    "random_pairs",
    "merl_grid",
    "specular",
    "merl_theta_h",
    "vectors",
    "angles",
]

#: Default minimum elevation above the horizon, degrees.
MIN_ELEVATION_DEG = 2.0


@dataclass(frozen=True, eq=False)
class Geometry:
    """Measured direction pairs.

    Attributes
    ----------
    name : str
        Geometry name (a key of :data:`GEOMETRIES`).
    wi, wo : ndarray, shape (N, 3), float64
        Unit directions towards the light and the viewer.
    params : dict
        JSON-serialisable parameters that produced the pairs (recorded in the sidecar).
    """

    name: str
    wi: np.ndarray
    wo: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.wi.shape[0])


# ---------------------------------------------------------------------------- helpers
def vectors(theta, phi):
    """Unit vectors ``(sin t cos p, sin t sin p, cos t)`` (radians), shape ``(..., 3)``.

    :func:`microfit.frames.spherical_to_vector` on float64 host arrays.
    """
    return spherical_to_vector(np.asarray(theta, np.float64), np.asarray(phi, np.float64),
                               xp=np)


def angles(w):
    """``(theta, phi)`` in radians of unit vectors, ``phi`` in ``[0, 2 pi)``."""
    theta, phi = vector_to_spherical(np.asarray(w, np.float64), xp=np)
    return theta, np.mod(phi, 2.0 * math.pi)


def _theta_max(min_elevation):
    if not 0.0 <= min_elevation < 90.0:
        raise ValueError(f"min_elevation must be in [0, 90) degrees, got {min_elevation}")
    return math.radians(90.0 - min_elevation)


def _keep_above(wi, wo, min_elevation):
    """Drop pairs with a direction below ``min_elevation`` (and, at 0, at the horizon)."""
    zmin = math.sin(math.radians(min_elevation))
    ok = (wi[:, 2] >= zmin - 1e-12) & (wo[:, 2] >= zmin - 1e-12) & (wi[:, 2] > 0) & (wo[:, 2] > 0)
    return wi[ok], wo[ok]


def _as_list(value, name):
    if np.isscalar(value):
        return [float(value)]
    out = [float(v) for v in value]
    if not out:
        raise ValueError(f"{name} must not be empty")
    return out


def _positive_int(value, name):
    if int(value) != value or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


# ---------------------------------------------------------------------------- geometries
def goniometer(
    samples=2000,
    *,
    theta_i=(0.0, 15.0, 30.0, 45.0, 60.0, 75.0),
    phi_i=(0.0,),
    n_theta_o=None,
    n_phi_o=None,
    min_elevation=MIN_ELEVATION_DEG,
    rng=None,
):
    """A gonioreflectometer: incidence directions x an exitant (theta_o, phi_o) grid.

    Parameters
    ----------
    samples : int
        Target total count; sets ``n_theta_o`` (and ``n_phi_o = 4 n_theta_o``) when they are
        not given. Per incidence direction: the pole plus ``n_theta_o x n_phi_o`` directions.
    theta_i, phi_i : float or sequence of float
        Incidence elevations and azimuths in degrees (every combination is measured; a
        ``theta_i`` of 0 is measured once). Incidences below ``min_elevation`` are an error.
    n_theta_o, n_phi_o : int, optional
        Exitant grid: ``theta_o = j (90 - min_elevation) / n_theta_o`` for j = 1..n_theta_o,
        ``phi_o = l 360 / n_phi_o`` for l = 0..n_phi_o - 1.
    min_elevation : float
        Degrees above the horizon.
    rng : numpy.random.Generator, optional
        Unused (the grid is deterministic); accepted for a uniform signature.
    """
    tmax = _theta_max(min_elevation)
    thetas_i = _as_list(theta_i, "theta_i")
    phis_i = _as_list(phi_i, "phi_i")
    incid = _incidences(thetas_i, phis_i, tmax)
    if n_theta_o is None:
        per = max(samples / len(incid), 5)
        n_theta_o = max(1, round(math.sqrt((per - 1) / 4.0)))
    n_theta_o = _positive_int(n_theta_o, "n_theta_o")
    n_phi_o = _positive_int(4 * n_theta_o if n_phi_o is None else n_phi_o, "n_phi_o")
    t = tmax * np.arange(1, n_theta_o + 1) / n_theta_o
    p = 2.0 * math.pi * np.arange(n_phi_o) / n_phi_o
    tt, pp = np.meshgrid(t, p, indexing="ij")
    wo_grid = np.concatenate([[[0.0, 0.0, 1.0]], vectors(tt.ravel(), pp.ravel())])
    wi = np.repeat(incid, wo_grid.shape[0], axis=0)
    wo = np.tile(wo_grid, (incid.shape[0], 1))
    wi, wo = _keep_above(wi, wo, min_elevation)
    params = dict(theta_i=thetas_i, phi_i=phis_i, n_theta_o=n_theta_o, n_phi_o=n_phi_o,
                  min_elevation=float(min_elevation))
    return Geometry("goniometer", wi, wo, params)


def _incidences(thetas_i, phis_i, tmax):
    out = []
    for t in thetas_i:
        if not 0.0 <= math.radians(t) <= tmax + 1e-12:
            raise ValueError(
                f"theta_i = {t} deg is outside [0, {math.degrees(tmax):g}] "
                "(90 - min_elevation)"
            )
        for p in ([0.0] if t == 0.0 else phis_i):
            out.append(vectors(math.radians(t), math.radians(p)))
    return np.asarray(out, np.float64)


def in_plane(
    samples=500,
    *,
    theta_i=(0.0, 15.0, 30.0, 45.0, 60.0, 75.0),
    phi_i=(0.0,),
    n_theta_o=None,
    min_elevation=MIN_ELEVATION_DEG,
    rng=None,
):
    """Exitant directions in the plane of incidence only (a 2-axis goniometer).

    For each incidence ``(theta_i, phi_i)`` the exitant elevation runs over ``n_theta_o``
    values uniformly in ``[-(90 - min_elevation), 90 - min_elevation]`` degrees; negative
    values lie on the light's side (``phi_o = phi_i``), positive ones on the mirror side
    (``phi_o = phi_i + 180``). ``n_theta_o`` defaults to ``samples / len(incidences)``.
    """
    tmax = _theta_max(min_elevation)
    thetas_i = _as_list(theta_i, "theta_i")
    phis_i = _as_list(phi_i, "phi_i")
    incid = _incidences(thetas_i, phis_i, tmax)
    if n_theta_o is None:
        n_theta_o = max(2, round(samples / len(incid)))
    n_theta_o = _positive_int(n_theta_o, "n_theta_o")
    signed = np.linspace(-tmax, tmax, n_theta_o) if n_theta_o > 1 else np.zeros(1)
    wis, wos = [], []
    for w in incid:
        phi = math.atan2(w[1], w[0]) if w[2] < 1.0 else math.radians(phis_i[0])
        wo = vectors(np.abs(signed), np.where(signed < 0, phi, phi + math.pi))
        wis.append(np.broadcast_to(w, wo.shape))
        wos.append(wo)
    wi, wo = _keep_above(np.concatenate(wis), np.concatenate(wos), min_elevation)
    params = dict(theta_i=thetas_i, phi_i=phis_i, n_theta_o=n_theta_o,
                  min_elevation=float(min_elevation))
    return Geometry("in-plane", wi, wo, params)


def random_pairs(samples=2000, *, sampling="uniform", min_elevation=MIN_ELEVATION_DEG, rng=None):
    """Independent ``(wi, wo)`` pairs over the hemisphere above ``min_elevation``.

    Parameters
    ----------
    samples : int
        Number of pairs.
    sampling : {"uniform", "cosine"}
        Uniform in solid angle, or with density proportional to ``cos(theta)`` (both
        directions independently).
    rng : numpy.random.Generator
        The random stream (required).
    """
    samples = _positive_int(samples, "samples")
    if rng is None:
        raise ValueError("random_pairs needs rng (a numpy.random.Generator)")
    _theta_max(min_elevation)
    zmin = math.sin(math.radians(min_elevation))
    wi = hemisphere_directions(samples, rng, zmin=zmin, sampling=sampling)
    wo = hemisphere_directions(samples, rng, zmin=zmin, sampling=sampling)
    return Geometry("random", wi, wo,
                    dict(sampling=sampling, min_elevation=float(min_elevation)))


def merl_theta_h(n_theta_h=90):
    """MERL's non-linear half-angle grid: ``theta_h(i) = (i / n)^2 * pi/2``, i = 0..n-1.

    The inverse of MERL's index map ``i = sqrt(theta_h / (pi/2)) * n`` (Matusik et al. 2003;
    ``n = 90`` in the files), so the grid is dense near the specular peak.
    """
    n = _positive_int(n_theta_h, "n_theta_h")
    i = np.arange(n, dtype=np.float64)
    return (i / n) ** 2 * (0.5 * math.pi)


def merl_grid(
    samples=20000,
    *,
    n_theta_h=None,
    n_theta_d=None,
    n_phi_d=None,
    n_phi_h=None,
    anisotropic=False,
    min_elevation=MIN_ELEVATION_DEG,
    rng=None,
):
    """The MERL half/difference grid, subsampled to about ``samples`` cells (before culling).

    Cells: ``theta_h`` from :func:`merl_theta_h`, ``theta_d = j (pi/2) / n_theta_d``,
    ``phi_d = l pi / n_phi_d`` (MERL stores ``phi_d`` in [0, pi): reciprocity gives the
    rest), and for ``anisotropic=True`` also ``phi_h = m 2 pi / n_phi_h``. Directions
    follow :func:`microfit.frames.vectors_from_rusinkiewicz`; cells with a direction below
    ``min_elevation`` are dropped (MERL files mark them invalid). Without explicit sizes the
    grid keeps MERL's proportions (90 : 90 : 180, and ``n_phi_h = 2 n_phi_d``), scaled so
    that the product is about ``samples``.
    """
    import jax

    from microfit.frames import vectors_from_rusinkiewicz

    _theta_max(min_elevation)
    if n_theta_h is None or n_theta_d is None or n_phi_d is None:
        # MERL proportions: (1, 1, 2) or (1, 1, 2, 4) times s.
        weight = 2.0 * (4.0 if anisotropic else 1.0)
        dims = 4 if anisotropic else 3
        s = max(1, round((samples / weight) ** (1.0 / dims)))
        n_theta_h = n_theta_h or s
        n_theta_d = n_theta_d or s
        n_phi_d = n_phi_d or 2 * s
        if anisotropic and n_phi_h is None:
            n_phi_h = 4 * s
    n_theta_h = _positive_int(n_theta_h, "n_theta_h")
    n_theta_d = _positive_int(n_theta_d, "n_theta_d")
    n_phi_d = _positive_int(n_phi_d, "n_phi_d")
    th = merl_theta_h(n_theta_h)
    td = np.arange(n_theta_d) * (0.5 * math.pi) / n_theta_d
    pd = np.arange(n_phi_d) * math.pi / n_phi_d
    if anisotropic:
        n_phi_h = _positive_int(2 * n_phi_d if n_phi_h is None else n_phi_h, "n_phi_h")
        ph = np.arange(n_phi_h) * (2.0 * math.pi) / n_phi_h
    else:
        if n_phi_h is not None:
            raise ValueError("n_phi_h is a parameter of the anisotropic MERL grid only")
        ph = np.zeros(1)
    TH, PH, TD, PD = np.meshgrid(th, ph, td, pd, indexing="ij")
    with jax.enable_x64(True):
        wi, wo = vectors_from_rusinkiewicz(TH.ravel(), PH.ravel(), TD.ravel(), PD.ravel())
        wi, wo = np.asarray(wi, np.float64), np.asarray(wo, np.float64)
    wi, wo = _keep_above(wi, wo, min_elevation)
    params = dict(n_theta_h=n_theta_h, n_theta_d=n_theta_d, n_phi_d=n_phi_d,
                  anisotropic=bool(anisotropic), min_elevation=float(min_elevation),
                  theta_h_spacing="theta_h(i) = (i / n_theta_h)^2 * 90 deg")
    if anisotropic:
        params["n_phi_h"] = n_phi_h
    return Geometry("merl", wi, wo, params)


def specular(
    samples=2000,
    *,
    spread=0.15,
    background=0.1,
    sampling="uniform",
    min_elevation=MIN_ELEVATION_DEG,
    rng=None,
):
    """Pairs concentrated around the mirror direction, as a scanner spends time on the highlight.

    ``wi`` is drawn over the hemisphere (``sampling``); the half vector ``h`` has slopes
    ``(-h_x/h_z, -h_y/h_z) ~ N(0, spread^2)`` each, and ``wo = 2 (wi.h) h - wi`` (the
    mirror of ``wi`` about ``h``), so ``wo`` clusters around the mirror direction of ``wi``
    with an angular spread of about ``2 spread`` radians. A fraction ``background`` of the
    pairs is uniform instead (so the tails are measured too). Pairs below ``min_elevation``
    are redrawn until ``samples`` are kept.
    """
    samples = _positive_int(samples, "samples")
    if rng is None:
        raise ValueError("specular needs rng (a numpy.random.Generator)")
    if not spread > 0:
        raise ValueError(f"spread must be > 0, got {spread}")
    if not 0.0 <= background <= 1.0:
        raise ValueError(f"background must be in [0, 1], got {background}")
    _theta_max(min_elevation)
    zmin = math.sin(math.radians(min_elevation))
    n_bg = int(round(background * samples))
    n_spec = samples - n_bg
    wis, wos, kept = [], [], 0
    for _ in range(1000):
        if kept >= n_spec:
            break
        m = 2 * (n_spec - kept) + 16
        wi = hemisphere_directions(m, rng, zmin=zmin, sampling=sampling)
        slopes = rng.normal(0.0, spread, size=(m, 2))
        h = np.concatenate([-slopes, np.ones((m, 1))], axis=1)
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        wo = 2.0 * np.sum(wi * h, axis=1, keepdims=True) * h - wi
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        ok = (wo[:, 2] >= zmin) & (wo[:, 2] > 0)
        wis.append(wi[ok])
        wos.append(wo[ok])
        kept += int(ok.sum())
    else:  # pragma: no cover - only for absurd spreads
        raise ValueError(f"spread = {spread} leaves too few pairs above the horizon")
    wi = np.concatenate(wis)[:n_spec]
    wo = np.concatenate(wos)[:n_spec]
    if n_bg:
        wi = np.concatenate([wi, hemisphere_directions(n_bg, rng, zmin=zmin, sampling="uniform")])
        wo = np.concatenate([wo, hemisphere_directions(n_bg, rng, zmin=zmin, sampling="uniform")])
    params = dict(spread=float(spread), background=float(background), sampling=sampling,
                  min_elevation=float(min_elevation))
    return Geometry("specular", wi, wo, params)


#: name -> (function, one-line description).
GEOMETRIES = {
    "goniometer": (goniometer, "incidence list x exitant (theta_o, phi_o) grid"),
    "in-plane": (in_plane, "incidence list x exitant directions in the plane of incidence"),
    "random": (random_pairs, "random pairs, sampling=uniform|cosine"),
    "merl": (
        merl_grid,
        "MERL half/difference grid, non-linear theta_h; anisotropic=true adds phi_h",
    ),
    "specular": (specular, "pairs concentrated around the mirror direction (spread, background)"),
}


def make_geometry(name, samples, rng, **options):
    """Build the named geometry (see :data:`GEOMETRIES`); unknown options raise ``ValueError``."""
    if name not in GEOMETRIES:
        raise ValueError(f"unknown geometry {name!r}; valid: {', '.join(GEOMETRIES)}")
    func = GEOMETRIES[name][0]
    import inspect

    allowed = [p for p in inspect.signature(func).parameters if p not in ("samples", "rng")]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(
            f"unknown option(s) {', '.join(unknown)} for geometry {name!r}; "
            f"its options: {', '.join(allowed)}"
        )
    return func(samples, rng=rng, **options)


def geometry_options(name):
    """The option names and defaults of a geometry (for ``--list``)."""
    import inspect

    func = GEOMETRIES[name][0]
    return {
        p.name: p.default
        for p in inspect.signature(func).parameters.values()
        if p.name not in ("samples", "rng")
    }
