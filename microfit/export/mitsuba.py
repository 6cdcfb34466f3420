"""Mitsuba 3 export: a scene fragment (XML) and the equivalent ``mitsuba.load_dict`` dict.

The BSDF:

* GGX metals with Schlick's Fresnel (no diffuse lobe, ``F90 = 1``; gold, brushed aluminium):
  ``principled`` with ``metallic = 1``, ``base_color = F0``, ``roughness`` and ``anisotropic``
  in Burley's parametrisation (:func:`microfit.export.base.disney_axes`, ``alpha_x / alpha_y``
  up to 10). With ``metallic = 1`` Mitsuba's principled BSDF is exactly GGX x separable Smith x
  Schlick(``base_color``, 1) (its dielectric, sheen, clearcoat and transmission lobes all carry
  a weight ``1 - metallic``); checked against ``roughconductor`` x Schlick to 6.6e-7 (float32).
* otherwise ``roughconductor`` (``distribution`` ggx/beckmann, ``alpha_u`` along the tangent,
  ``alpha_v`` along the bitangent) with

  - conductor fits: the fitted ``eta``, ``k``;
  - dielectric fits: ``eta`` and ``k = 0`` -- the conductor Fresnel of a real index is the
    dielectric Fresnel of that index, so this is exact;
  - Schlick fits: ``(eta, k)`` from F0 and an edge tint ``g`` (Gulbrandsen 2014,
    :func:`microfit.export.base.conductor_from_f0_tint`), ``g`` per channel the one whose
    conductor curve is closest to the fitted Schlick curve with ``eta <= 10``
    (:data:`microfit.export.base.ETA_MAX`). ``g = 0`` is the dielectric of the same F0. The
    index of a dielectric with F0 near 1 diverges (3994.5 for gold's F0 of 0.999 with
    ``k = 0``); a conductor reaches it with a small ``eta`` and a large ``k``.

Every value written is inside :data:`RANGES` (checked by
:func:`microfit.export.base.check_values`).

A diffuse lobe (``roughconductor`` only) is added exactly, as ``blendbsdf`` of weight
``w = (1 - max rho) / 2`` between
``diffuse`` of reflectance ``rho / (1 - w)`` (at most 1, as Mitsuba requires of an RGB
reflectance) and the conductor with the (unbounded, scalar) ``specular_reflectance = 1 / w``:
``(1 - w) rho / (1 - w) / pi + w f_spec / w`` is the sum. Mitsuba has no additive BSDF, and
``roughplastic``'s diffuse term (internal scattering through precomputed
rough-dielectric transmittance tables) is not microfit's model, so its fidelity could not be
stated (``principled`` with ``metallic < 1`` has its own diffuse model, too).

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
from .. import roughness as _roughness
from ..io.atomic import atomic_write, check_target
from ..model import Model
from .base import (ETA_MAX, Plan, Range, UnsupportedExport, axes, channels,
                   conductor_from_f0_tint, disney_axes, f0_f90, rgb, target_dict)
from .fidelity import TargetModel
from .mesh import mercator_uv, uv_sphere

__all__ = ["NAME", "SUFFIX", "RANGES", "edge_tints", "plan", "convert", "target_params",
           "bsdf_dict", "scene_dict", "write", "read", "VARIANT"]

NAME = "mitsuba"
SUFFIX = ".xml"
#: The Mitsuba variant the tests and :func:`read` use.
VARIANT = "scalar_rgb"
#: F0 is kept inside (0, 1) so that the conductor's index stays finite (and differentiable).
_F0_MIN, _F0_MAX = 1e-12, 1.0 - 1e-6
#: The documented range of every value written (Mitsuba 3 plugin reference: ``principled`` --
#: ``base_color``, ``metallic``, ``roughness``, ``anisotropic`` in [0, 1] --, ``roughconductor``
#: -- ``alpha`` > 0, ``eta`` > 0 (capped here at :data:`~microfit.export.base.ETA_MAX`),
#: ``k`` >= 0 --, ``diffuse`` -- an RGB ``reflectance`` in [0, 1]).
RANGES = {
    "base_color": Range(0.0, 1.0, "principled base_color"),
    "metallic": Range(0.0, 1.0, "principled metallic"),
    "roughness": Range(0.0, 1.0, "principled roughness"),
    "anisotropic": Range(0.0, 1.0, "principled anisotropic"),
    "alpha": Range(0.0, float("inf"), "roughconductor alpha"),
    "alpha_u": Range(0.0, float("inf"), "roughconductor alpha_u"),
    "alpha_v": Range(0.0, float("inf"), "roughconductor alpha_v"),
    "eta": Range(0.0, ETA_MAX, "roughconductor eta, capped at 10"),
    "k": Range(0.0, float("inf"), "roughconductor k"),
    "diffuse_reflectance": Range(0.0, 1.0, "diffuse reflectance"),
}
#: The smallest blend weight (a diffuse albedo of 1 would need 0).
_MIN_WEIGHT = 1e-3


def _f90_is_one(result):
    model = result.model
    return model.fresnel != "schlick" or bool(np.all(np.asarray(result.params.get("f90", 1.0))
                                                     == 1.0))


def plan(result, refit=False) -> Plan:
    """Mitsuba's model for ``result`` (``refit``: the model a ``--refit`` fits -- the
    ``roughconductor``, whose conductor Fresnel is more general than principled's Schlick)."""
    model = result.model
    if channels(result) not in (1, 3):
        raise UnsupportedExport(f"this export writes RGB: a fit of {channels(result)} channels "
                                "cannot be exported to Mitsuba")
    principled = (model.ndf == "ggx" and model.fresnel == "schlick" and not model.diffuse
                  and _f90_is_one(result) and not refit)
    caveats = []
    if model.masking != "smith-separable":
        caveats.append(f"Mitsuba's masking is separable Smith, the fit used {model.masking}")
    if model.multiscatter:
        caveats.append("Mitsuba's BSDFs here have no multiple scattering: the fit's is dropped")
    tints = None
    if principled:
        if model.anisotropic:
            ax, ay = (float(result.params[k]) for k in ("alpha_x", "alpha_y"))
            if max(ax, ay) / min(ax, ay) > 10.0:
                caveats.append("principled's anisotropic reaches alpha_x/alpha_y = 10: clamped")
    elif model.fresnel == "schlick":
        f0 = np.atleast_1d(np.asarray(result.params["f0"], float))
        f90 = np.atleast_1d(np.asarray(result.params.get("f90", 1.0), float))
        tints = edge_tints(f0, f90)
        caveats.append("Schlick's Fresnel becomes a conductor's (eta, k) from F0 and the edge tint "
                       f"g = {', '.join(f'{g:.3g}' for g in tints)} (Gulbrandsen 2014) closest to "
                       "the fitted curve with eta <= 10")
    if model.ndf == "beckmann":
        caveats.append("Mitsuba's Beckmann G1 is Walter et al.'s (2007) rational approximation of "
                       "the exact Smith term microfit evaluates (they differ by up to ~0.5 %)")
    if principled:
        target_model = Model(anisotropic=model.anisotropic, masking="smith-separable")
    else:
        target_model = Model(ndf=model.ndf, anisotropic=model.anisotropic,
                             masking="smith-separable", fresnel="conductor",
                             diffuse=model.diffuse, multiscatter=False)
    return Plan(TargetModel(target_model, caveats=tuple(caveats)),
                {"bsdf": "principled" if principled else "roughconductor",
                 "anisotropic": model.anisotropic, "diffuse": model.diffuse,
                 "distribution": model.ndf, "edge_tint": tints})


