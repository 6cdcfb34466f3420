"""The MERL BRDF database ``.binary`` format (Matusik et al. 2003), isotropic materials.

Layout of a file (little-endian):

* three ``int32``: the dimensions ``(90, 90, 180)`` = (theta_h, theta_d, phi_d) cells;
* the R, G and B planes, each of ``90 * 90 * 180 = 1,458,000`` ``float64``, in that order.

Within a plane the cell ``(i, j, k)`` (theta_h, theta_d, phi_d indices) is stored at
``k + 180 * j + 180 * 90 * i``, i.e. a C-ordered array of shape ``(90, 90, 180)``.
The stored numbers are scaled: ``BRDF = stored * scale`` with the per-channel scales
:data:`MERL_SCALE` ``= (1/1500, 1.15/1500, 1.66/1500)``. Negative stored values mark invalid
cells (no measurement, or below the horizon).

Index formulas of the reference reader (``BRDFRead.cpp``, ``theta_half_index``,
``theta_diff_index``, ``phi_diff_index``), angles in radians:

* ``i = floor(sqrt(theta_h / (pi/2)) * 90)`` (non-linear: dense near the specular peak);
* ``j = floor(theta_d / (pi/2) * 90)``;
* ``k = floor(phi_d / pi * 180)``, after folding ``phi_d`` into ``[0, pi)`` with
  ``phi_d -> phi_d + pi`` when negative (reciprocity);

each clamped to the valid range. The Rusinkiewicz angles are those of
:func:`microfit.frames.rusinkiewicz_from_vectors` (the reference's
``std_coords_to_half_diff_coords``: ``d = R_y(-theta_h) R_z(-phi_h) wi``, with ``wi`` the
incident direction); ``phi_h`` is ignored (isotropy).

References
----------
W. Matusik, H. Pfister, M. Brand, L. McMillan, "A Data-Driven Reflectance Model",
ACM Transactions on Graphics 22(3), 2003. Reference reader ``BRDFRead.cpp`` distributed with
the MERL BRDF database.
S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF Representation",
Eurographics Workshop on Rendering, 1998.
"""

from __future__ import annotations

import numpy as np

from ..errors import MeasurementError
from .atomic import atomic_write
from .inputs import read_input

__all__ = [
    "MERL_SHAPE",
    "MERL_SCALE",
    "decode_merl",
    "read_merl",
    "write_merl",
    "merl_directions",
    "merl_cell_angles",
    "merl_cell_directions",
    "merl_index",
    "merl_lookup",
]

#: Cells along (theta_h, theta_d, phi_d).
MERL_SHAPE = (90, 90, 180)

#: ``BRDF = stored * MERL_SCALE[c]`` for the channels R, G, B (as in ``BRDFRead.cpp``).
MERL_SCALE = np.array([1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0], dtype=np.float64)

#: The stored number written for an invalid (NaN) cell.
INVALID_STORED = -1.0

_N_CELLS = MERL_SHAPE[0] * MERL_SHAPE[1] * MERL_SHAPE[2]  # 1,458,000
_HEADER_BYTES = 3 * 4
_FILE_BYTES = _HEADER_BYTES + 3 * _N_CELLS * 8
_HALF_PI = np.pi / 2.0

#: Slack (in index units) added before truncating an index, so that the cell angles of
#: :func:`merl_cell_angles` (the exact lower cell edges) map back to their own cell despite
#: rounding (e.g. ``sqrt(((i/90)**2 * pi/2) / (pi/2)) * 90`` can come out as ``i - 1e-14``).
_INDEX_SLACK = 1e-9


def _error(path, reason):
    return MeasurementError(reason, path=str(path))


