"""Render check, Blender's glTF importer: ``microfit export FIT.json --to gltf`` (sphere mesh
and material) imported with ``bpy.ops.import_scene.gltf`` and rendered by Cycles (CPU; the
``bpy`` wheel in ``.tools/bpy``) in the shared scene of :mod:`blender_scene` (its
``SCENE`` driver: the importer bakes glTF's y-up into the mesh as z-up, which the driver's
quarter turn about x undoes, so the sphere's frame is microfit's); compared in linear radiance
with microfit's render over the inner disc (:func:`render_scene.log_rms`).

Two references: the model the imported Principled BSDF is (its values read back from Blender,
through :func:`microfit.export.blender.target_params`), which Cycles must draw; and glTF's own
model of the file (:func:`microfit.export.gltf.target_params`). The importer keeps the values
of an isotropic metal and of a grey dielectric, and loses anisotropy: Blender 5.0.1's importer
(io_scene_gltf2/blender/imp/KHR_materials_anisotropy.py, no ``anisotropyTexture``) copies
``anisotropyStrength`` into Principled ``Anisotropic``, whose mapping differs (glTF:
``alpha_t = mix(r^2, 1, s^2)``, :mod:`microfit.export.gltf`; Blender: ``aspect =
sqrt(1 - 0.9 a)``, :mod:`microfit.export.blender`), and links no Tangent (Cycles' default,
radial about the object's z, is the UV map's ``u`` direction on this sphere, not in general).

Measured (64 x 64, 64 samples, Blender 5.0.1; benchmarks/results/render/blender_gltf.md),
log-RMS against the imported Principled | against glTF's model: gold 0.0081 | 0.0081, brushed
0.0060 | 1.54 (the imported Principled itself is 1.54 from glTF's model), plastic 0.039 |
0.012. Bounds in :data:`BOUND` and :data:`GLTF_BOUND`.
"""

from __future__ import annotations

import json

import blender_scene
import numpy as np
import pytest
import render_scene as rs
from blender_scene import IMPORT_HEAD

import microfit
from microfit.export import blender, gltf
from microfit.export.fidelity import hemisphere_grid

#: :mod:`blender_scene`'s fixture (skips loudly where bpy is missing) and its Cycles driver.
bpy_python = blender_scene.bpy_python
cycles_render = blender_scene.cycles_render

#: The bundled fits rendered.
LABELS = ("gold", "brushed", "plastic")

#: The build script: :data:`IMPORT_HEAD`, then the mesh's transform checked (identity) and the
#: imported Principled BSDF's inputs written as JSON.
IMPORT = IMPORT_HEAD + r'''    assert tuple(obj.matrix_world) == tuple(obj.matrix_world.Identity(4)), obj.matrix_world
    values = {{}}
    for name in ("Base Color", "Metallic", "Roughness", "IOR", "Anisotropic",
                 "Anisotropic Rotation", "Specular Tint", "Specular IOR Level", "Tangent"):
        socket = bsdf[0].inputs[name]
        v = socket.default_value
        values[name] = {{"value": list(v)[:3] if hasattr(v, "__len__") else float(v),
                         "linked": socket.is_linked}}
    with open({values!r}, "w") as f:
        json.dump(values, f)
'''

#: Cycles against microfit's render of the imported Principled BSDF, log-RMS (measured: gold
#: 0.0081, brushed 0.0060 -- pixel sampling and the 96 x 48 mesh, its pole facing up; plastic
#: 0.039: Cycles layers the dielectric over the diffuse base with albedo scaling, the target
#: model microfit evaluates for the Principled BSDF adds the lobes, as test_render_blender).
BOUND = {"gold": 0.015, "brushed": 0.015, "plastic": 0.06}
#: Cycles against glTF's model of the file (measured: gold 0.0081; brushed 1.54, the
#: importer's anisotropy mapping: its highlight is another shape; plastic 0.012: Cycles'
#: layering is near glTF's ``fresnel_mix``, closer than the additive model's 0.037 predicts).
GLTF_BOUND = {"gold": 0.015, "brushed": 1.7, "plastic": 0.03}


