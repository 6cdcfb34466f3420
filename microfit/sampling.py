"""Importance sampling of microfacet reflection: NDF and visible-normal (VNDF) samplers, pdfs.

Two families of samplers draw a microfacet normal ``m`` from two uniforms ``u`` in
``[0, 1)^2`` and reflect the outgoing direction about it, ``wi = 2 (wo.m) m - wo``:

* **NDF sampling** (Walter et al. 2007, sec. 5.3): ``m`` has density ``D(m) cos(theta_m)``
  over the hemisphere, independently of ``wo``. The reflected direction has density
  ``pdf(wi) = D(m) cos(theta_m) / (4 |wo.m|)``.
* **Visible-normal sampling** (Heitz & d'Eon 2014; Heitz 2018): ``m`` has the density of
  the normals visible from ``wo``, ``D_wo(m) = G1(wo) max(0, wo.m) D(m) / cos(theta_o)``
  (Heitz 2014, eq. 2), so ``pdf(wi) = G1(wo) D(m) / (4 cos(theta_o))``. The one-sample
  estimator of the directional albedo is then ``G2(wi, wo) / G1(wo)``, in ``[0, 1]``.

For GGX the visible normals are sampled by Heitz's (2018) projected-disk method
(``"vndf"``) or by Dupuy & Benyoub's (2023) spherical caps (``"vndf-caps"``); both give the
same distribution through different maps of the unit square. For Beckmann (``"vndf"``) the
slope-space method of Heitz & d'Eon (2014) is used, with the inverse CDF of the visible
slope solved by a safeguarded Newton iteration with a fixed iteration count (on the
logarithm of the CDF or of its complement, which are concave; Jakob (2014) solves the same
equation by Newton-bisection in ``erf`` space), see :func:`sample_vndf_beckmann`.

Directions are in the local frame (z = normal, x = the tangent along which ``alpha_x``
acts) and broadcast over leading axes; ``u`` has a last axis of size 2. ``alpha_y=None``
selects the isotropic form. Every sampler is NaN-free for ``alpha`` from ``1e-4`` to 1 and
for ``wo`` down to the horizon (``cos(theta_o) >= 1e-7``).

Densities come in two layers. The ``*_full`` functions are the sampler's density over the
**whole sphere** of ``wi``: a reflected direction may fall below the horizon, and these
densities integrate to 1 over the sphere (what the chi-square tests check).
:func:`sample` and :func:`pdf` are what a renderer or estimator uses: a sample below the
horizon (or any sample for ``wo`` below the horizon) is returned with ``pdf = 0`` (weight 0,
never NaN), and :func:`pdf` is zero there too, so over the upper hemisphere it integrates to
the probability that a sample stays above the horizon (below 1 at grazing angles for rough
surfaces).

Length: one concern, the reflection samplers of both NDFs with their densities in two layers
(over the sphere and for a renderer); the Beckmann visible-slope inversion is most of it.

References
----------
B. Walter, S. Marschner, H. Li, K. Torrance, "Microfacet Models for Refraction through Rough
Surfaces", EGSR 2007 (sampling: eqs. 28, 35-36; reflection Jacobian ``1 / (4 |wo.m|)``:
eq. 14).
E. Heitz, "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", JCGT 3(2),
2014 (distribution of visible normals, eq. 2; slopes and stretching, sec. 5).
E. Heitz, E. d'Eon, "Importance Sampling Microfacet-Based BSDFs using the Distribution of
Visible Normals", EGSR 2014 (the slope-space procedure: stretch, sample, rotate, unstretch).
W. Jakob, "An Improved Visible Normal Sampling Routine for the Beckmann Distribution",
technical note, 2014 (numerical inversion in the ``erf`` domain).
E. Heitz, "Sampling the GGX Distribution of Visible Normals", JCGT 7(4), 2018.
J. Dupuy, A. Benyoub, "Sound and Robust Sampling of the GGX Distribution of Visible Normals"
(spherical caps), HPG 2023 / Computer Graphics Forum 42(8), 2023.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import erf, erfc, erfinv

from . import ndf as _ndf
from ._numerics import clamp_alpha, clamp_cos, safe_div, safe_normalize, safe_sqrt
from .frames import half_vector, reflect

__all__ = [
    "SAMPLINGS",
    "BECKMANN_VNDF_ITERATIONS",
    "sample_ndf",
    "sample_vndf_ggx",
    "sample_vndf_ggx_caps",
    "sample_vndf_beckmann",
    "sample_microfacet",
    "pdf_ndf",
    "D_visible",
    "pdf_microfacet",
    "sample_full",
    "pdf_full",
    "sample",
    "pdf",
]

#: The valid sampling strategies: visible normals (Heitz 2018 for GGX, Heitz & d'Eon 2014 for
#: Beckmann), NDF sampling (Walter 2007), and spherical caps (Dupuy & Benyoub 2023, GGX only).
SAMPLINGS = ("vndf", "ndf", "vndf-caps")

#: Fixed number of safeguarded Newton steps of the Beckmann visible-slope inversion. From the
#: starting points of :func:`_beckmann_visible_slope_x`, 9 steps reach the float64
#: resolution of the CDF (absolute residual 4e-16) over a grid of ``theta`` in [0, 90)
#: degrees and ``u`` in [0, 1) including ``1e-15`` and ``1 - 1e-15``; 8 steps leave 5e-12.
#: One more step is kept as a margin (tests/core/test_sampling.py checks a residual < 1e-13).
BECKMANN_VNDF_ITERATIONS = 10

#: Beckmann slopes are confined to ``[-_SLOPE_MAX, _SLOPE_MAX]`` (standard configuration,
#: alpha = 1): ``exp(-26^2) ~ 1e-294``, so no sample of nonzero probability lies beyond.
_SLOPE_MAX = 26.0

_SQRT_PI_2 = 0.5 * math.sqrt(math.pi)

#: Uniforms at or above this value are inverted through the survival function (upper tail),
#: the others through the CDF (see :func:`_beckmann_visible_slope_x`); of the splits tried
#: (0.5 to 0.9), this one needed the fewest Newton steps over a (theta, u) grid.
_BECKMANN_SPLIT = 0.9


def check_sampling(ndf, sampling):
    _ndf.check_ndf(ndf)
    if sampling not in SAMPLINGS:
        raise ValueError(
            f"unknown sampling {sampling!r}; valid: {', '.join(map(repr, SAMPLINGS))}"
        )
    if sampling == "vndf-caps" and ndf != "ggx":
        raise ValueError(
            "sampling='vndf-caps' (Dupuy & Benyoub 2023) exists for ndf='ggx' only; "
            "use sampling='vndf' for Beckmann"
        )


def _alphas(alpha_x, alpha_y):
    ax = clamp_alpha(jnp.asarray(alpha_x))
    ay = ax if alpha_y is None else clamp_alpha(jnp.asarray(alpha_y))
    return ax, ay


def _stack(x, y, z):
    x, y, z = jnp.broadcast_arrays(x, y, z)
    return jnp.stack([x, y, z], axis=-1)


def _split_u(u):
    u = jnp.asarray(u)
    return u[..., 0], u[..., 1]


def _upper_wo(wo):
    """``wo`` where it is above the horizon, else the normal (the caller masks the result)."""
    wo = jnp.asarray(wo)
    above = wo[..., 2] > 0
    normal = jnp.asarray([0.0, 0.0, 1.0], dtype=wo.dtype)
    wo = jnp.where(above[..., None], wo, normal)
    # Directions within COS_MIN of the horizon are lifted to cos = COS_MIN (as the BRDF does),
    # so that the stretched direction and G1(wo) stay finite.
    return _stack(wo[..., 0], wo[..., 1], clamp_cos(wo[..., 2])), above


def _stretch(w, ax, ay):
    """Map ``w`` to the standard configuration (alpha = 1): ``normalize(ax wx, ay wy, wz)``."""
    return safe_normalize(_stack(ax * w[..., 0], ay * w[..., 1], w[..., 2]))


def _normal_from_slopes(sx, sy):
    """Microfacet normal of the slopes ``(sx, sy)``: ``normalize(-sx, -sy, 1)`` (Heitz 2014)."""
    return safe_normalize(_stack(-sx, -sy, jnp.ones_like(sx)))


# ---------------------------------------------------------------------- NDF sampling
def sample_ndf(u, alpha_x, alpha_y=None, *, ndf="ggx"):
    """Sample a microfacet normal with density ``D(m) cos(theta_m)`` (Walter 2007, sec. 5.3).

    The slopes of the standard configuration (alpha = 1) are drawn in polar form, radius
    ``sqrt(u1 / (1 - u1))`` for GGX (so ``tan(theta_m) = alpha sqrt(u1 / (1 - u1))``,
    Walter eq. 35) and ``sqrt(-log(1 - u1))`` for Beckmann (Walter eq. 28), azimuth
    ``2 pi u2``; they are then stretched by ``(alpha_x, alpha_y)``, which is exact for the
    anisotropic distributions because ``D(m) cos(theta_m) dm`` is the slope density
    ``P22`` (Heitz 2014, sec. 5.2).

    Parameters
    ----------
    u : array_like, shape (..., 2)
        Uniforms in ``[0, 1)``.
    alpha_x, alpha_y : array_like
        Roughness along the tangent and the bitangent; ``alpha_y=None`` is isotropic.
    ndf : {"ggx", "beckmann"}

    Returns
    -------
    m : array, shape (..., 3)
        Unit microfacet normals in the upper hemisphere.
    """
    _ndf.check_ndf(ndf)
    u1, u2 = _split_u(u)
    ax, ay = _alphas(alpha_x, alpha_y)
    one_minus = 1.0 - u1  # in (0, 1]
    if ndf == "ggx":
        radius = jnp.sqrt(u1 / one_minus)
    else:
        radius = jnp.sqrt(-jnp.log(one_minus))
    phi = 2.0 * math.pi * u2
    return _normal_from_slopes(ax * radius * jnp.cos(phi), ay * radius * jnp.sin(phi))


def pdf_ndf(m, alpha_x, alpha_y=None, *, ndf="ggx"):
    """Density ``D(m) cos(theta_m)`` of :func:`sample_ndf` over the sphere of normals."""
    m = jnp.asarray(m)
    return _ndf.D(m, alpha_x, alpha_y, ndf=ndf) * jnp.maximum(m[..., 2], 0.0)


# ---------------------------------------------------------------------- visible normals
def D_visible(m, wo, alpha_x, alpha_y=None, *, ndf="ggx"):
    """Distribution of visible normals ``D_wo(m) = G1(wo) max(0, wo.m) D(m) / cos(theta_o)``.

    Heitz 2014, eq. 2 (also Heitz 2018, eq. 1). It integrates to 1 over the sphere of ``m``
    for every ``wo`` above the horizon; zero for ``wo`` at or below the horizon.
    """
    m = jnp.asarray(m)
    wo_up, above = _upper_wo(wo)
    g1 = _ndf.G1(wo_up, alpha_x, alpha_y, ndf=ndf)
    cos_om = jnp.maximum(jnp.sum(wo_up * m, axis=-1), 0.0)
    value = g1 * cos_om * _ndf.D(m, alpha_x, alpha_y, ndf=ndf) / wo_up[..., 2]
    return jnp.where(above, value, 0.0)


def sample_vndf_ggx(wo, u, alpha_x, alpha_y=None):
    """Sample GGX visible normals by Heitz's projected-disk method (Heitz 2018, listing 1).

    ``wo`` is stretched to the standard configuration; an orthonormal basis ``(T1, T2, Vh)``
    is built around it; a point of the unit disk (polar, radius ``sqrt(u1)``, angle
    ``2 pi u2``) is warped so that its density matches the projected area of the visible
    hemisphere (the second coordinate is blended with ``sqrt(1 - t1^2)`` by
    ``s = (1 + Vh.z) / 2``), lifted onto the hemisphere around ``Vh`` and unstretched.

    Parameters
    ----------
    wo : array_like, shape (..., 3)
        Outgoing direction; for ``wo`` below the horizon the normal is used instead (the
        callers give such samples weight 0).
    u : array_like, shape (..., 2)
        Uniforms in ``[0, 1)``.
    alpha_x, alpha_y : array_like
        Roughness; ``alpha_y=None`` is isotropic.

    Returns
    -------
    m : array, shape (..., 3)
        Unit normals with density :func:`D_visible`.
    """
    wo, _ = _upper_wo(wo)
    ax, ay = _alphas(alpha_x, alpha_y)
    u1, u2 = _split_u(u)
    vh = _stretch(wo, ax, ay)
    vx, vy, vz = vh[..., 0], vh[..., 1], vh[..., 2]
    lensq = vx * vx + vy * vy
    has_azimuth = lensq > 0
    inv_len = jnp.where(has_azimuth, 1.0 / jnp.sqrt(jnp.where(has_azimuth, lensq, 1.0)), 0.0)
    t1x = jnp.where(has_azimuth, -vy * inv_len, 1.0)
    t1y = jnp.where(has_azimuth, vx * inv_len, 0.0)
    t1 = _stack(t1x, t1y, jnp.zeros_like(t1x))
    t2 = jnp.cross(vh, t1)
    radius = jnp.sqrt(u1)
    phi = 2.0 * math.pi * u2
    p1 = radius * jnp.cos(phi)
    p2 = radius * jnp.sin(phi)
    s = 0.5 * (1.0 + vz)
    p2 = (1.0 - s) * safe_sqrt(1.0 - p1 * p1) + s * p2
    lift = safe_sqrt(1.0 - p1 * p1 - p2 * p2)
    nh = p1[..., None] * t1 + p2[..., None] * t2 + lift[..., None] * vh
    m = _stack(ax * nh[..., 0], ay * nh[..., 1], jnp.maximum(nh[..., 2], 0.0))
    return _normalize_or_normal(m)


def sample_vndf_ggx_caps(wo, u, alpha_x, alpha_y=None):
    """Sample GGX visible normals with spherical caps (Dupuy & Benyoub 2023, sec. 3-4).

    In the standard configuration, the visible normals of the hemisphere configuration are
    the half vectors ``h = c + wo'`` of ``wo'`` (stretched ``wo``) with points ``c``
    distributed uniformly on the spherical cap ``{c : c.z >= -wo'.z}`` of the unit sphere:
    ``phi = 2 pi u1``, ``z = (1 - u2)(1 + wo'.z) - wo'.z``. Unstretching ``h`` gives the
    normal. Same distribution as :func:`sample_vndf_ggx`, a different (simpler) map.

    Parameters and returns as :func:`sample_vndf_ggx`.
    """
    wo, _ = _upper_wo(wo)
    ax, ay = _alphas(alpha_x, alpha_y)
    u1, u2 = _split_u(u)
    vh = _stretch(wo, ax, ay)
    phi = 2.0 * math.pi * u1
    z = (1.0 - u2) * (1.0 + vh[..., 2]) - vh[..., 2]
    sin_t = safe_sqrt(1.0 - z * z)
    h = _stack(sin_t * jnp.cos(phi), sin_t * jnp.sin(phi), z) + vh
    m = _stack(ax * h[..., 0], ay * h[..., 1], jnp.maximum(h[..., 2], 0.0))
    return _normalize_or_normal(m)


def _normalize_or_normal(m):
    """Normalise; the (probability-zero) zero vector becomes the normal instead of 0."""
    norm2 = jnp.sum(m * m, axis=-1, keepdims=True)
    normal = jnp.asarray([0.0, 0.0, 1.0], dtype=m.dtype)
    return jnp.where(norm2 > 0, safe_normalize(m), normal)


#: Below this sin(theta) of the stretched view, Beckmann visible slopes are taken as the
#: normal-incidence (Gaussian) ones: the difference is O(sin theta) in the slope.
_NORMAL_INCIDENCE_SIN = 1e-12
_SAFE_SIN = 0.5
_SAFE_COS = 0.8660254037844386


def _beckmann_visible_slope_x(cos_t, sin_t, u, n_iter):
    """Inverse CDF of the Beckmann visible slope along the view azimuth (standard config).

    For a view direction at elevation ``theta`` in the x-z plane, the visible slopes
    ``(x, y)`` of the standard Beckmann surface have density proportional to
    ``max(0, cos(theta) - x sin(theta)) exp(-x^2 - y^2)``, separable in ``x`` and ``y``
    (Heitz & d'Eon 2014, sec. 4). The density of ``x`` is log-concave on
    ``x < cot(theta)``, so its CDF ``F`` and its survival function ``S`` are log-concave too
    (``sin(theta)`` times):

    ``F(x) = cos(theta) sqrt(pi)/2 erfc(-x) + sin(theta)/2 exp(-x^2)``,
    ``S(x) = F(cot(theta)) - F(x)``, ``d/dx F = (cos(theta) - x sin(theta)) exp(-x^2)``.

    ``x`` solves ``log F(x) = log(u T)`` for ``u < 1/2`` and ``log S(x) = log((1 - u) T)``
    otherwise (``T = F(cot(theta))``): Newton's method on a concave function converges
    monotonically after at most one overshoot, and each tail keeps its relative accuracy.
    Every step is safeguarded by a bracket and falls back to bisection; the step count is
    fixed, so the map is a deterministic function of ``u`` (good for quasi-Monte Carlo and
    for jit). Jakob (2014) inverts the same CDF by Newton-bisection in ``erf`` space.
    """
    x_hi = jnp.minimum(safe_div(cos_t, sin_t, fill=_SLOPE_MAX), _SLOPE_MAX)
    erf_hi, erfc_hi, exp_hi = erf(x_hi), erfc(x_hi), jnp.exp(-x_hi * x_hi)
    cos_w = cos_t * _SQRT_PI_2
    total = cos_w * (1.0 + erf_hi) + 0.5 * sin_t * exp_hi

    tiny = jnp.finfo(jnp.result_type(u, cos_t)).tiny
    upper = u >= _BECKMANN_SPLIT
    # target = log(u T) (lower branch) or log((1 - u) T), as log(u) + log(T): u carries no
    # gradient, and a floor inside the log (log(max(u T, tiny))) would have the derivative
    # 1/tiny, which overflows the cotangent to inf and then inf * 0 = NaN (reverse mode).
    w_u = jnp.where(upper, 1.0 - u, u)
    log_w_u = jnp.where(w_u > 0, jnp.log(jnp.where(w_u > 0, w_u, 1.0)), jnp.log(tiny))
    target = jnp.log(total) + log_w_u
    lo = jnp.full_like(target, -_SLOPE_MAX)
    hi = x_hi
    # Starting points on the side from which Newton converges monotonically. Lower branch:
    # erfc(z) <= exp(-z^2) for z >= 0 gives F(x) <= A exp(-x^2) for x <= 0, with
    # A = F(0), so x0 = -sqrt(log(A / (u T))) has F(x0) <= u T (x0 <= the root). Upper
    # branch: exp(-t^2) <= 1 gives S(x) <= sin(theta) (x_hi - x)^2 / 2, so
    # x0 = x_hi - sqrt(2 (1 - u) T / sin(theta)) has S(x0) <= (1 - u) T (x0 >= the root);
    # the normal-incidence (Gaussian) solution is taken where it is larger (and below x_hi).
    log_a = jnp.log(cos_w + 0.5 * sin_t)
    x_lower = -safe_sqrt(log_a - target)  # safe: a finite derivative where log_a = target
    # From w_u T directly, not exp(target): exp(log(tiny)) is subnormal, flushed to 0 on CPU.
    gap = safe_sqrt(safe_div(2.0 * w_u * total, sin_t, fill=jnp.inf))
    gauss = erfinv(2.0 * u - 1.0)
    x_upper = jnp.maximum(x_hi - gap, jnp.where(gauss < x_hi, gauss, -jnp.inf))
    x = jnp.clip(jnp.where(upper, x_upper, x_lower), lo, hi)
    def step(_, state):
        x, lo, hi = state
        # One erfc serves both branches: F needs erfc(-x); S needs erf(x_hi) - erf(x),
        # written as erfc(x) - erfc(x_hi) for x > 0 and erf(x_hi) + (1 - erfc(-x)) for
        # x <= 0, so that no branch subtracts two numbers close to 1.
        pos_upper = upper & (x > 0)
        e = erfc(jnp.where(pos_upper, x, -x))
        g = jnp.exp(-x * x)
        d_erf = jnp.where(pos_upper, e - erfc_hi, erf_hi + (1.0 - e))
        mass = jnp.where(
            upper,
            cos_w * d_erf - 0.5 * sin_t * (g - exp_hi),
            cos_w * e + 0.5 * sin_t * g,
        )
        has_mass = mass > tiny
        log_mass = jnp.where(has_mass, jnp.log(jnp.where(has_mass, mass, 1.0)), jnp.log(tiny))
        f = jnp.where(upper, target - log_mass, log_mass - target)  # increasing in x
        # The slope of the Newton step carries no gradient: at convergence (f = 0) the
        # derivative of the step does not depend on it (implicit function theorem), and
        # differentiating density / mass would square masses of 1e-295 into 0.
        df = jax.lax.stop_gradient(safe_div((cos_t - x * sin_t) * g, mass))
        too_high = f > 0
        hi = jnp.where(too_high, x, hi)
        lo = jnp.where(too_high, lo, x)
        usable = (df > 0) & (mass > tiny)
        x_newton = x - safe_div(f, jnp.where(usable, df, 1.0))
        inside = usable & (x_newton >= lo) & (x_newton <= hi)
        return jnp.where(inside, x_newton, 0.5 * (lo + hi)), lo, hi

    x, lo, hi = jnp.broadcast_arrays(x, lo, hi)
    x, _, _ = jax.lax.fori_loop(0, n_iter, step, (x, lo, hi))
    return x


def sample_vndf_beckmann(wo, u, alpha_x, alpha_y=None, *, n_iter=BECKMANN_VNDF_ITERATIONS):
    """Sample Beckmann visible normals in slope space (Heitz & d'Eon 2014; Jakob 2014).

    ``wo`` is stretched to the standard configuration (elevation ``theta``, azimuth
    ``phi``); a slope ``x`` along the view azimuth is drawn by inverting its CDF (see
    :func:`_beckmann_visible_slope_x`: ``n_iter`` safeguarded Newton steps on the log-CDF),
    the perpendicular slope ``y = erfinv(2 u2 - 1)`` is Gaussian;
    the slopes are rotated by ``phi``, unstretched by ``(alpha_x, alpha_y)`` and turned
    into the normal ``normalize(-sx, -sy, 1)``.

    Parameters
    ----------
    wo : array_like, shape (..., 3)
        Outgoing direction (the normal is used for ``wo`` below the horizon).
    u : array_like, shape (..., 2)
        Uniforms in ``[0, 1)``.
    alpha_x, alpha_y : array_like
        Roughness; ``alpha_y=None`` is isotropic.
    n_iter : int
        Number of Newton-bisection steps (static).

    Returns
    -------
    m : array, shape (..., 3)
        Unit normals with density :func:`D_visible`.
    """
    wo, _ = _upper_wo(wo)
    ax, ay = _alphas(alpha_x, alpha_y)
    u1, u2 = _split_u(u)
    vh = _stretch(wo, ax, ay)
    cos_t = vh[..., 2]
    sin_t = safe_sqrt(vh[..., 0] ** 2 + vh[..., 1] ** 2)
    cos_p = safe_div(vh[..., 0], sin_t, fill=1.0)
    sin_p = safe_div(vh[..., 1], sin_t, fill=0.0)
    # At normal incidence (sin_t = 0) the visible slopes are the plain Gaussian ones; the CDF
    # inversion is replaced there before it runs (double where). (Its derivatives are finite
    # at sin_t = 0 too, since the guards in _beckmann_visible_slope_x; the shortcut stays.)
    oblique = sin_t > _NORMAL_INCIDENCE_SIN
    x_oblique = _beckmann_visible_slope_x(
        jnp.where(oblique, cos_t, _SAFE_COS), jnp.where(oblique, sin_t, _SAFE_SIN), u1, n_iter
    )
    x_normal = jnp.clip(erfinv(2.0 * u1 - 1.0), -_SLOPE_MAX, _SLOPE_MAX)
    x = jnp.where(oblique, x_oblique, x_normal)
    y = jnp.clip(erfinv(2.0 * u2 - 1.0), -_SLOPE_MAX, _SLOPE_MAX)
    sx = ax * (cos_p * x - sin_p * y)
    sy = ay * (sin_p * x + cos_p * y)
    return _normal_from_slopes(sx, sy)


def sample_microfacet(wo, u, alpha_x, alpha_y=None, *, ndf="ggx", sampling="vndf"):
    """Sample a microfacet normal by the named strategy (see :data:`SAMPLINGS`)."""
    check_sampling(ndf, sampling)
    if sampling == "ndf":
        u = jnp.asarray(u)
        shape = jnp.broadcast_shapes(jnp.shape(wo)[:-1], u.shape[:-1])
        return jnp.broadcast_to(sample_ndf(u, alpha_x, alpha_y, ndf=ndf), shape + (3,))
    if sampling == "vndf-caps":
        return sample_vndf_ggx_caps(wo, u, alpha_x, alpha_y)
    if ndf == "ggx":
        return sample_vndf_ggx(wo, u, alpha_x, alpha_y)
    return sample_vndf_beckmann(wo, u, alpha_x, alpha_y)


def pdf_microfacet(m, wo, alpha_x, alpha_y=None, *, ndf="ggx", sampling="vndf"):
    """Density of :func:`sample_microfacet` over the sphere of normals ``m``."""
    check_sampling(ndf, sampling)
    if sampling == "ndf":
        return pdf_ndf(m, alpha_x, alpha_y, ndf=ndf)
    return D_visible(m, wo, alpha_x, alpha_y, ndf=ndf)


# ---------------------------------------------------------------------- reflected directions
def sample_full(wo, u, alpha_x, alpha_y=None, *, ndf="ggx", sampling="vndf"):
    """Sample ``wi = reflect(wo, m)``; the direction may be below the horizon.

    Returns ``(wi, m)``. The density of ``wi`` over the whole sphere is :func:`pdf_full`.
    """
    m = sample_microfacet(wo, u, alpha_x, alpha_y, ndf=ndf, sampling=sampling)
    wo_up, _ = _upper_wo(wo)
    return reflect(wo_up, m), m


def pdf_full(wi, wo, alpha_x, alpha_y=None, *, ndf="ggx", sampling="vndf"):
    """Density of the reflected direction of :func:`sample_full` over the whole sphere.

    ``pdf(wi) = p_m(m) / (4 |wo.m|)`` (Walter 2007, eq. 14) with ``m`` the half vector of
    ``wi`` and ``wo``, oriented into the upper hemisphere (reflection about ``m`` and ``-m``
    gives the same ``wi``; only one of them lies in the upper hemisphere, where the
    samplers put their normals). For NDF sampling ``p_m = D(m) cos(theta_m)``; for visible
    normals ``p_m = D_wo(m)``, which gives ``G1(wo) D(m) / (4 cos(theta_o))`` where
    ``wo.m > 0``. Integrates to 1 over the sphere of ``wi``; zero for ``wo`` at or below the
    horizon.
    """
    check_sampling(ndf, sampling)
    wi = jnp.asarray(wi)
    wo_up, above = _upper_wo(wo)
    h = half_vector(wi, wo_up)
    m = h * jnp.where(h[..., 2] < 0, -1.0, 1.0)[..., None]
    cos_om = jnp.abs(jnp.sum(wo_up * m, axis=-1))
    p_m = pdf_microfacet(m, wo_up, alpha_x, alpha_y, ndf=ndf, sampling=sampling)
    return jnp.where(above, safe_div(p_m, 4.0 * cos_om), 0.0)


def sample(wo, u, alpha_x, alpha_y=None, *, ndf="ggx", sampling="vndf"):
    """Sample an incident direction for reflection; returns ``(wi, pdf)``.

    ``pdf`` is the density of ``wi`` (in 1/sr, the value of :func:`pdf`); a sample below the
    horizon, or any sample for ``wo`` at or below the horizon, comes back with ``pdf = 0``,
    meaning weight 0 (an estimator uses ``where(pdf > 0, f cos(theta_i) / pdf, 0)``); ``wi``
    is always a finite unit vector.
    """
    wi, _ = sample_full(wo, u, alpha_x, alpha_y, ndf=ndf, sampling=sampling)
    return wi, pdf(wi, wo, alpha_x, alpha_y, ndf=ndf, sampling=sampling)


def pdf(wi, wo, alpha_x, alpha_y=None, *, ndf="ggx", sampling="vndf"):
    """Density of sampling ``wi`` given ``wo``, zero where either is at or below the horizon.

    Equal to :func:`pdf_full` above the horizon; integrates over the upper hemisphere to
    the probability that a sample stays above the horizon.
    """
    wi = jnp.asarray(wi)
    value = pdf_full(wi, wo, alpha_x, alpha_y, ndf=ndf, sampling=sampling)
    return jnp.where(wi[..., 2] > 0, value, 0.0)
