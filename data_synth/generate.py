"""Generate a synthetic measurement table with its truth sidecar: the library behind ``data-synth``.

The steps, each seeded from one :class:`numpy.random.SeedSequence` (``seed``): the geometry
draws from the first child stream, each noise stage from its own child of the second, so the
same seed gives byte-identical files and changing the noise leaves the directions unchanged.

1. resolve the truth (:func:`data_synth.presets.resolve_truth`);
2. draw the directions (:mod:`data_synth.geometries`) and round them to the CSV's digits;
3. evaluate the truth on the rounded directions (float64);
4. apply the noise chain (:mod:`data_synth.noise`);
5. write the table and the sidecar atomically (:mod:`data_synth.writers`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microfit.io.atomic import atomic_write

from . import geometries as _geometries
from . import noise as _noise
from . import presets as _presets
from . import writers as _writers

__all__ = [
    "SIDECAR_FORMAT",
    "SIDECAR_VERSION",
    "Table",
    "synthesize",
    "generate",
    "write_table",
    "write_merl",
]

SIDECAR_FORMAT = "data-synth-sidecar"
SIDECAR_VERSION = 1

CONVENTIONS = {
    "frame": "local shading frame: z = surface normal, x = tangent (alpha_x acts along x), "
    "y = bitangent; wi towards the light, wo towards the viewer, both away from the surface",
    "angles": "theta from the normal, phi counter-clockwise from the tangent",
    "brdf": "BRDF in 1/sr, not multiplied by cos(theta) unless quantity is brdf_cos",
    "colour": "linear RGB, Rec.709 primaries (not sRGB-encoded)",
    "roughness": "params hold alpha; perceptual_roughness follows roughness_convention",
    "rotation": "radians, counter-clockwise from the x axis (rotation_deg in degrees)",
}


def _version():
    from microfit import __version__

    return __version__


@dataclass(frozen=True, eq=False)
class Table:
    """A synthesized table before writing.

    Attributes
    ----------
    truth : data_synth.presets.Truth
    geometry : data_synth.geometries.Geometry
        The directions as drawn (before rounding).
    wi, wo : ndarray, shape (N, 3)
        The directions as written and read back (the truth is evaluated on these).
    direction_columns, direction_text
        The CSV's direction columns and their formatted fields.
    true_values, values : ndarray, shape (N, C)
        The truth and the measured values (with noise), both ``f cos(theta_i)`` when
        ``quantity`` is ``"brdf_cos"``.
    sigma : ndarray or None
    noise : tuple
        The noise stages.
    noise_result : data_synth.noise.NoiseResult
    seed : int
    directions, units, quantity : str
    """

    truth: object
    geometry: object
    wi: np.ndarray
    wo: np.ndarray
    direction_columns: tuple
    direction_text: list
    true_values: np.ndarray
    values: np.ndarray
    sigma: np.ndarray | None
    noise: tuple
    noise_result: object
    seed: int
    directions: str
    units: str
    quantity: str


def _check_seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def synthesize(
    material=None,
    params=None,
    *,
    geometry="goniometer",
    samples=2000,
    noise=None,
    seed=0,
    directions="angles",
    units="deg",
    quantity="brdf",
    geometry_options=None,
):
    """Build a :class:`Table` in memory (nothing written).

    Parameters
    ----------
    material : str, optional
        Preset name (:data:`data_synth.presets.PRESETS`).
    params : dict, optional
        Overrides or a full user parameter set (:func:`data_synth.presets.resolve_truth`).
    geometry : str
        A key of :data:`data_synth.geometries.GEOMETRIES`.
    samples : int
        Target sample count (grids round it).
    noise : str or sequence, optional
        A noise chain (string for :func:`data_synth.noise.parse_noise`, or stages).
    seed : int
    directions : {"angles", "vectors"}
    units : {"deg", "rad"}
        Angle unit of the CSV (angles only).
    quantity : {"brdf", "brdf_cos"}
        Write ``f`` or ``f cos(theta_i)``.
    geometry_options : dict, optional
        Options of the geometry function (``theta_i``, ``sampling``, ``min_elevation``...).
    """
    seed = _check_seed(seed)
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples!r}")
    stages = _noise.parse_noise(noise) if isinstance(noise, (str, type(None))) else tuple(noise)
    truth = _presets.resolve_truth(material, params)
    root = np.random.SeedSequence(seed)
    geo_ss, noise_ss = root.spawn(2)
    geo = _geometries.make_geometry(
        geometry, int(samples), np.random.default_rng(geo_ss), **(geometry_options or {})
    )
    if geo.n == 0:
        raise ValueError(f"geometry {geometry!r} produced no samples above the minimum elevation")
    columns, text, wi_q, wo_q = _writers.quantize_directions(geo.wi, geo.wo, directions, units)
    if quantity not in ("brdf", "brdf_cos"):
        raise ValueError(f"quantity must be 'brdf' or 'brdf_cos', got {quantity!r}")
    f = truth.eval(wi_q, wo_q)
    # Noise models act on the BRDF f (poisson's photon count already includes cos(theta_i));
    # a brdf_cos table then stores f cos(theta_i) and sigma cos(theta_i), marks unchanged.
    result = _noise.apply_noise(stages, f, wi_q, wo_q, noise_ss)
    values, sigma = result.values, result.sigma
    if quantity == "brdf_cos":
        cos_i = np.where(result.invalid, 1.0, wi_q[:, 2])[:, None]
        f, values = f * wi_q[:, 2:3], values * cos_i
        sigma = None if sigma is None else sigma * cos_i
    return Table(truth, geo, wi_q, wo_q, columns, text, f, values, sigma, stages,
                 result, seed, directions, units, quantity)


def _sidecar(table, fmt, file_name, sha256, n_rows, columns, extra_table=None):
    res = table.noise_result
    marks = sorted({"nan" if s.mark == "nan" else "negative"
                    for s in table.noise if isinstance(s, _noise.Missing)})
    tinfo = {
        "file": file_name,
        "format": fmt,
        "sha256": sha256,
        "n_rows": int(n_rows),
        "columns": list(columns),
        "directions": table.directions if fmt == "csv" else "merl-cells",
        "units": table.units if (fmt == "csv" and table.directions == "angles") else None,
        "quantity": table.quantity,
        "channels": int(table.values.shape[1]),
        "has_sigma": table.sigma is not None and fmt == "csv",
        "invalid_marks": marks,
        "n_outliers": int(res.outlier.sum()),
        "n_invalid": int(res.invalid.sum()),
    }
    if fmt == "csv":
        tinfo["outlier_rows"] = np.flatnonzero(res.outlier).tolist()
        tinfo["invalid_rows"] = np.flatnonzero(res.invalid).tolist()
    if extra_table:
        tinfo.update(extra_table)
    return {
        "format": SIDECAR_FORMAT,
        "format_version": SIDECAR_VERSION,
        "generator": {"name": "data-synth", "package": "microfit", "version": _version(),
                      "bit_generator": "numpy PCG64 via SeedSequence"},
        "seed": table.seed,
        "truth": table.truth.to_json(),
        "geometry": {
            "name": table.geometry.name,
            "params": table.geometry.params,
            "n_samples": int(table.geometry.n),
        },
        "noise": [s.describe() for s in table.noise],
        "table": tinfo,
        "conventions": CONVENTIONS,
    }


def write_table(table, output, *, force=False):
    """Write a :class:`Table` as CSV (or MERL for ``.binary``) plus its sidecar.

    Returns the sidecar dict. Both outputs are checked before either is written.
    """
    output = Path(output)
    side = _writers.sidecar_path(output)
    if side == output:
        raise ValueError(f"output {output} must not end in .json (that is the sidecar's name)")
    _writers.check_outputs([output, side], force)
    comments = [
        f"synthetic BRDF measurements written by data-synth {_version()} (microfit); "
        f"truth in {side.name}",
        f"material={table.truth.name} geometry={table.geometry.name} "
        f"noise={'+'.join(s.name for s in table.noise) or 'none'} seed={table.seed}",
    ]
    text = _writers.format_csv(table.direction_columns, table.direction_text, table.values,
                               table.sigma, table.units, table.quantity, comments)
    columns = _writers.csv_columns(table.direction_columns, table.values.shape[1],
                                   table.sigma is not None)
    digest = _writers.write_csv(output, text, force)
    sidecar = _sidecar(table, "csv", output.name, digest, table.values.shape[0], columns)
    atomic_write(side, _writers.dump_sidecar(sidecar), force=force)
    return sidecar


def write_merl(material=None, params=None, output="out.binary", *, noise=None, seed=0,
               force=False):
    """Evaluate an isotropic truth on the full MERL grid and write a ``.binary`` + sidecar.

    Cell angles come from :func:`microfit.io.merl.merl_cell_angles` (the reader's own
    convention), directions from :func:`microfit.frames.vectors_from_rusinkiewicz` with
    ``phi_h = 0``; cells with a direction at or below the horizon are written as ``-1``
    (MERL's invalid mark). Noise applies to the valid cells; a MERL file has no sigma.
    """
    from microfit.io.merl import merl_cell_angles, merl_cell_directions

    seed = _check_seed(seed)
    output = Path(output)
    side = _writers.sidecar_path(output)
    _writers.check_outputs([output, side], force)
    stages = _noise.parse_noise(noise) if isinstance(noise, (str, type(None))) else tuple(noise)
    truth = _presets.resolve_truth(material, params)
    if truth.model.anisotropic:
        raise ValueError("MERL files hold isotropic BRDFs; this truth is anisotropic")
    shape = merl_cell_angles()[0].shape
    wi, wo = (w.reshape(-1, 3) for w in merl_cell_directions())
    valid = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    f = truth.eval(wi[valid], wo[valid])
    root = np.random.SeedSequence(seed)
    _, noise_ss = root.spawn(2)
    res = _noise.apply_noise(stages, f, wi[valid], wo[valid], noise_ss)
    values = np.full((wi.shape[0], truth.n_channels), np.nan)
    values[valid] = np.where(res.values >= 0, res.values, np.nan)  # NaN: stored as -1
    if values.shape[1] == 1:
        values = np.repeat(values, 3, axis=1)
    rgb = values.T.reshape((3,) + shape)
    digest = _writers.write_merl_atomic(output, rgb, force)
    geo = _geometries.Geometry(
        "merl", wi[valid], wo[valid],
        dict(cells="full MERL grid, 90 x 90 x 180 (theta_h, theta_d, phi_d)",
             cell_angles="microfit.io.merl.merl_cell_angles (lower cell edges)", phi_h=0.0,
             n_cells=int(wi.shape[0]), n_below_horizon=int((~valid).sum())),
    )
    table = Table(truth, geo, wi[valid], wo[valid], (), [], f, res.values, None, stages,
                  res, seed, "merl-cells", "rad", "brdf")
    sidecar = _sidecar(table, "merl", output.name, digest, wi.shape[0],
                       ["r", "g", "b"], {"merl_dims": [90, 90, 180]})
    atomic_write(side, _writers.dump_sidecar(sidecar), force=force)
    return sidecar


def generate(material=None, params=None, output="out.csv", *, force=False, **kwargs):
    """Synthesize and write a table (a ``.binary`` output: the full MERL grid).

    Keyword arguments are those of :func:`synthesize` (for ``.binary``: ``noise`` and ``seed``
    only). Returns the sidecar dict.
    """
    output = Path(output)
    if output.suffix == ".binary":
        if kwargs.get("geometry", "merl") != "merl":
            raise ValueError("a .binary output is the MERL grid: use --geometry merl (or .csv)")
        extra = sorted(set(kwargs) - {"geometry", "noise", "seed", "samples"})
        if extra:
            raise ValueError(f"option(s) {', '.join(extra)} do not apply to a MERL .binary output")
        return write_merl(material, params, output, noise=kwargs.get("noise"),
                          seed=kwargs.get("seed", 0), force=force)
    table = synthesize(material, params, **kwargs)
    return write_table(table, output, force=force)
