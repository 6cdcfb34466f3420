"""Writing a measurement table as CSV in the schema of :mod:`.csv_schema`, atomically.

Numbers are written with 17 significant digits, so a float64 reads back exactly through
:mod:`.csv_reader`.
"""

from __future__ import annotations

import numpy as np

from ..frames import vector_to_spherical
from . import csv_schema as schema
from .atomic import atomic_output

__all__ = ["write_table_csv"]


def write_table_csv(path, table, *, directions: str = "vectors", units: str = "deg",
                    quantity: str = "brdf", comments=(), force: bool = False) -> None:
    """Write ``table`` in the CSV schema with :func:`microfit.io.atomic.atomic_output`.

    ``table`` is a :class:`microfit.MeasurementTable` (or any object with its ``wi, wo,
    values, sigma, weight, channels, cos_i``); the other parameters are those of
    :meth:`microfit.MeasurementTable.to_csv`.
    """
    if directions not in ("vectors", "angles"):
        raise ValueError(f"to_csv: directions must be 'vectors' or 'angles', got "
                         f"{directions!r}")
    if units not in schema.UNITS:
        raise ValueError(f"to_csv: units must be one of {schema.UNITS}, got {units!r}")
    if quantity not in schema.QUANTITIES:
        raise ValueError(f"to_csv: quantity must be one of {schema.QUANTITIES}, got "
                         f"{quantity!r}")
    if table.channels == schema.RGB_COLUMNS:
        value_cols, sigma_cols = schema.RGB_COLUMNS, schema.SIGMA_RGB_COLUMNS
    elif table.channels == schema.MONO_COLUMNS:
        value_cols, sigma_cols = schema.MONO_COLUMNS, schema.SIGMA_MONO_COLUMNS
    else:
        raise ValueError(f"to_csv: the CSV schema has channels r, g, b or value; this "
                         f"table has {table.channels}")
    header = []
    columns = []
    if directions == "vectors":
        header += list(schema.VECTOR_COLUMNS)
        columns += [table.wi, table.wo]
    else:
        header += list(schema.ANGLE_COLUMNS)
        for w in (table.wi, table.wo):
            theta, phi = vector_to_spherical(w, xp=np)
            if units == "deg":
                theta, phi = np.rad2deg(theta), np.rad2deg(phi)
            columns += [theta[:, None], phi[:, None]]
    factor = table.cos_i[:, None] if quantity == "brdf_cos" else 1.0
    header += list(value_cols)
    columns.append(table.values * factor)
    if table.sigma is not None:
        header += list(sigma_cols)
        columns.append(table.sigma * factor)
    if table.weight is not None:
        header += list(schema.WEIGHT_COLUMNS)
        columns.append(table.weight[:, None])
    data = np.concatenate(columns, axis=1)
    lines = [f"# {c}".rstrip() for c in comments]
    if directions == "angles":
        lines.append(schema.directive_line("units", units))
    lines.append(schema.directive_line("quantity", quantity))
    lines.append(",".join(header))
    with atomic_output(path, "w", force=force) as f:
        f.write("\n".join(lines) + "\n")
        np.savetxt(f, data, fmt="%.17g", delimiter=",")
