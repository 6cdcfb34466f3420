"""The ``data-synth`` command: synthetic measured-BRDF tables with known ground truth.

Examples
--------
::

    data-synth --material gold --geometry goniometer --samples 2000 \\
        --noise lognormal:sigma=0.05 --seed 1 -o gold.csv
    data-synth --params ndf=ggx alpha=0.2 f0=0.9,0.6,0.5 --geometry random -o custom.csv
    data-synth --material gold --params roughness=0.5 fresnel=conductor -o gold_rough.csv
    data-synth --material brushed-aluminium --geometry merl --geometry-option anisotropic=true \\
        -o brushed.csv
    data-synth --material copper --noise lognormal:sigma=0.02 -o copper.binary   # MERL file
    data-synth --list
    data-synth capture --size 64 -o capture/   # a spatially varying capture (EXR stack)

Bad input ends with a one-line message on stderr and exit status 2; nothing is written.
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["MAX_SAMPLES", "main", "build_parser", "file_plan", "parse_assignments"]

#: Most samples a table may ask for (a larger table is refused, not allocated).
MAX_SAMPLES = 10_000_000


def bounded_int(minimum, maximum):
    """An argparse ``type``: an ASCII integer in ``[minimum, maximum]``."""
    def parse(text):
        try:
            if not text.strip().isascii():
                raise ValueError
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not minimum <= value <= maximum:
            raise argparse.ArgumentTypeError(f"{value} is not in [{minimum}, {maximum}]")
        return value
    return parse

_PRESET_LINES = (
    ("gold", "Au, GGX, alpha 0.09"),
    ("silver", "Ag, GGX, alpha 0.04"),
    ("copper", "Cu, GGX, alpha 0.1225"),
    ("aluminium", "Al, GGX, alpha 0.16"),
    ("chrome", "Cr, GGX, alpha 0.01"),
    ("brushed-aluminium", "Al, anisotropic GGX, alpha 0.36 x 0.0625, rotated 30 deg"),
    ("smooth-plastic", "IOR 1.5, GGX alpha 0.0225 + red Lambertian"),
    ("rough-plastic", "IOR 1.5, GGX alpha 0.36 + blue Lambertian"),
)


def _version():
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("microfit")  # data-synth ships in microfit's distribution
    except PackageNotFoundError:  # pragma: no cover - a source tree not installed
        return "unknown"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage block
        self.exit(2, f"data-synth: error: {message} (see data-synth --help)\n")


def _epilog():
    from .geometries import GEOMETRIES
    from .noise import NOISE_MODELS

    lines = ["subcommand: data-synth capture --size N -o DIR writes a synthetic N x N "
             "spatially varying capture (data-synth capture --help)",
             "material presets (F0 from spectral IOR data; data-synth --list for values):"]
    lines += [f"  {name:<18} {text}" for name, text in _PRESET_LINES]
    lines.append("geometries:")
    lines += [f"  {name:<18} {text}" for name, (_, text) in GEOMETRIES.items()]
    lines.append("noise models (chain with '+', options after ':', e.g. "
                 "lognormal:sigma=0.05+outliers:fraction=0.01):")
    lines += [f"  {name:<18} ML loss: {cls.ml_loss}" for name, cls in NOISE_MODELS.items()]
    lines.append("roughness: perceptual r with alpha = r^2 unless roughness_convention=linear; "
                 "alpha=... gives alpha itself. rotation in radians (rotation_deg in degrees).")
    return "\n".join(lines)


def build_parser():
    """The argument parser (its ``--help`` lists the presets, geometries and noise models)."""
    p = _Parser(
        prog="data-synth",
        description="Write a synthetic measured-BRDF table (CSV in microfit's schema, or a MERL "
        ".binary) and a JSON sidecar holding its ground truth.",
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--material", "-m", help="a material preset (see below)")
    p.add_argument(
        "--params", "-p", nargs="+", action="extend", metavar="KEY=VALUE|JSON",
        help="parameters: key=value items (lists comma-separated: f0=0.9,0.6,0.5), a JSON "
        "object, or @file.json; with --material they override the preset. Keys: model "
        "(ndf, anisotropic, masking, fresnel, diffuse, roughness_convention) and values "
        "(alpha, alpha_x, alpha_y, roughness, roughness_x, roughness_y, rotation, "
        "rotation_deg, f0, f90, eta, k, ior, diffuse_albedo)",
    )
    p.add_argument("--geometry", "-g", default=None,
                   help="measurement geometry (default: goniometer)")
    p.add_argument("--geometry-option", "-G", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="geometry options, e.g. theta_i=0,30,60 sampling=cosine "
                   "anisotropic=true (data-synth --list shows them)")
    p.add_argument("--samples", "-n", type=bounded_int(1, MAX_SAMPLES), default=None,
                   help="target number of samples; grid geometries round it (default: 2000; "
                   f"at most {MAX_SAMPLES})")
    p.add_argument("--min-elevation", type=float, default=None, metavar="DEG",
                   help="minimum elevation of both directions above the horizon, degrees "
                   "(default: 2)")
    p.add_argument("--noise", default=None, metavar="SPEC",
                   help="noise chain, e.g. lognormal:sigma=0.05+gaussian:sigma=1e-3 "
                   "(default: none)")
    p.add_argument("--seed", "-s", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--output", "-o", help="output .csv (or .binary for a MERL file); the "
                   "truth sidecar is written next to it: X.csv -> X.truth.json")
    p.add_argument("--force", "-f", action="store_true", help="overwrite existing outputs")
    p.add_argument("--version", action="version", version=f"data-synth {_version()}")
    p.add_argument("--directions", choices=("angles", "vectors"), default="angles",
                   help="write directions as angles or unit vectors (default: angles)")
    p.add_argument("--units", choices=("deg", "rad"), default="deg",
                   help="angle unit of the CSV (default: deg)")
    p.add_argument("--quantity", choices=("brdf", "brdf_cos"), default="brdf",
                   help="write f, or f cos(theta_i) (default: brdf)")
    p.add_argument("--list", action="store_true",
                   help="print the presets with their parameters, the geometries with their "
                   "options and the noise models, then exit")
    return p


def _parse_value(text):
    t = text.strip()
    low = t.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    if "," in t:
        return [_parse_value(x) for x in t.split(",") if x.strip()]
    try:
        if low.lstrip("+-").isdigit():
            return int(t)
        return float(t)
    except ValueError:
        return t


def parse_assignments(items, what="parameter"):
    """Merge ``key=value`` items, JSON objects and ``@file.json`` references into one dict."""
    out = {}
    for item in items or ():
        item = item.strip()
        if item.startswith("@"):
            try:
                with open(item[1:], encoding="utf-8") as fh:
                    obj = json.load(fh)
            except OSError as exc:
                raise ValueError(f"cannot read {what} file {item[1:]}: {exc.strerror}") from None
            except json.JSONDecodeError as exc:
                raise ValueError(
                    f"{item[1:]}: not valid JSON ({exc.msg}, line {exc.lineno})"
                ) from None
        elif item.startswith("{"):
            try:
                obj = json.loads(item)
            except json.JSONDecodeError as exc:
                raise ValueError(
                    f"--params JSON is not valid: {exc.msg} at column {exc.colno}"
                ) from None
        else:
            key, eq, value = item.partition("=")
            if not eq or not key.strip():
                raise ValueError(f"{what} {item!r} is not key=value")
            obj = {key.strip(): _parse_value(value)}
        if not isinstance(obj, dict):
            raise ValueError(f"{what}s must be a JSON object, got {type(obj).__name__}")
        out.update(obj)
    return out


def _print_list(out):
    from . import geometries, noise, presets

    out.write("material presets (GGX, height-correlated Smith; alpha; F0 linear Rec.709; "
              "roughness convention alpha = r^2):\n")
    for name, cfg, params, desc in presets.describe_presets():
        out.write(f"  {name:<18} {cfg}\n  {'':<18} {params}\n  {'':<18} {desc}\n")
    out.write("geometries (option=default):\n")
    for name, (_, text) in geometries.GEOMETRIES.items():
        opts = ", ".join(f"{k}={v}" for k, v in geometries.geometry_options(name).items())
        out.write(f"  {name:<18} {text}\n  {'':<18} {opts}\n")
    out.write("noise models (option=default):\n")
    for name, cls in noise.NOISE_MODELS.items():
        opts = ", ".join(f"{k}={f.default}" for k, f in cls.__dataclass_fields__.items())
        out.write(f"  {name:<18} {opts}\n  {'':<18} ML loss: {cls.ml_loss}\n")


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``data-synth``: the ``@file.json``
    parameter files in; the table ``-o`` and its truth sidecar out (:mod:`microfit.io.guard`:
    no output an input or the other output, none existing without ``--force``)."""
    from microfit.io import guard

    from .writers import sidecar_path

    inputs = [guard.check_input("--params", item.strip()[1:], what="a JSON file")
              for item in args.params or () if item.strip().startswith("@")]
    if not args.output:
        return guard.check_plan(inputs, [])
    outputs = [guard.check_output("-o", args.output, force=args.force),
               guard.check_output("-o (truth sidecar)", sidecar_path(args.output),
                                  force=args.force)]
    return guard.check_plan(inputs, outputs)


