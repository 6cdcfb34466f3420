"""Parameter maps out: one EXR per parameter (value and stderr), masks, and a JSON manifest.

Files in the output folder (``H x W`` pixels, float32, one texel per pixel):

* ``<param>.exr`` for each fitted parameter of the model (``alpha`` or ``alpha_x``,
  ``alpha_y``, ``rotation``; ``f0``; ``diffuse_albedo``): channels ``Y`` and ``stderr.Y``
  (scalars) or ``R``, ``G``, ``B`` and ``stderr.R`` ... (colours). ``alpha`` is alpha itself
  (not perceptual roughness); ``rotation`` is in radians, in [-pi/2, pi/2), counter-clockwise
  from the base frame's ``x`` axis (after the per-texel tangent, if any);
* ``objective.exr``: ``Y`` the reduced objective ``rss / dof`` (about the log-noise variance
  where the model fits), ``rss`` and ``dof``;
* ``masks.exr``: ``converged``, ``identifiable`` (1 or 0) and ``max_vif``;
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
from .exr import write_exr

__all__ = ["MAPS_FORMAT", "write_maps", "MANIFEST_NAME"]

MAPS_FORMAT = "microfit.maps/1"
MANIFEST_NAME = "maps.json"


def _param_channels(name, channels):
    return list(channels) if SPECS[name].colour else ["Y"]


def write_maps(out_dir, model, height, width, channels, tiles, checkpoint, info, *,
               force=False):
    """Assemble the tiles' results into maps, one parameter at a time (bounded memory).

    ``tiles`` are the :class:`~microfit.maps.tiles.Tile` objects, ``checkpoint`` the
    :class:`~microfit.maps.tiles.Checkpoint` holding them, ``info`` extra manifest fields.
    Returns the manifest dict.
    """
    out = Path(out_dir)

    def gather(key):
        return np.concatenate([checkpoint.load(t.index, key)[:t.n_texels(width)]
                               for t in tiles])

    files = {}
    for name in model.param_names:
        value, err = gather(name), gather(name + ".stderr")
        chans = _param_channels(name, channels)
        data = {}
        for k, c in enumerate(chans):
            v = value if value.ndim == 1 else value[:, k]
            e = err if err.ndim == 1 else err[:, k]
            data[c] = v.reshape(height, width)
            data[f"stderr.{c}"] = e.reshape(height, width)
        write_exr(out / f"{name}.exr", data, force=force,
                  attributes={"microfit:parameter": name, "microfit:doc": SPECS[name].doc})
        files[name] = {"file": f"{name}.exr", "channels": sorted(data)}
    rss, dof = gather("objective"), gather("dof").astype(np.float64)
    write_exr(out / "objective.exr", {"Y": (rss / dof).reshape(height, width),
                                      "rss": rss.reshape(height, width),
                                      "dof": dof.reshape(height, width)}, force=force)
    files["objective"] = {"file": "objective.exr", "channels": ["Y", "dof", "rss"]}
    conv, ident = gather("converged"), gather("identifiable")
    write_exr(out / "masks.exr", {"converged": conv.reshape(height, width),
                                  "identifiable": ident.reshape(height, width),
                                  "max_vif": gather("max_vif").reshape(height, width)},
              force=force)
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
        "summary": {"texels": int(height * width), "converged": int(conv.sum()),
                    "identifiable": int(ident.sum())},
    }
    doc.update(info)
    atomic_write(out / MANIFEST_NAME, json.dumps(doc, indent=2) + "\n", force=force)
    return doc
