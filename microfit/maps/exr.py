"""OpenEXR images of captures and parameter maps: write whole, read by rows.

Images are single-part scanline files with 32-bit float channels, ZIP-compressed (16
scanlines per block), so a band of rows is read without decoding the rest of the file.
Writing goes through :func:`microfit.io.atomic.atomic_path` (a temporary file beside the
target, renamed over it). Reading a band of rows uses the scanline-range reader of the
OpenEXR Python bindings (``InputFile.channel(name, type, first, last)``); the whole-image
``OpenEXR.File`` API would decode every row.

This module imports OpenEXR; ``import microfit`` does not import it.

References
----------
Academy Software Foundation, OpenEXR 3 Python bindings, https://openexr.com/en/latest/python.html.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import Imath
import OpenEXR

from ..io.atomic import atomic_path

__all__ = ["write_exr", "exr_info", "read_exr_rows", "ExrError"]

_FLOAT = Imath.PixelType(Imath.PixelType.FLOAT)


class ExrError(ValueError):
    """An EXR file that cannot be used; the message names the file and what is wrong."""


def write_exr(path, channels, *, attributes=None, force=False):
    """Write ``channels`` (name -> ``(H, W)`` array) as float32 to the EXR file ``path``.

    ``attributes`` (name -> str) go into the header. Atomic; an existing file is replaced
    only with ``force`` (``FileExistsError`` otherwise).
    """
    data = {name: np.ascontiguousarray(arr, dtype=np.float32) for name, arr in channels.items()}
    shapes = {a.shape for a in data.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"{path}: channels must be 2-D arrays of one shape, got {shapes}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(attributes or {})
    with atomic_path(path, force=force) as tmp:
        with OpenEXR.File(header, data) as out:
            out.write(str(tmp))
    return Path(path)


def exr_info(path):
    """``(height, width, channel names, attributes)`` of an EXR file, from its header only."""
    path = Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: image file not found")
    try:
        handle = OpenEXR.InputFile(str(path))
    except Exception as exc:  # OpenEXR raises plain exceptions with its own text
        raise ExrError(f"{path}: not a readable OpenEXR file ({exc})") from None
    try:
        header = handle.header()
    finally:
        handle.close()
    box = header["dataWindow"]
    width, height = box.max.x - box.min.x + 1, box.max.y - box.min.y + 1
    attrs = {k: v for k, v in header.items() if isinstance(v, (str, bytes))}
    return height, width, tuple(header["channels"]), attrs


def read_exr_rows(path, names, first, last):
    """Rows ``first..last`` (inclusive) of the channels ``names``: ``(rows, W, len(names))``."""
    handle = OpenEXR.InputFile(str(path))
    try:
        header = handle.header()
        box = header["dataWindow"]
        width = box.max.x - box.min.x + 1
        out = np.empty((last - first + 1, width, len(names)), np.float32)
        for k, name in enumerate(names):
            raw = handle.channel(name, _FLOAT, box.min.y + first, box.min.y + last)
            out[:, :, k] = np.frombuffer(raw, np.float32).reshape(last - first + 1, width)
    finally:
        handle.close()
    return out
