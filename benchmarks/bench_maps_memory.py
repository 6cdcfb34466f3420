"""Peak RSS of ``microfit fit-maps`` on one large synthetic capture, by phase.

Writes a synthetic ``--size`` x ``--size`` capture (32 images) with ``data-synth capture``
(skipped when the folder already holds one), then runs ``microfit fit-maps`` on it (default
model: isotropic GGX, float32, tiles of 8,192 texels, as ``bench_maps.py --memory``) and
samples the child's resident set (``VmRSS`` in ``/proc``) every 0.2 s, so the peak is split
into the fitting phase (tiles streamed through the solver) and the assembly phase (after the
last tile's checkpoint: the maps written one parameter at a time). The kernel's own peak
(``ru_maxrss`` of the child) is printed as well. Linux only.

Usage::

    python -m benchmarks.bench_maps_memory --size 2048 --folder /tmp/maps2048
    python -m benchmarks.bench_maps_memory --size 2048 --folder /tmp/maps2048 -- --diffuse

(arguments after ``--`` go to ``fit-maps``). The 2048 capture takes ~1.8 GB of disk.
``--writer-only`` measures the map assembly alone (:func:`microfit.maps.writer.write_maps` on
checkpoints of random values, isotropic + diffuse maps, no fit): the RSS growth while the
maps of a ``--size`` x ``--size`` capture are written.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path


def _rss_mib(pid):
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def writer_only(size):
    """RSS growth (MiB) and wall time of write_maps alone on random checkpoints."""
    import tempfile

    import numpy as np

    import microfit
    from microfit.maps.tiles import Checkpoint, plan_tiles
    from microfit.maps.writer import write_maps

    out = Path(tempfile.mkdtemp(prefix="bench-maps-writer-"))
    checkpoint = Checkpoint(out, "bench", {})
    checkpoint.open()
    tiles = plan_tiles(size, max(1, 8192 // size))
    n = tiles[0].n_texels(size)
    rng = np.random.default_rng(0)
    arrays = {"objective": rng.random(n, np.float32), "dof": np.full(n, 90.0, np.float32),
              "converged": np.ones(n, np.float32), "identifiable": np.ones(n, np.float32),
              "max_vif": rng.random(n, np.float32)}
    for name, shape in (("alpha", (n,)), ("f0", (n, 3)), ("diffuse_albedo", (n, 3))):
        arrays[name] = rng.random(shape, np.float32)
        arrays[name + ".stderr"] = rng.random(shape, np.float32)
    for tile in tiles:
        checkpoint.save(tile.index, arrays)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    write_maps(out, microfit.Model(diffuse=True), size, size, ("R", "G", "B"), tiles,
               checkpoint, {}, force=True)
    wall = time.perf_counter() - t0
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before
    shutil.rmtree(out, ignore_errors=True)
    print(f"write_maps {size} x {size}: peak RSS grew by {grown:.0f} MiB, {wall:.1f} s")
    return 0


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=2048)
    p.add_argument("--folder", help="capture and maps folder (fit-maps mode)")
    p.add_argument("--writer-only", action="store_true", help="the map assembly alone")
    p.add_argument("--keep", action="store_true", help="keep the maps (the capture is kept)")
    args = p.parse_args(argv)
    if args.writer_only:
        return writer_only(args.size)
    if not args.folder:
        p.error("--folder is required (or --writer-only)")
    folder = Path(args.folder)
    manifest = folder / "capture" / "capture.json"
    if not manifest.exists():
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "data_synth.cli", "capture", "--size",
                        str(args.size), "-o", str(folder / "capture")], check=True)
        print(f"capture written in {time.perf_counter() - t0:.1f} s "
              f"(peak RSS {resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f}"
              " MiB)", flush=True)
    out = folder / "maps"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-c",
           "import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
           "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)",
           sys.executable, "-m", "microfit.cli", "fit-maps", str(manifest), "--out-dir",
           str(out), "-q", *extra]
    doc = json.loads(manifest.read_text())
    rows_per_tile = max(1, 8192 // doc["width"])
    n_tiles = -(-doc["height"] // rows_per_tile)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    peak = {"fit": 0.0, "assembly": 0.0}
    t_fit = None
    child = None
    while proc.poll() is None:
        if child is None:  # the fit-maps process is the probe's only child
            kids = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
            try:
                ids = kids.read_text().split()
                child = int(ids[0]) if ids else None
            except OSError:
                pass
        ckpt = out / ".fit-maps"
        phase = "fit"
        if t_fit is not None or (ckpt.exists()
                                 and len(list(ckpt.glob("tile_*.npz"))) >= n_tiles):
            phase = "assembly"
            t_fit = t_fit or time.perf_counter() - t0
        rss = _rss_mib(child) if child else None
        if rss:
            peak[phase] = max(peak[phase], rss)
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    stdout = proc.stdout.read()
    if proc.returncode:
        raise SystemExit(f"fit-maps failed ({proc.returncode})")
    maxrss = int(stdout.split()[-1]) / 1024
    images = len(doc["images"])
    capture_mib = doc["width"] * doc["height"] * images * 3 * 4 / 2**20
    shown = ["microfit", "fit-maps", str(manifest), "--out-dir", str(out), "-q", *extra]
    print(f"\n`{' '.join(shown)}`\n")
    print("| capture | images | capture in float32 MiB | peak RSS MiB (ru_maxrss) | fitting "
          "phase peak MiB | assembly phase peak MiB | fit s | total wall s |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {doc['width']} x {doc['height']} | {images} | {capture_mib:.0f} | {maxrss:.0f} | "
          f"{peak['fit']:.0f} | {peak['assembly']:.0f} | {t_fit or float('nan'):.0f} | "
          f"{wall:.0f} |")
    if not args.keep:
        shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
