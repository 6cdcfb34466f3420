"""Directional albedo, its tabulation, and Kulla-Conty multiple-scattering compensation.

The single-scattering microfacet BRDF loses energy: light that is masked or shadowed by the
microsurface is simply dropped, so a white (``F = 1``) rough surface reflects less than it
receives. With ``mu = cos(theta)``,

``E(mu, alpha) = integral over the hemisphere of f_spec(wi, wo; F = 1) cos(theta_i) dwi``

is the directional albedo of ``wo`` (height-correlated Smith masking) and
``E_avg(alpha) = 2 integral_0^1 E(mu) mu dmu`` its cosine-weighted average. Kulla & Conty
(2017) add the lobe

``f_ms(wi, wo) = (1 - E(mu_i)) (1 - E(mu_o)) / (pi (1 - E_avg))``,

reciprocal and exactly as large as the missing energy (``integral f_ms cos = 1 - E(mu_o)``),
and colour it for a Fresnel reflectance of cosine-weighted average ``F_avg`` by

``F_ms = F_avg^2 E_avg / (1 - F_avg (1 - E_avg))`` (the sum of the geometric series of
further bounces; 1 for ``F = 1``).

``E`` is precomputed into a table over ``(sqrt(mu), r)``, both uniform on ``[0, 1]``, with
``r = sqrt(alpha)`` (the perceptual axis, alpha = r^2), for GGX and Beckmann, shipped as
``microfit/data/albedo_lut.npz`` and reproduced by ``scripts/make_albedo_lut.py``. The
``sqrt(mu)`` axis puts more nodes at grazing angles, where ``E`` changes steeply for smooth
surfaces (with 32 nodes, the worst interpolation error for ``mu >= 0.01`` is about ten times
smaller than on a uniform ``mu`` axis). :func:`albedo` interpolates the table with a
separable Catmull-Rom spline (C1, so its gradients in ``mu`` and ``alpha`` are continuous);
``E_avg`` is tabulated from the same spline, integrated exactly, so that the compensation
is consistent with the interpolated ``E``. The table is loaded on first use and cached; a
model without compensation never loads it.

The table entries come from a deterministic quadrature, not from Monte Carlo: the visible-
normal warp of the unit square (Heitz 2018 for GGX; Heitz & d'Eon 2014 for Beckmann) turns
the integral into ``E = integral over [0, 1]^2 of G2(wi, wo) / G1(wo) du`` (the integrand is
bounded by 1 and zero where ``wi`` is below the horizon), evaluated by a tensor
Gauss-Legendre rule (:func:`albedo_quadrature`).

References
----------
C. Kulla, A. Conty, "Revisiting Physically Based Shading at Imageworks", SIGGRAPH 2017
course "Physically Based Shading in Theory and Practice" (energy compensation, slides
"Multiple scattering" and "Fresnel").
E. Heitz, "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", JCGT 3(2),
2014 (height-correlated Smith, eq. 99).
E. Heitz, "Sampling the GGX Distribution of Visible Normals", JCGT 7(4), 2018.
E. Heitz, E. d'Eon, "Importance Sampling Microfacet-Based BSDFs using the Distribution of
Visible Normals", EGSR 2014.
E. Catmull, R. Rom, "A Class of Local Interpolating Splines", Computer Aided Geometric
Design, 1974.
"""

from __future__ import annotations

import functools
import math
from importlib import resources
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import masking as _masking
from . import ndf as _ndf
from . import sampling as _sampling
from ._numerics import COS_MIN, clamp_alpha, safe_div
from .frames import reflect

__all__ = [
    "LUT_FILE",
    "AlbedoLUT",
    "load_lut",
    "read_lut",
    "albedo",
    "albedo_avg",
    "albedo_quadrature",
    "albedo_table",
    "average_albedo",
    "directional_reflectance",
    "f_ms",
    "fresnel_avg",
    "fresnel_avg_schlick",
    "fresnel_ms",
    "catmull_rom_weights",
    "pad_linear",
]

#: File name of the shipped table, inside the package's ``data`` folder.
LUT_FILE = "albedo_lut.npz"

_INV_PI = 1.0 / math.pi


