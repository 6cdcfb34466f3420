"""The measurement CSV file: reader and validator (schema: :mod:`.csv_schema`).

:func:`read_table_csv` checks a file completely before anything uses it and raises
:class:`~microfit.errors.MeasurementError` naming the file, the line (1-based, as an editor
shows it), the column and the offending value, e.g.::

    scan.csv, line 17, column 'g': negative BRDF value -0.25

It returns the validated arrays as a :class:`CsvContent`;
:meth:`microfit.MeasurementTable.read_csv` builds the table from them. The fast path parses
the body with ``numpy.loadtxt``; the cell-by-cell parse runs only to locate an error.
:func:`microfit.io.csv_writer.write_table_csv` writes a table back.
"""

from __future__ import annotations

import difflib
import hashlib
import re
import warnings
from typing import NamedTuple

import numpy as np

from ..errors import MeasurementError, printable
from ..frames import spherical_to_vector
from . import csv_schema as schema
from .inputs import read_input

__all__ = ["CsvContent", "read_table_csv", "parse_table_csv"]

_HALF_PI = np.pi / 2.0
_TWO_PI = 2.0 * np.pi
#: Slack of the "these angles look like radians / degrees" tests, in radians.
_ANGLE_SLACK = 1e-6
_DIRECTIVE_RE = re.compile(r"#\s*([A-Za-z_]+)\s*:\s*(.*?)\s*$")


class CsvContent(NamedTuple):
    """The validated content of a measurement CSV file (the fields of a MeasurementTable).

    ``values`` and ``sigma`` are in 1/sr (divided by ``cos(theta_i)`` for
    ``# quantity: brdf_cos``); ``drop_note`` is the warning text when rows were dropped.
    """

    wi: np.ndarray
    wo: np.ndarray
    values: np.ndarray
    sigma: np.ndarray | None
    weight: np.ndarray | None
    channels: tuple
    path: str
    sha256: str
    n_dropped: int
    drop_note: str | None


def read_table_csv(path, *, drop_invalid: bool = False, units: str | None = None) -> CsvContent:
    """Read and validate a measurement CSV file.

    Parameters and checks as :meth:`microfit.MeasurementTable.read_csv`; the file must be a
    regular file (a FIFO or a device is refused: :func:`microfit.io.inputs.read_input`).
    """
    return parse_table_csv(read_input(path), str(path), drop_invalid=drop_invalid, units=units)


def _suggest(name, choices):
    if name in schema.COLUMN_ALIASES and schema.COLUMN_ALIASES[name] in choices:
        return f" (did you mean '{schema.COLUMN_ALIASES[name]}'?)"
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.6)
    if not close and name.lower() in choices:
        close = [name.lower()]
    return f" (did you mean '{close[0]}'?)" if close else ""


class _Csv:
    """The state of one CSV parse: the file's lines, and errors located in them."""

    def __init__(self, path, lines):
        self.path = path
        self.lines = lines
        self.directives = {}  # key -> (value, line number)

    def error(self, reason, *, line=None, column=None, value=None):
        return MeasurementError(reason, path=self.path, line=line, column=column, value=value)

    def directive(self, text, lineno):
        m = _DIRECTIVE_RE.match(text)
        if m is None or m.group(1).lower() not in schema.DIRECTIVES:
            return  # an ordinary comment
        key, value = m.group(1).lower(), m.group(2)
        allowed = schema.DIRECTIVES[key]
        if value.lower() not in allowed:
            raise self.error(
                f"bad value {value!r} in the '# {key}:' directive; expected one of "
                f"{', '.join(allowed)}{_suggest(value.lower(), allowed)}",
                line=lineno, value=value)
        value = value.lower()
        if key in self.directives and self.directives[key][0] != value:
            first, first_line = self.directives[key]
            raise self.error(
                f"conflicting '# {key}:' directives: '{first}' on line {first_line}, "
                f"'{value}' here", line=lineno, value=value)
        self.directives.setdefault(key, (value, lineno))


