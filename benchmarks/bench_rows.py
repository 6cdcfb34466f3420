"""Row counts as data: programs compiled per row count, and many tables of mixed sizes.

Two measurements, each run for this tree and (``--before DIR``) another source tree side by
side in one run (a git worktree of an earlier revision: ``git worktree add --detach DIR REV``),
every figure from fresh processes:

- **Programs per row count** (in one process, an empty executable cache): a configuration
  fitted to tables of ``--sizes`` rows in turn; the programs each fit compiled
  (``microfit.cache.COMPILE_STATS``) and the compile seconds.
- **Mixed tables**: ``--tables`` tables of 1,000-10,000 rows (gold, random geometry, 2 %
  log-normal noise; written once, shared by every run), the cache warmed by one fit of one
  table (as a user's earlier run would), then one ``microfit fit DIR --out-dir OUT`` process,
  against ``scipy_script.py`` over the same files in one process (numpy + scipy
  ``least_squares``, 3 starts: what a user writes instead); process wall times, the programs
  the microfit run compiled (its JSONs' ``fit.compiles``), the median relative alpha error of
  each against the truth.

Writes ``benchmarks/results/rows.md`` (``--force`` to replace it). Usage:
``python -m benchmarks.bench_rows [--before DIR] [--tables 100] [--force]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import markdown_table, write_result

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SCRIPT = HERE / "scipy_script.py"

#: Row counts of the first measurement: one chunk, the coarse-to-fine stages, several chunks.
SIZES = (64, 300, 1000, 1999, 2049, 5000, 10000, 30000)

#: Configurations of the first measurement: (label, data-synth preset, Model options).
CONFIGURATIONS = (("GGX iso", "gold", {}), ("GGX aniso", "brushed-aluminium",
                                              {"anisotropic": True}))

_COUNTS = """
import json, sys, time, warnings
import microfit
from microfit import cache
from data_synth.generate import synthesize
warnings.simplefilter("ignore")
preset, options, sizes = json.loads(sys.argv[1])
model = microfit.Model(**options)
out = []
for n in sizes:
    tab = synthesize(preset, geometry="random", samples=n, seed=n, noise="lognormal:sigma=0.02")
    table = microfit.MeasurementTable.from_arrays(tab.wi, tab.wo, tab.values)
    c0, s0, t0 = cache.COMPILE_STATS["count"], cache.COMPILE_STATS["seconds"], time.perf_counter()
    microfit.fit(table, model)
    out.append({"rows": n, "compiles": cache.COMPILE_STATS["count"] - c0,
                "compile_s": cache.COMPILE_STATS["seconds"] - s0,
                "wall_s": time.perf_counter() - t0})
