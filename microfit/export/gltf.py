"""glTF 2.0 export: a UV sphere with normals, tangents and texture coordinates, and the material
(``.gltf`` with the buffer embedded, or a ``.glb`` container).

Material (Khronos glTF 2.0 specification, Appendix B; extensions ``KHR_materials_ior``,
``KHR_materials_specular``, ``KHR_materials_anisotropy``):

* roughness: ``roughnessFactor = sqrt(alpha_b)`` (glTF's ``alpha = r^2``); anisotropic fits
  add ``anisotropyStrength`` ``s`` and ``anisotropyRotation`` with
  ``alpha_t = mix(r^2, 1, s^2)`` along the tangent turned counter-clockwise (towards the
  bitangent) by the rotation in radians, ``alpha_b = r^2``. glTF stretches the lobe along
  its tangent only, so where ``alpha_y > alpha_x`` the axes are swapped and ``pi/2`` added.
* metals (no diffuse lobe, ``F90 = 1``): ``metallicFactor = 1``, ``baseColorFactor = F0``
  (glTF's metal Fresnel is Schlick's with that F0).
* dielectrics: ``metallicFactor = 0``, ``baseColorFactor`` = the diffuse albedo, and the
  Fresnel term ``F0 = ((ior - 1)/(ior + 1))^2 specularColorFactor specularFactor``,
  ``F90 = specularFactor``: the ``ior`` is chosen so that the largest channel of
  ``specularColorFactor`` is 1 (a grey F0 needs no ``KHR_materials_specular``).

glTF's BRDF is GGX with height-correlated Smith masking and Schlick's Fresnel; its diffuse
lobe is weighted by ``1 - max(F)`` (``fresnel_mix``). The fidelity statement evaluates
exactly that model; a Beckmann fit cannot be exported without ``--refit``.
"""

from __future__ import annotations

import base64
import json
import struct

import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel
from .. import roughness as _roughness
from ..io.atomic import atomic_write
from ..model import Model
from .base import (ETA_MAX, F0_ETA_MAX, Plan, Range, UnsupportedExport, axes, channels,
                   f0_f90, rgb, target_dict)
from .fidelity import TargetModel
from .mesh import uv_sphere

__all__ = ["NAME", "SUFFIX", "RANGES", "F0_IOR_MAX", "plan", "convert", "target_params",
           "material_params", "accessor", "document", "glb", "write", "read"]

NAME = "gltf"
SUFFIX = ".gltf"
#: The documented range of every value written (glTF 2.0 schema ``material.pbrMetallicRoughness``,
#: ``KHR_materials_ior`` -- ``ior >= 1``, capped here at :data:`~microfit.export.base.ETA_MAX` --,
#: ``KHR_materials_specular`` -- ``specularColorFactor >= 0``, no maximum --,
#: ``KHR_materials_anisotropy``); checked by :func:`microfit.export.base.check_values`.
RANGES = {
    "baseColorFactor": Range(0.0, 1.0, "glTF 2.0 baseColorFactor"),
    "metallicFactor": Range(0.0, 1.0, "glTF 2.0 metallicFactor"),
    "roughnessFactor": Range(0.0, 1.0, "glTF 2.0 roughnessFactor"),
    "ior": Range(1.0, ETA_MAX, "KHR_materials_ior, capped at 10"),
    "specularFactor": Range(0.0, 1.0, "KHR_materials_specular"),
    "specularColorFactor": Range(0.0, float("inf"), "KHR_materials_specular"),
    "anisotropyStrength": Range(0.0, 1.0, "KHR_materials_anisotropy"),
}
#: The largest F0 carried by ``ior`` (that of :data:`~microfit.export.base.ETA_MAX`); the rest
#: goes to ``specularColorFactor``.
F0_IOR_MAX = F0_ETA_MAX
#: ``specularColorFactor`` within this of 1 everywhere (and ``specularFactor`` of 1) is left out.
_EXACT = 1e-12


