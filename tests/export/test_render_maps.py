"""Render check of the maps glTF, three.js: a fit-maps folder of a 16 x 16 capture with a
normal map exported to glTF (:mod:`microfit.export.gltf_maps`), drawn by three.js in headless
Chromium (the machinery of :mod:`threejs_scene`) in the shared scene
(:mod:`render_scene`: orthographic camera from ``+z``, one directional light), against
microfit's own render of the same quad (each texel shaded in its own frame), in linear
radiance over the texels that bilinear filtering leaves alone.

The quad is a metal (GGX, height-correlated Smith, Schlick: microfit's default model is
glTF's metal model exactly), one material, in four quadrants of normals: flat (top left),
tilted 30 deg towards ``+x`` (top right, away from the light), 30 deg towards ``+y`` (bottom
left, towards it) and along the half vector of light and view (bottom right, the highlight).
Drawn flat, the three tilted quadrants would have the flat one's radiance. A second quad, an
anisotropic metal with flat normals and a tangent map turning its right half by 50 deg
(:func:`brushed`), checks the directions relative to each texel's tangent in three.js's
picture (ignored, the halves would be alike).

The target model: what the file holds (normals, roughness and F0 read back from its 8-bit
textures) in three.js's shading, which multiplies the GGX lobe of direct light by Turquin's
multiple-scattering compensation (:func:`render_scene.threejs_compensation`; +5 to +8 % for
F0 = 1 at this roughness). The fit's render (the maps, single scattering) differs from it by
what the target model predicts.

Bound (log-RMS, 64 x 64 from 8 x 8 supersampling, measured: three.js 0.187.0, Chromium
SwiftShader; benchmarks/results/render_maps.md) in :data:`BOUND`."""

from __future__ import annotations


import numpy as np
import pytest
import render_scene as rs
from gltf_files import decoded, validate
from maps_quad import (H, W, export_quad, normals_in_file, quad_capture, quadrant_means,
                       tilted_normals)
from threejs_scene import browser, threejs_render  # noqa: F401 (a fixture)

from microfit import Model
from microfit.export import gltf

#: three.js against the target model over the uniform texels (576 of the 64 x 64 pixels),
#: log-RMS. Measured 0.0018 (quadrant means within 0.32 %); against the fit's render 0.0503,
#: the target model predicting 0.0486 of it (three.js's compensation); drawn flat, 1.93.
#: The brushed quad (672 pixels): 0.0001 against the target, 0.0283 against the fit where
#: 0.0284 is predicted; with the tangent map ignored, 3.90.
BOUND = 0.01


@pytest.fixture(scope="module")
def quad(tmp_path_factory, browser):  # noqa: F811 (the imported fixture)
    root = tmp_path_factory.mktemp("render_maps")
    normals = tilted_normals()
    model = Model()
    params, path = export_quad(root, model, {"alpha": np.full((H, W), 0.2),
                                         "f0": np.tile([1.0, 0.78, 0.34], (H, W, 1))},
                           quad_capture(root / "capture", normals))
    index = rs.quad_texels(H, W)
    uniform = rs.uniform_texels(normals, *params.values()).reshape(-1)
    # What the file holds, read back as a viewer does.
    _, values = decoded(path)
    assert np.all(values["metallicFactor"] == 1.0)
    file_normals = normals_in_file(path)
    held = {"alpha": values["roughnessFactor"] ** 2, "f0": values["baseColorFactor"]}
    flat = np.tile([0.0, 0.0, 1.0], (H, W, 1))
    return {"path": path, "index": index, "normals": normals, "file_normals": file_normals,
            "mask": (index >= 0) & uniform[np.maximum(index, 0)],
            "theirs": threejs_render(browser, path, root / "page"),
            "target": rs.maps_render(model, held, file_normals, scale=rs.threejs_compensation(
                held["f0"], held["alpha"], file_normals)),
            "fit": rs.maps_render(model, params, normals),
            "fit_flat": rs.maps_render(model, params, flat)}


def test_normal_texture_holds_the_capture_normals(quad):
    err = np.degrees(np.arccos(np.clip(np.sum(quad["file_normals"] * quad["normals"], -1),
                                       -1.0, 1.0)))
    assert err.max() < 0.5, err.max()  # 8 bits: 0.32 deg measured


def test_threejs_draws_the_target_model(quad):
    assert quad["mask"].sum() > 100
    assert rs.log_rms(quad["theirs"], quad["target"], quad["mask"]) < BOUND


def test_threejs_draws_the_fit_within_the_predicted_difference(quad):
    predicted = rs.log_rms(quad["target"], quad["fit"], quad["mask"])
    assert rs.log_rms(quad["theirs"], quad["fit"], quad["mask"]) < predicted + BOUND