class AlbedoLUT(NamedTuple):
    """The directional-albedo table.

    Attributes
    ----------
    mu : numpy.ndarray, shape (n_mu,)
        ``cos(theta_o)`` at the nodes; ``sqrt(mu)`` is uniform on ``[0, 1]``.
    r : numpy.ndarray, shape (n_r,)
        Perceptual roughness, uniform on ``[0, 1]``; ``alpha = r^2``.
    E : dict
        ``{"ggx": (n_r, n_mu) array, "beckmann": ...}``: ``E[j, i] = E(mu[i], r[j]^2)``.
    E_avg : dict
        ``{"ggx": (n_r,) array, ...}``: ``2 integral E mu dmu`` of the interpolated ``E``.
    meta : dict
        Provenance: quadrature order, masking, parameterisation, error estimates.
    """

    mu: np.ndarray
    r: np.ndarray
    E: dict
    E_avg: dict
    meta: dict


def read_lut(path) -> AlbedoLUT:
    """Read an albedo table written by ``scripts/make_albedo_lut.py`` (a ``.npz`` file)."""
    with np.load(path, allow_pickle=False) as data:
        ndfs = tuple(str(name) for name in data["ndfs"])
        meta = {
            key[5:]: data[key].item() if data[key].ndim == 0 else data[key]
            for key in data.files
            if key.startswith("meta_")
        }
        for key in data.files:
            if key.startswith(("err_", "E_avg_direct_")):
                meta[key] = np.array(data[key])
        return AlbedoLUT(
            mu=np.array(data["mu"]),
            r=np.array(data["r"]),
            E={name: np.array(data[f"E_{name}"]) for name in ndfs},
            E_avg={name: np.array(data[f"E_avg_{name}"]) for name in ndfs},
            meta=meta,
        )


@functools.lru_cache(maxsize=1)
def load_lut() -> AlbedoLUT:
    """The shipped table, read on first use and cached (see ``scripts/make_albedo_lut.py``)."""
    path = resources.files("microfit").joinpath("data", LUT_FILE)
    if not path.is_file():
        raise FileNotFoundError(
            f"the albedo table {LUT_FILE} is missing from microfit/data; "
            "rebuild it with: python scripts/make_albedo_lut.py"
        )
    with resources.as_file(path) as file:
        return read_lut(file)


# ---------------------------------------------------------------------- quadrature
def albedo_quadrature(mu, alpha, *, ndf="ggx", n=256):
    """Directional albedo ``E(mu, alpha)`` (``F = 1``, height-correlated Smith) by quadrature.

    ``E = integral over [0, 1]^2 of G2(wi, wo) / G1(wo) [wi.z > 0] du`` with ``m`` the
    visible normal of ``u`` (:func:`microfit.sampling.sample_microfacet`) and
    ``wi = reflect(wo, m)``, by an ``n x n`` tensor Gauss-Legendre rule. Deterministic.
    The integrand has a kink where ``wi`` crosses the horizon, so the error falls only as
    about ``n^-2``: against ``n = 1024``, the 32 x 32 table at ``n = 256`` is off by
    2e-6 (median) and 1.2e-4 (worst cell) for GGX, 1e-6 and 1.2e-5 for Beckmann (see
    ``scripts/make_albedo_lut.py --check``).

    ``mu`` and ``alpha`` are scalars or arrays of one shape; ``mu`` is clamped to
    ``[1e-6, 1]`` (``E`` is continuous at ``mu = 0``).
    """
    mu = jnp.asarray(mu, dtype=float)
    alpha = jnp.asarray(alpha, dtype=float)
    mu, alpha = jnp.broadcast_arrays(mu, alpha)
    fn = functools.partial(_albedo_quadrature_1, ndf=ndf, n=n)
    return jax.vmap(fn)(mu.reshape(-1), alpha.reshape(-1)).reshape(mu.shape)


@functools.partial(jax.jit, static_argnames=("ndf", "n"))
def _albedo_quadrature_1(mu, alpha, *, ndf, n):
    x, w = np.polynomial.legendre.leggauss(n)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    u = jnp.stack(jnp.meshgrid(x, x, indexing="ij"), axis=-1)
    weights = jnp.asarray(np.outer(w, w))
    mu = jnp.clip(mu, 1e-6, 1.0)
    wo = jnp.stack([jnp.sqrt(1.0 - mu * mu), jnp.zeros_like(mu), mu])
    m = _sampling.sample_microfacet(wo, u, alpha, ndf=ndf, sampling="vndf")
    wi = reflect(wo, m)
    above = wi[..., 2] > 0
    wi = jnp.where(above[..., None], wi, jnp.asarray([0.0, 0.0, 1.0]))
    ratio = _masking.G_smith_correlated(wi, wo, alpha, ndf=ndf) * (
        1.0 + _ndf.Lambda(wo, alpha, ndf=ndf)
    )
    return jnp.sum(jnp.where(above, ratio, 0.0) * weights)


