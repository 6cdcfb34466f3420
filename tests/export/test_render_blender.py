"""Render check, Blender Cycles (CPU; the ``bpy`` wheel in ``.tools/bpy``): the exported script
builds its material and sphere in Blender, which renders it in the shared scene
(:mod:`render_scene`: orthographic camera from +z, one sun of irradiance 3, no world light,
direct light only, box filter); compared in linear radiance with microfit's render of the fit
and of the target model (the Principled BSDF as microfit evaluates it).

Bounds (log-RMS, lit pixels of the inner disc, 64 x 64, 64 samples; measured, see
benchmarks/results/render/README.md) are per case in :data:`BOUND`."""

from __future__ import annotations

import numpy as np
import pytest
import render_scene as rs
from blender_scene import bpy_python, cycles_render  # noqa: F401 (a fixture)

import microfit
from microfit.export import blender

@pytest.fixture(scope="module")
def renders(tmp_path_factory, bpy_python):
    from microfit.export.fidelity import hemisphere_grid

    root = tmp_path_factory.mktemp("render_blender")
    few = tuple(hemisphere_grid(3, 4)) + (None,)
    out = {}
    for label in rs.BUNDLED:
        fit = rs.bundled_fit(label)
        result = microfit.export(fit, "blender", root / f"{label}.py", directions=few)
        plan = blender.plan(fit)
        out[label] = {
            "plan": plan, "result": result,
            "theirs": cycles_render(bpy_python, result.files[0], root / f"{label}.exr"),
            "target": rs.microfit_render(plan.target,
                                         blender.target_params(plan, result.values)),
            "fit": rs.microfit_render(fit.model, fit.model_params()),
        }
    return out


#: Cycles against microfit's render of the target model (the Principled BSDF as microfit
#: evaluates it), log-RMS. Measured: gold 0.0032, brushed 0.0044 (64 samples; pixel sampling
#: and the 96 x 48 mesh); plastic 0.049: Cycles' Principled BSDF layers the dielectric over
#: the diffuse base with energy-conserving albedo scaling, microfit's target model adds the
#: lobes (the caveat every Blender export of a diffuse fit states) -- Cycles is 3-5 % darker.
BOUND = {"gold": 0.01, "brushed": 0.01, "plastic": 0.07}


@pytest.mark.parametrize("label", list(rs.BUNDLED))
def test_cycles_draws_the_target_model(renders, label):
    r = renders[label]
    assert rs.log_rms(r["theirs"], r["target"]) < BOUND[label]


@pytest.mark.parametrize("label", list(rs.BUNDLED))
def test_cycles_draws_the_fit_within_the_predicted_difference(renders, label):
    r = renders[label]
    predicted = rs.log_rms(r["target"], r["fit"])
    assert rs.log_rms(r["theirs"], r["fit"]) < predicted + BOUND[label]


def test_metals_are_principled_metallic(renders):
    for label in ("gold", "brushed"):
        assert renders[label]["result"].values["metallic"] == 1.0


def test_figures(renders):
    """With ``MICROFIT_RENDER_FIGURES=DIR``: microfit's render of the fit | Cycles' |
    10 x |difference|."""
    for label, r in renders.items():
        rs.figure(f"blender_{label}.png", [r["fit"], r["theirs"],
                                           10 * np.abs(r["theirs"] - r["fit"])])
