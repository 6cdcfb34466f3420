"""The last step of every atomic write: a finished temporary file moved into place.

The primitives the one-file writer (:mod:`microfit.io.atomic`), the set writer
(:mod:`microfit.io.atomic_set`) and the folder swap (:mod:`microfit.io.folder_swap`) share:
the target with links followed, its folder checked, the move (a hard link without ``force``,
so a file that appeared meanwhile is not clobbered; ``os.replace`` with it), the folder synced.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from ..errors import os_error, printable

__all__ = ["TEMP_NAME_TRIES", "commit", "fsync_dir", "lookup", "require_folder"]

#: Attempts at a fresh temporary name before giving up (names are 64 random bits each).
TEMP_NAME_TRIES = 16


def lookup(path):
    """``(shown, real, st)``: the path as messages show it, with links followed, and its
    ``os.stat`` (None when it does not exist yet)."""
    real = Path(os.path.realpath(path))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        st = None
    return printable(os.fspath(path)), real, st


def require_folder(shown, real):
    """The target's folder exists (else ``FileNotFoundError`` naming it)."""
    if not real.parent.is_dir():
        raise os_error(FileNotFoundError, errno.ENOENT,
                       f"{shown}: folder {printable(real.parent)} does not exist")


def fsync_dir(folder):
    """``fsync`` the folder (where the file system can), so a rename in it is durable."""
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


def commit(tmp, real, path, keep_mode, force):
    """Move the finished temporary file ``tmp`` to ``real`` (see the notes of
    :mod:`microfit.io.atomic`): a hard link without ``force``, ``os.replace`` with it."""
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
    fsync_dir(real.parent)
