"""A rig capture (``microfit.capture/2``) against a ``/1`` capture of the same material and size.

Both are written by ``data-synth`` (the ``/2`` one by :mod:`data_synth.rig`: one pinhole
camera, 12 point lights at two exposures; the ``/1`` one by :mod:`data_synth.capture`: 32
directional light/view pairs), from the same truth (:func:`data_synth.rig.rig_truth`,
isotropic GGX, no diffuse, 2 % log-normal noise), and fitted by :func:`microfit.maps.fit_maps`
(isotropic GGX, float32). Reported per quadrant region: alpha median relative error, F0 p90
absolute error, the fraction of alpha and F0 within 2 standard errors of the truth, the
fraction converged; and the warm wall and process CPU time of the whole ``fit_maps`` call
(reading, geometry, solve, writing; the second of two runs, so no compile).

Usage::

    python -m benchmarks.bench_rig --size 64 --out benchmarks/results/rig.md
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import markdown_table, write_result


def _maps(folder, name, chans, h):
    from microfit.io.exr import read_exr_rows

    got = read_exr_rows(folder / f"{name}.exr", chans, 0, h - 1)
    err = read_exr_rows(folder / f"{name}.exr", [f"stderr.{c}" for c in chans], 0, h - 1)
    return got, err


def figures(folder, truth, size):
    """Rows of per-region figures of the maps in ``folder`` against ``truth``."""
    from microfit.io.exr import read_exr_rows

    a, sa = _maps(folder, "alpha", ["Y"], size)
    f, sf = _maps(folder, "f0", list("RGB"), size)
    conv = read_exr_rows(folder / "masks.exr", ["converged"], 0, size - 1)[..., 0]
    rows, cols = np.indices((size, size))
    quad = np.where(rows < size // 2, np.where(cols < size // 2, 0, 1),
                    np.where(cols < size // 2, 2, 3))
    ta, tf = truth["alpha"], truth["f0"]
    out = []
    for q in range(4):
        s = quad == q
        out.append([f"{float(np.median(ta[s])):.3f}",
                    f"{np.median(np.abs(a[..., 0][s] / ta[s] - 1)) * 100:.2f} %",
                    f"{np.quantile(np.abs(f[s] - tf[s]), 0.9):.4f}",
                    f"{np.mean(np.abs(a[..., 0][s] - ta[s]) < 2 * sa[..., 0][s]) * 100:.0f} %",
                    f"{np.mean(np.abs(f[s] - tf[s]) < 2 * sf[s]) * 100:.0f} %",
                    f"{np.mean(conv[s]) * 100:.1f} %"])
    return out


def run(size):
    import microfit
    from data_synth.capture import write_capture
    from data_synth.rig import rig_truth, write_rig_capture
    from microfit.maps import fit_maps

    truth = rig_truth(size)
    model = microfit.Model(anisotropic=False, diffuse=False)
    sections = []
    rows, timing = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        caps = {"/2 rig": write_rig_capture(tmp / "v2", size, truth=truth),
                "/1 dome": write_capture(tmp / "v1", size, anisotropic=False, diffuse=False,
                                         truth=truth)}
        for label, path in caps.items():
            out = tmp / f"maps-{label[1]}"
            fit_maps(path, out, model)  # compiles
            c0, t0 = time.process_time(), time.perf_counter()
            fit_maps(path, out, model, force=True)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            timing.append([label, f"{wall:.2f}", f"{cpu:.2f}",
                           f"{size * size / wall:.0f}"])
            rows += [[label, f"region {q}", *r]
                     for q, r in enumerate(figures(out, truth, size))]
    sections.append(f"## Recovery ({size} x {size} texels)\n")
    sections.append(markdown_table(["capture", "region", "true alpha", "alpha median err",
                                    "F0 p90 err", "alpha within 2 SE", "F0 within 2 SE",
                                    "converged"], rows))
    sections.append("\nRegions: 0 top left, 1 top right, 2 bottom left, 3 bottom right.\n")
    sections.append("## fit_maps throughput (warm: the second run)\n")
    sections.append(markdown_table(["capture", "wall s", "process CPU s", "texels/s (wall)"],
                                   timing))
    return sections


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--out", default=None, help="write the report here (markdown)")
    args = p.parse_args(argv)
    sections = run(args.size)
    print("\n".join(sections))
    if args.out:
        write_result("rig", "Rig captures (microfit.capture/2) against /1",
                     f"python -m benchmarks.bench_rig --size {args.size} --out {args.out}",
                     sections, force=True, path=args.out)


if __name__ == "__main__":
    main()
