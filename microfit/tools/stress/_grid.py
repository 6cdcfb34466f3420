"""The stress grid: extreme inputs, model configurations, and the failure bookkeeping."""

from __future__ import annotations

import math

import numpy as np

from microfit.frames import spherical_to_vector

__all__ = ["FALSE_SE", "ABS_FLOOR", "BOUND_TOL", "NOISE_SIGMA", "TINY", "SCALED_FLOOR",
           "direction", "direction_grid", "direction_pairs", "roughness_grid", "colour_grid",
           "eval_configs", "sampler_cases", "config_name", "stack_params", "Counter",
           "jnp_dtype", "worst_rel"]

#: Standard errors beyond which a "converged" parameter counts as wrong.
FALSE_SE = 5.0
#: Absolute error below which a parameter is never counted wrong (standard errors ~ 0).
ABS_FLOOR = 1e-6
#: How far a parameter reported on a bound may be from the truth.
BOUND_TOL = 0.02
#: Noise of the synthetic fit tables (log-normal, in log units).
NOISE_SIGMA = 0.02
#: Values below this float64 magnitude are excluded from float32 relative errors.
TINY = 1e-30
#: The "scaled" float32 error ignores values below this fraction of their lobe's peak.
SCALED_FLOOR = 1e-6

ALPHAS = (0.0, 1e-4, 1e-3, 1e-2, 0.1, 0.5, 1.0)
THETAS_DEG = (0.0, 1e-3, 30.0, 60.0, 85.0, 89.0, 89.9, 89.99)
PHIS_DEG = (0.0, 45.0, 90.0, 200.0)
F0S = (0.0, 0.04, 0.5, 1.0)
ROTATIONS = (0.0, 0.3, 0.5 * math.pi, -0.5 * math.pi)


def direction(theta_deg, phi_deg):
    """Unit vector(s) at polar angle ``theta_deg`` and azimuth ``phi_deg`` (degrees)."""
    return spherical_to_vector(np.radians(theta_deg), np.radians(phi_deg), xp=np)


def direction_grid(quick=False):
    """Unit directions: the polar angles x azimuths (the pole once), plus the horizon and below."""
    thetas = THETAS_DEG if not quick else (0.0, 30.0, 85.0, 89.99)
    phis = PHIS_DEG if not quick else (0.0, 90.0, 200.0)
    dirs = [direction(0.0, 0.0)]
    for t in thetas[1:]:
        for p in phis:
            dirs.append(direction(t, p))
    dirs.append(direction(90.0, 30.0))  # at the horizon
    dirs.append(direction(90.01, 120.0))  # below it
    return np.asarray(dirs)


def direction_pairs(quick=False):
    """Every ordered pair of :func:`direction_grid` (mirror and backscatter included)."""
    d = direction_grid(quick)
    i, o = np.meshgrid(np.arange(len(d)), np.arange(len(d)), indexing="ij")
    return d[i.ravel()], d[o.ravel()]


def roughness_grid(anisotropic, quick=False):
    """Roughness parameter sets: alpha from 0 to 1; anisotropic ratios to 100, rotations."""
    alphas = ALPHAS if not quick else (0.0, 1e-4, 1e-2, 1.0)
    if not anisotropic:
        return [{"alpha": a} for a in alphas]
    pairs = [(a, a) for a in alphas]
    for lo in (0.0, 1e-4, 1e-3, 1e-2):
        for ratio in (10.0, 100.0):
            hi = min(max(lo, 1e-4) * ratio, 1.0)
            pairs += [(lo, hi), (hi, lo)]
    pairs += [(1.0, 0.1), (0.01, 1.0)]
    if quick:
        pairs = [(0.0, 0.0), (1e-4, 1e-2), (1e-2, 1e-4), (0.01, 1.0), (1.0, 1.0)]
    rots = ROTATIONS if not quick else (0.0, 0.5 * math.pi)
    return [{"alpha_x": ax, "alpha_y": ay, "rotation": r} for ax, ay in pairs for r in rots]


def colour_grid(model, quick=False):
    f0s = F0S if not quick else (0.0, 1.0)
    out = []
    for f0 in f0s:
        c = {"f0": f0}
        if model.diffuse:
            c["diffuse_albedo"] = 0.5
        out.append(c)
    return out


