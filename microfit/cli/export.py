"""``microfit export FIT.json --to gltf|openpbr|mitsuba|blender [-o OUT] [--refit DATA.csv]``:
write a renderer's material from a fit, its standard errors (``OUT.uncertainty.json``) and a
fidelity statement. An unsupported combination (Beckmann to glTF without ``--refit``) or an
existing output without ``--force`` exits with status 2 and one line.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import CLIError

EXAMPLES = """\
examples:
  microfit export gold_fit.json --to gltf -o gold.gltf
  microfit export brushed.json --to mitsuba -o brushed.xml
  microfit export fit.json --to openpbr --refit examples/data/gold_goniometer.csv -f
"""


def run(args):
    """``microfit export``: returns the exit status."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..data import MeasurementError
    from ..export import UnsupportedExport, export

    if not Path(args.fit).is_file():
        raise CLIError(f"{args.fit}: no such file")
    if args.refit is not None and not Path(args.refit).is_file():
        raise CLIError(f"--refit {args.refit}: no such file")
    try:
        result = export(args.fit, args.to, args.output, refit=args.refit, force=args.force)
    except UnsupportedExport as err:
        raise CLIError(str(err))
    except MeasurementError as err:
        raise CLIError(str(err))
    except (FileExistsError, FileNotFoundError, IsADirectoryError) as err:
        raise CLIError(str(err))
    except ValueError as err:  # a fit JSON that is not microfit.fit/1
        raise CLIError(str(err))
    if not args.quiet:
        print(result.summary())
    return 0


def add_parser(sub):
    """Register ``microfit export`` on the subparsers ``sub``."""
    from ..export import TARGETS

    p = sub.add_parser(
        "export",
        help="write a fit as a glTF / OpenPBR (MaterialX) / Mitsuba 3 / Blender material",
        description="Convert a microfit.fit/1 JSON to a renderer's material, with the standard "
        "error of every exported value (delta method) in OUT.uncertainty.json and the "
        "fidelity of the target's BRDF to the fit and the data. Exit status 2 for bad input "
        "or a fit the target cannot represent.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("fit", help="fit JSON (microfit.fit/1)")
    p.add_argument("--to", required=True, choices=tuple(TARGETS), help="target")
    p.add_argument("-o", "--output",
                   help="output path (default: FIT's name with .gltf/.mtlx/.xml/.py; for glTF "
                   "a .glb name writes the binary container)")
    p.add_argument("--refit", metavar="DATA.csv",
                   help="fit the target's own model to these data and export that")
    p.add_argument("-f", "--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)
