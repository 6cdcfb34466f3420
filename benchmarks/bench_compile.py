"""What a configuration costs to compile, and the cold ``compare`` against the cold ``fit``.

Two measurements ([engine] issue 22), written to ``benchmarks/results/compile.md``:

- **Programs per configuration**: for each configuration of ``microfit compare``'s default
  set, the fit's two programs (the grid start and the solver's chunk program) lowered and
  compiled in this process: CPU seconds (``time.process_time``, so that other load on the
  machine inflates it less than the wall clock), the fusions of the optimised HLO, and the
  run time of one chunk (median of 30).
- **Cold processes**: ``microfit fit`` and ``microfit compare`` (8 variants) of the bundled
  gold table, one process each with an empty executable cache, alternating, ``--repeat``
  times; with ``--before TREE`` the same commands from another checkout (its ``microfit``
  on ``PYTHONPATH``) in the same loop. The ratio compare / fit is the issue's figure
  (target <= 2.5).

Run from the repository root::

    python -m benchmarks.bench_compile [--before TREE] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "compile.md"
TABLE = ROOT / "examples" / "data" / "gold_goniometer.csv"
CLI = "import sys; from microfit.cli import main; sys.exit(main())"


def programs():
    """Markdown rows: per configuration, grid and chunk programs' compile CPU s, fusions,
    and the chunk's run time."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import microfit
    from microfit.comparison import default_variants, variant_name
    from microfit.fitting import internals as fi

    table = microfit.MeasurementTable.read_csv(TABLE)
    part = fi.prepare_chunks(table, "log", {}, None, None, jnp.float64).parts[0]
    grid = fi.prepare(fi.grid_table(fi.subsample(table, 2000, 0), 0), "log", {}, None, None,
                      jnp.float64, pad=fi.GRID_ROWS)
    rows = ["| configuration | grid compile (CPU s) | grid fusions | chunk compile (CPU s) | "
            "chunk fusions | chunk run (ms) |", "|---|---|---|---|---|---|"]
    for model in default_variants():
        layout = fi.layout_for(model, {}, 3)
        rough = fi.stack_candidates(model, {}, jnp.float64)
        z = jnp.full(layout.size, 0.1)
        static = dict(model=model, layout=layout, loss="log")

        def grid_fn(rough, problem, *, model, layout, loss):  # a fresh function: no reuse
            return fi.grid_starts(rough, problem, model=model, layout=layout, loss=loss)

        def chunk_fn(z, problem, *, model, layout, loss):
            return fi.chunk_terms_impl(z, problem, model=model, layout=layout, loss=loss)

        cells = []
        for fn, args in ((grid_fn, (rough, grid)), (chunk_fn, (z, part))):
            t0 = time.process_time()
            compiled = jax.jit(fn, static_argnames=tuple(static)).lower(*args, **static).compile()
            cpu = time.process_time() - t0
            fusions = len(re.findall(r" fusion\(", compiled.as_text()))
            cells += [f"{cpu:.2f}", str(fusions)]
        jax.block_until_ready(compiled(z, part))
        times = []
        for _ in range(30):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(z, part))
            times.append(time.perf_counter() - t0)
        rows.append(f"| {variant_name(model)} | " + " | ".join(cells)
                    + f" | {1e3 * statistics.median(times):.2f} |")
        print(rows[-1], flush=True)
    return rows


def _cold(tree, command):
    """Wall seconds of one CLI process of ``tree`` with an empty executable cache."""
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = dict(os.environ, PYTHONPATH=str(tree), MICROFIT_CACHE_DIR=cache)
        args = {"fit": ["fit", str(TABLE), "-o", f"{out}/fit.json", "--force", "--quiet"],
                "compare": ["compare", str(TABLE)]}[command]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", CLI, *args], env=env, check=True, cwd=out,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0


def cold(trees, repeat):
    """Markdown rows: median cold wall time of fit and compare per tree, and their ratio."""
    times = {(name, c): [] for name in trees for c in ("fit", "compare")}
    for _ in range(repeat):
        for name, tree in trees.items():
            for command in ("fit", "compare"):
                times[name, command].append(_cold(tree, command))
    rows = ["| tree | cold fit (s) | cold compare, 8 variants (s) | compare / fit |",
            "|---|---|---|---|"]
    for name in trees:
        fit_s = statistics.median(times[name, "fit"])
        cmp_s = statistics.median(times[name, "compare"])
        rows.append(f"| {name} | {fit_s:.1f} | {cmp_s:.1f} | {cmp_s / fit_s:.2f} |")
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, help="another checkout to time beside this one")
    parser.add_argument("--repeat", type=int, default=3, help="cold runs of each (median)")
    args = parser.parse_args(argv)
    trees = {"this tree": ROOT}
    if args.before is not None:
        trees = {f"before ({args.before})": args.before.resolve(), **trees}
    out = [f"# Compile cost per configuration, cold compare against cold fit "
           f"(`benchmarks/bench_compile.py`, {time.strftime('%Y-%m-%d')})", "",
           "## Programs per configuration (this tree)", "", *programs(), "",
           f"## Cold processes (median of {args.repeat}, alternating)", "",
           *cold(trees, args.repeat), ""]
    RESULTS.write_text("\n".join(out) + "\n", encoding="utf-8")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
