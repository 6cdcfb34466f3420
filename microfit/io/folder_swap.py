"""A folder replaced whole: a fresh sibling filled, then swapped in (:func:`atomic_directory`).

:func:`atomic_directory` gives a fresh sibling folder to fill; when the block ends without
error it takes the place of the target folder (the old one, with ``force``, is removed only
after the swap), so a failed run leaves the previous finished folder intact. The swap itself
is :func:`exchange_directories` (``renameat2(RENAME_EXCHANGE)`` where Linux has it).
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import shutil
import stat
from pathlib import Path

from ..errors import SpecialFileError, file_kind, os_error, printable
from .atomic_rename import TEMP_NAME_TRIES, fsync_dir, lookup, require_folder

__all__ = ["atomic_directory", "exchange_directories"]


def _check_directory_target(path, force):
    """The folder to replace (symlinks followed) and whether it exists."""
    shown, real, st = lookup(path)
    if st is not None:
        if not stat.S_ISDIR(st.st_mode):
            raise os_error(FileExistsError if stat.S_ISREG(st.st_mode) else SpecialFileError,
                           errno.ENOTDIR, f"{shown}: is {file_kind(st.st_mode)}, not a "
                           "folder; refusing to replace it")
        if not force:
            raise os_error(FileExistsError, errno.EEXIST, f"{shown}: already exists (use "
                           "--force / force=True to replace it)")
    require_folder(shown, real)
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
    for _ in range(TEMP_NAME_TRIES):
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
        fsync_dir(real.parent)
    finally:
        if fresh.exists():
            shutil.rmtree(fresh, ignore_errors=True)
