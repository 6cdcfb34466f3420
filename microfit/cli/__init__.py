"""The ``microfit`` command: one module per subcommand, imported only when it runs.

Each subcommand module defines ``add_parser(subparsers)`` (which sets ``func`` to the function
that runs it and returns the exit status); heavy imports live inside those functions, so
``--version``, ``--help`` and every usage error are answered without JAX or numpy. When a
``microfit serve`` server of this version and source is running, the command (as a process,
``main()`` without arguments) runs in it (:mod:`microfit.cli.serve`); ``MICROFIT_SERVER=auto``
starts one on the first call, ``MICROFIT_SERVER=off`` never uses one.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ._common import CLIError as CLIError
from ._common import Parser as Parser  # the parser of every microfit command (bench/stress too)
from ._common import parse_fix as parse_fix  # --fix NAME=VALUE as fit's fix dict
from ._common import printable

#: Subcommands with their own parser module: name -> module.
COMMANDS = {
    "fit": "microfit.cli.fit",
    "compare": "microfit.cli.compare",
    "export": "microfit.cli.export",
    "preview": "microfit.cli.preview",
    "warmup": "microfit.cli.warmup",
    "fit-maps": "microfit.cli.maps",
    "serve": "microfit.cli.serve",
    "view": "microfit.cli.view",
}

#: Subcommands that parse their own arguments (imported only when run): name -> (module, help).
_DELEGATED = {
    "stress": ("microfit.tools.stress", "numerical stress test: NaN/Inf, false convergence, float32 error"),
    "bench": ("microfit.tools.bench", "run time against error over a matrix of fit configurations"),
}


def build_parser():
    """The top-level parser with every subcommand registered."""
    from .fit import EXAMPLES

    parser = Parser(
        prog="microfit",
        description="Fit microfacet BRDF models to measured reflectance, with uncertainty.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"microfit {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (_module, text) in _DELEGATED.items():
        sub.add_parser(name, help=f"{text} (microfit {name} --help)", add_help=False)
    for module in COMMANDS.values():
        importlib.import_module(module).add_parser(sub)
    return parser


def main(argv=None):
    """Run the ``microfit`` command on ``argv`` (default ``sys.argv[1:]``); the exit status.

    Every user-facing failure is one line on stderr, escaped for the terminal (exit 2).
    """
    entry = argv is None  # the process itself, not a caller in Python: it may be served
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv == ["--version"]:  # what the parser's version action prints, without building it
        print(f"microfit {__version__}")
        return 0
    if argv and argv[0] in _DELEGATED:
        served = _served(argv) if entry else None
        if served is not None:
            return served
        return importlib.import_module(_DELEGATED[argv[0]][0]).main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)  # usage errors and --help answered here, never served
    if entry and _servable(args):
        served = _served(argv)
        if served is not None:
            return served
    try:
        if not entry or getattr(args, "quiet", False) or args.command not in _COMPILING:
            return args.func(args)
        from ..cache import compile_notice

        with compile_notice(_CompileNotice()):
            return args.func(args)
    except CLIError as err:
        print(f"microfit: error: {printable(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("microfit: interrupted", file=sys.stderr)
        return 130


#: Commands that may compile programs on a first run: as a process of their own (not a call of
#: :func:`main` from Python) they say so on stderr unless ``-q``.
_COMPILING = frozenset({"fit", "compare", "warmup", "fit-maps", "export", "preview", "view"})


class _CompileNotice:
    """One line on stderr when a command starts compiling, then one at most every
    :attr:`EVERY` seconds while it goes on, so that a long first run (a cold ``compare``
    compiles for minutes) is never silent, on a terminal or not."""

    EVERY = 5.0

    def __init__(self):
        self.last = None
        self.count = 0

    def __call__(self, name):
        import time

        self.count += 1
        now = time.monotonic()
        if self.last is not None and now - self.last < self.EVERY:
            return
        self.last = now
        what = "compiling" if self.count == 1 else f"compiling program {self.count}"
        print(f"microfit: {what} ({printable(name)}): compiled once, cached for later runs",
              file=sys.stderr, flush=True)


def _servable(args):
    """Whether a server may run this command: not ``serve`` itself, nor a ``fit-maps`` with
    ``--coordinator`` (JAX's distributed runtime starts once, before a process computes)."""
    return args.command != "serve" and getattr(args, "coordinator", None) is None


def _served(argv):
    """The exit status of ``argv`` run by a ``microfit serve`` server, or ``None`` to run it
    here (``MICROFIT_SERVER``: unset to use a running one, ``auto``, ``off``)."""
    import os

    mode = os.environ.get("MICROFIT_SERVER", "")
    if mode == "off":
        return None
    from . import _client

    if mode not in _client.MODES:
        print(f"microfit: error: MICROFIT_SERVER={printable(mode)!r}: give auto, off or leave "
              "it unset", file=sys.stderr)
        return 2
    return _client.run_served(argv, auto=mode == "auto")


if __name__ == "__main__":
    sys.exit(main())
