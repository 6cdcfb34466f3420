"""glTF of parameter maps (``microfit export MAPS_DIR --to gltf``): the Khronos validator has
no error or warning, the PNG textures (decoded by Pillow, sRGB by colour-science) read back to
the maps within the 8-bit error the file states, the texel orientation survives, and bad
input exits 2 without writing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from gltf_files import decoded, read_gltf, texture, validate
from helpers import cli_in_process
from maps_cases import make_maps, metal_params

from microfit import Model, roughness
from microfit.export import gltf
from microfit.export.gltf_maps import read_maps

H, W = 12, 16  # not square: a transposed texture would not fit


def halves(top_left, top_right, bottom_left, bottom_right, height=H, width=W):
    """A map whose quadrants hold the four values (scalars or RGB)."""
    rows = np.arange(height)[:, None] < height // 2
    cols = np.arange(width)[None, :] < width // 2
    out = np.empty((height, width) + np.shape(top_left))
    for (r, c), v in {(True, True): top_left, (True, False): top_right,
                      (False, True): bottom_left, (False, False): bottom_right}.items():
        out[(rows == r) & (cols == c)] = v
    return out


def brushed_params():
    """Anisotropic dielectric: roughness differs left/right, rotation top/bottom, a few texels
    with alpha_y > alpha_x (glTF swaps them), coloured F0, diffuse albedo per quadrant."""
    ramp = np.linspace(0.0, 1.0, H * W).reshape(H, W)
    ax = halves(0.02, 0.3, 0.02, 0.3) * (1.0 + 0.5 * ramp)
    ay = ax * halves(0.3, 0.5, 0.2, 0.8)
    ay[-2:, -3:] = ax[-2:, -3:] * 1.7  # swapped axes
    rot = halves(0.6, 0.6, -0.4, -0.4) + 0.05 * ramp
    f0 = halves([0.04, 0.04, 0.04], [0.05, 0.05, 0.05], [0.10, 0.05, 0.02], [0.08, 0.06, 0.03])
    diffuse = halves([0.6, 0.2, 0.1], [0.1, 0.3, 0.7], [0.5, 0.5, 0.5], [0.05, 0.6, 0.1])
    return {"alpha_x": ax, "alpha_y": ay, "rotation": rot, "f0": f0, "diffuse_albedo": diffuse}


CASES = {
    "brushed": (Model(anisotropic=True, diffuse=True), brushed_params, (H, W)),
    "metal": (Model(), metal_params, (8, 8)),
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Each case's maps folder, its parameters, and its export (.glb; the brushed case also
    as a .gltf with the buffer as a data URI)."""
    from microfit import cli

    root = tmp_path_factory.mktemp("maps_gltf")
    out = {}
    for label, (model, make, (h, w)) in CASES.items():
        # The maps hold float32: the truth of the comparisons is what they hold.
        params = {k: v.astype(np.float32).astype(np.float64) for k, v in make().items()}
        folder = make_maps(root / label, model, params, h, w)
        outs = [root / f"{label}.glb"] + ([root / f"{label}.gltf"] if label == "brushed" else [])
        for path in outs:
            assert cli.main(["export", str(folder), "--to", "gltf", "-o", str(path),
                             "--quiet"]) == 0
        out[label] = {"folder": folder, "params": params, "files": outs, "shape": (h, w)}
    return out


def canonical(p):
    """Anisotropic axes ordered ``alpha_x >= alpha_y`` (the rotation advanced by pi/2)."""
    if "alpha_x" not in p:
        return dict(p)
    swap = p["alpha_y"] > p["alpha_x"]
    return {**p, "alpha_x": np.where(swap, p["alpha_y"], p["alpha_x"]),
            "alpha_y": np.where(swap, p["alpha_x"], p["alpha_y"]),
            "rotation": p["rotation"] + np.where(swap, 0.5 * math.pi, 0.0)}


def error(name, got, want):
    if name == "rotation":
        return np.abs(np.remainder(got - want + 0.5 * math.pi, math.pi) - 0.5 * math.pi)
    return np.abs(got - want)


def test_validator_reports_no_errors_or_warnings(exported):
    paths = [p for case in exported.values() for p in case["files"]]
    for path, issues in zip(paths, validate(paths)):
        codes = [m["code"] for m in issues["messages"]]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, (path.name, codes)


