"""How fast ``MeasurementTable.read_csv`` reads many measurement files.

100 CSV files of 1,000 to 10,000 rows (uniform random; angles in degrees, RGB values,
written with 9 significant digits as data_synth does), read one after the other in one
process; reported: total wall and CPU time, rows per second. The files are made in a
temporary folder first (not timed). Results go to ``results/read.md`` (replaced only with
``--force``).

    python -m benchmarks.bench_read --force
    python -m benchmarks.bench_read --no-write      # print only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, write_result
from microfit import MeasurementTable
from microfit.io.atomic import check_target


def make_files(folder, n_files, seed=0):
    """``n_files`` CSV files of 1e3-1e4 rows in ``folder``; returns the paths and row counts."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_files):
        n = int(rng.integers(1_000, 10_001))
        cols = [rng.uniform(0, 80, n), rng.uniform(0, 360, n), rng.uniform(0, 80, n),
                rng.uniform(0, 360, n)] + [rng.uniform(0.01, 2.0, n) for _ in range(3)]
        path = Path(folder) / f"t{i:03d}.csv"
        with open(path, "w") as f:
            f.write("# units: deg\ntheta_i,phi_i,theta_o,phi_o,r,g,b\n")
            np.savetxt(f, np.column_stack(cols), fmt="%.9g", delimiter=",")
        out.append((path, n))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=100, help="number of files (100)")
    parser.add_argument("--repeats", type=int, default=3, help="passes over all files (3)")
    parser.add_argument("--no-write", action="store_true", help="print only")
    parser.add_argument("--force", action="store_true", help="replace results/read.md")
    args = parser.parse_args(argv)
    out_path = RESULTS / "read.md"
    if not args.no_write:
        try:
            check_target(out_path, force=args.force)
        except OSError as exc:
            parser.exit(2, f"bench_read: error: {exc}\n")
    with tempfile.TemporaryDirectory() as folder:
        files = make_files(folder, args.files)
        rows = sum(n for _, n in files)
        MeasurementTable.read_csv(files[0][0])  # warm-up (imports, first allocation)
        walls, cpus = [], []
        for _ in range(args.repeats):
            w0, c0 = time.perf_counter(), time.process_time()
            for path, n in files:
                assert MeasurementTable.read_csv(path).n_samples == n
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    line = (f"{args.files} files, {rows:,} rows: {wall:.3f} s wall, {cpu:.3f} s CPU "
            f"(median of {args.repeats} passes; {rows / wall / 1e6:.2f} M rows/s wall)")
    print(line)
    if not args.no_write:
        command = "python -m benchmarks.bench_read --force" + (
            f" --files {args.files}" if args.files != 100 else "")
        write_result("read", "Reading measurement CSV files", command,
                     [f"{line}.", "", "CPU time is the process's (all threads); on a shared "
                      "machine the wall time includes waiting for a core."],
                     force=args.force, path=out_path)
        print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
