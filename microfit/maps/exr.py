"""OpenEXR images of captures and parameter maps: write whole or by bands, read by rows.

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

__all__ = ["write_exr", "write_exr_bands", "exr_info", "read_exr_rows", "ExrError"]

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


def write_exr_bands(path, height, width, bands, *, attributes=None, force=False):
    """Write an EXR file band by band of rows, so only one band is ever held.

    ``bands`` yields dicts (channel name -> ``(rows, width)`` array), top to bottom, with the
    same names each time and ``height`` rows in all. The file is what :func:`write_exr`
    writes for the whole image (float32, ZIP, scanlines; ``attributes`` strings in the
    header), through the classic scanline writer (``OutputFile.writePixels``). Atomic;
    ``force`` as in :func:`write_exr`; a wrong band shape or row count is a ``ValueError``
    and leaves nothing behind.
    """
    done = 0
    with atomic_path(path, force=force) as tmp:
        handle = None
        try:
            for band in bands:
                data = {n: np.ascontiguousarray(a, dtype=np.float32) for n, a in band.items()}
                shapes = {a.shape for a in data.values()}
                rows = next(iter(shapes))[0] if len(shapes) == 1 else -1
                if rows < 1 or shapes != {(rows, width)} or done + rows > height:
                    raise ValueError(f"{path}: bands must be (rows, {width}) arrays of one "
                                     f"shape covering {height} rows, got {shapes}")
                if handle is None:
                    header = OpenEXR.Header(width, height)
                    header["channels"] = {n: Imath.Channel(_FLOAT) for n in data}
                    header["compression"] = Imath.Compression(Imath.Compression.ZIP_COMPRESSION)
                    for key, value in (attributes or {}).items():
                        header[key] = str(value).encode()  # bytes: a string attribute
                    names = set(data)
                    handle = OpenEXR.OutputFile(str(tmp), header)
                if set(data) != names:
                    raise ValueError(f"{path}: every band needs the channels {sorted(names)}")
                handle.writePixels({n: a.tobytes() for n, a in data.items()}, rows)
                done += rows
        finally:
            if handle is not None:
                handle.close()
        if done != height:
            raise ValueError(f"{path}: bands cover {done} of {height} rows")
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
