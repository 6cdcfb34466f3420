"""OpenPBR Surface export as a MaterialX document (``.mtlx``, node ``open_pbr_surface``).

Values (Adobe & Autodesk, OpenPBR Surface specification v1.1):

* ``specular_roughness`` ``r`` and ``specular_roughness_anisotropy`` ``a`` with
  ``alpha_t = r^2 sqrt(2 / (1 + (1 - a)^2))``, ``alpha_b = (1 - a) alpha_t``
  (:func:`microfit.roughness.alpha_to_openpbr`; where ``alpha_y > alpha_x`` the axes are
  swapped and ``pi/2`` added to the rotation, as for glTF);
* metals (no diffuse lobe): ``base_metalness = 1``, ``base_color = F0`` and
  ``specular_color`` = the F82 edge tint of the fitted Fresnel curve (1 for Schlick with
  ``F90 = 1``, for which the F82-tint model is Schlick's exactly);
* dielectrics: ``base_metalness = 0``, ``base_color`` = the diffuse albedo, ``specular_ior``
  such that ``((ior - 1)/(ior + 1))^2`` is the largest channel of F0, ``specular_color`` the
  ratio of F0 to it (a grey F0 gives white);
* the tangent rotation: ``geometry_tangent`` is connected to a ``rotate3d`` of the world
  tangent about the world normal by the rotation in degrees (MaterialX's ``amount``), i.e.
  counter-clockwise seen from outside the surface. The radians are also stored in the
  shader's ``microfit_rotation_rad`` attribute.

Written with the ``MaterialX`` Python package; :func:`validate` loads its standard libraries.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel
from .. import roughness as _roughness
from ..io.atomic import atomic_write
from ..model import Model
from .base import (ETA_MAX, F0_ETA_MAX, Plan, Range, UnsupportedExport, axes, channels,
                   edge_tint, f0_f90, rgb, target_dict)
from .fidelity import TargetModel

__all__ = ["NAME", "SUFFIX", "RANGES", "plan", "convert", "target_params", "document", "write",
           "read", "validate"]

NAME = "openpbr"
SUFFIX = ".mtlx"
_SHADER = "SR_microfit"
#: The largest F0 carried by ``specular_ior`` (that of :data:`~microfit.export.base.ETA_MAX`).
_F0_MAX = F0_ETA_MAX
#: The documented range of every value written (OpenPBR Surface v1.1, "Parameter reference":
#: weights, colours and roughness in [0, 1]; ``specular_ior`` >= 1 -- soft range [1, 3] --,
#: capped here at :data:`~microfit.export.base.ETA_MAX`).
RANGES = {
    "specular_roughness": Range(0.0, 1.0, "OpenPBR specular_roughness"),
    "specular_roughness_anisotropy": Range(0.0, 1.0, "OpenPBR specular_roughness_anisotropy"),
    "base_metalness": Range(0.0, 1.0, "OpenPBR base_metalness"),
    "base_color": Range(0.0, 1.0, "OpenPBR base_color"),
    "specular_color": Range(0.0, 1.0, "OpenPBR specular_color"),
    "specular_ior": Range(1.0, ETA_MAX, "OpenPBR specular_ior, capped at 10"),
}


def plan(result, refit=False) -> Plan:
    """OpenPBR's model for ``result``."""
    model = result.model
    if channels(result) not in (1, 3):
        raise UnsupportedExport(f"OpenPBR colours are RGB: a fit of {channels(result)} channels "
                                "cannot be exported")
    if model.ndf != "ggx" and not refit:
        raise UnsupportedExport(f"OpenPBR's specular lobe is GGX: a {model.ndf} fit needs "
                                "--refit DATA.csv")
    metal = not model.diffuse
    caveats = []
    if model.masking != "smith-correlated":
        caveats.append("OpenPBR's masking is height-correlated Smith, the fit used "
                       f"{model.masking}")
    if model.multiscatter:
        caveats.append("OpenPBR asks renderers for energy compensation; how much is the renderer's")
    if metal and model.fresnel != "schlick":
        caveats.append("OpenPBR's metal Fresnel is F82-tint: the fitted curve is matched at 0 and "
                       "82 degrees (the fidelity here evaluates Schlick's F0 curve)")
    if not metal:
        caveats.append("OpenPBR layers the dielectric over the diffuse base (energy-conserving "
                       "albedo scaling); the fit adds the diffuse lobe")
    if model.fresnel == "schlick" and "f90" in result.params:
        caveats.append("OpenPBR has no F90: the fitted F90 is dropped")
    if metal:
        target = Model(anisotropic=model.anisotropic, masking="smith-correlated")
    else:
        target = Model(anisotropic=model.anisotropic, masking="smith-correlated",
                       fresnel="dielectric", diffuse=True)
    return Plan(TargetModel(target, caveats=tuple(caveats)),
                {"metal": metal, "anisotropic": model.anisotropic})


