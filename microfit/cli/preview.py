"""``microfit preview FIT.json -o sphere.png|sphere.exr [--data DATA.csv] [--env ENV.exr]``:
a sphere shaded with the fitted model under a directional light and an environment; the
tangent direction drawn for anisotropic fits; with ``--data``, measured | fitted side by side
(the directional-light term, the measured one from the nearest table direction pair; dark
blue where the table has none near).
"""

from __future__ import annotations

from pathlib import Path

from ._common import CLIError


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


def run(args):
    """``microfit preview``: returns the exit status."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from ..data import MeasurementError, MeasurementTable
    from ..export import preview as pv
    from ..io.atomic import atomic_path, atomic_write, check_target
    from ..fitting.result import load_fit

    out = Path(args.output)
    if out.suffix.lower() not in (".png", ".exr"):
        raise CLIError(f"-o {out}: give a .png or .exr file name")
    if not Path(args.fit).is_file():
        raise CLIError(f"{args.fit}: no such file")
    try:
        check_target(out, force=args.force)
    except OSError as err:
        raise CLIError(str(err))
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
        if out.suffix.lower() == ".png":
            atomic_write(out, pv.to_png_bytes(image, args.exposure, labels), force=args.force)
        else:
            import OpenEXR

            with atomic_path(out, force=args.force) as tmp:
                header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
                with OpenEXR.File(header, {"RGB": image.astype(np.float32)}) as exr:
                    exr.write(str(tmp))
    except OSError as err:
        raise CLIError(str(err))
    if not args.quiet:
        what = "measured | fitted (directional light)" if args.data else "fitted"
        print(f"wrote {out} ({what}, {args.size} px)")
    return 0


def add_parser(sub):
    """Register ``microfit preview`` on the subparsers ``sub``."""
    p = sub.add_parser("preview", help="render a sphere with the fitted BRDF (PNG or EXR)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("fit", help="fit JSON (microfit.fit/1)")
    p.add_argument("-o", "--output", required=True, help="sphere.png or sphere.exr")
    p.add_argument("--data", metavar="DATA.csv", help="also show the measured data beside it")
    p.add_argument("--env", metavar="ENV.exr", help="latitude-longitude environment (y up)")
    p.add_argument("--env-radiance", type=float, default=0.2,
                   help="constant environment radiance (default 0.2)")
    p.add_argument("--size", type=int, default=256, help="pixels (default 256)")
    p.add_argument("--samples", type=int, default=32, help="environment samples per pixel")
    p.add_argument("--no-tangent", action="store_true", help="do not draw the tangent")
    p.add_argument("-f", "--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--exposure", type=float, metavar="SCALE",
                   help="scale of the radiance before the tone curve (PNG only); default: "
                   "auto, the log-average luminance of the sphere to mid grey 0.18 (Reinhard "
                   "2002), then Reinhard's curve and sRGB")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)
