"""Blender export: a Python script that builds a Principled BSDF material (and a UV sphere).

Blender's conventions (Principled BSDF of Blender 4.x/5.x, Cycles), as this module writes them:

* ``Roughness`` is perceptual (``alpha = Roughness^2``); ``Anisotropic`` ``a`` in [0, 1]
  stretches it as Burley 2012 does: ``aspect = sqrt(1 - 0.9 a)``, ``alpha_x = r^2 / aspect``
  along the tangent, ``alpha_y = r^2 aspect`` (:func:`microfit.roughness.disney_to_alpha`);
  so ``alpha_x / alpha_y <= 10``: a stronger anisotropy is clamped, and the fidelity says so.
* ``Anisotropic Rotation`` is a fraction of a full turn (1 = 360 degrees) about the normal,
  counter-clockwise seen from outside (Cycles' ``kernel/svm/closure.h`` of the Principled BSDF
  v2: ``aspect = sqrtf(1 - anisotropic * 0.9f)``, ``alpha_x = r^2 / aspect``, and
  ``T = rotate_around_axis(T, N, anisotropic_rotation * 2 pi)``, read there): ``rotation / (2 pi)`` modulo 1 (the axes are swapped
  and a quarter turn added where ``alpha_y > alpha_x``). The tangent is the UV map's
  (a ``Tangent`` node in UV-map mode is connected).
* metals: ``Metallic = 1``, ``Base Color = F0``, ``Specular Tint`` = the F82 edge tint of the
  fitted curve (white for Schlick with ``F90 = 1``);
  dielectrics: ``Metallic = 0``, ``Base Color`` = the diffuse albedo, ``IOR`` such that
  ``((IOR - 1)/(IOR + 1))^2`` is the largest channel of F0, ``Specular Tint`` the ratio of F0
  to it, ``Specular IOR Level = 0.5`` (neutral).
* ``distribution``: ``MULTI_GGX`` (Blender's multiple scattering) for a fit with
  ``multiscatter``, else ``GGX``. Colours are linear (scene-linear Rec.709).
"""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel
from .. import roughness as _roughness
from ..io.atomic import atomic_write
from ..model import Model
from .base import (ETA_MAX, F0_ETA_MAX, Plan, Range, UnsupportedExport, axes, channels,
                   disney_axes, edge_tint, f0_f90, rgb, target_dict)
from .fidelity import TargetModel

__all__ = ["NAME", "SUFFIX", "RANGES", "plan", "convert", "target_params", "script", "write",
           "INPUTS"]

NAME = "blender"
SUFFIX = ".py"
#: The Principled BSDF inputs the script sets (value names of :func:`convert`).
INPUTS = {"Base Color": "base_color", "Metallic": "metallic", "Roughness": "roughness",
          "IOR": "ior", "Anisotropic": "anisotropic",
          "Anisotropic Rotation": "anisotropic_rotation", "Specular Tint": "specular_tint",
          "Specular IOR Level": "specular_ior_level"}
#: The largest F0 carried by ``IOR`` (that of :data:`~microfit.export.base.ETA_MAX`).
_F0_MAX = F0_ETA_MAX
#: The documented range of every value written (Blender manual, "Principled BSDF": factors,
#: colours and roughness in [0, 1], Anisotropic Rotation a fraction of a turn in [0, 1];
#: ``IOR`` >= 1, capped here at :data:`~microfit.export.base.ETA_MAX`).
RANGES = {
    "base_color": Range(0.0, 1.0, "Principled Base Color"),
    "metallic": Range(0.0, 1.0, "Principled Metallic"),
    "roughness": Range(0.0, 1.0, "Principled Roughness"),
    "ior": Range(1.0, ETA_MAX, "Principled IOR, capped at 10"),
    "anisotropic": Range(0.0, 1.0, "Principled Anisotropic"),
    "anisotropic_rotation": Range(0.0, 1.0, "Principled Anisotropic Rotation"),
    "specular_tint": Range(0.0, 1.0, "Principled Specular Tint"),
    "specular_ior_level": Range(0.0, 1.0, "Principled Specular IOR Level"),
}


def plan(result, refit=False) -> Plan:
    """Blender's model for ``result``."""
    model = result.model
    if channels(result) not in (1, 3):
        raise UnsupportedExport(f"Blender colours are RGB: a fit of {channels(result)} "
                                "channels cannot be exported")
    if model.ndf != "ggx" and not refit:
        raise UnsupportedExport(f"Blender's Principled BSDF is GGX only: a {model.ndf} fit "
                                "needs --refit DATA.csv")
    metal = not model.diffuse
    caveats = []
    if model.masking != "smith-correlated":
        caveats.append(f"Cycles' masking is height-correlated Smith, the fit used {model.masking}")
    if model.multiscatter:
        caveats.append("Blender's MULTI_GGX is a random-walk multiple scattering (Heitz 2016); "
                       "the fidelity evaluates Kulla-Conty's compensation")
    if model.anisotropic:
        ax, ay = result.params["alpha_x"], result.params["alpha_y"]
        if max(ax, ay) / min(ax, ay) > 10.0:
            caveats.append("Blender's Anisotropic reaches alpha_x/alpha_y = 10 only: clamped")
    if metal and model.fresnel != "schlick":
        caveats.append("Blender's metal Fresnel is F82-tint (matched at 0 and 82 degrees; the "
                       "fidelity evaluates Schlick's F0 curve)")
    if not metal:
        caveats.append("Blender layers the dielectric over the diffuse base (albedo scaling); "
                       "the fit adds the diffuse lobe")
    options = dict(anisotropic=model.anisotropic, multiscatter=model.multiscatter)
    target = Model(**options) if metal else Model(**options, fresnel="dielectric", diffuse=True)
    return Plan(TargetModel(target, caveats=tuple(caveats)),
                {"metal": metal, "anisotropic": model.anisotropic,
                 "distribution": "MULTI_GGX" if model.multiscatter else "GGX"})


