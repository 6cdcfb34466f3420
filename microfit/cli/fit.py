"""``microfit fit DATA... -o FIT.json | --out-dir DIR``: fit a microfacet model to measurement
tables and write the ``microfit.fit/1`` JSON of each.

Every option and path is checked before any work starts (:func:`make_plan`); bad input exits
with status 2 and one line, and nothing is created or changed. Several tables are fitted in
one process (the compiled programs are reused), each JSON written as soon as its fit ends.
"""

from __future__ import annotations

import argparse
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

from ._clock import since_start
from ._common import (CLIError, Once, check_fix_channels, enable_compilation_cache,
                      integer_option, load_table, parse_fix, printable)
from ._paths import Output, check_distinct, check_output, expand_inputs

EXAMPLES = """\
examples:
  microfit fit examples/data/gold_goniometer.csv -o gold.json
  microfit fit scan.csv -o fit.json --anisotropic --diffuse
  microfit fit plastic.csv -o fit.json --diffuse --fix f0=0.04
  microfit fit brushed.csv -o fit.json --anisotropic --fix rotation=0 --loss robust
  microfit fit metal.binary -o fit.json --fresnel conductor       (a MERL .binary file)
  microfit fit scans/ 'more/*.csv' --out-dir fits/     (many tables in one process)
"""

STATUS = """\
exit status: 0 every table fitted and converged; 1 every table fitted and written, at least
one fit not converged; 2 bad options or paths (nothing is done), or at least one table could
not be read or fitted (reported in one line each; the other tables are fitted and written).

paths: an input must be a regular file (a FIFO or device such as /dev/zero is refused); a
directory stands for its *.csv and *.binary files; a quoted pattern ('*.csv') is expanded.
An output (-o, --plot, --chain, the files in --out-dir) that exists needs -f/--force (a
--chain file is resumed instead); a symbolic link as an output is written through (the file
it points to is replaced atomically, the link kept). An output that is an input or another
output of the same run is refused, with or without --force.
"""

#: Figure formats ``--plot`` accepts (matplotlib's, by suffix).
PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".eps", ".ps", ".jpg", ".jpeg", ".tif",
                 ".tiff", ".webp")

#: Seeds are numpy ``default_rng`` / emcee seeds: unsigned 32-bit.
SEED_MAX = 2**32 - 1


@dataclass(frozen=True)
class Job:
    """One table to fit and the JSON file to write."""

    data: Path
    output: Output


@dataclass(frozen=True)
class Plan:
    """Everything a ``microfit fit`` run does, checked (see :func:`make_plan`)."""

    model: object
    fixed: dict
    jobs: tuple
    plot: Output | None
    chain: Output | None
    make_dir: Path | None
    many: bool


@dataclass(frozen=True)
class Outcome:
    """How one table went: its result, or the one-line error that skipped it."""

    job: Job
    result: object | None
    error: str | None
    seconds: float


def _model(args):
    from .. import Model

    try:
        return Model(ndf=args.ndf, anisotropic=args.anisotropic, masking=args.masking,
                     fresnel=args.fresnel, diffuse=args.diffuse,
                     multiscatter=args.multiscatter,
                     roughness_convention=args.roughness_convention)
    except ValueError as err:
        raise CLIError(str(err)) from None


def _json_outputs(args, inputs):
    """The JSON output of each input: ``-o`` (one input) or ``--out-dir/<stem>.json``."""
    if args.output is not None and args.out_dir is not None:
        raise CLIError("give -o/--output (one table) or --out-dir (any number), not both")
    if args.output is None and args.out_dir is None:
        raise CLIError("no output: give -o FIT.json (one table) or --out-dir DIR")
    if args.output is not None:
        if len(inputs) > 1:
            raise CLIError(f"-o names one file but {len(inputs)} tables are given; "
                           "use --out-dir DIR")
        return [check_output("-o", args.output, force=args.force)], None
    out_dir = Path(args.out_dir)
    make_dir = None
    if out_dir.exists() and not out_dir.is_dir():
        raise CLIError(f"--out-dir {out_dir}: exists and is not a directory")
    if not out_dir.exists():
        if not out_dir.parent.is_dir():
            raise CLIError(f"--out-dir {out_dir}: directory {out_dir.parent} does not exist")
        make_dir = out_dir
    outputs, names = [], {}
    for path in inputs:
        name = path.stem + ".json"
        if name in names:
            raise CLIError(f"{path} and {names[name]} would both write --out-dir "
                           f"{out_dir / name}; fit them in separate runs")
        names[name] = path
        if make_dir is None:
            outputs.append(check_output("--out-dir", out_dir / name, force=args.force))
        else:  # the folder is created when the work starts: nothing in it yet
            outputs.append(Output("--out-dir", out_dir / name, out_dir.resolve() / name))
    return outputs, make_dir


