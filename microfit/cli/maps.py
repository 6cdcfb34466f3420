"""``microfit fit-maps MANIFEST.json --out-dir DIR``: per-texel fits of a capture into EXR maps.

The capture (a ``microfit.capture/1`` manifest and its EXR images, or an ``.npz``) is read and
fitted in tiles; each finished tile is checkpointed, so the same command after an
interruption resumes where it stopped. The maps and ``maps.json`` appear only when every
tile is done (see :mod:`microfit.maps.writer`). Bad input: one line, exit status 2.
"""

from __future__ import annotations

import argparse
import sys

from ._common import CLIError, Once, enable_compilation_cache, integer_option, printable

EXAMPLES = """\
examples:
  data-synth capture --size 64 -o capture/
  data-synth capture --rig --size 64 -o rig/      (a microfit.capture/2 rig capture)
  microfit fit-maps capture/capture.json --out-dir maps/ --anisotropic --diffuse
  microfit fit-maps scan.npz --out-dir maps/ --dtype float64 -q
  XLA_FLAGS=--xla_force_host_platform_device_count=2 microfit fit-maps ...   (2 CPU devices)
  microfit fit-maps cap.json --out-dir /shared/maps --coordinator host0:4567 \\
      --num-processes 2 --process-id 0      (and --process-id 1 on the other host)

captures: microfit.capture/1 holds texel-space images, one directional light and one
orthographic view per image, directions in the base frame (z the normal, x towards
increasing column, y towards row 0). microfit.capture/2 (a rig) holds camera images: a
pinhole camera (OpenCV: x right, y down, z forward; fx fy cx cy in pixels), point lights
(world metres, W/sr), exposures; the target frame is the /1 base frame (origin at the
target's centre, metres). Each texel centre is projected and sampled (bilinear); the
falloff I/d^2 and cos(theta_i) are divided out (microfit.maps.rig).

devices: the texel axis of each tile is split over all local devices (every GPU of the
machine, or the N CPU devices of the XLA_FLAGS line above). Several processes or hosts
(--coordinator, --num-processes, --process-id, all three or none): each reads and fits its
own tiles into the shared --out-dir; process 0 writes the maps once all are done.

exit status: 0 maps written; 2 bad options or input (nothing written), or another run's
checkpoints in DIR (use --force). An interrupted run leaves DIR/.fit-maps; run the same
command again to resume (the run is identified by the content of its inputs and options).

DIR belongs to fit-maps: it may not hold the capture's inputs; files there that are not a
fit-maps result, or a finished fit, are replaced only with --force, and only once the new
maps are complete (they are written beside DIR and swapped in), so a failed run leaves the
previous fit as it was.
"""


def add_parser(sub):
    p = sub.add_parser(
        "fit-maps",
        help="fit every texel of an image capture and write EXR parameter maps",
        description="Fit a microfacet model to every texel of a capture (EXR stack + JSON "
        "manifest, or NPZ) and write EXR maps of the parameters with their standard errors, "
        "the objective, convergence and identifiability masks, and maps.json.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("capture", help="capture manifest (.json) or array file (.npz)")
    p.add_argument("--out-dir", required=True, action=Once, metavar="DIR",
                   help="output folder (created)")
    p.add_argument("--ndf", choices=("ggx", "beckmann"), default="ggx")
    p.add_argument("--anisotropic", action="store_true", help="fit alpha_x, alpha_y, rotation")
    p.add_argument("--masking", default="smith-correlated",
                   choices=("smith-correlated", "smith-separable", "schlick-direct",
                            "schlick-ibl"))
    p.add_argument("--diffuse", action="store_true", help="add a Lambertian lobe")
    p.add_argument("--multiscatter", action="store_true", help="Kulla-Conty compensation")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--steps", type=integer_option(1, 1000), default=None,
                   help="solver steps per texel (default: the solver's, by model kind)")
    p.add_argument("--tile-texels", type=integer_option(1), default=None, metavar="N",
                   help="texels per tile, rounded to whole rows (default: 8192)")
    p.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="several processes or hosts: the address of process 0 "
                   "(jax.distributed.initialize); each process fits its own tiles into the "
                   "shared --out-dir, process 0 writes the maps")
    p.add_argument("--num-processes", type=integer_option(1), default=None, metavar="N",
                   help="how many processes take part (with --coordinator)")
    p.add_argument("--process-id", type=integer_option(0), default=None, metavar="I",
                   help="this process's number, 0 .. N-1 (0 is the coordinator)")
    p.add_argument("-f", "--force", action="store_true",
                   help="replace finished maps or foreign files in DIR once the new maps are "
                   "done; discard another run's or damaged checkpoints")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar (texels/s and ETA; shown on a terminal), no summary")
    p.set_defaults(func=run)
    return p