print(json.dumps(out))
"""


def _env(tree, cache):
    env = dict(os.environ, PYTHONPATH=str(tree), MICROFIT_CACHE_DIR=str(cache))
    env.pop("JAX_ENABLE_X64", None)
    return env


def _run(cmd, env, cwd):
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=3600)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1) or "Traceback" in proc.stderr:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed: {proc.stderr.strip()[-600:]}")
    return wall, proc


def counts(tree, work, label, preset, options, sizes):
    """Programs compiled per row count in one fresh process (an empty cache)."""
    cache = Path(work) / f"cache-counts-{label}-{abs(hash(str(tree)))}"
    arg = json.dumps([preset, options, list(sizes)])
    _, proc = _run([sys.executable, "-c", _COUNTS, arg], _env(tree, cache), tree)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _tables(folder, n_tables):
    from data_synth.generate import generate

    folder.mkdir()
    rng = np.random.default_rng(4)
    truths = {}
    for i, n in enumerate(rng.integers(1000, 10001, n_tables)):
        path = folder / f"t{i:03d}.csv"
        side = generate("gold", None, path, force=True, geometry="random", samples=int(n),
                        noise="lognormal:sigma=0.02", seed=100 + i)
        truths[path.stem] = side["truth"]["params"]["alpha"]
    return truths


def mixed(tree, work, folder, truths, tag):
    """One ``microfit fit DIR --out-dir`` after a warming fit of one table."""
    cache = Path(work) / f"cache-mixed-{tag}"
    env = _env(tree, cache)
    cli = [sys.executable, "-m", "microfit.cli", "fit"]
    first = sorted(folder.glob("*.csv"))[0]
    _run(cli + [str(first), "-o", str(Path(work) / f"prime-{tag}.json"), "-f", "-q"], env, tree)
    out = Path(work) / f"out-{tag}"
    wall, _ = _run(cli + [str(folder), "--out-dir", str(out), "-f", "-q"], env, tree)
    docs = {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}
    errors = [abs(d["parameters"]["alpha"]["value"] - truths[k]) / truths[k]
              for k, d in docs.items()]
    return {"wall_s": wall, "compiles": sum(d["fit"]["compiles"] for d in docs.values()),
            "n": len(docs), "alpha_error": statistics.median(errors)}


def scipy_loop(folder, truths):
    paths = sorted(folder.glob("*.csv"))
    wall, proc = _run([sys.executable, str(SCRIPT)] + [str(p) for p in paths],
                      dict(os.environ), ROOT)
    xs = [json.loads(line)["x"] for line in proc.stdout.splitlines()]
    errors = [abs(x[0] - truths[p.stem]) / truths[p.stem] for p, x in zip(paths, xs)]
    return {"wall_s": wall, "alpha_error": statistics.median(errors)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", help="another source tree to measure side by side")
    parser.add_argument("--tables", type=int, default=100)
    parser.add_argument("--note", default="", help="a sentence for the report (e.g. the load)")
    parser.add_argument("--out", help="report path (default benchmarks/results/rows.md)")
    parser.add_argument("-f", "--force", action="store_true")
    args = parser.parse_args(argv)
    trees = [("this tree", ROOT)] + ([("before", Path(args.before).resolve())]
                                     if args.before else [])
    sections = [args.note, ""] if args.note else []
    with tempfile.TemporaryDirectory(prefix="microfit-rows-") as work:
        rows = []
        for label, preset, options in CONFIGURATIONS:
            for name, tree in trees:
                per = counts(tree, work, label, preset, options, SIZES)
                print(label, name, per, flush=True)
                rows.append([label, name] + [str(p["compiles"]) for p in per]
                            + [str(sum(p["compiles"] for p in per)),
                               f"{sum(p['compile_s'] for p in per):.1f}"])
        sections += ["## Programs compiled per row count (one process, empty cache, in turn)",
                     "", markdown_table(["configuration", "tree"] + [f"{n} rows" for n in SIZES]
                                        + ["total", "compile s"], rows), ""]
        folder = Path(work) / "tables"
        truths = _tables(folder, args.tables)
        results = [(name, mixed(tree, work, folder, truths, str(i)))
                   for i, (name, tree) in enumerate(trees)]
        sp = scipy_loop(folder, truths)
        print(results, sp, flush=True)
    table = [[f"`microfit fit DIR --out-dir OUT` ({name})", f"{r['wall_s']:.2f}",
              str(r["compiles"]), f"{r['alpha_error']:.2e}",
              f"{sp['wall_s'] / r['wall_s']:.2f}x"] for name, r in results]
    table.append(["`scipy_script.py` over the same files, one process", f"{sp['wall_s']:.2f}",
                  "-", f"{sp['alpha_error']:.2e}", "1x"])
    sections += [f"## {args.tables} tables of 1,000-10,000 rows (warm cache: one earlier fit)",
                 "", markdown_table(["run", "wall s", "programs compiled", "median alpha error",
                                     "speed vs scipy"], table)]
    command = "python -m benchmarks.bench_rows" + (f" --before {args.before}" if args.before
                                                   else "") + f" --tables {args.tables}"
    path = write_result("rows", "Row counts as data", command, sections, force=args.force,
                        path=args.out)
    print(path.read_text())


if __name__ == "__main__":
    main()
