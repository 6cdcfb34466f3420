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

References
----------
Khronos, glTF 2.0 specification, section 3.9 "Materials" and Appendix B; the extensions
``KHR_materials_anisotropy``, ``KHR_materials_ior``, ``KHR_materials_specular``.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..io.atomic import atomic_write
from ..io.fit_json import json_safe
from ..maps.writer import MANIFEST_NAME, MAPS_FORMAT
from ..model import Model
from ..params import SPECS
from . import gltf
from .base import UnsupportedExport, check_values, param_ranges
from .textures import dequantise, encode_png, quantise, srgb_decode, srgb_encode

__all__ = ["MapsExportError", "ParameterMaps", "TexelFrames", "read_frames", "MapsMaterial",
           "MapsExport", "is_maps", "read_maps", "material", "quad", "document", "export_maps"]

#: Sampler: linear filtering, clamped at the edges (no wrap-around bleeding).
_SAMPLER = {"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}


class MapsExportError(ValueError):
    """A maps folder that cannot be exported; the message is one line naming the file."""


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


class TexelFrames(NamedTuple):
    """Per-texel shading frames of the capture the maps were fitted from, in its base frame
    (``x`` along increasing columns, ``y`` towards row 0, ``z`` the sample's normal), by the
    rule of :func:`microfit.maps.capture.texel_frames`; ``(H * W, 3)`` each.

    Attributes
    ----------
    normal, tangent, bitangent : ndarray
    source : str
        The normal (and tangent) map files.
    """

    normal: np.ndarray
    tangent: np.ndarray
    bitangent: np.ndarray
    source: str


class MapsMaterial(NamedTuple):
    """The glTF material of a :class:`ParameterMaps`: textures, factors and their accuracy.

    Attributes
    ----------
    plan : microfit.export.base.Plan
        glTF's model and the choices (metal, specular, anisotropic) for the whole material.
    images : dict
        Texture role (``"metallicRoughness"``, ``"baseColor"``, ``"anisotropy"``,
        ``"specularColor"``) -> ``uint8 (H, W, 3)``.
    factors : dict
        Material-wide glTF values (``ior``, ``specularFactor``).
    quantisation : dict
        Parameter -> ``{"max_abs", "median_abs"[, "max_rel", "median_rel"]}``.
    metal : ndarray of bool
        Per texel (row-major): exported with the glTF metal model.
    """

    plan: object
    images: dict
    factors: dict
    quantisation: dict
    metal: np.ndarray = None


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

    Inputs: the ``maps.json`` (validated: :func:`microfit.io.fit_json.read_maps_document`)
    and every map it names; output: the glTF (default the folder's name with ``.glb``).

    Raises
    ------
    MapsExportError
        No readable, finished ``maps.json``.
    microfit.io.guard.GuardError
        A path the file policy refuses (e.g. the output is one of the maps).
    """
    from ..io import guard
    from ..io.fit_json import FitDocumentError, read_maps_document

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
    from ..io.fit_json import FitDocumentError, read_maps_document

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


def _capture_path(doc, manifest_path, capture):
    if capture is not None:
        return Path(capture)
    source = doc.get("source") if isinstance(doc.get("source"), dict) else {}
    name = source.get("capture")
    if not isinstance(name, str) or not name.endswith(".json"):
        return None
    for cand in (Path(name), manifest_path.parent / name,
                 manifest_path.parent / Path(name).name):
        if cand.is_file():
            return cand
    return None


def read_frames(doc, manifest_path, height, width, capture=None):
    """``(frames, note)``: the per-texel :class:`TexelFrames` of the capture behind a maps
    manifest, or ``None`` where the capture has no normal map (a tangent map without a
    normal map is not used by the fit either), is not found (an arrays/NPZ capture, a moved
    folder; ``note`` empty) or cannot be read (``note`` says why).

    Raises
    ------
    MapsExportError
        The capture's frame maps are of another size than the maps, or hold a texel without
        a frame (a zero or non-finite normal).
    """
    from ..maps.capture import CaptureError, read_capture, texel_frames
    from ..io.exr import ExrError, read_exr_rows

    path = _capture_path(doc, manifest_path, capture)
    if path is None:
        return None, ""
    try:
        cap = read_capture(path)
        if cap.normal_map is None:
            return None, ""
        normals = read_exr_rows(cap.normal_map, ("X", "Y", "Z"), 0, cap.height - 1)
        tangents = None if cap.tangent_map is None else read_exr_rows(
            cap.tangent_map, ("X", "Y", "Z"), 0, cap.height - 1)
    except (CaptureError, ExrError, OSError) as exc:
        return None, f"the capture's frames were not read ({exc}): exported flat"
    if (cap.height, cap.width) != (height, width):
        raise MapsExportError(f"{path}: {cap.height} x {cap.width} pixels, "
                              f"{manifest_path} says {height} x {width}")
    with np.errstate(invalid="ignore", divide="ignore"):
        n, t, b = texel_frames(np.asarray(normals, np.float64).reshape(-1, 3),
                               None if tangents is None else
                               np.asarray(tangents, np.float64).reshape(-1, 3))
    bad = ~np.all(np.isfinite(np.concatenate([n, t, b], axis=1)), axis=1) | (n[:, 2] <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MapsExportError(f"{cap.normal_map}: texel at row {i // width}, column "
                              f"{i % width} has no frame (normal zero, not finite, facing away, "
                              "or along its tangent)")
    names = ", ".join(str(m) for m in (cap.normal_map, cap.tangent_map) if m is not None)
    return TexelFrames(n, t, b, names), ""


class _MapsFit(NamedTuple):
    """What :func:`microfit.export.gltf.plan` reads of a fit, with per-texel parameters."""

    model: Model
    params: dict


def _canonical(model, p):
    """``(alpha_t, alpha_b, rotation)`` with ``alpha_t >= alpha_b`` (the BRDF is pi-periodic
    in the rotation, and ``(ax, ay, r)`` equals ``(ay, ax, r + pi/2)``)."""
    if not model.anisotropic:
        return {"alpha": np.asarray(p["alpha"])}
    ax, ay, rot = (np.asarray(p[k], np.float64) for k in ("alpha_x", "alpha_y", "rotation"))
    swap = ay > ax
    return {"alpha_x": np.where(swap, ay, ax), "alpha_y": np.where(swap, ax, ay),
            "rotation": rot + np.where(swap, 0.5 * math.pi, 0.0)}


def _stats(name, got, want):
    err = np.abs(got - want)
    if name == "rotation":  # pi-periodic
        err = np.abs(np.remainder(got - want + 0.5 * math.pi, math.pi) - 0.5 * math.pi)
    out = {"max_abs": float(err.max()), "median_abs": float(np.median(err))}
    if name.startswith("alpha"):
        rel = err / np.maximum(np.abs(want), 1e-12)
        out.update(max_rel=float(rel.max()), median_rel=float(np.median(rel)))
    return out


def material(maps: ParameterMaps) -> MapsMaterial:
    """Convert every texel with :func:`microfit.export.gltf.convert`, quantise to 8-bit
    textures, and measure what the quantisation changes (the round trip through the bytes).

    Raises
    ------
    UnsupportedExport
        A Beckmann fit (glTF is GGX only), or colours that are not 1 or 3 channels.
    """
    model = maps.model
    if model.ndf != "ggx":
        raise UnsupportedExport(f"glTF 2.0 has no {model.ndf} distribution (GGX only): fit the "
                                "maps with --ndf ggx to export them to glTF")
    plan = gltf.plan(_MapsFit(model, maps.params))
    p = {k: jnp.asarray(v) for k, v in maps.params.items()}
    n = maps.height * maps.width
    # Per texel: a metal (glTF's metal model, metallic = 1, baseColor = F0) where the fit has
    # no diffuse lobe, or where its F0 needs an ior above ETA_MAX; else a dielectric.
    if plan.choices["metal"]:
        metal = np.ones(n, bool)
    else:
        metal = np.max(np.atleast_2d(maps.params["f0"]), axis=-1) > gltf.F0_IOR_MAX
        metal = np.broadcast_to(metal, (n,))
    as_metal = plan._replace(choices={**plan.choices, "metal": True})
    as_dielectric = plan._replace(choices={**plan.choices, "metal": False})
    values = {}
    if metal.any():
        values = {k: np.asarray(v, np.float64) for k, v in gltf.convert(
            model, as_metal, p).items()}
    if not metal.all():
        # The material-wide ior from the dielectric texels only.
        pd = dict(p, f0=jnp.where(jnp.asarray(metal)[:, None], 0.0, p["f0"]))
        diel = {k: np.asarray(v, np.float64) for k, v in gltf.convert(
            model, as_dielectric, pd).items()}
        for k, v in diel.items():
            if k in values and np.ndim(v) and np.shape(v)[0] == n:
                mask = metal.reshape((n,) + (1,) * (np.ndim(v) - 1))
                values[k] = np.where(mask, values[k], v)
            elif k not in values:
                values[k] = v
        values["metallicFactor"] = metal.astype(np.float64)
    else:
        values["metallicFactor"] = np.ones(n)
    check_values("gltf", values, gltf.RANGES,
                 where=lambda _, flat, w=maps.width: f" at texel {flat}")
    shape = (maps.height, maps.width, 3)
    ones = np.full(n, 255, np.uint8)
    rough_q = quantise(values["roughnessFactor"])
    metal_q = np.where(metal, 255, 0).astype(np.uint8)
    images = {"metallicRoughness": np.stack([ones, rough_q, metal_q], axis=-1).reshape(shape)}
    base_q = quantise(srgb_encode(values["baseColorFactor"]))
    images["baseColor"] = base_q.reshape(shape)
    seen = {"roughnessFactor": dequantise(rough_q),
            "baseColorFactor": srgb_decode(dequantise(base_q))}
    factors = {}
    frames = maps.frames
    if frames is not None:
        normal_q = quantise(0.5 * (frames.normal + 1.0))
        images["normal"] = normal_q.reshape(shape)
    if plan.choices["anisotropic"]:
        rot = np.asarray(values["anisotropyRotation"], np.float64)
        if frames is not None:
            # The direction relative to the texel's own tangent, as an angle in the quad's
            # tangent space (base x, y): the in-plane angle of cos(r) t + sin(r) b.
            d = np.cos(rot)[:, None] * frames.tangent + np.sin(rot)[:, None] * frames.bitangent
            rot = np.arctan2(d[:, 1], d[:, 0])
        rot = _half_turn(rot, values["anisotropyStrength"])
        aniso_q = quantise(np.stack([0.5 * (np.cos(rot) + 1.0), 0.5 * (np.sin(rot) + 1.0),
                                     values["anisotropyStrength"]], axis=-1))
        images["anisotropy"] = aniso_q.reshape(shape)
        d = 2.0 * dequantise(aniso_q[:, :2]) - 1.0
        seen_rot = np.arctan2(d[:, 1], d[:, 0])
        if frames is not None:  # back to the texel's tangent frame, as the viewer shades
            seen_rot = _frame_angle(seen_rot, frames)
        seen["anisotropyRotation"] = seen_rot
        seen["anisotropyStrength"] = dequantise(aniso_q[:, 2])
    if not metal.all():
        factors["ior"] = float(np.max(values["ior"]))
        # Per texel, as the other values (one ior for uniform F0 would make F0 (3,)).
        seen["ior"] = np.broadcast_to(np.asarray(values["ior"], np.float64), (n,))
    if plan.choices["specular"] and not metal.all():
        spec_q = quantise(srgb_encode(values["specularColorFactor"]))
        images["specularColor"] = spec_q.reshape(shape)
        factors["specularFactor"] = float(np.max(values["specularFactor"]))
        seen["specularFactor"] = values["specularFactor"]
        seen["specularColorFactor"] = srgb_decode(dequantise(spec_q))
    back = gltf.material_params(seen, True, model.anisotropic, False)
    if not metal.all():
        diel = gltf.material_params(seen, False, model.anisotropic, model.diffuse)
        as_metal_too = {"f90": 1.0, "diffuse_albedo": 0.0}
        for k, v in diel.items():
            v = np.asarray(v, np.float64)
            m = np.broadcast_to(np.asarray(back.get(k, as_metal_too.get(k)), np.float64),
                                v.shape) if v.ndim else np.asarray(back.get(k, v))
            if v.ndim and v.shape[0] == n:
                back[k] = np.where(metal.reshape((n,) + (1,) * (v.ndim - 1)), m, v)
            else:
                back.setdefault(k, v)
    back = {k: np.asarray(v, np.float64) for k, v in back.items()}
    want, got = _canonical(model, maps.params), _canonical(model, back)
    quant = {k: _stats(k, got[k], want[k]) for k in want}
    for k in ("f0", "diffuse_albedo"):
        if k in maps.params:
            quant[k] = _stats(k, np.broadcast_to(back[k], maps.params[k].shape),
                              maps.params[k])
    caveats = []
    if metal.any() and not metal.all():
        dropped = np.max(maps.params["diffuse_albedo"][metal]) if model.diffuse else 0.0
        caveats.append(f"{int(metal.sum())} of {n} texels with F0 above {gltf.F0_IOR_MAX:.3g} "
                       "(an ior above 10) exported as metal (metallic = 1, baseColor = F0); "
                       f"their diffuse albedo (up to {dropped:.3g}) is dropped")
    if maps.frames_note:
        caveats.append(maps.frames_note)
    elif frames is None and model.anisotropic:
        caveats.append("no normal map found for the maps' capture: the quad is flat and the "
                       "anisotropy directions are relative to its tangent")
    plan = plan._replace(target=dataclasses.replace(
        plan.target, caveats=tuple(plan.target.caveats) + tuple(caveats)))
    return MapsMaterial(plan, images, factors, quant, metal)


def _frame_angle(angle, frames):
    """The rotation from the texel's tangent of the tangent-plane direction whose in-plane
    (base ``x``, ``y``) angle is ``angle``: the direction lifted along ``z`` onto the
    texel's tangent plane (the inverse of the projection :func:`material` stores)."""
    n = frames.normal
    v = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=-1)
    v[:, 2] = -(v[:, 0] * n[:, 0] + v[:, 1] * n[:, 1]) / n[:, 2]
    return np.arctan2(np.sum(v * frames.bitangent, axis=-1), np.sum(v * frames.tangent, axis=-1))


def _half_turn(rotation, strength):
    """The rotations, modulo pi, in the half turn centred on their strength-weighted axial
    mean: the lobe is pi-periodic but the texture's direction vector is not, and filtering
    (linear, mipmaps) averages neighbouring vectors, so ``r`` and ``r + pi`` side by side
    would cancel. Centred on the mean, a map's directions flip only where they lie about
    pi/2 from it (Mardia & Jupp, "Directional Statistics", 2000, sec. 9.3: axial data)."""
    w = np.asarray(strength, np.float64) ** 2
    centre = 0.5 * math.atan2(float(np.sum(w * np.sin(2 * rotation))),
                              float(np.sum(w * np.cos(2 * rotation))))
    return centre + np.remainder(rotation - centre + 0.5 * math.pi, math.pi) - 0.5 * math.pi


class Quad(NamedTuple):
    """A textured rectangle (float32 vertex arrays, uint32 indices)."""

    positions: np.ndarray  # (4, 3)
    normals: np.ndarray  # (4, 3)
    tangents: np.ndarray  # (4, 4)
    uv: np.ndarray  # (4, 2)
    indices: np.ndarray  # (6,)


def quad(height, width) -> Quad:
    """The quad of ``height x width`` texels in the ``xy`` plane facing ``+z``, its longer
    side 1, UV ``(0, 0)`` at the top-left corner (see the module notes)."""
    a = 0.5 * width / max(height, width)
    b = 0.5 * height / max(height, width)
    # top-left, top-right, bottom-left, bottom-right
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float32)
    positions = np.stack([-a + 2 * a * uv[:, 0], b - 2 * b * uv[:, 1], np.zeros(4)], axis=-1)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    tangents = np.tile([1.0, 0.0, 0.0, 1.0], (4, 1))
    indices = np.array([0, 2, 1, 1, 2, 3], np.uint32)  # counter-clockwise seen from +z
    return Quad(positions.astype(np.float32), normals.astype(np.float32),
                tangents.astype(np.float32), uv, indices)


