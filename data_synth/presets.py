"""Ground-truth materials: named presets and user parameter sets, resolved to a microfit model.

Every preset is a GGX microfacet BRDF (:class:`microfit.Model`) with height-correlated Smith
masking. Roughness is given as perceptual roughness ``r`` under the ``"squared"`` convention
(``alpha = r^2``, Burley 2012), the project's default at its edges; the resolved truth stores
``alpha``. Metal F0 is not typed in: it is derived from the metal's tabulated spectral complex
IOR (:mod:`data_synth.spectra`: normal-incidence Fresnel per wavelength, D65, CIE 1931
2-degree observer, linear Rec.709), and clipped to [0, 1] for the Schlick model. With
``fresnel="conductor"`` a metal instead carries per-channel ``(eta, k)`` fitted to its
RGB Fresnel curve (:func:`data_synth.spectra.conductor_ior_rgb`). Plastics have a dielectric
specular layer of IOR 1.5 (``F0 = ((1.5 - 1) / (1.5 + 1))^2 = 0.04``) and a Lambertian lobe.

=================  ======================================================================
preset             truth
=================  ======================================================================
gold               Au, r = 0.30 (alpha 0.09)
silver             Ag, r = 0.20 (alpha 0.04)
copper             Cu, r = 0.35 (alpha 0.1225)
aluminium          Al, r = 0.40 (alpha 0.16)
chrome             Cr, r = 0.10 (alpha 0.01), polished
brushed-aluminium  Al, anisotropic, r_x = 0.60, r_y = 0.25 (alpha 0.36, 0.0625), tangent
                   rotated by 30 degrees
smooth-plastic     IOR 1.5, r = 0.15 (alpha 0.0225), diffuse albedo (0.50, 0.05, 0.05)
rough-plastic      IOR 1.5, r = 0.60 (alpha 0.36), diffuse albedo (0.05, 0.20, 0.50)
=================  ======================================================================

References
----------
B. Burley, "Physically-Based Shading at Disney", SIGGRAPH 2012 course notes (``alpha = r^2``).
B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007 (GGX).
E. Heitz, "Understanding the Masking-Shadowing Function", JCGT 3(2), 2014.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import spectra

__all__ = ["PRESETS", "Preset", "Truth", "resolve_truth", "CONFIG_KEYS", "PARAM_KEYS"]

#: Keys of a user parameter set that configure the model (:class:`microfit.Model`).
CONFIG_KEYS = ("ndf", "anisotropic", "masking", "fresnel", "diffuse", "roughness_convention")

#: Keys that give parameter values (``rotation`` in radians; ``rotation_deg`` in degrees).
PARAM_KEYS = (
    "alpha", "alpha_x", "alpha_y", "roughness", "roughness_x", "roughness_y",
    "rotation", "rotation_deg", "f0", "f90", "eta", "k", "diffuse_albedo", "ior",
)

_ROUGHNESS_KEYS = ("alpha", "alpha_x", "alpha_y", "roughness", "roughness_x", "roughness_y")


@dataclass(frozen=True)
class Preset:
    """A named material.

    Attributes
    ----------
    name, description : str
    config : dict
        :class:`microfit.Model` keyword arguments.
    values : dict
        Parameter values (perceptual roughness, ``rotation_deg``, ``ior``, ``diffuse_albedo``).
    metal : str or None
        Chemical symbol of the spectral IOR table that gives F0 (or ``eta``, ``k``).
    """

    name: str
    description: str
    config: dict
    values: dict
    metal: str | None = None


_GGX = dict(ndf="ggx", masking="smith-correlated", fresnel="schlick")

PRESETS = {
    p.name: p
    for p in (
        Preset("gold", "polished-to-satin gold (Au)", dict(_GGX), dict(roughness=0.30), "Au"),
        Preset("silver", "polished silver (Ag)", dict(_GGX), dict(roughness=0.20), "Ag"),
        Preset("copper", "satin copper (Cu)", dict(_GGX), dict(roughness=0.35), "Cu"),
        Preset("aluminium", "satin aluminium (Al)", dict(_GGX), dict(roughness=0.40), "Al"),
        Preset("chrome", "polished chromium plating (Cr)", dict(_GGX), dict(roughness=0.10), "Cr"),
        Preset(
            "brushed-aluminium",
            "brushed aluminium (Al): rough across the brushing, smooth along it; tangent "
            "rotated by 30 degrees",
            dict(_GGX, anisotropic=True),
            dict(roughness_x=0.60, roughness_y=0.25, rotation_deg=30.0),
            "Al",
        ),
        Preset(
            "smooth-plastic",
            "glossy red plastic: dielectric coat IOR 1.5 over a Lambertian base",
            dict(_GGX, diffuse=True),
            dict(roughness=0.15, ior=1.5, diffuse_albedo=[0.50, 0.05, 0.05]),
        ),
        Preset(
            "rough-plastic",
            "matte blue plastic: dielectric coat IOR 1.5 over a Lambertian base",
            dict(_GGX, diffuse=True),
            dict(roughness=0.60, ior=1.5, diffuse_albedo=[0.05, 0.20, 0.50]),
        ),
    )
}


@dataclass(frozen=True, eq=False)
class Truth:
    """A resolved ground truth: model configuration, parameters and derived quantities.

    Attributes
    ----------
    name : str
        Preset name, or ``"custom"``.
    description : str
    model : microfit.Model
    params : dict of ndarray
        The model's parameters (float64 numpy), as :meth:`microfit.Model.params` built them.
    f0 : ndarray, shape (C,)
        Normal-incidence specular reflectance (linear RGB), whatever the Fresnel model.
    metal : str or None
    spectral : dict or None
        For metals: unclipped spectral F0, per-channel (eta, k) fit and integration settings.
    """

    name: str
    description: str
    model: object
    params: dict
    f0: np.ndarray
    metal: str | None = None
    spectral: dict | None = field(default=None)

    @property
    def n_channels(self) -> int:
        sizes = [v.size for v in self.params.values() if v.ndim == 1]
        return int(np.broadcast_shapes(*[(s,) for s in sizes])[0]) if sizes else 1

    def eval(self, wi, wo):
        """True BRDF values (1/sr), float64, shape (N, C); 0 below the horizon."""
        import jax

        with jax.enable_x64(True):
            params = {k: jax.numpy.asarray(v, jax.numpy.float64) for k, v in self.params.items()}
            f = self.model.eval(params, np.asarray(wi, np.float64), np.asarray(wo, np.float64))
            out = np.asarray(f, dtype=np.float64)
        return np.broadcast_to(out, out.shape[:-1] + (self.n_channels,)).copy()

    def to_json(self) -> dict:
        """The truth as recorded in the sidecar (see ``data_synth/data/sidecar.schema.json``)."""
        import jax

        from microfit.roughness import alpha_to_roughness

        conv = self.model.roughness_convention
        p = {k: v.tolist() for k, v in self.params.items()}
        rough = {}
        for key in ("alpha", "alpha_x", "alpha_y"):
            if key in self.params:
                with jax.enable_x64(True):
                    r = alpha_to_roughness(np.float64(self.params[key]), conv)
                rough[key.replace("alpha", "roughness")] = float(np.asarray(r))
        out = {
            "name": self.name,
            "description": self.description,
            "model": {
                "ndf": self.model.ndf,
                "anisotropic": bool(self.model.anisotropic),
                "masking": self.model.masking,
                "fresnel": self.model.fresnel,
                "diffuse": bool(self.model.diffuse),
                "multiscatter": bool(self.model.multiscatter),
            },
            "roughness_convention": conv,
            "roughness_convention_formula": "alpha = r^2" if conv == "squared" else "alpha = r",
            "params": p,
            "perceptual_roughness": rough,
            "rotation_rad": float(self.params["rotation"]) if "rotation" in self.params else None,
            "rotation_deg": (
                round(math.degrees(float(self.params["rotation"])), 9)
                if "rotation" in self.params
                else None
            ),
            "f0": self.f0.tolist(),
            "diffuse_albedo": p.get("diffuse_albedo"),
            "metal": self.metal,
            "spectral": self.spectral,
        }
        return out


def _round_sig(values, digits):
    """Round to ``digits`` significant digits (derived truth values are defined rounded, so the
    sidecar states exactly the truth used, and last-bit differences between numerical
    libraries do not change it)."""
    return [float(f"{float(v):.{digits}g}") for v in np.atleast_1d(values)]


#: Significant digits of derived truth values: F0 from spectra, fitted (eta, k).
F0_DIGITS = 12
IOR_FIT_DIGITS = 9


def _merge(preset, overrides):
    config = dict(preset.config) if preset else {}
    values = dict(preset.values) if preset else {}
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(CONFIG_KEYS) - set(PARAM_KEYS))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {', '.join(unknown)}; valid: "
            + ", ".join(CONFIG_KEYS + PARAM_KEYS)
        )
    if any(k in overrides for k in _ROUGHNESS_KEYS):
        for k in _ROUGHNESS_KEYS:
            values.pop(k, None)
    if "rotation" in overrides or "rotation_deg" in overrides:
        values.pop("rotation", None)
        values.pop("rotation_deg", None)
    if any(k in overrides for k in ("f0", "eta", "k", "ior")):
        values.pop("ior", None)
    for key, value in overrides.items():
        (config if key in CONFIG_KEYS else values)[key] = value
    return config, values


def resolve_truth(material=None, overrides=None) -> Truth:
    """Resolve a preset (optionally with overrides) or a user parameter set to a :class:`Truth`.

    Parameters
    ----------
    material : str, optional
        A key of :data:`PRESETS`; ``None`` for a user parameter set ("custom").
    overrides : dict, optional
        :data:`CONFIG_KEYS` and :data:`PARAM_KEYS` values. Giving any roughness key replaces
        all of the preset's roughness values; ``f0``/``eta``/``k`` replace the derived ones.

    Raises
    ------
    ValueError
        Unknown preset or key, contradictory or out-of-range values (the message names them).
    """
    import jax

    import microfit
    from microfit import fresnel

    if material is not None and material not in PRESETS:
        raise ValueError(f"unknown material {material!r}; presets: {', '.join(PRESETS)}")
    preset = PRESETS.get(material) if material else None
    if preset is None and not overrides:
        raise ValueError("give a material preset or a parameter set")
    config, values = _merge(preset, overrides)
    model = microfit.Model(**config)
    metal = preset.metal if preset else None
    if metal and any(key in (overrides or {}) for key in ("f0", "eta", "k", "ior")):
        metal = None  # the user replaced the spectral values
    metal_source = bool(metal)

    if "rotation_deg" in values:
        if "rotation" in values:
            raise ValueError("give rotation (radians) or rotation_deg, not both")
        values["rotation"] = math.radians(float(values.pop("rotation_deg")))
    if not model.anisotropic:
        if preset is not None and "rotation" in values and "rotation" not in (overrides or {}):
            values.pop("rotation")

    spectral = None
    if metal_source:
        f0_raw = spectra.f0_rgb(metal)
        spectral = {
            "ior_table": f"data_synth/data/{metal}_nk.csv",
            "ior_source": spectra.load_ior(metal).source,
            "f0_unclipped": _round_sig(f0_raw, F0_DIGITS),
            **spectra.spectral_settings(),
        }
        if model.fresnel == "schlick":
            values["f0"] = _round_sig(np.clip(f0_raw, 0.0, 1.0), F0_DIGITS)
        elif model.fresnel == "conductor":
            eta, k, rms = spectra.conductor_ior_rgb(metal)
            eta, k = _round_sig(eta, IOR_FIT_DIGITS), _round_sig(k, IOR_FIT_DIGITS)
            values["eta"], values["k"] = eta, k
            spectral["conductor_fit"] = {
                "eta": eta,
                "k": k,
                "rms": _round_sig(rms, 3)[0],
                "method": "per-channel least squares of conductor(cos, eta, k) against the "
                "RGB-integrated spectral Fresnel, theta = 0..89 deg in 1 deg steps",
            }
        else:
            raise ValueError(f"{preset.name} is a metal: fresnel must be 'schlick' or 'conductor'")
    if "ior" in values:
        ior = float(values.pop("ior"))
        if model.fresnel == "schlick":
            values["f0"] = _round_sig(fresnel.f0_from_ior(ior), F0_DIGITS)[0]
        elif model.fresnel == "dielectric":
            values["eta"] = ior
        else:
            raise ValueError("ior describes a dielectric: use fresnel 'schlick' or 'dielectric'")

    kwargs = {k: v for k, v in values.items() if k in PARAM_KEYS}
    with jax.enable_x64(True):
        params = model.params(**kwargs, dtype=jax.numpy.float64)
        params = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
        if model.fresnel == "schlick":
            f0 = params["f0"]
        elif model.fresnel == "conductor":
            f0 = np.asarray(fresnel.f0_from_conductor(params["eta"], params["k"]), np.float64)
        else:
            f0 = np.asarray(fresnel.f0_from_ior(params["eta"]), np.float64)
        if model.fresnel != "schlick":
            f0 = np.asarray(_round_sig(f0, F0_DIGITS))
    name = preset.name if preset else "custom"
    description = preset.description if preset else "user parameter set"
    if preset and overrides:
        description += " (with user overrides: " + ", ".join(sorted(overrides)) + ")"
    truth = Truth(name, description, model, params, np.atleast_1d(f0), metal, spectral)
    f0 = np.broadcast_to(truth.f0, (truth.n_channels,)).copy()
    return Truth(name, description, model, params, f0, metal, spectral)


def describe_presets():
    """One line per preset, with its resolved parameters (for ``data-synth --list``)."""
    lines = []
    for name in PRESETS:
        t = resolve_truth(name)
        m = t.model
        cfg = f"{m.ndf}{' aniso' if m.anisotropic else ''}, {m.masking}, {m.fresnel}" + (
            ", diffuse" if m.diffuse else ""
        )
        parts = []
        for key in ("alpha", "alpha_x", "alpha_y"):
            if key in t.params:
                parts.append(f"{key}={float(t.params[key]):.4g}")
        if "rotation" in t.params:
            parts.append(f"rotation={math.degrees(float(t.params['rotation'])):.4g}deg")
        parts.append("F0=(" + ", ".join(f"{v:.3f}" for v in t.f0) + ")")
        if "diffuse_albedo" in t.params:
            parts.append(
                "diffuse=(" + ", ".join(f"{v:.3f}" for v in t.params["diffuse_albedo"]) + ")"
            )
        lines.append((name, cfg, " ".join(parts), PRESETS[name].description))
    return lines
