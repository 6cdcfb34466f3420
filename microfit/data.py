"""Measurement tables: directions, BRDF values and their uncertainties.

A :class:`MeasurementTable` is built from a CSV file in the schema of
:mod:`microfit.io.csv_schema` (:meth:`MeasurementTable.read_csv`), from a MERL ``.binary``
file (:meth:`MeasurementTable.read_merl`) or from arrays (:meth:`MeasurementTable.from_arrays`).
Every constructor validates its input; bad input raises :class:`MeasurementError`, a
``ValueError`` whose message names the file, the line (1-based, as an editor shows it), the
column and the offending value, e.g.::

    scan.csv, line 17, column 'g': negative BRDF value -0.25
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import hashlib
import os
import re
import tempfile
import warnings
from dataclasses import dataclass

import numpy as np

from .errors import MeasurementError, MeasurementWarning
from .io import csv_schema as schema

__all__ = ["MeasurementTable", "MeasurementError", "MeasurementWarning"]

_HALF_PI = np.pi / 2.0
_TWO_PI = 2.0 * np.pi
#: Vectors this close to unit length are kept bit for bit (a written unit vector reads back
#: unchanged); vectors further off, within ``UNIT_VECTOR_TOLERANCE``, are renormalised.
_UNIT_EXACT = 1e-12
#: Slack of the "these angles look like radians / degrees" tests, in radians.
_ANGLE_SLACK = 1e-6


def _readonly(a):
    if a is None:
        return None
    v = a.view()
    v.flags.writeable = False
    return v


def _suggest(name, choices):
    if name in schema.COLUMN_ALIASES and schema.COLUMN_ALIASES[name] in choices:
        return f" (did you mean '{schema.COLUMN_ALIASES[name]}'?)"
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.6)
    if not close and name.lower() in choices:
        close = [name.lower()]
    return f" (did you mean '{close[0]}'?)" if close else ""


@dataclass(frozen=True, eq=False)
class MeasurementTable:
    """A validated table of BRDF measurements in the local frame.

    Build one with :meth:`read_csv`, :meth:`read_merl` or :meth:`from_arrays`; those
    validate the data. The arrays are read-only.

    Attributes
    ----------
    wi, wo : ndarray, shape (N, 3), float64
        Unit directions towards the light and the viewer (z = normal, both above the horizon).
    values : ndarray, shape (N, C), float64
        BRDF in 1/sr (already divided by cos(theta_i) if the file stored f cos).
    sigma : ndarray, shape (N, C) or None
        Per-sample standard deviations (of the BRDF, in 1/sr).
    weight : ndarray, shape (N,) or None
        Per-sample weights (mutually exclusive with ``sigma``).
    channels : tuple of str
        Channel names, ``("r", "g", "b")`` or ``("value",)``.
    path, sha256 : str or None
        Source file and the SHA-256 of its bytes, when read from a file. Tables derived with
        :meth:`select` or :meth:`subsample` keep them (the provenance of their rows).
    n_dropped : int
        Rows dropped as invalid when read with ``drop_invalid=True`` (for MERL files: invalid
        cells above the horizon).
    """

    wi: np.ndarray
    wo: np.ndarray
    values: np.ndarray
    sigma: np.ndarray | None = None
    weight: np.ndarray | None = None
    channels: tuple = ("r", "g", "b")
    path: str | None = None
    sha256: str | None = None
    n_dropped: int = 0

    def __post_init__(self):
        # Cheap structural checks only (O(1)); the value checks live in the constructors.
        def setf(name, value):
            object.__setattr__(self, name, value)

        for name in ("wi", "wo", "values", "sigma", "weight"):
            a = getattr(self, name)
            if a is not None:
                setf(name, _readonly(np.asarray(a, dtype=np.float64)))
        setf("channels", tuple(self.channels))
        n = self.values.shape[0] if self.values.ndim >= 1 else -1
        if self.values.ndim != 2:
            raise ValueError(f"MeasurementTable: values must have shape (N, C), got "
                             f"{self.values.shape}")
        for name in ("wi", "wo"):
            if getattr(self, name).shape != (n, 3):
                raise ValueError(f"MeasurementTable: {name} must have shape ({n}, 3), got "
                                 f"{getattr(self, name).shape}")
        if self.sigma is not None and self.sigma.shape != self.values.shape:
            raise ValueError(f"MeasurementTable: sigma must have shape {self.values.shape}, "
                             f"got {self.sigma.shape}")
        if self.weight is not None and self.weight.shape != (n,):
            raise ValueError(f"MeasurementTable: weight must have shape ({n},), got "
                             f"{self.weight.shape}")
        if self.sigma is not None and self.weight is not None:
            raise ValueError("MeasurementTable: give sigma or weight, not both")
        if len(self.channels) != self.values.shape[1]:
            raise ValueError(f"MeasurementTable: {len(self.channels)} channel names "
                             f"{self.channels} for {self.values.shape[1]} value columns")
        setf("n_dropped", int(self.n_dropped))

    # ------------------------------------------------------------------ properties

    @property
    def n_samples(self) -> int:
        """Number of rows N."""
        return int(self.values.shape[0])

    @property
    def n_channels(self) -> int:
        """Number of channels C."""
        return int(self.values.shape[1])

    @property
    def cos_i(self) -> np.ndarray:
        """``cos(theta_i)``, shape (N,): the z component of ``wi`` (> 0)."""
        return self.wi[:, 2]

    @property
    def cos_o(self) -> np.ndarray:
        """``cos(theta_o)``, shape (N,): the z component of ``wo`` (> 0)."""
        return self.wo[:, 2]

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_arrays(cls, wi, wo, values, sigma=None, weight=None, channels=None):
        """Build a validated table from arrays.

        Parameters
        ----------
        wi, wo : array_like, shape (N, 3)
            Directions towards the light and the viewer in the local frame (z = normal).
            They must be above the horizon (z > 0) and of unit length within
            ``csv_schema.UNIT_VECTOR_TOLERANCE`` (1e-3); they are renormalised.
        values : array_like, shape (N,) or (N, C)
            BRDF in 1/sr, finite and >= 0.
        sigma : array_like, optional
            Standard deviations, broadcastable to (N, C) (e.g. a scalar, (N,), (N, 1) or
            (N, C)); finite and > 0.
        weight : array_like, shape (N,), optional
            Weights, finite and >= 0, not all zero. Not with ``sigma``.
        channels : sequence of str, optional
            Channel names; default ``("r", "g", "b")`` for C = 3, ``("value",)`` for C = 1,
            ``("c0", "c1", ...)`` otherwise.

        Returns
        -------
        MeasurementTable
            The arrays are copied; the input is never modified.

        Raises
        ------
        MeasurementError
            (a ``ValueError``) naming the array, the first bad row and the value.
        """
        src = "from_arrays"

        def as_float(name, a):
            try:
                out = np.array(a, dtype=np.float64)  # a copy
            except (TypeError, ValueError) as exc:
                raise MeasurementError(f"{name} is not a numeric array ({exc})",
                                       source=src) from None
            return out

        wi = as_float("wi", wi)
        wo = as_float("wo", wo)
        values = as_float("values", values)
        if values.ndim == 1:
            values = values[:, None]
        if values.ndim != 2 or values.shape[0] == 0 or values.shape[1] == 0:
            raise MeasurementError(f"values must have shape (N,) or (N, C) with N, C >= 1, got "
                                   f"{values.shape}", source=src)
        n, c = values.shape
        for name, w in (("wi", wi), ("wo", wo)):
            if w.shape != (n, 3):
                raise MeasurementError(f"{name} must have shape ({n}, 3) to match values, got "
                                       f"{w.shape}", source=src)
        if channels is None:
            channels = (("r", "g", "b") if c == 3 else ("value",) if c == 1
                        else tuple(f"c{i}" for i in range(c)))
        channels = tuple(channels)
        if len(channels) != c or not all(isinstance(ch, str) for ch in channels):
            raise MeasurementError(f"channels must be {c} strings, got {channels!r}", source=src)
        if len(set(channels)) != c:
            raise MeasurementError(f"duplicate channel names {channels!r}", source=src)
        if sigma is not None and weight is not None:
            raise MeasurementError("give sigma or weight, not both", source=src)
        if sigma is not None:
            sigma = as_float("sigma", sigma)
            if sigma.ndim == 1 and sigma.shape[0] == n:
                sigma = sigma[:, None]
            try:
                sigma = np.broadcast_to(sigma, (n, c)).copy()
            except ValueError:
                raise MeasurementError(f"sigma of shape {sigma.shape} does not broadcast to "
                                       f"values' shape {(n, c)}", source=src) from None
        if weight is not None:
            weight = as_float("weight", weight)
            if weight.shape != (n,):
                raise MeasurementError(f"weight must have shape ({n},), got {weight.shape}",
                                       source=src)

        def first_bad(name, bad, a, what):
            if bad.any():
                r = int(np.flatnonzero(bad.reshape(n, -1).any(axis=1))[0])
                raise MeasurementError(f"{what}: {name}[{r}] = {a[r].tolist()!r}", row=r,
                                       column=name, value=a[r].tolist(), source=src)

        for name, a in (("wi", wi), ("wo", wo), ("values", values), ("sigma", sigma),
                        ("weight", weight)):
            if a is not None:
                first_bad(name, ~np.isfinite(a), a, "not finite")
        for name, w in (("wi", wi), ("wo", wo)):
            first_bad(name, w[:, 2] <= 0.0, w, "direction at or below the horizon (z <= 0)")
            norm = np.sqrt(np.sum(w * w, axis=1))
            first_bad(name, np.abs(norm - 1.0) > schema.UNIT_VECTOR_TOLERANCE, w,
                      f"not a unit vector (tolerance {schema.UNIT_VECTOR_TOLERANCE:g})")
        wi = _renormalize(wi)
        wo = _renormalize(wo)
        first_bad("values", values < 0.0, values, "negative BRDF value")
        if sigma is not None:
            first_bad("sigma", sigma <= 0.0, sigma, "sigma must be > 0")
        if weight is not None:
            first_bad("weight", weight < 0.0, weight, "weight must be >= 0")
            if not (weight > 0).any():
                raise MeasurementError("all weights are zero", column="weight", source=src)
        return cls(wi=wi, wo=wo, values=values, sigma=sigma, weight=weight, channels=channels)

    @classmethod
    def read_csv(cls, path, *, drop_invalid: bool = False, units: str | None = None):
        """Read and validate a measurement CSV file (schema: :mod:`microfit.io.csv_schema`).

        Parameters
        ----------
        path : str or os.PathLike
            The file (UTF-8; ``\\n`` or ``\\r\\n`` line ends).
        drop_invalid : bool
            When True, rows with a per-row problem (a NaN/Inf cell, a negative BRDF value, a
            direction at or below the horizon or with a negative polar angle, a non-unit
            direction vector, sigma <= 0, a negative weight) are dropped and counted in
            ``n_dropped``, with a :class:`MeasurementWarning`; structural problems (columns,
            directives, non-numeric cells, ragged rows, wrong units) still raise.
        units : {"deg", "rad"}, optional
            The angle unit, asserted by the caller: used when the file has no ``# units:``
            directive (it must agree with one that is present) and switches off the
            "these angles look like radians / degrees" checks.

        Returns
        -------
        MeasurementTable
            Directions as unit vectors, values (and sigma) in 1/sr, divided by
            ``cos(theta_i)`` for ``# quantity: brdf_cos``; ``path``, ``sha256`` (of the file's
            bytes) and ``n_dropped`` set.

        Raises
        ------
        MeasurementError
            Naming the file, the line (1-based), the column and the offending value.
        OSError
            When the file cannot be read.

        Notes
        -----
        Unit checks: in a degree file (declared or implied), angles whose every theta is in
        [0, pi/2] and every |phi| <= 2 pi, some theta > 0, are taken for radians and rejected
        (directions all within 1.6 degrees of the normal and 6.3 degrees of azimuth are not a
        plausible BRDF measurement). In a radian file, more than half of the rows having a
        theta > pi/2 means degrees; fewer are per-row below-horizon errors.
        """
        with open(path, "rb") as f:
            raw = f.read()
        return _parse_csv(cls, raw, str(path), drop_invalid=drop_invalid, units=units)

    @classmethod
    def read_merl(cls, path, *, stride=1, offset: float = 0.0):
        """A table from a MERL ``.binary`` file (isotropic; channels r, g, b).

        Each cell becomes a row at its Rusinkiewicz angles (:func:`microfit.io.merl.
        merl_cell_angles`, ``phi_h = 0``); cells with a direction at or below the horizon are
        skipped, cells with an invalid (negative) value in any channel are dropped and
        counted in ``n_dropped``.

        Parameters
        ----------
        path : str or os.PathLike
            The file.
        stride : int or tuple of 3 int
            Keep every ``stride``-th cell along (theta_h, theta_d, phi_d) (e.g. ``(1, 2, 4)``);
            for a random subset use :meth:`subsample` on the result.
        offset : float
            Position within a cell in index units, as in ``merl_cell_angles``: 0 (default)
            the lower cell edge (the exact inverse of the index formulas, the positions
            ``data_synth`` evaluates its MERL tables at), 0.5 the cell centre.

        Returns
        -------
        MeasurementTable
        """
        from .io import merl

        with open(path, "rb") as f:
            raw = f.read()
        rgb = merl._decode(raw, str(path), "nan")
        if isinstance(stride, (int, np.integer)):
            stride = (int(stride),) * 3
        stride = tuple(int(s) for s in stride)
        if len(stride) != 3 or min(stride) < 1:
            raise ValueError(f"read_merl: stride must be a positive int or 3 of them, got "
                             f"{stride}")
        sl = tuple(slice(None, None, s) for s in stride)
        angles = [a[sl] for a in merl.merl_cell_angles(offset=offset)]
        wi, wo = merl._directions(*angles)
        rgb = rgb[(slice(None),) + sl]
        above = (wi[..., 2] > 0.0) & (wo[..., 2] > 0.0)
        valid = np.isfinite(rgb).all(axis=0)
        keep = above & valid
        if not keep.any():
            raise MeasurementError("no valid cells above the horizon", path=str(path))
        table = cls(wi=wi[keep], wo=wo[keep], values=rgb[:, keep].T.copy(),
                    channels=("r", "g", "b"), path=str(path),
                    sha256=hashlib.sha256(raw).hexdigest(),
                    n_dropped=int((above & ~valid).sum()))
        return table

    # ------------------------------------------------------------------ derived tables

    def select(self, mask) -> MeasurementTable:
        """The rows picked by ``mask``: a boolean array of shape (N,) or integer indices.

        Raises
        ------
        ValueError
            For a mask of the wrong shape or dtype, or an empty selection.
        """
        mask = np.asarray(mask)
        if mask.dtype == bool:
            if mask.shape != (self.n_samples,):
                raise ValueError(f"select: a boolean mask must have shape ({self.n_samples},),"
                                 f" got {mask.shape}")
        elif np.issubdtype(mask.dtype, np.integer):
            if mask.ndim != 1:
                raise ValueError(f"select: indices must be 1-D, got shape {mask.shape}")
            if mask.size and (mask.max() >= self.n_samples or mask.min() < -self.n_samples):
                raise ValueError(f"select: index out of range for {self.n_samples} rows")
        else:
            raise ValueError(f"select: expected a boolean mask or integer indices, got dtype "
                             f"{mask.dtype}")
        empty = not mask.any() if mask.dtype == bool else mask.size == 0
        if empty:
            raise ValueError("select: the selection is empty")

        def pick(a):
            return None if a is None else a[mask]

        return dataclasses.replace(self, wi=pick(self.wi), wo=pick(self.wo),
                                   values=pick(self.values), sigma=pick(self.sigma),
                                   weight=pick(self.weight))

    def subsample(self, n: int, seed=0) -> MeasurementTable:
        """A random subset of ``n`` rows (without replacement, in the original order).

        Parameters
        ----------
        n : int
            Rows to keep; the table itself is returned when ``n >= N``.
        seed : int or numpy.random.Generator
            Seed of ``numpy.random.default_rng``; the same seed gives the same rows.
        """
        n = int(n)
        if n < 1:
            raise ValueError(f"subsample: n must be >= 1, got {n}")
        if n >= self.n_samples:
            return self
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(self.n_samples, size=n, replace=False))
        return self.select(idx)

    # ------------------------------------------------------------------ writing

    def to_csv(self, path, *, directions: str = "vectors", units: str = "deg",
               quantity: str = "brdf", comments=(), overwrite: bool = False) -> None:
        """Write the table in the CSV schema, atomically (temp file + ``os.replace``).

        Parameters
        ----------
        path : str or os.PathLike
            Output file.
        directions : {"vectors", "angles"}
            ``wi_x..wo_z`` columns (default; reads back bit for bit) or
            ``theta_i, phi_i, theta_o, phi_o`` (``phi`` in (-180, 180] degrees).
        units : {"deg", "rad"}
            Angle unit for ``directions="angles"`` (written as ``# units:``).
        quantity : {"brdf", "brdf_cos"}
            Write f, or f cos(theta_i) (sigma likewise), declared as ``# quantity:``.
        comments : sequence of str
            Extra comment lines written first (without the leading ``#``).
        overwrite : bool
            Replace an existing file; when False (default) an existing file raises
            ``FileExistsError``.

        Notes
        -----
        Numbers are written with 17 significant digits, so a float64 reads back exactly.
        """
        if directions not in ("vectors", "angles"):
            raise ValueError(f"to_csv: directions must be 'vectors' or 'angles', got "
                             f"{directions!r}")
        if units not in schema.UNITS:
            raise ValueError(f"to_csv: units must be one of {schema.UNITS}, got {units!r}")
        if quantity not in schema.QUANTITIES:
            raise ValueError(f"to_csv: quantity must be one of {schema.QUANTITIES}, got "
                             f"{quantity!r}")
        if self.channels == schema.RGB_COLUMNS:
            value_cols, sigma_cols = schema.RGB_COLUMNS, schema.SIGMA_RGB_COLUMNS
        elif self.channels == schema.MONO_COLUMNS:
            value_cols, sigma_cols = schema.MONO_COLUMNS, schema.SIGMA_MONO_COLUMNS
        else:
            raise ValueError(f"to_csv: the CSV schema has channels r, g, b or value; this "
                             f"table has {self.channels}")
        header = []
        columns = []
        if directions == "vectors":
            header += list(schema.VECTOR_COLUMNS)
            columns += [self.wi, self.wo]
        else:
            header += list(schema.ANGLE_COLUMNS)
            for w in (self.wi, self.wo):
                theta = np.arctan2(np.hypot(w[:, 0], w[:, 1]), w[:, 2])
                phi = np.arctan2(w[:, 1], w[:, 0])
                if units == "deg":
                    theta, phi = np.rad2deg(theta), np.rad2deg(phi)
                columns += [theta[:, None], phi[:, None]]
        factor = self.cos_i[:, None] if quantity == "brdf_cos" else 1.0
        header += list(value_cols)
        columns.append(self.values * factor)
        if self.sigma is not None:
            header += list(sigma_cols)
            columns.append(self.sigma * factor)
        if self.weight is not None:
            header += list(schema.WEIGHT_COLUMNS)
            columns.append(self.weight[:, None])
        data = np.concatenate(columns, axis=1)
        lines = [f"# {c}".rstrip() for c in comments]
        if directions == "angles":
            lines.append(schema.directive_line("units", units))
        lines.append(schema.directive_line("quantity", quantity))
        lines.append(",".join(header))
        _atomic_write(path, lines, data, overwrite=overwrite)


def _renormalize(w):
    norm = np.sqrt(np.sum(w * w, axis=-1, keepdims=True))
    off = np.abs(norm - 1.0) > _UNIT_EXACT
    if off.any():
        w = np.where(off, w / norm, w)
    return w


def _atomic_write(path, header_lines, data, *, overwrite):
    with _atomic_output(path, "w", overwrite=overwrite) as f:
        f.write("\n".join(header_lines) + "\n")
        np.savetxt(f, data, fmt="%.17g", delimiter=",")


def _new_file_mode(path):
    """The mode a plain ``open(path, "w")`` would give: the existing file's, else 0666 & ~umask."""
    try:
        return os.stat(path).st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


@contextlib.contextmanager
def _atomic_output(path, mode="w", *, overwrite=False):
    """Open a temporary file next to ``path``; on success move it into place (``os.replace``).

    On any error the temporary file is removed and an existing ``path`` is left untouched.
    ``mode`` is ``"w"`` (UTF-8 text, ``\n`` line ends) or ``"wb"``. The file gets the
    permissions a plain ``open`` would give (``mkstemp`` alone would leave it 0600).
    """
    path = os.fspath(path)
    if not overwrite and os.path.exists(path):
        raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".",
                               suffix=".tmp")
    try:
        kwargs = {} if "b" in mode else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _new_file_mode(path))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------- CSV parsing

