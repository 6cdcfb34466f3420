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
