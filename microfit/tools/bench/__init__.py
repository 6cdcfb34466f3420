"""Run time against error, and "skip what a scene doesn't need": ``microfit bench``.

The fit matrix
--------------
One-factor-at-a-time around the default configuration (``lm``, float64, log loss,
isotropic GGX with RGB Schlick F0, ``starts=3``, ``coarse=2000``): each row changes one
factor, solver (lm, optimistix-lm, gauss-newton, dogleg, bfgs), dtype (float32, float64),
sample count (10^3 ... 10^6), loss (log, relative, cosine, robust), model (anisotropic,
diffuse, multiscatter), initialisation (``starts=1`` against the default multi-start),
coarse-to-fine (``coarse=None`` against the default) and least squares against the
posterior (``method="posterior"``: the fit, then ``POSTERIOR_STEPS`` emcee steps of 32
walkers; its parameters are the posterior medians, its errors in units of the posterior
standard deviation, its wall time includes the fit; timed once per seed). Each
configuration is fitted once to
compile (its ``diagnostics.compile_time_s`` is the compile time), then on ``seeds``
fresh synthetic tables (the model itself in float64 on uniform random direction pairs,
log-normal noise of ``NOISE_SIGMA``); the row records the median wall time, the parameter
error against the truth (max over the free entries of ``|p - t| / |t|``, and of
``|p - t| / stderr``), the residual RMS and how many fits converged.

The skip table
--------------
Eval cost (``Model.eval``, jitted, median of interleaved repeats) and fit cost of: iso vs
aniso, diffuse off/on, multiscatter off/on, free vs fixed F0, monochrome vs RGB; compile
counts of repeated fits (``COMPILE_STATS`` of :mod:`microfit.cache`); ``import microfit`` and
CLI start-up time, and which optional packages (emcee, OpenEXR, matplotlib, colour) each
path imports (a fresh subprocess per path, ``sys.modules``).

A baseline (e.g. scipy on a plain-numpy model, ``benchmarks/numpy_model.py``) can be put on
the plot through ``--baseline FILE.py:FUNCTION``; the product never imports ``benchmarks/``.
``FUNCTION(table, truth) -> {"label": str, "params": {name: value}, "wall_s": float}`` is
called once per seed on the same tables (after one warm-up call).

Outputs: the Markdown report on stdout; with ``--out-dir DIR`` (an existing folder) instead
``bench.csv``, ``bench.json``, ``bench_pareto.png`` (matplotlib, Agg, imported only here)
and ``bench.md`` in it. The machine may be shared: compare rows of one run (medians,
ratios), not absolute times across runs.

Modules: :mod:`._matrix` (configurations, tables, rows), :mod:`._pareto`, :mod:`._costs`
(skip table, compile counts, imports), :mod:`._report` (CSV, JSON, Markdown, plot files).
"""


from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

from microfit.cli import Parser
from microfit.errors import printable

from ..progress import Progress
from ._costs import compile_counts, import_table, skip_table
from ._matrix import DEFAULT as DEFAULT
from ._matrix import bench_baseline, bench_config
from ._matrix import default_matrix as default_matrix
from ._matrix import quick_matrix as quick_matrix
from ._pareto import pareto_by_problem as pareto_by_problem
from ._pareto import pareto_front as pareto_front
from ._report import check_outputs, format_markdown
from ._report import write_outputs as write_outputs

__all__ = ["DEFAULT", "run_bench", "default_matrix", "quick_matrix", "main", "add_arguments",
           "pareto_front", "pareto_by_problem", "write_outputs", "skip_table", "import_table",
           "load_baseline"]

#: Run times of ``microfit bench``, measured on this project's 2-core CPU machine: the quick
#: matrix took 37 s of CPU time (223 s of wall time while the machine was shared by eight
#: sessions), the full matrix 262 s on the idle machine (BENCHMARKS.md).
QUICK_TIME = "about 40 s of CPU time on a 2-core machine, longer when it is busy"
FULL_TIME = "about 4.5 min"


def count_tasks(matrix, quick, skip, imports, baseline):
    """The number of progress steps of :func:`run_bench`."""
    n_iso = len({c["n"] for c in matrix if c["model"] == "iso"}) if baseline else 0
    return 1 + len(matrix) + n_iso + 2 * bool(skip) + bool(imports)


