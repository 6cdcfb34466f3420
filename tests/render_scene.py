"""The scene every render check shares (not a test module): a unit sphere seen by an
orthographic camera from ``+z`` (``y`` up, the frame filling ``[-1, 1]^2``), one directional
light (:data:`LIGHT`, irradiance :data:`IRRADIANCE`), nothing else; microfit's picture of a
model in it (:func:`microfit.export.preview.render_model` without environment, supersampled
like a box filter), the object mask and the log-RMS statistic the checks bound; the bundled
example materials as fits (their data-synth truth, the model that made each table)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import microfit
from microfit.export import preview

ROOT = Path(__file__).resolve().parents[1]
LIGHT = tuple(np.asarray(preview.DEFAULT_LIGHT) / np.linalg.norm(preview.DEFAULT_LIGHT))
IRRADIANCE = 3.0
SIZE = 64
#: Supersampling of microfit's render per axis (the targets use a box filter over the pixel).
SUPER = 8
#: The bundled example tables (examples/data/NAME.csv and its data-synth sidecar NAME.json).
BUNDLED = {"gold": "gold_goniometer", "brushed": "brushed_aluminium_goniometer",
           "plastic": "rough_plastic_random"}


def bundled_fit(label):
    """A :class:`microfit.FitResult` holding the truth of a bundled table (1 % standard
    errors), as ``microfit fit`` of that table recovers it within its noise."""
    doc = json.loads((ROOT / "examples" / "data" / f"{BUNDLED[label]}.truth.json").read_text())
    truth = doc["truth"]
    model = microfit.Model(**truth["model"])
    params = {k: np.asarray(v, float) for k, v in model.params(**truth["params"]).items()}
    labels, sd, stderr = [], [], {}
    for name in model.param_names:
        v = np.atleast_1d(params[name])
        names = [f"{name}[{i}]" for i in range(v.size)] if (
            v.size > 1 or name in ("f0", "diffuse_albedo")) else [name]
        labels += names
        s = list(np.maximum(np.abs(v), 0.05) * 0.01)
        sd += s
        stderr[name] = np.asarray(s) if params[name].ndim else s[0]
    full = {k: (float(v) if v.ndim == 0 else v) for k, v in params.items()}
    if model.anisotropic:
        full["roughness_x"], full["roughness_y"] = full["alpha_x"] ** 0.5, full["alpha_y"] ** 0.5
    else:
        full["alpha_x"] = full["alpha_y"] = full["alpha"]
        full["roughness"] = full["alpha"] ** 0.5
    return microfit.FitResult(model=model, params=full, stderr=stderr,
                              covariance=np.diag(np.square(sd)), covariance_names=tuple(labels),
                              diagnostics={"converged": True, "message": "truth", "steps": 0,
                                           "residual_rms": 0.0, "loss": "log", "solver": "lm"},
                              data={"path": "none.csv", "sha256": "0" * 64, "n_samples": 1,
                                    "channels": ["r", "g", "b"]})


class _Target:
    """A :class:`microfit.export.fidelity.TargetModel` where the preview wants a model (its
    ``eval`` applies the target's diffuse rule, e.g. glTF's ``fresnel_mix``)."""

    def __init__(self, target):
        self.target, self.anisotropic = target, target.model.anisotropic

    def eval(self, params, wi, wo):
        return self.target.eval(params, wi, wo)


def microfit_render(model, params, size=SIZE):
    """microfit's linear radiance ``(size, size, 3)`` of ``model`` (a :class:`microfit.Model`
    or a target's :class:`~microfit.export.fidelity.TargetModel`) in the scene."""
    if hasattr(model, "diffuse_rule"):
        model = _Target(model)
    img = preview.render_model(model, params, SUPER * size, light=LIGHT, irradiance=IRRADIANCE,
                               samples=0).image
    return img.reshape(size, SUPER, size, SUPER, 3).mean(axis=(1, 3))


def object_mask(size=SIZE, r2_max=0.8):
    """The sphere's inner disc (no silhouette pixel, whose coverage a renderer filters)."""
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)
    return x * x + y * y < r2_max


def log_rms(image, reference, mask=None, floor=1e-3):
    """RMS of ``log(image) - log(reference)`` over the mask's pixels and channels where the
    reference is lit (above ``floor`` times its maximum; both clipped there)."""
    mask = object_mask(image.shape[0]) if mask is None else mask
    a, b = image[mask], reference[mask]
    lo = floor * b.max(axis=0, keepdims=True)
    lit = b > lo
    d = np.log(np.maximum(a, lo)) - np.log(np.maximum(b, lo))
    return float(np.sqrt(np.mean(d[lit] ** 2)))


def figure(name, images):
    """:func:`side_by_side` into ``$MICROFIT_RENDER_FIGURES/name`` if that is set (the figures
    of benchmarks/results/render/); nothing otherwise."""
    import os

    folder = os.environ.get("MICROFIT_RENDER_FIGURES")
    if folder:
        side_by_side(Path(folder) / name, images)


