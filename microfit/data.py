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

import dataclasses
import hashlib
import warnings
from dataclasses import dataclass

import numpy as np

from .errors import MeasurementError, MeasurementWarning
from .io import csv_schema as schema
from .io import csv_reader, csv_writer, merl
from .io.inputs import read_input

__all__ = ["MeasurementTable", "MeasurementError", "MeasurementWarning"]


def _readonly(a):
    if a is None:
        return None
    v = a.view()
    v.flags.writeable = False
    return v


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
        wi = schema.renormalize(wi)
        wo = schema.renormalize(wo)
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
        content = csv_reader.read_table_csv(path, drop_invalid=drop_invalid, units=units)
        if content.drop_note is not None:
            warnings.warn(content.drop_note, MeasurementWarning, stacklevel=2)
        fields = content._asdict()
        del fields["drop_note"]
        return cls(**fields)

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
        raw = read_input(path)
        rgb = merl.decode_merl(raw, str(path), "nan")
        if isinstance(stride, (int, np.integer)):
            stride = (int(stride),) * 3
        stride = tuple(int(s) for s in stride)
        if len(stride) != 3 or min(stride) < 1:
            raise ValueError(f"read_merl: stride must be a positive int or 3 of them, got "
                             f"{stride}")
        sl = tuple(slice(None, None, s) for s in stride)
        angles = [a[sl] for a in merl.merl_cell_angles(offset=offset)]
        wi, wo = merl.merl_directions(*angles)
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
               quantity: str = "brdf", comments=(), force: bool = False) -> None:
        """Write the table in the CSV schema, atomically (:mod:`microfit.io.atomic`).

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
        force : bool
            Replace an existing file; when False (default) an existing file raises
            ``FileExistsError``.

        Notes
        -----
        Numbers are written with 17 significant digits, so a float64 reads back exactly.
        See :func:`microfit.io.csv_writer.write_table_csv`.
        """
        csv_writer.write_table_csv(path, self, directions=directions, units=units,
                                   quantity=quantity, comments=comments, force=force)