def _looks_numeric(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


def _header_layout(csv, names, lineno):
    """Validate the header; return a dict of role -> tuple of column indices."""
    if names and names[0].startswith("\ufeff"):
        names[0] = names[0][1:]
    for pos, name in enumerate(names):
        if name == "":
            raise csv.error(f"empty column name at position {pos + 1} of the header "
                            f"(a stray comma?)", line=lineno)
    if all(_looks_numeric(n) for n in names):
        raise csv.error(
            "no header row: the first line that is not a comment looks like data; it must "
            "name the columns, e.g. 'theta_i,phi_i,theta_o,phi_o,r,g,b'", line=lineno)
    if len(names) == 1:
        for sep, word in ((";", "semicolons"), ("\t", "tabs"), (" ", "spaces")):
            if sep in names[0]:
                raise csv.error(f"the header has one column {names[0]!r}: columns must be "
                                f"separated by commas, not {word}", line=lineno)
    seen = {}
    for pos, name in enumerate(names):
        if name in seen:
            raise csv.error(f"duplicate column (positions {seen[name] + 1} and {pos + 1})",
                            line=lineno, column=name)
        seen[name] = pos
    for name in names:
        if name not in schema.ALL_COLUMNS:
            raise csv.error(
                f"unknown column{_suggest(name, schema.ALL_COLUMNS)}; the schema's columns "
                f"are {', '.join(schema.ALL_COLUMNS)}", line=lineno, column=name)
    present = set(names)

    def group(cols, what):
        have = [c for c in cols if c in present]
        if have and len(have) != len(cols):
            missing = [c for c in cols if c not in present]
            raise csv.error(
                f"missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                f"({what} need all of {', '.join(cols)})", line=lineno, column=missing[0])
        return bool(have)

    has_angles = group(schema.ANGLE_COLUMNS, "directions as angles")
    has_vectors = group(schema.VECTOR_COLUMNS, "directions as vectors")
    if has_angles and has_vectors:
        raise csv.error("directions given both as angles (theta_i, ...) and as vectors "
                        "(wi_x, ...); keep one set", line=lineno, column="wi_x")
    if not (has_angles or has_vectors):
        raise csv.error("missing direction columns: give theta_i, phi_i, theta_o, phi_o or "
                        "wi_x, wi_y, wi_z, wo_x, wo_y, wo_z", line=lineno)
    has_rgb = group(schema.RGB_COLUMNS, "RGB values")
    has_mono = "value" in present
    if has_rgb and has_mono:
        raise csv.error("values given both as r, g, b and as value; keep one", line=lineno,
                        column="value")
    if not (has_rgb or has_mono):
        raise csv.error("missing value columns: give r, g, b (BRDF, linear RGB) or value",
                        line=lineno)
    has_sigma_rgb = group(schema.SIGMA_RGB_COLUMNS, "per-channel sigmas")
    has_sigma = "sigma" in present
    has_weight = "weight" in present
    if has_sigma_rgb and has_sigma:
        raise csv.error("sigma given both per channel (sigma_r, ...) and as one sigma; keep "
                        "one", line=lineno, column="sigma")
    if has_sigma_rgb and has_mono:
        raise csv.error("per-channel sigmas sigma_r, sigma_g, sigma_b with a monochrome "
                        "value column; use sigma", line=lineno, column="sigma_r")
    if (has_sigma or has_sigma_rgb) and has_weight:
        raise csv.error("give sigma or weight, not both", line=lineno, column="weight")
    idx = {n: i for i, n in enumerate(names)}
    layout = {
        "form": "angles" if has_angles else "vectors",
        "dirs": tuple(idx[c] for c in (schema.ANGLE_COLUMNS if has_angles
                                        else schema.VECTOR_COLUMNS)),
        "values": tuple(idx[c] for c in (schema.RGB_COLUMNS if has_rgb
                                          else schema.MONO_COLUMNS)),
        "channels": schema.RGB_COLUMNS if has_rgb else schema.MONO_COLUMNS,
        "sigma": (tuple(idx[c] for c in schema.SIGMA_RGB_COLUMNS) if has_sigma_rgb
                  else (idx["sigma"],) if has_sigma else None),
        "weight": idx["weight"] if has_weight else None,
    }
    return layout


def _scan_cells(csv, data_lines, linenos, names):
    """The slow path: parse cell by cell and raise at the first bad one."""
    ncols = len(names)
    out = np.empty((len(data_lines), ncols), dtype=np.float64)
    for r, text in enumerate(data_lines):
        cells = text.split(",")
        if len(cells) != ncols:
            if len(cells) < ncols:
                missing = names[len(cells):]
                raise csv.error(
                    f"ragged row: {len(cells)} cells, the header has {ncols}; missing "
                    f"{', '.join(missing)}", line=int(linenos[r]), column=missing[0])
            extra = ",".join(cells[ncols:]).strip()
            raise csv.error(
                f"ragged row: {len(cells)} cells, the header has {ncols} (extra: {extra!r}; "
                f"a trailing comma?)", line=int(linenos[r]), column=names[-1], value=extra)
        for c, cell in enumerate(cells):
            try:
                # float() accepts "1_000", "３０" and "٣٠"; the fast path (loadtxt) does not
                if "_" in cell or not cell.isascii():
                    raise ValueError(cell)
                out[r, c] = float(cell)
            except ValueError:
                cell = cell.strip()
                what = "empty cell" if cell == "" else f"not a number: {cell!r}"
                if cell and not cell.isascii():
                    what += " (numbers are written in ASCII digits)"
                if "#" in cell:
                    what += " (comments must be whole lines starting with '#')"
                raise csv.error(what, line=int(linenos[r]), column=names[c],
                                value=cell) from None
    return out


def _loadtxt(lines, ncols):
    """``lines`` parsed by numpy's C reader, or None unless every line is one row of ``ncols``
    numbers (the cell-by-cell :func:`_scan_cells` then finds and reports the problem)."""
    if not lines:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data = np.loadtxt(lines, delimiter=",", dtype=np.float64, ndmin=2, comments=None)
    except (ValueError, TypeError):
        return None
    return data if data.shape == (len(lines), ncols) else None


def parse_table_csv(raw: bytes, path, *, drop_invalid: bool = False,
                    units: str | None = None) -> CsvContent:
    """Validate and parse the bytes of a measurement CSV file (see :func:`read_table_csv`)."""
    path = str(path)
    sha256 = hashlib.sha256(raw).hexdigest()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise MeasurementError(f"not UTF-8 text (byte 0x{raw[exc.start]:02x})", path=path,
                               line=line) from None
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    csv = _Csv(path, lines)
    if units is not None and units not in schema.UNITS:
        raise ValueError(f"read_csv: units must be one of {schema.UNITS}, got {units!r}")

    # Comments and directives before the header, then the header.
    header_idx = None
    for i, s in enumerate(lines):
        st = s.strip()
        if not st:
            continue
        if st.startswith("#"):
            csv.directive(st, i + 1)
            continue
        header_idx = i
        break
    if header_idx is None:
        raise csv.error("empty file: no header row" if not any(s.strip() for s in lines)
                        else "no header row (only comments)")
    header_line = header_idx + 1
    names = [n.strip() for n in lines[header_idx].split(",")]
    layout = _header_layout(csv, names, header_line)

    # Data lines; comment and blank lines among them are skipped (line numbers kept).
    body = lines[header_idx + 1:]
    ncols = len(names)
    linenos = np.arange(header_idx + 2, header_idx + 2 + len(body))
    # Fast path: loadtxt on every line. It returns one row per line only when no line is
    # blank (loadtxt skips those) or a comment (a parse error), so then there are none.
    data = _loadtxt(body, ncols)
    if data is None:
        special = [i for i, s in enumerate(body) if not s or s[0] in "# \t"]
        skip = []
        for i in special:
            st = body[i].strip()
            if not st:
                skip.append(i)
            elif st.startswith("#"):
                csv.directive(st, header_idx + 2 + i)
                skip.append(i)
        if skip:
            keep = np.ones(len(body), dtype=bool)
            keep[skip] = False
            linenos = linenos[keep]
            body = [body[i] for i in np.flatnonzero(keep)]
        if not body:
            raise csv.error("no data rows after the header", line=header_line)
        data = _loadtxt(body, ncols) if skip else None
        if data is None:
            data = _scan_cells(csv, body, linenos, names)

    # Directives.
    file_units, units_line = csv.directives.get("units", (None, None))
    quantity = csv.directives.get("quantity", ("brdf", None))[0]
    if units is not None and file_units is not None and units != file_units:
        raise csv.error(f"the file declares '# units: {file_units}' but units={units!r} was "
                        f"passed", line=units_line, value=file_units)
    unit = units or file_units or "deg"
    check_units = units is None

    n = data.shape[0]
    finite = np.isfinite(data)
    row_ok = finite.all(axis=1)

    def raw_cell(r, c):
        return body[r].split(",")[c].strip()

    problems = []  # (row, order, column index, reason); the first of each check
    bad = np.zeros(n, dtype=bool)

    def check(order, mask2d, cols, reason):
        """mask2d: (n, len(cols)) bad cells of the columns ``cols``."""
        nonlocal bad
        rows = mask2d.any(axis=1)
        if rows.any():
            r = int(np.argmax(rows))
            c = cols[int(np.argmax(mask2d[r]))]
            problems.append((r, order, c, reason(r, c)))
            bad |= rows

    check(0, ~finite, list(range(ncols)),
          lambda r, c: f"not a finite number: {raw_cell(r, c)}")

    if layout["form"] == "angles":
        ti, pi_, to, po = layout["dirs"]
        theta = data[:, [ti, to]]
        phi = data[:, [pi_, po]]
        if unit == "deg":
            theta_r, phi_r = np.deg2rad(theta), np.deg2rad(phi)
        else:
            theta_r, phi_r = theta, phi
        if check_units:
            _check_units(csv, unit, file_units is not None, units_line, header_line,
                         theta[row_ok], phi[row_ok], names, (ti, to))
        unit_word = "degrees" if unit == "deg" else "radians"
        check(1, theta < 0, [ti, to],
              lambda r, c: f"negative polar angle {raw_cell(r, c)}; theta is measured from "
                           f"the normal, in [0, {'90' if unit == 'deg' else 'pi/2'})")
        horizon = 90.0 if unit == "deg" else _HALF_PI
        hint = ("" if unit == "deg" else
                "; if the angles are degrees, declare '# units: deg'")
        check(2, theta >= horizon, [ti, to],
              lambda r, c: f"direction at or below the horizon: theta = {raw_cell(r, c)} "
                           f"{unit_word} (must be < {'90' if unit == 'deg' else 'pi/2'})"
                           f"{hint}")
        with np.errstate(invalid="ignore"):
            wi = spherical_to_vector(theta_r[:, 0], phi_r[:, 0], xp=np)
            wo = spherical_to_vector(theta_r[:, 1], phi_r[:, 1], xp=np)
    else:
        cols = layout["dirs"]
        wi = data[:, list(cols[:3])]
        wo = data[:, list(cols[3:])]
        tol = schema.UNIT_VECTOR_TOLERANCE
        for k, (w, prefix) in enumerate(((wi, "wi"), (wo, "wo"))):
            zc = cols[3 * k + 2]
            check(2, (w[:, 2] <= 0.0)[:, None], [zc],
                  lambda r, c, p=prefix: f"direction at or below the horizon: {p}_z = "
                                         f"{raw_cell(r, c)} (must be > 0)")
        for k, (w, prefix) in enumerate(((wi, "wi"), (wo, "wo"))):
            with np.errstate(invalid="ignore"):
                norm = np.sqrt(np.sum(w * w, axis=1))
            xc = cols[3 * k]
            check(3, (np.abs(norm - 1.0) > tol)[:, None], [xc],
                  lambda r, c, p=prefix, w=w, norm=norm, k=k: (
                      f"not a unit vector: ({p}_x, {p}_y, {p}_z) = ("
                      + ", ".join(raw_cell(r, cc) for cc in cols[3 * k:3 * k + 3])
                      + f") has length {norm[r]:.6g} (tolerance {tol:g})"))
        with np.errstate(invalid="ignore"):
            wi = schema.renormalize(wi)
            wo = schema.renormalize(wo)

    vcols = list(layout["values"])
    values = data[:, vcols]
    check(4, values < 0.0, vcols, lambda r, c: f"negative BRDF value {raw_cell(r, c)}")
    sigma = None
    if layout["sigma"] is not None:
        scols = list(layout["sigma"])
        sigma = data[:, scols]
        check(5, sigma <= 0.0, scols, lambda r, c: f"sigma must be > 0, got {raw_cell(r, c)}")
        if sigma.shape[1] != values.shape[1]:
            sigma = np.broadcast_to(sigma, values.shape).copy()
    weight = None
    if layout["weight"] is not None:
        wc = layout["weight"]
        weight = data[:, wc]
        check(6, (weight < 0.0)[:, None], [wc],
              lambda r, c: f"weight must be >= 0, got {raw_cell(r, c)}")

    n_dropped = 0
    note = None
    if problems:
        r, _, c, reason = min(problems)
        first = csv.error(reason, line=int(linenos[r]), column=names[c], value=raw_cell(r, c))
        if not drop_invalid:
            raise first
        keep = ~bad
        n_dropped = int(bad.sum())
        if n_dropped == n:
            raise csv.error(f"no valid rows: all {n} rows are invalid (the first: line "
                            f"{first.line}, column '{first.column}': {first.reason})")
        note = (f"{printable(path)}: dropped {n_dropped} of {n} rows as invalid (the first: "
                f"line {first.line}, column '{printable(first.column)}': "
                f"{printable(first.reason)})")
        wi, wo, values = wi[keep], wo[keep], values[keep]
        sigma = None if sigma is None else sigma[keep]
        weight = None if weight is None else weight[keep]
    if weight is not None and not (weight > 0).any():
        raise csv.error("all weights are zero", column="weight", line=header_line)
    if quantity == "brdf_cos":
        cos_i = wi[:, 2:3]
        values = values / cos_i
        if sigma is not None:
            sigma = sigma / cos_i
    return CsvContent(wi=wi, wo=wo, values=values, sigma=sigma, weight=weight,
                      channels=layout["channels"], path=path, sha256=sha256,
                      n_dropped=n_dropped, drop_note=note)


def _check_units(csv, unit, declared, units_line, header_line, theta, phi, names, theta_cols):
    """Reject angles in the wrong unit (structural: raises also with ``drop_invalid``)."""
    if theta.size == 0:
        return
    t_max = float(theta.max())
    if unit == "deg":
        p_max = float(np.abs(phi).max()) if phi.size else 0.0
        if (t_max > 0.0 and float(theta.min()) >= 0.0 and t_max <= _HALF_PI + _ANGLE_SLACK
                and p_max <= _TWO_PI + _ANGLE_SLACK):
            said = ("the file declares '# units: deg'" if declared
                    else "the file has no '# units:' directive, so they are read as degrees")
            raise csv.error(
                f"angles look like radians: every theta is <= pi/2 (largest {t_max:.6g}) and "
                f"every |phi| <= 2 pi (largest {p_max:.6g}), but {said}; declare "
                f"'# units: rad' in the file (or call read_csv(..., units='deg') if they "
                f"really are degrees)",
                line=units_line if declared else header_line, column=names[theta_cols[0]],
                value=t_max)
    else:
        high = (theta > _HALF_PI + _ANGLE_SLACK).any(axis=1)
        if high.sum() * 2 > theta.shape[0]:
            raise csv.error(
                f"angles look like degrees: {int(high.sum())} of {theta.shape[0]} rows have a "
                f"theta > pi/2 (largest {t_max:.6g}), but the file declares '# units: rad'; "
                f"declare '# units: deg' (or call read_csv(..., units='rad') if they really "
                f"are radians)",
                line=units_line, column=names[theta_cols[0]], value=t_max)