def plan(result, refit=False) -> Plan:
    """glTF's model for ``result`` (``refit``: the model a ``--refit`` fits, whatever the NDF)."""
    model = result.model
    if channels(result) not in (1, 3):
        raise UnsupportedExport(f"glTF colours are RGB: a fit of {channels(result)} channels "
                                "cannot be exported to glTF")
    if model.ndf != "ggx" and not refit:
        raise UnsupportedExport(f"glTF 2.0 has no {model.ndf} distribution (GGX only): export a "
                                "GGX fit, or add --refit DATA.csv to fit glTF's own model")
    params = result.params
    f90 = np.atleast_1d(params.get("f90", 1.0)) if model.fresnel == "schlick" else np.ones(1)
    metal = not model.diffuse and bool(np.all(f90 == 1.0))
    caveats = []
    if model.fresnel != "schlick":
        caveats.append("glTF's Fresnel is Schlick's with the fitted F0: the fitted "
                       f"{model.fresnel} curve is not reproduced at grazing angles")
    if model.masking != "smith-correlated":
        caveats.append(f"glTF's masking is height-correlated Smith, the fit used {model.masking}")
    if model.multiscatter:
        caveats.append("glTF has no multiple-scattering compensation: the fit's is dropped")
    if model.diffuse:
        caveats.append("glTF weights the diffuse lobe by 1 - max(F) (fresnel_mix); the fit adds it")
    if model.fresnel == "schlick" and np.ptp(f90) > 0:
        caveats.append("glTF's F90 (specularFactor) is grey: the largest channel is used")
    if metal and model.fresnel == "schlick" and np.any(f90 != 1.0):
        caveats.append("glTF's metals have F90 = 1")
    if model.anisotropic:
        # Measured: tests/export/test_render_blender_gltf.py (benchmarks/results/render/blender_gltf.md).
        caveats.append("Blender 5.0's glTF importer copies anisotropyStrength into the "
                       "Principled BSDF's Anisotropic, which means another roughness pair: "
                       "the highlight's shape is lost there; for Blender use --to blender")
    target = TargetModel(
        Model(ndf="ggx", anisotropic=model.anisotropic, masking="smith-correlated",
              fresnel="schlick", diffuse=model.diffuse, multiscatter=False),
        diffuse_rule="gltf",
        caveats=tuple(caveats),
    )
    specular = False
    if not metal:
        f0, f90v = (np.asarray(v) for v in f0_f90(model, {k: jnp.asarray(v) for k, v in
                                                          _model_params(result).items()}))
        specular = bool(np.ptp(np.atleast_1d(f0)) > _EXACT or np.any(np.abs(f90v - 1) > _EXACT))
    return Plan(target, {"metal": metal, "specular": specular,
                         "anisotropic": model.anisotropic})


def _model_params(result):
    names = result.model.param_names + result.model.optional_param_names
    return {k: np.asarray(v, float) for k, v in result.params.items() if k in names}


def convert(model, plan_, p) -> dict:
    """The glTF material values of the parameters ``p`` of ``model`` (``jax.numpy``)."""
    ax, ay, rot = axes(model, p)
    r, s, rotation = _roughness.alpha_to_gltf(ax, ay, rot)
    out = {"roughnessFactor": r}
    if plan_.choices["anisotropic"]:
        out["anisotropyStrength"] = s
        out["anisotropyRotation"] = rotation
    f0, f90 = f0_f90(model, p)
    f0, f90 = rgb(f0), rgb(f90)
    if plan_.choices["metal"]:
        out["baseColorFactor"] = f0
        out["metallicFactor"] = jnp.asarray(1.0)
        return out
    diffuse = rgb(p["diffuse_albedo"]) if model.diffuse else jnp.zeros(3)
    out["baseColorFactor"] = diffuse
    out["metallicFactor"] = jnp.asarray(0.0)
    specular = jnp.max(f90)
    f0_ior = jnp.clip(jnp.max(f0) / specular, 0.0, F0_IOR_MAX)
    out["ior"] = _fresnel.ior_from_f0(f0_ior)
    if plan_.choices["specular"]:
        out["specularFactor"] = specular
        scale = f0_ior * specular
        out["specularColorFactor"] = jnp.where(scale > 0, f0 / jnp.where(scale > 0, scale, 1.0),
                                               1.0)
    return out


def target_params(plan_, values) -> dict:
    """Parameters of ``plan_.target.model`` from glTF values (what a glTF viewer renders)."""
    model = plan_.target.model
    p = material_params(values, float(values["metallicFactor"]) == 1.0, model.anisotropic,
                        model.diffuse)
    return target_dict(**{k: np.asarray(v, float) for k, v in p.items()})


def material_params(values, metal, anisotropic, diffuse) -> dict:
    """The inverse of :func:`convert`, vectorised: microfit parameters (``jnp`` arrays) of
    glTF values that may be per texel (scalars ``(...)``, colours ``(..., 3)``).

    ``metal`` (``metallic = 1``) or dielectric (``metallic = 0``) is one decision for all
    values, as in :func:`plan`; ``ior``, ``specularFactor`` and ``specularColorFactor`` take
    glTF's defaults (1.5, 1, white) where absent.
    """
    r = jnp.asarray(values["roughnessFactor"])
    if anisotropic:
        ax, ay, rot = _roughness.gltf_to_alpha(r, values.get("anisotropyStrength", 0.0),
                                               values.get("anisotropyRotation", 0.0))
        out = {"alpha_x": ax, "alpha_y": ay, "rotation": rot}
    else:
        out = {"alpha": r * r}
    base = jnp.asarray(values["baseColorFactor"])[..., :3]
    if metal:
        return {**out, "f0": base, "f90": jnp.asarray(1.0)}
    ior = jnp.asarray(values.get("ior", 1.5))
    f0_ior = jnp.where(ior == 0.0, 1.0, _fresnel.f0_from_ior(ior))
    spec = jnp.asarray(values.get("specularFactor", 1.0))
    colour = jnp.asarray(values.get("specularColorFactor", [1.0, 1.0, 1.0]))
    out.update(f0=f0_ior[..., None] * colour * spec[..., None], f90=spec)
    if diffuse:
        out["diffuse_albedo"] = base
    return out