def principled_values(imported):
    """:func:`microfit.export.blender.target_params`' names for the imported inputs."""
    return {"base_color": np.asarray(imported["Base Color"]["value"]),
            "metallic": imported["Metallic"]["value"],
            "roughness": imported["Roughness"]["value"],
            "anisotropic": imported["Anisotropic"]["value"],
            "anisotropic_rotation": imported["Anisotropic Rotation"]["value"],
            "ior": imported["IOR"]["value"],
            "specular_tint": np.asarray(imported["Specular Tint"]["value"])}


@pytest.fixture(scope="module")
def renders(tmp_path_factory, bpy_python):
    root = tmp_path_factory.mktemp("render_blender_gltf")
    few = tuple(hemisphere_grid(3, 4)) + (None,)
    out = {}
    for label in LABELS:
        fit = rs.bundled_fit(label)
        result = microfit.export(fit, "gltf", root / f"{label}.gltf", directions=few)
        script = root / f"{label}_import.py"
        values_path = root / f"{label}_imported.json"
        script.write_text(IMPORT.format(gltf=str(result.files[0]), values=str(values_path)))
        theirs = cycles_render(bpy_python, script, root / f"{label}.exr")
        imported = json.loads(values_path.read_text())
        gplan, bplan = gltf.plan(fit), blender.plan(fit)
        out[label] = {
            "values": result.values, "imported": imported, "theirs": theirs,
            "principled": rs.microfit_render(
                bplan.target, blender.target_params(bplan, principled_values(imported))),
            "target": rs.microfit_render(gplan.target,
                                         gltf.target_params(gplan, result.values)),
            "fit": rs.microfit_render(fit.model, fit.model_params()),
        }
    return out


@pytest.mark.parametrize("label", LABELS)
def test_importer_keeps_the_material(renders, label):
    """Base colour, metallic, roughness, white specular tint, nothing linked; the dielectric's
    ``ior`` as IOR with the neutral Specular IOR Level 0.5 (Principled's F0 = that of IOR)."""
    r = renders[label]
    got, values = r["imported"], r["values"]
    np.testing.assert_allclose(got["Base Color"]["value"], values["baseColorFactor"], atol=1e-6)
    assert got["Metallic"]["value"] == float(values["metallicFactor"])
    assert got["Roughness"]["value"] == pytest.approx(float(values["roughnessFactor"]), abs=1e-6)
    np.testing.assert_allclose(got["Specular Tint"]["value"], 1.0)
    assert not any(v["linked"] for v in got.values())
    if "ior" in values:
        assert got["IOR"]["value"] == pytest.approx(float(values["ior"]), abs=1e-6)
        assert got["Specular IOR Level"]["value"] == 0.5


def test_importer_copies_anisotropy_strength(renders):
    """Blender's importer writes ``anisotropyStrength`` as ``Anisotropic`` and the rotation
    as a fraction of a turn (what makes the brushed metal differ from glTF's model), and
    links no Tangent (Cycles' default, radial about the object's z, is this sphere's u)."""
    got, values = renders["brushed"]["imported"], renders["brushed"]["values"]
    assert got["Anisotropic"]["value"] == pytest.approx(
        float(values["anisotropyStrength"]), abs=1e-6)
    assert got["Anisotropic Rotation"]["value"] == pytest.approx(
        float(values["anisotropyRotation"]) / (2 * np.pi), abs=1e-6)
    assert not got["Tangent"]["linked"]


@pytest.mark.parametrize("label", LABELS)
def test_cycles_draws_the_imported_principled(renders, label):
    r = renders[label]
    assert rs.log_rms(r["theirs"], r["principled"]) < BOUND[label]


@pytest.mark.parametrize("label", LABELS)
def test_cycles_draws_gltfs_model_within_the_importers_difference(renders, label):
    """Against glTF's model of the file: within the bound, and the importer's own difference
    (imported Principled vs glTF's model) predicts it to the Cycles bound."""
    r = renders[label]
    measured = rs.log_rms(r["theirs"], r["target"])
    predicted = rs.log_rms(r["principled"], r["target"])
    assert measured < GLTF_BOUND[label]
    assert abs(measured - predicted) < BOUND[label]


def test_figures(renders):
    """With ``MICROFIT_RENDER_FIGURES=DIR``: microfit's render of glTF's model | Cycles' of
    the imported glTF | microfit's of the imported Principled | 10 x |Cycles - that|."""
    for label, r in renders.items():
        rs.figure(f"blender_gltf_{label}.png", [r["target"], r["theirs"], r["principled"],
                                                10 * np.abs(r["theirs"] - r["principled"])])
