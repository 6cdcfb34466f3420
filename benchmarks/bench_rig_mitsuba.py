"""Cross-check of the rig path against an independent renderer: Mitsuba 3.

Mitsuba 3 (``scalar_rgb``, ``direct`` integrator, 16 samples per pixel, box filter) renders
the synthetic rig of :func:`data_synth.rig.rig_scene`: its ``perspective`` sensor at the
camera's pose (OpenCV's ``x`` right, ``y`` down becomes Mitsuba's ``x`` left, ``y`` up: the
pose times ``diag(-1, -1, 1, 1)``; ``fov`` ``2 atan(w / 2 fx)`` along ``x``, principal point
at the centre), one ``point`` emitter per image, and a ``rectangle`` of the target's size
with a ``principled`` BSDF, ``metallic`` = 1, nearest-filtered bitmaps of base colour = F0
and roughness ``r = sqrt(alpha)`` (Mitsuba's principled GGX has ``alpha = r^2``; its bitmap
row 0 lies at ``v = 0``, the target's ``-y`` side, so the maps are stored upside down).
2 % log-normal noise per pixel (:mod:`data_synth.noise`). The images are written as a
``microfit.capture/2`` (:func:`data_synth.rig.write_rig_files`, two exposures per light,
saturation) and fitted by :func:`microfit.maps.fit_maps` with isotropic GGX, Schlick F0 and
separable Smith masking (Mitsuba's). Side by side, per region: the same material rendered
by microfit's own renderer as ``/2`` (separable masking) and as ``/1`` (the 32-pair dome
of ``data-synth capture``, correlated masking, fitted with it), and the Mitsuba
capture read with a wrong convention (images upside down: a camera y axis taken as up).
Also reported: the ratio Mitsuba / microfit of the noiseless images (where both are lit).

Needs Mitsuba 3 (``mitsuba`` of the ``dev`` extras). Usage::

    python -m benchmarks.bench_rig_mitsuba --size 64 --out benchmarks/results/rig_mitsuba.md
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .bench_rig import figures
from .common import markdown_table, write_result

#: Mitsuba's camera frame (x left, y up, z forward) from OpenCV's (x right, y down).
OPENCV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])


def render_mitsuba(truth, target, camera, lights, spp=16):
    """Radiance images ``(L, h, w, 3)`` of the rig rendered by Mitsuba 3."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    fov = float(np.degrees(2 * np.arctan(camera.width / 2 / camera.fx)))
    rough = np.ascontiguousarray(np.sqrt(truth["alpha"])[::-1, :, None], np.float32)
    base = np.ascontiguousarray(truth["f0"][::-1], np.float32)
    plane = {"type": "rectangle",
             "to_world": mi.ScalarTransform4f(target.to_world @ np.diag(
                 [target.size[0] / 2, target.size[1] / 2, 1.0, 1.0])),
             "bsdf": {"type": "principled", "metallic": 1.0,
                      "base_color": {"type": "bitmap", "bitmap": mi.Bitmap(base),
                                     "filter_type": "nearest", "raw": True},
                      "roughness": {"type": "bitmap", "bitmap": mi.Bitmap(rough),
                                    "filter_type": "nearest", "raw": True}}}
    sensor = {"type": "perspective", "fov": fov, "fov_axis": "x",
              "to_world": mi.ScalarTransform4f(camera.to_world @ OPENCV_TO_MITSUBA),
              "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                       "rfilter": {"type": "box"}, "pixel_format": "rgb"},
              "sampler": {"type": "independent", "sample_count": spp}}
    out = []
    for light in lights:
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
                              "sensor": sensor, "plane": plane,
                              "light": {"type": "point",
                                        "position": [float(x) for x in light.position],
                                        "intensity": {"type": "rgb", "value": [
                                            float(x) for x in light.intensity]}}})
        out.append(np.array(mi.render(scene), dtype=np.float64))
    return np.stack(out)


def _noisy(radiance, seed):
    from data_synth.noise import apply_noise, parse_noise

    flat = radiance.reshape(-1, 3)
    up = np.broadcast_to([0.0, 0.0, 1.0], flat.shape)
    stages = parse_noise("lognormal:sigma=0.02")
    noisy = apply_noise(stages, flat, up, up, np.random.SeedSequence(seed)).values
    return np.asarray(noisy).reshape(radiance.shape)