def edge_tints(f0, f90, n_grid=201):
    """Per channel, the edge tint ``g`` in [0, 1] whose conductor (Gulbrandsen 2014, with the
    channel's F0) is closest in RMS over ``cos theta`` in [0, 1] to Schlick's curve
    ``F0 + (F90 - F0)(1 - cos)^5``, among those with ``eta <= ETA_MAX``. Host-side, once per
    export (a static choice of the plan); a list of floats."""
    f0 = np.clip(np.atleast_1d(np.asarray(f0, float)), _F0_MIN, _F0_MAX)
    f90 = np.broadcast_to(np.atleast_1d(np.asarray(f90, float)), f0.shape)
    g = np.linspace(0.0, 1.0, n_grid)
    cos = np.linspace(0.0, 1.0, 65)
    out = []
    for r, r90 in zip(f0, f90):
        eta, k = (np.asarray(v) for v in conductor_from_f0_tint(jnp.asarray(r), jnp.asarray(g)))
        curve = np.asarray(_fresnel.conductor(jnp.asarray(cos)[:, None], eta[None], k[None]))
        want = np.asarray(_fresnel.schlick(jnp.asarray(cos), r, r90))[:, None]
        err = np.sqrt(np.mean((curve - want) ** 2, axis=0))
        err = np.where(eta <= ETA_MAX, err, np.inf)
        out.append(float(g[int(np.argmin(err))]))
    return out


