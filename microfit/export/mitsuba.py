"""Mitsuba 3 export: a scene fragment (XML) and the equivalent ``mitsuba.load_dict`` dict.

The BSDF is ``roughconductor`` (``distribution`` ggx/beckmann, ``alpha_u`` along the
tangent, ``alpha_v`` along the bitangent):

* conductor fits: the fitted ``eta``, ``k``;
* dielectric fits: ``eta`` and ``k = 0`` -- the conductor Fresnel of a real index is the
  dielectric Fresnel of that index, so this is exact;
* Schlick fits: ``eta = (1 + sqrt F0) / (1 - sqrt F0)``, ``k = 0``, i.e. the exact dielectric
  Fresnel with the fitted F0 (Schlick's curve is an approximation of it; an ``F90`` other than
  1 is not representable). This replaces the issue's ``specular_reflectance = F0`` (a Fresnel
  constant at F0, without the grazing rise), which is further from the fit.

A diffuse lobe is added exactly, as ``blendbsdf`` of weight ``w = (1 - max rho) / 2`` between
``diffuse`` of reflectance ``rho / (1 - w)`` (at most 1, as Mitsuba requires of an RGB
reflectance) and the conductor with the (unbounded, scalar) ``specular_reflectance = 1 / w``:
``(1 - w) rho / (1 - w) / pi + w f_spec / w`` is the sum. Mitsuba has no additive BSDF, and
``roughplastic``'s diffuse term (internal scattering through precomputed
rough-dielectric transmittance tables) is not microfit's model, so its fidelity could not be
stated. (A ``roughplastic`` / ``principled`` variant is not offered.)

Mitsuba's masking is the separable Smith ``G1(wi) G1(wo)``; it has no multiple scattering.

Tangent rotation through the shape's UV frame: Mitsuba takes the shading tangent from
``dp/du`` of the mesh's texture coordinates and has no rotation parameter, so an anisotropic
export ships the sphere as an OBJ whose UVs are conformal (Mercator) coordinates rotated by
the fitted rotation (:func:`microfit.export.mesh.mercator_uv`): ``dp/du`` then lies along
``cos(r) t + sin(r) b``. Put the BSDF on your own mesh by rotating its UVs the same way (or,
for a rotation of 0, any mesh whose ``u`` runs along the fitted tangent).
"""

from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import quoteattr

import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel
from ..io.atomic import atomic_write, check_target
from ..model import Model
from .base import Plan, UnsupportedExport, axes, channels, rgb, target_dict
from .fidelity import TargetModel
from .mesh import mercator_uv, uv_sphere

__all__ = ["NAME", "SUFFIX", "plan", "convert", "target_params", "bsdf_dict", "scene_dict",
           "write", "read", "VARIANT"]

NAME = "mitsuba"
SUFFIX = ".xml"
#: The Mitsuba variant the tests and :func:`read` use.
VARIANT = "scalar_rgb"
#: F0 is kept below 1 so that the equivalent index stays finite.
_F0_MAX = 1.0 - 1e-9
#: The smallest blend weight (a diffuse albedo of 1 would need 0).
_MIN_WEIGHT = 1e-3


def plan(result, refit=False) -> Plan:
    """Mitsuba's model for ``result``."""
    model = result.model
    if channels(result) not in (1, 3):
        raise UnsupportedExport(f"this export writes RGB: a fit of {channels(result)} channels "
                                "cannot be exported to Mitsuba")
    caveats = []
    if model.masking != "smith-separable":
        caveats.append(f"Mitsuba's masking is separable Smith, the fit used {model.masking}")
    if model.multiscatter:
        caveats.append("Mitsuba's roughconductor has no multiple scattering: the fit's is dropped")
    if model.fresnel == "schlick":
        caveats.append("Schlick's Fresnel becomes the exact dielectric Fresnel of the same F0 "
                       "(eta = (1 + sqrt F0)/(1 - sqrt F0), k = 0); F90 is not representable")
    if model.ndf == "beckmann":
        caveats.append("Mitsuba's Beckmann G1 is Walter et al.'s (2007) rational approximation of "
                       "the exact Smith term microfit evaluates (they differ by up to ~0.5 %)")
    target = TargetModel(
        Model(ndf=model.ndf, anisotropic=model.anisotropic, masking="smith-separable",
              fresnel="conductor", diffuse=model.diffuse, multiscatter=False),
        caveats=tuple(caveats))
    return Plan(target, {"anisotropic": model.anisotropic, "diffuse": model.diffuse,
                         "distribution": model.ndf})


def convert(model, plan_, p) -> dict:
    """Mitsuba's values for the parameters ``p`` of ``model``."""
    ax, ay, rot = axes(model, p)
    out = {}
    if plan_.choices["anisotropic"]:
        out.update(alpha_u=ax, alpha_v=ay, rotation=rot)
    else:
        out["alpha"] = ax
    if model.fresnel == "conductor":
        eta, k = rgb(p["eta"]), rgb(p["k"])
    elif model.fresnel == "dielectric":
        eta = rgb(p["eta"])
        k = jnp.zeros(3)
    else:
        eta = _fresnel.ior_from_f0(jnp.clip(rgb(p["f0"]), 0.0, _F0_MAX))
        k = jnp.zeros(3)
    out.update(eta=eta, k=k)
    if plan_.choices["diffuse"]:
        out["diffuse_reflectance"] = rgb(p["diffuse_albedo"])
    return out


