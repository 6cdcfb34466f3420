"""The glTF files the export and render checks read back (not a test module): the Khronos
validator's issues of a file (npm ``gltf-validator`` in ``.tools/node_modules``, run in node),
a ``.glb`` / ``.gltf``'s JSON document and buffer, a texture's pixels (decoded by Pillow), and
the per-texel values a glTF viewer reads from a maps glTF (sRGB decoded by colour-science).

Sources: the glTF 2.0 specification (sec. 4.4 GLB file format: header, JSON and BIN chunks;
sec. 3.9 materials, ``KHR_materials_anisotropy``, ``KHR_materials_ior``,
``KHR_materials_specular``).
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import struct
import subprocess

import numpy as np
import pytest
from testtools import ROOT, tool

VALIDATOR = ROOT / ".tools" / "node_modules" / "gltf-validator"
RUNNER = """
const fs = require('fs');
const validator = require(process.argv[1]);
const paths = process.argv.slice(2);
Promise.all(paths.map(p => validator.validateBytes(new Uint8Array(fs.readFileSync(p)),
                                                   {uri: p, maxIssues: 100})))
  .then(rs => console.log(JSON.stringify(rs.map(r => r.issues))))
  .catch(e => { console.error(String(e)); process.exit(3); });
"""


def validate(paths):
    """The validator's issue summaries of ``paths`` (one node process for all)."""
    tool("gltf-validator", VALIDATOR)
    if shutil.which("node") is None:
        pytest.fail("node is not on PATH (the glTF validator runs in it)")
    run = subprocess.run(["node", "-e", RUNNER, str(VALIDATOR), *map(str, paths)],
                         capture_output=True, text=True, timeout=60, check=True)
    return json.loads(run.stdout)


def read_gltf(path):
    """``(document, buffer bytes)`` of a .glb (GLB chunks) or a .gltf (data URI)."""
    data = path.read_bytes()
    if path.suffix == ".glb":
        magic, version, total = struct.unpack_from("<4sII", data, 0)
        assert (magic, version, total) == (b"glTF", 2, len(data))
        n_json, kind = struct.unpack_from("<I4s", data, 12)
        assert kind == b"JSON"
        doc = json.loads(data[20:20 + n_json])
        n_bin, kind = struct.unpack_from("<I4s", data, 20 + n_json)
        assert kind == b"BIN\0"
        return doc, data[28 + n_json:28 + n_json + n_bin]
    doc = json.loads(data)
    uri = doc["buffers"][0]["uri"]
    return doc, base64.b64decode(uri.split(",", 1)[1])


def texture(doc, blob, info):
    """The pixels (``uint8 (H, W, C)``, row 0 first) of a material's ``textureInfo``."""
    from PIL import Image

    image = doc["images"][doc["textures"][info["index"]]["source"]]
    view = doc["bufferViews"][image["bufferView"]]
    png = blob[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
    assert image["mimeType"] == "image/png"
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def decoded(path):
    """What a glTF viewer reads: the material's per-texel glTF values from the PNG bytes."""
    from colour.models import eotf_sRGB

    doc, blob = read_gltf(path)
    m = doc["materials"][0]
    pbr, ext = m["pbrMetallicRoughness"], m.get("extensions", {})
    mr = texture(doc, blob, pbr["metallicRoughnessTexture"]) / 255.0
    values = {"roughnessFactor": mr[..., 1] * pbr["roughnessFactor"],
              "metallicFactor": mr[..., 2] * pbr["metallicFactor"],
              "baseColorFactor": eotf_sRGB(texture(doc, blob, pbr["baseColorTexture"]) / 255.0)
              * np.asarray(pbr["baseColorFactor"][:3])}
    if "KHR_materials_anisotropy" in ext:
        a = ext["KHR_materials_anisotropy"]
        t = texture(doc, blob, a["anisotropyTexture"]) / 255.0
        d = 2.0 * t[..., :2] - 1.0
        values["anisotropyRotation"] = np.arctan2(d[..., 1], d[..., 0]) + a["anisotropyRotation"]
        values["anisotropyStrength"] = t[..., 2] * a["anisotropyStrength"]
    if "KHR_materials_ior" in ext:
        values["ior"] = ext["KHR_materials_ior"]["ior"]
    if "KHR_materials_specular" in ext:
        s = ext["KHR_materials_specular"]
        values["specularFactor"] = s["specularFactor"]
        values["specularColorFactor"] = eotf_sRGB(
            texture(doc, blob, s["specularColorTexture"]) / 255.0) * np.asarray(
            s["specularColorFactor"])
    return doc, values
