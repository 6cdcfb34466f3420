"""The ``maps.json`` of a ``microfit fit-maps`` folder (``microfit.maps/1``): a validated reader.

Read as a fit document is (:mod:`microfit.io.strict_json`: size-limited strict JSON, nesting
and arrays bounded), then checked for what a reader uses (types, ranges, file names inside
the folder). The writer is :mod:`microfit.maps.writer`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .strict_json import MAX_CHANNELS, FitDocumentError, json_path, read_strict_json

__all__ = ["MAPS_FORMAT", "MAX_MAP_SIDE", "read_maps_document", "validate_maps_document"]

#: The format tag of a ``microfit fit-maps`` folder's ``maps.json``.
MAPS_FORMAT = "microfit.maps/1"
#: Texels per side a maps document may describe.
MAX_MAP_SIDE = 1 << 16


def _expect(doc, source, parts, kind, test=None, reason=None):
    """The value at ``parts`` if it is of ``kind`` (and passes ``test``); else an error."""
    value = doc
    for i, part in enumerate(parts):
        present = (isinstance(value, dict) and part in value) or (
            isinstance(value, list) and isinstance(part, int) and part < len(value))
        if not present:
            raise FitDocumentError(source, json_path(parts[:i + 1]), "missing")
        value = value[part]
    ok = isinstance(value, kind) and (kind is bool or not isinstance(value, bool))
    if not ok:
        shown = "null" if value is None else json.dumps(value)[:40]
        name = {int: "an integer", bool: "true or false", str: "a string", dict: "an object",
                list: "an array"}.get(kind, "of the right type")
        raise FitDocumentError(source, json_path(parts), f"{shown} is not {name}")
    if test is not None and not test(value):
        raise FitDocumentError(source, json_path(parts), f"{json.dumps(value)[:40]} {reason}")
    return value


def _relative_file(name):
    """A file name inside the maps folder: relative, no ``..``, no NUL or control character."""
    parts = Path(name).parts
    return (bool(name) and not Path(name).is_absolute() and ".." not in parts
            and all(ch.isprintable() for ch in name))


def validate_maps_document(doc, source="<document>", *, complete=True):
    """Check a parsed ``maps.json`` (``microfit.maps/1``) before any of it is used.

    Types and ranges of what a reader uses: ``format``, ``complete`` (must be ``true`` when
    ``complete``), ``width``/``height`` (integers in [1, 65536]), ``channels`` (strings),
    ``model`` (ndf, masking, fresnel strings; anisotropic, diffuse, multiscatter booleans)
    and ``files`` (each ``{"file": a relative name inside the folder, "channels": [...]}``).

    Returns
    -------
    dict
        ``doc``.

    Raises
    ------
    FitDocumentError
        Naming the file and the JSON path, e.g. ``maps.json: width: null is not an integer``.
    """
    if not isinstance(doc, dict):
        raise FitDocumentError(source, "", f"a JSON {type(doc).__name__}, not an object")
    fmt = _expect(doc, source, ("format",), str)
    if fmt != MAPS_FORMAT:
        raise FitDocumentError(source, "format", f"{fmt!r}, expected {MAPS_FORMAT!r}")
    done = _expect(doc, source, ("complete",), bool)
    if complete and not done:
        raise FitDocumentError(source, "complete", "false: not marked complete; the fit "
                               "has not finished")
    for key in ("width", "height"):
        _expect(doc, source, (key,), int, lambda v: 1 <= v <= MAX_MAP_SIDE,
                f"is outside [1, {MAX_MAP_SIDE}]")
    channels = _expect(doc, source, ("channels",), list,
                       lambda v: 1 <= len(v) <= MAX_CHANNELS, f"needs 1 to {MAX_CHANNELS} names")
    for i in range(len(channels)):
        _expect(doc, source, ("channels", i), str)
    for key in ("ndf", "masking", "fresnel"):
        _expect(doc, source, ("model", key), str)
    for key in ("anisotropic", "diffuse", "multiscatter"):
        _expect(doc, source, ("model", key), bool)
    files = _expect(doc, source, ("files",), dict)
    for name in files:
        _expect(doc, source, ("files", name), dict)
        _expect(doc, source, ("files", name, "file"), str, _relative_file,
                "is not a file name inside the maps folder")
        chans = _expect(doc, source, ("files", name, "channels"), list)
        for i in range(len(chans)):
            _expect(doc, source, ("files", name, "channels", i), str)
    return doc


def read_maps_document(path, *, complete=True):
    """The validated ``maps.json`` at ``path`` (:func:`validate_maps_document`), as a dict.

    The file is read as a fit document is: regular files only, at most
    ``MAX_DOCUMENT_BYTES``, strict UTF-8 JSON without duplicate keys, nesting and arrays
    bounded (no ``RecursionError``), every number finite.

    Raises
    ------
    FitDocumentError
        Naming the file and the JSON path.
    OSError
        The file cannot be read (:func:`microfit.io.inputs.read_input`).
    """
    source = os.fspath(path)
    return validate_maps_document(read_strict_json(path, source), source, complete=complete)
