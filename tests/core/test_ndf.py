"""NDFs: normalisation, visible-normal normalisation, Lambda accuracy, symmetries."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from helpers import (
    NDFS,
    roughness_cases,
    slope_space_rule,
    sph,
    unit,
    view_directions,
)
from microfit import ndf

pytestmark = pytest.mark.precision("float64")

#: Normalisation tolerance. The slope-space rule with ``N_NODES`` nodes per interval is
#: converged to ~1e-8 for D and ~1e-7 for the visible normals (measured worst over these
#: cases: GGX 1e-15 / 3e-11, Beckmann 7e-9 / 1e-7), so 1e-6 fails on an NDF error of
#: 1e-6, not on the quadrature.
TOL = 1e-6
N_NODES = 32

ISO_ANISO = ("iso", "aniso")


def _cases(kind):
    return [c for c in roughness_cases() if (c[1] is None) == (kind == "iso")]


@pytest.mark.parametrize("kind", ISO_ANISO)
@pytest.mark.parametrize("name", NDFS)
def test_D_projected_area_is_one(name, kind):
    """Integral of D(m) cos(theta_m) over the hemisphere = 1 (Walter 2007 eq. 4)."""
    normal = np.array([0.0, 0.0, 1.0])
    d_fn = jax.jit(lambda m, ax, ay: ndf.D(m, ax, ay, ndf=name))
    if kind == "iso":
        d_fn = jax.jit(lambda m, ax, ay: ndf.D(m, ax, None, ndf=name))
    errors = {}
    for ax, ay in _cases(kind):
        ay_rule = ax if ay is None else ay
        m, w = slope_space_rule(normal, ax, ay_rule, N_NODES)
        d = np.asarray(d_fn(jnp.asarray(m), ax, ay_rule))
        integral = float(np.sum(w * d * m[..., 2]))
        errors[(ax, ay)] = integral - 1.0
    worst = max(errors, key=lambda k: abs(errors[k]))
    assert abs(errors[worst]) < TOL, f"{name}: integral - 1 = {errors[worst]:.3e} at {worst}"


@pytest.mark.parametrize("kind", ISO_ANISO)
@pytest.mark.parametrize("name", NDFS)
def test_visible_normals_are_normalised(name, kind):
    """Integral of G1(wo) max(0, wo.m) D(m) dm = cos(theta_o) (Heitz 2014 eq. 16).

    Checks D and Lambda together: a Lambda that is not Smith's for this D fails.
    """
    wos = view_directions()  # theta_o up to 85 degrees, four azimuths
    d_fn = jax.jit(lambda m, ax, ay: ndf.D(m, ax, None if kind == "iso" else ay, ndf=name))
    g1_fn = jax.jit(lambda w, ax, ay: ndf.G1(w, ax, None if kind == "iso" else ay, ndf=name))
    worst = (0.0, None)
    for ax, ay in _cases(kind):
        ay_rule = ax if ay is None else ay
        m, w = slope_space_rule(wos, ax, ay_rule, N_NODES)  # (V, P, 3), (V, P)
        d = np.asarray(d_fn(jnp.asarray(m), ax, ay_rule))
        g1 = np.asarray(g1_fn(jnp.asarray(wos), ax, ay_rule))
        dot = np.maximum(0.0, np.einsum("vk,vpk->vp", wos, m))
        integral = g1 * np.sum(w * dot * d, axis=-1)
        err = np.abs(integral - wos[:, 2])
        if err.max() > abs(worst[0]):
            worst = (err.max(), (ax, ay, np.degrees(np.arccos(wos[err.argmax(), 2]))))
    assert worst[0] < TOL, f"{name}: |integral - cos| = {worst[0]:.3e} at (ax, ay, theta) " + str(
        worst[1]
    )


@pytest.mark.parametrize("name", NDFS)
def test_D_is_zero_below_horizon_and_symmetric(name):
    rng = np.random.default_rng(3)
    m = unit(rng.normal(size=(200, 3)))
    m[:, 2] = np.abs(m[:, 2]) + 1e-3
    m = unit(m)
    ax, ay = 0.4, 0.1
    d = np.asarray(ndf.D(m, ax, ay, ndf=name))
    assert np.all(d >= 0) and np.all(d[m[:, 2] > 0.9] > 0)
    below = m * np.array([1.0, 1.0, -1.0])
    assert np.all(np.asarray(ndf.D(below, ax, ay, ndf=name)) == 0.0)
    # mirror symmetry about both tangent axes
    for flip in ([-1.0, 1.0, 1.0], [1.0, -1.0, 1.0]):
        np.testing.assert_allclose(ndf.D(m * np.array(flip), ax, ay, ndf=name), d, rtol=1e-13)
    # swapping the axes and the roughnesses is a 90 degree rotation of the surface
    np.testing.assert_allclose(ndf.D(m[:, [1, 0, 2]], ay, ax, ndf=name), d, rtol=1e-13)
    # the isotropic form equals the anisotropic one with ax = ay, and is rotation invariant
    iso = np.asarray(ndf.D(m, 0.3, ndf=name))
    np.testing.assert_allclose(ndf.D(m, 0.3, 0.3, ndf=name), iso, rtol=1e-13)
    c, s = math.cos(0.9), math.sin(0.9)
    rot = m @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(ndf.D(rot, 0.3, ndf=name), iso, rtol=1e-12)


@pytest.mark.parametrize("name", NDFS)
def test_Lambda_and_G1_basic_properties(name):
    """Lambda(normal) = 0, G1 decreases towards grazing, G1 in (0, 1], iso = aniso(ax = ay)."""
    theta = np.radians(np.linspace(0.0, 89.9, 200))
    w = sph(theta, 0.7)
    lam = np.asarray(ndf.Lambda(w, 0.3, ndf=name))
    g1 = np.asarray(ndf.G1(w, 0.3, ndf=name))
    assert abs(lam[0]) < 1e-15 and abs(g1[0] - 1.0) < 1e-15
    assert np.all(np.diff(g1) <= 1e-15) and np.all(g1 > 0) and np.all(g1 <= 1.0)
    np.testing.assert_allclose(ndf.Lambda(w, 0.3, 0.3, ndf=name), lam, rtol=1e-13, atol=1e-300)
    # Lambda depends on the roughness projected on the azimuth only (Heitz 2014 eq. 80):
    # along x it sees alpha_x, along y alpha_y
    wx, wy = sph(theta, 0.0), sph(theta, 0.5 * math.pi)
    np.testing.assert_allclose(
        ndf.Lambda(wx, 0.3, 0.05, ndf=name), ndf.Lambda(wx, 0.3, ndf=name), rtol=1e-12, atol=1e-300
    )
    np.testing.assert_allclose(
        ndf.Lambda(wy, 0.05, 0.3, ndf=name), ndf.Lambda(wy, 0.3, ndf=name), rtol=1e-12, atol=1e-300
    )


def test_ggx_Lambda_satisfies_its_quadratic():
    """GGX Lambda solves Lambda (1 + Lambda) = t / 4 with t = alpha^2 tan^2 (any algebraic form)."""
    theta = np.radians(np.linspace(0.0, 89.99, 300))
    for alpha in (1e-4, 0.05, 0.5, 1.0):
        w = sph(theta, 0.3)
        lam = np.asarray(ndf.Lambda_ggx(w, alpha))
        t = alpha**2 * np.tan(theta) ** 2
        np.testing.assert_allclose(lam * (1.0 + lam), t / 4.0, rtol=1e-12, atol=1e-300)


def test_beckmann_Lambda_matches_erf_form():
    """Exact Beckmann Lambda = (erf(a) - 1)/2 + exp(-a^2) / (2 a sqrt(pi)), a = 1/(alpha tan).

    Reference evaluated with scipy's erf in float64 where that form is accurate (a <= 4).
    """
    theta = np.radians(np.linspace(2.0, 89.99, 300))
    for alpha in (0.05, 0.3, 1.0):
        a = 1.0 / (alpha * np.tan(theta))
        keep = a <= 4.0
        ref = (erf(a) - 1.0) / 2.0 + np.exp(-a * a) / (2.0 * a * math.sqrt(math.pi))
        lam = np.asarray(ndf.Lambda_beckmann(sph(theta, 1.1), alpha))
        np.testing.assert_allclose(lam[keep], ref[keep], rtol=1e-9, atol=1e-15)
        assert np.all(lam >= 0) and np.all(np.diff(lam) >= 0)


def test_beckmann_walter_approximation_within_stated_error():
    """Walter 2007 eq. 27: the rational G1 is within 0.35 % of the exact one, for all a."""
    theta = np.radians(np.linspace(0.5, 89.99, 2000))
    for alpha in (0.01, 0.2, 1.0):
        w = sph(theta, 0.4)
        g_exact = 1.0 / (1.0 + np.asarray(ndf.Lambda_beckmann(w, alpha)))
        g_walter = 1.0 / (1.0 + np.asarray(ndf.Lambda_beckmann_walter(w, alpha)))
        rel = np.abs(g_walter / g_exact - 1.0)
        assert rel.max() < 0.0035, f"alpha={alpha}: max rel error {rel.max():.4%}"


def test_ggx_Lambda_small_t_float32_accuracy():
    """Lambda_ggx keeps its relative accuracy in float32 for small t (no cancellation)."""
    theta = np.radians(np.logspace(-4, np.log10(89.0), 200))
    w32 = sph(theta, 0.25).astype(np.float32)
    for alpha in (1e-4, 1e-2, 1.0):
        lam32 = ndf.Lambda_ggx(jnp.asarray(w32), jnp.float32(alpha))
        assert lam32.dtype == jnp.float32
        a64 = np.float64(np.float32(alpha))
        lam64 = np.asarray(ndf.Lambda_ggx(jnp.asarray(w32, jnp.float64), a64))
        assert np.all(lam64 > 0)
        rel = np.abs(np.asarray(lam32, np.float64) / lam64 - 1.0)
        assert rel.max() < 1e-5, f"alpha={alpha}: float32 rel error {rel.max():.2e}"


def test_unknown_ndf_raises():
    with pytest.raises(ValueError, match="ggx.*beckmann"):
        ndf.D(np.array([0.0, 0.0, 1.0]), 0.1, ndf="phong")
