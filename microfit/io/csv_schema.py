"""The measurement CSV schema: one definition, used by microfit's reader and data_synth's writer.

A CSV file has a header row of named columns. Lines starting with ``#`` are comments; two of
them are directives: ``# units: deg`` or ``# units: rad`` (angles; degrees when absent) and
``# quantity: brdf`` or ``# quantity: brdf_cos`` (values are f or f * cos(theta_i); ``brdf``
when absent).

================================  ========================================================
columns                           meaning
================================  ========================================================
theta_i, phi_i, theta_o, phi_o    directions as angles (units per ``# units:``), or
wi_x, wi_y, wi_z, wo_x, wo_y,     directions as unit vectors in the local frame (z = normal);
wo_z                              exactly one of the two sets
r, g, b                           BRDF in 1/sr, linear RGB; or
value                             one monochrome BRDF value
sigma_r, sigma_g, sigma_b         optional per-sample standard deviation per channel; or
sigma                             one per sample (all channels); or
weight                            optional per-sample weight (not with sigma)
================================  ========================================================
"""

import numpy as np

ANGLE_COLUMNS = ("theta_i", "phi_i", "theta_o", "phi_o")
VECTOR_COLUMNS = ("wi_x", "wi_y", "wi_z", "wo_x", "wo_y", "wo_z")
RGB_COLUMNS = ("r", "g", "b")
MONO_COLUMNS = ("value",)
SIGMA_RGB_COLUMNS = ("sigma_r", "sigma_g", "sigma_b")
SIGMA_MONO_COLUMNS = ("sigma",)
WEIGHT_COLUMNS = ("weight",)

ALL_COLUMNS = (
    ANGLE_COLUMNS
    + VECTOR_COLUMNS
    + RGB_COLUMNS
    + MONO_COLUMNS
    + SIGMA_RGB_COLUMNS
    + SIGMA_MONO_COLUMNS
    + WEIGHT_COLUMNS
)

UNITS = ("deg", "rad")
QUANTITIES = ("brdf", "brdf_cos")

#: The comment directives, written as ``# KEY: VALUE``.
DIRECTIVES = {"units": UNITS, "quantity": QUANTITIES}

#: Largest accepted deviation ``| |w| - 1 |`` of a direction given as a vector; vectors within
#: it are renormalised on reading, others are rejected.
UNIT_VECTOR_TOLERANCE = 1e-3

#: Vectors this close to unit length are kept bit for bit (a written unit vector reads back
#: unchanged); vectors further off, within ``UNIT_VECTOR_TOLERANCE``, are renormalised.
UNIT_EXACT = 1e-12

#: Column names people write for the schema's columns; only used to suggest the right name in
#: an "unknown column" error, never accepted silently.
COLUMN_ALIASES = {
    "red": "r", "green": "g", "blue": "b", "R": "r", "G": "g", "B": "b",
    "theta_in": "theta_i", "phi_in": "phi_i", "theta_out": "theta_o", "phi_out": "phi_o",
    "brdf": "value", "f": "value", "std": "sigma", "stddev": "sigma", "sd": "sigma",
    "w": "weight", "weights": "weight",
}


def directive_line(key: str, value: str) -> str:
    """The comment line of a directive, e.g. ``directive_line("units", "deg") == "# units: deg"``."""
    if key not in DIRECTIVES:
        raise ValueError(f"unknown directive {key!r}; expected one of {', '.join(DIRECTIVES)}")
    if value not in DIRECTIVES[key]:
        raise ValueError(
            f"bad value {value!r} for the {key!r} directive; expected one of "
            f"{', '.join(DIRECTIVES[key])}"
        )
    return f"# {key}: {value}"


def renormalize(w):
    """Direction vectors scaled to unit length, those within ``UNIT_EXACT`` of it unchanged.

    Parameters
    ----------
    w : ndarray, shape (N, 3)
        Vectors already checked to be within ``UNIT_VECTOR_TOLERANCE`` of unit length.
    """
    norm = np.sqrt(np.sum(w * w, axis=-1, keepdims=True))
    off = np.abs(norm - 1.0) > UNIT_EXACT
    if off.any():
        w = np.where(off, w / norm, w)
    return w
