"""What every ``microfit`` subcommand shares: the one-line error, the parser, the cache."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

__all__ = ["CLIError", "Parser", "enable_compilation_cache", "load_table", "parse_fix"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (no usage block), like every other CLI error."""

    def error(self, message):
        self.exit(2, f"microfit: error: {message} (see {self.prog} --help)\n")


def enable_compilation_cache():
    """JAX's persistent compilation cache, so a repeated fit does not recompile."""
    import jax

    cache = os.environ.get("MICROFIT_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "microfit", "jax"
    )
    try:
        os.makedirs(cache, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


def parse_fix(items, model):
    """``NAME=VALUE`` pairs; VALUE is a number or comma-separated numbers (one per channel)."""
    from ..roughness import roughness_to_alpha

    fixed = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name or not text.strip():
            raise CLIError(f"--fix {item!r}: expected NAME=VALUE, e.g. --fix f0=0.04")
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise CLIError(f"--fix {item!r}: {text!r} is not a number (or comma-separated numbers)")
        value = values[0] if len(values) == 1 else values
        if name.startswith("roughness"):
            target = name.replace("roughness", "alpha")
            fixed[target] = float(roughness_to_alpha(value, model.roughness_convention))
        else:
            fixed[name] = value
    return fixed


def load_table(path, drop_invalid):
    from ..data import MeasurementTable

    if not Path(path).exists():
        raise CLIError(f"{path}: no such file")
    if str(path).endswith(".binary"):
        return MeasurementTable.read_merl(path)
    return MeasurementTable.read_csv(path, drop_invalid=drop_invalid)
