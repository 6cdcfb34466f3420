"""Render check, Mitsuba 3 (pip ``mitsuba``, variant ``scalar_rgb``): the exported scene file
rendered by Mitsuba in the shared scene (:mod:`render_scene`) against microfit's render of the
fit and of the target's own model, in linear radiance over the sphere's inner disc.

Bounds (log-RMS over the lit pixels of the inner disc, 64 x 64; Mitsuba 64 spp stratified box
filter, microfit 8 x 8 supersampled; measured, see benchmarks/results/render/README.md):
Mitsuba vs microfit's render of the target model below :data:`BOUND_TARGET` -- 0.01 on the
built-in sphere (measured 0.0017 gold, two Mitsuba seeds differ by 0.0024), 0.04 on the
exported OBJ sphere of an anisotropic fit (measured 0.024: the 48 x 96 tessellation's facets
and poles, seen in the difference image) --; vs the fit within the difference the fidelity
predicts (the target model's render against the fit's) plus that bound."""

from __future__ import annotations

import numpy as np
import pytest
import render_scene as rs

import microfit
from microfit.export import mitsuba as mts
from helpers import require_module

mi = require_module("mitsuba", "pip install -e '.[dev]' (README install command)")

#: Mitsuba against microfit's render of the same (target) model, per shape.
BOUND_TARGET = {"sphere": 0.01, "obj": 0.04}
SPP = 64


def mitsuba_render(xml, size=rs.SIZE, spp=SPP, seed=0):
    """The exported file's shape rendered by Mitsuba in the shared scene."""
    mi.set_variant(mts.VARIANT)
    shape = mi.load_file(str(xml)).shapes()[0]
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "stratified", "sample_count": spp}},
        "sun": {"type": "directional", "direction": [-v for v in rs.LIGHT],
                "irradiance": rs.IRRADIANCE},
        "shape": shape,
    })
    return np.asarray(mi.render(scene, seed=seed), dtype=np.float64)


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    root = tmp_path_factory.mktemp("render_mitsuba")
    from microfit.export.fidelity import hemisphere_grid
    few = tuple(hemisphere_grid(3, 4)) + (None,)
    out = {}
    for label in rs.BUNDLED:
        fit = rs.bundled_fit(label)
        result = microfit.export(fit, "mitsuba", root / f"{label}.xml", directions=few)
        plan = mts.plan(fit)
        out[label] = {
            "result": result, "plan": plan,
            "theirs": mitsuba_render(result.files[0]),
            "target": rs.microfit_render(plan.target,
                                         mts.target_params(plan, result.values)),
            "fit": rs.microfit_render(fit.model, fit.model_params()),
        }
    return out


@pytest.mark.parametrize("label", list(rs.BUNDLED))
def test_mitsuba_draws_the_target_model(renders, label):
    r = renders[label]
    assert rs.log_rms(r["theirs"], r["target"]) < _bound(r)


def _bound(r):
    return BOUND_TARGET["obj" if r["plan"].choices["anisotropic"] else "sphere"]


@pytest.mark.parametrize("label", list(rs.BUNDLED))
def test_mitsuba_draws_the_fit_within_the_predicted_difference(renders, label):
    r = renders[label]
    predicted = rs.log_rms(r["target"], r["fit"])
    assert rs.log_rms(r["theirs"], r["fit"]) < predicted + _bound(r)


def test_figures(renders):
    """With ``MICROFIT_RENDER_FIGURES=DIR``: the PNGs microfit's render of the fit | Mitsuba's |
    10 x |difference| (benchmarks/results/render/ holds them)."""
    for label, r in renders.items():
        rs.figure(f"mitsuba_{label}.png", [r["fit"], r["theirs"],
                                           10 * np.abs(r["theirs"] - r["fit"])])


def test_gold_stays_a_metal(renders):
    r = renders["gold"]
    assert r["plan"].choices["bsdf"] == "principled"
    assert r["result"].values["metallic"] == 1.0
    assert "eta" not in r["result"].values
