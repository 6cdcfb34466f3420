"""Fresnel: limits, dielectric/conductor consistency, an independent complex-arithmetic
reference, F0 <-> IOR round trips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fresnel_complex

from microfit import fresnel

pytestmark = pytest.mark.precision("float64")

COS = np.linspace(0.0, 1.0, 201)


@pytest.mark.parametrize("eta, k", [(0.18, 3.4), (0.27, 2.8), (1.1, 1.3), (2.9, 0.5), (1.5, 0.0)])
def test_conductor_matches_complex_fresnel_equations(eta, k):
    ref = fresnel_complex(COS, eta + 1j * k)
    np.testing.assert_allclose(fresnel.conductor(COS, eta, k), ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("eta", [1.0001, 1.33, 1.5, 2.4, 4.0])
def test_dielectric_matches_complex_fresnel_equations(eta):
    np.testing.assert_allclose(fresnel.dielectric(COS, eta), fresnel_complex(COS, eta),
                               rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("eta", [0.5, 0.75, 1.2, 1.5, 3.0])
def test_conductor_with_k_zero_is_the_dielectric(eta):
    np.testing.assert_allclose(fresnel.conductor(COS, eta, 0.0), fresnel.dielectric(COS, eta),
                               rtol=1e-12, atol=1e-14)


def test_normal_incidence_matches_f0_formulas():
    for eta in (1.2, 1.5, 2.4, 0.7):
        assert float(fresnel.dielectric(1.0, eta)) == pytest.approx(float(fresnel.f0_from_ior(eta)),
                                                                    rel=1e-13)
    for eta, k in ((0.18, 3.4), (1.1, 1.3), (2.9, 0.0)):
        assert float(fresnel.conductor(1.0, eta, k)) == pytest.approx(
            float(fresnel.f0_from_conductor(eta, k)), rel=1e-13
        )
    # and both equal |(n - 1)/(n + 1)|^2 of the complex index
    assert float(fresnel.f0_from_conductor(0.18, 3.4)) == pytest.approx(
        abs((0.18 + 3.4j - 1) / (0.18 + 3.4j + 1)) ** 2, rel=1e-14
    )


def test_grazing_incidence_reflects_everything():
    for eta in (1.5, 0.7):
        assert float(fresnel.dielectric(0.0, eta)) == pytest.approx(1.0, abs=1e-15)
    assert float(fresnel.conductor(0.0, 0.18, 3.4)) == pytest.approx(1.0, abs=1e-15)


def test_schlick_limits_and_rgb_broadcasting():
    f0 = np.array([0.95, 0.64, 0.54])
    f90 = np.array([1.0, 0.9, 0.8])
    np.testing.assert_allclose(fresnel.schlick(1.0, f0, f90), f0, rtol=1e-15)
    np.testing.assert_allclose(fresnel.schlick(0.0, f0, f90), f90, rtol=1e-15)
    np.testing.assert_allclose(fresnel.schlick(0.0, f0), 1.0, rtol=1e-15)
    out = fresnel.schlick(COS[:, None], f0)
    assert out.shape == (COS.size, 3)
    assert np.all(np.diff(np.asarray(out), axis=0) <= 1e-15)  # decreasing in cos
    # (1 - cos)^5 exactly
    np.testing.assert_allclose(fresnel.schlick(COS, 0.0, 1.0), (1.0 - COS) ** 5, rtol=1e-12,
                               atol=1e-300)


def test_dielectric_total_internal_reflection():
    """eta < 1: F = 1 beyond the critical angle sin(theta_c) = eta, < 1 before it."""
    grad = jax.jit(jax.grad(lambda e: jnp.sum(fresnel.dielectric(jnp.asarray(COS), e))))
    for eta in (0.5, 0.667, 0.9):
        cos_c = np.sqrt(1.0 - eta * eta)
        r = np.asarray(fresnel.dielectric(COS, eta))
        inside, outside = COS < cos_c - 1e-9, COS > cos_c + 1e-9
        assert np.all(r[inside] == 1.0) and np.all(r[outside] < 1.0)
        # reciprocity of the interface: R(eta, theta_i) = R(1/eta, theta_t)
        cos_t = np.sqrt(np.maximum(1.0 - (1.0 - COS**2) / eta**2, 0.0))
        back = np.asarray(fresnel.dielectric(cos_t, 1.0 / eta))
        np.testing.assert_allclose(r[outside], back[outside], rtol=1e-12)
        # the gradient through the TIR branch is finite (double where)
        assert np.isfinite(grad(eta))


def test_f0_ior_round_trip():
    eta = np.linspace(1.0, 4.0, 61)
    f0 = np.asarray(fresnel.f0_from_ior(eta))
    np.testing.assert_allclose(fresnel.ior_from_f0(f0), eta, rtol=1e-12)
    f0s = np.linspace(0.0, 0.9, 46)
    np.testing.assert_allclose(fresnel.f0_from_ior(fresnel.ior_from_f0(f0s)), f0s, rtol=1e-12,
                               atol=1e-15)
    assert float(fresnel.f0_from_ior(1.5)) == pytest.approx(0.04, rel=1e-12)
    # the dielectric and its inverse interface share F0
    assert float(fresnel.f0_from_ior(1.5)) == pytest.approx(float(fresnel.f0_from_ior(1 / 1.5)))


def test_conductor_gradients_are_finite_including_k_zero():
    c = jnp.asarray(COS)
    grad = jax.jit(jax.grad(lambda e, kk: jnp.sum(fresnel.conductor(c, e, kk)), argnums=(0, 1)))
    for eta, k in ((0.18, 3.4), (1.5, 0.0), (0.7, 0.0)):
        g_eta, g_k = grad(eta, k)
        assert np.isfinite(g_eta) and np.isfinite(g_k)
