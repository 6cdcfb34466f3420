"""Render check, Blender Cycles (CPU; the ``bpy`` wheel in ``.tools/bpy``): the exported script
builds its material and sphere in Blender, which renders it in the shared scene
(:mod:`render_scene`: orthographic camera from +z, one sun of irradiance 3, no world light,
direct light only, box filter); compared in linear radiance with microfit's render of the fit
and of the target model (the Principled BSDF as microfit evaluates it).

Bounds (log-RMS, lit pixels of the inner disc, 64 x 64, 64 samples; measured, see
benchmarks/results/render/README.md) are per case in :data:`BOUND`."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import render_scene as rs

import microfit
from microfit.export import blender

BPY_PYTHON = rs.ROOT / ".tools" / "bpy" / "bin" / "python"
SAMPLES = 64

SCENE = r'''
import math, runpy, sys
import bpy
import numpy as np

script, out, size, samples, light, irradiance = sys.argv[-6:]
size, samples, irradiance = int(size), int(samples), float(irradiance)
light = [float(v) for v in light.split(",")]
bpy.ops.wm.read_factory_settings(use_empty=True)
ns = runpy.run_path(script)
ns["build"]()
sphere = bpy.context.active_object
bpy.ops.object.shade_smooth()
# microfit's sphere has its poles along +y (up on screen) and its tangent dp/dphi, phi from
# +z towards +x; Blender's UV sphere has them along z with u increasing counter-clockwise.
sphere.rotation_euler = (-0.5 * math.pi, 0.0, 0.0)
scene = bpy.context.scene
cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
cam.data.type = "ORTHO"
cam.data.ortho_scale = 2.0
cam.location = (0.0, 0.0, 5.0)
scene.collection.objects.link(cam)
scene.camera = cam
sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
sun.data.energy = irradiance
sun.data.angle = 0.0
scene.collection.objects.link(sun)
# The sun shines along its local -z: point local +z at the light.
z = np.asarray(light) / np.linalg.norm(light)
import mathutils
sun.rotation_euler = mathutils.Vector(z.tolist()).to_track_quat("Z", "Y").to_euler()
world = bpy.data.worlds.new("w")
world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
scene.world = world
scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = samples
scene.cycles.use_denoising = False
scene.cycles.use_adaptive_sampling = False
scene.cycles.max_bounces = 0
scene.cycles.pixel_filter_type = "BOX"
scene.cycles.filter_width = 1.0
scene.cycles.seed = 0
scene.render.resolution_x = scene.render.resolution_y = size
scene.render.resolution_percentage = 100
scene.view_settings.view_transform = "Standard"
scene.render.image_settings.file_format = "OPEN_EXR"
scene.render.image_settings.color_depth = "32"
scene.render.filepath = out
bpy.ops.render.render(write_still=True)
'''


@pytest.fixture(scope="module")
def bpy_python():
    if not BPY_PYTHON.exists():
        pytest.skip("SKIPPED LOUDLY: bpy is not installed; run `python3 -m venv .tools/bpy && "
                    ".tools/bpy/bin/pip install bpy` (the README's test setup)")
    return BPY_PYTHON


def cycles_render(bpy_python, script, out, size=rs.SIZE, samples=SAMPLES):
    """Run the exported ``script`` in Blender and render the shared scene to ``out`` (EXR)."""
    driver = Path(out).with_suffix(".scene.py")
    driver.write_text(SCENE)
    light = ",".join(f"{v:.17g}" for v in rs.LIGHT)
    run = subprocess.run([str(bpy_python), str(driver), str(script), str(out), str(size),
                          str(samples), light, str(rs.IRRADIANCE)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    import OpenEXR

    with OpenEXR.File(str(out)) as f:
        channels = f.channels()
        rgb = channels.get("RGB") or channels.get("RGBA")
        pix = np.asarray(rgb.pixels if rgb is not None else np.stack(
            [channels[c].pixels for c in "RGB"], -1), dtype=np.float64)
    return pix[..., :3]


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
