"""Errors of bad input, and terminal-safe text for the messages that report them.

:class:`MeasurementError` and :class:`MeasurementWarning` live here, below every module that
raises them (the table, the CSV and MERL readers), so none of those needs another's module.
:func:`printable` escapes what a user supplied (a header name, a path, an option value)
before it goes into a message: a file's ESC or BEL bytes must not reach the terminal.
"""

from __future__ import annotations

import stat
import unicodedata

__all__ = ["MeasurementError", "MeasurementWarning", "SpecialFileError", "file_kind", "os_error",
           "printable"]

#: Escapes Python's ``repr`` uses for the common control characters.
_NAMED_ESCAPES = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}
#: Unicode categories escaped by :func:`printable`: control, format (e.g. bidi overrides),
#: surrogate, private use, unassigned, line and paragraph separators.
_UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"})


def printable(text) -> str:
    """``text`` with every control character escaped as ``repr`` would write it.

    Parameters
    ----------
    text : object
        Converted with ``str`` first.

    Returns
    -------
    str
        The text unchanged where it is printable (letters of any script, digits, spaces,
        punctuation, backslashes included); each control, format, surrogate, private-use,
        unassigned or line/paragraph-separator character becomes ``\\n``, ``\\r``, ``\\t``,
        ``\\xNN``, ``\\uNNNN`` or ``\\UNNNNNNNN`` (ESC -> ``\\x1b``, NUL -> ``\\x00``, the
        right-to-left override U+202E -> ``\\u202e``). No quotes are added.

    Examples
    --------
    >>> printable("r\\x1b[31mg")
    'r\\\\x1b[31mg'
    >>> printable("θ_i")
    'θ_i'
    """
    text = str(text)
    if text.isprintable():
        return text
    out = []
    for ch in text:
        if ch in _NAMED_ESCAPES:
            out.append(_NAMED_ESCAPES[ch])
        elif ch != " " and unicodedata.category(ch) in _UNSAFE_CATEGORIES:
            code = ord(ch)
            out.append(f"\\x{code:02x}" if code < 0x100
                       else f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}")
        else:
            out.append(ch)
    return "".join(out)


class MeasurementError(ValueError):
    """Invalid measurement data, with its location.

    The message is ``"<file or source>, line L, column 'c': <reason>"``, each user-supplied
    part (path, column name) passed through :func:`printable`.

    Attributes
    ----------
    reason : str
        What is wrong, including the offending value.
    path : str or None
        The file (None for arrays).
    line : int or None
        1-based line number in the file, as an editor shows it.
    row : int or None
        0-based row index (arrays, or a MERL cell count).
    column : str or None
        Column name.
    value : object
        The offending value (the cell's text for a CSV file), when there is one.
    source : str or None
        Where the data came from when there is no file (e.g. ``"from_arrays"``).
    """

    def __init__(self, reason, *, path=None, line=None, row=None, column=None, value=None,
                 source=None):
        self.reason = reason
        self.path = None if path is None else str(path)
        self.line = line
        self.row = row
        self.column = column
        self.value = value
        self.source = source
        super().__init__(self._format())

    def _format(self) -> str:
        parts = []
        if self.path is not None:
            parts.append(printable(self.path))
        elif self.source is not None:
            parts.append(printable(self.source))
        if self.line is not None:
            parts.append(f"line {self.line}")
        elif self.row is not None:
            parts.append(f"row {self.row}")
        if self.column is not None:
            parts.append(f"column '{printable(self.column)}'")
        where = ", ".join(parts)
        reason = printable(self.reason)
        return f"{where}: {reason}" if where else reason

    def __reduce__(self):
        kwargs = dict(path=self.path, line=self.line, row=self.row, column=self.column,
                      value=self.value, source=self.source)
        return (_rebuild_error, (self.reason, kwargs))


def _rebuild_error(reason, kwargs):
    return MeasurementError(reason, **kwargs)


class MeasurementWarning(UserWarning):
    """Emitted when invalid rows are dropped (``drop_invalid=True``)."""


class SpecialFileError(OSError):
    """A target (or an input) that exists but is not a regular file: FIFO, device, socket."""


def file_kind(mode: int) -> str:
    """A short description of a non-regular file type from ``os.stat(...).st_mode``.

    Parameters
    ----------
    mode : int
        ``st_mode`` of the file.

    Returns
    -------
    str
        ``"a FIFO (named pipe)"``, ``"a character device"``, ``"a block device"``,
        ``"a socket"``, ``"a directory"`` or ``"not a regular file"``.
    """
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISDIR(mode):
        return "a directory"
    return "not a regular file"


def os_error(cls, code, message):
    """An ``OSError`` subclass instance whose ``str`` is ``message`` alone.

    ``cls(errno, message)`` would print as ``[Errno 17] message``; this sets ``errno`` and
    keeps the one-line message a command prints as it is.

    Parameters
    ----------
    cls : type
        ``FileExistsError``, ``FileNotFoundError``, :class:`SpecialFileError`, ...
    code : int
        An ``errno`` value.
    message : str
        The whole message (user-supplied parts already passed through :func:`printable`).
    """
    err = cls(message)
    err.errno = code
    return err