def target_params(plan_, values) -> dict:
    """Parameters of the target model from Mitsuba values."""
    model = plan_.target.model
    if model.anisotropic:
        rough = {"alpha_x": values["alpha_u"], "alpha_y": values["alpha_v"],
                 "rotation": values["rotation"]}
    else:
        rough = {"alpha": values["alpha"]}
    extra = {"diffuse_albedo": values["diffuse_reflectance"]} if model.diffuse else {}
    return target_dict(**rough, eta=values["eta"], k=values["k"], **extra)


def _rgb(value):
    return {"type": "rgb", "value": [float(v) for v in np.broadcast_to(value, (3,))]}


def bsdf_dict(values, distribution) -> dict:
    """The ``load_dict`` dict of the BSDF."""
    conductor = {"type": "roughconductor", "distribution": distribution,
                 "eta": _rgb(values["eta"]), "k": _rgb(values["k"])}
    if "alpha_u" in values:
        conductor.update(alpha_u=float(values["alpha_u"]), alpha_v=float(values["alpha_v"]))
    else:
        conductor["alpha"] = float(values["alpha"])
    if "diffuse_reflectance" not in values:
        return conductor
    rho = np.asarray(values["diffuse_reflectance"], dtype=float)
    weight = float(np.clip(0.5 * (1.0 - np.max(rho)), _MIN_WEIGHT, 0.5))
    conductor["specular_reflectance"] = 1.0 / weight
    return {"type": "blendbsdf", "weight": weight,
            "diffuse": {"type": "diffuse",
                        "reflectance": _rgb(np.clip(rho / (1.0 - weight), 0.0, 1.0))},
            "specular": conductor}


def scene_dict(values, distribution, mesh=None) -> dict:
    """A shape dict carrying the BSDF: the exported OBJ ``mesh``, or a built-in sphere."""
    bsdf = bsdf_dict(values, distribution)
    if mesh is None:
        return {"type": "sphere", "bsdf": bsdf}
    return {"type": "obj", "filename": str(mesh), "face_normals": False, "bsdf": bsdf}


def _xml(node, name=None, indent=1):
    pad = "    " * indent
    attrs = f' type={quoteattr(node["type"])}' + (f" name={quoteattr(name)}" if name else "")
    tag = {"rgb": None}.get(node["type"], "bsdf")
    if node["type"] == "rgb":
        value = ", ".join(f"{v:.17g}" for v in node["value"])
        return [f'{pad}<rgb name={quoteattr(name)} value="{value}"/>']
    if node["type"] in ("obj", "sphere"):
        tag = "shape"
    lines = [f"{pad}<{tag}{attrs}>"]
    for key, value in node.items():
        if key == "type":
            continue
        if isinstance(value, dict):
            lines += _xml(value, None if value["type"] not in ("rgb",) else key, indent + 1)
        elif isinstance(value, bool):
            lines.append(f'{pad}    <boolean name="{key}" value="{str(value).lower()}"/>')
        elif isinstance(value, float):
            lines.append(f'{pad}    <float name="{key}" value="{value:.17g}"/>')
        else:
            lines.append(f'{pad}    <string name="{key}" value={quoteattr(str(value))}/>')
    lines.append(f"{pad}</{tag}>")
    return lines


def write(out, values, stderr, plan_, *, force=False, extras=None):
    """Write ``OUT.xml`` (scene fragment), ``OUT.dict.json`` (the dict; not ``OUT.json``,
    the name of the fit it is exported from beside it) and, if anisotropic, the sphere
    ``OUT.obj`` with rotated UVs. Returns the paths."""
    out = Path(out)
    paths = [out, out.with_suffix(".dict.json")]
    mesh = None
    if plan_.choices["anisotropic"]:
        mesh = out.with_suffix(".obj")
        paths.append(mesh)
    for path in paths:
        check_target(path, force=force)
    distribution = plan_.choices["distribution"]
    shape = scene_dict(values, distribution, mesh.name if mesh is not None else None)
    note = ("<!-- microfit export: alpha_u along dp/du of the shape's UVs"
            + (f", rotated by {float(values['rotation']):.17g} rad through the OBJ's UVs"
               if mesh is not None else "") + " -->")
    xml = ['<?xml version="1.0" encoding="utf-8"?>', note, '<scene version="3.0.0">']
    xml += _xml(shape)
    xml.append("</scene>")
    if mesh is not None:
        atomic_write(mesh, _obj(float(values["rotation"])), force=force)
    atomic_write(paths[1], json.dumps({"shape": shape, "microfit": extras or {}}, indent=2)
                 + "\n", force=force)
    atomic_write(out, "\n".join(xml) + "\n", force=force)
    return paths


def _obj(rotation) -> str:
    """The exported sphere as Wavefront OBJ with rotated conformal UVs (see the module notes)."""
    sphere = uv_sphere()
    uv = mercator_uv(sphere, rotation)
    lines = ["# microfit export: unit sphere, y up; UVs rotated by the fitted tangent rotation"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in sphere.positions]
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in uv]
    lines += [f"vn {x:.9g} {y:.9g} {z:.9g}" for x, y, z in sphere.normals]
    tri = sphere.indices.reshape(-1, 3) + 1
    lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in tri]
    return "\n".join(lines) + "\n"


def read(path):
    """Load the exported XML with Mitsuba (variant :data:`VARIANT`); returns the shape's BSDF."""
    import mitsuba as mi

    mi.set_variant(VARIANT)
    scene = mi.load_file(str(path))
    return scene.shapes()[0].bsdf()