@pytest.mark.parametrize("label", list(CASES))
def test_textures_read_back_to_the_maps_within_the_stated_error(exported, label):
    case = exported[label]
    model = CASES[label][0]
    want = canonical(case["params"])
    for path in case["files"]:
        doc, values = decoded(path)
        metal = bool(np.all(values["metallicFactor"] == 1.0))
        assert metal == (not model.diffuse)
        assert np.all(values["metallicFactor"] == float(metal))
        got = canonical({k: np.asarray(v) for k, v in gltf.material_params(
            values, metal, model.anisotropic, model.diffuse).items()})
        stated = doc["materials"][0]["extras"]["microfit"]["quantisation"]
        assert set(stated) - {"method"} == set(want)
        for name in want:
            err = error(name, np.broadcast_to(got[name], want[name].shape), want[name])
            # What the file states is what Pillow's decoding gives (to float rounding).
            assert err.max() == pytest.approx(stated[name]["max_abs"], rel=1e-6, abs=1e-12)
            assert np.median(err) == pytest.approx(stated[name]["median_abs"], rel=1e-6,
                                                   abs=1e-12)
        # Half a step of 1/255 on r = sqrt(alpha): |d alpha| <= r / 255 + 1 / (4 255^2).
        key = "alpha_y" if model.anisotropic else "alpha"
        bound = np.sqrt(want[key]) / 255.0 + 0.25 / 255.0 ** 2
        assert np.all(error(key, got[key], want[key]) <= bound * (1 + 1e-9))
        if model.anisotropic:  # the direction to half a step of 2/255 per component
            assert stated["rotation"]["max_abs"] < 1.5 / 127.5


