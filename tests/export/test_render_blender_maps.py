"""Render check, Blender's glTF importer on the maps glTF: the tilted gold quad of
:mod:`maps_quad` (a maps folder written by the real writer, a capture with a normal map;
``microfit export MAPS --to gltf``) imported with ``bpy.ops.import_scene.gltf`` and rendered by
Cycles (CPU; ``.tools/bpy``) in the shared scene of :mod:`blender_scene` (its driver's
quarter turn about x undoes the importer's y-up to z-up, so the quad faces ``+z`` as the
sphere's scene, texel row 0 at the top), against microfit's render of the file's own values
(:func:`render_scene.maps_render` of the normals, roughness and F0 read back from its 8-bit
textures) over the texels that bilinear filtering leaves alone.

The importer links the three textures (base colour, metallic-roughness, and the normal texture
through a Normal Map node) into a Principled BSDF whose distribution is ``MULTI_GGX``: Cycles
(Blender >= 4.0) compensates GGX's lost energy as Turquin 2019 does, so the target model is the
file's values times :func:`render_scene.threejs_compensation` (the same factor, microfit's
albedo as ``E``); single scattering differs from it by what that factor predicts.

Measured (64 x 64, 64 samples, Blender 5.0.1; benchmarks/results/render/blender_gltf.md):
log-RMS 0.00046 against the target (576 pixels), 0.0456 against the file's single-scattering
render where 0.0454 is predicted; tilted-over-flat quadrant log-ratios within 0.0002 of the
target's (-2.13, 0.72, 3.13); drawn flat, 1.94. Bound in :data:`BOUND`.
"""

from __future__ import annotations

import json

import blender_scene
import maps_quad
import numpy as np
import pytest
import render_scene as rs
from blender_scene import IMPORT_HEAD
from gltf_files import decoded

from microfit import Model

#: :mod:`blender_scene`'s fixture (skips loudly where bpy is missing).
bpy_python = blender_scene.bpy_python

#: The build script the driver runs: the glTF imported
#: (:data:`blender_scene.IMPORT_HEAD`), then what its material is made of, as JSON.
IMPORT = IMPORT_HEAD + r'''    out = {{"nodes": sorted(n.bl_idname for n in tree.nodes),
            "distribution": bsdf[0].distribution,
            "linked": sorted(s.name for s in bsdf[0].inputs if s.is_linked),
            "interpolation": sorted({{n.interpolation for n in tree.nodes
                                     if n.bl_idname == "ShaderNodeTexImage"}})}}
    with open({values!r}, "w") as f:
        json.dump(out, f)
'''

#: Cycles against the target model, log-RMS over the uniform texels (measured 0.00046).
BOUND = 0.005


@pytest.fixture(scope="module")
def quad(tmp_path_factory, bpy_python):
    root = tmp_path_factory.mktemp("render_blender_maps")
    H, W = maps_quad.H, maps_quad.W
    normals = maps_quad.tilted_normals()
    model = Model()
    params, path = maps_quad.export_quad(root, model, {
        "alpha": np.full((H, W), 0.2), "f0": np.tile([1.0, 0.78, 0.34], (H, W, 1))},
        maps_quad.quad_capture(root / "capture", normals))
    script, info = root / "import.py", root / "imported.json"
    script.write_text(IMPORT.format(gltf=str(path), values=str(info)))
    theirs = blender_scene.cycles_render(bpy_python, script, root / "quad.exr")
    index = rs.quad_texels(H, W)
    uniform = rs.uniform_texels(normals, *params.values()).reshape(-1)
    _, values = decoded(path)
    file_normals = maps_quad.normals_in_file(path)
    held = {"alpha": values["roughnessFactor"] ** 2, "f0": values["baseColorFactor"]}
    return {"index": index, "imported": json.loads(info.read_text()), "theirs": theirs,
            "mask": (index >= 0) & uniform[np.maximum(index, 0)],
            "target": rs.maps_render(model, held, file_normals, scale=rs.threejs_compensation(
                held["f0"], held["alpha"], file_normals)),
            "single": rs.maps_render(model, held, file_normals),
            "flat": rs.maps_render(model, held, np.tile([0.0, 0.0, 1.0], (H, W, 1)))}


def test_cycles_draws_the_file_with_its_normal_map(quad):
    """The importer links the normal texture (a Normal Map node on Normal) and picks
    ``MULTI_GGX``; Cycles draws the target model within :data:`BOUND`, and the file's single
    scattering within the compensation's predicted difference; each tilted quadrant over the
    flat one as the target's (a quad drawn flat has ratio 1, and is far from the target)."""
    q = quad
    # With MICROFIT_RENDER_FIGURES=DIR: the target model | Cycles' render of the imported
    # glTF | 10 x |difference| | the target drawn flat.
    rs.figure("blender_maps_gold.png", [q["target"], q["theirs"],
                                        10 * np.abs(q["theirs"] - q["target"]), q["flat"]])
    assert "ShaderNodeNormalMap" in q["imported"]["nodes"], q["imported"]
    assert "Normal" in q["imported"]["linked"], q["imported"]
    assert q["imported"]["distribution"] == "MULTI_GGX", q["imported"]
    assert q["mask"].sum() > 100
    assert rs.log_rms(q["theirs"], q["target"], q["mask"]) < BOUND
    predicted = rs.log_rms(q["target"], q["single"], q["mask"])
    assert rs.log_rms(q["theirs"], q["single"], q["mask"]) < predicted + BOUND
    ours, theirs = (np.log(maps_quad.quadrant_means(q[k], q["index"]))
                    for k in ("target", "theirs"))
    ours, theirs = ours[1:] - ours[0], theirs[1:] - theirs[0]
    assert np.all(np.abs(ours) > 0.3), ours
    assert np.abs(theirs - ours).max() < BOUND, (theirs, ours)
    assert rs.log_rms(q["flat"], q["target"], q["mask"]) > 10 * BOUND