def test_tilted_regions_are_not_drawn_flat(quad):
    """Each tilted quadrant's radiance over the flat one's: three.js's as the target model's
    (within the bound), and the fit's far from 1 (a quad drawn flat has ratio 1)."""
    fit, target, theirs = (np.log(quadrant_means(quad[k], quad["index"]))
                           for k in ("fit", "target", "theirs"))
    fit, target, theirs = fit[1:] - fit[0], target[1:] - target[0], theirs[1:] - theirs[0]
    assert np.all(np.abs(fit) > 0.3), fit
    assert np.abs(theirs - target).max() < BOUND, (theirs, target)
    # Drawn flat, the check would see this (the normalTexture lost).
    assert rs.log_rms(quad["fit_flat"], quad["fit"], quad["mask"]) > 10 * BOUND


@pytest.fixture(scope="module")
def brushed(tmp_path_factory, browser):  # noqa: F811 (the imported fixture)
    """A flat anisotropic metal quad whose tangent map turns the right half by 50 deg: the
    fitted direction (69 deg from the texel's tangent) lies 60 deg from the highlight's
    azimuth on the left and 10 deg on the right, 250 times brighter."""
    root = tmp_path_factory.mktemp("render_maps_brushed")
    normals = np.tile([0.0, 0.0, 1.0], (H, W, 1))
    turn = np.where(np.arange(W) >= W // 2, np.radians(50.0), 0.0)[None, :] * np.ones((H, 1))
    tangents = np.stack([np.cos(turn), np.sin(turn), np.zeros_like(turn)], axis=-1)
    model = Model(anisotropic=True)
    params, path = export_quad(root, model, {
        "alpha_x": np.full((H, W), 0.3), "alpha_y": np.full((H, W), 0.03),
        "rotation": np.full((H, W), 1.2), "f0": np.tile([0.95, 0.95, 0.95], (H, W, 1))},
        quad_capture(root / "capture", normals, tangents))
    _, values = decoded(path)
    # The file's values as microfit parameters: the direction in the quad's tangent space.
    held = {k: np.asarray(v, np.float64) for k, v in
            gltf.material_params(values, True, True, False).items() if k != "f90"}
    index = rs.quad_texels(H, W)
    uniform = rs.uniform_texels(tangents, *params.values()).reshape(-1)
    return {"path": path, "index": index,
            "mask": (index >= 0) & uniform[np.maximum(index, 0)],
            "theirs": threejs_render(browser, path, root / "page"),
            "target": rs.maps_render(model, held, normals, scale=rs.threejs_compensation(
                held["f0"], np.minimum(held["alpha_x"], held["alpha_y"]), normals)),
            "fit": rs.maps_render(model, params, normals, tangents),
            "fit_untangented": rs.maps_render(model, params, normals)}


def test_threejs_draws_the_tangent_mapped_anisotropy(brushed):
    b = brushed
    assert b["mask"].sum() > 100
    assert rs.log_rms(b["theirs"], b["target"], b["mask"]) < BOUND
    predicted = rs.log_rms(b["target"], b["fit"], b["mask"])
    assert rs.log_rms(b["theirs"], b["fit"], b["mask"]) < predicted + BOUND


def test_anisotropy_turns_with_the_tangent_map(brushed):
    """The right half over the left: three.js's as the target model's, the fit's far from 1;
    directions relative to the quad's tangent (the tangent map ignored) would be seen."""
    b, right = brushed, brushed["index"] % W >= W // 2

    def ratio(image):
        return float(np.log(image[b["mask"] & right].mean() / image[b["mask"] & ~right].mean()))

    assert ratio(b["fit"]) > 3.0
    assert abs(ratio(b["theirs"]) - ratio(b["target"])) < BOUND
    assert rs.log_rms(b["fit_untangented"], b["fit"], b["mask"]) > 10 * BOUND


def test_validator_reports_no_errors_or_warnings(quad, brushed):
    for issues in validate([quad["path"], brushed["path"]]):
        codes = [m["code"] for m in issues["messages"]]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, codes


def test_figures(quad, brushed):
    """With ``MICROFIT_RENDER_FIGURES=DIR``: microfit's render of the fit | three.js's |
    10 x |difference| | the target model's | microfit's render of the fit drawn flat (the
    brushed quad: with the tangent map ignored)."""
    rs.figure("render_maps_threejs.png", [quad["fit"], quad["theirs"],
                                          10 * np.abs(quad["theirs"] - quad["fit"]),
                                          quad["target"], quad["fit_flat"]])
    rs.figure("render_maps_threejs_brushed.png", [
        brushed["fit"], brushed["theirs"], 10 * np.abs(brushed["theirs"] - brushed["fit"]),
        brushed["target"], brushed["fit_untangented"]])
