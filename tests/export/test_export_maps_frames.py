"""The maps glTF carries the capture's frames: ``normalTexture`` from its normal map and the
anisotropy directions relative to each texel's own tangent (a tangent map turning a region by
50 deg used to leave its directions 50 deg off); texels whose F0 needs an ior above 10 are
glTF metals (``metallic = 1``, ``baseColor = F0``), not one material-wide ior of 44.7."""

from __future__ import annotations


import numpy as np
import pytest
from gltf_files import decoded, read_gltf, texture, validate
from maps_cases import frames_capture, make_maps

from microfit import Model
from microfit.maps.capture import texel_frames

H, W = 12, 16


def _capture(folder):
    """A capture manifest with tilted normals (up to ~25 deg) and a tangent map that turns
    the right half by 50 deg; one (unused) image."""
    y, x = np.mgrid[0:H, 0:W]
    tilt = np.radians(25.0) * (x / (W - 1) - 0.5) * 2
    normals = np.stack([np.sin(tilt), 0.2 * np.sin(tilt) * (y / H), np.cos(tilt)], -1)
    turn = np.where(x >= W // 2, np.radians(50.0), 0.0)
    tangents = np.stack([np.cos(turn), np.sin(turn), np.zeros_like(turn)], -1)
    return frames_capture(folder, normals, tangents), normals, tangents


def _maps(folder, capture, params, model):
    """A finished maps folder of ``capture`` (the writer's own fake tile:
    :func:`maps_cases.make_maps`)."""
    return make_maps(folder, model, params, H, W, source=str(capture))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from microfit import cli

    root = tmp_path_factory.mktemp("frames")
    capture, normals, tangents = _capture(root / "capture")
    rng = np.random.default_rng(3)
    rot = rng.uniform(-1.2, 1.2, (H, W))
    f0 = np.full((H, W, 3), 0.04)
    f0[:3, :4] = [0.95, 0.80, 0.40]  # gold texels: an ior of 44.7 before
    params = {"alpha_x": np.full((H, W), 0.3), "alpha_y": np.full((H, W), 0.05),
              "rotation": rot, "f0": f0, "diffuse_albedo": np.where(f0 > 0.5, 0.0, 0.4)}
    params = {k: np.asarray(v, np.float32).astype(np.float64) for k, v in params.items()}
    folder = _maps(root / "maps", capture, params, Model(anisotropic=True, diffuse=True))
    out = root / "m.glb"
    assert cli.main(["export", str(folder), "--to", "gltf", "-o", str(out), "--quiet"]) == 0
    return {"path": out, "params": params, "normals": normals, "tangents": tangents}


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    # Axial (pi-periodic) directions: the lobe does not tell d from -d.
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)))


def test_normal_texture_is_the_capture_normal_map(exported):
    doc, blob = read_gltf(exported["path"])
    material = doc["materials"][0]
    n = texture(doc, blob, material["normalTexture"]) / 255.0 * 2.0 - 1.0
    assert _angle_deg(n, exported["normals"]).max() < 1.0


def test_directions_follow_each_texels_tangent_within_one_degree(exported):
    doc, values = decoded(exported["path"])
    theta = values["anisotropyRotation"]  # in the quad's tangent space
    n, t, b = texel_frames(exported["normals"].reshape(-1, 3),
                           exported["tangents"].reshape(-1, 3))
    rot = exported["params"]["rotation"].reshape(-1)
    want = np.cos(rot)[:, None] * t + np.sin(rot)[:, None] * b  # the fitted tangent
    # What a viewer does: the tangent-space direction onto the texel's tangent plane.
    v = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], -1).reshape(-1, 3)
    v[:, 2] = -(v[:, 0] * n[:, 0] + v[:, 1] * n[:, 1]) / n[:, 2]
    err = _angle_deg(v, want)
    assert err.max() <= 1.0, err.max()
    # The 50-deg turn of the tangent map is in the directions (not only in the fit's frame).
    right = (np.arange(H * W) % W) >= W // 2
    naive = np.stack([np.cos(rot), np.sin(rot), np.zeros_like(rot)], -1)
    assert np.median(_angle_deg(naive[right], want[right])) > 20.0


def test_gold_texels_are_metals_and_no_ior_above_ten(exported):
    doc, values = decoded(exported["path"])
    metal = values["metallicFactor"]
    assert np.all(metal[:3, :4] == 1.0) and np.all(metal[3:, :] == 0.0)
    # sRGB bytes: half a step is 4.3e-3 in linear terms at 0.95.
    assert np.abs(values["baseColorFactor"][:3, :4] - [0.95, 0.80, 0.40]).max() < 5e-3
    ior = doc["materials"][0]["extensions"]["KHR_materials_ior"]["ior"]
    assert 1.0 <= ior <= 10.0
    assert abs(ior - 1.5) < 0.01  # the dielectric texels' F0 of 0.04


def test_validator_reports_no_errors_or_warnings(exported):
    (issues,) = validate([exported["path"]])
    codes = [m["code"] for m in issues["messages"]]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, codes
