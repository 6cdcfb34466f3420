"""The glTF material of parameter maps: metals per texel, 8-bit textures, their accuracy.

:func:`material` converts every texel with :func:`microfit.export.gltf.convert` (a glTF metal
where the fit has no diffuse lobe or its F0 needs an ``ior`` above 10, else a dielectric with
the material-wide ``ior``), quantises the values to the 8-bit textures of
:mod:`microfit.export.textures` (the anisotropy directions in a half turn, in the quad's
tangent plane where the capture has frames) and measures what the bytes change (the round
trip a viewer makes). The texture layout and the accuracy figures: the notes of
:mod:`microfit.export.gltf_maps`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..model import Model
from . import gltf
from .base import UnsupportedExport, check_values
from .gltf_maps_frames import frame_angle
from .textures import dequantise, quantise, srgb_decode, srgb_encode

__all__ = ["MapsMaterial", "material"]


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


def material(maps) -> MapsMaterial:
    """Convert every texel of ``maps`` (a :class:`~microfit.export.gltf_maps.ParameterMaps`)
    with :func:`microfit.export.gltf.convert`, quantise to 8-bit textures, and measure what the
    quantisation changes (the round trip through the bytes).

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
            seen_rot = frame_angle(seen_rot, frames)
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