def _texture(doc, blob, role, pixels):
    """Append a PNG image, its texture and bufferView; the texture's index."""
    png = encode_png(pixels)
    blob.extend(b"\0" * (-len(blob) % 4))
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(png)})
    blob.extend(png)
    doc["images"].append({"bufferView": len(doc["bufferViews"]) - 1, "mimeType": "image/png",
                          "name": role})
    doc["textures"].append({"sampler": 0, "source": len(doc["images"]) - 1, "name": role})
    return {"index": len(doc["textures"]) - 1}


def document(maps: ParameterMaps, mat: MapsMaterial, *, binary=False, extras=None):
    """The glTF 2.0 document of the textured quad: a JSON dict with the buffer as a data URI,
    or, with ``binary``, ``(dict without the URI, buffer bytes)`` for a ``.glb``."""
    name = maps.manifest_path.parent.name or "microfit maps"
    doc = {"asset": {"version": "2.0", "generator": "microfit export (maps)"}, "scene": 0,
           "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": name}],
           "bufferViews": [], "accessors": [], "images": [], "textures": [],
           "samplers": [dict(_SAMPLER)]}
    blob = bytearray()
    q = quad(maps.height, maps.width)
    attributes = {
        "POSITION": gltf.accessor(doc, blob, q.positions, "VEC3", 34962, minmax=True),
        "NORMAL": gltf.accessor(doc, blob, q.normals, "VEC3", 34962),
        "TANGENT": gltf.accessor(doc, blob, q.tangents, "VEC4", 34962),
        "TEXCOORD_0": gltf.accessor(doc, blob, q.uv, "VEC2", 34962),
    }
    indices = gltf.accessor(doc, blob, q.indices, "SCALAR", 34963)
    doc["meshes"] = [{"name": name, "primitives": [
        {"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]}]
    tex = {role: _texture(doc, blob, role, px) for role, px in mat.images.items()}
    # The per-texel frames: the tangent-space normal (glTF: +x the vertex tangent, +y the
    # bitangent, +z the vertex normal; the quad's are the capture's base frame).
    blob.extend(b"\0" * (-len(blob) % 4))
    doc["buffers"] = [{"byteLength": len(blob)}]
    if not binary:
        doc["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                    + base64.b64encode(bytes(blob)).decode("ascii"))
    pbr = {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "baseColorTexture": tex["baseColor"],
           "metallicFactor": 1.0, "roughnessFactor": 1.0,
           "metallicRoughnessTexture": tex["metallicRoughness"]}
    material_ = {"name": name, "pbrMetallicRoughness": pbr}
    if "normal" in tex:
        material_["normalTexture"] = dict(tex["normal"], scale=1.0)
    ext = {}
    if "ior" in mat.factors:
        ext["KHR_materials_ior"] = {"ior": mat.factors["ior"]}
    if "specularColor" in tex:
        ext["KHR_materials_specular"] = {"specularFactor": mat.factors["specularFactor"],
                                         "specularColorFactor": [1.0, 1.0, 1.0],
                                         "specularColorTexture": tex["specularColor"]}
    if "anisotropy" in tex:
        ext["KHR_materials_anisotropy"] = {"anisotropyStrength": 1.0, "anisotropyRotation": 0.0,
                                           "anisotropyTexture": tex["anisotropy"]}
    if ext:
        material_["extensions"] = ext
        doc["extensionsUsed"] = sorted(ext)
    if extras:
        material_["extras"] = extras
    doc["materials"] = [material_]
    return (doc, bytes(blob)) if binary else doc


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
