"""The ``microfit`` command: one module per subcommand, imported only when it runs.

Each subcommand module defines ``add_parser(subparsers)`` (which sets ``func`` to the function
that runs it and returns the exit status); heavy imports live inside those functions.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ._common import CLIError, Parser, printable
from .fit import EXAMPLES

#: Subcommands with their own parser module: name -> module.
COMMANDS = {
    "fit": "microfit.cli.fit",
    "compare": "microfit.cli.compare",
    "export": "microfit.cli.export",
    "preview": "microfit.cli.preview",
    "warmup": "microfit.cli.warmup",
    "fit-maps": "microfit.cli.maps",
    "view": "microfit.cli.view",
}

#: Subcommands that parse their own arguments (imported only when run): name -> (module, help).
_DELEGATED = {
    "stress": ("microfit.tools.stress", "numerical stress test: NaN/Inf, false convergence, float32 error"),
    "bench": ("microfit.tools.bench", "run time against error over a matrix of fit configurations"),
}


def build_parser():
    """The top-level parser with every subcommand registered."""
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
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _DELEGATED:
        return importlib.import_module(_DELEGATED[argv[0]][0]).main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CLIError as err:
        print(f"microfit: error: {printable(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("microfit: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
