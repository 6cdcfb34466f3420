"""Numerical stress test of the models, samplers, albedo table and fits: ``microfit stress``.

Every check runs over a grid of extreme inputs and *counts*: non-finite values (NaN/Inf) in
BRDF values, in forward (``jax.jacfwd``) and reverse (``jax.grad``) derivatives with respect
to every parameter and both directions, in sampled directions and pdfs, in the interpolated
directional albedo and its gradients; and fits that claim convergence but are wrong. The bar
is zero in every count. Each failure keeps one reproduction (configuration, dtype, inputs).

The grid
--------
- roughness ``alpha`` = 0 (exactly), 1e-4, 1e-3, 1e-2, 0.1, 0.5, 1; anisotropic pairs with
  ratios 1, 10 and 100 along either axis, rotations 0, 0.3, pi/2 and -pi/2;
- polar angles 0 ... 89.99 degrees (and 90, 90.01: at and below the horizon, where the
  BRDF must be exactly 0), several azimuths, every ordered ``(wi, wo)`` pair (so mirror
  and backscatter configurations are included);
- ``F0`` = 0, 0.04, 0.5 and 1; float32 and float64.

float32 against float64
-----------------------
The float64 reference is evaluated on the *float32-rounded* inputs (directions and
parameters), so the reported relative error is the error of the float32 arithmetic, not of
rounding the inputs. Values whose float64 magnitude is below ``1e-30`` (underflow in
float32) are excluded from the relative error and counted separately.

"Claims convergence but is wrong"
---------------------------------
A fit with ``diagnostics.converged == True`` is *falsely converged* when any of:

1. a free parameter entry is further from the truth than ``FALSE_SE`` (5) standard errors
   and further than ``ABS_FLOOR`` (absolute, to tolerate a standard error of ~0), with
   rotation compared modulo pi and anisotropic truths in the representative the fit reports
   (``alpha_x >= alpha_y``);
2. a free entry not on a bound has a non-finite or zero standard error;
3. the residual is far above the noise: with the log loss on log-normal noise of known
   ``sigma``, ``chi2 = rms^2 n_res / sigma^2`` above the ``1 - 1e-6`` quantile of the
   chi-square distribution with ``n_res - P`` degrees of freedom (Wilson-Hilferty);
4. an entry on a bound whose truth is more than ``BOUND_TOL`` away from that value.

A fit that reports ``converged == False`` is honest, whatever its error; it is counted
("honest non-convergence"), not failed. A fit that raises is counted as an error.

Run ``microfit stress --quick`` or ``microfit stress -o benchmarks/results/stress.md`` (the
full grid); the run times measured on a 2-core machine are in the command's help. Exit status
0 when every count is zero, 1 when any is not, 2 on bad use (one line on stderr).

Modules: :mod:`._grid` (the inputs and the bookkeeping), :mod:`._checks` (values,
derivatives, samplers, albedo table), :mod:`._fits` (fits and the judge), :mod:`._report`.
"""


from __future__ import annotations

import json
import platform
import sys
import time

from microfit.cli import Parser
from microfit.io.atomic import atomic_write, check_target

from ..progress import Progress
from ._checks import stress_eval, stress_lut, stress_sampling
from ._fits import canonical_truth as canonical_truth
from ._fits import fit_cases, stress_fit
from ._fits import judge_fit as judge_fit
from ._fits import truth_table as truth_table
from ._grid import FALSE_SE as FALSE_SE
from ._grid import Counter, config_name, eval_configs, sampler_cases
from ._report import format_report as format_report
from ._report import jsonable as jsonable

__all__ = ["SECTIONS", "FALSE_SE", "run_stress", "main", "add_arguments", "format_report",
           "judge_fit", "truth_table", "canonical_truth", "jsonable"]

#: The parts of the stress test, in the order they run.
SECTIONS = ("eval", "sampling", "lut", "fit")


