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
  (``unfitted``);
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

__all__ = ["MAPS_FORMAT", "write_maps", "MANIFEST_NAME", "read_manifest_files"]

MAPS_FORMAT = "microfit.maps/1"
MANIFEST_NAME = "maps.json"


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
                    "identifiable": counts["identifiable"], "unfitted": counts["unfitted"]},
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
