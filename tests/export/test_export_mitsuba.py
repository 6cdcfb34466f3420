"""Mitsuba 3 export, checked by Mitsuba itself (pip ``mitsuba``, variant ``scalar_rgb``): the
exported scene loads and its BSDF, evaluated at the table's directions, equals microfit's
evaluation of the same target model."""

from __future__ import annotations

import json

import numpy as np
import pytest

import microfit
from microfit.export import mitsuba as mts
from microfit.export.fidelity import hemisphere_grid
from helpers import require_module
from export_cases import make_fit

mi = require_module("mitsuba", "pip install -e '.[dev]' (README install command)")

#: float32 inside Mitsuba; Beckmann: Mitsuba's G1 is Walter's rational approximation.
RTOL = {"beckmann": 1e-2}

CASES = ["iso-schlick", "aniso-swapped", "conductor", "plastic", "plastic-coloured-f0",
         "beckmann", "separable"]


def mitsuba_eval(bsdf, wi, wo, rotation):
    """``f(wi, wo)`` (1/sr) of a Mitsuba BSDF whose tangent is turned by ``rotation``.

    The exported sphere carries the rotation in its UVs (Mitsuba's tangent is ``dp/du``);
    here the shading frame is turned instead, which is what those UVs do.
    """
    mi.set_variant(mts.VARIANT)
    c, s = np.cos(rotation), np.sin(rotation)

    def local(w):
        return mi.Vector3f(c * w[0] + s * w[1], -s * w[0] + c * w[1], w[2])

    ctx = mi.BSDFContext()
    out = []
    for a, b in zip(wi, wo):
        si = mi.SurfaceInteraction3f()
        si.wi = local(b)
        value = bsdf.eval(ctx, si, local(a))  # Mitsuba returns f cos(theta) of its wo
        out.append([value[0] / a[2], value[1] / a[2], value[2] / a[2]])
    return np.asarray(out)


@pytest.mark.parametrize("label", CASES)
def test_loaded_bsdf_matches_microfit(tmp_path, label):
    fit = make_fit(label)
    result = microfit.export(fit, "mitsuba", tmp_path / "m.xml")
    plan = mts.plan(fit)
    wi, wo = hemisphere_grid(4, 6)
    want = plan.target.eval(mts.target_params(plan, result.values), wi, wo)
    got = mitsuba_eval(mts.read(result.files[0]), wi, wo, result.values.get("rotation", 0.0))
    scale = np.maximum(want, 1e-3 * want.max(axis=0))
    assert np.max(np.abs(got - want) / scale) < RTOL.get(label, 1e-4)
    # The load_dict dict is the same scene.
    shape = json.loads((tmp_path / "m.mitsuba.json").read_text())["shape"]
    if shape["type"] == "obj":
        shape["filename"] = str(tmp_path / shape["filename"])
    loaded = mi.load_dict(shape)
    got2 = mitsuba_eval(loaded.bsdf(), wi[:5], wo[:5], result.values.get("rotation", 0.0))
    np.testing.assert_allclose(got2, got[:5], rtol=1e-6)


def test_exact_for_separable_conductor_fit(tmp_path):
    # Mitsuba's own model (separable Smith, conductor Fresnel): nothing lost.
    result = microfit.export(make_fit("separable"), "mitsuba", tmp_path / "s.xml")
    assert result.fidelity.to_fit.worst < 1e-12
    assert result.fidelity.caveats == ()


def test_uv_frame_carries_the_rotation(tmp_path):
    # Mitsuba's shading tangent on the exported OBJ is the fitted tangent turned by the rotation.
    fit = make_fit("aniso-schlick")
    result = microfit.export(fit, "mitsuba", tmp_path / "a.xml")
    mi.set_variant(mts.VARIANT)
    scene = mi.load_file(str(result.files[0]))
    rot = fit.params["rotation"]
    for x, y in [(0.0, 0.0), (0.3, -0.2), (-0.4, 0.35)]:
        ray = mi.Ray3f(mi.Point3f(x, y, 5.0), mi.Vector3f(0, 0, -1))
        si = scene.ray_intersect(ray)
        n = np.array(si.sh_frame.n)
        # microfit's frame on the sphere: t = dp/dphi, b = n x t.
        phi = np.arctan2(n[0], n[2])
        t = np.array([np.cos(phi), 0.0, -np.sin(phi)])
        b = np.cross(n, t)
        want = np.cos(rot) * t + np.sin(rot) * b
        assert np.dot(np.array(si.sh_frame.s), want) > 0.995


def mitsuba_render(shape, size, seed, spp=256):
    """The exported shape rendered by Mitsuba as microfit's preview sets it up: orthographic
    view from +z, the preview's directional light and constant environment, box filter."""
    from microfit.export import preview

    mi.set_variant(mts.VARIANT)
    light = np.asarray(preview.DEFAULT_LIGHT) / np.linalg.norm(preview.DEFAULT_LIGHT)
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": spp}},
        "sun": {"type": "directional", "direction": (-light).tolist(), "irradiance": 3.0},
        "env": {"type": "constant", "radiance": 0.2},
        "shape": shape,
    })
    return np.asarray(mi.render(scene, seed=seed))


def test_render_matches_microfit_preview_within_noise(tmp_path):
    """Metric: mean absolute pixel difference over the sphere's inner disc (r^2 < 0.8, no
    silhouette pixels), relative to the mean. Mitsuba (256 spp, seed 0) against microfit's
    preview of the same target model (4x4 supersampled, 32 environment samples) must differ
    less than two Mitsuba renders of different seeds do (the render's own noise), and the
    image means by less than 1 %."""
    from microfit.export import preview

    # Anisotropic (rotation through the OBJ's UVs), coloured F0, diffuse (the blendbsdf).
    fit = make_fit("plastic-coloured-f0")
    result = microfit.export(fit, "mitsuba", tmp_path / "m.xml")
    plan = mts.plan(fit)
    size = 32
    ours = preview.render_model(plan.target.model, mts.target_params(plan, result.values),
                                4 * size, samples=32).image
    ours = ours.reshape(size, 4, size, 4, 3).mean(axis=(1, 3))
    shape = json.loads((tmp_path / "m.mitsuba.json").read_text())["shape"]
    shape["filename"] = str(tmp_path / shape["filename"])
    theirs, again = (mitsuba_render(shape, size, seed) for seed in (0, 1))
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)
    inner = x * x + y * y < 0.8
    scale = ours[inner].mean()
    diff = np.abs(theirs[inner] - ours[inner]).mean() / scale
    noise = np.abs(theirs[inner] - again[inner]).mean() / scale
    assert diff < noise, (diff, noise)
    assert abs(theirs[inner].mean() - scale) / scale < 0.01
