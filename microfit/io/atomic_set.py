"""Several files written as one: all of them, or (on any error) none (:func:`atomic_set`).

Inside an :func:`atomic_set` block every write of :mod:`microfit.io.atomic` is *staged* (its
temporary file finished and synced) and all of them are moved into place together when the
block ends without error; an error anywhere in the block leaves every target as it was, and
a failure while moving them in puts back the ones already moved (the replaced files were
kept as hard links), so a command never leaves half of its outputs written.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import secrets
from pathlib import Path
from typing import NamedTuple

from ..errors import printable
from .atomic_rename import TEMP_NAME_TRIES, commit

__all__ = ["UndeclaredOutputError", "atomic_set", "current_set", "finish"]


class UndeclaredOutputError(RuntimeError):
    """A write inside :func:`atomic_set` to a file the set did not declare (a program error)."""


class _Staged(NamedTuple):
    """A finished temporary file waiting for the end of its :func:`atomic_set` block."""

    tmp: Path
    real: Path
    path: object
    keep_mode: int | None
    force: bool


class _Transaction:
    """The staged writes of one :func:`atomic_set` block."""

    def __init__(self, allowed):
        self.allowed = allowed
        self.staged = []

    def admit(self, real, path):
        if self.allowed is not None and os.path.realpath(real) not in self.allowed:
            raise UndeclaredOutputError(f"{printable(os.fspath(path))}: written but not "
                                        "declared as an output of this command")
        if any(s.real == real for s in self.staged):
            raise UndeclaredOutputError(f"{printable(os.fspath(path))}: written twice in one "
                                        "set of outputs")


#: The :func:`atomic_set` block in progress (None: writes commit at once).
_TRANSACTION = contextvars.ContextVar("microfit_atomic_set", default=None)


def current_set():
    """The :func:`atomic_set` block in progress (its staged writes), or None."""
    return _TRANSACTION.get()


def finish(tx, tmp, real, path, keep_mode, force):
    """Commit now, or stage for the end of the :func:`atomic_set` block; True if staged."""
    if tx is None:
        commit(tmp, real, path, keep_mode, force)
        return False
    tx.staged.append(_Staged(tmp, real, path, keep_mode, force))
    return True


def _backup(real):
    """A hard link to the file about to be replaced (None: nothing there, or no links here)."""
    if not os.path.lexists(real):
        return None
    for _ in range(TEMP_NAME_TRIES):
        keep = real.parent / f".{real.name}.{secrets.token_hex(8)}.old"
        try:
            os.link(real, keep)
        except FileExistsError:
            continue
        except OSError:
            return None
        return keep
    return None


def _commit_all(staged):
    """Move every staged file into place; on a failure, put back the ones already moved."""
    done = []
    try:
        for s in staged:
            keep = _backup(s.real) if s.force else None
            try:
                commit(s.tmp, s.real, s.path, s.keep_mode, s.force)
            except BaseException:
                if keep is not None:
                    os.unlink(keep)
                raise
            done.append((s, keep))
    except BaseException:
        for s, keep in reversed(done):
            with contextlib.suppress(OSError):
                if keep is not None:
                    os.replace(keep, s.real)
                else:
                    os.unlink(s.real)
        raise
    finally:
        for s in staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(s.tmp)
    for _, keep in done:
        if keep is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(keep)


@contextlib.contextmanager
def atomic_set(declared=None):
    """Write several files as one: all of them, or (on any error) none.

    Every :func:`atomic_write`, :func:`atomic_output` and :func:`atomic_path` inside the
    block is staged (checked, written to its temporary file and synced) and the staged files
    are moved into place together when the block ends without error. An error in the block
    removes every temporary file and changes no target; a failure while moving them (a file
    that appeared meanwhile, without ``force``) puts back the targets already moved.

    Parameters
    ----------
    declared : iterable of path, optional
        The only files the block may write (compared with symbolic links followed); a write
        to any other file raises :class:`UndeclaredOutputError` before anything is moved.
        ``None``: any file.

    Raises
    ------
    UndeclaredOutputError
        A write to an undeclared file, or to one file twice.
    """
    allowed = None if declared is None else {os.path.realpath(p) for p in declared}
    tx = _Transaction(allowed)
    token = _TRANSACTION.set(tx)
    try:
        yield
    except BaseException:
        _TRANSACTION.reset(token)
        for s in tx.staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(s.tmp)
        raise
    _TRANSACTION.reset(token)
    _commit_all(tx.staged)
