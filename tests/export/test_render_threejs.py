"""Render check, three.js (npm ``three``, in ``.tools/node_modules``) in headless Chromium
(Debian's ``chromium``, software WebGL through SwiftShader): the exported ``.gltf`` loaded by
three.js's own ``GLTFLoader`` and drawn with its ``MeshPhysicalMaterial`` (GGX,
height-correlated Smith, Schlick: microfit's default model, in code no one here wrote) in the
shared scene (:mod:`render_scene`), read back as linear float radiance from a
``WebGLRenderTarget`` and compared with microfit's render of the fit.

The page is served from a local HTTP server on 127.0.0.1 (ES modules do not load from
``file://``); Chromium (one per test process, :class:`threejs_scene.Chromium`) returns the
page's DOM after it ran, where the page put the radiance (base64 float32) and any console
error. No Python websocket package is needed (the DevTools protocol runs on a pipe).

Bounds (log-RMS, lit pixels of the inner disc, 64 x 64 from 8 x 8 supersampling; measured,
see benchmarks/results/render/README.md) per case in :data:`BOUND`."""

from __future__ import annotations

import numpy as np
import pytest
import render_scene as rs
from threejs_scene import BOUND, browser, threejs_render  # noqa: F401 (a fixture)

import microfit
from microfit.export import gltf

@pytest.fixture(scope="module")
def renders(tmp_path_factory, browser):
    from microfit.export.fidelity import hemisphere_grid

    root = tmp_path_factory.mktemp("render_threejs")
    few = tuple(hemisphere_grid(3, 4)) + (None,)
    out = {}
    for label in rs.BUNDLED:
        fit = rs.bundled_fit(label)
        result = microfit.export(fit, "gltf", root / f"{label}.gltf", directions=few)
        plan = gltf.plan(fit)
        out[label] = {
            "plan": plan, "result": result,
            "theirs": threejs_render(browser, result.files[0], root / label),
            "target": rs.microfit_render(plan.target,
                                         gltf.target_params(plan, result.values)),
            "fit": rs.microfit_render(fit.model, fit.model_params()),
        }
    return out


@pytest.mark.parametrize("label", list(rs.BUNDLED))
def test_threejs_draws_the_target_model(renders, label):
    r = renders[label]
    assert rs.log_rms(r["theirs"], r["target"]) < BOUND[label]


@pytest.mark.parametrize("label", list(rs.BUNDLED))
def test_threejs_draws_the_fit_within_the_predicted_difference(renders, label):
    # The plastic: glTF weights the diffuse lobe by 1 - max(F) (fresnel_mix), the fit adds
    # it; the target model's render predicts the difference (0.036 measured).
    r = renders[label]
    predicted = rs.log_rms(r["target"], r["fit"])
    assert rs.log_rms(r["theirs"], r["fit"]) < predicted + BOUND[label]


def test_gold_is_a_gltf_metal(renders):
    values = renders["gold"]["result"].values
    assert values["metallicFactor"] == 1.0 and "ior" not in values


def test_figures(renders):
    """With ``MICROFIT_RENDER_FIGURES=DIR``: microfit's render of the fit | three.js's |
    10 x |difference|."""
    for label, r in renders.items():
        rs.figure(f"threejs_{label}.png", [r["fit"], r["theirs"],
                                           10 * np.abs(r["theirs"] - r["fit"])])
