"""The one writer of every file microfit writes: atomic, no clobbering, ordinary permissions.

Every output (fit JSON, CSV, sidecars, chain files, PNG, EXR, MERL, benchmark results) goes
through :func:`atomic_write`, :func:`atomic_output` or, for a library that insists on a file
name of its own (OpenEXR), :func:`atomic_path`. Each of them

* writes a temporary file in the target's own folder, flushes and ``fsync``\\ s it, then
  renames it over the target (``os.replace``) and ``fsync``\\ s the folder: a reader sees the
  old file or the complete new one, never a partial one, and a crash leaves the old one;
* refuses an existing target unless ``force`` (``FileExistsError`` naming the path); without
  ``force`` the final step is a hard link, which fails if a file appeared meanwhile, so a file
  created by someone else between the check and the rename is not clobbered either (on a file
  system without hard links it falls back to the check alone);
* gives a new file the permissions an ordinary ``open(path, "w")`` would: ``0666`` less the
  umask (0644 under umask 022; ``tempfile.mkstemp`` alone gives 0600), default ACLs applied by
  the kernel; with ``force`` an existing file keeps its mode (owner and group are those of
  the writing user, as after any rename);
* refuses a target that exists and is not a regular file -- a FIFO, a character or block
  device, a socket (:class:`SpecialFileError`) or a directory (``IsADirectoryError``) -- with
  or without ``force``: renaming over ``/dev/null`` or a pipe would replace it;
* writes *through* a symbolic link: the link stays and the file it points to is replaced
  (or created, for a dangling link), as ``open`` would do; the temporary file is made beside
  the link's final target, so the rename stays on one file system.

On any error (including ``KeyboardInterrupt``) the temporary file is removed and the target
is left as it was.

Sets of files and folders:

* inside :func:`atomic_set` every write above is *staged* (its temporary file finished and
  synced) and all of them are moved into place together when the block ends without error;
  an error anywhere in the block leaves every target as it was, and a failure while moving
  them in puts back the ones already moved (the replaced files were kept as hard links), so
  a command never leaves half of its outputs written;
* :func:`atomic_directory` gives a fresh sibling folder to fill; when the block ends without
  error it takes the place of the target folder (the old one, with ``force``, is removed
  only after the swap), so a failed run leaves the previous finished folder intact.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import os
import secrets
import shutil
import stat
from pathlib import Path
from typing import NamedTuple

from ..errors import SpecialFileError, file_kind, os_error, printable

__all__ = ["UndeclaredOutputError", "atomic_directory", "atomic_output", "atomic_path",
           "atomic_set", "atomic_write", "check_target", "exchange_directories"]

#: Permission bits asked for a new file; the kernel takes the umask off, as for ``open``.
_NEW_FILE_MODE = 0o666
#: Attempts at a fresh temporary name before giving up (names are 64 random bits each).
_TEMP_NAME_TRIES = 16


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


def _lookup(path):
    """``(shown, real, st)``: the path as messages show it, with links followed, and its
    ``os.stat`` (None when it does not exist yet)."""
    real = Path(os.path.realpath(path))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        st = None
    return printable(os.fspath(path)), real, st


def _parent_exists(shown, real):
    """The target's folder exists (else ``FileNotFoundError`` naming it)."""
    if not real.parent.is_dir():
        raise os_error(FileNotFoundError, errno.ENOENT,
                       f"{shown}: folder {printable(real.parent)} does not exist")


def _target(path, force):
    """The file to replace (symlinks followed) and the mode to give it (None: from umask)."""
    shown, real, st = _lookup(path)
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise os_error(IsADirectoryError, errno.EISDIR, f"{shown}: is a directory, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise os_error(SpecialFileError, errno.EINVAL, f"{shown}: is "
                         f"{file_kind(st.st_mode)}, not a regular file; refusing to write to it")
        if not force:
            raise os_error(FileExistsError, errno.EEXIST, f"{shown}: already exists (use "
                         f"--force / force=True to overwrite)")
    _parent_exists(shown, real)
    return real, (None if st is None else stat.S_IMODE(st.st_mode))


def check_target(path, *, force=False) -> None:
    """Raise what :func:`atomic_write` would raise for ``path``, writing nothing.

    For a command with several outputs: check them all before writing the first.

    Raises
    ------
    FileExistsError, SpecialFileError, IsADirectoryError, FileNotFoundError
        As :func:`atomic_output`.
    """
    _target(path, force)


