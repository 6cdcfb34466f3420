"""data_synth.presets and data_synth.spectra: metal F0 from spectral IOR vs published values.

Published linear-RGB F0 (Rec.709 primaries): T. Akenine-Moller, E. Haines, N. Hoffman et al.,
*Real-Time Rendering*, 4th ed., CRC Press, 2018, table 9.2 ("F0 values for metals", linear
values). The table clips gold's red to 1.000; the spectral integration gives 1.022 there,
outside the Rec.709 gamut, and the presets clip it the same way.

The older table of N. Hoffman, "Background: Physically-Based Shading", SIGGRAPH 2010 course
notes, table 1 (also Real-Time Rendering, 3rd ed., table 7.3) gives gold (1.00, 0.71, 0.29) and
silver (0.95, 0.93, 0.88): 0.07 and 0.035 away from this computation (copper and aluminium
agree). That is a different optical-constant data set, not an integration setting: the step
(1 vs 5 nm) and the white normalisation change the result by < 1e-3, the illuminant (D65, D50
or E, each white-normalised) moves gold's green and blue by < 0.02. The 4th edition's values
agree with the luxpop / Mitsuba tables used here to 0.001.
"""

import math

import numpy as np
import pytest

from data_synth import presets, spectra
from helpers import loaded_packages

#: Real-Time Rendering, 4th ed., table 9.2 (linear RGB).
PUBLISHED_F0 = {
    "gold": (1.000, 0.782, 0.344),
    "silver": (0.972, 0.960, 0.915),
    "copper": (0.955, 0.638, 0.538),
    "aluminium": (0.913, 0.922, 0.924),
}


@pytest.mark.parametrize("name", list(PUBLISHED_F0))
def test_metal_f0_matches_published_values_within_0_02(name):
    truth = presets.resolve_truth(name)
    np.testing.assert_allclose(truth.f0, PUBLISHED_F0[name], atol=0.02)
    assert truth.model.fresnel == "schlick"
    np.testing.assert_array_equal(truth.params["f0"], truth.f0)


def test_gold_red_is_outside_the_rec709_gamut_and_clipped():
    raw = spectra.f0_rgb("Au")
    assert 1.0 < raw[0] < 1.03
    truth = presets.resolve_truth("gold")
    assert truth.f0[0] == 1.0
    np.testing.assert_allclose(truth.spectral["f0_unclipped"], raw, rtol=1e-11)


def test_rgb_integration_maps_a_perfect_reflector_to_white():
    n = int((spectra.WAVELENGTHS_NM[1] - spectra.WAVELENGTHS_NM[0]) / spectra.WAVELENGTHS_NM[2]) + 1
    np.testing.assert_allclose(spectra.reflectance_to_rgb(np.ones(n)), 1.0, atol=1e-12)
    np.testing.assert_allclose(spectra.reflectance_to_rgb(np.full(n, 0.25)), 0.25, atol=1e-12)


def test_rgb_integration_agrees_with_colour_sd_to_xyz():
    import colour

    start, stop, step = spectra.WAVELENGTHS_NM
    shape = colour.SpectralShape(start, stop, step)
    cmfs = colour.MSDS_CMFS[spectra.OBSERVER].copy().align(shape)
    d65 = colour.SDS_ILLUMINANTS[spectra.ILLUMINANT].copy().align(shape)
    matrix = colour.RGB_COLOURSPACES["sRGB"].matrix_XYZ_to_RGB
    wl = shape.wavelengths

    def rgb(values):
        sd = colour.SpectralDistribution(values, wl)
        return matrix @ colour.sd_to_XYZ(sd, cmfs, d65, method="Integration")

    n, k = spectra.load_ior("Au").at(wl)
    refl = ((n - 1) ** 2 + k**2) / ((n + 1) ** 2 + k**2)
    expected = rgb(refl) / rgb(np.ones_like(wl))
    np.testing.assert_allclose(spectra.reflectance_to_rgb(refl), expected, rtol=1e-12)


def test_ior_tables_cite_their_source_and_cover_the_visible_range():
    for sym in spectra.METALS:
        table = spectra.load_ior(sym)
        assert "luxpop" in table.source and "Mitsuba" in table.source
        assert table.wavelength_nm[0] <= 360 and table.wavelength_nm[-1] >= 830
        assert (table.n > 0).all() and (table.k > 0).all()


def test_normal_incidence_fresnel_curve_starts_at_f0():
    rgb = spectra.fresnel_rgb("Cu", np.array([1.0, 0.5, 1e-3]))
    np.testing.assert_allclose(rgb[0], spectra.f0_rgb("Cu"), atol=1e-12)
    assert (rgb[2] > rgb[0]).all()  # towards 1 at grazing