_DIRECTIVE_RE = re.compile(r"#\s*([A-Za-z_]+)\s*:\s*(.*?)\s*$")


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
                if "_" in cell:  # float() accepts "1_000"; the fast path (loadtxt) does not
                    raise ValueError(cell)
                out[r, c] = float(cell)
            except ValueError:
                cell = cell.strip()
                what = "empty cell" if cell == "" else f"not a number: {cell!r}"
                if "#" in cell:
                    what += " (comments must be whole lines starting with '#')"
                raise csv.error(what, line=int(linenos[r]), column=names[c],
                                value=cell) from None
    return out


def _parse_csv(cls, raw, path, *, drop_invalid, units):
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
    special = [i for i, s in enumerate(body) if not s or s[0] in "# \t"]
    skip = []
    for i in special:
        st = body[i].strip()
        if not st:
            skip.append(i)
        elif st.startswith("#"):
            csv.directive(st, header_idx + 2 + i)
            skip.append(i)
    linenos = np.arange(header_idx + 2, header_idx + 2 + len(body))
    if skip:
        keep = np.ones(len(body), dtype=bool)
        keep[skip] = False
        linenos = linenos[keep]
        body = [body[i] for i in np.flatnonzero(keep)]
    if not body:
        raise csv.error("no data rows after the header", line=header_line)

    ncols = len(names)
    data = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data = np.loadtxt(body, delimiter=",", dtype=np.float64, ndmin=2, comments=None)
    except (ValueError, TypeError):
        data = None
    if data is None or data.shape != (len(body), ncols):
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
            wi = _vector(theta_r[:, 0], phi_r[:, 0])
            wo = _vector(theta_r[:, 1], phi_r[:, 1])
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
            wi = _renormalize(wi)
            wo = _renormalize(wo)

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
        warnings.warn(
            f"{path}: dropped {n_dropped} of {n} rows as invalid (the first: line "
            f"{first.line}, column '{first.column}': {first.reason})",
            MeasurementWarning, stacklevel=3)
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
    return cls(wi=wi, wo=wo, values=values, sigma=sigma, weight=weight,
               channels=layout["channels"], path=path, sha256=sha256, n_dropped=n_dropped)


def _vector(theta, phi):
    s = np.sin(theta)
    return np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=-1)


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
