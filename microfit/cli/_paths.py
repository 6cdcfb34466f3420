"""Input and output paths of a ``microfit`` run, checked before any work starts.

Rules (the ``fit`` help and the README say the same):

- An input must be a regular file (a FIFO, a device such as ``/dev/zero``, a socket or a
  directory given where a file is expected is refused: reading one would hang or never end).
  A directory argument means its ``*.csv`` and ``*.binary`` files; an argument that does not
  exist but contains ``*``, ``?`` or ``[`` is a glob pattern.
- An output must not exist unless ``--force`` (a resumable chain may), must not be a
  directory or a special file, and its directory must exist.
- A symbolic link given as an output is written through: the file it points to is replaced
  (atomically) and the link is kept; the checks above apply to that file.
- No output may be an input or another output of the same run, whatever path names it (a
  symlink, ``..``, a hard link): refused with or without ``--force``.
"""

from __future__ import annotations

import glob
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from ..errors import file_kind
from ._common import CLIError

__all__ = ["DATA_SUFFIXES", "Output", "check_distinct", "check_output", "expand_inputs"]

#: Files a directory argument stands for.
DATA_SUFFIXES = (".csv", ".binary")

_GLOB_CHARS = frozenset("*?[")


@dataclass(frozen=True)
class Output:
    """One file a run will write.

    Attributes
    ----------
    option : str
        The option that names it (``-o``, ``--plot``, ``--chain``, ``--out-dir``).
    path : Path
        The path as the user gave it (for messages).
    target : Path
        The file actually written: ``path`` with symbolic links followed.
    """

    option: str
    path: Path
    target: Path


def _check_input_file(path):
    """``path`` if it is a readable regular file; never opens it (a FIFO would block)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise CLIError(f"{path}: no such file") from None
    except OSError as err:
        raise CLIError(f"{path}: cannot read ({err.strerror or err})") from None
    if not stat.S_ISREG(st.st_mode):
        raise CLIError(f"{path}: is {file_kind(st.st_mode)}, not a measurement file")
    if not os.access(path, os.R_OK):
        raise CLIError(f"{path}: cannot read (permission denied)")
    return Path(path)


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


def check_output(option, path, *, force, resumable=False):
    """An :class:`Output` for ``path`` after the checks of this module's rules.

    ``resumable``: an existing file is to be continued (an MCMC chain), not replaced, so
    it needs no ``--force``.
    """
    path = Path(path)
    target = Path(os.path.realpath(path))
    named = f"{option} {path}"
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as err:
        raise CLIError(f"{named}: cannot write ({err.strerror or err})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise CLIError(f"{named}: is a directory (give the output file's path)")
        if not stat.S_ISREG(st.st_mode):
            raise CLIError(f"{named}: is {file_kind(st.st_mode)}; refusing to write to it")
        if not (force or resumable):
            raise CLIError(f"{named}: already exists (use --force to overwrite)")
    parent = target.parent
    if not parent.is_dir():
        raise CLIError(f"{named}: directory {path.parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CLIError(f"{named}: directory {path.parent} is not writable")
    return Output(option, path, target)


def _identity(path):
    """What makes two paths the same file: device and inode when it exists, else the path."""
    try:
        st = os.stat(path)
    except OSError:
        return ("path", os.path.realpath(path))
    return ("inode", st.st_dev, st.st_ino)


def check_distinct(inputs, outputs):
    """Refuse an output that is an input or another output of the run (even with --force)."""
    seen = {}
    for path in inputs:
        key = _identity(path)
        if key in seen:
            raise CLIError(f"{path}: given twice as an input ({seen[key]})")
        seen[key] = f"input {path}"
    for out in outputs:
        key = _identity(out.target)
        if key in seen:
            other = seen[key]
            what = "the " + other if other.startswith("input") else other
            raise CLIError(f"{out.option} {out.path}: is {what}; refusing to overwrite it "
                           "(with or without --force)")
        seen[key] = f"{out.option} {out.path}"
