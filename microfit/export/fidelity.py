"""How close a renderer's BRDF is to the fit: the target's model evaluated by microfit.

A renderer does not always render microfit's model: Mitsuba's Smith masking is separable,
glTF fixes GGX, height-correlated Smith and Schlick's Fresnel and weights its diffuse lobe by
``1 - max(F)``, Blender's Principled BSDF adds multiple scattering. :class:`TargetModel`
names the target's model as a microfit :class:`~microfit.Model` (the matching masking,
Fresnel and multiscatter options) plus the target's rule for the diffuse lobe, and
:func:`fidelity` evaluates it on the fitted table's directions against the fit and the data.

References
----------
Khronos, glTF 2.0 specification, Appendix B (BRDF implementation: ``fresnel_mix``), and
``KHR_materials_specular`` (``(1 - specular max(F)) base + specular F layer``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel

__all__ = ["DIFFUSE_RULES", "TargetModel", "Difference", "Fidelity", "difference", "fidelity",
           "RELATIVE_FLOOR", "hemisphere_grid"]

#: How a target adds its diffuse lobe: ``"additive"`` (``rho / pi``, microfit's own) or
#: ``"gltf"`` (``rho / pi (1 - max_c F_c(wi . h))``, glTF's ``fresnel_mix``).
DIFFUSE_RULES = ("additive", "gltf")

#: Relative differences are taken against ``max(|reference|, RELATIVE_FLOOR * max(reference))``
#: per channel, so that near-zero values far from the lobe do not dominate the statistic.
RELATIVE_FLOOR = 1e-3


@dataclass(frozen=True)
class TargetModel:
    """The BRDF a target renders, as microfit can evaluate it.

    Attributes
    ----------
    model : microfit.Model
        The microfit configuration with the target's NDF, masking, Fresnel and multiscatter.
    diffuse_rule : {"additive", "gltf"}
        How the target adds ``diffuse_albedo`` (only if ``model.diffuse``).
    fixed : dict
        Parameters the target cannot change (e.g. ``{"f90": 1.0}``), for ``--refit``.
    caveats : tuple of str
        What of the target microfit does not model (stated with every export).
    """

    model: object
    diffuse_rule: str = "additive"
    fixed: dict = field(default_factory=dict)
    caveats: tuple = ()

    def eval(self, params, wi, wo):
        """The target's BRDF (1/sr, not times cos) at ``(wi, wo)``, shape ``(N, C)``."""
        if not self.model.diffuse or self.diffuse_rule == "additive":
            return np.asarray(self.model.eval(params, wi, wo))
        lobe = dataclasses.replace(self.model, diffuse=False)
        spec_params = {k: v for k, v in params.items() if k != "diffuse_albedo"}
        spec = np.asarray(lobe.eval(spec_params, wi, wo))
        wi, wo = np.asarray(wi, float), np.asarray(wo, float)
        h = wi + wo
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        cos_d = np.sum(wi * h, axis=-1)
        f0 = np.atleast_1d(np.asarray(params["f0"], float))
        f90 = np.atleast_1d(np.asarray(params.get("f90", 1.0), float))
        fr = np.asarray(_fresnel.schlick(jnp.asarray(cos_d)[:, None], f0, f90))
        weight = 1.0 - np.max(np.broadcast_to(fr, (cos_d.size, max(f0.size, f90.size))), axis=1)
        rho = np.atleast_1d(np.asarray(params["diffuse_albedo"], float))
        valid = (wi[:, 2] > 0) & (wo[:, 2] > 0)
        diffuse = np.where(valid[:, None], rho[None, :] / math.pi * weight[:, None], 0.0)
        return spec + diffuse


class Difference(NamedTuple):
    """Relative difference of one BRDF to a reference over a set of directions."""

    rel_rms: float
    worst: float

    def as_dict(self):
        return {"relative_rms": self.rel_rms, "worst_relative": self.worst}


