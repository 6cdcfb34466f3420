"""Synthetic rig captures (``microfit.capture/2``): a pinhole camera, point lights, exposures.

``data-synth capture --rig --size N -o DIR`` writes an ``N x N``-texel target of
``TARGET_SIZE_M`` metres a side at the world origin (target frame = world frame: ``x``
towards increasing column, ``y`` towards row 0, ``z`` the normal), seen by one pinhole camera
:data:`CAMERA_ELEVATION_DEG` off the normal from the side of the last row (image rows run
along the target's rows: row 0 at the top), lit by point lights at :data:`LIGHT_DISTANCE_M`
from the centre around the camera's mirror direction, each photographed at the exposures
:data:`EXPOSURES` and clipped at :data:`SATURATION` (the longer exposure saturates the
brightest highlights, so the reader's merge is exercised).

The renderer is microfit's own model (``Model.eval``) evaluated per camera pixel: the
pixel's ray is intersected with the target plane, the texel holding the hit gives the
parameters (the truth maps, :func:`data_synth.capture.truth_maps`; the smoothest region is
raised to ``alpha`` :data:`MIN_ALPHA`, which this light set resolves), and the pixel is
``exposure x f(wi, wo) cos(theta_i) I / d^2`` at the hit point (0 off the target). Files as
``data-synth capture``: ``images/img_###.exr``, ``capture.json``, ``truth.npz``.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np

from microfit.maps.capture import RIG_FORMAT
from microfit.maps.rig import Camera, PointLight, Target

__all__ = ["rig_scene", "rig_truth", "render_rig_images", "write_rig_capture",
           "write_rig_files"]

TARGET_SIZE_M = 0.1
CAMERA_ELEVATION_DEG = 35.0
CAMERA_DISTANCE_M = 0.35
LIGHT_DISTANCE_M = 0.4
#: Camera pixels per texel side (about), so that bilinear sampling stays inside one texel.
PIXELS_PER_TEXEL = 5
EXPOSURES = (1.0, 8.0)
SATURATION = 16.0
MIN_ALPHA = 0.1
#: Largest target side written (the camera image is about 7 x this many pixels a side).
MAX_RIG_SIZE = 512
#: Lights off the camera's mirror direction: (angle, azimuth) in degrees.
_OFFSETS = ((0.0, 0.0), (5.0, 0.0), (10.0, 90.0), (15.0, 180.0), (20.0, 270.0),
            (25.0, 45.0), (30.0, 135.0), (35.0, 225.0), (12.0, 315.0), (8.0, 200.0),
            (40.0, 0.0), (18.0, 60.0))


def _look_at(position, target, up):
    """Camera -> world 4 x 4 (OpenCV: x right, y down, z forward) at ``position``."""
    f = target - position
    f = f / np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(f, x), f], axis=1)
    m[:3, 3] = position
    return m


def rig_scene(size, intensity=0.16):
    """``(target, camera, lights)`` of the synthetic rig for ``size x size`` texels."""
    target = Target(int(size), int(size), (TARGET_SIZE_M, TARGET_SIZE_M), np.eye(4))
    th = math.radians(CAMERA_ELEVATION_DEG)
    pos = CAMERA_DISTANCE_M * np.array([0.0, -math.sin(th), math.cos(th)])
    to_world = _look_at(pos, np.zeros(3), np.array([0.0, 1.0, 0.0]))
    px = int(math.ceil(PIXELS_PER_TEXEL * size * 1.4))
    focal = PIXELS_PER_TEXEL * size * CAMERA_DISTANCE_M / TARGET_SIZE_M
    camera = Camera(px, px, focal, focal, (px - 1) / 2, (px - 1) / 2, to_world)
    mirror = np.array([0.0, math.sin(th), math.cos(th)])
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(mirror, e1)
    lights = []
    for off, az in _OFFSETS:
        o, a = math.radians(off), math.radians(az)
        d = math.cos(o) * mirror + math.sin(o) * (math.cos(a) * e1 + math.sin(a) * e2)
        if d[2] < 0.2:
            continue
        lights.append(PointLight(LIGHT_DISTANCE_M * d, np.full(3, float(intensity))))
    return target, camera, tuple(lights)


def rig_truth(size, ndf_anisotropic=False, diffuse=False):
    """The truth maps of :func:`data_synth.capture.truth_maps` with alpha >= MIN_ALPHA."""
    from .capture import truth_maps

    truth = truth_maps(size, ndf_anisotropic, diffuse)
    for key in ("alpha", "alpha_x", "alpha_y"):
        if key in truth:
            truth[key] = np.maximum(truth[key], MIN_ALPHA)
    return truth


def _pixel_hits(target, camera):
    """Per camera pixel (row-major): the hit point in the target frame ``(P, 3)``, its texel
    index ``(P,)`` (-1 off the target) -- the inverse of :func:`microfit.maps.rig.project`
    (no distortion)."""
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    ray = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy,
                    np.ones(u.shape)], -1).reshape(-1, 3)
    to_target = np.linalg.inv(target.to_world) @ camera.to_world
    origin = to_target[:3, 3]
    ray = ray @ to_target[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -origin[2] / ray[:, 2]
    hit = origin + s[:, None] * ray
    col = np.floor((hit[:, 0] / target.size[0] + 0.5) * target.width)
    row = np.floor((0.5 - hit[:, 1] / target.size[1]) * target.height)
    on = (s > 0) & (col >= 0) & (col < target.width) & (row >= 0) & (row < target.height)
    index = np.where(on, row * target.width + col, -1).astype(int)
    return hit, index


def render_rig_images(model, truth, target, camera, lights, *, noise="", seed=0):
    """Radiance images ``(L, h, w, 3)`` (exposure 1, unclipped), one per light.

    Parameters
    ----------
    model : microfit.Model
    truth : dict
        Parameter maps ``(H, W[, 3])`` (``model.param_names``).
    target, camera, lights
        As :func:`rig_scene` gives them (target frame = the frame of the directions).
    noise : str
        A :mod:`data_synth.noise` chain applied to the BRDF per pixel.
    """
    import jax

    from .noise import apply_noise, parse_noise

    hit, index = _pixel_hits(target, camera)
    on = index >= 0
    p = hit[on]
    flat = {k: np.asarray(truth[k]).reshape(target.width * target.height,
                                            *np.shape(truth[k])[2:])[index[on]]
            for k in model.param_names}
    to_target = np.linalg.inv(target.to_world)
    cam = (to_target @ np.append(camera.to_world[:3, 3], 1.0))[:3]
    wo = cam - p
    wo /= np.linalg.norm(wo, axis=-1, keepdims=True)
    stages = parse_noise(noise) if noise else ()
    seeds = np.random.SeedSequence(seed).spawn(len(lights))
    out = np.zeros((len(lights), camera.height * camera.width, 3))
    for k, light in enumerate(lights):
        lpos = (to_target @ np.append(light.position, 1.0))[:3]
        d = lpos - p
        d2 = np.sum(d * d, -1)
        wi = d / np.sqrt(d2)[:, None]
        above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
        safe = np.where(above[:, None], wi, [0.0, 0.0, 1.0])
        with jax.enable_x64(True):
            f = np.asarray(jax.vmap(model.eval)(flat, safe, wo))
        if stages:
            f = apply_noise(stages, f, wi, wo, seeds[k]).values
        rad = f * wi[:, 2:3] * light.intensity[None] / d2[:, None]
        out[k, on] = np.where(above[:, None], rad, 0.0)
    return out.reshape(len(lights), camera.height, camera.width, 3)


def _matrix(m):
    return [[float(x) for x in row] for row in m]


def write_rig_capture(out_dir, size, *, ndf="ggx", anisotropic=False, diffuse=False,
                      noise="lognormal:sigma=0.02", seed=0, truth=None, force=False):
    """Write a synthetic ``microfit.capture/2`` into ``out_dir``; returns the manifest path.

    ``truth`` replaces :func:`rig_truth` (the same keys). Each light is written at every
    exposure of :data:`EXPOSURES`, clipped at :data:`SATURATION`.
    """
    import microfit

    manifest_path = Path(out_dir) / "capture.json"
    if manifest_path.exists() and not force:
        raise FileExistsError(f"{manifest_path}: already exists (use --force to overwrite)")
    if ndf not in ("ggx", "beckmann"):
        raise ValueError(f"--ndf must be 'ggx' or 'beckmann', got {ndf!r}")
    if not 2 <= int(size) <= MAX_RIG_SIZE:
        raise ValueError(f"--size with --rig must be in [2, {MAX_RIG_SIZE}], got {size}")
    model = microfit.Model(ndf=ndf, anisotropic=True, diffuse=bool(diffuse))
    truth = rig_truth(size, anisotropic, diffuse) if truth is None else {
        k: np.asarray(v, float) for k, v in truth.items()}
    target, camera, lights = rig_scene(size)
    radiance = render_rig_images(model, truth, target, camera, lights, noise=noise, seed=seed)
    truth_doc = {"file": "truth.npz", "model": {"ndf": ndf, "anisotropic": True,
                                                "masking": "smith-correlated",
                                                "fresnel": "schlick", "diffuse": bool(diffuse)}}
    return write_rig_files(out_dir, (target, camera, lights), radiance, truth,
                           {"truth": truth_doc, "noise": noise, "seed": seed}, force=force)


def write_rig_files(out_dir, scene, radiance, truth, meta, *, force=False):
    """Write a ``/2`` capture of ``radiance (L, h, w, C)`` (one image per light at exposure 1,
    any renderer's) at the exposures :data:`EXPOSURES`, clipped at :data:`SATURATION`, with
    ``truth.npz``; ``scene`` is ``(target, camera, lights)``, ``meta`` extra manifest keys.
    Returns the manifest path."""
    from microfit.io.atomic import atomic_write
    from microfit.io.exr import write_exr

    out = Path(out_dir)
    manifest_path = out / "capture.json"
    target, camera, lights = scene
    (out / "images").mkdir(parents=True, exist_ok=True)
    images = []
    for k, rad in enumerate(radiance):
        for exposure in EXPOSURES:
            name = f"images/img_{len(images):03d}.exr"
            pix = np.minimum(rad * exposure, SATURATION)
            write_exr(out / name, {c: pix[:, :, i] for i, c in enumerate("RGB")}, force=True)
            images.append({"file": name, "light": k, "exposure": exposure})
    buf = io.BytesIO()
    np.savez(buf, **truth)
    atomic_write(out / "truth.npz", buf.getvalue(), force=True)
    manifest = {
        "format": RIG_FORMAT,
        "target": {"resolution": [target.width, target.height], "size": list(target.size),
                   "to_world": _matrix(target.to_world)},
        "camera": {"model": "pinhole", "width": camera.width, "height": camera.height,
                   "fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
                   "to_world": _matrix(camera.to_world)},
        "lights": [{"type": "point", "position": [float(x) for x in lt.position],
                    "intensity": [float(x) for x in lt.intensity]} for lt in lights],
        "images": images,
        "channels": ["R", "G", "B"],
        "saturation": SATURATION,
        "pixel": "exposure x f(wi, wo) cos(theta_i) I / d^2, linear Rec.709",
        **meta,
    }
    atomic_write(manifest_path, json.dumps(manifest, indent=2) + "\n", force=force)
    return manifest_path
