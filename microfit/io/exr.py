"""OpenEXR images: the one EXR module of microfit (captures, parameter maps, the albedo table).

Images are single-part scanline files with 32-bit float channels, ZIP-compressed (16
scanlines per block), so a band of rows is read without decoding the rest of the file. One
OpenEXR API throughout, the scanline one of the Python bindings (``OpenEXR.InputFile``,
``OpenEXR.OutputFile``, ``Imath`` channel types): it reads a range of rows
(``InputFile.channel(name, type, first, last)``) where the whole-image ``OpenEXR.File`` API
decodes every row. Writing goes through :func:`microfit.io.atomic.atomic_path` (a temporary
file beside the target, renamed over it). Reading checks the file is a regular file, its size
and channel types; a truncated file or a corrupt chunk is an :class:`ExrError`, never zeros
(OpenEXR has no checksums: flipped bytes of a chunk stored uncompressed read as other
numbers), and the lines the OpenEXR C library prints itself are caught into that one error.

The albedo table (:func:`export_lut`, :func:`load_lut_exr`) is an image ``n_mu`` pixels wide
and ``n_r`` high: pixel ``(x = i, y = j)`` holds ``E(mu = s_i^2, alpha = r_j^2)`` with ``s``
and ``r`` uniform on ``[0, 1]`` (so a texture lookup at ``(sqrt(mu), sqrt(alpha))`` in
normalised coordinates, with texel centres on the nodes, reproduces the table). Channels, one
pair per NDF: ``<ndf>.E`` the directional albedo, ``<ndf>.E_avg`` ``E_avg(alpha)`` (the same
value along each row). String attributes carry the metadata: ``microfit:axes``,
``microfit:ndfs``, ``microfit:n_mu``, ``microfit:n_r``, ``microfit:s`` and ``microfit:r``
(the nodes, comma-separated), ``microfit:masking``, ``microfit:quadrature``,
``microfit:interpolation`` and ``microfit:source``.

This module imports OpenEXR; ``import microfit`` does not import it.

References
----------
Academy Software Foundation, OpenEXR 3 Python bindings, https://openexr.com/en/latest/python.html.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import sys
import tempfile
from pathlib import Path

import numpy as np

import Imath
import OpenEXR

from ..energy import AlbedoLUT, load_lut
from ..errors import SpecialFileError, file_kind, os_error, printable
from .atomic import atomic_path, check_target

__all__ = ["write_exr", "write_exr_bands", "exr_info", "read_exr_rows", "ExrError",
           "export_lut", "load_lut_exr", "MAX_SIDE"]

_FLOAT = Imath.PixelType(Imath.PixelType.FLOAT)
_HALF = Imath.PixelType(Imath.PixelType.HALF)
#: Images larger than this many pixels on a side are refused (a capture's own limit).
MAX_SIDE = 1 << 16


class ExrError(ValueError):
    """An EXR file that cannot be used; the message names the file and what is wrong."""


def write_exr(path, channels, *, attributes=None, force=False):
    """Write ``channels`` (name -> ``(H, W)`` array) as float32 to the EXR file ``path``.

    ``attributes`` (name -> str) go into the header as string attributes. Atomic; an
    existing file is replaced only with ``force`` (``FileExistsError`` otherwise). The file
    is :func:`write_exr_bands`'s with one band.
    """
    data = {name: np.ascontiguousarray(arr, dtype=np.float32) for name, arr in channels.items()}
    shapes = {a.shape for a in data.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"{path}: channels must be 2-D arrays of one shape, got {shapes}")
    height, width = next(iter(shapes))
    return write_exr_bands(path, height, width, [data], attributes=attributes, force=force)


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


# ---------------------------------------------------------------------- the albedo table
_PREFIX = "microfit:"
_AXES = "pixel (x=i, y=j) = E(mu = s[i]^2, alpha = r[j]^2); s, r uniform on [0, 1]"


def export_lut(path, lut: AlbedoLUT | None = None, *, force: bool = False) -> Path:
    """Write the albedo table (default: the shipped one) to the OpenEXR file ``path``.

    The file is written atomically (missing folders are created first). Raises
    ``FileExistsError`` if ``path`` exists and ``force`` is false.
    """
    path = Path(path)
    if path.parent.is_dir():  # refuse an existing output before the work
        check_target(path, force=force)
    lut = load_lut() if lut is None else lut
    ndfs = tuple(lut.E)
    n_r, n_mu = lut.E[ndfs[0]].shape
    channels = {}
    for name in ndfs:
        channels[f"{name}.E"] = np.asarray(lut.E[name], dtype=np.float32)
        rows = np.asarray(lut.E_avg[name], dtype=np.float32)[:, None]
        channels[f"{name}.E_avg"] = np.broadcast_to(rows, (n_r, n_mu))
    header = {
        _PREFIX + "axes": _AXES,
        _PREFIX + "ndfs": ",".join(ndfs),
        _PREFIX + "n_mu": str(int(n_mu)),
        _PREFIX + "n_r": str(int(n_r)),
        _PREFIX + "s": ",".join(repr(float(v)) for v in np.sqrt(lut.mu)),
        _PREFIX + "r": ",".join(repr(float(v)) for v in lut.r),
        _PREFIX + "source": "microfit (scripts/make_albedo_lut.py)",
    }
    for key in ("masking", "quadrature", "interpolation", "quantity"):
        if key in lut.meta:
            header[_PREFIX + key] = str(lut.meta[key])
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_exr(path, channels, attributes=header, force=force)


def load_lut_exr(path) -> AlbedoLUT:
    """Read a table written by :func:`export_lut` (values as float64 from the 32-bit pixels).

    Raises ``ValueError`` naming the file if it lacks the microfit metadata or a channel,
    ``OSError`` naming it if it is no OpenEXR file (or a FIFO, a device: nothing is read).
    """
    path = Path(path)
    mode = os.stat(path).st_mode
    if not stat.S_ISREG(mode):
        raise os_error(SpecialFileError, errno.EINVAL, f"{printable(path)}: is "
                       f"{file_kind(mode)}, not a regular file; refusing to read it")
    try:
        height, width, names, attrs = exr_info(path)
    except ExrError as exc:
        raise os_error(OSError, errno.EINVAL, printable(exc)) from None
    header = {k: v.decode("utf-8", "replace") if isinstance(v, bytes) else v
              for k, v in attrs.items()}
    missing = [k for k in ("ndfs", "n_mu", "n_r") if _PREFIX + k not in header]
    if missing:
        raise ValueError(f"{path}: not a microfit albedo table (header lacks "
                         + ", ".join(_PREFIX + k for k in missing) + ")")
    ndfs = tuple(str(header[_PREFIX + "ndfs"]).split(","))
    try:
        n_mu, n_r = int(header[_PREFIX + "n_mu"]), int(header[_PREFIX + "n_r"])
    except ValueError:
        raise ValueError(f"{path}: microfit:n_mu / microfit:n_r are not integers") from None
    if (height, width) != (n_r, n_mu):
        raise ValueError(f"{path}: the image is {width} x {height}, the header says "
                         f"({n_r}, {n_mu})")
    wanted = [c for name in ndfs for c in (f"{name}.E", f"{name}.E_avg")]
    for channel in wanted:
        if channel not in names:
            raise ValueError(f"{path}: channel {channel!r} is missing")
    pixels = read_exr_rows(path, wanted, 0, height - 1).astype(np.float64)
    E, E_avg = {}, {}
    for k, name in enumerate(ndfs):
        E[name] = pixels[:, :, 2 * k]
        E_avg[name] = pixels[:, 0, 2 * k + 1]
    meta = {key[len(_PREFIX):]: value for key, value in header.items()
            if key.startswith(_PREFIX)}
    s = np.linspace(0.0, 1.0, n_mu)
    return AlbedoLUT(mu=s * s, r=np.linspace(0.0, 1.0, n_r), E=E, E_avg=E_avg, meta=meta)