def test_maps_keep_their_orientation(exported):
    """Left/right (roughness, diffuse) and top/bottom (rotation, F0) halves differ: each shows
    on its side of the textures, and the quad puts row 0 at the top (+y) and column 0 on the
    left (-x), the capture's frame (x = increasing column, y = towards row 0)."""
    path = exported["brushed"]["files"][0]
    doc, values = decoded(path)
    r = values["roughnessFactor"]
    assert r.shape == (H, W)
    assert r[:, : W // 2].max() < r[:, W // 2:].min()  # left smoother
    rot = values["anisotropyRotation"]
    top, bottom = rot[: H // 2, :-3], rot[H // 2:, :-3]  # (the swapped corner aside)
    assert np.all(np.abs(top - 0.62) < 0.05) and np.all(np.abs(bottom + 0.38) < 0.05)
    base = values["baseColorFactor"]
    np.testing.assert_allclose(base[0, 0], [0.6, 0.2, 0.1], atol=0.01)  # top-left
    np.testing.assert_allclose(base[0, -1], [0.1, 0.3, 0.7], atol=0.01)  # top-right
    np.testing.assert_allclose(base[-1, 0], [0.5, 0.5, 0.5], atol=0.01)  # bottom-left
    spec = values["specularColorFactor"]
    assert np.ptp(spec[0, 0]) < 0.02 and spec[-1, 0, 0] > 1.5 * spec[-1, 0, 2]  # grey / warm
    # The mesh: UV (0, 0) at the top-left corner; tangent +x, bitangent n x t = +y.
    mesh = doc["meshes"][0]["primitives"][0]["attributes"]
    _, blob = read_gltf(path)

    def attribute(name, width):
        acc = doc["accessors"][mesh[name]]
        view = doc["bufferViews"][acc["bufferView"]]
        return np.frombuffer(blob, np.float32, acc["count"] * width,
                             view["byteOffset"]).reshape(-1, width)

    pos, uv = attribute("POSITION", 3), attribute("TEXCOORD_0", 2)
    tangent, normal = attribute("TANGENT", 4), attribute("NORMAL", 3)
    x0, x1, y0, y1 = pos[:, 0].min(), pos[:, 0].max(), pos[:, 1].min(), pos[:, 1].max()
    np.testing.assert_allclose(pos[:, 0], x0 + uv[:, 0] * (x1 - x0), atol=1e-7)
    np.testing.assert_allclose(pos[:, 1], y1 - uv[:, 1] * (y1 - y0), atol=1e-7)
    assert (x1 - x0) / (y1 - y0) == pytest.approx(W / H)  # square texels
    np.testing.assert_array_equal(normal, np.tile([0, 0, 1], (4, 1)))
    np.testing.assert_array_equal(tangent, np.tile([1, 0, 0, 1], (4, 1)))


def test_anisotropic_axes_and_rotation_round_trip(exported):
    """Every texel, swapped ones included, reads back as the fitted lobe: the same
    ``(alpha_t, alpha_b)`` with the rotation modulo pi."""
    case = exported["brushed"]
    p = case["params"]
    doc, values = decoded(case["files"][0])
    stated = doc["materials"][0]["extras"]["microfit"]["quantisation"]
    ax, ay, rot = (np.asarray(v) for v in roughness.gltf_to_alpha(
        values["roughnessFactor"], values["anisotropyStrength"],
        values["anisotropyRotation"]))
    swapped = p["alpha_y"] > p["alpha_x"]
    assert swapped.sum() == 6
    tol = 1 + 1e-6
    assert np.all(np.abs(ax - np.maximum(p["alpha_x"], p["alpha_y"]))
                  <= stated["alpha_x"]["max_abs"] * tol)
    assert np.all(np.abs(ay - np.minimum(p["alpha_x"], p["alpha_y"]))
                  <= stated["alpha_y"]["max_abs"] * tol)
    assert stated["alpha_x"]["max_abs"] < 0.01 and stated["alpha_y"]["max_rel"] < 0.06
    want_rot = p["rotation"] + np.where(swapped, 0.5 * math.pi, 0.0)
    assert error("rotation", rot, want_rot).max() <= stated["rotation"]["max_abs"] * tol
    assert stated["rotation"]["max_abs"] < 0.01
    maps = read_maps(case["folder"])  # the reader sees the maps as written, row 0 first
    np.testing.assert_allclose(maps.params["alpha_x"].reshape(H, W), p["alpha_x"], rtol=1e-6)


def test_directions_do_not_flip_between_neighbours(tmp_path):
    """Rotations of +-(pi/2 - 0.05) in alternate columns are one lobe turned by 0.1 rad: the
    texture's direction vectors of neighbours agree (a positive dot product), so linear
    filtering and mipmaps do not average them away, and they read back modulo pi."""
    from microfit.export.gltf_maps import export_maps

    n = 8
    ax = np.full((n, n), 0.2)
    rot = np.where(np.arange(n)[None, :] % 2 == 0, 0.5 * math.pi - 0.05,
                   -0.5 * math.pi + 0.05) * np.ones((n, 1))
    params = {"alpha_x": ax, "alpha_y": 0.3 * ax, "rotation": rot,
              "f0": np.full((n, n, 3), 0.9)}
    folder = make_maps(tmp_path / "maps", Model(anisotropic=True), params, n, n)
    result = export_maps(folder, tmp_path / "m.glb")
    doc, values = decoded(result.files[0])
    d = np.stack([np.cos(values["anisotropyRotation"]), np.sin(values["anisotropyRotation"])],
                 axis=-1)
    assert np.all(np.sum(d[:, 1:] * d[:, :-1], axis=-1) > 0.99)
    assert error("rotation", values["anisotropyRotation"], rot).max() < 0.01


def _cli(argv, capsys):
    return cli_in_process(argv, capsys)

def _break(folder, how):
    """Spoil a copy of a maps folder; the part of the message that names what is wrong."""
    manifest = folder / "maps.json"
    doc = json.loads(manifest.read_text())
    if how == "no-manifest":
        manifest.unlink()
        return "maps.json: not found"
    if how == "format":
        doc["format"] = "microfit.fit/1"
    elif how == "incomplete":
        doc["complete"] = False
    elif how == "beckmann":
        doc["model"]["ndf"] = "beckmann"
    elif how == "missing-exr":
        (folder / "alpha_y.exr").unlink()
        return "alpha_y.exr: image file not found"
    elif how == "size":
        doc["width"] = doc["width"] + 1
    manifest.write_text(json.dumps(doc))
    return {"format": "expected 'microfit.maps/1'", "incomplete": "not marked complete",
            "beckmann": "no beckmann distribution", "size": "alpha_x.exr: 12 x 16 pixels"}[how]


@pytest.mark.parametrize("how", ["no-manifest", "format", "incomplete", "beckmann",
                                 "missing-exr", "size"])
def test_bad_maps_exit_2_and_write_nothing(exported, tmp_path, capsys, how):
    import shutil

    folder = tmp_path / "maps"
    shutil.copytree(exported["brushed"]["folder"], folder)
    fragment = _break(folder, how)
    out = tmp_path / "m.glb"
    proc = _cli(["export", folder, "--to", "gltf", "-o", out], capsys)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and fragment in proc.stderr, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps"]


@pytest.mark.parametrize("argv, fragment", [
    (["--to", "mitsuba"], "--to mitsuba: a maps folder exports to glTF only"),
    (["--to", "gltf", "--refit", "x.csv"], "--refit x.csv: not available for a maps folder"),
    (["--to", "gltf", "-o", "{tmp}/m.png"], "-o {tmp}/m.png: a glTF name ends in .glb"),
    (["--to", "gltf", "-o", "{tmp}/no/m.glb"], "does not exist"),
])
def test_bad_options_exit_2_and_write_nothing(exported, tmp_path, capsys, argv, fragment):
    argv = [a.format(tmp=tmp_path) for a in argv]
    proc = _cli(["export", exported["metal"]["folder"] / "maps.json"] + argv, capsys)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and fragment.format(tmp=tmp_path) in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_existing_output_is_kept_without_force(exported, tmp_path, capsys):
    out = tmp_path / "m.glb"
    out.write_bytes(b"keep me")
    folder = exported["metal"]["folder"]
    proc = _cli(["export", folder, "--to", "gltf", "-o", out], capsys)
    assert proc.returncode == 2 and "already exists" in proc.stderr
    assert out.read_bytes() == b"keep me"
    proc = _cli(["export", folder, "--to", "gltf", "-o", out, "--force"], capsys)
    assert proc.returncode == 0 and "8-bit quantisation alpha" in proc.stdout
    assert out.read_bytes()[:4] == b"glTF"


BPY_IMPORT = """
import json, sys, bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[-1])
obj = next(o for o in bpy.data.objects if o.type == "MESH")
uv = obj.data.uv_layers.active.data
corners = [{"position": list(obj.matrix_world @ obj.data.vertices[loop.vertex_index].co),
            "uv": list(uv[loop.index].uv)} for loop in obj.data.loops]
images = {im.name: {"size": list(im.size), "colorspace": im.colorspace_settings.name,
                    "pixels": [round(v * 255) for v in im.pixels]} for im in bpy.data.images}
bsdf = next(n for n in bpy.data.materials[0].node_tree.nodes if n.type == "BSDF_PRINCIPLED")
links = {s.name: [l.from_node.type + ":" + l.from_socket.name for l in s.links]
         for s in bsdf.inputs if s.is_linked}
print("READBACK " + json.dumps({"corners": corners, "images": images, "links": links}))
"""


def test_blender_imports_the_textures_in_place(exported, tmp_path):
    """Blender's own glTF importer (bpy, ``.tools/bpy``) wires every texture to its
    Principled BSDF input with the right colour space, and at each corner of the imported
    quad samples the texel of that corner of the maps."""
    from blender_scene import BPY_PYTHON, run_in_bpy
    from testtools import tool

    tool("bpy", BPY_PYTHON)
    path = exported["brushed"]["files"][0]
    script = tmp_path / "bpy_import.py"
    script.write_text(BPY_IMPORT)
    run = run_in_bpy(BPY_PYTHON, script, [path], tmp_path, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(next(x for x in run.stdout.splitlines()
                          if x.startswith("READBACK "))[len("READBACK "):])
    links = got["links"]
    assert links["Base Color"] == ["TEX_IMAGE:Color"]
    assert links["Roughness"] == ["SEPARATE_COLOR:Green"]
    assert links["Metallic"] == ["SEPARATE_COLOR:Blue"]
    assert "Anisotropic" in links and "Anisotropic Rotation" in links and "Tangent" in links
    assert links["Specular Tint"] == ["TEX_IMAGE:Color"]
    spaces = {name: im["colorspace"] for name, im in got["images"].items()}
    assert spaces == {"baseColor": "sRGB", "specularColor": "sRGB",
                      "metallicRoughness": "Non-Color", "anisotropy": "Non-Color"}
    doc, blob = read_gltf(path)
    pbr = doc["materials"][0]["pbrMetallicRoughness"]
    png = texture(doc, blob, pbr["baseColorTexture"])
    image = got["images"]["baseColor"]
    w, h = image["size"]
    assert (w, h) == (W, H)
    pixels = np.asarray(image["pixels"]).reshape(h, w, 4)  # Blender: row 0 at the bottom
    for corner in got["corners"]:
        x, _, z = corner["position"]  # glTF's +y is Blender's +z
        u, v = corner["uv"]
        sampled = pixels[min(int(v * h), h - 1), min(int(u * w), w - 1), :3]
        row, col = (0 if z > 0 else H - 1), (0 if x < 0 else W - 1)
        np.testing.assert_array_equal(sampled, png[row, col])


def test_a_dielectric_of_uniform_grey_f0_exports(tmp_path):
    """An all-dielectric maps folder whose F0 is one grey value exports (its one ior was read
    back as a single value, not per texel: a broadcast error), with that value's ior."""
    params = {"alpha": np.full((4, 4), 0.1), "f0": np.full((4, 4, 3), 0.04),
              "diffuse_albedo": np.full((4, 4, 3), 0.5)}
    from microfit import cli

    folder = make_maps(tmp_path / "m", Model(diffuse=True), params, 4, 4)
    out = tmp_path / "m.glb"
    assert cli.main(["export", str(folder), "--to", "gltf", "-o", str(out), "--quiet"]) == 0
    doc, _ = read_gltf(out)
    assert abs(doc["materials"][0]["extensions"]["KHR_materials_ior"]["ior"] - 1.5) < 0.01