def make_plan(args):
    """Check every option and path of ``microfit fit``; nothing is read, created or changed.

    Raises :class:`CLIError` (one line) for the first problem found.
    """
    if args.chain is not None and not args.posterior:
        raise CLIError("--chain needs --posterior (there is no chain without it)")
    for option, value in (("--walkers", args.walkers), ("--steps", args.steps)):
        if value is not None and not args.posterior:
            raise CLIError(f"{option} needs --posterior (it sets the MCMC run)")
    model = _model(args)
    fixed = parse_fix(args.fix, model)
    inputs = expand_inputs(args.data)
    outputs, make_dir = _json_outputs(args, inputs)
    extra = []
    plot = chain = None
    if len(inputs) > 1 and (args.plot or args.chain):
        raise CLIError(f"--plot and --chain name one file but {len(inputs)} tables are given")
    if args.plot is not None:
        if Path(args.plot).suffix.lower() not in PLOT_SUFFIXES:
            raise CLIError(f"--plot {args.plot}: unknown figure format "
                           f"{Path(args.plot).suffix or '(no suffix)'!r}; use one of "
                           + ", ".join(PLOT_SUFFIXES))
        plot = check_output("--plot", args.plot, force=args.force)
        extra.append(plot)
    if args.chain is not None:
        chain = check_output("--chain", args.chain, force=args.force, resumable=True)
        if chain.target.exists() and not zipfile.is_zipfile(chain.target):
            raise CLIError(f"--chain {args.chain}: exists and is not a chain file (.npz) "
                           "to resume; remove it or name another file")
        extra.append(chain)
    check_distinct(inputs, outputs + extra)
    jobs = tuple(Job(path, out) for path, out in zip(inputs, outputs))
    return Plan(model, fixed, jobs, plot, chain, make_dir,
                many=len(inputs) > 1 or args.out_dir is not None)


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``microfit fit`` (from
    :func:`make_plan`: every table in; each JSON, ``--plot`` and ``--chain`` out)."""
    from ._paths import FilePlan, Input

    plan = make_plan(args)
    outputs = [job.output for job in plan.jobs] + [o for o in (plan.plot, plan.chain) if o]
    return FilePlan(tuple(Input("", job.data, "a measurement file") for job in plan.jobs),
                    tuple(outputs))


def _check_walkers(plan, args, table):
    """emcee's ensemble needs at least two walkers per sampled entry: each free parameter
    entry, and the residual scale (a nuisance parameter) when the table has no sigma."""
    from ..params import SPECS

    free = sum(table.n_channels if SPECS[name].colour else 1
               for name in plan.model.param_names if name not in plan.fixed)
    sampled = free + (table.sigma is None)
    walkers = 32 if args.walkers is None else args.walkers
    if walkers < 2 * sampled:
        raise CLIError(f"--walkers {walkers}: fewer than twice the {sampled} sampled entries "
                       f"of {table.path or 'the table'} (at least {2 * sampled} needed)")


def _fit_one(job, plan, args, say):
    """Fit one table and write its JSON; returns the :class:`FitResult` and the posterior."""
    import warnings

    from .. import fit
    from ..data import MeasurementError
    from ..cache import COMPILE_STATS

    path = job.data
    t_load = time.perf_counter()
    # Reader warnings (rows dropped with --drop-invalid) are printed as one line each, not
    # in Python's two-line warning format, and not at all with --quiet.
    with warnings.catch_warnings(record=True) as load_warnings:
        warnings.simplefilter("always")
        try:
            table = load_table(path, args.drop_invalid)
        except MeasurementError as err:
            raise CLIError(str(err)) from None
        except OSError as err:
            raise CLIError(f"{path}: {err.strerror or err}") from None
    load_s = time.perf_counter() - t_load
    check_fix_channels(plan.fixed, table.n_channels, path)
    if args.posterior:
        _check_walkers(plan, args, table)
    where = f"{path}: " if plan.many else ""  # in a run of many tables, name the table
    for warning in load_warnings:
        say(f"{where}warning: {warning.message}")
    if table.n_dropped and not load_warnings:
        say(f"dropped {table.n_dropped} invalid rows of {path}")
    stats_before = dict(COMPILE_STATS)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = fit(table, plan.model, loss=args.loss, fix=plan.fixed, solver=args.solver,
                         dtype=args.dtype, seed=args.seed)
        except ValueError as err:
            raise CLIError(f"{path}: {err}") from None
        post = None
        if args.posterior:
            from ..fitting.posterior import sample_posterior

            try:
                post = sample_posterior(
                    table, plan.model, fit_result=result,
                    walkers=32 if args.walkers is None else args.walkers,
                    steps=5000 if args.steps is None else args.steps, seed=args.seed,
                    progress=not args.quiet,
                    chain_path=None if plan.chain is None else plan.chain.target)
            except ValueError as err:
                raise CLIError(f"{path}: {err}") from None
            result.posterior = post.summary
            result.diagnostics.posterior = post.diagnostics
    diag = result.diagnostics
    diag.load_time_s = load_s
    diag.fit_time_s = (diag.wall_time_s or 0.0) - (diag.compile_time_s or 0.0)
    # Programs compiled by this run and executables loaded from the persistent cache instead.
    diag.compiles = COMPILE_STATS["count"] - stats_before["count"]
    diag.executables_loaded = COMPILE_STATS.get("loaded", 0) - stats_before.get("loaded", 0)
    elapsed = since_start()
    diag.end_to_end_s = elapsed.seconds
    diag.end_to_end_from = elapsed.since
    given, result.data["path"] = result.data.get("path"), data_path_from(job.output.target, path)
    try:
        result.to_json(job.output.target, force=args.force)
    except (FileExistsError, FileNotFoundError) as err:
        raise CLIError(str(err)) from None
    except OSError as err:
        raise CLIError(f"{job.output.path}: cannot write ({err.strerror or err})") from None
    finally:
        result.data["path"] = given  # the JSON's path is relative to it; the report's as given
    if plan.plot is not None:
        from ..plot import fit_figure

        try:
            fit_figure(result, table, path=plan.plot.target, force=args.force, posterior=post)
        except (OSError, ValueError) as err:
            raise CLIError(f"--plot {plan.plot.path}: cannot write ({err})") from None
    for warning in caught:
        say(f"{where}warning: {warning.message}")
    return result, post


def data_path_from(document, data):
    """``data`` as a path relative to the folder of ``document`` (the fit JSON), so a reader
    anywhere finds the table from the JSON's own place (absolute where no relative path
    exists, e.g. another drive)."""
    import os

    try:
        return os.path.relpath(os.path.abspath(data), os.path.dirname(os.path.abspath(document)))
    except ValueError:
        return os.path.abspath(data)


def _summary_table(outcomes):
    """One line per table: rows, convergence, roughness, residual, time, where it went."""
    rows = [("table", "rows", "converged", "alpha", "rms", "s", "output")]
    for o in outcomes:
        if o.result is None:
            rows.append((str(o.job.data), "-", "error", "-", "-", f"{o.seconds:.2f}", o.error))
            continue
        r = o.result
        alpha = (f"{r.params['alpha_x']:.4g}/{r.params['alpha_y']:.4g}" if r.model.anisotropic
                 else f"{r.params['alpha']:.4g}")
        rms = r.diagnostics.residual_rms
        rows.append((str(o.job.data), str(r.data.get("n_samples")), str(r.converged), alpha,
                     "-" if rms is None else f"{rms:.3g}", f"{o.seconds:.2f}",
                     str(o.job.output.path)))
    widths = [max(len(printable(row[i])) for row in rows) for i in range(len(rows[0]) - 1)]
    return "\n".join("  ".join(printable(c).ljust(w) for c, w in zip(row, widths)) + "  "
                     + printable(row[-1]) for row in rows)


def run(args):
    """``microfit fit``: returns the exit status (see :data:`STATUS`)."""
    plan = make_plan(args)
    enable_compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    if plan.make_dir is not None:
        try:
            plan.make_dir.mkdir(exist_ok=True)
        except OSError as err:
            raise CLIError(f"--out-dir {plan.make_dir}: cannot create "
                           f"({err.strerror or err})") from None
    if not plan.many:
        return _run_one(plan, args)
    from tqdm import tqdm

    bar = tqdm(plan.jobs, unit="table", file=sys.stderr, dynamic_ncols=True,
               disable=args.quiet or not sys.stderr.isatty())

    def say(line):
        if not args.quiet:
            bar.write(printable(line), file=sys.stderr)

    outcomes = []
    for job in bar:
        t0 = time.perf_counter()
        try:
            result, _ = _fit_one(job, plan, args, say)
            outcomes.append(Outcome(job, result, None, time.perf_counter() - t0))
        except CLIError as err:
            bar.write(f"microfit: error: {printable(err)} (skipped)", file=sys.stderr)
            outcomes.append(Outcome(job, None, str(err), time.perf_counter() - t0))
    bar.close()
    if not args.quiet:
        print(_summary_table(outcomes))
        ok = sum(o.result is not None for o in outcomes)
        print(f"fitted {ok} of {len(outcomes)} tables ({_end_to_end()})")
    if any(o.result is None for o in outcomes):
        return 2
    return 0 if all(o.result.converged for o in outcomes) else 1


def _end_to_end():
    """The closing time line: everything this run did (fits, files, the figure) included."""
    elapsed = since_start()
    return f"{elapsed.seconds:.2f} s end to end, from {elapsed.since}"


def _run_one(plan, args):
    """One table, ``-o``: its errors are the run's (exit 2), its summary is printed."""
    quiet = args.quiet

    def say(line):
        if not quiet:
            print(printable(line), file=sys.stderr)

    job = plan.jobs[0]
    result, post = _fit_one(job, plan, args, say)
    if not quiet:
        print("\n".join(printable(line) for line in result.summary().splitlines()))
        print(f"wrote {printable(job.output.path)}")
        if plan.plot is not None:
            print(f"wrote {printable(plan.plot.path)}")
        print(_end_to_end())
    ok = result.converged and (post is None or post.converged)
    return 0 if ok else 1


