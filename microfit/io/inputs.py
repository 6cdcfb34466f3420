"""Reading an input file: regular files only, refused with one line otherwise.

A FIFO as input would block the reader until someone writes to it, and a character device
such as ``/dev/zero`` would be read until memory runs out. :func:`read_input` opens the file
without blocking, checks on the open descriptor (no race with a swapped file) that it is a
regular file, and only then reads it.
"""

from __future__ import annotations

import errno
import os
import stat

from ..errors import SpecialFileError, file_kind, os_error, printable

__all__ = ["read_input"]


def read_input(path) -> bytes:
    """The bytes of the regular file at ``path`` (symlinks followed).

    Parameters
    ----------
    path : str or os.PathLike
        The input file.

    Returns
    -------
    bytes

    Raises
    ------
    SpecialFileError
        ``path`` is a FIFO, a character or block device or a socket (nothing is read).
    IsADirectoryError
        ``path`` is a folder.
    FileNotFoundError, PermissionError
        As ``open`` raises them.
    """
    shown = printable(os.fspath(path))
    # O_NONBLOCK: opening a FIFO for reading returns at once instead of waiting for a writer.
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise os_error(IsADirectoryError, errno.EISDIR,
                           f"{shown}: is a directory, not a file")
        if not stat.S_ISREG(mode):
            raise os_error(SpecialFileError, errno.EINVAL,
                           f"{shown}: is {file_kind(mode)}, not a regular file; refusing to "
                           f"read it")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=True) as f:
            fd = None
            return f.read()
    finally:
        if fd is not None:
            os.close(fd)