def _run(args, out):
    from microfit.errors import printable
    from microfit.io.guard import write_outputs

    from .generate import generate
    from .writers import sidecar_path

    if args.list:
        _print_list(out)
        return 0
    if not args.output:
        raise ValueError("missing -o/--output")
    files = file_plan(args)
    params = parse_assignments(args.params)
    if not args.material and not params:
        raise ValueError("give --material NAME or --params (data-synth --list shows the presets)")
    options = parse_assignments(args.geometry_option, "geometry option")
    if args.min_elevation is not None:
        options["min_elevation"] = args.min_elevation
    kwargs = dict(noise=args.noise, seed=args.seed)
    if not args.output.endswith(".binary"):
        kwargs.update(geometry=args.geometry or "goniometer",
                      samples=2000 if args.samples is None else args.samples,
                      directions=args.directions, units=args.units, quantity=args.quantity,
                      geometry_options=options)
    else:
        if args.geometry not in (None, "merl"):
            raise ValueError("a .binary output is the full MERL grid: use --geometry merl")
        if (options or args.samples is not None or args.directions != "angles"
                or args.units != "deg" or args.quantity != "brdf"):
            raise ValueError("--samples, geometry options, --directions, --units and "
                             "--quantity do not apply to a MERL .binary output (the full grid)")
    with write_outputs(files):
        sidecar = generate(args.material, params or None, args.output, force=args.force,
                           **kwargs)
    t = sidecar["table"]
    noise_names = "+".join(s["name"] for s in sidecar["noise"]) or "none"
    unit = "cells" if t["format"] == "merl" else "rows"
    out.write(
        f"data-synth: wrote {printable(args.output)} ({t['n_rows']} {unit}, "
        f"{sidecar['truth']['name']}, {sidecar['geometry']['name']}, noise {noise_names}, "
        f"seed {sidecar['seed']}) and its truth {printable(sidecar_path(args.output))}\n"
    )
    return 0


def main(argv=None):
    """Entry point of the ``data-synth`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "capture":  # a subcommand with its own parser
        from .capture import main as capture_main

        return capture_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    from microfit.errors import printable

    try:
        return _run(args, sys.stdout)
    except FileExistsError as exc:
        sys.stderr.write(f"data-synth: error: {printable(exc.args[0] if exc.args else exc)}\n")
    except ModuleNotFoundError as exc:  # the optional colour-science (spectral F0)
        sys.stderr.write(f"data-synth: error: {printable(exc)}\n")
    except OSError as exc:
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        sys.stderr.write(f"data-synth: error:{printable(where)} "
                         f"{printable(exc.strerror or exc)}\n")
    except (ValueError, TypeError) as exc:
        msg = " ".join(str(exc).split())
        sys.stderr.write(f"data-synth: error: {printable(msg)}\n")
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