@pytest.mark.parametrize("metal", ["Ag", "Cu", "Al", "Au"])
def test_per_channel_conductor_ior_reproduces_the_rgb_fresnel_curve(metal):
    import jax

    from microfit.fresnel import conductor

    eta, k, rms = spectra.conductor_ior_rgb(metal)
    cos_t = np.cos(np.radians(np.arange(0.0, 90.0, 5.0)))
    target = np.clip(spectra.fresnel_rgb(metal, cos_t), 0, 1)
    with jax.enable_x64(True):
        fit = np.asarray(conductor(cos_t[:, None], np.array(eta), np.array(k)))
    assert rms < 0.005
    np.testing.assert_allclose(fit, target, atol=0.01)


def test_conductor_preset_carries_eta_and_k_and_the_same_f0():
    schlick = presets.resolve_truth("copper")
    cond = presets.resolve_truth("copper", {"fresnel": "conductor"})
    assert cond.model.fresnel == "conductor" and {"eta", "k"} <= set(cond.params)
    np.testing.assert_allclose(cond.f0, schlick.f0, atol=0.005)
    assert cond.spectral["conductor_fit"]["rms"] < 0.005


def test_every_preset_resolves_with_alpha_the_square_of_its_roughness():
    for name, preset in presets.PRESETS.items():
        truth = presets.resolve_truth(name)
        for key in ("roughness", "roughness_x", "roughness_y"):
            if key in preset.values:
                alpha = truth.params[key.replace("roughness", "alpha")]
                assert float(alpha) == pytest.approx(preset.values[key] ** 2, rel=1e-12)
        assert truth.f0.shape == (3,) and truth.n_channels == 3
        side = truth.to_json()
        assert side["roughness_convention"] == "squared"


def test_brushed_aluminium_is_anisotropic_with_a_rotated_tangent():
    truth = presets.resolve_truth("brushed-aluminium")
    assert truth.model.anisotropic
    assert float(truth.params["rotation"]) == pytest.approx(math.radians(30.0))
    assert float(truth.params["alpha_x"]) > 4 * float(truth.params["alpha_y"])
    np.testing.assert_array_equal(truth.f0, presets.resolve_truth("aluminium").f0)


@pytest.mark.parametrize("name", ["smooth-plastic", "rough-plastic"])
def test_plastics_have_a_dielectric_coat_and_a_diffuse_lobe(name):
    truth = presets.resolve_truth(name)
    assert truth.model.diffuse and truth.metal is None
    np.testing.assert_allclose(truth.f0, 0.04)
    assert truth.params["diffuse_albedo"].shape == (3,)
    diel = presets.resolve_truth(name, {"fresnel": "dielectric"})
    np.testing.assert_allclose(diel.params["eta"], 1.5)


def test_truth_eval_is_the_microfit_model():
    import jax

    truth = presets.resolve_truth("brushed-aluminium")
    rng = np.random.default_rng(0)
    z = rng.uniform(0.1, 1, (50, 2))
    p = rng.uniform(0, 2 * np.pi, (50, 2))
    r = np.sqrt(1 - z**2)
    wi = np.stack([r[:, 0] * np.cos(p[:, 0]), r[:, 0] * np.sin(p[:, 0]), z[:, 0]], -1)
    wo = np.stack([r[:, 1] * np.cos(p[:, 1]), r[:, 1] * np.sin(p[:, 1]), z[:, 1]], -1)
    with jax.enable_x64(True):
        ref = np.asarray(truth.model.eval(truth.params, wi, wo))
    np.testing.assert_array_equal(truth.eval(wi, wo), ref)
    assert truth.eval(wi, wo).dtype == np.float64


def test_user_parameter_sets_and_overrides():
    custom = presets.resolve_truth(None, {"alpha": 0.2, "f0": 0.5})
    assert custom.name == "custom" and custom.n_channels == 1
    rough = presets.resolve_truth("gold", {"roughness": 0.5})
    assert float(rough.params["alpha"]) == pytest.approx(0.25)
    np.testing.assert_array_equal(rough.f0, presets.resolve_truth("gold").f0)
    lin = presets.resolve_truth("gold", {"roughness": 0.5, "roughness_convention": "linear"})
    assert float(lin.params["alpha"]) == pytest.approx(0.5)
    deg = presets.resolve_truth("brushed-aluminium", {"rotation_deg": -45})
    assert float(deg.params["rotation"]) == pytest.approx(-math.pi / 4)


@pytest.mark.parametrize(
    "material, overrides, match",
    [
        ("tin", None, "unknown material 'tin'"),
        ("gold", {"shininess": 3}, "unknown parameter.*shininess"),
        ("gold", {"fresnel": "dielectric"}, "metal"),
        (None, {"alpha": 0.2}, "missing parameter.*f0"),
        (None, {"alpha": 2.0, "f0": 0.5}, "alpha"),
        (None, None, "material preset or a parameter set"),
    ],
)
def test_bad_truth_input_names_the_problem(material, overrides, match):
    with pytest.raises(ValueError, match=match):
        presets.resolve_truth(material, overrides)


def test_import_data_synth_does_not_import_colour():
    # The suite's one import probe (helpers.import_probe), after import data_synth.
    assert loaded_packages("data_synth", ("colour",)) == []
