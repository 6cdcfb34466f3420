"""Masking-shadowing: ordering of the Smith forms, the Schlick-k variants of the card."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from helpers import NDFS, random_direction_pairs, random_upper_directions, sph
from microfit import masking, ndf

pytestmark = pytest.mark.precision("float64")


@pytest.mark.parametrize("name", NDFS)
def test_separable_le_correlated_le_min_G1_le_one(name):
    """G1(wi) G1(wo) <= 1/(1 + Li + Lo) <= min(G1(wi), G1(wo)) <= 1, Lambda >= 0.

    (Heitz 2014 eqs. 98-99: (1 + Li)(1 + Lo) = 1 + Li + Lo + Li Lo, so the height-correlated
    form shadows *less* than the separable one, which counts the correlated heights twice.
    The [core] issue text states the first inequality the other way round; it is this way.)
    """
    wi, wo = random_direction_pairs(5, 400, min_cos=1e-3)
    n_strict = 0
    for ax, ay in [(0.01, None), (0.3, None), (1.0, None), (0.5, 0.05), (0.02, 0.8)]:
        corr = np.asarray(masking.G_smith_correlated(wi, wo, ax, ay, ndf=name))
        sep = np.asarray(masking.G_smith_separable(wi, wo, ax, ay, ndf=name))
        g1 = np.minimum(ndf.G1(wi, ax, ay, ndf=name), ndf.G1(wo, ax, ay, ndf=name))
        assert np.all(sep > 0)
        assert np.all(sep <= corr * (1 + 1e-15))
        assert np.all(corr <= g1 * (1 + 1e-15)) and np.all(g1 <= 1.0)
        # strictly ordered wherever both directions are masked at all
        both = (np.asarray(ndf.Lambda(wi, ax, ay, ndf=name)) > 1e-6) & (
            np.asarray(ndf.Lambda(wo, ax, ay, ndf=name)) > 1e-6
        )
        assert np.all(sep[both] < corr[both])
        n_strict += both.sum()
    assert n_strict > 500


@pytest.mark.parametrize("name", NDFS)
def test_smith_forms_agree_when_one_direction_is_the_normal(name):
    """Lambda(normal) = 0, so both forms reduce to G1 of the other direction."""
    w = random_upper_directions(np.random.default_rng(1), 50, 1e-3)
    n = np.broadcast_to([0.0, 0.0, 1.0], w.shape)
    g1 = np.asarray(ndf.G1(w, 0.4, ndf=name))
    np.testing.assert_allclose(masking.G_smith_correlated(n, w, 0.4, ndf=name), g1, rtol=1e-14)
    np.testing.assert_allclose(masking.G_smith_separable(w, n, 0.4, ndf=name), g1, rtol=1e-14)


def test_schlick_k_is_the_cards_formula():
    r = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(masking.schlick_k(r, "direct"), (r + 1.0) ** 2 / 8.0, rtol=1e-15)
    np.testing.assert_allclose(masking.schlick_k(r, "ibl"), r * r / 2.0, rtol=1e-15)
    with pytest.raises(ValueError, match="direct.*ibl"):
        masking.schlick_k(0.5, "area")


def test_G1_schlick_is_the_cards_formula():
    """G1 = NdotV / (NdotV (1 - k) + k): 1 at the normal, k-independent shape checks."""
    c = np.linspace(0.01, 1.0, 50)
    for k in (0.0, 0.125, 0.3, 0.5):
        g = np.asarray(masking.G1_schlick(c, k))
        np.testing.assert_allclose(g, c / (c * (1.0 - k) + k), rtol=1e-14)
        assert g[-1] == pytest.approx(1.0, abs=1e-15)
        assert np.all(np.diff(g) >= 0)


def test_schlick_ibl_at_alpha_one_is_smith_ggx():
    """With alpha = 1, k = alpha/2 = 1/2 and Smith-GGX G1 = 2c/(1+c) = Schlick G1 exactly."""
    w = random_upper_directions(np.random.default_rng(2), 50, 0.01)
    np.testing.assert_allclose(
        masking.G1_schlick(w[:, 2], masking.schlick_k(1.0, "ibl")), ndf.G1(w, 1.0), rtol=1e-13
    )


@pytest.mark.parametrize("anisotropic", [False, True])
@pytest.mark.parametrize("convention", ["squared", "linear"])
@pytest.mark.parametrize("lighting", ["direct", "ibl"])
def test_model_schlick_masking_uses_perceptual_roughness(lighting, convention, anisotropic):
    """The model's Schlick-k G is the card's G1(NdotL) G1(NdotV), with r the perceptual
    roughness of the model's convention (of sqrt(ax ay) when anisotropic).

    Compared through the ratio to the same model with height-correlated Smith masking: D and
    F cancel, so only G is tested.
    """
    kw = dict(ndf="ggx", anisotropic=anisotropic, roughness_convention=convention)
    schlick = microfit.Model(masking=f"schlick-{lighting}", **kw)
    smith = microfit.Model(masking="smith-correlated", **kw)
    if anisotropic:
        ax, ay = 0.36, 0.09
        roughness = dict(alpha_x=ax, alpha_y=ay, rotation=0.0)
        alpha = math.sqrt(ax * ay)
    else:
        ax, ay = 0.3, None
        roughness = dict(alpha=ax)
        alpha = ax
    r = math.sqrt(alpha) if convention == "squared" else alpha
    k = (r + 1.0) ** 2 / 8.0 if lighting == "direct" else r * r / 2.0
    wi, wo = random_direction_pairs(3, 64, min_cos=0.05)
    f_schlick = np.asarray(schlick.eval(schlick.params(f0=0.9, **roughness), wi, wo))[:, 0]
    f_smith = np.asarray(smith.eval(smith.params(f0=0.9, **roughness), wi, wo))[:, 0]
    g1_card = lambda c: c / (c * (1.0 - k) + k)  # noqa: E731
    g_card = g1_card(wi[:, 2]) * g1_card(wo[:, 2])
    g_smith = np.asarray(masking.G_smith_correlated(wi, wo, ax, ay))
    np.testing.assert_allclose(f_schlick / f_smith, g_card / g_smith, rtol=1e-12)


_grad_sep = jax.jit(
    jax.grad(lambda w, a, name: jnp.sum(masking.G_smith_separable(w, w, a, ndf=name)), argnums=1),
    static_argnums=2,
)


def test_masking_is_finite_at_grazing_float32():
    theta = np.radians([89.0, 89.9, 89.99])
    w = jnp.asarray(sph(theta, 0.3), jnp.float32)
    for name in NDFS:
        for alpha in (1e-4, 1.0):
            g = masking.G_smith_correlated(w, w[::-1], jnp.float32(alpha), ndf=name)
            assert g.dtype == jnp.float32 and np.all(np.isfinite(g)) and np.all(g > 0)
            dg = _grad_sep(w, jnp.float32(alpha), name)
            assert dg.dtype == jnp.float32 and np.isfinite(dg)