def run_stress(quick=False, sections=SECTIONS, seed=0, progress=None):
    """Run the stress grid; returns the report dict (see :func:`format_report`).

    ``progress`` is a :class:`microfit.tools.progress.Progress` over
    :func:`count_tasks` tasks (default: none shown).
    """
    import jax

    progress = progress or Progress(0, "stress", quiet=True)
    t_start = time.perf_counter()
    counter = Counter()
    rel, fit_rows, notes, timings = [], [], [], {}
    if "eval" in sections:
        t0 = time.perf_counter()
        for model in eval_configs(quick):
            with progress.task(f"eval {config_name(model)}"):
                stress_eval(model, quick, counter, rel)
        timings["eval"] = time.perf_counter() - t0
    if "sampling" in sections:
        t0 = time.perf_counter()
        for model, s in sampler_cases(quick):
            with progress.task(f"sampling {config_name(model)} {s}"):
                stress_sampling(model, s, quick, counter, rel)
        timings["sampling"] = time.perf_counter() - t0
    if "lut" in sections:
        t0 = time.perf_counter()
        with progress.task("albedo LUT"):
            stress_lut(quick, counter, rel)
        timings["lut"] = time.perf_counter() - t0
    if "fit" in sections:
        t0 = time.perf_counter()
        stress_fit(quick, counter, fit_rows, seed, progress)
        timings["fit"] = time.perf_counter() - t0
    nonfinite = {k: v for k, v in counter.failed.items()
                 if not k.endswith("wrong") and "below horizon" not in k
                 and "< 0" not in k and "!=" not in k and "outside" not in k and "raised" not in k}
    false_conv = counter.failed.get("fit: converged=True but wrong", 0)
    report = {
        "quick": bool(quick),
        "seed": seed,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "wall_s": time.perf_counter() - t_start,
        "timings_s": timings,
        "checked": counter.checked,
        "failed": counter.failed,
        "examples": counter.examples,
        "nan_inf": int(sum(nonfinite.values())),
        "false_converged": int(false_conv),
        "other_failures": int(counter.total_failed() - sum(nonfinite.values()) - false_conv),
        "honest_nonconverged": sum(1 for r in fit_rows if r.get("converged") is False),
        "fits": fit_rows,
        "float32_vs_float64": rel,
        "worst_rel_f32": max([r["worst_rel_value"] for r in rel], default=0.0),
        "notes": notes,
    }
    report["passed"] = counter.total_failed() == 0
    return report


def count_tasks(quick, sections):
    """The number of progress steps of :func:`run_stress`."""
    return ((len(eval_configs(quick)) if "eval" in sections else 0)
            + (len(sampler_cases(quick)) if "sampling" in sections else 0)
            + ("lut" in sections) + (len(fit_cases(quick)) if "fit" in sections else 0))


#: Run times of ``microfit stress``, measured on this project's 2-core CPU machine: the quick
#: grid took 56 s of CPU time (290 s of wall time while the machine was shared by eight
#: sessions), the full grid about 150 s on the idle machine (BENCHMARKS.md).
QUICK_TIME = "about 1 min of CPU time on a 2-core machine, longer when it is busy"
FULL_TIME = "about 2.5 min"


def add_arguments(parser):
    """Add the ``microfit stress`` options to an argparse parser."""
    parser.add_argument("--quick", action="store_true",
                        help=f"a small grid, as benchmarks/check_stress.py asserts it "
                             f"({QUICK_TIME}; the full grid takes {FULL_TIME} on the idle "
                             "machine)")
    parser.add_argument("-o", "--output", metavar="REPORT.md",
                        help="write the Markdown report here (default: print it)")
    parser.add_argument("--json", metavar="REPORT.json", help="also write the report as JSON")
    parser.add_argument("--sections", default=",".join(SECTIONS),
                        help=f"comma-separated subset of {','.join(SECTIONS)}")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fit tables")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bar and no summary line on stderr")
    return parser


def main(argv=None) -> int:
    """``microfit stress``: exit status 0 when every count is zero, 1 otherwise, 2 on bad use."""
    parser = add_arguments(Parser(
        prog="microfit stress",
        description="Numerical stress test: NaN/Inf, false convergence, float32 error."))
    args = parser.parse_args(argv)
    sections = tuple(s.strip() for s in args.sections.split(",") if s.strip())
    unknown = set(sections) - set(SECTIONS)
    if unknown or not sections:
        parser.error(f"--sections: unknown section(s) {', '.join(sorted(unknown)) or '(none)'}"
                     f"; choose from {','.join(SECTIONS)}")
    outputs = [p for p in (args.output, args.json) if p]
    try:
        for path in outputs:  # refuse before the work, not after it
            check_target(path, force=args.force)
    except OSError as exc:
        print(f"microfit stress: error: {exc}", file=sys.stderr)
        return 2
    with Progress(count_tasks(args.quick, sections), "stress", quiet=args.quiet) as progress:
        report = run_stress(args.quick, sections, args.seed, progress)
    command = "microfit stress " + " ".join(sys.argv[1:] if argv is None else argv)
    text = format_report(report, command.strip())
    try:
        if args.output:
            atomic_write(args.output, text, force=args.force)
        else:
            print(text)
        if args.json:
            atomic_write(args.json, json.dumps(report, indent=1, default=jsonable) + "\n",
                         force=args.force)
    except OSError as exc:
        print(f"microfit stress: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"microfit stress: NaN/Inf {report['nan_inf']}, false converged "
              f"{report['false_converged']}, other {report['other_failures']}, worst f32 rel. "
              f"error {report['worst_rel_f32']:.3g} ({report['wall_s']:.1f} s)",
              file=sys.stderr)
    return 0 if report["passed"] else 1
