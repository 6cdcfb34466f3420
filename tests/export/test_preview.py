"""``microfit preview``: the environment estimate is the directional albedo (white-furnace
check of the renderer), outputs are PNG/EXR written through the atomic writer, and an existing
output is kept without --force."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

import microfit
from microfit.cli import main
from microfit.export import preview
from export_cases import make_fit


def test_environment_term_is_the_directional_albedo():
    # Under a constant environment of radiance 1 and no light, a pixel's radiance is
    # integral f cos dwi (Veach's balance-heuristic estimate vs microfit's quadrature).
    fit = make_fit("plastic")
    image = preview.render(fit, 33, irradiance=0.0, environment=1.0, samples=256).image
    centre = image[16, 16]  # the view direction is the normal there
    want = np.asarray(microfit.energy.directional_reflectance(
        fit.model, fit.model_params(), 1.0 - 1e-9))
    np.testing.assert_allclose(centre, want, rtol=0.03)


def test_png_and_exr_outputs(tmp_path, capsys):
    fit_path = tmp_path / "a.json"
    make_fit("aniso-schlick").to_json(fit_path)
    png = tmp_path / "s.png"
    args = ["preview", str(fit_path), "-o", str(png), "--size", "48", "--samples", "4"]
    assert main(args + ["--quiet"]) == 0
    assert Image.open(png).size == (48, 48)
    before = png.read_bytes()
    assert main(args) == 2  # exists, no --force
    assert "already exists" in capsys.readouterr().err
    assert png.read_bytes() == before
    exr = tmp_path / "s.exr"
    assert main(["preview", str(fit_path), "-o", str(exr), "--size", "16", "--samples", "2",
                 "--quiet"]) == 0
    import OpenEXR

    with OpenEXR.File(str(exr)) as f:
        rgb = np.asarray(f.channels()["RGB"].pixels)
    assert rgb.shape == (16, 16, 3) and np.all(np.isfinite(rgb)) and rgb.max() > 0
    # Any RGB EXR serves as a latitude-longitude environment.
    lit = tmp_path / "lit.png"
    assert main(["preview", str(fit_path), "-o", str(lit), "--size", "16", "--samples", "2",
                 "--env", str(exr), "--quiet"]) == 0
    assert Image.open(lit).size == (16, 16)


def test_bad_output_suffix_exits_2(tmp_path):
    fit_path = tmp_path / "a.json"
    make_fit("iso-schlick").to_json(fit_path)
    assert main(["preview", str(fit_path), "-o", str(tmp_path / "s.jpg")]) == 2


def test_tone_map_keeps_a_metal_hue_and_a_mid_grey_key():
    """Gold under a constant environment with a small bright highlight: the reflection (most
    of the sphere) comes out near mid grey with F0's hue (sRGB G/R about 0.9: gold, not the
    murky olive of scaling the highlight to white), and --exposure scales it."""
    f0 = np.array([1.0, 0.782478510371, 0.343417190692])
    image = np.broadcast_to(0.2 * f0, (20, 20, 3)).copy()
    image[:2, :2] = 50.0 * f0
    out = preview.tone_map(image)
    dim = out[10, 10]
    np.testing.assert_allclose(dim / dim[0], f0, rtol=1e-9)  # one factor for all channels
    assert 0.1 < float(dim @ preview.LUMINANCE) < 0.3
    srgb = preview.srgb_encode(dim)
    assert srgb[0] > 0.4 and 0.85 < srgb[1] / srgb[0] < 0.95
    brighter = preview.tone_map(image, exposure=2 * preview.auto_exposure(image))
    assert np.all(brighter[10, 10] > dim)


def test_measured_and_fitted_halves_are_labelled(tmp_path):
    fit_path = tmp_path / "a.json"
    make_fit("iso-schlick").to_json(fit_path)
    png = tmp_path / "side.png"
    data = Path(__file__).resolve().parents[2] / "examples" / "data" / "gold_goniometer.csv"
    assert main(["preview", str(fit_path), "-o", str(png), "--size", "64", "--samples", "2",
                 "--data", str(data), "-q"]) == 0
    pixels = np.asarray(Image.open(png))
    width = pixels.shape[1]
    assert width > 128
    top = pixels[:14]
    white = np.all(top > 240, axis=-1)
    assert white[:, : width // 2].any() and white[:, width // 2:].any()  # a caption on each
