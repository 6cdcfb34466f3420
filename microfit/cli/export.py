"""``microfit export FIT.json --to gltf|openpbr|mitsuba|blender [-o OUT] [--refit DATA.csv]``:
write a renderer's material from a fit, its standard errors (``OUT.uncertainty.json``) and a
fidelity statement. ``microfit export MAPS_DIR|maps.json --to gltf [-o OUT.glb]``: a
``microfit fit-maps`` folder as a textured glTF quad (:mod:`microfit.export.gltf_maps`). An
unsupported combination (Beckmann to glTF without ``--refit``, maps to another target) or an
existing output without ``--force`` exits with status 2 and one line, writing nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._common import CLIError, printable
from ._paths import check_input, guarded

EXAMPLES = """\
examples:
  microfit export gold_fit.json --to gltf -o gold.gltf
  microfit export brushed.json --to mitsuba -o brushed.xml
  microfit export fit.json --to openpbr --refit examples/data/gold_goniometer.csv -f
  microfit export maps/ --to gltf -o material.glb
"""


def _is_maps(source):
    from ..export.gltf_maps import is_maps

    return is_maps(source)


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``microfit export`` (every
    target's sidecars and ``OUT.uncertainty.json`` included); nothing is written."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..export import export_files
    from ..export.gltf_maps import MapsExportError, export_maps_files

    if _is_maps(args.fit):
        try:
            with guarded():
                return export_maps_files(args.fit, args.output, force=args.force)
        except MapsExportError as err:
            raise CLIError(str(err)) from None
    check_input("", args.fit, what="a fit JSON")
    if args.refit is not None:
        check_input("--refit", args.refit, what="a measurement file")
    try:
        with guarded():
            return export_files(args.fit, args.to, args.output, refit=args.refit,
                                force=args.force)
    except ValueError as err:  # a fit JSON that is not microfit.fit/1
        raise CLIError(str(err)) from None


def _print(text):
    print("\n".join(printable(line) for line in text.splitlines()))


def run(args):
    """``microfit export``: returns the exit status."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..data import MeasurementError
    from ..export import UnsupportedExport, export

    if _is_maps(args.fit):
        return _run_maps(args)
    file_plan(args)
    try:
        with guarded():
            result = export(args.fit, args.to, args.output, refit=args.refit, force=args.force)
    except UnsupportedExport as err:
        raise CLIError(str(err))
    except MeasurementError as err:
        raise CLIError(str(err))
    except (FileExistsError, FileNotFoundError, IsADirectoryError) as err:
        raise CLIError(str(err))
    except ValueError as err:  # a fit JSON that is not microfit.fit/1
        raise CLIError(str(err))
    for line in result.warnings:
        print(f"warning: {line}", file=sys.stderr)
    if not args.quiet:
        _print(result.summary())
    return 0


def _run_maps(args):
    """A maps folder (or its ``maps.json``) to a textured glTF."""
    from ..export import UnsupportedExport
    from ..export.gltf_maps import MapsExportError, export_maps

    if args.to != "gltf":
        raise CLIError(f"--to {args.to}: a maps folder exports to glTF only (--to gltf)")
    if args.refit is not None:
        raise CLIError(f"--refit {args.refit}: not available for a maps folder ({args.fit})")
    if args.output is not None and Path(args.output).suffix.lower() not in (".glb", ".gltf"):
        raise CLIError(f"-o {args.output}: a glTF name ends in .glb or .gltf")
    file_plan(args)
    try:
        with guarded():
            result = export_maps(args.fit, args.output, force=args.force)
    except (MapsExportError, UnsupportedExport) as err:
        raise CLIError(str(err))
    except OSError as err:  # the writer's: exists, no such folder, a folder or special file
        raise CLIError(str(err))
    if not args.quiet:
        _print(result.summary())
    return 0


def add_parser(sub):
    """Register ``microfit export`` on the subparsers ``sub``."""
    from ..choices import EXPORT_TARGETS as TARGETS

    p = sub.add_parser(
        "export",
        help="write a fit as a glTF / OpenPBR (MaterialX) / Mitsuba 3 / Blender material",
        description="Convert a microfit.fit/1 JSON to a renderer's material, with the standard "
        "error of every exported value (delta method) in OUT.uncertainty.json and the "
        "fidelity of the target's BRDF to the fit and the data; or a microfit fit-maps folder "
        "to a glTF quad with the maps as 8-bit textures (the quantisation error stated in the "
        "material's extras). Exit status 2 for bad input or a fit the target cannot represent.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("fit", help="fit JSON (microfit.fit/1), or a microfit fit-maps folder / its "
                   "maps.json (glTF only: a textured quad)")
    p.add_argument("--to", required=True, choices=tuple(TARGETS), help="target")
    p.add_argument("-o", "--output",
                   help="output path (default: beside FIT, its name with .gltf/.mtlx/.xml/.py, a maps "
                   "folder's name with .glb; for glTF a .glb name writes the binary container)")
    p.add_argument("--refit", metavar="DATA.csv",
                   help="fit the target's own model to these data and export that")
    p.add_argument("-f", "--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)
