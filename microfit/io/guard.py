"""The file policy of every microfit command: what it may read, what it may write, and how.

A command declares its inputs and *all* its outputs (sidecars included) up front as a
:class:`FilePlan`; :func:`check_plan` checks the whole plan before any work starts and
:func:`write_outputs` writes the set as one (:func:`microfit.io.atomic.atomic_set`). Rules
(``microfit fit --help`` and the README say the same):

- An input must be a regular file, checked with ``stat`` and never opened here: a FIFO would
  block the reader, a device such as ``/dev/zero`` never end, a socket or folder is not a
  document. The readers open it with :func:`microfit.io.inputs.read_input`, which checks the
  open descriptor again.
- An output must not exist unless ``force`` (a resumable file, e.g. an MCMC chain, may), must
  not be a folder or a special file (FIFO, device, socket: refused with or without
  ``force``), and its folder must exist and be writable.
- A symbolic link given as an output is written through: the file it points to is replaced
  (atomically) and the link is kept; the checks apply to that file.
- No output may be an input or another output of the same command, whatever path names it
  (a symbolic link, ``..``, a hard link: compared by device and inode where the file exists,
  else by the path with links followed), and no output folder may hold an input: refused
  with or without ``force``.
- The outputs are written together: all of them or, on any error, none; a write to a file
  the plan did not declare is a program error (:class:`~microfit.io.atomic.UndeclaredOutputError`).
  (``microfit fit`` over many tables writes each table's JSON when that table is done: the
  tables are independent, and a table that fails does not undo the others.)
- A command that writes a folder (``fit-maps``) fills a fresh sibling folder and swaps it in
  (:func:`replace_directory`), so a failed run leaves the previous finished folder intact.

Every refusal is a :class:`GuardError`: one line naming the option and the path (the CLI
prints it escaped, exit status 2).
"""

from __future__ import annotations

import contextlib
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from ..errors import file_kind
from . import atomic

__all__ = [
    "FilePlan",
    "GuardError",
    "Input",
    "Output",
    "check_distinct",
    "check_input",
    "check_output",
    "check_output_directory",
    "check_plan",
    "replace_directory",
    "write_outputs",
]


class GuardError(ValueError):
    """A path the file policy refuses: one line naming the option and the path."""


@dataclass(frozen=True)
class Input:
    """One file a command reads.

    Attributes
    ----------
    option : str
        The option that names it (``""`` for a positional argument, ``--refit``, ``--env``).
    path : Path
        The path as the user gave it (for messages).
    what : str
        What the file should be, for the message about a special file ("a measurement file").
    """

    option: str
    path: Path
    what: str = "a regular file"

    @property
    def named(self):
        return f"{self.option} {self.path}" if self.option else f"{self.path}"


@dataclass(frozen=True)
class Output:
    """One file (or folder) a command writes.

    Attributes
    ----------
    option : str
        The option that names it (``-o``, ``--plot``, ``--chain``, ``--out-dir``), or for a
        sidecar the option of the file it sits beside, e.g. ``"-o (sidecar)"``.
    path : Path
        The path as the user gave it or as derived from it (for messages).
    target : Path
        The file actually written: ``path`` with symbolic links followed.
    folder : bool
        A folder the command fills (:func:`check_output_directory`): it may hold no input.
    """

    option: str
    path: Path
    target: Path
    folder: bool = False

    @property
    def named(self):
        return f"{self.option} {self.path}"


@dataclass(frozen=True)
class FilePlan:
    """Every file a command reads and writes, declared before any work.

    Attributes
    ----------
    inputs : tuple of Input
    outputs : tuple of Output
        Checked outputs (:func:`check_output`); sidecars included.
    """

    inputs: tuple = ()
    outputs: tuple = ()

    @property
    def targets(self):
        """The files the outputs write (symbolic links followed)."""
        return tuple(o.target for o in self.outputs)


def check_input(option, path, *, what="a regular file") -> Input:
    """An :class:`Input` for ``path`` if it is a readable regular file; never opens it."""
    item = Input(option, Path(path), what)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise GuardError(f"{item.named}: no such file") from None
    except OSError as err:
        raise GuardError(f"{item.named}: cannot read ({err.strerror or err})") from None
    if not stat.S_ISREG(st.st_mode):
        raise GuardError(f"{item.named}: is {file_kind(st.st_mode)}, not {what}")
    if not os.access(path, os.R_OK):
        raise GuardError(f"{item.named}: cannot read (permission denied)")
    return item


