"""Roughness conventions and anisotropy parameterisations: round trips and their sources."""

import math

import numpy as np
import pytest

import microfit
from helpers import random_direction_pairs
from microfit import roughness as rough

R = np.linspace(0.05, 1.0, 20)


@pytest.mark.parametrize("convention", ["squared", "linear"])
def test_perceptual_roughness_round_trip(convention):
    alpha = np.asarray(rough.roughness_to_alpha(R, convention))
    np.testing.assert_allclose(alpha, R**2 if convention == "squared" else R, rtol=1e-15)
    np.testing.assert_allclose(rough.alpha_to_roughness(alpha, convention), R, rtol=1e-14)
    with pytest.raises(ValueError, match="squared.*linear"):
        rough.roughness_to_alpha(0.5, "cubic")


def test_gltf_anisotropy_matches_the_extension_and_round_trips():
    """KHR_materials_anisotropy: alpha_t = mix(r^2, 1, strength^2), alpha_b = r^2, rotation
    counter-clockwise from the tangent (Khronos glTF extension README)."""
    r, s = np.meshgrid(np.linspace(0.1, 0.95, 9), np.linspace(0.0, 1.0, 11))
    at, ab, rot = (np.asarray(x) for x in rough.gltf_to_alpha(r, s, 0.7))
    np.testing.assert_allclose(ab, r**2, rtol=1e-15)
    np.testing.assert_allclose(at, r**2 * (1 - s**2) + 1.0 * s**2, rtol=1e-14)
    assert np.all(at >= ab) and np.all(rot == 0.7)
    r2, s2, rot2 = (np.asarray(x) for x in rough.alpha_to_gltf(at, ab, rot))
    np.testing.assert_allclose(r2, r, rtol=1e-13)
    np.testing.assert_allclose(s2, s, rtol=1e-12, atol=1e-7)  # sqrt near s = 0
    np.testing.assert_allclose(rot2, rot, rtol=1e-15)
    # strength 0 is isotropic
    at0, ab0, _ = rough.gltf_to_alpha(0.4, 0.0)
    assert float(at0) == float(ab0) == pytest.approx(0.16)


def test_gltf_inverse_of_a_lobe_stretched_along_y_is_the_same_brdf():
    """alpha_y > alpha_x has no direct glTF form: the axes swap and the rotation turns by
    pi/2. The model must give the same BRDF for both descriptions."""
    ax, ay, rot = 0.05, 0.4, 0.3
    r, s, rot_g = rough.alpha_to_gltf(ax, ay, rot)
    at, ab, rot2 = rough.gltf_to_alpha(r, s, rot_g)
    assert float(at) == pytest.approx(ay) and float(ab) == pytest.approx(ax)
    assert float(rot2) == pytest.approx(rot + 0.5 * math.pi)
    model = microfit.Model(anisotropic=True)
    wi, wo = random_direction_pairs(4, 64)
    a = model.eval(model.params(alpha_x=ax, alpha_y=ay, rotation=rot, f0=0.9), wi, wo)
    b = model.eval(model.params(alpha_x=float(at), alpha_y=float(ab), rotation=float(rot2),
                                f0=0.9), wi, wo)
    np.testing.assert_allclose(b, a, rtol=1e-12)


def test_openpbr_anisotropy_matches_the_spec_and_round_trips():
    """OpenPBR Surface, specular_roughness_anisotropy: alpha_t = r^2 sqrt(2/(1+(1-a)^2)),
    alpha_b = (1-a) alpha_t, so alpha_t^2 + alpha_b^2 = 2 r^4 for every a (the spec's
    invariant, its "average roughness")."""
    r, a = np.meshgrid(np.linspace(0.1, 1.0, 10), np.linspace(0.0, 0.95, 12))
    at, ab = (np.asarray(x) for x in rough.openpbr_to_alpha(r, a))
    np.testing.assert_allclose(at**2 + ab**2, 2 * r**4, rtol=1e-13)
    np.testing.assert_allclose(ab / at, 1 - a, rtol=1e-13)
    np.testing.assert_allclose(rough.openpbr_to_alpha(r, 0.0), (r**2, r**2), rtol=1e-14)
    r2, a2 = (np.asarray(x) for x in rough.alpha_to_openpbr(at, ab))
    np.testing.assert_allclose(r2, r, rtol=1e-13)
    np.testing.assert_allclose(a2, a, rtol=1e-12, atol=1e-15)


def test_disney_anisotropy_matches_burley_and_round_trips():
    """Burley 2012: aspect = sqrt(1 - 0.9 anisotropic), ax = r^2/aspect, ay = r^2 aspect, so
    ax ay = r^4 and ay/ax = 1 - 0.9 anisotropic."""
    r, an = np.meshgrid(np.linspace(0.1, 1.0, 10), np.linspace(0.0, 1.0, 11))
    ax, ay = (np.asarray(x) for x in rough.disney_to_alpha(r, an))
    np.testing.assert_allclose(ax * ay, r**4, rtol=1e-13)
    np.testing.assert_allclose(ay / ax, 1 - 0.9 * an, rtol=1e-13)
    r2, an2 = (np.asarray(x) for x in rough.alpha_to_disney(ax, ay))
    np.testing.assert_allclose(r2, r, rtol=1e-13)
    np.testing.assert_allclose(an2, an, rtol=1e-12, atol=1e-14)


def test_kulla_anisotropy_matches_the_source_and_round_trips():
    """Kulla & Conty 2017 / Filament: at = alpha (1 + a), ab = alpha (1 - a)."""
    alpha, an = np.meshgrid(np.linspace(0.01, 0.5, 10), np.linspace(-0.9, 0.9, 13))
    at, ab = (np.asarray(x) for x in rough.kulla_to_alpha(alpha, an))
    np.testing.assert_allclose(0.5 * (at + ab), alpha, rtol=1e-14)
    np.testing.assert_allclose((at - ab) / (at + ab), an, rtol=1e-12, atol=1e-15)
    alpha2, an2 = (np.asarray(x) for x in rough.alpha_to_kulla(at, ab))
    np.testing.assert_allclose(alpha2, alpha, rtol=1e-14)
    np.testing.assert_allclose(an2, an, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    "to_alpha, args",
    [
        (rough.gltf_to_alpha, (0.5, 0.0)),
        (rough.openpbr_to_alpha, (0.5, 0.0)),
        (rough.disney_to_alpha, (0.5, 0.0)),
        (rough.kulla_to_alpha, (0.25, 0.0)),
    ],
)
def test_zero_anisotropy_is_the_isotropic_alpha(to_alpha, args):
    ax, ay = to_alpha(*args)[:2]
    assert float(ax) == pytest.approx(0.25) and float(ay) == pytest.approx(0.25)
