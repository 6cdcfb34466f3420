"""The paths of a ``microfit`` command: expansion of table arguments, and the file policy of
:mod:`microfit.io.guard` with its refusals as :class:`CLIError` (one line, exit status 2).

A directory argument means its ``*.csv`` and ``*.binary`` files; an argument that does not
exist but contains ``*``, ``?`` or ``[`` is a glob pattern. Every other rule (inputs regular
files, outputs new unless ``--force``, no output an input or another output, writes as one
set) lives in :mod:`microfit.io.guard`.
"""

from __future__ import annotations

import contextlib
import glob
import os
from pathlib import Path

from ..io import guard
from ..io.guard import FilePlan, GuardError, Input, Output
from ._common import CLIError

__all__ = ["DATA_SUFFIXES", "FilePlan", "Input", "Output", "check_distinct", "check_input",
           "check_output", "check_output_directory", "expand_inputs", "guarded", "plan_files"]

#: Files a directory argument stands for.
DATA_SUFFIXES = (".csv", ".binary")

_GLOB_CHARS = frozenset("*?[")


@contextlib.contextmanager
def guarded():
    """Turn the guard's refusals inside the block into :class:`CLIError`."""
    try:
        yield
    except GuardError as err:
        raise CLIError(str(err)) from None


def check_input(option, path, *, what="a regular file") -> Input:
    """:func:`microfit.io.guard.check_input`, refusals as :class:`CLIError`."""
    with guarded():
        return guard.check_input(option, path, what=what)


def _check_input_file(path):
    return check_input("", path, what="a measurement file").path


def expand_inputs(items):
    """The input files of ``items`` (files, directories, glob patterns), in order, checked."""
    files = []
    for item in items:
        if os.path.isdir(item):
            found = sorted(p for p in Path(item).iterdir()
                           if p.suffix.lower() in DATA_SUFFIXES and not p.name.startswith("."))
            if not found:
                raise CLIError(f"{item}: directory holds no {' or '.join(DATA_SUFFIXES)} files")
            files.extend(_check_input_file(p) for p in found)
        elif not os.path.lexists(item) and _GLOB_CHARS & set(item):
            found = sorted(glob.glob(item))
            if not found:
                raise CLIError(f"{item}: no file matches this pattern")
            files.extend(_check_input_file(p) for p in found)
        else:
            files.append(_check_input_file(item))
    return files


def check_output(option, path, *, force, resumable=False) -> Output:
    """:func:`microfit.io.guard.check_output`, refusals as :class:`CLIError`."""
    with guarded():
        return guard.check_output(option, path, force=force, resumable=resumable)


def check_output_directory(option, path, *, force, resumable=False) -> Output:
    """:func:`microfit.io.guard.check_output_directory`, refusals as :class:`CLIError`."""
    with guarded():
        return guard.check_output_directory(option, path, force=force, resumable=resumable)


def check_distinct(inputs, outputs) -> None:
    """:func:`microfit.io.guard.check_distinct`, refusals as :class:`CLIError`."""
    with guarded():
        guard.check_distinct(inputs, outputs)


def plan_files(inputs=(), outputs=()) -> FilePlan:
    """:func:`microfit.io.guard.check_plan`, refusals as :class:`CLIError`."""
    with guarded():
        return guard.check_plan(inputs, outputs)