def decode_merl(raw: bytes, path, invalid: str = "nan") -> np.ndarray:
    """The BRDF array of a MERL file's bytes, checked (see :func:`read_merl`).

    Parameters
    ----------
    raw : bytes
        The whole file.
    path : str or os.PathLike
        Named in error messages.
    invalid : {"nan", "keep"}
        As in :func:`read_merl`.
    """
    if invalid not in ("nan", "keep"):
        raise ValueError(f"read_merl: invalid must be 'nan' or 'keep', got {invalid!r}")
    if len(raw) < _HEADER_BYTES:
        raise _error(path, f"not a MERL .binary file: {len(raw)} bytes, too short for the header")
    dims = np.frombuffer(raw, dtype="<i4", count=3)
    if tuple(int(d) for d in dims) != MERL_SHAPE:
        raise _error(
            path,
            f"not an isotropic MERL .binary file: dimensions {tuple(int(d) for d in dims)}, "
            f"expected {MERL_SHAPE}",
        )
    if len(raw) != _FILE_BYTES:
        raise _error(
            path,
            f"MERL .binary file has {len(raw)} bytes, expected {_FILE_BYTES} "
            f"(12-byte header + 3 x {_N_CELLS} float64); truncated or padded?",
        )
    stored = np.frombuffer(raw, dtype="<f8", offset=_HEADER_BYTES, count=3 * _N_CELLS)
    rgb = stored.reshape((3,) + MERL_SHAPE) * MERL_SCALE[:, None, None, None]
    if invalid == "nan":
        rgb[~(rgb >= 0.0)] = np.nan  # negative (or NaN) = invalid
    return rgb.astype(np.float64, copy=False)


def read_merl(path, *, invalid: str = "nan") -> np.ndarray:
    """Read a MERL ``.binary`` BRDF file.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    invalid : {"nan", "keep"}
        ``"nan"`` (default): invalid cells (negative stored values) become NaN.
        ``"keep"``: return the scaled stored values as they are, negative marks included
        (``write_merl(read_merl(p, invalid="keep"))`` then reproduces the file's numbers).

    Returns
    -------
    ndarray, shape (3, 90, 90, 180), float64
        BRDF in 1/sr (``stored * MERL_SCALE``), indexed ``[channel, theta_h, theta_d, phi_d]``
        with channels R, G, B. The cell angles are :func:`merl_cell_angles`.

    Raises
    ------
    MeasurementError
        When the file is not an isotropic MERL file (wrong dimensions or size).
    """
    return decode_merl(read_input(path), path, invalid)


def _stored_from_brdf(rgb: np.ndarray) -> np.ndarray:
    """Stored numbers ``q`` with ``q * scale == rgb`` wherever such a float64 exists.

    ``rgb / scale`` is within an ulp or two of a solution; the map ``q -> fl(q * scale)`` is
    monotone, so stepping ``q`` one ulp at a time towards the target finds the exact preimage
    when there is one, and otherwise ends next to the target (the closest of the candidates
    seen is kept).
    """
    scale = np.broadcast_to(MERL_SCALE[:, None, None, None], rgb.shape)
    q = rgb / scale
    off = np.flatnonzero(q * scale != rgb)  # usually ~10 %: only those are searched
    if off.size:
        x, s = rgb.ravel()[off], scale.ravel()[off]
        cand = q.ravel()[off]
        best, best_err = cand, np.abs(cand * s - x)
        for _ in range(4):
            back = cand * s
            cand = np.where(back > x, np.nextafter(cand, -np.inf),
                            np.where(back < x, np.nextafter(cand, np.inf), cand))
            err = np.abs(cand * s - x)
            better = err < best_err
            best = np.where(better, cand, best)
            best_err = np.where(better, err, best_err)
        q.ravel()[off] = best
    return q