def check_output(option, path, *, force, resumable=False) -> Output:
    """An :class:`Output` for ``path`` after the checks of this module's rules.

    ``resumable``: an existing file is to be continued (an MCMC chain), not replaced, so it
    needs no ``force``.
    """
    path, target, named, st = _output_target(option, path)
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise GuardError(f"{named}: is a directory (give the output file's path)")
        if not stat.S_ISREG(st.st_mode):
            raise GuardError(f"{named}: is {file_kind(st.st_mode)}; refusing to write to it")
        if not (force or resumable):
            raise GuardError(f"{named}: already exists (use --force to overwrite)")
    _check_parent(path, target, named)
    return Output(option, path, target)


def check_output_directory(option, path, *, force, resumable=False) -> Output:
    """An :class:`Output` for a folder a command creates or (with ``force``) replaces whole.

    ``resumable``: an existing folder is continued (a checkpointed run), so it needs no
    ``force``; the command checks what it finds in it.
    """
    path, target, named, st = _output_target(option, path)
    if st is not None:
        if not stat.S_ISDIR(st.st_mode):
            raise GuardError(f"{named}: is {file_kind(st.st_mode)}, not a directory")
        if not (force or resumable) and any(os.scandir(target)):
            raise GuardError(f"{named}: exists and is not empty (use --force to replace it)")
    _check_parent(path, target, named)
    return Output(option, path, target, folder=True)


def _output_target(option, path):
    """``(path, target, named, st)``: the output as given, with links followed, as messages
    name it, and its ``os.stat`` (None when it does not exist yet)."""
    path = Path(path)
    target = Path(os.path.realpath(path))
    named = f"{option} {path}"
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as err:
        raise GuardError(f"{named}: cannot write ({err.strerror or err})") from None
    return path, target, named, st


def _check_parent(path, target, named):
    """The output's folder exists and this user may create files in it."""
    if not target.parent.is_dir():
        raise GuardError(f"{named}: directory {path.parent} does not exist")
    if not os.access(target.parent, os.W_OK | os.X_OK):
        raise GuardError(f"{named}: directory {path.parent} is not writable")


def _identity(path):
    """What makes two paths the same file: device and inode when it exists, else the path."""
    try:
        st = os.stat(path)
    except OSError:
        return ("path", os.path.realpath(path))
    return ("inode", st.st_dev, st.st_ino)


def check_distinct(inputs, outputs) -> None:
    """Refuse an output that is an input or another output (with or without ``force``).

    ``inputs``: :class:`Input` records or paths; ``outputs``: :class:`Output` records.
    """
    seen = {}
    for item in inputs:
        named = item.named if isinstance(item, Input) else f"{item}"
        path = item.path if isinstance(item, Input) else item
        keys = {_identity(path), ("path", os.path.realpath(path))}
        for key in keys:
            if key in seen and seen[key].startswith("input"):
                raise GuardError(f"{named}: given twice as an input ({seen[key]})")
        for key in keys:
            seen[key] = f"input {named}"
    for out in outputs:
        if out.folder:
            for item in inputs:
                path = item.path if isinstance(item, Input) else item
                real = Path(os.path.realpath(path))
                if out.target == real or out.target in real.parents:
                    named = item.named if isinstance(item, Input) else f"{item}"
                    raise GuardError(f"{out.named}: holds the input {named}; write into "
                                     "another folder (its files could replace the input's)")
        keys = {_identity(out.target), ("path", os.path.realpath(out.target))}
        for key in keys:
            if key in seen:
                other = seen[key]
                what = "the " + other if other.startswith("input") else other
                raise GuardError(f"{out.named}: is {what}; refusing to overwrite it "
                                 "(with or without --force)")
        for key in keys:
            seen[key] = out.named


def check_plan(inputs=(), outputs=()) -> FilePlan:
    """The :class:`FilePlan` of checked ``inputs`` and ``outputs``, after the distinctness rule.

    Parameters
    ----------
    inputs : iterable of Input
        From :func:`check_input`.
    outputs : iterable of Output
        From :func:`check_output` / :func:`check_output_directory`, sidecars included.
    """
    plan = FilePlan(tuple(inputs), tuple(outputs))
    check_distinct(plan.inputs, plan.outputs)
    return plan


@contextlib.contextmanager
def write_outputs(plan):
    """Write the outputs of ``plan`` as one set (all or none; see :func:`atomic.atomic_set`).

    Writes inside the block go through :mod:`microfit.io.atomic` as usual; a write to a file
    the plan does not declare raises :class:`~microfit.io.atomic.UndeclaredOutputError`.
    """
    with atomic.atomic_set(plan.targets):
        yield plan


def replace_directory(path, *, force=False):
    """Write into a fresh sibling folder, then swap it in (:func:`atomic.atomic_directory`).

    For a command that owns a whole output folder (``fit-maps --out-dir``): a failed run
    leaves the previous finished folder as it was.
    """
    return atomic.atomic_directory(path, force=force)
