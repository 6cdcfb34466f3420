"""``microfit preview FIT.json -o sphere.png|sphere.exr [--data DATA.csv] [--env ENV.exr]``:
a sphere shaded with the fitted model under a directional light and an environment; the
tangent direction drawn for anisotropic fits; with ``--data``, measured | fitted side by side
(the directional-light term, the measured one from the nearest table direction pair; dark
blue where the table has none near).
"""

from __future__ import annotations

from pathlib import Path

from ._common import CLIError, integer_option, number_option, printable
from ._paths import check_input, check_output, plan_files

#: Largest sphere image side (a 8192 x 8192 float image is 800 MB in memory).
MAX_SIZE = 8192
#: Most environment samples per pixel.
MAX_SAMPLES = 4096


def _read_env(path):
    import numpy as np
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            if "RGB" in channels:
                return np.asarray(channels["RGB"].pixels, float)
            return np.stack([np.asarray(channels[c].pixels, float) for c in "RGB"], -1)
    except (OSError, RuntimeError, KeyError) as err:
        raise CLIError(f"--env {path}: not a readable RGB OpenEXR image ({err})")


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``microfit preview``: the fit,
    ``--env`` and ``--data`` as inputs (regular files, never opened to check), ``-o`` the one
    output (not any input, whatever path names it); nothing is read or written."""
    out = Path(args.output)
    if out.suffix.lower() not in (".png", ".exr"):
        raise CLIError(f"-o {out}: give a .png or .exr file name")
    from ..io.fit_json import read_fit_document

    inputs = [check_input("", args.fit, what="a fit JSON")]
    try:
        read_fit_document(args.fit, finite=True)  # a null value cannot be shaded
    except (ValueError, OSError) as err:
        raise CLIError(str(err)) from None
    if args.env:
        inputs.append(check_input("--env", args.env, what="an OpenEXR image"))
    if args.data:
        inputs.append(check_input("--data", args.data, what="a measurement file"))
    return plan_files(inputs, [check_output("-o", out, force=args.force)])


def run(args):
    """``microfit preview``: returns the exit status."""
    files = file_plan(args)
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from ..data import MeasurementError, MeasurementTable
    from ..export import preview as pv
    from ..fitting.result import load_fit
    from ..io.guard import write_outputs

    out = Path(args.output)
    try:
        fit = load_fit(args.fit)
    except ValueError as err:
        raise CLIError(str(err))
    env = _read_env(args.env) if args.env else args.env_radiance
    result = pv.render(fit, args.size, environment=env, samples=args.samples)
    image = result.image
    if fit.model.anisotropic and not args.no_tangent and out.suffix.lower() == ".png":
        image = pv.tangent_overlay(image, result)
    if args.data:
        try:
            table = MeasurementTable.read_csv(args.data)
        except (MeasurementError, OSError) as err:
            raise CLIError(str(err))
        fitted = pv.render(fit, args.size, samples=0)
        measured = pv.measured_panel(fitted, table, args.size,
                                     isotropic=not fit.model.anisotropic)
        right = fitted.image
        if fit.model.anisotropic and not args.no_tangent:
            right = pv.tangent_overlay(right, fitted)
        gap = np.zeros((args.size, max(args.size // 32, 2), 3))
        image = np.concatenate([measured, gap, right], axis=1)
        labels = (pv.Label(0, "measured"), pv.Label(args.size + gap.shape[1], "fitted"))
    else:
        labels = ()
    try:
        with write_outputs(files):
            _write(out, image, args.force, args.exposure, labels)
    except OSError as err:
        raise CLIError(str(err))
    if not args.quiet:
        what = "measured | fitted (directional light)" if args.data else "fitted"
        print(f"wrote {printable(out)} ({what}, {args.size} px)")
    return 0


def _write(out, image, force, exposure=None, labels=()):
    """The image as PNG (tone-mapped, labelled) or EXR (linear radiance), atomically."""
    import numpy as np

    from ..export import preview as pv
    from ..io.atomic import atomic_write
    from ..io.exr import write_exr

    if out.suffix.lower() == ".png":
        atomic_write(out, pv.to_png_bytes(image, exposure, labels), force=force)
        return
    rgb = np.asarray(image, dtype=np.float32)
    write_exr(out, {c: rgb[..., k] for k, c in enumerate("RGB")}, force=force)


def add_parser(sub):
    """Register ``microfit preview`` on the subparsers ``sub``."""
    p = sub.add_parser("preview", help="render a sphere with the fitted BRDF (PNG or EXR)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("fit", help="fit JSON (microfit.fit/1)")
    p.add_argument("-o", "--output", required=True, help="sphere.png or sphere.exr")
    p.add_argument("--data", metavar="DATA.csv", help="also show the measured data beside it")
    p.add_argument("--env", metavar="ENV.exr", help="latitude-longitude environment (y up)")
    p.add_argument("--env-radiance", type=number_option(0.0), default=0.2,
                   help="constant environment radiance, finite and >= 0 (default 0.2)")
    p.add_argument("--size", type=integer_option(1, MAX_SIZE), default=256,
                   help=f"pixels, 1 to {MAX_SIZE} (default 256)")
    p.add_argument("--samples", type=integer_option(0, MAX_SAMPLES), default=32,
                   help=f"environment samples per pixel, 0 to {MAX_SAMPLES} (default 32)")
    p.add_argument("--no-tangent", action="store_true", help="do not draw the tangent")
    p.add_argument("-f", "--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--exposure", type=float, metavar="SCALE",
                   help="scale of the radiance before the tone curve (PNG only); default: "
                   "auto, the log-average luminance of the sphere to mid grey 0.18 (Reinhard "
                   "2002), then Reinhard's curve and sRGB")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)