def convert(model, plan_, p) -> dict:
    """Mitsuba's values for the parameters ``p`` of ``model``."""
    ax, ay, rot = axes(model, p)
    out = {}
    if plan_.choices["bsdf"] == "principled":
        r, a, rot = disney_axes(ax, ay, rot)
        out.update(roughness=r, metallic=jnp.asarray(1.0), base_color=rgb(f0_f90(model, p)[0]))
        if plan_.choices["anisotropic"]:
            out.update(anisotropic=a, rotation=rot)
        return out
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
        g = jnp.asarray(plan_.choices["edge_tint"])
        eta, k = conductor_from_f0_tint(jnp.clip(p["f0"], _F0_MIN, _F0_MAX), g)
        eta, k = rgb(eta), rgb(k)
    out.update(eta=eta, k=k)
    if plan_.choices["diffuse"]:
        out["diffuse_reflectance"] = rgb(p["diffuse_albedo"])
    return out


def target_params(plan_, values) -> dict:
    """Parameters of the target model from Mitsuba values."""
    model = plan_.target.model
    if plan_.choices["bsdf"] == "principled":
        if model.anisotropic:
            ax, ay = _roughness.disney_to_alpha(values["roughness"], values["anisotropic"])
            rough = {"alpha_x": ax, "alpha_y": ay, "rotation": values["rotation"]}
        else:
            rough = {"alpha": values["roughness"] ** 2}
        return target_dict(**rough, f0=values["base_color"])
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
    if "metallic" in values:
        out = {"type": "principled", "base_color": _rgb(values["base_color"]),
               "metallic": float(values["metallic"]), "roughness": float(values["roughness"])}
        if "anisotropic" in values:
            out["anisotropic"] = float(values["anisotropic"])
        return out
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


def outputs(out, plan_):
    """The files :func:`write` writes: ``OUT.xml`` (scene fragment), ``OUT.mitsuba.json``
    (the scene dict; not ``OUT.json``, the usual name of the fit it came from) and, if
    anisotropic, the sphere ``OUT.obj``."""
    out = Path(out)
    if "$" in out.name:  # the OBJ's name goes into the XML, where "$x" is substituted
        raise UnsupportedExport(f"mitsuba: -o {out.name}: a '$' in the name is Mitsuba's "
                                "parameter substitution in the scene file; choose a name "
                                "without it")
    paths = [out, out.with_name(out.stem + ".mitsuba.json")]
    if plan_.choices["anisotropic"]:
        paths.append(out.with_suffix(".obj"))
    return paths


def write(out, values, stderr, plan_, *, force=False, extras=None):
    """Write the files of :func:`outputs`: the scene fragment, the dict and, if anisotropic,
    the sphere with rotated UVs. Returns the paths."""
    out = Path(out)
    paths = outputs(out, plan_)
    mesh = paths[2] if len(paths) > 2 else None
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
