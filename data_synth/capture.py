"""Synthetic spatially varying captures: an image stack, its manifest and ground-truth maps.

``data-synth capture --size N -o DIR`` writes an ``N x N`` capture of a flat sample under a
directional light seen by an orthographic camera (every texel sees the same light and view
directions in the sample's base frame):

* ``DIR/images/img_###.exr``: linear RGB radiance ``f(wi, wo) cos(theta_i) E`` (float32, one
  file per light/view pair, irradiance ``E`` = 1);
* ``DIR/capture.json``: the manifest (:data:`FORMAT`), per image the file, the light and view
  directions (unit vectors pointing away from the surface) and the irradiance;
* ``DIR/truth.npz``: the ground-truth maps (``alpha_x``, ``alpha_y``, ``rotation``, ``f0``,
  ``diffuse_albedo``, one value per texel) of the anisotropic GGX + Schlick + Lambert model
  (``microfit.Model(anisotropic=True, diffuse=True)``, whose ``eval`` gives the values;
  ``--ndf beckmann`` renders with the Beckmann NDF instead).

The material has four quadrants: rough (alpha 0.25), smooth (0.06), brushed (alpha 0.3 x 0.08,
rotated 30 deg), medium (0.12); F0 follows gradients across the sample (red with the column,
green with the row, blue against the column) and each quadrant has its own diffuse albedo.
``--isotropic`` makes the brushed quadrant isotropic (alpha 0.15, no rotation), so that an
isotropic model is the true one everywhere (the truth then holds ``alpha`` as well);
``--no-diffuse`` leaves the diffuse lobe out (a bare metal, no ``diffuse_albedo`` map).
The light/view set is a small dome: four views (0, 30, 45 and 55 deg elevation off the
normal) with eight lights each, at the mirror direction and at 4-40 deg from it in several
azimuths, so every lobe is sampled; measurement noise comes from :mod:`data_synth.noise`
(default 2 % log-normal) applied to the BRDF before the cosine and irradiance.

Base frame of the directions: ``z`` the sample normal, ``x`` along increasing columns,
``y`` towards row 0 (image up).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["FORMAT", "SyntheticCapture", "capture_directions", "truth_maps", "local_frames",
           "render_capture", "write_capture", "main"]

#: Manifest format name (read by :func:`microfit.maps.read_capture`).
FORMAT = "microfit.capture/1"
#: Largest capture side the command writes (4096 x 4096 float64 RGB is 400 MB per image).
MAX_CAPTURE_SIZE = 4096

_VIEWS = ((0.0, 0.0), (30.0, 0.0), (45.0, 120.0), (55.0, 240.0))  # (theta, phi) degrees
_OFFSETS = ((0.0, 0.0), (4.0, 90.0), (8.0, 0.0), (12.0, 225.0), (18.0, 135.0),
            (25.0, 300.0), (32.0, 45.0), (40.0, 180.0))  # off the mirror: (angle, azimuth)


def _unit(theta_deg, phi_deg):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def capture_directions(min_elevation_deg=10.0):
    """``(lights, views)``: unit vectors ``(M, 3)`` of the synthetic dome (32 pairs).

    Each light sits at an angular offset from the view's mirror direction; a light that
    would fall below ``min_elevation_deg`` above the horizon is pulled up to it.
    """
    lights, views = [], []
    zmin = math.sin(math.radians(min_elevation_deg))
    for theta, phi in _VIEWS:
        v = _unit(theta, phi)
        mirror = np.array([-v[0], -v[1], v[2]])
        # An orthonormal basis around the mirror direction.
        helper = np.array([0.0, 1.0, 0.0]) if abs(mirror[0]) > 0.9 else np.array([1.0, 0, 0])
        e1 = np.cross(mirror, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(mirror, e1)
        for off, az in _OFFSETS:
            o, a = math.radians(off), math.radians(az)
            light = math.cos(o) * mirror + math.sin(o) * (math.cos(a) * e1 + math.sin(a) * e2)
            if light[2] < zmin:
                horiz = light[:2] / np.linalg.norm(light[:2])
                light = np.array([*(horiz * math.sqrt(1 - zmin**2)), zmin])
            lights.append(light / np.linalg.norm(light))
            views.append(v)
    return np.array(lights), np.array(views)


def truth_maps(size, anisotropic=True, diffuse=True):
    """Ground-truth parameter maps of an ``size x size`` sample (arrays ``(size, size[, 3])``).

    ``anisotropic=False``: the brushed quadrant is isotropic (alpha 0.15, rotation 0) and the
    maps hold ``alpha`` (equal to ``alpha_x`` and ``alpha_y``) as well. ``diffuse=False``: no
    diffuse lobe (a bare metal; no ``diffuse_albedo`` map).
    """
    n = int(size)
    u = np.broadcast_to(np.linspace(0.0, 1.0, n)[None, :], (n, n))
    v = np.broadcast_to(np.linspace(0.0, 1.0, n)[:, None], (n, n))
    top, left = v < 0.5, u < 0.5
    quad = np.where(top, np.where(left, 0, 1), np.where(left, 2, 3))
    if anisotropic:
        ax = np.array([0.25, 0.06, 0.30, 0.12])[quad]
        ay = np.array([0.25, 0.06, 0.08, 0.12])[quad]
        rot = np.array([0.0, 0.0, math.radians(30.0), 0.0])[quad]
    else:
        ax = ay = np.array([0.25, 0.06, 0.15, 0.12])[quad]
        rot = np.zeros((n, n))
    f0 = np.stack([0.2 + 0.7 * u, 0.2 + 0.6 * v, 0.9 - 0.6 * u], axis=-1)
    out = {"alpha_x": ax, "alpha_y": ay, "rotation": rot, "f0": f0}
    if diffuse:
        out["diffuse_albedo"] = np.array([[0.30, 0.20, 0.10], [0.04, 0.04, 0.04],
                                          [0.05, 0.06, 0.08], [0.10, 0.30, 0.20]])[quad]
    if not anisotropic:
        out["alpha"] = ax
    return out


def local_frames(normals):
    """Per-texel rotations ``(T, 3, 3)`` from the base frame to the local one (rows: tangent,
    bitangent, normal), by the convention of :mod:`microfit.maps.capture`: the tangent is
    the base ``x`` axis projected onto the tangent plane, the bitangent ``n x t``."""
    n = np.asarray(normals, float).reshape(-1, 3)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    t = np.array([1.0, 0.0, 0.0]) - n[:, :1] * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    return np.stack([t, np.cross(n, t), n], axis=1)


def _render(model, truth, wi, wo):
    """BRDF values ``(T, 3)`` of every texel for one light/view pair: ``wi``, ``wo`` of shape
    ``(3,)`` (shared) or ``(T, 3)`` (local directions per texel)."""
    import jax

    h, w = truth["alpha_x"].shape
    flat = {k: np.asarray(truth[k]).reshape(h * w, *np.shape(truth[k])[2:])
            for k in model.param_names}
    axis = None if np.ndim(wi) == 1 else 0
    with jax.enable_x64(True):
        f = jax.vmap(model.eval, in_axes=(0, axis, axis))(flat, wi, wo)
    return np.asarray(f)


def _truth_model(ndf, diffuse):
    import microfit

    if ndf not in ("ggx", "beckmann"):
        raise ValueError(f"--ndf must be 'ggx' or 'beckmann', got {ndf!r}")
    return microfit.Model(ndf=ndf, anisotropic=True, diffuse=bool(diffuse))


def _images(size, ndf, anisotropic, diffuse, noise, seed, truth=None, normals=None):
    """``(truth, stages, generator of (light, view, radiance (H, W, 3)))``: one image at a
    time, so a large capture is never held whole. With ``normals`` (H, W, 3) each texel
    sees the directions in its own frame; a pair below its horizon reflects nothing (0)."""
    from .noise import apply_noise, parse_noise

    size = int(size)
    if size < 2:
        raise ValueError(f"--size must be >= 2, got {size}")
    stages = parse_noise(noise) if noise else ()
    model = _truth_model(ndf, diffuse)
    truth = truth_maps(size, anisotropic, diffuse) if truth is None else truth
    lights, views = capture_directions()
    seeds = np.random.SeedSequence(seed).spawn(len(lights))
    n = size * size
    frames = None if normals is None else local_frames(normals)

    def gen():
        for k, (light, view) in enumerate(zip(lights, views)):
            if frames is None:
                wi, wo = np.broadcast_to(light, (n, 3)), np.broadcast_to(view, (n, 3))
                f = _render(model, truth, light, view)
            else:
                wi, wo = frames @ light, frames @ view
                above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
                # Below the horizon: any direction above it for the model, then 0.
                safe = np.where(above[:, None], wi, [0.0, 0.0, 1.0])
                f = _render(model, truth, safe, np.where(above[:, None], wo, [0.0, 0.0, 1.0]))
            if stages:
                f = apply_noise(stages, f, wi, wo, seeds[k]).values
            radiance = f * wi[:, 2:3]
            if frames is not None:
                radiance = np.where(above[:, None], radiance, 0.0)
            yield light, view, radiance.reshape(size, size, 3)

    return truth, stages, gen()


class SyntheticCapture(NamedTuple):
    """A synthetic capture in memory: ``pixels (M, H, W, 3)`` (radiance, float32),
    ``lights``/``views (M, 3)`` and the ``truth`` maps (:func:`truth_maps`)."""

    pixels: np.ndarray
    lights: np.ndarray
    views: np.ndarray
    truth: dict


def render_capture(size, *, ndf="ggx", anisotropic=True, diffuse=True,
                   noise="lognormal:sigma=0.02", seed=0, truth=None, normals=None):
    """The capture :func:`write_capture` writes, held in memory (the same pixel values).

    For :meth:`microfit.maps.Capture.from_arrays` (tests and benchmarks without files).
    ``truth`` replaces the maps of :func:`truth_maps` (the same keys and shapes: e.g. a
    region made smoother than the light/view set can resolve); ``normals`` (H, W, 3) tilts
    each texel's frame (:func:`local_frames`; the pixels a normal map would describe).
    """
    if truth is not None:
        truth = {k: np.asarray(v, float) for k, v in truth.items()}
    truth, _, images = _images(size, ndf, anisotropic, diffuse, noise, seed, truth, normals)
    lights, views, pixels = zip(*images)
    return SyntheticCapture(np.stack(pixels).astype(np.float32), np.array(lights),
                            np.array(views), truth)


def write_capture(out_dir, size, *, ndf="ggx", anisotropic=True, diffuse=True,
                  noise="lognormal:sigma=0.02", seed=0, truth=None, normals=None,
                  force=False):
    """Write a synthetic capture into ``out_dir`` (created); returns the manifest path.

    ``ndf`` ("ggx" or "beckmann") is the NDF of the true model; ``anisotropic=False`` makes
    every region isotropic, ``diffuse=False`` removes the diffuse lobe (:func:`truth_maps`);
    ``truth`` and ``normals`` as in :func:`render_capture` (the normals are written as
    ``normal.exr``, named by the manifest's ``normal_map``). Images are rendered and written
    one at a time (memory: a few copies of one image).
    """
    import io

    from microfit.io.atomic import atomic_write
    from microfit.io.exr import write_exr

    out = Path(out_dir)
    manifest_path = out / "capture.json"
    if manifest_path.exists() and not force:
        raise FileExistsError(f"{manifest_path}: already exists (use --force to overwrite)")
    if truth is not None:
        truth = {k: np.asarray(v, float) for k, v in truth.items()}
    truth, stages, rendered = _images(size, ndf, anisotropic, diffuse, noise, seed, truth,
                                      normals)
    (out / "images").mkdir(parents=True, exist_ok=True)
    images = []
    for k, (light, view, radiance) in enumerate(rendered):
        name = f"images/img_{k:03d}.exr"
        write_exr(out / name, {c: radiance[:, :, i] for i, c in enumerate("RGB")}, force=True)
        images.append({"file": name, "light": [float(x) for x in light],
                       "view": [float(x) for x in view], "irradiance": 1.0})
    buf = io.BytesIO()
    np.savez(buf, **truth)
    atomic_write(out / "truth.npz", buf.getvalue(), force=True)
    manifest = {
        "format": FORMAT,
        "width": int(size),
        "height": int(size),
        "channels": ["R", "G", "B"],
        "pixel": "radiance f(wi, wo) cos(theta_i) irradiance, linear Rec.709",
        "frame": "z = sample normal, x = increasing column, y = towards row 0",
        "images": images,
        "truth": {"file": "truth.npz", "model": {"ndf": ndf, "anisotropic": bool(anisotropic),
                                                 "masking": "smith-correlated",
                                                 "fresnel": "schlick",
                                                 "diffuse": bool(diffuse)}},
        "noise": [s.describe() for s in stages],
        "seed": seed,
    }
    if normals is not None:
        normals = np.asarray(normals, float)
        write_exr(out / "normal.exr", {c: normals[:, :, i] for i, c in enumerate("XYZ")},
                  force=True)
        manifest["normal_map"] = "normal.exr"
    atomic_write(manifest_path, json.dumps(manifest, indent=2) + "\n", force=force)
    return manifest_path


def build_parser():
    p = argparse.ArgumentParser(
        prog="data-synth capture",
        description="Write a synthetic N x N spatially varying capture (EXR images, a JSON "
        "manifest, ground-truth maps) into a folder.")
    from .cli import bounded_int

    p.add_argument("--size", "-n", type=bounded_int(1, MAX_CAPTURE_SIZE), required=True,
                   help=f"texels per side, 1 to {MAX_CAPTURE_SIZE}")
    p.add_argument("--output", "-o", required=True, help="output folder")
    p.add_argument("--noise", default="lognormal:sigma=0.02",
                   help="noise chain on the BRDF (data-synth --help lists them; '' for none)")
    p.add_argument("--ndf", choices=("ggx", "beckmann"), default="ggx",
                   help="NDF of the true model (default ggx)")
    p.add_argument("--isotropic", action="store_true",
                   help="no anisotropic region (the brushed quadrant is isotropic)")
    p.add_argument("--no-diffuse", action="store_true",
                   help="no diffuse lobe (a bare metal)")
    p.add_argument("--seed", "-s", type=int, default=0)
    p.add_argument("--rig", action="store_true",
                   help="a rig capture (microfit.capture/2): a pinhole camera (OpenCV frame: "
                   "x right, y down, z forward) and point lights at finite distance, two "
                   "exposures each; target frame x = increasing column, y = towards row 0, "
                   "z = normal, metres (data_synth.rig)")
    p.add_argument("--force", "-f", action="store_true", help="overwrite an existing capture")
    return p


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``data-synth capture``: no input;
    the folder ``-o`` (created, or an existing folder written into) and its ``capture.json``
    (existing only with ``--force``)."""
    from microfit.io import guard

    folder = guard.check_output_directory("-o", args.output, force=args.force, resumable=True)
    manifest = Path(args.output) / "capture.json"
    outputs = [folder]
    if folder.target.is_dir():
        outputs.append(guard.check_output("-o", manifest, force=args.force))
    return guard.check_plan([], outputs)


def main(argv=None):
    """``data-synth capture``: returns the exit status (2 on bad input, one line)."""
    from microfit.errors import printable

    parser = build_parser()
    parser.error = lambda msg: parser.exit(2, f"data-synth capture: error: {printable(msg)}\n")
    args = parser.parse_args(argv)
    try:
        file_plan(args)
        if args.rig:
            from .rig import write_rig_capture as write
        else:
            write = write_capture
        path = write(args.output, args.size, ndf=args.ndf, anisotropic=not args.isotropic,
                     diffuse=not args.no_diffuse, noise=args.noise, seed=args.seed,
                     force=args.force)
    except (ValueError, FileExistsError, OSError) as exc:
        sys.stderr.write(f"data-synth capture: error: {printable(' '.join(str(exc).split()))}\n")
        return 2
    n_images = len(json.loads(Path(path).read_text())["images"])
    sys.stdout.write(f"data-synth capture: wrote {printable(path)} "
                     f"({args.size} x {args.size} texels, {n_images} images)\n")
    return 0