def _open_temp(real):
    """Create a fresh temporary file beside ``real`` (mode 0666 less the umask)."""
    for _ in range(_TEMP_NAME_TRIES):
        tmp = real.parent / f".{real.name}.{secrets.token_hex(8)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0),
                         _NEW_FILE_MODE)
        except FileExistsError:
            continue
        return fd, tmp
    raise os_error(FileExistsError, errno.EEXIST,
                 f"{printable(real)}: no free temporary file name in {printable(real.parent)}")


def _fsync_dir(folder):
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems cannot sync a folder; the rename itself is already atomic
    finally:
        os.close(fd)


def _commit(tmp, real, path, keep_mode, force):
    """Move the finished temporary file into place (see the module notes)."""
    if keep_mode is not None:
        os.chmod(tmp, keep_mode)
    if force:
        os.replace(tmp, real)
    else:
        try:
            os.link(tmp, real)
        except FileExistsError:
            raise os_error(FileExistsError, errno.EEXIST, f"{printable(os.fspath(path))}: "
                         f"already exists (use --force / force=True to overwrite)") from None
        except OSError:  # no hard links here (e.g. FAT, some network file systems)
            os.replace(tmp, real)
        else:
            os.unlink(tmp)
    _fsync_dir(real.parent)


def _finish(tx, tmp, real, path, keep_mode, force):
    """Commit now, or stage for the end of the :func:`atomic_set` block; True if staged."""
    if tx is None:
        _commit(tmp, real, path, keep_mode, force)
        return False
    tx.staged.append(_Staged(tmp, real, path, keep_mode, force))
    return True


def _backup(real):
    """A hard link to the file about to be replaced (None: nothing there, or no links here)."""
    if not os.path.lexists(real):
        return None
    for _ in range(_TEMP_NAME_TRIES):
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
                _commit(s.tmp, s.real, s.path, s.keep_mode, s.force)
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


def _check_directory_target(path, force):
    """The folder to replace (symlinks followed) and whether it exists."""
    shown, real, st = _lookup(path)
    if st is not None:
        if not stat.S_ISDIR(st.st_mode):
            raise os_error(FileExistsError if stat.S_ISREG(st.st_mode) else SpecialFileError,
                           errno.ENOTDIR, f"{shown}: is {file_kind(st.st_mode)}, not a "
                           "folder; refusing to replace it")
        if not force:
            raise os_error(FileExistsError, errno.EEXIST, f"{shown}: already exists (use "
                           "--force / force=True to replace it)")
    _parent_exists(shown, real)
    return real, st is not None


def exchange_directories(a, b):
    """Swap the folders ``a`` and ``b``: afterwards ``a`` holds what ``b`` held and back.

    Atomic where the system has ``renameat2(RENAME_EXCHANGE)`` (Linux): a reader of ``b``
    sees the old folder or the new one, never neither. Elsewhere three renames (``b`` briefly
    absent). The one folder swap of microfit (:func:`atomic_directory`, ``fit-maps``).
    """
    a, b = Path(a), Path(b)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        renameat2 = None
    if renameat2 is not None:
        at_fdcwd, rename_exchange = -100, 2
        if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
            return
        code = ctypes.get_errno()
        if code not in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
            raise OSError(code, os.strerror(code), str(b))
    aside = b.parent / f".{b.name}.{secrets.token_hex(8)}.old"
    os.rename(b, aside)
    try:
        os.rename(a, b)
    except BaseException:
        os.rename(aside, b)
        raise
    os.rename(aside, a)