def run_bench(matrix=None, seeds=3, quick=False, skip=True, imports=True, baseline=None,
              progress=None):
    """Run the bench; returns a dict with ``rows``, ``skip``, ``compile``, ``imports``.

    ``progress`` is a :class:`microfit.tools.progress.Progress` over :func:`count_tasks`
    tasks (default: none shown).
    """
    import jax

    progress = progress or Progress(0, "bench", quiet=True)
    t_start = time.perf_counter()
    matrix = quick_matrix() if matrix is None and quick else (matrix or default_matrix())
    notes = []
    seed_list = list(range(seeds))
    repeats = 1 if quick else 3
    # Warm the process (allocator, thread pool, lazily compiled helpers) so that the first
    # row is not timed cold: untimed, on the first configuration.
    with progress.task("warm-up"):
        warm = bench_config(matrix[0], seed_list[:1], repeats=1)
    rows = []
    for c in matrix:
        with progress.task(f"fit {c['model']}, N={c['n']}, {c['solver']}, {c['dtype']}"):
            rows.append(bench_config(c, seed_list, progress.write,
                                     repeats=1 if c.get("method") == "posterior" else repeats))
    if rows and not warm.get("error"):
        rows[0]["compile_s"] = warm["compile_s"]  # compiled by the warm-up
    if baseline is not None:
        for n in sorted({c["n"] for c in matrix if c["model"] == "iso"}):
            with progress.task(f"baseline N={n}"):
                rows.append(bench_baseline(baseline, "iso", n, seed_list))
    else:
        notes.append("no baseline (--baseline FILE.py:FUNCTION puts e.g. scipy on the plot)")
    front = pareto_by_problem(rows)
    for i, r in enumerate(rows):
        r["pareto"] = i in front
    out = dict(rows=rows, notes=notes, quick=quick, seeds=seeds, repeats=repeats,
               jax=jax.__version__,
               python=platform.python_version(), machine=platform.machine())
    if skip:
        t0 = time.perf_counter()
        with progress.task("skip table"):
            out["skip"] = skip_table(n_eval=10_000 if quick else 100_000,
                                     n_fit=500 if quick else 2_000,
                                     repeats=5 if quick else 9, fit_seeds=2 if quick else 3,
                                     fit=not quick, log=progress.write)
        with progress.task("compile counts"):
            out["compile"] = compile_counts(n=300 if quick else 1_000,
                                            repeats=2 if quick else 3)
        out["skip_s"] = time.perf_counter() - t0
    if imports:
        with progress.task("import times"):
            out["imports"] = import_table(repeats=1 if quick else 3)
    out["wall_s"] = time.perf_counter() - t_start
    return out


def load_baseline(spec):
    """``FILE.py:FUNCTION`` -> the function (loaded by path; nothing of benchmarks/ imported)."""
    import importlib.util

    path, sep, name = spec.rpartition(":")
    if not sep or not path:
        raise ValueError(f"--baseline needs FILE.py:FUNCTION, got {spec!r}")
    mod_spec = importlib.util.spec_from_file_location("_microfit_bench_baseline", path)
    if mod_spec is None:
        raise ValueError(f"cannot load {path}")
    mod = importlib.util.module_from_spec(mod_spec)
    sys.path.insert(0, str(Path(path).resolve().parent))
    mod_spec.loader.exec_module(mod)
    return getattr(mod, name)


def add_arguments(parser):
    """Add the ``microfit bench`` options to an argparse parser."""
    parser.add_argument("--quick", action="store_true",
                        help=f"a small matrix ({QUICK_TIME}; the full matrix takes "
                             f"{FULL_TIME} on the idle machine)")
    parser.add_argument("--out-dir", metavar="DIR",
                        help="write bench.csv/.json/.md and bench_pareto.png into this "
                             "existing folder (default: print the Markdown report only)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="tables per configuration (default 3; quick 2)")
    parser.add_argument("--max-n", type=int, default=1_000_000,
                        help="largest sample count of the full matrix")
    parser.add_argument("--no-skip-table", action="store_true",
                        help="leave out the eval/fit cost table of model components and the "
                             "compile counts")
    parser.add_argument("--no-imports", action="store_true",
                        help="leave out the table of import times")
    parser.add_argument("--baseline", metavar="FILE.py:FUNCTION",
                        help="an extra baseline on the plot (e.g. scipy; see the docs)")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bar and no summary line on stderr")
    return parser


def main(argv=None) -> int:
    """``microfit bench``: 0 on success, 2 on bad use or unwritable output."""
    parser = add_arguments(Parser(
        prog="microfit bench",
        description="Run time against error of fit configurations; cost of model components."))
    args = parser.parse_args(argv)
    try:
        baseline = load_baseline(args.baseline) if args.baseline else None
        if args.out_dir is not None:  # refuse before the work, not after it
            check_outputs(args.out_dir, force=args.force)
    except (ValueError, OSError, AttributeError) as exc:
        print(f"microfit bench: error: {printable(exc)}", file=sys.stderr)
        return 2
    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 3)
    matrix = quick_matrix() if args.quick else default_matrix(args.max_n)
    skip, imports = not args.no_skip_table, not args.no_imports
    total = count_tasks(matrix, args.quick, skip, imports, baseline)
    with Progress(total, "bench", quiet=args.quiet) as progress:
        out = run_bench(matrix, seeds=seeds, quick=args.quick, skip=skip, imports=imports,
                        baseline=baseline, progress=progress)
    command = ("microfit bench " + " ".join(sys.argv[1:] if argv is None else argv)).strip()
    if args.out_dir is None:
        print(format_markdown(out, command))
        return 0
    try:
        paths = write_outputs(out, args.out_dir, command, args.force)
    except OSError as exc:
        print(f"microfit bench: error: {printable(exc)}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"microfit bench: wrote {', '.join(str(p) for p in paths.values())} "
              f"({out['wall_s']:.0f} s)", file=sys.stderr)
    return 0
