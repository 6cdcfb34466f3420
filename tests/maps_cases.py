"""Shared cases of the maps tests: the unresolved (tilted mirror) region, z-score coverage of
fitted maps against the truth of a synthetic capture, a capture of given frames, and a finished
maps folder written by the real writer (:func:`make_maps`; the export and view checks')."""

import math

import numpy as np

from microfit.io.exr import read_exr_rows
from microfit.maps.tiles import Tile
from microfit.maps.writer import write_maps

#: Tilt of the unresolved region's normal (towards +y): every light/view pair of the
#: synthetic dome then has its half vector >= 46 deg from the texel's normal, ...
TILT_DEG = 60.0
#: ... far outside the lobe of this roughness (only the lobe's tail is seen).
MIRROR_ALPHA = 0.01


def unresolved_region(size):
    """Mask ``(size, size)`` of the texels made unresolvable: the top half of the smooth
    quadrant (rows ``< size / 4``, columns ``>= size / 2``)."""
    rows, cols = np.indices((size, size))
    return (rows < size // 4) & (cols >= size // 2)


def tilted_truth(size, truth):
    """``(truth, normals)``: ``truth`` with the unresolved region a tilted mirror."""
    region = unresolved_region(size)
    truth = {k: np.array(v, float) for k, v in truth.items()}
    for key in ("alpha", "alpha_x", "alpha_y"):
        if key in truth:
            truth[key][region] = MIRROR_ALPHA
    normals = np.zeros((size, size, 3))
    normals[..., 2] = 1.0
    t = math.radians(TILT_DEG)
    normals[region] = [0.0, math.sin(t), math.cos(t)]
    return truth, normals


def colour(name):
    return name in ("f0", "diffuse_albedo")


def z_coverage(folder, truth, model, select):
    """``{(map, channel): fraction of |z| < 2}`` over the texels ``select`` (H, W) of the
    maps in ``folder``; ``z = (map - truth) / stderr`` (rotation: modulo pi, over the
    anisotropic texels only)."""
    h, w = select.shape
    out = {}
    for name in model.param_names:
        chans = list("RGB") if colour(name) else ["Y"]
        got = read_exr_rows(folder / f"{name}.exr", chans, 0, h - 1)
        err = read_exr_rows(folder / f"{name}.exr", [f"stderr.{c}" for c in chans], 0, h - 1)
        diff = got - np.asarray(truth[name]).reshape(h, w, -1)
        sel = select
        if name == "rotation":  # defined where the texel is anisotropic
            diff = np.mod(diff + np.pi / 2, np.pi) - np.pi / 2
            sel = select & (np.asarray(truth["alpha_x"]) != np.asarray(truth["alpha_y"]))
        z = diff / err
        for k, c in enumerate(chans):
            out[(name, c)] = float(np.mean(np.abs(z[..., k][sel]) < 2))
    return out


def masks(folder, size):
    """``(converged, identifiable)`` boolean maps."""
    m = read_exr_rows(folder / "masks.exr", ["converged", "identifiable"], 0, size - 1)
    return m[..., 0] > 0.5, m[..., 1] > 0.5


def assert_calibrated(coverage, low=0.9, high=0.99):
    """Every map within noise of the truth: ``low <= coverage <= high`` (a Gaussian gives
    0.954; above ``high`` the stderr maps would be too wide)."""
    bad = {k: round(v, 3) for k, v in coverage.items() if not low <= v <= high}
    assert not bad, f"|z| < 2 outside [{low}, {high}]: {bad}"


def frames_capture(folder, normals, tangents=None):
    """A ``microfit.capture/1`` manifest in the new ``folder`` whose normal (and tangent) map
    are ``normals`` (``tangents``), ``(H, W, 3)``, with one (unused) image: what the maps
    exports read of a capture."""
    import json

    from microfit.io.exr import write_exr

    h, w = normals.shape[:2]
    folder.mkdir()
    frames = {"normal": normals} if tangents is None else {"normal": normals,
                                                           "tangent": tangents}
    for name, arr in frames.items():
        write_exr(folder / f"{name}.exr", {c: arr[..., k].astype(np.float32)
                                           for k, c in enumerate("XYZ")})
    write_exr(folder / "img.exr", {c: np.full((h, w), 0.1, np.float32) for c in "RGB"})
    manifest = folder / "capture.json"
    manifest.write_text(json.dumps({
        "format": "microfit.capture/1", "width": w, "height": h, "channels": ["R", "G", "B"],
        "images": [{"file": "img.exr", "light": [0, 0, 1], "view": [0.3, 0, 1]}],
        **{f"{name}_map": f"{name}.exr" for name in frames}}))
    return manifest


class _Checkpoint:
    """The arrays of one finished tile, as :func:`write_maps` loads them."""

    def __init__(self, arrays):
        self.arrays = arrays

    def load(self, index, key):
        return self.arrays[key]


def make_maps(folder, model, params, height, width, source="synthetic (test)"):
    """A finished maps folder written by the real writer (``params``: name -> ``(H, W[, 3])``;
    ``source``: the capture it names)."""
    n = height * width
    arrays = {"objective": np.ones(n), "dof": np.full(n, 20), "converged": np.ones(n),
              "identifiable": np.ones(n), "max_vif": np.ones(n), "unfitted": np.zeros(n)}
    for name, value in params.items():
        v = np.asarray(value, np.float64)
        v = v.reshape(n) if v.ndim == 2 else v.reshape(n, 3)
        arrays[name] = v
        arrays[name + ".stderr"] = np.full_like(v, 0.01)
    folder.mkdir()
    write_maps(folder, model, height, width, ("R", "G", "B"), [Tile(0, 0, height - 1)],
               _Checkpoint(arrays), {"source": {"capture": source}})
    return folder


def metal_params():
    """Isotropic metal, alpha over the whole range (8 x 8)."""
    alpha = np.geomspace(0.002, 0.9, 64).reshape(8, 8)
    f0 = np.stack([np.linspace(0.6, 1.0, 64), np.linspace(0.5, 0.8, 64),
                   np.linspace(0.2, 0.4, 64)], axis=-1).reshape(8, 8, 3)
    return {"alpha": alpha, "f0": f0}
