"""The glTF 2.0 document of parameter maps: a textured quad, its textures embedded as PNG.

:func:`quad` is the rectangle (its orientation: the notes of :mod:`microfit.export.gltf_maps`),
:func:`document` the glTF around it with the material of
:func:`microfit.export.gltf_maps_material.material` (``KHR_materials_ior``, ``_specular``,
``_anisotropy`` where it uses them), as JSON with a data URI or as the parts of a ``.glb``.
"""

from __future__ import annotations

import base64
from typing import NamedTuple

import numpy as np

from . import gltf
from .gltf_maps_material import MapsMaterial
from .textures import encode_png

__all__ = ["Quad", "document", "quad"]

#: Sampler: linear filtering, clamped at the edges (no wrap-around bleeding).
_SAMPLER = {"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}


class Quad(NamedTuple):
    """A textured rectangle (float32 vertex arrays, uint32 indices)."""

    positions: np.ndarray  # (4, 3)
    normals: np.ndarray  # (4, 3)
    tangents: np.ndarray  # (4, 4)
    uv: np.ndarray  # (4, 2)
    indices: np.ndarray  # (6,)


def quad(height, width) -> Quad:
    """The quad of ``height x width`` texels in the ``xy`` plane facing ``+z``, its longer
    side 1, UV ``(0, 0)`` at the top-left corner (see the module notes)."""
    a = 0.5 * width / max(height, width)
    b = 0.5 * height / max(height, width)
    # top-left, top-right, bottom-left, bottom-right
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float32)
    positions = np.stack([-a + 2 * a * uv[:, 0], b - 2 * b * uv[:, 1], np.zeros(4)], axis=-1)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    tangents = np.tile([1.0, 0.0, 0.0, 1.0], (4, 1))
    indices = np.array([0, 2, 1, 1, 2, 3], np.uint32)  # counter-clockwise seen from +z
    return Quad(positions.astype(np.float32), normals.astype(np.float32),
                tangents.astype(np.float32), uv, indices)


def _texture(doc, blob, role, pixels):
    """Append a PNG image, its texture and bufferView; the texture's index."""
    png = encode_png(pixels)
    blob.extend(b"\0" * (-len(blob) % 4))
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(png)})
    blob.extend(png)
    doc["images"].append({"bufferView": len(doc["bufferViews"]) - 1, "mimeType": "image/png",
                          "name": role})
    doc["textures"].append({"sampler": 0, "source": len(doc["images"]) - 1, "name": role})
    return {"index": len(doc["textures"]) - 1}


def document(maps, mat: MapsMaterial, *, binary=False, extras=None):
    """The glTF 2.0 document of the textured quad of ``maps`` (a
    :class:`~microfit.export.gltf_maps.ParameterMaps`): a JSON dict with the buffer as a data
    URI, or, with ``binary``, ``(dict without the URI, buffer bytes)`` for a ``.glb``."""
    name = maps.manifest_path.parent.name or "microfit maps"
    doc = {"asset": {"version": "2.0", "generator": "microfit export (maps)"}, "scene": 0,
           "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": name}],
           "bufferViews": [], "accessors": [], "images": [], "textures": [],
           "samplers": [dict(_SAMPLER)]}
    blob = bytearray()
    q = quad(maps.height, maps.width)
    attributes = {
        "POSITION": gltf.accessor(doc, blob, q.positions, "VEC3", 34962, minmax=True),
        "NORMAL": gltf.accessor(doc, blob, q.normals, "VEC3", 34962),
        "TANGENT": gltf.accessor(doc, blob, q.tangents, "VEC4", 34962),
        "TEXCOORD_0": gltf.accessor(doc, blob, q.uv, "VEC2", 34962),
    }
    indices = gltf.accessor(doc, blob, q.indices, "SCALAR", 34963)
    doc["meshes"] = [{"name": name, "primitives": [
        {"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]}]
    tex = {role: _texture(doc, blob, role, px) for role, px in mat.images.items()}
    # The per-texel frames: the tangent-space normal (glTF: +x the vertex tangent, +y the
    # bitangent, +z the vertex normal; the quad's are the capture's base frame).
    blob.extend(b"\0" * (-len(blob) % 4))
    doc["buffers"] = [{"byteLength": len(blob)}]
    if not binary:
        doc["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                    + base64.b64encode(bytes(blob)).decode("ascii"))
    pbr = {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "baseColorTexture": tex["baseColor"],
           "metallicFactor": 1.0, "roughnessFactor": 1.0,
           "metallicRoughnessTexture": tex["metallicRoughness"]}
    material_ = {"name": name, "pbrMetallicRoughness": pbr}
    if "normal" in tex:
        material_["normalTexture"] = dict(tex["normal"], scale=1.0)
    ext = {}
    if "ior" in mat.factors:
        ext["KHR_materials_ior"] = {"ior": mat.factors["ior"]}
    if "specularColor" in tex:
        ext["KHR_materials_specular"] = {"specularFactor": mat.factors["specularFactor"],
                                         "specularColorFactor": [1.0, 1.0, 1.0],
                                         "specularColorTexture": tex["specularColor"]}
    if "anisotropy" in tex:
        ext["KHR_materials_anisotropy"] = {"anisotropyStrength": 1.0, "anisotropyRotation": 0.0,
                                           "anisotropyTexture": tex["anisotropy"]}
    if ext:
        material_["extensions"] = ext
        doc["extensionsUsed"] = sorted(ext)
    if extras:
        material_["extras"] = extras
    doc["materials"] = [material_]
    return (doc, bytes(blob)) if binary else doc
