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

Sets of files and folders (their own modules, their names re-exported here):

* :func:`atomic_set` (:mod:`microfit.io.atomic_set`) writes several files as one: every write
  above inside its block is staged and all are moved into place together, or none;
* :func:`atomic_directory` (:mod:`microfit.io.folder_swap`) gives a fresh sibling folder to
  fill, swapped in for the target folder when the block ends without error.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import stat

from ..errors import SpecialFileError, file_kind, os_error, printable
from .atomic_rename import TEMP_NAME_TRIES, lookup, require_folder
from .atomic_set import UndeclaredOutputError as UndeclaredOutputError  # re-exported
from .atomic_set import atomic_set as atomic_set
from .atomic_set import current_set, finish
from .folder_swap import atomic_directory as atomic_directory  # re-exported
from .folder_swap import exchange_directories as exchange_directories

__all__ = ["UndeclaredOutputError", "atomic_directory", "atomic_output", "atomic_path",
           "atomic_set", "atomic_write", "check_target", "exchange_directories"]

#: Permission bits asked for a new file; the kernel takes the umask off, as for ``open``.
_NEW_FILE_MODE = 0o666


def _target(path, force):
    """The file to replace (symlinks followed) and the mode to give it (None: from umask)."""
    shown, real, st = lookup(path)
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise os_error(IsADirectoryError, errno.EISDIR, f"{shown}: is a directory, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise os_error(SpecialFileError, errno.EINVAL, f"{shown}: is "
                         f"{file_kind(st.st_mode)}, not a regular file; refusing to write to it")
        if not force:
            raise os_error(FileExistsError, errno.EEXIST, f"{shown}: already exists (use "
                         f"--force / force=True to overwrite)")
    require_folder(shown, real)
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
    for _ in range(TEMP_NAME_TRIES):
        tmp = real.parent / f".{real.name}.{secrets.token_hex(8)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0),
                         _NEW_FILE_MODE)
        except FileExistsError:
            continue
        return fd, tmp
    raise os_error(FileExistsError, errno.EEXIST,
                 f"{printable(real)}: no free temporary file name in {printable(real.parent)}")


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
    tx = current_set()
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
        staged = finish(tx, tmp, real, path, keep_mode, force)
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
    tx = current_set()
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
        staged = finish(tx, tmp, real, path, keep_mode, force)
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