def side_by_side(path, images, exposure=None):
    """Write the images next to each other as one sRGB PNG (same exposure for all)."""
    from PIL import Image

    scale = exposure or 1.0 / max(float(np.percentile(im, 99.5)) for im in images)
    tiles = [np.clip(im * scale, 0.0, 1.0) for im in images]
    srgb = [np.where(t <= 0.0031308, 12.92 * t, 1.055 * t ** (1 / 2.4) - 0.055) for t in tiles]
    gap = np.ones((images[0].shape[0], 2, 3))
    row = np.concatenate(sum(([s, gap] for s in srgb), [])[:-1], axis=1)
    Image.fromarray((row * 255 + 0.5).astype(np.uint8)).save(path)
    return path


# The maps quad (microfit.export.gltf_maps.quad: the xy plane facing +z, longer side 1,
# texel row 0 at the top) in the same scene.


def quad_texels(height, width, size=SIZE):
    """Per pixel of the frame, the row-major index of the quad's texel under its centre, or
    -1 outside the quad; ``(size, size)`` int."""
    a, b = 0.5 * width / max(height, width), 0.5 * height / max(height, width)
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)
    inside = (np.abs(x) < a) & (np.abs(y) < b)
    col = np.clip(((x + a) / (2 * a) * width).astype(int), 0, width - 1)
    row = np.clip(((b - y) / (2 * b) * height).astype(int), 0, height - 1)
    return np.where(inside, row * width + col, -1)


def maps_render(model, params, normals, tangents=None, size=SIZE, scale=None):
    """microfit's linear radiance ``(size, size, 3)`` of the maps quad: each texel shaded in
    its own frame (:func:`microfit.maps.capture.texel_frames` of the capture's normal and
    tangent maps, ``(H, W, 3)``) with its own parameters (``params``: name -> ``(H, W[, 3])``),
    the nearest texel per pixel (orthographic camera and directional light: every point of a
    texel sees the same directions, so the texel's radiance is the pixel's). ``scale``
    ``(H, W, 3)``: a factor on each texel's BRDF (e.g. :func:`threejs_compensation`)."""
    import jax

    from microfit.maps.capture import texel_frames

    height, width = normals.shape[:2]
    n, t, b = texel_frames(normals.reshape(-1, 3),
                           None if tangents is None else tangents.reshape(-1, 3))

    def local(w):
        return np.stack([t @ w, b @ w, n @ w], axis=-1)

    wi, wo = local(np.asarray(LIGHT)), local(np.array([0.0, 0.0, 1.0]))
    flat = {k: np.asarray(v, np.float64).reshape((height * width,) + np.shape(v)[2:])
            for k, v in params.items()}
    f = np.asarray(jax.vmap(lambda p, a, o: model.eval(p, a[None], o[None])[0])(flat, wi, wo),
                   np.float64)
    if scale is not None:
        f = f * np.asarray(scale, np.float64).reshape(height * width, -1)
    radiance = f * np.clip(wi[:, 2:3], 0.0, None) * IRRADIANCE
    index = quad_texels(height, width, size)
    return np.where(index[..., None] >= 0, radiance[np.maximum(index, 0)], 0.0)


def uniform_texels(*maps):
    """Per texel ``(H, W)`` bool: it and its 8 neighbours hold the same values in every map
    (``(H, W[, C])``), so a renderer's bilinear filtering does not change it; edge texels
    are not."""
    height, width = maps[0].shape[:2]
    ok = np.zeros((height, width), bool)
    ok[1:-1, 1:-1] = True
    for m in maps:
        m = np.asarray(m).reshape(height, width, -1)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                same = np.all(m[1:-1, 1:-1] == m[1 + di:height - 1 + di,
                                                 1 + dj:width - 1 + dj], axis=-1)
                ok[1:-1, 1:-1] &= same
    return ok


def threejs_compensation(f0, alpha, normals):
    """three.js's multiple-scattering compensation of direct light, ``(H, W, 3)``: its GGX
    lobe times ``1 + F0 (1 / E(mu_o) - 1)`` (Turquin 2019, "Practical multiple scattering
    compensation for microfacet models", eq. 16; three.js 0.187 ``lights_fragment_begin``:
    ``E`` its DFG table's ``x + y`` at ``(roughness, n . v)``, roughness at least 0.045), for
    the view ``+z`` and the (mapped) normals ``(H, W, 3)``; ``E`` here is microfit's
    directional albedo of the same lobe (:func:`microfit.energy.albedo`)."""
    from microfit import energy

    n = np.asarray(normals, np.float64)
    mu = n[..., 2] / np.linalg.norm(n, axis=-1)
    r = np.maximum(np.sqrt(np.asarray(alpha, np.float64)), 0.045)
    e = np.asarray(energy.albedo(mu, r * r), np.float64)
    return 1.0 + np.asarray(f0, np.float64) * (1.0 / e[..., None] - 1.0)

