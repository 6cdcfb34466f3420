"""What every ``microfit`` subcommand shares: the one-line error, the parser, the cache,
``--fix`` parsing and the table reader."""

from __future__ import annotations

import argparse
import math

from ..errors import printable

__all__ = [
    "CLIError",
    "Once",
    "Parser",
    "check_fix_channels",
    "enable_compilation_cache",
    "integer_option",
    "number_option",
    "load_table",
    "parse_fix",
    "printable",
]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (no usage block), like every other CLI error.

    Options are never abbreviated (``--out`` is not ``--output``): a prefix that means one
    option today could mean another when an option is added.
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"microfit: error: {printable(message)} (see {self.prog} --help)\n")


class Once(argparse.Action):
    """An option that may be given once: a repeat is an error, not a silent override."""

    def __call__(self, parser, namespace, values, option_string=None):
        if getattr(namespace, self.dest, None) is not None:
            parser.error(f"{option_string} given twice ({getattr(namespace, self.dest)!r} "
                         f"and {values!r}); give it once")
        setattr(namespace, self.dest, values)


def integer_option(minimum, maximum=None):
    """An argparse ``type``: an ASCII integer in ``[minimum, maximum]``, else a one-line error."""
    def parse(text):
        try:
            if not text.strip().isascii():
                raise ValueError
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum or (maximum is not None and value > maximum):
            bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
            raise argparse.ArgumentTypeError(f"{value} is not {bound}")
        return value
    return parse


def number_option(minimum=None, maximum=None):
    """An argparse ``type``: a finite ASCII decimal number in ``[minimum, maximum]``."""
    def parse(text):
        try:
            if not text.strip().isascii():
                raise ValueError
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if (minimum is not None and value < minimum) or (maximum is not None
                                                          and value > maximum):
            bound = (f">= {minimum:g}" if maximum is None else f"<= {maximum:g}"
                     if minimum is None else f"in [{minimum:g}, {maximum:g}]")
            raise argparse.ArgumentTypeError(f"{value:g} is not {bound}")
        return value
    return parse


def enable_compilation_cache():
    """microfit's persistent executable cache, so a repeated fit neither traces nor compiles.

    :func:`microfit.cache.enable_persistent_cache`: traced, lowered and compiled
    programs kept in ``$MICROFIT_CACHE_DIR/executables`` (default ``~/.cache/microfit``).
    JAX's own persistent compilation cache is not switched on as well: an executable that
    came out of it and was then serialised by microfit's cache crashed when loaded by a
    later process ("Function ... not found"), while microfit's cache alone loads cleanly.
    Returns the executables folder, or ``None`` when it cannot be created (the fit then runs
    uncached; nothing fails).
    """
    from ..cache import enable_persistent_cache

    return enable_persistent_cache()


def _fix_number(item, text):
    """One ``--fix`` value: an ASCII decimal number, finite."""
    text = text.strip()
    try:
        if not text.isascii():
            raise ValueError
        value = float(text)
    except ValueError:
        raise CLIError(f"--fix {item!r}: {text!r} is not a number "
                       "(or comma-separated numbers, one per channel)") from None
    if not math.isfinite(value):
        raise CLIError(f"--fix {item!r}: {text!r} is not a finite number")
    return value


def parse_fix(items, model):
    """``--fix NAME=VALUE`` pairs as the ``fix`` dict of :func:`microfit.fit`, checked.

    VALUE is a number, or comma-separated numbers (one per channel) for a colour parameter.
    ``roughness``, ``roughness_x`` and ``roughness_y`` are perceptual and converted to
    ``alpha*`` under the model's ``roughness_convention``. Unknown names, a name given
    twice, non-finite or non-ASCII numbers, several values for a scalar and values outside
    the parameter's bounds raise :class:`CLIError`; the channel count of a colour is checked
    against the table by :func:`check_fix_channels`.
    """
    from ..params import SPECS

    allowed = model.param_names + model.optional_param_names
    aliases = {"roughness_x": "alpha_x", "roughness_y": "alpha_y"} if model.anisotropic \
        else {"roughness": "alpha"}
    fixed, given = {}, {}
    for item in items or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name or not text.strip():
            raise CLIError(f"--fix {item!r}: expected NAME=VALUE, e.g. --fix f0=0.04")
        target = aliases.get(name, name)
        if target not in allowed:
            raise CLIError(f"--fix {item!r}: cannot fix {name!r}: not a parameter of {model!r}; "
                           "its parameters: " + ", ".join(allowed + tuple(aliases)))
        if target in given:
            raise CLIError(f"--fix {item!r}: {target} already fixed by --fix {given[target]!r}")
        given[target] = item
        values = [_fix_number(item, v) for v in text.split(",")]
        spec = SPECS[target]
        if not spec.colour and len(values) != 1:
            raise CLIError(f"--fix {item!r}: {name} takes one number, got {len(values)}")
        lower, upper = spec.lower, spec.upper
        if name != target:  # perceptual roughness: bounds of r = sqrt(alpha) or alpha
            squared = model.roughness_convention == "squared"
            lower, upper = (math.sqrt(lower), math.sqrt(upper)) if squared else (lower, upper)
        if target != "rotation":  # rotation is periodic (pi): any finite angle
            for v in values:
                if not lower <= v <= upper:
                    raise CLIError(f"--fix {item!r}: {name} = {v:g} is outside "
                                   f"[{lower:g}, {upper:g}]")
        if name != target:
            values = [v * v if model.roughness_convention == "squared" else v for v in values]
        fixed[target] = values[0] if len(values) == 1 else values
    return fixed


def check_fix_channels(fixed, n_channels, path):
    """A colour fixed with several values needs one per channel of the table at ``path``."""
    for name, value in fixed.items():
        if isinstance(value, list) and len(value) != n_channels:
            raise CLIError(f"{path}: --fix {name} gives {len(value)} values but the table has "
                           f"{n_channels} channel{'s' if n_channels != 1 else ''}")


def load_table(path, drop_invalid):
    """The measurement table at ``path`` (a MERL ``.binary`` file or a CSV)."""
    from ..data import MeasurementTable

    if str(path).lower().endswith(".binary"):
        return MeasurementTable.read_merl(path)
    return MeasurementTable.read_csv(path, drop_invalid=drop_invalid)