def eval_configs(quick=False):
    """Model configurations of the eval/gradient grid (a covering set, not all 96)."""
    from microfit.model import Model

    base = [
        dict(ndf="ggx"),
        dict(ndf="ggx", anisotropic=True, diffuse=True),
        dict(ndf="beckmann", anisotropic=True),
        dict(ndf="beckmann", masking="smith-separable", diffuse=True),
        dict(ndf="ggx", anisotropic=True, masking="schlick-direct"),
        dict(ndf="ggx", masking="schlick-ibl", diffuse=True),
    ]
    ms = [dict(ndf="ggx", multiscatter=True), dict(ndf="ggx", anisotropic=True, multiscatter=True,
                                                   diffuse=True),
          dict(ndf="beckmann", anisotropic=True, multiscatter=True)]
    if quick:
        base = [dict(ndf="beckmann", anisotropic=True, diffuse=True)]
        ms = [dict(ndf="ggx", multiscatter=True)]
    return [Model(**c) for c in base + ms]


def sampler_cases(quick=False):
    from microfit.model import Model

    out = []
    for ndf, samplings in (("ggx", ("vndf", "ndf", "vndf-caps")), ("beckmann", ("vndf", "ndf"))):
        for aniso in (False, True):
            for s in samplings:
                out.append((Model(ndf=ndf, anisotropic=aniso), s))
    if quick:
        out = [(Model(ndf="ggx", anisotropic=True), "vndf"), (Model(ndf="beckmann"), "vndf")]
    return out


def config_name(model):
    parts = [model.ndf, "aniso" if model.anisotropic else "iso", model.masking, model.fresnel]
    if model.diffuse:
        parts.append("diffuse")
    if model.multiscatter:
        parts.append("ms")
    return "-".join(parts)


def stack_params(dicts):
    """Stack parameter sets along a leading axis (colours as one channel: shape (P, 1))."""
    from microfit.params import SPECS

    keys = dicts[0].keys()
    out = {k: np.asarray([d[k] for d in dicts], np.float64) for k in keys}
    return {k: (v[:, None] if SPECS[k].colour and v.ndim == 1 else v) for k, v in out.items()}


class Counter:
    """Counts of checked and failed entries per check, one reproduction per failed check."""

    def __init__(self):
        self.checked = {}
        self.failed = {}
        self.examples = {}

    def add(self, key, bad_mask, describe):
        bad_mask = np.asarray(bad_mask)
        self.checked[key] = self.checked.get(key, 0) + int(bad_mask.size)
        n_bad = int(np.count_nonzero(bad_mask))
        self.failed[key] = self.failed.get(key, 0) + n_bad
        if n_bad and key not in self.examples:
            idx = np.unravel_index(int(np.flatnonzero(bad_mask.ravel())[0]), bad_mask.shape)
            self.examples[key] = describe(idx)

    def total_failed(self):
        return sum(self.failed.values())


def jnp_dtype(name):
    import jax.numpy as jnp

    return jnp.float32 if name == "float32" else jnp.float64


def worst_rel(v32, v64, set_axis=0):
    """Worst relative error of ``v32`` against ``v64``: ``(raw, raw_index, scaled, scaled_index,
    n_underflow)``.

    *raw*: over every entry with ``|v64| >= TINY``. *scaled*: over the entries with
    ``|v64| >= SCALED_FLOOR`` times the largest ``|v64|`` of the same parameter set (index
    ``set_axis``), i.e. ignoring values that are negligible next to the lobe's peak (the
    multiple-scattering lobe at alpha = 0, 1e-15 beside a 1e12 peak).
    """
    v32 = np.asarray(v32, np.float64)
    v64 = np.asarray(v64, np.float64)
    fin = np.isfinite(v32) & np.isfinite(v64)
    a64 = np.where(fin, np.abs(v64), 0.0)
    axes = tuple(i for i in range(v64.ndim) if i != set_axis)
    peak = np.max(a64, axis=axes, keepdims=True) if v64.ndim else a64
    rel = np.abs(v32 - v64) / np.maximum(a64, TINY)
    out = []
    for ok in (fin & (a64 >= TINY), fin & (a64 >= SCALED_FLOOR * peak) & (a64 >= TINY)):
        if not np.any(ok):
            out += [0.0, None]
            continue
        r = np.where(ok, rel, 0.0)
        idx = np.unravel_index(int(np.argmax(r)), r.shape)
        out += [float(r[idx]), idx]
    return (*out, int(np.count_nonzero((a64 < TINY) & (v64 != 0))))