def difference(values, reference) -> Difference:
    """Relative RMS and worst relative difference of ``values`` to ``reference`` ((N, C))."""
    values = np.asarray(values, float)
    reference = np.asarray(reference, float)
    reference = np.broadcast_to(reference, np.broadcast_shapes(values.shape, reference.shape))
    values = np.broadcast_to(values, reference.shape)
    scale = np.max(np.abs(reference), axis=0, keepdims=True)
    denom = np.maximum(np.abs(reference), RELATIVE_FLOOR * np.where(scale > 0, scale, 1.0))
    rel = np.abs(values - reference) / denom
    if rel.size == 0:
        return Difference(float("nan"), float("nan"))
    return Difference(float(np.sqrt(np.mean(rel * rel))), float(np.max(rel)))


class Fidelity(NamedTuple):
    """The target's BRDF compared with the fit and with the data, on the same directions."""

    directions: str
    n: int
    to_fit: Difference
    to_data: Difference | None
    fit_to_data: Difference | None
    caveats: tuple

    def as_dict(self):
        out = {"directions": self.directions, "n": self.n, "target_vs_fit": self.to_fit.as_dict()}
        if self.to_data is not None:
            out["target_vs_data"] = self.to_data.as_dict()
            out["fit_vs_data"] = self.fit_to_data.as_dict()
        out["caveats"] = list(self.caveats)
        return out

    def line(self):
        """One human-readable line."""
        def pct(x):  # the fractions as percentages (0.209 -> "20.9 %")
            return f"{100 * x:.3g} %"

        text = (f"fidelity on {self.n} {self.directions} directions: target vs fit relative RMS "
                f"{pct(self.to_fit.rel_rms)} (worst {pct(self.to_fit.worst)})")
        if self.to_data is not None:
            text += (f"; vs data {pct(self.to_data.rel_rms)} (worst {pct(self.to_data.worst)}), "
                     f"the fit itself vs data {pct(self.fit_to_data.rel_rms)}")
        return text


def fidelity(target: TargetModel, target_params, fit, wi, wo, data=None,
             directions="table") -> Fidelity:
    """Compare the target's BRDF with the fit (and the data) at directions ``(wi, wo)``.

    Parameters
    ----------
    target : TargetModel
    target_params : dict
        Parameters of ``target.model`` (what the export wrote, read back).
    fit : microfit.FitResult
    wi, wo : ndarray (N, 3)
    data : ndarray (N, C), optional
        Measured values at the same directions.
    directions : str
        Where the directions came from (``"table"``, ``"hemisphere grid"``), for the report.
    """
    values = target.eval(target_params, wi, wo)
    fitted = np.asarray(fit.eval(wi, wo))
    to_data = fit_to_data = None
    if data is not None:
        to_data = difference(values, data)
        fit_to_data = difference(fitted, data)
    return Fidelity(directions, int(np.shape(wi)[0]), difference(values, fitted), to_data,
                    fit_to_data, tuple(target.caveats))


def hemisphere_grid(n_theta=9, n_phi=12):
    """A deterministic grid of direction pairs (when the fitted table is not at hand).

    Light and view each on ``n_theta`` polar angles in (0, 80 deg] times ``n_phi`` azimuths;
    the pairs are all light directions against the view directions of azimuth 0 and 90 deg
    relative to it, so both the specular peak and the anisotropy are sampled.
    """
    theta = np.radians(np.linspace(5.0, 80.0, n_theta))
    phi = np.linspace(0.0, 2 * math.pi, n_phi, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    wi = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    wo_all = []
    wi_all = []
    for dphi in (math.pi, 0.5 * math.pi):
        for tt in theta:
            az = p.ravel() + dphi
            wo = np.stack([np.sin(tt) * np.cos(az), np.sin(tt) * np.sin(az),
                           np.full(p.size, np.cos(tt))], -1)
            wi_all.append(wi)
            wo_all.append(wo)
    return np.concatenate(wi_all), np.concatenate(wo_all)
