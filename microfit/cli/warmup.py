"""``microfit warmup [model flags | --all]``: fill the compilation cache before the first fit.

For installs, CI images and cluster nodes: each configuration is fitted once to a synthetic
table of each row count asked for (noise-free values of the model at typical parameters on
random directions; by default one table of two row chunks, whose fit runs every program a
table of any row count needs: the fitting programs take rows in fixed chunks), which
leaves its compiled programs in the persistent cache (``$MICROFIT_CACHE_DIR``), so the first
real ``microfit fit`` of that configuration does not compile them.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

from ._common import CLIError, enable_compilation_cache, integer_option

#: Fits warmed side by side (2, or 1 on a one-core machine), as ``microfit compare`` does.
_THREADS = min(2, os.cpu_count() or 1)
#: Typical values of every parameter a configuration may have (linear RGB, radians).
_TYPICAL = {
    "alpha": 0.1,
    "alpha_x": 0.2,
    "alpha_y": 0.05,
    "rotation": 0.3,
    "f0": [0.9, 0.6, 0.5],
    "diffuse_albedo": [0.3, 0.2, 0.1],
}
#: Typical complex index of refraction per Fresnel model (gold, and a glass).
_IOR = {"conductor": {"eta": [0.18, 0.42, 1.37], "k": [3.42, 2.35, 1.77]},
        "dielectric": {"eta": [1.5, 1.5, 1.5]}}


class Configuration(NamedTuple):
    """One model configuration to warm, with the fit options that select its programs."""

    ndf: str
    anisotropic: bool
    masking: str
    fresnel: str
    diffuse: bool
    multiscatter: bool

    def label(self):
        flags = [self.ndf, "aniso" if self.anisotropic else "iso", self.masking, self.fresnel]
        flags += ["diffuse"] * self.diffuse + ["multiscatter"] * self.multiscatter
        return " ".join(flags)


def configurations(args):
    """The configurations ``args`` asks for: the flags given, or with ``--all`` every
    NDF x (isotropic, anisotropic) x (specular, + diffuse) with the other flags as given."""
    from ..ndf import NDFS

    if args.all and (args.ndf is not None or args.anisotropic or args.diffuse):
        raise CLIError("--all warms every NDF, isotropic and anisotropic, with and without "
                       "--diffuse: give it without --ndf/--anisotropic/--diffuse")
    if args.all:
        return [Configuration(ndf, aniso, args.masking, args.fresnel, diffuse,
                              args.multiscatter)
                for ndf, aniso, diffuse in itertools.product(NDFS, (False, True),
                                                             (False, True))]
    return [Configuration(args.ndf or "ggx", args.anisotropic, args.masking, args.fresnel, args.diffuse,
                          args.multiscatter)]


#: With an optimistix solver (its loop inside one program per row bucket), tables up to this
#: many rows are covered by default (one fit per row bucket).
DEFAULT_MAX_ROWS = 20000


def default_rows(solver="lm"):
    """The row counts warmed by default. ``"lm"``: one table of two row chunks
    (:data:`~microfit.fitting.CHUNK_ROWS`), whose fit runs the one-chunk solve (the coarse
    stage), the grid, the chunk loop and the chunked residuals, so that a fit of any other row
    count compiles nothing. The optimistix solvers: one row count per row bucket up to
    :data:`DEFAULT_MAX_ROWS`."""
    from ..fitting import CHUNK_ROWS, bucket_size

    if solver == "lm":
        return [2 * CHUNK_ROWS]
    rows = [bucket_size(1)]
    while rows[-1] < DEFAULT_MAX_ROWS:
        rows.append(bucket_size(rows[-1] + 1))
    return rows


def synthetic_table(model, rows, seed=0):
    """A noise-free table of ``model`` at typical parameters on ``rows`` random directions."""
    import numpy as np

    from ..data import MeasurementTable

    rng = np.random.default_rng(seed)

    def hemisphere(n):  # cosine-weighted, kept away from the horizon
        u1, u2 = rng.uniform(0.0, 0.98, n), rng.uniform(0.0, 2 * np.pi, n)
        r = np.sqrt(u1)
        return np.stack([r * np.cos(u2), r * np.sin(u2), np.sqrt(1.0 - u1)], axis=1)

    wi, wo = hemisphere(rows), hemisphere(rows)
    values = {**_TYPICAL, **_IOR.get(model.fresnel, {})}
    params = model.params(**{n: values[n] for n in model.param_names})
    brdf = np.asarray(model.eval(params, wi, wo))
    return MeasurementTable.from_arrays(wi, wo, np.maximum(brdf, 1e-12))


def file_plan(args):
    """The :class:`~microfit.io.guard.FilePlan` of ``microfit warmup``: no file read or
    written (its programs go to the executable cache, which checks its own entries)."""
    from ..io.guard import FilePlan

    return FilePlan()


def run(args):
    """``microfit warmup``: returns the exit status (0, or 2 for bad options)."""
    from .. import Model

    configs = configurations(args)
    models = []
    for config in configs:
        try:
            models.append(Model(**config._asdict()))
        except ValueError as err:
            raise CLIError(str(err)) from None
    cache = enable_compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    import warnings

    from tqdm import tqdm

    from .. import fit
    from ..cache import COMPILE_STATS

    rows = args.rows or default_rows(args.solver)
    work = list(itertools.product(zip(configs, models), rows))
    t0 = time.perf_counter()
    before = COMPILE_STATS["count"]
    bar = tqdm(total=len(work), unit="fit", file=sys.stderr, dynamic_ncols=True,
               disable=args.quiet or not sys.stderr.isatty())

    def warm(item):
        (config, model), n = item
        with jax.enable_x64(True):  # (a thread starts with JAX's defaults)
            fit(synthetic_table(model, n), model, loss=args.loss, solver=args.solver,
                dtype=args.dtype)
        return f"{config.label()}, {n} rows"

    # Configurations compile side by side (XLA compiles outside Python's lock); the filters
    # are set once, outside the threads (warnings.catch_warnings is not thread-safe).
    with warnings.catch_warnings(), ThreadPoolExecutor(_THREADS) as pool:
        warnings.simplefilter("ignore")
        for label in pool.map(warm, work):
            bar.set_description(label)
            bar.update(1)
    bar.close()
    if not args.quiet:
        print(f"warmed {len(configs)} configuration{'s' * (len(configs) != 1)} x "
              f"{len(rows)} row count{'s' * (len(rows) != 1)}: "
              f"{COMPILE_STATS['count'] - before} programs compiled in "
              f"{time.perf_counter() - t0:.1f} s; cache "
              f"{cache or '(none: refused or not writable, see above)'}")
    return 0


def add_parser(sub):
    """Register ``microfit warmup`` on the subparsers ``sub``."""
    from ..choices import FRESNELS, LOSSES, MASKINGS, NDFS, SOLVERS

    p = sub.add_parser(
        "warmup",
        help="fill the compilation cache for common model configurations",
        description="Fit each asked-for configuration once to a synthetic table of each row "
        "count, so that its compiled programs are in the persistent cache "
        "($MICROFIT_CACHE_DIR) before the first real fit. Exit status 0, 2 bad options.",
        epilog="examples:\n  microfit warmup                      (the default model)\n"
        "  microfit warmup --anisotropic --diffuse\n"
        "  microfit warmup --all --rows 1000 --rows 10000\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--all", action="store_true",
                   help="every NDF x (isotropic, anisotropic) x (specular, + diffuse)")
    p.add_argument("--ndf", choices=NDFS, help="default ggx")
    p.add_argument("--anisotropic", action="store_true")
    p.add_argument("--masking", choices=MASKINGS, default="smith-correlated")
    p.add_argument("--fresnel", choices=FRESNELS, default="schlick")
    p.add_argument("--diffuse", action="store_true")
    p.add_argument("--multiscatter", action="store_true")
    p.add_argument("--loss", choices=LOSSES, default="log")
    p.add_argument("--solver", choices=SOLVERS, default="lm")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--rows", type=integer_option(16, 10**7), action="append",
                   help="row count to warm (repeatable; default: one table that covers "
                   "every row count, or with an optimistix --solver one per row bucket up to "
                   f"{DEFAULT_MAX_ROWS} rows)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run, rows=None)
    return p