class _Bar:
    """The progress bar (tqdm: texels, texels/s, ETA) of :func:`microfit.maps.fit_maps`'s
    ``progress`` calls; started at the first fitted tile with the resumed texels as its
    initial count, so its rate and ETA count only what this run fits."""

    def __init__(self):
        self.bar = None
        self.resumed = 0

    def __call__(self, n, resumed, total):
        if resumed:
            self.resumed += n
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=self.resumed, unit="texel", unit_scale=True,
                            desc="fit-maps", file=sys.stderr)
        self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _coordinator(text):
    """``HOST:PORT`` of ``--coordinator``, checked before jax sees it (a bad one would hang
    or raise deep inside ``jax.distributed``)."""
    import re

    host, sep, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if (not sep or not port.isdigit() or not 1 <= int(port) <= 65535
            or not re.fullmatch(r"[A-Za-z0-9._:-]+", host or "")):
        raise CLIError(f"--coordinator {text!r}: expected HOST:PORT (a host name or address "
                       "and a port 1-65535)")
    return text


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``microfit fit-maps``: the capture
    file in, the ``--out-dir`` folder out (an existing one is resumed; ``maps.json`` in it is
    checked by :func:`run`); nothing is read or written."""
    from ._paths import check_input, check_output_directory, plan_files

    import os

    # A missing capture is reported by read_capture, in its own words.
    inputs = [check_input("", args.capture, what="a capture manifest or NPZ file")] \
        if os.path.lexists(args.capture) else []
    out = check_output_directory("--out-dir", args.out_dir, force=args.force, resumable=True)
    return plan_files(inputs, [out])


def run(args):
    from pathlib import Path

    from ..model import Model

    try:
        model = Model(ndf=args.ndf, anisotropic=args.anisotropic, masking=args.masking,
                      diffuse=args.diffuse, multiscatter=args.multiscatter)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    out = Path(args.out_dir)
    distributed = args.coordinator is not None
    if distributed != (args.num_processes is not None) or (
            distributed != (args.process_id is not None)):
        raise CLIError("--coordinator, --num-processes and --process-id go together")
    if distributed:
        _coordinator(args.coordinator)
    if distributed and args.process_id >= args.num_processes:
        raise CLIError(f"--process-id {args.process_id} is not below --num-processes "
                       f"{args.num_processes}")
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out-dir {out}: exists and is not a folder")
    file_plan(args)
    from ..maps import CaptureError, CheckpointError, fit_maps, read_capture
    from ..io.exr import ExrError
    from ..maps.run import DEFAULT_TILE_TEXELS, OutDirError, check_out_dir

    bad_input = (CaptureError, CheckpointError, ExrError, OutDirError)
    try:
        capture = read_capture(args.capture)
        # Every output-path rule of fit-maps, before any work (again inside fit_maps).
        check_out_dir(out, capture, force=args.force)
    except bad_input as exc:
        raise CLIError(str(exc)) from None
    if distributed:  # before anything starts a JAX backend
        import jax

        # CPU devices of several processes need a collectives implementation (the barriers).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        try:
            jax.distributed.initialize(args.coordinator, num_processes=args.num_processes,
                                       process_id=args.process_id)
        except (RuntimeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
            raise CLIError(f"--coordinator {args.coordinator}: cannot join ({first})") from None
    enable_compilation_cache()  # a second run loads the solver instead of compiling it
    bar = _Bar() if not args.quiet and sys.stderr.isatty() else None
    try:
        doc = fit_maps(capture, out, model, dtype=args.dtype, steps=args.steps,
                       tile_texels=args.tile_texels or DEFAULT_TILE_TEXELS, force=args.force,
                       progress=bar, distributed=distributed)
    except bad_input as exc:
        raise CLIError(str(exc)) from None
    except OSError as exc:  # a read-only or full out-dir, a vanished input
        where = exc.filename or out
        raise CLIError(f"{where}: {exc.strerror or exc}") from None
    finally:
        if bar is not None:
            bar.close()
    if doc is None:  # a process other than 0: its tiles are done, process 0 writes
        return 0
    if not args.quiet:
        s = doc["summary"]
        print(f"microfit fit-maps: wrote {printable(out)}/maps.json and {len(doc['files'])} "
              f"EXR maps ({capture.width} x {capture.height} texels; converged "
              f"{s['converged']}, identifiable {s['identifiable']}"
              + (f", unfitted {s['unfitted']}" if s.get("unfitted") else "") + ")")
        print(f"microfit fit-maps: lack of fit (the model against the local noise, as `fit` "
              f"tests a table): {s['lack_of_fit_failures']} texels far outside the noise (not "
              f"converged), {s['lack_of_fit_warnings']} warnings, of "
              f"{s['lack_of_fit_tested']} tested (lack_of_fit.exr maps the ratio)")
    return 0