def accessor(doc, blob, array, kind, target=None, minmax=False):
    """Append ``array`` to the buffer ``blob`` with its bufferView and accessor; its index."""
    array = np.ascontiguousarray(array)
    while len(blob) % 4:
        blob.append(0)
    offset = len(blob)
    blob.extend(array.tobytes())
    view = {"buffer": 0, "byteOffset": offset, "byteLength": array.nbytes}
    if target is not None:
        view["target"] = target
    doc["bufferViews"].append(view)
    component = 5126 if array.dtype == np.float32 else 5125
    acc = {"bufferView": len(doc["bufferViews"]) - 1, "componentType": component,
           "count": int(array.shape[0]), "type": kind}
    if minmax:
        acc["min"] = [float(v) for v in array.min(axis=0)]
        acc["max"] = [float(v) for v in array.max(axis=0)]
    doc["accessors"].append(acc)
    return len(doc["accessors"]) - 1


def document(values, name="microfit", extras=None, binary=False):
    """The complete glTF 2.0 document: a JSON dict with the buffer as a data URI, or, with
    ``binary``, ``(dict without the URI, buffer bytes)`` for a ``.glb``."""
    sphere = uv_sphere()
    doc = {"asset": {"version": "2.0", "generator": "microfit export"}, "scene": 0,
           "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": name}],
           "bufferViews": [], "accessors": []}
    blob = bytearray()
    attributes = {
        "POSITION": accessor(doc, blob, sphere.positions, "VEC3", 34962, minmax=True),
        "NORMAL": accessor(doc, blob, sphere.normals, "VEC3", 34962),
        "TANGENT": accessor(doc, blob, sphere.tangents, "VEC4", 34962),
        "TEXCOORD_0": accessor(doc, blob, sphere.uv, "VEC2", 34962),
    }
    indices = accessor(doc, blob, sphere.indices, "SCALAR", 34963)
    doc["meshes"] = [{"name": name, "primitives": [
        {"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]}]
    while len(blob) % 4:
        blob.append(0)
    doc["buffers"] = [{"byteLength": len(blob)}]
    if not binary:
        doc["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                    + base64.b64encode(bytes(blob)).decode("ascii"))
    pbr = {"baseColorFactor": [float(v) for v in values["baseColorFactor"]] + [1.0],
           "metallicFactor": float(values["metallicFactor"]),
           "roughnessFactor": float(values["roughnessFactor"])}
    material = {"name": name, "pbrMetallicRoughness": pbr}
    ext = {}
    if "ior" in values:
        ext["KHR_materials_ior"] = {"ior": float(values["ior"])}
    if "specularFactor" in values:
        ext["KHR_materials_specular"] = {
            "specularFactor": float(values["specularFactor"]),
            "specularColorFactor": [float(v) for v in values["specularColorFactor"]]}
    if "anisotropyStrength" in values:
        ext["KHR_materials_anisotropy"] = {
            "anisotropyStrength": float(values["anisotropyStrength"]),
            "anisotropyRotation": float(values["anisotropyRotation"])}
    if ext:
        material["extensions"] = ext
        doc["extensionsUsed"] = sorted(ext)
    if extras:
        material["extras"] = extras
    doc["materials"] = [material]
    return (doc, bytes(blob)) if binary else doc


def glb(doc, blob) -> bytes:
    """A binary glTF container (glTF 2.0 spec, "GLB File Format"): header, JSON and BIN chunks,
    each padded to 4 bytes (JSON with spaces, BIN with zeros)."""
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    header = struct.pack("<4sII", b"glTF", 2, total)
    return (header + struct.pack("<I4s", len(text), b"JSON") + text
            + struct.pack("<I4s", len(blob), b"BIN\0") + blob)


def write(out, values, stderr, plan_, *, force=False, extras=None):
    """Write the ``.gltf`` (JSON, embedded buffer) or, for an ``.glb`` name, the binary
    container, atomically; returns the paths."""
    if str(out).lower().endswith(".glb"):
        atomic_write(out, glb(*document(values, extras=extras, binary=True)), force=force)
    else:
        atomic_write(out, json.dumps(document(values, extras=extras), indent=1) + "\n",
                     force=force)
    return [out]


def read(path) -> dict:
    """The material values of a ``.gltf`` file, read with ``pygltflib`` (for the tests)."""
    import pygltflib

    gltf = pygltflib.GLTF2().load(str(path))
    material = gltf.materials[0]
    pbr = material.pbrMetallicRoughness
    values = {"baseColorFactor": list(pbr.baseColorFactor[:3]),
              "metallicFactor": pbr.metallicFactor, "roughnessFactor": pbr.roughnessFactor}
    ext = material.extensions or {}
    values.update(ext.get("KHR_materials_ior", {}))
    values.update(ext.get("KHR_materials_specular", {}))
    values.update(ext.get("KHR_materials_anisotropy", {}))
    return values
