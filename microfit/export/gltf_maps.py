"""glTF 2.0 of a parameter-map folder (``microfit fit-maps``): a textured quad, textures embedded.

The maps (:mod:`microfit.maps.writer`) are converted per texel with the conventions of
:mod:`microfit.export.gltf` -- :func:`~microfit.export.gltf.plan` decides metal or dielectric
for the whole material, :func:`~microfit.export.gltf.convert` gives every texel's glTF values,
:func:`~microfit.export.gltf.material_params` reads them back -- and stored as 8-bit PNG
textures (:mod:`microfit.export.textures`):

* ``metallicRoughnessTexture`` (linear): G = roughness ``sqrt(alpha_b)``, B = metallic (1 for
  a fit without diffuse lobe, else 0), R = 1 (unused; occlusion in an ORM packing);
  ``roughnessFactor = metallicFactor = 1``;
* ``baseColorTexture`` (sRGB-encoded): F0 for metals, the diffuse albedo for dielectrics;
* ``KHR_materials_anisotropy`` (anisotropic maps): ``anisotropyTexture`` (linear) RG = the
  direction ``(cos, sin)`` of the rotation mapped from [-1, 1] to [0, 1], B = strength ``s``
  with ``alpha_t = mix(r^2, 1, s^2)`` (axes swapped where ``alpha_y > alpha_x``), the
  rotations taken modulo pi into the half turn around their mean, so that filtering does not
  average a direction with its opposite; ``anisotropyStrength = 1``, ``anisotropyRotation = 0``;
* metals per texel: texels of a fit without diffuse lobe, and texels whose F0 would need an
  ``ior`` above 10 (:data:`microfit.export.base.ETA_MAX`; F0 > 0.669), are glTF metals
  (``metallic = 1``, ``baseColor = F0``: GGX, height-correlated Smith, Schlick with F90 = 1,
  microfit's default model exactly); a diffuse albedo such texels had is dropped (a caveat
  says how much);
* the capture's frames (its ``normal_map`` / ``tangent_map``, found through ``maps.json``'s
  ``source.capture``): ``normalTexture`` (linear, ``(n + 1) / 2``, the quad's tangent space
  being the capture's base frame), and each texel's anisotropy direction ``cos(r) t + sin(r) b``
  of its own frame ``(t, b)`` stored as its angle in the quad's tangent plane (a viewer lifts
  it back onto the texel's tangent plane); without them the quad is flat and the directions
  are relative to the quad's tangent;
* dielectrics: ``KHR_materials_ior`` with one ``ior`` for the material (glTF has no ior
  texture; :func:`~microfit.export.gltf.convert` over all texels takes it from the largest
  F0 of the map) and ``KHR_materials_specular``'s ``specularColorTexture`` (sRGB-encoded)
  ``F0 / F0(ior)`` where F0 is not grey and uniform.

Orientation: texel (row ``i``, column ``j``) of the maps lies at ``u = (j + 1/2) / W``,
``v = (i + 1/2) / H`` (row 0 at the top: glTF's UV origin is the image's top-left corner, and
PNG stores row 0 first). The quad lies in the glTF ``xy`` plane facing ``+z``, its longer side
1 long: ``+x`` is the maps' ``x`` axis (increasing column), ``+y`` their ``y`` (towards row 0),
and the tangent ``(1, 0, 0, +1)`` gives the bitangent ``n x t = +y``, so the fitted rotation
turns counter-clockwise on screen as it does in the capture's frame.

8-bit quantisation: every material's ``extras.microfit.quantisation`` states, per parameter
of the maps, the largest and the median absolute difference (and for roughness the relative
one) between the maps and what a viewer reads back (bytes -> glTF values -> microfit
parameters). Roughness is stored as ``r = sqrt(alpha)`` in steps of 1/255, so the relative
error of ``alpha`` is about ``1 / (255 r)``: 0.4 % at ``alpha = 1``, 4 % at ``alpha = 0.01``
(``r = 0.1``); the direction's two components to half a byte each, the angle to about
``sqrt(2) 0.5 / 127.5`` rad (0.3 degrees) at worst; colours are sRGB-encoded bytes, finer in
linear terms near black. Measured on the synthetic 64 x 64 capture (``data-synth capture``,
``fit-maps --anisotropic --diffuse``), max / median: alpha_x 1.7 % / 0.53 %, alpha_y 1.6 % /
0.57 % relative; rotation 5.3e-3 / 1.9e-3 rad; F0 4.1e-3 / 1.4e-3 and diffuse albedo
2.2e-3 / 5.2e-4 absolute.

Modules: this one reads the folder (:func:`read_maps`) and writes the file
(:func:`export_maps`); :mod:`~microfit.export.gltf_maps_frames` the capture's frames,
:mod:`~microfit.export.gltf_maps_material` the metals per texel and the 8-bit textures,
:mod:`~microfit.export.gltf_maps_quad` the quad and its glTF document (their names re-exported
here).

References
----------
Khronos, glTF 2.0 specification, section 3.9 "Materials" and Appendix B; the extensions
``KHR_materials_anisotropy``, ``KHR_materials_ior``, ``KHR_materials_specular``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..io.atomic import atomic_write
from ..io.fit_json import json_safe
from ..maps.writer import MANIFEST_NAME, MAPS_FORMAT
from ..model import Model
from ..params import SPECS
from . import gltf
from .base import MapsExportError as MapsExportError  # re-exported: the names of this export
from .base import check_values, param_ranges
from .gltf_maps_frames import TexelFrames as TexelFrames
from .gltf_maps_frames import read_frames as read_frames
from .gltf_maps_material import MapsMaterial as MapsMaterial
from .gltf_maps_material import material as material
from .gltf_maps_quad import Quad as Quad
from .gltf_maps_quad import document as document
from .gltf_maps_quad import quad as quad

__all__ = ["MapsExportError", "ParameterMaps", "TexelFrames", "read_frames", "MapsMaterial",
           "MapsExport", "is_maps", "read_maps", "material", "Quad", "quad", "document",
           "export_maps"]


class ParameterMaps(NamedTuple):
    """A finished ``microfit fit-maps`` folder, read whole.

    Attributes
    ----------
    manifest_path : pathlib.Path
        Its ``maps.json``.
    manifest : dict
    model : microfit.Model
    height, width : int
    params : dict
        Parameter name -> ``(H * W,)`` (scalars) or ``(H * W, 3)`` (colours) float64, texels
        in row-major order, row 0 first.
    frames : TexelFrames or None
        The capture's per-texel frames (its normal and tangent maps), if it had them.
    frames_note : str
        Why there are no frames where the maps name a capture that could not be read.
    """

    manifest_path: Path
    manifest: dict
    model: Model
    height: int
    width: int
    params: dict
    frames: object = None
    frames_note: str = ""


class MapsExport(NamedTuple):
    """What :func:`export_maps` wrote."""

    files: list
    maps: ParameterMaps
    material: MapsMaterial

    def summary(self):
        m = self.maps
        lines = [f"gltf: wrote {', '.join(str(p) for p in self.files)} ({m.height} x {m.width} "
                 f"texels; textures {', '.join(self.material.images)})"]
        for name, q in self.material.quantisation.items():
            rel = f" (relative max {q['max_rel']:.2%}, median {q['median_rel']:.2%})" \
                if "max_rel" in q else ""
            lines.append(f"8-bit quantisation {name}: max {q['max_abs']:.3g}, median "
                         f"{q['median_abs']:.3g}{rel}")
        lines += [f"caveat: {c}" for c in self.material.plan.target.caveats]
        return "\n".join(lines)


def _manifest_path(path) -> Path:
    path = Path(path)
    return path / MANIFEST_NAME if path.is_dir() else path


def export_maps_files(source, output=None, *, force=False):
    """Every file :func:`export_maps` reads and writes, checked (:mod:`microfit.io.guard`).

    Inputs: the ``maps.json`` (validated: :func:`microfit.io.maps_json.read_maps_document`)
    and every map it names; output: the glTF (default the folder's name with ``.glb``).

    Raises
    ------
    MapsExportError
        No readable, finished ``maps.json``.
    microfit.io.guard.GuardError
        A path the file policy refuses (e.g. the output is one of the maps).
    """
    from ..io import guard
    from ..io.maps_json import FitDocumentError, read_maps_document

    maps_path = _manifest_path(source)
    if not os.path.lexists(maps_path):
        raise MapsExportError(f"{maps_path}: not found; a maps folder without "
                              f"{MANIFEST_NAME} is not a finished microfit fit-maps output")
    inputs = [guard.check_input("", maps_path, what="a maps.json")]
    try:
        doc = read_maps_document(maps_path)
    except FitDocumentError as exc:
        raise MapsExportError(str(exc)) from None
    maps = [maps_path.parent / entry["file"] for entry in doc["files"].values()]
    # A missing map is reported by read_maps (with the EXR reader's words); the rest are
    # inputs the output may not replace.
    inputs += [guard.check_input("", path, what="a map (EXR)") for path in maps
               if os.path.lexists(path)]
    out = Path(output) if output is not None else Path(
        (maps_path.parent.resolve().name or "maps") + ".glb")
    return guard.check_plan(inputs, [guard.check_output("-o", out, force=force)])


def is_maps(path) -> bool:
    """Whether ``path`` is a maps folder (any folder: it is refused later if unfinished) or a
    JSON file whose ``format`` is ``microfit.maps/1``."""
    path = Path(path)
    if path.is_dir():
        return True
    if not path.is_file() or path.suffix.lower() != ".json":
        return False
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(doc, dict) and str(doc.get("format", "")).startswith("microfit.maps/")


def read_maps(path, capture=None) -> ParameterMaps:
    """Read a finished maps folder (or its ``maps.json``): the manifest, the model, every
    parameter map, and the capture's frames (:func:`read_frames`).

    ``capture``: the capture manifest the maps were fitted from; default the one
    ``maps.json`` names (``source.capture``, as given to ``fit-maps`` or beside the maps).

    Raises
    ------
    MapsExportError
        No ``maps.json`` (an unfinished fit), another format, a missing or mis-sized EXR,
        a non-finite texel; one line naming the file.
    """
    from ..io.exr import ExrError, exr_info, read_exr_rows

    manifest_path = _manifest_path(path)
    if not manifest_path.is_file():
        raise MapsExportError(f"{manifest_path}: not found; a maps folder without "
                              f"{MANIFEST_NAME} is not a finished microfit fit-maps output")
    from ..io.maps_json import FitDocumentError, read_maps_document

    try:
        doc = read_maps_document(manifest_path)
    except FitDocumentError as exc:
        raise MapsExportError(str(exc)) from None
    except OSError as exc:
        raise MapsExportError(f"{manifest_path}: cannot read ({exc.strerror or exc})") from None
    try:
        height, width = int(doc["height"]), int(doc["width"])
        spec = doc["model"]
        model = Model(ndf=spec["ndf"], anisotropic=bool(spec["anisotropic"]),
                      masking=spec["masking"], fresnel=spec["fresnel"],
                      diffuse=bool(spec["diffuse"]), multiscatter=bool(spec["multiscatter"]))
        files, channels = doc["files"], list(doc["channels"])
    except (KeyError, TypeError, ValueError) as exc:
        raise MapsExportError(f"{manifest_path}: bad or missing field ({exc})") from None
    params = {}
    for name in model.param_names:
        try:
            exr = manifest_path.parent / str(files[name]["file"])
        except (KeyError, TypeError):
            raise MapsExportError(f"{manifest_path}: no map of {name!r} in 'files'") from None
        names = channels if SPECS[name].colour else ["Y"]
        try:
            h, w, present, _ = exr_info(exr)
        except ExrError as exc:
            raise MapsExportError(str(exc)) from None
        if (h, w) != (height, width):
            raise MapsExportError(f"{exr}: {h} x {w} pixels, {manifest_path} says "
                                  f"{height} x {width}")
        missing = [c for c in names if c not in present]
        if missing:
            raise MapsExportError(f"{exr}: no channel {missing[0]!r}")
        data = read_exr_rows(exr, names, 0, height - 1).astype(np.float64)
        bad = ~np.isfinite(data)
        if bad.any():
            i, j, k = np.argwhere(bad)[0]
            raise MapsExportError(f"{exr}: {int(bad.sum())} non-finite values (first at row "
                                  f"{i}, column {j}, channel {names[k]})")
        data = data.reshape(height * width, len(names))
        check_values(str(exr), {name: data}, param_ranges([name]),
                     where=lambda _, flat, w=width, c=len(names): (
                         f" at row {flat // c // w}, column {flat // c % w}"))
        if SPECS[name].colour:
            params[name] = np.broadcast_to(data, (data.shape[0], 3)).copy() \
                if data.shape[1] == 1 else data
        else:
            params[name] = data[:, 0]
    frames, note = read_frames(doc, manifest_path, height, width, capture)
    return ParameterMaps(manifest_path, doc, model, height, width, params, frames, note)


def _extras(maps, mat):
    m = maps.manifest
    return json_safe({"microfit": {
        "source": str(maps.manifest_path), "format": MAPS_FORMAT,
        "texels": {"height": maps.height, "width": maps.width,
                   "layout": "texel (row i, column j) at u = (j + 0.5) / W, v = (i + 0.5) / H; "
                             "row 0 at the top"},
        "model": m.get("model"), "summary": m.get("summary"), "choices": mat.plan.choices,
        "caveats": list(mat.plan.target.caveats),
        "textures": {
            "metallicRoughness": "linear; G = roughness sqrt(alpha_b), B = metallic",
            "baseColor": "sRGB-encoded; F0 where metallic (B of metallicRoughness) is 1, "
                         "else the diffuse albedo",
            "anisotropy": "linear; RG = (cos, sin) of the direction in the quad's tangent "
                          "space (the texel's rotated tangent projected onto it) mapped to "
                          "[0, 1], B = strength",
            "specularColor": "sRGB-encoded; F0 / F0(ior)",
            "normal": "linear; the capture's normal map in the quad's tangent space "
                      "(glTF normalTexture)"},
        "metal_texels": int(np.sum(mat.metal)) if mat.metal is not None else None,
        "frames": maps.frames.source if maps.frames is not None else None,
        "quantisation": {
            "method": "8-bit round trip: maps -> glTF values -> bytes -> glTF values -> "
                      "microfit parameters, against the maps; abs = |read back - map|, "
                      "rel = abs / map; rotation modulo pi; anisotropic axes ordered "
                      "alpha_x >= alpha_y",
            **mat.quantisation},
    }})


def export_maps(source, output=None, *, force=False, capture=None) -> MapsExport:
    """Write the glTF of a finished maps folder (or its ``maps.json``).

    Parameters
    ----------
    source : str or os.PathLike
        The ``--out-dir`` of ``microfit fit-maps`` or the ``maps.json`` in it.
    output : path, optional
        A ``.glb`` (binary container) or ``.gltf`` (JSON, buffer as a data URI) name;
        default the folder's name with ``.glb`` in the current folder.
    force : bool
        Overwrite an existing output.
    capture : path, optional
        The capture manifest the maps were fitted from (its normal and tangent maps give the
        quad's ``normalTexture`` and the anisotropy directions' frames); default the one
        ``maps.json`` names.

    Returns
    -------
    MapsExport

    Raises
    ------
    MapsExportError
        The folder is not a finished, readable maps output.
    UnsupportedExport
        glTF cannot represent the maps (Beckmann).
    FileExistsError, FileNotFoundError, IsADirectoryError
        From the atomic writer (checked before anything is computed).
    """
    from ..io import guard

    files = export_maps_files(source, output, force=force)
    out = files.outputs[0].path
    maps = read_maps(source, capture)
    mat = material(maps)
    extras = _extras(maps, mat)
    with guard.write_outputs(files):
        if out.suffix.lower() == ".glb":
            atomic_write(out, gltf.glb(*document(maps, mat, binary=True, extras=extras)),
                         force=force)
        else:
            atomic_write(out, json.dumps(document(maps, mat, extras=extras), indent=1) + "\n",
                         force=force)
    return MapsExport([out], maps, mat)