def convert(model, plan_, p) -> dict:
    """The Principled BSDF's values for the parameters ``p`` of ``model``."""
    r, a, rot = disney_axes(*axes(model, p))
    out = {"roughness": r}
    if plan_.choices["anisotropic"]:
        out["anisotropic"] = a
        out["anisotropic_rotation"] = jnp.mod(rot / (2.0 * math.pi), 1.0)
    f0, _ = f0_f90(model, p)
    f0 = rgb(f0)
    if plan_.choices["metal"]:
        out.update(metallic=jnp.asarray(1.0), base_color=f0,
                   specular_tint=jnp.clip(rgb(edge_tint(model, p)), 0.0, 1.0))
        return out
    top = jnp.clip(jnp.max(f0), 0.0, _F0_MAX)
    out.update(metallic=jnp.asarray(0.0), base_color=rgb(p["diffuse_albedo"]),
               ior=_fresnel.ior_from_f0(top),
               specular_tint=jnp.where(top > 0, f0 / jnp.where(top > 0, top, 1.0), 1.0),
               specular_ior_level=jnp.asarray(0.5))
    return out


def target_params(plan_, values) -> dict:
    """Parameters of the target model from the Principled BSDF's values."""
    model = plan_.target.model
    r = float(values["roughness"])
    if model.anisotropic:
        ax, ay = _roughness.disney_to_alpha(r, values["anisotropic"])
        rough = {"alpha_x": ax, "alpha_y": ay,
                 "rotation": 2.0 * math.pi * float(values["anisotropic_rotation"])}
    else:
        rough = {"alpha": r * r}
    if float(values["metallic"]) == 1.0:
        return target_dict(**rough, f0=values["base_color"])
    f0 = float(_fresnel.f0_from_ior(values["ior"])) * np.asarray(values["specular_tint"])
    eta = np.asarray(_fresnel.ior_from_f0(jnp.asarray(np.clip(f0, 0.0, _F0_MAX))))
    return target_dict(**rough, eta=eta, diffuse_albedo=values["base_color"])


_TEMPLATE = '''"""Blender material from a microfit fit (blender --python THIS, or Python with bpy).

Written by `microfit export --to blender`. Principled BSDF conventions: see the module notes of
microfit.export.blender; standard errors and the fidelity statement are in the
.uncertainty.json beside this file.
"""

import bpy

VALUES = {values}
DISTRIBUTION = {distribution!r}
ANISOTROPIC = {anisotropic!r}


def build(name="microfit"):
    """The material (node tree) with the fitted values, and a UV sphere carrying it."""
    material = bpy.data.materials.new(name)
    material.use_nodes = True
    nodes = material.node_tree.nodes
    links = material.node_tree.links
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.distribution = DISTRIBUTION
    for socket, value in VALUES.items():
        if isinstance(value, list):
            bsdf.inputs[socket].default_value = value + [1.0]
        else:
            bsdf.inputs[socket].default_value = value
    if ANISOTROPIC:
        # alpha_x lies along the UV map's tangent (direction of increasing u), turned by
        # "Anisotropic Rotation".
        tangent = nodes.new("ShaderNodeTangent")
        tangent.direction_type = "UV_MAP"
        links.new(tangent.outputs["Tangent"], bsdf.inputs["Tangent"])
    bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48, radius=1.0)
    sphere = bpy.context.active_object
    bpy.ops.object.shade_smooth()  # the primitive is flat-shaded: facets, not a sphere
    sphere.data.materials.append(material)
    return material


if __name__ == "__main__":
    build()
'''


def _values_for_script(values):
    out = {}
    for socket, key in INPUTS.items():
        if key in values:
            value = values[key]
            out[socket] = ([float(v) for v in value] if np.ndim(value) else float(value))
    return out


def script(values, plan_) -> str:
    """The Blender script's text."""
    body = json.dumps(_values_for_script(values), indent=4)
    return _TEMPLATE.format(values=body, distribution=plan_.choices["distribution"],
                            anisotropic=plan_.choices["anisotropic"])


def write(out, values, stderr, plan_, *, force=False, extras=None):
    """Write the script atomically; returns the paths."""
    atomic_write(out, script(values, plan_), force=force)
    return [out]
