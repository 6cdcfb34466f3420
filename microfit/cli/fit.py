"""``microfit fit DATA.csv -o FIT.json``: fit a microfacet model to a measurement table and
write the ``microfit.fit/1`` JSON. Bad input exits with status 2 and a one-line message.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ._common import CLIError, enable_compilation_cache, load_table, parse_fix

EXAMPLES = """\
examples:
  microfit fit examples/data/gold_goniometer.csv -o gold.json
  microfit fit scan.csv -o fit.json --anisotropic --diffuse
  microfit fit plastic.csv -o fit.json --diffuse --fix f0=0.04
  microfit fit brushed.csv -o fit.json --anisotropic --fix rotation=0 --loss robust
  microfit fit metal.binary -o fit.json --fresnel conductor       (a MERL .binary file)
"""


def run(args):
    """``microfit fit``: returns the exit status."""
    out = Path(args.output)
    if out.is_dir():
        raise CLIError(f"{out}: is a directory (give the output JSON file's path)")
    if out.exists() and not args.force:
        raise CLIError(f"{out}: already exists (use --force to overwrite)")
    if not out.parent.exists():
        raise CLIError(f"{out}: directory {out.parent} does not exist")
    if args.plot and Path(args.plot).exists() and not args.force:
        raise CLIError(f"{args.plot}: already exists (use --force to overwrite)")
    t0 = time.perf_counter()
    enable_compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    import warnings

    from .. import Model, fit
    from ..data import MeasurementError

    try:
        model = Model(
            ndf=args.ndf,
            anisotropic=args.anisotropic,
            masking=args.masking,
            fresnel=args.fresnel,
            diffuse=args.diffuse,
            multiscatter=args.multiscatter,
            roughness_convention=args.roughness_convention,
        )
    except ValueError as err:
        raise CLIError(str(err))
    fixed = parse_fix(args.fix, model)
    # Reader warnings (rows dropped with --drop-invalid) are printed as one line each, not
    # in Python's two-line warning format, and not at all with --quiet.
    with warnings.catch_warnings(record=True) as load_warnings:
        warnings.simplefilter("always")
        try:
            table = load_table(args.data, args.drop_invalid)
        except MeasurementError as err:
            raise CLIError(str(err))
        except OSError as err:
            raise CLIError(f"{args.data}: {err.strerror or err}")
    if not args.quiet:
        for warning in load_warnings:
            print(f"warning: {warning.message}", file=sys.stderr)
        if table.n_dropped and not load_warnings:
            print(f"dropped {table.n_dropped} invalid rows of {args.data}", file=sys.stderr)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = fit(table, model, loss=args.loss, fix=fixed, solver=args.solver,
                         dtype=args.dtype, seed=args.seed)
        except ValueError as err:
            raise CLIError(str(err))
    post = None
    if args.posterior:
        from ..fitting.posterior import sample_posterior

        with warnings.catch_warnings(record=True) as post_warnings:
            warnings.simplefilter("always")
            try:
                post = sample_posterior(table, model, fit_result=result, walkers=args.walkers,
                                        steps=args.steps, seed=args.seed,
                                        progress=not args.quiet, chain_path=args.chain)
            except ValueError as err:
                raise CLIError(str(err))
        caught.extend(post_warnings)
        result.posterior = post.summary
        result.diagnostics["posterior"] = post.diagnostics
    result.diagnostics["end_to_end_s"] = time.perf_counter() - t0
    try:
        result.to_json(out, force=args.force)
    except (FileExistsError, FileNotFoundError) as err:
        raise CLIError(str(err))
    except OSError as err:
        raise CLIError(f"{out}: cannot write ({err.strerror or err})")
    if args.plot:
        from ..plot import fit_figure

        fit_figure(result, table, path=args.plot, force=args.force, posterior=post)
    if not args.quiet:
        print(result.summary())
        print(f"wrote {out} ({time.perf_counter() - t0:.2f} s end to end)")
    if not args.quiet:
        for warning in caught:
            print(f"warning: {warning.message}", file=sys.stderr)
    ok = result.converged and (post is None or post.converged)
    return 0 if ok else 1


def add_parser(sub):
    """Register ``microfit fit`` on the subparsers ``sub``."""
    from ..fitting import LOSSES, SOLVERS
    from ..fresnel import FRESNELS
    from ..masking import MASKINGS
    from ..ndf import NDFS
    from ..roughness import CONVENTIONS

    p = sub.add_parser(
        "fit",
        help="fit a model to a measurement table and write the JSON result",
        description="Fit a microfacet BRDF model to DATA (a measurement CSV, see the README's "
        "schema table, or a MERL .binary file) and write parameters, standard errors and "
        "diagnostics as microfit.fit/1 JSON. Exit status: 0 converged, 1 not converged "
        "(results still written), 2 bad input.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("data", help="measurement CSV (or MERL .binary)")
    p.add_argument("-o", "--output", required=True, help="output JSON path")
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
                   help="hold a parameter fixed (repeatable), e.g. f0=0.04 or rotation=0")
    p.add_argument("--drop-invalid", action="store_true",
                   help="drop invalid rows (NaN, negative, below the horizon) instead of failing")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--posterior", action="store_true", help="also sample the posterior (emcee)")
    p.add_argument("--walkers", type=int, default=32)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--chain", help="save/resume the MCMC chain here (.npz)")
    p.add_argument("--plot", metavar="FIG.png", help="write a figure of data and fit")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)
