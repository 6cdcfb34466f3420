"""The tilted gold quad of the maps render checks (not a test module): a 16 x 16 capture whose
normal map tilts three quadrants (by 30 deg towards +x, towards +y, and to the light's half
vector: :func:`tilted_normals`), its maps folder written by the real writer and exported to
glTF (:func:`export_quad`), the normals a viewer reads back from the file, and the mean
radiance per quadrant of a render of it. Used by the three.js (``test_render_maps``) and the
Blender (``test_render_blender_maps``) checks."""

from __future__ import annotations

import numpy as np
import render_scene as rs
from gltf_files import read_gltf, texture
from maps_cases import frames_capture, make_maps

H = W = 16
TILT = np.radians(30.0)


def tilted_normals():
    """The capture's normal map ``(H, W, 3)``, by quadrant from the top left: flat, 30 deg
    towards ``+x``, 30 deg towards ``+y``, the light's half vector."""
    half = np.asarray(rs.LIGHT) + [0.0, 0.0, 1.0]
    out = np.empty((H, W, 3))
    out[:H // 2, :W // 2] = [0.0, 0.0, 1.0]
    out[:H // 2, W // 2:] = [np.sin(TILT), 0.0, np.cos(TILT)]
    out[H // 2:, :W // 2] = [0.0, np.sin(TILT), np.cos(TILT)]
    out[H // 2:, W // 2:] = half / np.linalg.norm(half)
    return out


def quad_capture(folder, normals, tangents=None):
    """A capture manifest with the normal (and tangent) map and one (unused) image."""
    return frames_capture(folder, normals, tangents)


def export_quad(root, model, params, capture):
    """The maps folder of ``params`` (float32, as fit-maps writes) and its ``.gltf``."""
    from microfit import cli

    params = {k: v.astype(np.float32).astype(np.float64) for k, v in params.items()}
    folder = make_maps(root / "maps", model, params, H, W, source=str(capture))
    path = root / "quad.gltf"
    assert cli.main(["export", str(folder), "--to", "gltf", "-o", str(path), "--quiet"]) == 0
    return params, path


def normals_in_file(path):
    """The unit normals ``(H, W, 3)`` a viewer reads from the ``normalTexture`` (bytes
    ``/ 255 * 2 - 1``, x and y times ``scale``, normalised: glTF 2.0 sec. 3.9.3)."""
    doc, blob = read_gltf(path)
    info = doc["materials"][0]["normalTexture"]
    n = texture(doc, blob, info) / 255.0 * 2.0 - 1.0
    n[..., :2] *= info.get("scale", 1.0)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def quadrant_means(image, index):
    """Mean radiance ``(4, 3)`` of the uniform texels' pixels per quadrant (flat, +x, +y,
    half vector)."""
    row, col = index // W, index % W
    inner = (index >= 0) & (row % (H // 2) > 0) & (row % (H // 2) < H // 2 - 1) \
        & (col % (W // 2) > 0) & (col % (W // 2) < W // 2 - 1)
    out = []
    for top, left in ((True, True), (True, False), (False, True), (False, False)):
        m = inner & ((row < H // 2) == top) & ((col < W // 2) == left)
        out.append(image[m].mean(axis=0))
    return np.asarray(out)