def albedo_table(mu, r, *, ndf="ggx", n=256, chunk=16):
    """``E[j, i] = E(mu[i], r[j]^2)`` by :func:`albedo_quadrature` (numpy, float64), any grid.

    ``r = 0`` is the perfect mirror, ``E = 1`` exactly, and is set so (the quadrature at
    ``alpha -> 0`` tends to 1 for every ``mu > 0``).
    """
    mu = np.asarray(mu, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    mm, rr = np.meshgrid(mu, r)
    flat_mu, flat_alpha = mm.reshape(-1), (rr * rr).reshape(-1)
    out = np.empty(flat_mu.size)
    for start in range(0, flat_mu.size, chunk):
        stop = min(start + chunk, flat_mu.size)
        out[start:stop] = np.asarray(
            albedo_quadrature(flat_mu[start:stop], flat_alpha[start:stop], ndf=ndf, n=n)
        )
    table = out.reshape(rr.shape)
    table[r == 0, :] = 1.0
    return table


def average_albedo(table):
    """``E_avg = 2 integral_0^1 E(mu) mu dmu`` of the Catmull-Rom interpolant of each row.

    ``table`` has shape ``(n_r, n_mu)`` on a grid uniform in ``s = sqrt(mu)`` over
    ``[0, 1]``, so ``E_avg = 4 integral_0^1 E(s) s^3 ds``. The interpolant is a cubic in
    ``s`` on each interval, so a 4-point Gauss rule per interval integrates ``E s^3``
    exactly.
    """
    table = np.asarray(table, dtype=np.float64)
    n_mu = table.shape[-1]
    x, w = np.polynomial.legendre.leggauss(4)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    t = (np.arange(n_mu - 1)[:, None] + x[None, :]).reshape(-1)
    s = t / (n_mu - 1)
    weights = np.tile(w, n_mu - 1) / (n_mu - 1)
    values = np.stack([_catmull_rom_1d_np(row, t) for row in table])
    return 4.0 * values @ (weights * s**3)


def _catmull_rom_1d_np(values, t):
    padded = pad_linear(values, 0)
    i = np.clip(np.floor(t).astype(int), 0, values.size - 2)
    wts = catmull_rom_weights(t - i, xp=np)
    return sum(wts[..., k] * padded[i + k] for k in range(4))


# ---------------------------------------------------------------------- interpolation
def catmull_rom_weights(f, xp=jnp):
    """Catmull-Rom weights of the four neighbours of a point at fraction ``f`` of its interval.

    Shape ``f.shape + (4,)``; ``xp`` is ``jax.numpy`` (differentiable) or ``numpy``.
    """
    f2 = f * f
    f3 = f2 * f
    return xp.stack(
        [
            0.5 * (-f3 + 2.0 * f2 - f),
            0.5 * (3.0 * f3 - 5.0 * f2 + 2.0),
            0.5 * (-3.0 * f3 + 4.0 * f2 + f),
            0.5 * (f3 - f2),
        ],
        axis=-1,
    )


def _locate(x, n):
    """Interval index (into the padded table) and fraction of ``x`` in [0, 1] on an n-point grid."""
    t = jnp.clip(x, 0.0, 1.0) * (n - 1)
    i = jnp.clip(jnp.floor(t), 0, n - 2)
    return i.astype(jnp.int32), t - i


def pad_linear(table, axis):
    """Extend a table by one linearly extrapolated entry at both ends of ``axis``."""
    table = np.moveaxis(np.asarray(table, dtype=np.float64), axis, 0)
    first = 2 * table[0] - table[1]
    last = 2 * table[-1] - table[-2]
    return np.moveaxis(np.concatenate([first[None], table, last[None]]), 0, axis)


@functools.lru_cache(maxsize=None)
def _padded(ndf):
    lut = load_lut()
    if ndf not in lut.E:
        raise ValueError(f"the albedo table has no {ndf!r} entry; it has {sorted(lut.E)}")
    e2 = pad_linear(pad_linear(lut.E[ndf], 0), 1)
    e1 = pad_linear(lut.E_avg[ndf], 0)
    return e2, e1, lut.mu.size, lut.r.size


def _r_of_alpha(alpha):
    return jnp.sqrt(clamp_alpha(alpha))


@functools.partial(jax.jit, static_argnames=("ndf",))
def albedo(mu, alpha, *, ndf="ggx"):
    """Interpolated directional albedo ``E(mu, alpha)`` from the shipped table.

    Separable Catmull-Rom interpolation in ``(sqrt(mu), r = sqrt(alpha))``: exact at the
    grid points, C1, differentiable in ``mu`` and ``alpha`` (the gradients are finite down
    to ``mu = COS_MIN`` and ``alpha = ALPHA_MIN``, below which the inputs are clamped), and
    clamped to ``[0, 1]`` against the interpolation's overshoot. Broadcasts.
    """
    _ndf.check_ndf(ndf)
    table, _, n_mu, n_r = _padded(ndf)
    mu = jnp.asarray(mu)
    alpha = jnp.asarray(alpha)
    dtype = jnp.result_type(mu, alpha, jnp.zeros(()).dtype)
    mu, alpha = jnp.broadcast_arrays(mu.astype(dtype), alpha.astype(dtype))
    i_mu, f_mu = _locate(jnp.sqrt(jnp.clip(mu, COS_MIN, 1.0)), n_mu)
    i_r, f_r = _locate(_r_of_alpha(alpha), n_r)
    taps = jnp.arange(4)
    flat = jnp.asarray(table, dtype).reshape(-1)
    rows = i_r[..., None, None] + taps[:, None]
    cols = i_mu[..., None, None] + taps[None, :]
    values = flat[rows * (n_mu + 2) + cols]  # (..., 4, 4)
    w_r, w_mu = catmull_rom_weights(f_r), catmull_rom_weights(f_mu)
    # Catmull-Rom overshoots the table by up to 3.4e-4 where E -> 1 (alpha -> 0, grazing
    # mu; measured by `microfit stress`): an albedo is clamped to [0, 1].
    return jnp.clip(jnp.einsum("...ab,...a,...b->...", values, w_r, w_mu), 0.0, 1.0)


@functools.partial(jax.jit, static_argnames=("ndf",))
def albedo_avg(alpha, *, ndf="ggx"):
    """Interpolated ``E_avg(alpha)`` (Catmull-Rom in ``r = sqrt(alpha)``, clamped to
    ``[0, 1]``). Differentiable."""
    _ndf.check_ndf(ndf)
    _, table, _, n_r = _padded(ndf)
    alpha = jnp.asarray(alpha)
    dtype = jnp.result_type(alpha, jnp.zeros(()).dtype)
    i_r, f_r = _locate(_r_of_alpha(alpha.astype(dtype)), n_r)
    values = jnp.asarray(table, dtype)[i_r[..., None] + jnp.arange(4)]
    return jnp.clip(jnp.sum(values * catmull_rom_weights(f_r), axis=-1), 0.0, 1.0)


# ---------------------------------------------------------------------- compensation
@functools.partial(jax.jit, static_argnames=("ndf",))
def f_ms(mu_i, mu_o, alpha, *, ndf="ggx"):
    """Kulla-Conty multiple-scattering lobe for ``F = 1``, in 1/sr.

    ``(1 - E(mu_i)) (1 - E(mu_o)) / (pi (1 - E_avg))``; reciprocal, and
    ``integral f_ms cos(theta_i) dwi = 1 - E(mu_o)``. Zero where ``1 - E_avg`` vanishes
    (the mirror limit, ``alpha -> 0``); ``1 - E`` is clamped at 0 against interpolation
    overshoot.
    """
    one_minus_i = jnp.maximum(1.0 - albedo(mu_i, alpha, ndf=ndf), 0.0)
    one_minus_o = jnp.maximum(1.0 - albedo(mu_o, alpha, ndf=ndf), 0.0)
    one_minus_avg = jnp.maximum(1.0 - albedo_avg(alpha, ndf=ndf), 0.0)
    return safe_div(one_minus_i * one_minus_o * _INV_PI, one_minus_avg)


def fresnel_avg_schlick(f0, f90=1.0):
    """``F_avg = 2 integral F(mu) mu dmu`` of Schlick's Fresnel: ``f0 + (f90 - f0) / 21``.

    (``2 integral_0^1 (1 - mu)^5 mu dmu = 2 B(2, 6) = 1/21``; Kulla & Conty 2017.)
    """
    f0 = jnp.asarray(f0)
    return f0 + (jnp.asarray(f90) - f0) / 21.0


def fresnel_avg(fresnel, n=32):
    """``F_avg = 2 integral_0^1 F(mu) mu dmu`` of any Fresnel function, by Gauss-Legendre.

    ``fresnel`` maps an array of ``n`` cosines (shape ``(n,)``) to reflectances whose
    first axis is the cosine (shape ``(n, ...)``); the result has the trailing shape.
    Differentiable in the Fresnel parameters. For Schlick use :func:`fresnel_avg_schlick`.
    """
    x, w = np.polynomial.legendre.leggauss(n)
    mu = 0.5 * (x + 1.0)
    values = fresnel(jnp.asarray(mu))
    weights = jnp.asarray(mu * w, dtype=values.dtype)  # 2 * (w / 2) * mu
    return jnp.tensordot(weights, values, axes=(0, 0))


def fresnel_ms(F_avg, E_avg):
    """Kulla-Conty colour factor ``F_avg^2 E_avg / (1 - F_avg (1 - E_avg))`` (1 for F = 1)."""
    return F_avg * F_avg * E_avg / (1.0 - F_avg * (1.0 - E_avg))


# ---------------------------------------------------------------------- furnace
def directional_reflectance(model, params, mu_o, *, order=96, n_smooth=64, split=False):
    """``integral f(wi, wo) cos(theta_i) dwi`` of a :class:`microfit.Model`, per channel.

    The white-furnace quantity (1 for a lossless white surface). ``wo`` lies at
    ``cos(theta_o) = mu_o`` in the x-z plane. Deterministic: the single-scattering specular
    lobe is integrated over the visible-normal warp of the unit square
    (:meth:`~microfit.Model.sample`, ``order x order`` Gauss-Legendre, integrand
    ``f cos / pdf``); the smooth remainder (the compensation lobe and the Lambertian lobe,
    ``f`` minus the specular lobe) by Gauss-Legendre in ``(mu_i, phi_i)`` with ``n_smooth``
    nodes in ``mu_i``. Accurate to about 1e-4 at the defaults (the specular integrand has a
    kink at the horizon). With ``split=True`` returns ``(specular, remainder)``, whose sum
    is the total. Jitted; ``model`` is static.
    """
    specular, rest = _directional_reflectance(model, params, jnp.asarray(mu_o), order, n_smooth)
    return (specular, rest) if split else specular + rest


@functools.partial(jax.jit, static_argnums=(0, 3, 4))
def _directional_reflectance(model, params, mu_o, order, n_smooth):
    import dataclasses

    specular = dataclasses.replace(model, multiscatter=False, diffuse=False)
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(params), mu_o)
    x, w = np.polynomial.legendre.leggauss(order)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    u = jnp.asarray(np.stack(np.meshgrid(x, x, indexing="ij"), axis=-1).reshape(-1, 2), dtype)
    weights = jnp.asarray(np.outer(w, w).reshape(-1), dtype)
    mu_o = jnp.clip(mu_o.astype(dtype), 1e-6, 1.0)
    wo = jnp.stack([jnp.sqrt(1.0 - mu_o * mu_o), jnp.zeros_like(mu_o), mu_o])
    wi, pdf = specular.traced_sample("vndf", params, wo, u)
    wo_b = jnp.broadcast_to(wo, wi.shape)
    f = specular.traced_eval(params, wi, wo_b)
    ok = pdf > 0
    ratio = jnp.where(ok, wi[:, 2] / jnp.where(ok, pdf, 1.0), 0.0)
    total = jnp.sum(f * (ratio * weights)[:, None], axis=0)
    rest = jnp.zeros_like(total)
    if model.multiscatter or model.diffuse:
        xm, wm = np.polynomial.legendre.leggauss(n_smooth)
        xp, wp = np.polynomial.legendre.leggauss(8)
        mu_i = 0.5 * (xm + 1.0)
        phi = np.pi * (xp + 1.0)  # [0, 2 pi]
        mm, pp = np.meshgrid(mu_i, phi, indexing="ij")
        sin_i = np.sqrt(1.0 - mm * mm)
        wi_s = jnp.asarray(
            np.stack([sin_i * np.cos(pp), sin_i * np.sin(pp), mm], axis=-1).reshape(-1, 3), dtype
        )
        w_s = jnp.asarray((np.outer(0.5 * wm, np.pi * wp) * mm).reshape(-1), dtype)
        wo_s = jnp.broadcast_to(wo, wi_s.shape)
        smooth = model.traced_eval(params, wi_s, wo_s) - specular.traced_eval(params, wi_s, wo_s)
        rest = jnp.sum(smooth * w_s[:, None], axis=0)
    return total, rest
