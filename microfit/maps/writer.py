"""Parameter maps out: one EXR per parameter (value and stderr), masks, and a JSON manifest.

Files in the output folder (``H x W`` pixels, float32, one texel per pixel):

* ``<param>.exr`` for each fitted parameter of the model (``alpha`` or ``alpha_x``,
  ``alpha_y``, ``rotation``; ``f0``; ``diffuse_albedo``): channels ``Y`` and ``stderr.Y``
  (scalars) or ``R``, ``G``, ``B`` and ``stderr.R`` ... (colours). ``alpha`` is alpha itself
  (not perceptual roughness); ``rotation`` is in radians, in [-pi/2, pi/2), counter-clockwise
  from the base frame's ``x`` axis (after the per-texel tangent, if any);
* ``objective.exr``: ``Y`` the reduced objective ``rss / dof`` (about the log-noise variance
  where the model fits), ``rss`` and ``dof``;
* ``masks.exr``: ``converged``, ``identifiable`` (1 or 0) and ``max_vif``; a texel without a
  usable sample has NaN standard errors and 0 in both masks, and is counted in the summary
  (``unfitted``); a texel whose lack-of-fit test fails is not converged;
* ``lack_of_fit.exr``: the lack-of-fit test of every texel, as ``microfit fit`` tests a
  table without sigma (:mod:`microfit.solve.lackfit`): ``Y`` the ratio of the residual RMS
  to the local noise estimated from geometric neighbours (about 1 where the model describes
  the data; NaN where the test could not be made), ``p_value``, and ``flag`` (0 none,
  1 warning, 2 far outside the noise: not converged). The summary counts the texels flagged
  (``lack_of_fit_warnings``, ``lack_of_fit_failures``) and those tested
  (``lack_of_fit_tested``);
* ``maps.json`` (``"format": "microfit.maps/1"``), written last: the model, conventions, the
  files and their channels, summary counts, the solver settings and the source capture. A
  folder without ``maps.json`` is not a finished fit, whatever EXR files it holds.

Every file goes through the atomic writer (:mod:`microfit.io.atomic`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write
from ..params import SPECS
from ..io.exr import write_exr_bands
from ..solve.lackfit import FAIL_CODE, WARNING_CODE

__all__ = ["MAPS_FORMAT", "write_maps", "MANIFEST_NAME", "LACK_ARRAYS", "read_manifest_files"]

MAPS_FORMAT = "microfit.maps/1"
MANIFEST_NAME = "maps.json"
#: The lack-of-fit arrays of a checkpoint tile: the ratio, its p-value, the flag code.
LACK_ARRAYS = ("lack_of_fit", "lack_of_fit.p_value", "lack_of_fit.flag")


#: What ``lack_of_fit.exr`` holds (its ``microfit:doc`` attribute).
LACK_DOC = ("lack-of-fit test per texel (microfit.solve.lackfit): Y = residual RMS / local "
            "noise from geometric neighbours (NaN: not tested), p_value, flag (0 none, "
            "1 warning, 2 far outside the noise: not converged)")


def _param_channels(name, channels):
    return list(channels) if SPECS[name].colour else ["Y"]


def write_maps(out_dir, model, height, width, channels, tiles, checkpoint, info, *,
               force=False):
    """Assemble the tiles' results into maps, band by band (memory: one tile's results).

    ``tiles`` are the :class:`~microfit.maps.tiles.Tile` objects (bands of rows, top to
    bottom), ``checkpoint`` the :class:`~microfit.maps.tiles.Checkpoint` holding them,
    ``info`` extra manifest fields. Each EXR file is written through
    :func:`~microfit.io.exr.write_exr_bands`, one tile's rows at a time. Returns the
    manifest dict.
    """
    out = Path(out_dir)

    def band(tile, keys):
        n = tile.n_texels(width)
        rows = tile.last - tile.first + 1
        return {key: np.asarray(checkpoint.load(tile.index, key))[:n].reshape(rows, width, -1)
                for key in keys}

    def write(name, make, attributes=None):
        """``make(tile)``: the channels of one band."""
        write_exr_bands(out / f"{name}.exr", height, width, (make(t) for t in tiles),
                        attributes=attributes, force=force)

    files = {}
    for name in model.param_names:
        chans = _param_channels(name, channels)

        def param_band(tile, name=name, chans=chans):
            got = band(tile, (name, name + ".stderr"))
            data = {}
            for k, c in enumerate(chans):
                data[c] = got[name][:, :, k]
                data[f"stderr.{c}"] = got[name + ".stderr"][:, :, k]
            return data

        write(name, param_band, {"microfit:parameter": name, "microfit:doc": SPECS[name].doc})
        files[name] = {"file": f"{name}.exr", "channels": sorted([*chans, *(
            f"stderr.{c}" for c in chans)])}

    def objective_band(tile):
        got = band(tile, ("objective", "dof"))
        rss, dof = got["objective"][:, :, 0], got["dof"][:, :, 0].astype(np.float64)
        return {"Y": rss / dof, "rss": rss, "dof": dof}

    write("objective", objective_band)
    files["objective"] = {"file": "objective.exr", "channels": ["Y", "dof", "rss"]}
    counts = {"converged": 0, "identifiable": 0, "unfitted": 0}

    def mask_band(tile):
        got = band(tile, ("converged", "identifiable", "max_vif", "unfitted"))
        for key in counts:
            counts[key] += int(got[key].sum())
        return {key: got[key][:, :, 0] for key in ("converged", "identifiable", "max_vif")}

    write("masks", mask_band)
    files["masks"] = {"file": "masks.exr", "channels": ["converged", "identifiable",
                                                        "max_vif"]}
    lack = {"tested": 0, "warnings": 0, "failures": 0}

    def lack_band(tile):
        try:
            got = band(tile, LACK_ARRAYS)
        except KeyError:  # results without the test (not a tile of fit_maps): not tested
            got = band(tile, ("objective",))["objective"]
            got = {"lack_of_fit": np.full(got.shape, np.nan), "lack_of_fit.flag":
                   np.zeros(got.shape), "lack_of_fit.p_value": np.full(got.shape, np.nan)}
        ratio, flags = got["lack_of_fit"][:, :, 0], got["lack_of_fit.flag"][:, :, 0]
        lack["tested"] += int(np.isfinite(ratio).sum())
        lack["warnings"] += int((flags == WARNING_CODE).sum())
        lack["failures"] += int((flags == FAIL_CODE).sum())
        return {"Y": ratio, "p_value": got["lack_of_fit.p_value"][:, :, 0], "flag": flags}

    write("lack_of_fit", lack_band, {"microfit:doc": LACK_DOC})
    files["lack_of_fit"] = {"file": "lack_of_fit.exr", "channels": ["Y", "flag", "p_value"]}
    doc = {
        "format": MAPS_FORMAT,
        "complete": True,
        "width": width,
        "height": height,
        "channels": list(channels),
        "model": {"ndf": model.ndf, "anisotropic": bool(model.anisotropic),
                  "masking": model.masking, "fresnel": model.fresnel,
                  "diffuse": bool(model.diffuse), "multiscatter": bool(model.multiscatter)},
        "conventions": {"roughness": "alpha (not perceptual)",
                        "roughness_convention": model.roughness_convention,
                        "rotation": "radians in [-pi/2, pi/2), counter-clockwise from the "
                                    "local x axis; alpha_x >= alpha_y",
                        "colour": "linear Rec.709", "brdf_units": "1/sr",
                        "stderr": "Laplace: sqrt of diag(s^2 (J^T J)^-1), s^2 = rss / dof, "
                                  "log loss"},
        "files": files,
        "summary": {"texels": int(height * width), "converged": counts["converged"],
                    "identifiable": counts["identifiable"], "unfitted": counts["unfitted"],
                    "lack_of_fit_tested": lack["tested"],
                    "lack_of_fit_warnings": lack["warnings"],
                    "lack_of_fit_failures": lack["failures"]},
    }
    doc.update(info)
    atomic_write(out / MANIFEST_NAME, json.dumps(doc, indent=2) + "\n", force=force)
    return doc


def read_manifest_files(path):
    """The file names a ``maps.json`` lists (empty when it is unreadable or not ours): the
    outputs a later fit with ``--force`` may replace."""
    try:
        if path.stat().st_size > (1 << 24):
            return []
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return []
    files = doc.get("files") if isinstance(doc, dict) else None
    if not isinstance(files, dict):
        return []
    names = []
    for entry in files.values():
        name = entry.get("file") if isinstance(entry, dict) else None
        if isinstance(name, str) and name and "/" not in name and name not in (".", ".."):
            names.append(name)
    return names
