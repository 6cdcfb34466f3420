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

import contextlib
import os
import stat
import sys
import tempfile
from pathlib import Path

import numpy as np

import Imath
import OpenEXR

from ..io.atomic import atomic_path

__all__ = ["write_exr", "write_exr_bands", "exr_info", "read_exr_rows", "ExrError"]

_FLOAT = Imath.PixelType(Imath.PixelType.FLOAT)
_HALF = Imath.PixelType(Imath.PixelType.HALF)
#: Images larger than this many pixels on a side are refused (a capture's own limit).
MAX_SIDE = 1 << 16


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


@contextlib.contextmanager
def _library_messages(sink):
    """Catch what the OpenEXR C library prints on file descriptor 2 into ``sink`` (a list),
    so a bad file is one line of ours, not the library's lines plus ours."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read(4096).decode("utf-8", "replace")
            sink.extend(line.strip() for line in text.splitlines() if line.strip())


def _why(exc, said):
    """The clearest reason of an OpenEXR failure: the library's own first line, if any."""
    for line in said:
        if "EXR_ERR" in line:
            return line.split(": ", 1)[-1][:200]
    return str(exc)[:200] or type(exc).__name__


def _open(path):
    """An ``OpenEXR.InputFile`` of the regular file ``path`` (ExrError otherwise)."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise ExrError(f"{path}: image file not found") from None
    except OSError as exc:
        raise ExrError(f"{path}: cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(mode):
        raise ExrError(f"{path}: is not a regular file (a folder, FIFO or device)")
    said = []
    try:
        with _library_messages(said):
            return OpenEXR.InputFile(str(path))
    except Exception as exc:  # OpenEXR raises plain exceptions with its own text
        raise ExrError(f"{path}: not a readable OpenEXR file ({_why(exc, said)})") from None


def _window(path, header):
    box = header["dataWindow"]
    width, height = box.max.x - box.min.x + 1, box.max.y - box.min.y + 1
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise ExrError(f"{path}: image size {width} x {height} is outside [1, {MAX_SIDE}]")
    return box, height, width


def exr_info(path):
    """``(height, width, channel names, attributes)`` of an EXR file, from its header only.

    Raises :class:`ExrError` for a missing or special file, a file OpenEXR cannot open, a
    size outside ``[1, MAX_SIDE]`` or channels that are not half or float pixels.
    """
    path = Path(path)
    handle = _open(path)
    try:
        header = handle.header()
    finally:
        handle.close()
    _, height, width = _window(path, header)
    bad = [name for name, chan in header["channels"].items()
           if chan.type not in (_FLOAT, _HALF)]
    if bad:
        raise ExrError(f"{path}: channel(s) {', '.join(sorted(bad))} hold integers, not "
                       "half or float pixels")
    attrs = {k: v for k, v in header.items() if isinstance(v, (str, bytes))}
    return height, width, tuple(header["channels"]), attrs


def read_exr_rows(path, names, first, last):
    """Rows ``first..last`` (inclusive) of the channels ``names``: ``(rows, W, len(names))``.

    A truncated file or a corrupt chunk is an :class:`ExrError` naming the file and the rows
    (never zeros in their place).
    """
    path = Path(path)
    handle = _open(path)
    said = []
    try:
        header = handle.header()
        box, height, width = _window(path, header)
        if not 0 <= first <= last < height:
            raise ExrError(f"{path}: rows {first}..{last} outside the image's {height} rows")
        lacking = [n for n in names if n not in header["channels"]]
        if lacking:
            raise ExrError(f"{path}: lacks channel(s) {', '.join(lacking)}")
        rows = last - first + 1
        out = np.empty((rows, width, len(names)), np.float32)
        for k, name in enumerate(names):
            with _library_messages(said):
                raw = handle.channel(name, _FLOAT, box.min.y + first, box.min.y + last)
            if len(raw) != rows * width * 4:
                raise ExrError(f"{path}: channel {name} rows {first}..{last}: got {len(raw)} "
                               f"bytes, expected {rows * width * 4}")
            out[:, :, k] = np.frombuffer(raw, np.float32).reshape(rows, width)
    except ExrError:
        raise
    except Exception as exc:  # noqa: BLE001 -- OpenEXR's plain exceptions
        raise ExrError(f"{path}: rows {first}..{last} cannot be read, the file is truncated "
                       f"or corrupt ({_why(exc, said)})") from None
    finally:
        handle.close()
    return out
