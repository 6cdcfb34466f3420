"""Writers: the measurement CSV (microfit's schema), the JSON truth sidecar, MERL ``.binary``.

Nothing is lost: every file is written by microfit's one atomic writer
(:mod:`microfit.io.atomic`: a temporary file in the target folder renamed into place, the
ordinary file mode); an existing output is refused unless ``force=True``. Outputs are byte-deterministic: no timestamps, no absolute paths, fixed
number formats.

The CSV follows :mod:`microfit.io.csv_schema`: comment lines (``#``), the directives
``# units: deg|rad`` and ``# quantity: brdf|brdf_cos``, a header row of named columns, then one
row per sample. Directions are written as angles (``theta_i,phi_i,theta_o,phi_o``; ``phi`` in
``[0, 360)`` degrees or ``[0, 2 pi)`` radians) or as unit vectors; values as ``r,g,b`` (or
``value`` for one channel), with ``sigma_r,sigma_g,sigma_b`` (or ``sigma``) when the noise model
defines them. Invalid samples are written as ``nan`` or as the negative mark ``-1``.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from microfit.io import csv_schema
from microfit.io.atomic import atomic_write, check_target

__all__ = [
    "DIRECTION_FORMATS",
    "check_outputs",
    "quantize_directions",
    "csv_columns",
    "format_csv",
    "write_csv",
    "sidecar_path",
    "dump_sidecar",
    "write_merl_atomic",
]

#: Digits after the decimal point of written directions, per format (and unit).
DIRECTION_FORMATS = {("angles", "deg"): 6, ("angles", "rad"): 9, ("vectors", None): 10}

#: Significant digits of values and sigmas.
VALUE_DIGITS = 9
SIGMA_DIGITS = 6


def check_outputs(paths, force):
    """Refuse what the writes would refuse, before the first one: existing files (unless
    ``force``), folders, FIFOs and devices, missing folders (see :mod:`microfit.io.atomic`)."""
    for p in paths:
        check_target(p, force=force)


def _fixed(x, digits):
    """Fixed-point with ``digits`` decimals, trailing zeros dropped (``10.000000`` -> ``10``)."""
    s = f"{x:.{digits}f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def quantize_directions(wi, wo, directions="angles", units="deg"):
    """Round directions to what the CSV holds, and read them back as the reader would.

    The truth is evaluated on the read-back directions, so a noise-free table is exactly the
    model on its own rows (up to the value digits).

    Returns
    -------
    columns : tuple of str
        Direction column names.
    text : list of list of str
        Formatted direction fields per row.
    wi_q, wo_q : ndarray, shape (N, 3)
        Unit vectors of the written directions.
    """
    from .geometries import angles, vectors

    wi = np.asarray(wi, np.float64)
    wo = np.asarray(wo, np.float64)
    if directions == "angles":
        if units not in csv_schema.UNITS:
            raise ValueError(f"units must be one of {csv_schema.UNITS}, got {units!r}")
        digits = DIRECTION_FORMATS[("angles", units)]
        conv = np.degrees if units == "deg" else (lambda a: a)
        full = 360.0 if units == "deg" else 2.0 * math.pi
        ti, pi_ = angles(wi)
        to, po = angles(wo)
        cols = [conv(ti), conv(pi_), conv(to), conv(po)]
        text_cols = []
        for j, c in enumerate(cols):
            c = np.round(c, digits)
            if j in (1, 3):
                c = np.where(c >= full, c - full, c)
            text_cols.append([_fixed(v, digits) for v in c])
        vals = np.array([[float(v) for v in col] for col in text_cols])
        back = np.radians(vals) if units == "deg" else vals
        wi_q = vectors(back[0], back[1])
        wo_q = vectors(back[2], back[3])
        columns = csv_schema.ANGLE_COLUMNS
    elif directions == "vectors":
        digits = DIRECTION_FORMATS[("vectors", None)]
        both = np.concatenate([wi, wo], axis=1)
        text_cols = [[_fixed(v, digits) for v in both[:, j]] for j in range(6)]
        vals = np.array([[float(v) for v in col] for col in text_cols]).T
        wi_q = vals[:, :3] / np.linalg.norm(vals[:, :3], axis=1, keepdims=True)
        wo_q = vals[:, 3:] / np.linalg.norm(vals[:, 3:], axis=1, keepdims=True)
        columns = csv_schema.VECTOR_COLUMNS
    else:
        raise ValueError(f"directions must be 'angles' or 'vectors', got {directions!r}")
    text = [list(row) for row in zip(*text_cols)]
    return columns, text, wi_q, wo_q


def _num(x, digits):
    if math.isnan(x):
        return "nan"
    if x == -1.0:
        return "-1"
    s = f"{x:.{digits}g}"
    return "0" if s == "-0" else s


def csv_columns(direction_columns, n_channels, has_sigma):
    """The header of a table: direction columns, value columns, sigma columns if any."""
    if n_channels == 3:
        vcols, scols = csv_schema.RGB_COLUMNS, csv_schema.SIGMA_RGB_COLUMNS
    elif n_channels == 1:
        vcols, scols = csv_schema.MONO_COLUMNS, csv_schema.SIGMA_MONO_COLUMNS
    else:
        raise ValueError(f"the CSV schema holds 1 or 3 channels, got {n_channels}")
    return list(direction_columns) + list(vcols) + (list(scols) if has_sigma else [])


def format_csv(direction_columns, direction_text, values, sigma=None, units="deg",
               quantity="brdf", comments=()):
    """The CSV text of a table (see the module docstring).

    Parameters
    ----------
    direction_columns, direction_text
        From :func:`quantize_directions`.
    values : ndarray, shape (N, C)
        BRDF values (or ``f cos(theta_i)`` for ``quantity="brdf_cos"``), ``C`` 1 or 3.
    sigma : ndarray, shape (N, C), optional
    comments : sequence of str
        Free comment lines (written after ``#``; must not look like directives).
    """
    values = np.asarray(values, np.float64)
    n, c = values.shape
    if quantity not in csv_schema.QUANTITIES:
        raise ValueError(f"quantity must be one of {csv_schema.QUANTITIES}, got {quantity!r}")
    header = csv_columns(direction_columns, c, sigma is not None)
    lines = []
    for line in comments:
        key = line.split(":", 1)[0].strip()
        if ":" in line and key in csv_schema.DIRECTIVES:
            raise ValueError(f"comment {line!r} would read as a directive")
        lines.append(f"# {line}")
    if direction_columns == csv_schema.ANGLE_COLUMNS:
        lines.append(f"# units: {units}")
    lines.append(f"# quantity: {quantity}")
    lines.append(",".join(header))
    vtext = [[_num(v, VALUE_DIGITS) for v in row] for row in values.tolist()]
    stext = (
        [[_num(v, SIGMA_DIGITS) for v in row] for row in np.asarray(sigma).tolist()]
        if sigma is not None
        else [[]] * n
    )
    for d, v, s in zip(direction_text, vtext, stext):
        lines.append(",".join(d + v + s))
    return "\n".join(lines) + "\n"


def write_csv(path, text, force=False):
    """Write CSV text atomically; returns the SHA-256 of the bytes written."""
    data = text.encode("utf-8")
    atomic_write(path, data, force=force)
    return hashlib.sha256(data).hexdigest()


#: The truth sidecar's suffix: ``gold.csv`` -> ``gold.truth.json`` (``gold.json`` is the
#: natural name of the table's fit, ``microfit fit gold.csv -o gold.json``).
SIDECAR_SUFFIX = ".truth.json"


def sidecar_path(path):
    """The truth sidecar of ``gold.csv`` (or ``gold.binary``): ``gold.truth.json``."""
    return Path(path).with_suffix(SIDECAR_SUFFIX)


def _json(obj, indent=0):
    pad = "  " * (indent + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{pad}{json.dumps(str(k))}: {_json(v, indent + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(obj, (list, tuple)):
        if all(not isinstance(v, (dict, list, tuple)) for v in obj):
            return "[" + ", ".join(json.dumps(v, allow_nan=False) for v in obj) + "]"
        items = [pad + _json(v, indent + 1) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(obj, allow_nan=False)


def dump_sidecar(sidecar: dict) -> bytes:
    """Serialise a sidecar deterministically: 2-space indent, keys in insertion order, lists of
    numbers on one line, no NaN."""
    return (_json(sidecar) + "\n").encode("utf-8")


def write_merl_atomic(path, rgb, force=False):
    """Write a MERL ``.binary`` with :func:`microfit.io.merl.write_merl` (itself atomic).

    ``rgb`` has shape (3, 90, 90, 180): BRDF values per (theta_h, theta_d, phi_d) cell, NaN
    where invalid (stored as MERL's negative mark). Returns the SHA-256 of the file.
    """
    from microfit.io.merl import write_merl

    path = Path(path)
    write_merl(path, rgb, force=force)
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()
