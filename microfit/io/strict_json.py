"""A JSON document read without trusting it: the reader the fit and maps documents share.

A size limit on the file, strict UTF-8 JSON (no ``NaN``/``Infinity``, no duplicate keys),
nesting depth and array lengths bounded, every number finite; every error a
:class:`FitDocumentError` naming the file and the JSON path (the fit document's reader:
:mod:`microfit.io.fit_json`; the maps folder's: :mod:`microfit.io.maps_json`).
"""

from __future__ import annotations

import json
import math
import os

from ..errors import printable

__all__ = ["FitDocumentError", "MAX_ARRAY_LENGTH", "MAX_CHANNELS", "MAX_DEPTH",
           "MAX_DOCUMENT_BYTES", "check_structure", "json_path", "read_strict_json"]

#: A fit document is tens of kilobytes; a larger file is refused before it is parsed.
MAX_DOCUMENT_BYTES = 4 << 20
#: No array of a fit document is longer (channels, covariance rows, diagnostics lists).
MAX_ARRAY_LENGTH = 4096
#: Objects and arrays nested deeper than this are refused (the schema needs about 6).
MAX_DEPTH = 32
#: Channels of a table a document may describe.
MAX_CHANNELS = 64


class FitDocumentError(ValueError):
    """A document that is not valid: a ``microfit.fit/1`` fit document, or a maps folder's
    ``maps.json``.

    The message is ``"<file>: <JSON path>: <reason>"`` (the path omitted for the whole
    document), each part escaped for the terminal.

    Attributes
    ----------
    path : str
        The file (or a description of the source).
    where : str
        The JSON path, e.g. ``parameters.f0.value[1]`` (empty for the document as a whole).
    reason : str
    """

    def __init__(self, path, where, reason):
        self.path, self.where, self.reason = str(path), where, reason
        parts = [printable(self.path)] + ([printable(where)] if where else [])
        super().__init__(": ".join(parts + [printable(reason)]))


def json_path(parts):
    """A JSON path as text: ``parameters.f0.value[1]``."""
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _no_constant(name):
    raise ValueError(f"{name} is not JSON (non-finite numbers are written as null)")


def _unique_keys(pairs):
    obj = {}
    for key, value in pairs:
        if key in obj:
            raise ValueError(f"key {key!r} appears twice in one object")
        obj[key] = value
    return obj


def check_structure(doc, source):
    """Depth, array lengths and finite numbers, iteratively (no recursion on hostile input)."""
    stack = [(doc, (), 1)]
    while stack:
        value, parts, depth = stack.pop()
        if isinstance(value, (dict, list)) and depth > MAX_DEPTH:
            raise FitDocumentError(source, json_path(parts), f"nested deeper than {MAX_DEPTH}")
        if isinstance(value, dict):
            stack.extend((v, parts + (k,), depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            if len(value) > MAX_ARRAY_LENGTH:
                raise FitDocumentError(source, json_path(parts), f"array of {len(value)} entries "
                                       f"(at most {MAX_ARRAY_LENGTH})")
            stack.extend((v, parts + (i,), depth + 1) for i, v in enumerate(value))
        elif isinstance(value, float) and not math.isfinite(value):
            raise FitDocumentError(source, json_path(parts), "number too large for a float")


def read_strict_json(path, source):
    """The parsed document at ``path``: size-limited, UTF-8, strict JSON, unique keys,
    nesting and arrays bounded (a :class:`FitDocumentError` otherwise)."""
    from .inputs import read_input

    try:
        size = os.stat(path).st_size
    except OSError:
        size = 0  # read_input reports it
    if size > MAX_DOCUMENT_BYTES:
        raise FitDocumentError(source, "", f"{size} bytes (a fit document is at most "
                               f"{MAX_DOCUMENT_BYTES})")
    data = read_input(path)
    if len(data) > MAX_DOCUMENT_BYTES:
        raise FitDocumentError(source, "", f"more than {MAX_DOCUMENT_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise FitDocumentError(source, "", f"not UTF-8 text (byte {err.start})") from None
    try:
        doc = json.loads(text, parse_constant=_no_constant, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as err:
        raise FitDocumentError(source, "", f"not valid JSON (line {err.lineno}, column "
                               f"{err.colno}: {err.msg})") from None
    except ValueError as err:
        raise FitDocumentError(source, "", f"not valid JSON ({err})") from None
    except RecursionError:
        raise FitDocumentError(source, "", f"nested deeper than {MAX_DEPTH}") from None
    check_structure(doc, source)
    return doc