def convert(model, plan_, p) -> dict:
    """OpenPBR's values for the parameters ``p`` of ``model``."""
    ax, ay, rot = axes(model, p)
    swap = ay > ax
    at, ab = jnp.where(swap, ay, ax), jnp.where(swap, ax, ay)
    r, a = _roughness.alpha_to_openpbr(at, ab)
    out = {"specular_roughness": r}
    if plan_.choices["anisotropic"]:
        out["specular_roughness_anisotropy"] = a
        out["rotation"] = rot + jnp.where(swap, 0.5 * math.pi, 0.0)
    f0, _ = f0_f90(model, p)
    f0 = rgb(f0)
    if plan_.choices["metal"]:
        out.update(base_metalness=jnp.asarray(1.0), base_color=f0,
                   specular_color=jnp.clip(rgb(edge_tint(model, p)), 0.0, 1.0))
        return out
    top = jnp.clip(jnp.max(f0), 0.0, _F0_MAX)
    out.update(base_metalness=jnp.asarray(0.0), base_color=rgb(p["diffuse_albedo"]),
               specular_ior=_fresnel.ior_from_f0(top),
               specular_color=jnp.where(top > 0, f0 / jnp.where(top > 0, top, 1.0), 1.0))
    return out


def target_params(plan_, values) -> dict:
    """Parameters of the target model from OpenPBR values."""
    model = plan_.target.model
    r = values["specular_roughness"]
    if model.anisotropic:
        ax, ay = _roughness.openpbr_to_alpha(r, values["specular_roughness_anisotropy"])
        rough = {"alpha_x": ax, "alpha_y": ay, "rotation": values["rotation"]}
    else:
        rough = {"alpha": float(r) ** 2}
    if float(values["base_metalness"]) == 1.0:
        return target_dict(**rough, f0=values["base_color"])
    f0 = float(_fresnel.f0_from_ior(values["specular_ior"])) * np.asarray(values["specular_color"])
    eta = np.asarray(_fresnel.ior_from_f0(jnp.asarray(np.clip(f0, 0.0, _F0_MAX))))
    return target_dict(**rough, eta=eta, diffuse_albedo=values["base_color"])


def document(values, extras=None):
    """The MaterialX document (``MaterialX.Document``, without the standard libraries)."""
    import MaterialX as mx

    doc = mx.createDocument()
    shader = doc.addNode("open_pbr_surface", _SHADER, "surfaceshader")
    for name in ("specular_roughness", "specular_roughness_anisotropy", "base_metalness",
                 "specular_ior"):
        if name in values:
            _set(shader, name, [values[name]], "float")
    for name in ("base_color", "specular_color"):
        _set(shader, name, values[name], "color3")
    if "rotation" in values:
        tangent = doc.addNode("tangent", "microfit_tangent", "vector3")
        tangent.setInputValue("space", "world", "string")
        normal = doc.addNode("normal", "microfit_normal", "vector3")
        normal.setInputValue("space", "world", "string")
        rotate = doc.addNode("rotate3d", "microfit_rotated_tangent", "vector3")
        rotate.setConnectedNode("in", tangent)
        _set(rotate, "amount", [math.degrees(float(values["rotation"]))], "float")
        rotate.setConnectedNode("axis", normal)
        shader.setConnectedNode("geometry_tangent", rotate)
        shader.setAttribute("microfit_rotation_rad", repr(float(values["rotation"])))
    doc.addMaterialNode("M_microfit", shader)
    if extras:
        doc.setDocString("microfit export; fidelity and uncertainty: see the .uncertainty.json "
                         "sidecar")
    return doc


def _set(node, name, numbers, kind):
    """An input with all 17 significant digits (MaterialX's own formatting keeps 6)."""
    inp = node.addInput(name, kind)
    inp.setValueString(", ".join(f"{float(v):.17g}" for v in np.atleast_1d(numbers)))
    return inp


def validate(doc):
    """``(ok, message)`` of ``doc.validate()`` with MaterialX's standard libraries loaded."""
    import MaterialX as mx

    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    checked = mx.createDocument()
    mx.readFromXmlString(checked, mx.writeToXmlString(doc))
    checked.importLibrary(lib)
    return checked.validate()


def write(out, values, stderr, plan_, *, force=False, extras=None):
    """Write the ``.mtlx`` atomically (it is validated first); returns the paths."""
    import MaterialX as mx

    doc = document(values, extras)
    ok, message = validate(doc)
    if not ok:  # a bug of this module, not of the user's input
        raise RuntimeError(f"the MaterialX document does not validate: {message}")
    atomic_write(out, mx.writeToXmlString(doc), force=force)
    return [out]


def read(path) -> dict:
    """The shader's values of an exported ``.mtlx`` file (read with MaterialX; the value
    strings are parsed here, as MaterialX's typed values are 32-bit floats)."""
    import MaterialX as mx

    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    shader = doc.getNode(_SHADER)
    values = {}
    for inp in shader.getInputs():
        text = inp.getValueString()
        if text and not inp.getConnectedNode():
            numbers = [float(v) for v in text.split(",")]
            values[inp.getName()] = numbers if inp.getType() == "color3" else numbers[0]
    if shader.hasAttribute("microfit_rotation_rad"):
        values["rotation"] = float(shader.getAttribute("microfit_rotation_rad"))
    return values