def _upside_down(src, dst):
    """A copy of the capture with every image upside down (a camera y axis taken as up)."""
    from microfit.io.exr import read_exr_rows, write_exr

    shutil.copytree(src.parent, dst)
    doc = json.loads(src.read_text())
    for im in doc["images"]:
        pix = read_exr_rows(dst / im["file"], "RGB", 0, doc["camera"]["height"] - 1)[::-1]
        write_exr(dst / im["file"], {c: pix[:, :, i] for i, c in enumerate("RGB")},
                  force=True)
    return dst / src.name


def run(size):
    import microfit
    from data_synth.capture import write_capture
    from data_synth.rig import render_rig_images, rig_scene, rig_truth, write_rig_files
    from microfit.maps import fit_maps

    truth = rig_truth(size)
    target, camera, lights = rig_scene(size)
    masking = "smith-separable"
    ours_model = microfit.Model(anisotropic=True, diffuse=False, masking=masking)
    fit_model = microfit.Model(anisotropic=False, diffuse=False, masking=masking)
    dome_model = microfit.Model(anisotropic=False, diffuse=False)
    mitsuba = render_mitsuba(truth, target, camera, lights)
    ours = render_rig_images(ours_model, truth, target, camera, lights)
    lit = (ours > 1e-3) & (mitsuba > 1e-3)
    ratio = mitsuba[lit] / ours[lit]
    meta = {"truth": {"file": "truth.npz", "model": {"ndf": "ggx", "masking": masking}},
            "noise": "lognormal:sigma=0.02"}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = (target, camera, lights)
        caps = {"/2 Mitsuba": write_rig_files(tmp / "mi", scene, _noisy(mitsuba, 1), truth,
                                              meta),
                "/2 microfit": write_rig_files(tmp / "ours", scene, _noisy(ours, 1), truth,
                                               meta)}
        caps["/1 microfit"] = write_capture(tmp / "v1", size, anisotropic=False,
                                            diffuse=False, truth=truth)
        caps["/2 Mitsuba, camera y up (wrong)"] = _upside_down(caps["/2 Mitsuba"],
                                                               tmp / "wrong")
        for label, path in caps.items():
            out = tmp / f"maps-{len(rows)}"
            # data-synth's /1 renderer has correlated Smith masking: fitted with its own.
            fit_maps(path, out, dome_model if label.startswith("/1") else fit_model)
            rows += [[label, f"region {q}", *r] for q, r in enumerate(figures(out, truth, size))]
    sections = [f"## Mitsuba 3 against microfit's renderer, noiseless ({size} x {size} texels, "
                f"{len(lights)} lights)\n",
                f"Pixels lit in both: {int(lit.sum())}; ratio Mitsuba / microfit: median "
                f"{np.median(ratio):.4f}, p10 {np.quantile(ratio, 0.1):.4f}, p90 "
                f"{np.quantile(ratio, 0.9):.4f}, p1 {np.quantile(ratio, 0.01):.4f}, p99 "
                f"{np.quantile(ratio, 0.99):.4f}.\n",
                "## Recovery per region (isotropic GGX, separable Smith, float32)\n",
                markdown_table(["capture", "region", "true alpha", "alpha median err",
                                "F0 p90 err", "alpha within 2 SE", "F0 within 2 SE",
                                "converged"], rows),
                "\nRegions: 0 top left, 1 top right, 2 bottom left, 3 bottom right. Targets "
                "(issue 27): alpha median error <= 3 %, F0 p90 <= 0.03, within 2 SE 80-99 %, "
                "converged >= 95 %.\n"]
    return sections


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--out", default=None, help="write the report here (markdown)")
    args = p.parse_args(argv)
    sections = run(args.size)
    print("\n".join(sections))
    if args.out:
        write_result("rig_mitsuba", "Rig captures: Mitsuba 3 cross-check",
                     f"python -m benchmarks.bench_rig_mitsuba --size {args.size} "
                     f"--out {args.out}", sections, force=True, path=args.out)


if __name__ == "__main__":
    main()
