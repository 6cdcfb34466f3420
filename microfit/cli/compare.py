"""``microfit compare DATA.csv [--models ...] [-o COMPARE.json]``: fit a set of model variants
to one table, rank them by BIC (with AIC and a Laplace evidence) and print the table with a
one-line verdict (:mod:`microfit.comparison`).
"""

from __future__ import annotations

import argparse
import sys
import warnings

from ._common import (CLIError, Once, enable_compilation_cache, load_table, parse_fix,
                      printable)

EXAMPLES = """\
examples:
  microfit compare examples/data/brushed_aluminium_goniometer.csv
  microfit compare scan.csv --models ggx,beckmann,ggx-aniso -o compare.json
  microfit compare metal.csv --fresnel schlick,conductor        (16 variants)
  microfit compare plastic.csv --fix f0=0.04 -q -o compare.json

Variants are named NDF[-aniso][+diffuse][/FRESNEL]; the default set is GGX and Beckmann x
isotropic and anisotropic x without and with a diffuse lobe (8 fits). Measured on a loaded
2-core machine with 1,000-row tables: the first run compiles each variant (20-70 s each;
the persistent cache keeps them for later runs), then the 8 fits take about 1 s together.
"""


def _variants(args):
    from ..comparison import default_variants, parse_variant, variant_name

    options = dict(masking=args.masking, roughness_convention=args.roughness_convention)
    fresnels = [f.strip() for f in (args.fresnel or "schlick").split(",") if f.strip()]
    try:
        if args.models:
            models = []
            for item in args.models:
                for text in item.split(","):
                    if text.strip():
                        model = parse_variant(text, **options)
                        models += [model] if "/" in text or not args.fresnel else [
                            parse_variant(f"{text.strip()}/{f}", **options) for f in fresnels]
        else:
            models = default_variants(tuple(fresnels), **options)
    except ValueError as err:
        raise CLIError(f"--models/--fresnel: {err}") from None
    variants = {}
    for model in models:
        name = variant_name(model)
        if name in variants:
            raise CLIError(f"--models: variant {name!r} given twice")
        variants[name] = model
    return variants


def _fixes(items, variants):
    """``--fix`` per variant: each item applies to the variants that have that parameter."""
    per_variant = {name: [] for name in variants}
    for item in items or ():
        key = item.partition("=")[0].strip()
        users = []
        for name, model in variants.items():
            names = set(model.param_names) | set(model.optional_param_names)
            names |= {"roughness"} if "alpha" in names else set()
            names |= {"roughness_x", "roughness_y"} if "alpha_x" in names else set()
            if key in names:
                users.append(name)
        if not users:
            raise CLIError(f"--fix {item!r}: no compared variant has a parameter {key!r}")
        for name in users:
            per_variant[name].append(item)
    return {name: parse_fix(items, variants[name]) for name, items in per_variant.items()}


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``microfit compare``: one table
    in, ``-o`` (if given) out; nothing is read or written."""
    from ._paths import Input, check_output, expand_inputs, plan_files

    inputs = expand_inputs([args.data])
    if len(inputs) != 1:
        raise CLIError(f"{args.data}: compare takes one table, found {len(inputs)} files")
    outputs = [check_output("-o", args.output, force=args.force)] if args.output else []
    return plan_files([Input("", inputs[0], "a measurement file")], outputs)


def run(args):
    """``microfit compare``: the exit status (0: best fit converged, 1: not, 2: bad input)."""
    files = file_plan(args)
    inputs = [item.path for item in files.inputs]
    variants = _variants(args)
    fixes = _fixes(args.fix, variants)

    enable_compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..comparison import compare, rank
    from ..data import MeasurementError

    with warnings.catch_warnings(record=True) as load_warnings:
        warnings.simplefilter("always")
        try:
            table = load_table(inputs[0], args.drop_invalid)
        except MeasurementError as err:
            raise CLIError(str(err)) from None
    if not args.quiet:
        for warning in load_warnings:
            print(f"warning: {warning.message}", file=sys.stderr)

    progress = not args.quiet and sys.stderr.isatty()
    ranked, failed = [], []
    # One compare() per distinct --fix set keeps the ranking shared (same table, same loss).
    groups = {}
    for name, fixed in fixes.items():
        groups.setdefault(repr(sorted(fixed.items())), (fixed, {}))[1][name] = variants[name]
    for fixed, models in groups.values():
        try:
            part = compare(table, models, loss=args.loss, fix=fixed or None, seed=args.seed,
                           progress=progress)
        except ValueError as err:
            raise CLIError(str(err)) from None
        ranked += part.ranking
        failed += part.failed
    result = rank(ranked, failed, table)
    if not args.quiet:
        print(result.table())
    if args.output:
        from ..io.atomic import atomic_write
        from ..io.fit_json import fit_document_text
        from ..io.guard import write_outputs

        try:
            with write_outputs(files):
                atomic_write(files.outputs[0].path, fit_document_text(result.to_dict()),
                             force=args.force)
        except OSError as err:
            raise CLIError(str(err)) from None
        if not args.quiet:
            print(f"wrote {printable(args.output)}")
    return 0 if result.ranking and result.best.result.converged else 1


def add_parser(sub):
    """Register ``microfit compare`` on the subparsers ``sub``."""
    from ..choices import CONVENTIONS, LOSSES, MASKINGS

    p = sub.add_parser(
        "compare",
        help="fit several model variants to one table and rank them (BIC, AIC, evidence)",
        description="Fit model variants (default: GGX and Beckmann x isotropic and "
        "anisotropic x with and without a diffuse lobe) to DATA, rank them by BIC (AIC and a "
        "Laplace-approximation evidence beside it) and print the table with delta-BIC and a "
        "verdict. Exit status: 0 the best variant's fit converged, 1 it did not, 2 bad input.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("data", help="measurement CSV (or MERL .binary)")
    p.add_argument("-o", "--output", action=Once, metavar="COMPARE.json",
                   help="write the ranking (microfit.compare/1 JSON: each variant's model, "
                   "bic, aic, delta_bic and its fit)")
    p.add_argument("--models", action="append", metavar="LIST",
                   help="comma-separated variants NDF[-aniso][+diffuse][/FRESNEL], e.g. "
                   "ggx,beckmann-aniso+diffuse (repeatable)")
    p.add_argument("--fresnel", action=Once, metavar="LIST",
                   help="Fresnel variants to cross with the models, e.g. schlick,conductor "
                   "(default: schlick)")
    p.add_argument("--masking", choices=MASKINGS, default="smith-correlated")
    p.add_argument("--roughness-convention", choices=CONVENTIONS, default="squared")
    p.add_argument("--loss", choices=LOSSES, default="log")
    p.add_argument("--fix", action="append", metavar="NAME=VALUE",
                   help="hold a parameter fixed in every variant that has it (repeatable)")
    p.add_argument("--drop-invalid", action="store_true",
                   help="drop invalid rows (NaN, negative, below the horizon) instead of failing")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-f", "--force", action="store_true", help="overwrite an existing -o")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print nothing but errors (no table, no progress bar)")
    p.set_defaults(func=run)