@contextlib.contextmanager
def atomic_directory(path, *, force=False):
    """A fresh sibling folder to fill; on success it takes the place of the folder ``path``.

    "Write into a fresh sibling folder, then swap it in": the block gets an empty folder
    ``.NAME.<random>.new`` beside ``path`` (mode 0777 less the umask). When the block ends
    without error the existing folder (only with ``force``) is renamed aside, the new one
    renamed to ``path`` and only then the old one removed; on any error the new folder is
    removed and ``path`` is left as it was, so a failed run keeps the previous finished one.

    Parameters
    ----------
    path : str or os.PathLike
        The folder to create or replace (a symbolic link to a folder: the folder it names).
    force : bool
        Replace an existing folder.

    Yields
    ------
    pathlib.Path
        The fresh folder.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``force`` is false, or it is a file.
    SpecialFileError
        ``path`` is a FIFO, device or socket.
    FileNotFoundError
        The parent folder does not exist.
    """
    real, exists = _check_directory_target(path, force)
    for _ in range(_TEMP_NAME_TRIES):
        fresh = real.parent / f".{real.name}.{secrets.token_hex(8)}.new"
        try:
            os.mkdir(fresh, 0o777)
        except FileExistsError:
            continue
        break
    else:
        raise os_error(FileExistsError, errno.EEXIST,
                       f"{printable(real)}: no free folder name in {printable(real.parent)}")
    try:
        yield fresh
        if exists:
            exchange_directories(fresh, real)  # ``fresh`` now holds the old folder
            shutil.rmtree(fresh, ignore_errors=True)
        else:
            os.rename(fresh, real)  # fails if a non-empty folder appeared meanwhile
        _fsync_dir(real.parent)
    finally:
        if fresh.exists():
            shutil.rmtree(fresh, ignore_errors=True)


@contextlib.contextmanager
def atomic_path(path, *, force=False):
    """A temporary file name to write to; on success it replaces ``path``.

    For libraries that write to a file name and take no file object (OpenEXR). The file
    exists (empty) when the block starts; the library may truncate or replace it.

    Parameters
    ----------
    path : str or os.PathLike
        The target.
    force : bool
        Replace an existing regular file (its mode is kept).

    Yields
    ------
    pathlib.Path
        The temporary file, in the target's folder.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``force`` is false.
    SpecialFileError, IsADirectoryError
        ``path`` is a FIFO, device, socket or folder.
    FileNotFoundError
        The folder does not exist.
    """
    real, keep_mode = _target(path, force)
    tx = _TRANSACTION.get()
    if tx is not None:
        tx.admit(real, path)
    fd, tmp = _open_temp(real)
    new_mode = stat.S_IMODE(os.fstat(fd).st_mode)
    os.close(fd)
    staged = False
    try:
        yield tmp
        # The library may have replaced the file (and its mode): give it open()'s mode.
        os.chmod(tmp, new_mode if keep_mode is None else keep_mode)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        staged = _finish(tx, tmp, real, path, keep_mode, force)
    finally:
        if not staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


@contextlib.contextmanager
def atomic_output(path, mode="w", *, force=False):
    """Open a file for writing that replaces ``path`` when the block ends without error.

    Parameters
    ----------
    path : str or os.PathLike
        The target (a symlink is written through, see the module notes).
    mode : {"w", "wb"}
        Text (UTF-8, ``\\n`` line ends whatever the platform) or binary.
    force : bool
        Replace an existing regular file (its mode is kept).

    Yields
    ------
    file object
        Writes go to a temporary file beside the target.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``force`` is false (nothing is written).
    SpecialFileError, IsADirectoryError
        ``path`` is a FIFO, device, socket or folder (with or without ``force``).
    FileNotFoundError
        The folder does not exist.

    Examples
    --------
    >>> with atomic_output("table.csv") as f:  # doctest: +SKIP
    ...     f.write("theta_i,phi_i,theta_o,phi_o,value\\n")
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_output: mode must be 'w' or 'wb', got {mode!r}")
    real, keep_mode = _target(path, force)
    tx = _TRANSACTION.get()
    if tx is not None:
        tx.admit(real, path)
    fd, tmp = _open_temp(real)
    staged = False
    try:
        kwargs = {} if mode == "wb" else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        staged = _finish(tx, tmp, real, path, keep_mode, force)
    finally:
        if not staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def atomic_write(path, data, *, force=False) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_output`).

    Parameters
    ----------
    path : str or os.PathLike
        The target.
    data : bytes or str
        The whole content; ``str`` is written as UTF-8 with ``\\n`` line ends.
    force : bool
        Replace an existing regular file (its mode is kept).
    """
    if isinstance(data, (bytes, bytearray, memoryview)):
        mode = "wb"
    elif isinstance(data, str):
        mode = "w"
    else:
        raise TypeError(f"atomic_write: data must be bytes or str, got {type(data).__name__}")
    with atomic_output(path, mode, force=force) as f:
        f.write(data)