def add_parser(sub):
    """Register ``microfit fit`` on the subparsers ``sub``."""
    from ..choices import CONVENTIONS, FRESNELS, LOSSES, MASKINGS, NDFS, SOLVERS

    p = sub.add_parser(
        "fit",
        help="fit a model to measurement tables and write the JSON results",
        description="Fit a microfacet BRDF model to DATA (measurement CSVs, see the README's "
        "schema table, or MERL .binary files) and write parameters, standard errors and "
        "diagnostics as microfit.fit/1 JSON: one table with -o, any number with --out-dir "
        "(one JSON per table, written as soon as its fit ends, a summary table at the end). "
        "Every option is checked before any work starts.",
        epilog=STATUS + "\n" + EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("data", nargs="+",
                   help="measurement CSV or MERL .binary file(s), directories, or patterns")
    p.add_argument("-o", "--output", action=Once, help="output JSON path (one table)")
    p.add_argument("--out-dir", action=Once, metavar="DIR",
                   help="write DIR/<table name>.json for each table (created if missing)")
    p.add_argument("--ndf", choices=NDFS, default="ggx")
    p.add_argument("--anisotropic", action="store_true", help="fit alpha_x, alpha_y, rotation")
    p.add_argument("--masking", choices=MASKINGS, default="smith-correlated")
    p.add_argument("--fresnel", choices=FRESNELS, default="schlick")
    p.add_argument("--diffuse", action="store_true", help="add a Lambertian lobe")
    p.add_argument("--multiscatter", action="store_true", help="Kulla-Conty compensation")
    p.add_argument("--roughness-convention", choices=CONVENTIONS, default="squared",
                   help="perceptual roughness convention (alpha = r^2 or r); default squared")
    p.add_argument("--loss", choices=LOSSES, default="log")
    p.add_argument("--solver", choices=SOLVERS, default="lm")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--fix", action="append", metavar="NAME=VALUE",
                   help="hold a parameter fixed (repeatable, once per parameter), e.g. "
                   "f0=0.04, f0=0.9,0.6,0.5 (per channel), rotation=0 (radians) or "
                   "roughness=0.3 (perceptual)")
    p.add_argument("--drop-invalid", action="store_true",
                   help="drop invalid rows (NaN, negative, below the horizon) instead of failing")
    p.add_argument("--seed", type=integer_option(0, SEED_MAX), default=0,
                   help=f"random seed, 0 to {SEED_MAX} (default 0)")
    p.add_argument("--posterior", action="store_true", help="also sample the posterior (emcee)")
    p.add_argument("--walkers", type=integer_option(2), action=Once,
                   help="MCMC walkers (with --posterior; default 32)")
    p.add_argument("--steps", type=integer_option(1), action=Once,
                   help="MCMC steps (with --posterior; default 5000)")
    p.add_argument("--chain", action=Once, metavar="CHAIN.npz",
                   help="save the MCMC chain here, or resume it (with --posterior)")
    p.add_argument("--plot", action=Once, metavar="FIG.png",
                   help="write a figure of data and fit (one table)")
    p.add_argument("-f", "--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)