def write_merl(path, rgb, *, strict: bool = False, force: bool = False) -> np.ndarray:
    """Write a MERL ``.binary`` BRDF file with :func:`microfit.io.atomic.atomic_write`.

    The stored numbers are chosen so that :func:`read_merl` gives back exactly (bit for bit)
    what was passed wherever float64 allows it: every array that came from :func:`read_merl`
    (or from a previous :func:`write_merl`) round-trips exactly. For an arbitrary value there
    may be no float64 ``q`` with ``q * scale == value``; the nearest one is written and the
    return value says what a reader will get.

    Parameters
    ----------
    path : str or os.PathLike
        Output file.
    rgb : array_like, shape (3, 90, 90, 180)
        BRDF in 1/sr, ``[channel, theta_h, theta_d, phi_d]`` (R, G, B). NaN marks an invalid
        cell (stored as -1, a negative mark); negative values are written as they are (MERL's
        own invalid marks) and round-trip with ``read_merl(..., invalid="keep")``.
    strict : bool
        Raise ``ValueError`` instead of writing when some value is not exactly representable.
    force : bool
        Replace an existing file; when False (default) an existing file raises
        ``FileExistsError``.

    Returns
    -------
    ndarray, shape (3, 90, 90, 180)
        The values ``read_merl(path)`` will return (NaN at invalid cells).

    Raises
    ------
    ValueError
        For a wrong shape, an infinite value, or (``strict``) an inexact value.
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.shape != (3,) + MERL_SHAPE:
        raise ValueError(f"write_merl: rgb must have shape {(3,) + MERL_SHAPE}, got {rgb.shape}")
    if np.isinf(rgb).any():
        c, i, j, k = np.argwhere(np.isinf(rgb))[0]
        raise ValueError(f"write_merl: infinite value at [channel {c}, {i}, {j}, {k}]")
    invalid = np.isnan(rgb)
    target = np.where(invalid, 0.0, rgb)
    stored = _stored_from_brdf(target)
    back = stored * MERL_SCALE[:, None, None, None]
    inexact = back != target
    if strict and inexact.any():
        c, i, j, k = np.argwhere(inexact)[0]
        raise ValueError(
            f"write_merl: {int(inexact.sum())} values have no exact stored form, e.g. "
            f"{target[c, i, j, k]!r} at [channel {c}, {i}, {j}, {k}] reads back as "
            f"{back[c, i, j, k]!r}"
        )
    stored = np.where(invalid, INVALID_STORED, stored)
    payload = np.asarray(MERL_SHAPE, dtype="<i4").tobytes() + stored.astype("<f8").tobytes()
    atomic_write(path, payload, force=force)
    back = stored * MERL_SCALE[:, None, None, None]
    back[~(back >= 0.0)] = np.nan
    return back


def merl_cell_angles(*, offset: float = 0.0):
    """Rusinkiewicz angles of the MERL cells, the inverse of the index formulas.

    Parameters
    ----------
    offset : float
        Position within each cell in index units: 0 (default) gives the lower cell edge,
        the exact inverse of the reference's index formulas (``theta_h = (i/90)**2 pi/2``,
        ``theta_d = j/90 pi/2``, ``phi_d = k/180 pi``), so that cell ``(0, 0, 0)`` is the
        exact specular/normal configuration; 0.5 gives the cell centres (in index space).

    Returns
    -------
    theta_h, theta_d, phi_d : ndarray, shape (90, 90, 180), float64
        Radians; ``theta_h, theta_d`` in ``[0, pi/2)``, ``phi_d`` in ``[0, pi)``.
    """
    offset = float(offset)
    if not 0.0 <= offset < 1.0:
        raise ValueError(f"merl_cell_angles: offset must be in [0, 1), got {offset}")
    n_h, n_d, n_p = MERL_SHAPE
    u_h = (np.arange(n_h) + offset) / n_h
    theta_h = u_h * u_h * _HALF_PI
    theta_d = (np.arange(n_d) + offset) / n_d * _HALF_PI
    phi_d = (np.arange(n_p) + offset) / n_p * np.pi
    return tuple(
        np.ascontiguousarray(a)
        for a in np.broadcast_arrays(
            theta_h[:, None, None], theta_d[None, :, None], phi_d[None, None, :]
        )
    )


def merl_cell_directions(*, offset: float = 0.0):
    """``(wi, wo)`` unit vectors of every MERL cell, with ``phi_h = 0`` (isotropy).

    Uses :func:`microfit.frames.vectors_from_rusinkiewicz` in float64. Cells with
    ``theta_h + theta_d`` large have a direction below the horizon (``z <= 0``); callers
    filter them (:meth:`microfit.MeasurementTable.read_merl` does).

    Parameters
    ----------
    offset : float
        As in :func:`merl_cell_angles`.

    Returns
    -------
    wi, wo : ndarray, shape (90, 90, 180, 3), float64
    """
    return merl_directions(*merl_cell_angles(offset=offset))


_vectors_jit = None


def merl_directions(theta_h, theta_d, phi_d):
    """``(wi, wo)`` of Rusinkiewicz angles with ``phi_h = 0``, float64 whatever JAX's x64 flag.

    Parameters
    ----------
    theta_h, theta_d, phi_d : array_like
        Angles in radians (e.g. from :func:`merl_cell_angles`), broadcast together.

    Returns
    -------
    wi, wo : ndarray, shape (..., 3), float64
    """
    import jax

    from ..frames import vectors_from_rusinkiewicz

    global _vectors_jit
    if _vectors_jit is None:
        _vectors_jit = jax.jit(vectors_from_rusinkiewicz)
    with jax.enable_x64(True):
        wi, wo = _vectors_jit(
            np.asarray(theta_h, dtype=np.float64), 0.0,
            np.asarray(theta_d, dtype=np.float64), np.asarray(phi_d, dtype=np.float64),
        )
        wi = np.asarray(wi, dtype=np.float64)
        wo = np.asarray(wo, dtype=np.float64)
    return wi, wo


def merl_index(theta_h, theta_d, phi_d):
    """Cell indices ``(i, j, k)`` of Rusinkiewicz angles, as the reference reader computes them.

    Follows ``theta_half_index``, ``theta_diff_index`` and ``phi_diff_index`` of
    ``BRDFRead.cpp`` (truncation, clamping, ``phi_d`` folded by ``+pi`` when negative), with
    a slack of 1e-9 index units before truncating so that :func:`merl_cell_angles` maps back
    to its own cells exactly.

    Parameters
    ----------
    theta_h, theta_d, phi_d : array_like
        Radians (broadcast together); ``phi_d`` in ``(-pi, pi]``.

    Returns
    -------
    i, j, k : ndarray of int64
    """
    theta_h, theta_d, phi_d = np.broadcast_arrays(
        np.asarray(theta_h, dtype=np.float64),
        np.asarray(theta_d, dtype=np.float64),
        np.asarray(phi_d, dtype=np.float64),
    )
    n_h, n_d, n_p = MERL_SHAPE
    u = np.sqrt(np.maximum(theta_h, 0.0) / _HALF_PI * n_h * n_h)
    i = np.clip(np.floor(u + _INDEX_SLACK), 0, n_h - 1).astype(np.int64)
    j = np.clip(np.floor(theta_d / _HALF_PI * n_d + _INDEX_SLACK), 0, n_d - 1).astype(np.int64)
    phi = np.where(phi_d < 0.0, phi_d + np.pi, phi_d)
    k = np.clip(np.floor(phi / np.pi * n_p + _INDEX_SLACK), 0, n_p - 1).astype(np.int64)
    return i, j, k


def merl_lookup(rgb, wi, wo):
    """Tabulated BRDF at directions (nearest-cell lookup, as ``lookup_brdf_val``).

    Parameters
    ----------
    rgb : array_like, shape (3, 90, 90, 180)
        As returned by :func:`read_merl`.
    wi, wo : array_like, shape (..., 3)
        Unit directions in the local frame.

    Returns
    -------
    ndarray, shape (..., 3)
        R, G, B values (NaN where the cell is invalid).
    """
    import jax

    from ..frames import rusinkiewicz_from_vectors

    rgb = np.asarray(rgb, dtype=np.float64)
    with jax.enable_x64(True):
        theta_h, _, theta_d, phi_d = rusinkiewicz_from_vectors(
            np.asarray(wi, dtype=np.float64), np.asarray(wo, dtype=np.float64)
        )
        theta_h, theta_d, phi_d = (np.asarray(a) for a in (theta_h, theta_d, phi_d))
    i, j, k = merl_index(theta_h, theta_d, phi_d)
    return np.moveaxis(rgb[:, i, j, k], 0, -1)
