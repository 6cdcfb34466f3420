"""Export and load the directional-albedo table as OpenEXR (e.g. for a game engine).

The image is ``n_mu`` pixels wide and ``n_r`` high: pixel ``(x = i, y = j)`` holds
``E(mu = s_i^2, alpha = r_j^2)`` with ``s`` and ``r`` uniform on ``[0, 1]`` (so a texture
lookup at ``(sqrt(mu), sqrt(alpha))`` in normalised coordinates, with texel centres on the
nodes, reproduces the table). Channels, one pair per NDF:

* ``<ndf>.E``: the directional albedo;
* ``<ndf>.E_avg``: ``E_avg(alpha)``, the same value along each row.

The header carries the metadata: ``microfit:axes`` (the formula above),
``microfit:ndfs``, ``microfit:n_mu``, ``microfit:n_r``, ``microfit:s`` and ``microfit:r``
(the nodes), ``microfit:masking``, ``microfit:quadrature``, ``microfit:interpolation`` and
``microfit:source``. Pixels are 32-bit floats (relative precision 6e-8, far below the
table's accuracy), ZIP-compressed.

This module imports OpenEXR (the 3.x ``OpenEXR.File`` API); ``import microfit`` does not
import it.

References
----------
Academy Software Foundation, OpenEXR 3 Python bindings (``OpenEXR.File``,
``OpenEXR.Channel``), https://openexr.com/en/latest/python.html.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import numpy as np

import OpenEXR

from ..energy import AlbedoLUT, load_lut
from ..errors import SpecialFileError, file_kind, os_error, printable
from .atomic import atomic_path, check_target

__all__ = ["export_lut", "load_lut_exr"]

_PREFIX = "microfit:"
_AXES = "pixel (x=i, y=j) = E(mu = s[i]^2, alpha = r[j]^2); s, r uniform on [0, 1]"


def export_lut(path, lut: AlbedoLUT | None = None, *, force: bool = False) -> Path:
    """Write the albedo table (default: the shipped one) to the OpenEXR file ``path``.

    The file is written atomically by :func:`microfit.io.atomic.atomic_path` (missing folders
    are created first). Raises ``FileExistsError`` if ``path`` exists and ``force`` is false.
    """
    path = Path(path)
    if path.parent.is_dir():  # refuse an existing output before the work
        check_target(path, force=force)
    lut = load_lut() if lut is None else lut
    ndfs = tuple(lut.E)
    n_r, n_mu = lut.E[ndfs[0]].shape
    channels = {}
    for name in ndfs:
        channels[f"{name}.E"] = np.ascontiguousarray(lut.E[name], dtype=np.float32)
        rows = np.asarray(lut.E_avg[name], dtype=np.float32)[:, None]
        channels[f"{name}.E_avg"] = np.ascontiguousarray(np.broadcast_to(rows, (n_r, n_mu)))
    header = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        _PREFIX + "axes": _AXES,
        _PREFIX + "ndfs": ",".join(ndfs),
        _PREFIX + "n_mu": int(n_mu),
        _PREFIX + "n_r": int(n_r),
        _PREFIX + "s": [float(v) for v in np.sqrt(lut.mu)],
        _PREFIX + "r": [float(v) for v in lut.r],
        _PREFIX + "source": "microfit (scripts/make_albedo_lut.py)",
    }
    for key in ("masking", "quadrature", "interpolation", "quantity"):
        if key in lut.meta:
            header[_PREFIX + key] = str(lut.meta[key])
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, force=force) as tmp:
        with OpenEXR.File(header, channels) as exr_file:
            exr_file.write(str(tmp))
    return path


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
        exr_file = OpenEXR.File(str(path))
    except RuntimeError as exc:  # OpenEXR reports a bad file as RuntimeError
        raise os_error(OSError, errno.EINVAL, f"{printable(path)}: not an OpenEXR file "
                       f"({printable(exc)})") from None
    with exr_file:
        header = exr_file.header()
        channels = exr_file.channels()
        missing = [k for k in ("ndfs", "n_mu", "n_r") if _PREFIX + k not in header]
        if missing:
            raise ValueError(
                f"{path}: not a microfit albedo table (header lacks "
                + ", ".join(_PREFIX + k for k in missing)
                + ")"
            )
        ndfs = tuple(str(header[_PREFIX + "ndfs"]).split(","))
        n_mu, n_r = int(header[_PREFIX + "n_mu"]), int(header[_PREFIX + "n_r"])
        E, E_avg = {}, {}
        for name in ndfs:
            for channel in (f"{name}.E", f"{name}.E_avg"):
                if channel not in channels:
                    raise ValueError(f"{path}: channel {channel!r} is missing")
            E[name] = np.asarray(channels[f"{name}.E"].pixels, dtype=np.float64)
            E_avg[name] = np.asarray(channels[f"{name}.E_avg"].pixels, dtype=np.float64)[:, 0]
            if E[name].shape != (n_r, n_mu):
                raise ValueError(
                    f"{path}: channel {name}.E has shape {E[name].shape}, "
                    f"header says ({n_r}, {n_mu})"
                )
        meta = {
            key[len(_PREFIX):]: value for key, value in header.items() if key.startswith(_PREFIX)
        }
    s = np.linspace(0.0, 1.0, n_mu)
    return AlbedoLUT(mu=s * s, r=np.linspace(0.0, 1.0, n_r), E=E, E_avg=E_avg, meta=meta)
