"""Numerical stress test of the models, samplers, albedo table and fits: ``microfit stress``.

Every check runs over a grid of extreme inputs and *counts*: non-finite values (NaN/Inf) in
BRDF values, in forward (``jax.jacfwd``) and reverse (``jax.grad``) derivatives with respect
to every parameter and both directions, in sampled directions and pdfs, in the interpolated
directional albedo and its gradients; and fits that claim convergence but are wrong. The bar
is zero in every count. Each failure keeps one reproduction (configuration, dtype, inputs).

The grid
--------
- roughness ``alpha`` = 0 (exactly), 1e-4, 1e-3, 1e-2, 0.1, 0.5, 1; anisotropic pairs with
  ratios 1, 10 and 100 along either axis, rotations 0, 0.3, pi/2 and -pi/2;
- polar angles 0 ... 89.99 degrees (and 90, 90.01: at and below the horizon, where the
  BRDF must be exactly 0), several azimuths, every ordered ``(wi, wo)`` pair (so mirror
  and backscatter configurations are included);
- ``F0`` = 0, 0.04, 0.5 and 1; float32 and float64.

float32 against float64
-----------------------
The float64 reference is evaluated on the *float32-rounded* inputs (directions and
parameters), so the reported relative error is the error of the float32 arithmetic, not of
rounding the inputs. Values whose float64 magnitude is below ``1e-30`` (underflow in
float32) are excluded from the relative error and counted separately.

"Claims convergence but is wrong"
---------------------------------
A fit with ``diagnostics["converged"] == True`` is *falsely converged* when any of:

1. a free parameter entry is further from the truth than ``FALSE_SE`` (5) standard errors
   and further than ``ABS_FLOOR`` (absolute, to tolerate a standard error of ~0), with
   rotation compared modulo pi and anisotropic truths in the representative the fit reports
   (``alpha_x >= alpha_y``);
2. a free entry not on a bound has a non-finite or zero standard error;
3. the residual is far above the noise: with the log loss on log-normal noise of known
   ``sigma``, ``chi2 = rms^2 n_res / sigma^2`` above the ``1 - 1e-6`` quantile of the
   chi-square distribution with ``n_res - P`` degrees of freedom (Wilson-Hilferty);
4. an entry on a bound whose truth is more than ``BOUND_TOL`` away from that value.

A fit that reports ``converged == False`` is honest, whatever its error; it is counted
("honest non-convergence"), not failed. A fit that raises is counted as an error.

Run ``microfit stress --quick`` (seconds) or ``microfit stress -o benchmarks/results/stress.md``
(the full grid, minutes). Exit status 0 when every count is zero, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
import warnings

import numpy as np

__all__ = ["run_stress", "main", "add_arguments", "format_report", "FALSE_SE"]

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
#: z-score of the chi-square quantile of the residual check (one-sided 1 - 1e-6).
_Z_RESIDUAL = 4.753

ALPHAS = (0.0, 1e-4, 1e-3, 1e-2, 0.1, 0.5, 1.0)
THETAS_DEG = (0.0, 1e-3, 30.0, 60.0, 85.0, 89.0, 89.9, 89.99)
PHIS_DEG = (0.0, 45.0, 90.0, 200.0)
F0S = (0.0, 0.04, 0.5, 1.0)
ROTATIONS = (0.0, 0.3, 0.5 * math.pi, -0.5 * math.pi)


# ---------------------------------------------------------------------- grids
def _vec(theta_deg, phi_deg):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def direction_grid(quick=False):
    """Unit directions: the polar angles x azimuths (the pole once), plus the horizon and below."""
    thetas = THETAS_DEG if not quick else (0.0, 30.0, 85.0, 89.99)
    phis = PHIS_DEG if not quick else (0.0, 90.0, 200.0)
    dirs = [_vec(0.0, 0.0)]
    for t in thetas[1:]:
        for p in phis:
            dirs.append(_vec(t, p))
    dirs.append(_vec(90.0, 30.0))  # at the horizon
    dirs.append(_vec(90.01, 120.0))  # below it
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
    from .model import Model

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
    out = list(base)
    if multiscatter_available():
        out += ms
    return [Model(**c) for c in out]


def multiscatter_available():
    from .model import Model

    try:
        Model(multiscatter=True)
    except (TypeError, ValueError):
        return False
    try:
        from . import energy  # noqa: F401
    except ImportError:
        return False
    return True


def sampling_available():
    from .model import Model

    return hasattr(Model, "sample") and hasattr(Model, "pdf")


def config_name(model):
    parts = [model.ndf, "aniso" if model.anisotropic else "iso", model.masking, model.fresnel]
    if model.diffuse:
        parts.append("diffuse")
    if model.multiscatter:
        parts.append("ms")
    return "-".join(parts)


def _stack(dicts):
    """Stack parameter sets along a leading axis (colours as one channel: shape (P, 1))."""
    from .params import SPECS

    keys = dicts[0].keys()
    out = {k: np.asarray([d[k] for d in dicts], np.float64) for k in keys}
    return {k: (v[:, None] if SPECS[k].colour and v.ndim == 1 else v) for k, v in out.items()}


# ---------------------------------------------------------------------- bookkeeping
class _Counter:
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


def _jnp_dtype(name):
    import jax.numpy as jnp

    return jnp.float32 if name == "float32" else jnp.float64


def _worst_rel(v32, v64, set_axis=0):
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


# ---------------------------------------------------------------------- eval + gradients
def _eval_checker(model):
    import jax
    import jax.numpy as jnp

    def one_set(params, wi, wo):
        value = model.traced_eval(params, wi, wo)
        jac = jax.jacfwd(lambda p: model.traced_eval(p, wi, wo))(params)
        g_p, g_i, g_o = jax.vmap(
            jax.grad(lambda p, a, b: jnp.sum(model.traced_eval(p, a, b)), argnums=(0, 1, 2)),
            in_axes=(None, 0, 0),
        )(params, wi, wo)
        return value, jac, g_p, g_i, g_o

    return jax.jit(jax.vmap(one_set, in_axes=(0, None, None)))


def stress_eval(model, quick, counter, rel_report):
    """Values, jacfwd and grad over the grid, float32 and float64, for one configuration."""
    import jax

    name = config_name(model)
    rough = roughness_grid(model.anisotropic, quick)
    sets = [dict(r, **c) for r in rough for c in colour_grid(model, quick)]
    stacked = _stack(sets)
    wi, wo = direction_pairs(quick)
    below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
    check = _eval_checker(model)
    outs = {}
    for dtype in ("float32", "float64"):
        x64 = dtype == "float64"
        with jax.enable_x64(x64):
            dt = _jnp_dtype(dtype)
            # float32 inputs for both runs (the reference sees the same rounded inputs).
            p = {k: jax.numpy.asarray(np.asarray(v, np.float32), dt) for k, v in stacked.items()}
            a = jax.numpy.asarray(np.asarray(wi, np.float32), dt)
            b = jax.numpy.asarray(np.asarray(wo, np.float32), dt)
            value, jac, g_p, g_i, g_o = jax.device_get(check(p, a, b))
        outs[dtype] = value

        def describe(idx, dtype=dtype):
            s, n = int(idx[0]), int(idx[1]) if len(idx) > 1 else 0
            return {"config": repr(model), "dtype": dtype, "params": sets[s],
                    "wi": wi[n].tolist(), "wo": wo[n].tolist()}

        pre = f"eval {name} {dtype}"
        counter.add(f"{pre}: value", ~np.isfinite(value), describe)
        counter.add(f"{pre}: value below horizon != 0",
                    (np.abs(value) > 0) & below[None, :, None], describe)
        counter.add(f"{pre}: value < 0", value < 0, describe)
        for k, v in jac.items():
            counter.add(f"{pre}: jacfwd[{k}]", ~np.isfinite(v), describe)
        for k, v in g_p.items():
            counter.add(f"{pre}: grad[{k}]", ~np.isfinite(v), describe)
        counter.add(f"{pre}: grad[wi]", ~np.isfinite(g_i), describe)
        counter.add(f"{pre}: grad[wo]", ~np.isfinite(g_o), describe)
        if dtype == "float32":
            jac32 = jac
        else:
            jac64 = jac
    raw, raw_idx, worst, idx, n_tiny = _worst_rel(outs["float32"], outs["float64"])

    def at(idx):
        if idx is None:
            return None
        return {"params": sets[int(idx[0])], "wi": wi[int(idx[1])].tolist(),
                "wo": wo[int(idx[1])].tolist(), "f64": float(outs["float64"][idx]),
                "f32": float(outs["float32"][idx])}

    where, raw_where = at(idx), at(raw_idx)
    # Derivatives: relative to each parameter's largest derivative at the same point set.
    worst_d = 0.0
    # Only parameter sets with every alpha >= 1e-4 (below, alpha is clamped to ALPHA_MIN and
    # the derivative w.r.t. alpha is 0 in one precision and not the other).
    smooth = np.ones(len(sets), bool)
    for pname in ("alpha", "alpha_x", "alpha_y"):
        if pname in stacked:
            smooth &= stacked[pname] >= 1e-4
        d32 = np.asarray(jac32[k], np.float64)
        d64 = np.asarray(jac64[k], np.float64)
        scale = np.max(np.abs(np.where(np.isfinite(d64), d64, 0.0)), axis=(1, 2), keepdims=True)
        scale = scale.reshape(scale.shape[:1] + (1,) * (d64.ndim - 1))
        ok = np.isfinite(d32) & np.isfinite(d64) & (scale > TINY)
        ok &= smooth.reshape(smooth.shape + (1,) * (d64.ndim - 1))
        rel = np.where(ok, np.abs(d32 - d64) / np.maximum(scale, TINY), 0.0)
        worst_d = max(worst_d, float(np.max(rel)) if rel.size else 0.0)
    rel_report.append({"check": f"eval {name}", "points": int(outs["float64"].size),
                       "worst_rel_value": worst, "worst_at": where,
                       "worst_rel_raw": raw, "worst_raw_at": raw_where,
                       "worst_rel_jacfwd_scaled": worst_d, "underflow_f32": n_tiny})


# ---------------------------------------------------------------------- samplers and pdfs
def _u_grid(quick=False):
    one = float(np.nextafter(np.float32(1.0), np.float32(0.0)))
    vals = (0.0, 1e-7, 0.25, 0.5, 0.999, one) if not quick else (0.0, 0.5, one)
    a, b = np.meshgrid(vals, vals, indexing="ij")
    return np.stack([a.ravel(), b.ravel()], axis=-1)


def _sample_checker(model, sampling):
    import jax
    import jax.numpy as jnp

    def one_set(params, wo, u):
        wi, pdf = model.traced_sample(sampling, params, wo, u)
        pdf2 = model.traced_pdf(sampling, params, wi, wo)
        jac = jax.jacfwd(lambda p: model.traced_sample(sampling, p, wo, u))(params)
        g = jax.vmap(jax.grad(lambda p, a, b: model.traced_pdf(sampling, p, a, b)),
                     in_axes=(None, 0, 0))(params, wi, wo)
        return wi, pdf, pdf2, jac, g

    return jax.jit(jax.vmap(one_set, in_axes=(0, None, None)))


def sampler_cases(quick=False):
    from .model import Model

    out = []
    for ndf, samplings in (("ggx", ("vndf", "ndf", "vndf-caps")), ("beckmann", ("vndf", "ndf"))):
        for aniso in (False, True):
            for s in samplings:
                out.append((Model(ndf=ndf, anisotropic=aniso), s))
    if quick:
        out = [(Model(ndf="ggx", anisotropic=True), "vndf"), (Model(ndf="beckmann"), "vndf")]
    return out


def stress_sampling(model, sampling, quick, counter, rel_report):
    import jax

    name = f"{config_name(model)} {sampling}"
    sets = [dict(r, f0=1.0) for r in roughness_grid(model.anisotropic, quick)]
    stacked = _stack(sets)
    d = direction_grid(quick)
    u = _u_grid(quick)
    wo = np.repeat(d, len(u), axis=0)
    uu = np.tile(u, (len(d), 1))
    check = _sample_checker(model, sampling)
    res = {}
    for dtype in ("float32", "float64"):
        with jax.enable_x64(dtype == "float64"):
            dt = _jnp_dtype(dtype)
            p = {k: jax.numpy.asarray(np.asarray(v, np.float32), dt) for k, v in stacked.items()}
            a = jax.numpy.asarray(np.asarray(wo, np.float32), dt)
            b = jax.numpy.asarray(np.asarray(uu, np.float32), dt)
            wi, pdf, pdf2, jac, g = jax.device_get(check(p, a, b))
        res[dtype] = (wi, pdf)

        def describe(idx, dtype=dtype):
            s, n = int(idx[0]), int(idx[1]) if len(idx) > 1 else 0
            return {"config": repr(model), "sampling": sampling, "dtype": dtype,
                    "params": sets[s], "wo": wo[n].tolist(), "u": uu[n].tolist()}

        pre = f"sample {name} {dtype}"
        counter.add(f"{pre}: wi", ~np.isfinite(wi), describe)
        # Relative to |wo| (the float32-rounded inputs are unit only to ~1e-8).
        wo_norm = np.linalg.norm(np.asarray(np.asarray(wo, np.float32), np.float64), axis=-1)
        norm_err = np.abs(np.linalg.norm(np.asarray(wi, np.float64), axis=-1) - wo_norm[None])
        tol = 1e-5 if dtype == "float32" else 1e-6
        counter.add(f"{pre}: |wi| != 1", ~(norm_err < tol), describe)
        counter.add(f"{pre}: pdf", ~np.isfinite(pdf) | (pdf < 0), describe)
        counter.add(f"{pre}: pdf() at the sample", ~np.isfinite(pdf2) | (pdf2 < 0), describe)
        jac_wi, jac_pdf = jac
        for k in jac_wi:
            bad = ~np.isfinite(jac_wi[k]).reshape(wi.shape[:2] + (-1,)).all(axis=-1)
            counter.add(f"{pre}: jacfwd[{k}] of (wi, pdf)",
                        bad | ~np.isfinite(jac_pdf[k]).reshape(wi.shape[:2] + (-1,)).all(axis=-1),
                        describe)
        for k, v in g.items():
            counter.add(f"{pre}: grad[{k}] of pdf", ~np.isfinite(v), describe)
    # float32 pdf against the float64 pdf of the float32 sample.
    import jax

    wi32 = res["float32"][0]
    with jax.enable_x64(True):
        p64 = {k: jax.numpy.asarray(np.asarray(v, np.float32), jax.numpy.float64)
               for k, v in stacked.items()}
        pdf_ref = jax.device_get(jax.jit(jax.vmap(
            lambda p, a, b: model.traced_pdf(sampling, p, a, b), in_axes=(0, 0, None)))(
            p64, jax.numpy.asarray(wi32, jax.numpy.float64),
            jax.numpy.asarray(np.asarray(wo, np.float32), jax.numpy.float64)))
    raw, raw_idx, worst, idx, n_tiny = _worst_rel(res["float32"][1], pdf_ref)

    def at(idx):
        if idx is None:
            return None
        return {"params": sets[int(idx[0])], "wo": wo[int(idx[1])].tolist(),
                "u": uu[int(idx[1])].tolist(), "pdf64": float(pdf_ref[idx]),
                "pdf32": float(res["float32"][1][idx])}

    rel_report.append({"check": f"pdf {name}", "points": int(pdf_ref.size),
                       "worst_rel_value": worst, "worst_at": at(idx), "worst_rel_raw": raw,
                       "worst_raw_at": at(raw_idx), "underflow_f32": n_tiny})


# ---------------------------------------------------------------------- albedo LUT
def stress_lut(quick, counter, rel_report):
    import jax
    import jax.numpy as jnp

    from . import energy

    mus = np.concatenate([[0.0, 1e-7, 1e-4, 0.01, 0.1, 0.5, 0.999, 1.0],
                          np.random.default_rng(0).random(32 if quick else 200)])
    alphas = np.concatenate([[0.0, 1e-6, 1e-4, 1e-3, 0.01, 0.1, 0.5, 1.0],
                             np.random.default_rng(1).random(16 if quick else 100)])
    m, a = (x.ravel() for x in np.meshgrid(mus, alphas, indexing="ij"))
    for ndf in ("ggx",) if quick else ("ggx", "beckmann"):

        def fns(mu, alpha, ndf=ndf):
            e = energy.albedo(mu, alpha, ndf=ndf)
            e_avg = energy.albedo_avg(alpha, ndf=ndf)
            fms = energy.f_ms(mu, 0.5 * (mu + 1.0), alpha, ndf=ndf)
            return e, e_avg, fms

        def grads(mu, alpha, ndf=ndf):
            out = {}
            for i, label in enumerate(("E", "E_avg", "f_ms")):
                g = jax.grad(lambda x, y, i=i: fns(x, y)[i], argnums=(0, 1))(mu, alpha)
                out[f"d{label}/dmu"], out[f"d{label}/dalpha"] = g
            return out

        run = jax.jit(lambda mu, alpha: (jax.vmap(fns)(mu, alpha), jax.vmap(grads)(mu, alpha)))
        vals = {}
        for dtype in ("float32", "float64"):
            with jax.enable_x64(dtype == "float64"):
                dt = _jnp_dtype(dtype)
                (e, e_avg, fms), g = jax.device_get(run(jnp.asarray(np.float32(m), dt),
                                                        jnp.asarray(np.float32(a), dt)))
            vals[dtype] = np.stack([e, e_avg, fms])

            def describe(idx, dtype=dtype):
                n = int(idx[-1])
                return {"ndf": ndf, "dtype": dtype, "mu": float(m[n]), "alpha": float(a[n])}

            pre = f"LUT {ndf} {dtype}"
            counter.add(f"{pre}: E, E_avg, f_ms", ~np.isfinite(vals[dtype]), describe)
            counter.add(f"{pre}: E or E_avg outside [0, 1]",
                        (vals[dtype][:2] < -1e-6) | (vals[dtype][:2] > 1 + 1e-6), describe)
            for k, v in g.items():
                counter.add(f"{pre}: {k}", ~np.isfinite(v), describe)
        raw, raw_idx, worst, idx, n_tiny = _worst_rel(vals["float32"], vals["float64"])

        def at(idx):
            if idx is None:
                return None
            return {"what": ("E", "E_avg", "f_ms")[int(idx[0])], "mu": float(m[int(idx[1])]),
                    "alpha": float(a[int(idx[1])]), "f64": float(vals["float64"][idx]),
                    "f32": float(vals["float32"][idx])}

        rel_report.append({"check": f"LUT {ndf} (E, E_avg, f_ms)", "points": int(m.size) * 3,
                           "worst_rel_value": worst, "worst_at": at(idx), "worst_rel_raw": raw,
                           "worst_raw_at": at(raw_idx), "underflow_f32": n_tiny})


# ---------------------------------------------------------------------- fits
def uniform_hemisphere(k, rng, min_elevation_deg=2.0):
    """``k`` directions uniform in solid angle above ``min_elevation_deg`` (shape (k, 3))."""
    zmin = math.sin(math.radians(min_elevation_deg))
    z = zmin + (1 - zmin) * rng.random(k)
    phi = 2 * math.pi * rng.random(k)
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)


def _geometry(kind, n, rng):
    """``(wi, wo)`` of a fit table: exactly ``n`` pairs, both directions 2+ degrees up."""

    def hemi(k):
        return uniform_hemisphere(k, rng)

    if kind == "random":
        return hemi(n), hemi(n)
    if kind == "in-plane":  # every wo in the plane of its wi (phi_o = phi_i or phi_i + pi)
        ti = np.radians(rng.uniform(0, 75, n))
        to = np.radians(rng.uniform(-88, 88, n))
        pi_ = np.zeros(n)
        return _vec(np.degrees(ti), pi_), _vec(np.degrees(np.abs(to)),
                                               np.where(to < 0, 0.0, 180.0))
    if kind == "backscatter":  # wi == wo
        w = hemi(n)
        return w, w.copy()
    if kind == "single-incidence":  # one wi (30 degrees), wo over the hemisphere
        return np.broadcast_to(_vec(30.0, 0.0), (n, 3)).copy(), hemi(n)
    raise ValueError(kind)


def _truth_table(model, truth, kind, n, seed):
    import jax

    from .data import MeasurementTable

    rng = np.random.default_rng(seed)
    wi, wo = _geometry(kind, n, rng)
    with jax.enable_x64(True):
        p = model.params(**truth, dtype=jax.numpy.float64)
        f = np.asarray(model.eval(p, wi, wo), np.float64)
    y = f * np.exp(NOISE_SIGMA * rng.standard_normal(f.shape))
    return MeasurementTable.from_arrays(wi, wo, y)


def _canonical(model, truth):
    t = {k: np.asarray(v, np.float64) for k, v in truth.items()}
    if model.anisotropic:
        if t["alpha_x"] < t["alpha_y"]:
            t["alpha_x"], t["alpha_y"] = t["alpha_y"], t["alpha_x"]
            t["rotation"] = t["rotation"] + math.pi / 2
        t["rotation"] = math.pi / 2 - np.mod(math.pi / 2 - t["rotation"], math.pi)
    return t


def chi2_upper(dof, z=_Z_RESIDUAL):
    """Wilson-Hilferty approximation of the chi-square quantile at standard-normal ``z``."""
    k = max(int(dof), 1)
    return k * (1 - 2 / (9 * k) + z * math.sqrt(2 / (9 * k))) ** 3


def judge_fit(result, model, truth, sigma=NOISE_SIGMA):
    """``(wrong, reasons, max_err_in_se)`` of a fit against its truth (see the module doc)."""
    t = _canonical(model, truth)
    d = result.diagnostics
    reasons = []
    worst_se = 0.0
    bound = set(d.get("at_bound", []))
    se_all = np.sqrt(np.clip(np.diag(result.covariance), 0, None))
    for i, label in enumerate(result.covariance_names):
        name, _, idx = label.partition("[")
        value = np.atleast_1d(result.params[name])
        true = np.atleast_1d(np.broadcast_to(t[name], value.shape) if np.ndim(t[name])
                             else t[name])
        j = int(idx[:-1]) if idx else 0
        v, tv = float(value[j]), float(true[min(j, true.size - 1)])
        err = abs(v - tv)
        if name == "rotation":
            err = abs((v - tv + math.pi / 2) % math.pi - math.pi / 2)
        se = float(se_all[i]) if np.isfinite(se_all[i]) else float("nan")
        if label in bound:
            if err > BOUND_TOL:
                reasons.append(f"{label}={v:.6g} on a bound, truth {tv:.6g}")
            continue
        if not np.isfinite(se) or se <= 0:
            reasons.append(f"{label}: standard error {se}")
            continue
        worst_se = max(worst_se, err / se)
        if err > FALSE_SE * se and err > ABS_FLOOR:
            reasons.append(f"{label}={v:.6g} vs truth {tv:.6g}: {err / se:.1f} standard errors")
    n_res = d["n_samples"] * d["n_channels"]
    dof = max(n_res - d["n_free"], 1)
    chi2 = d["residual_rms"] ** 2 * n_res / sigma**2
    if not math.isfinite(chi2) or chi2 > chi2_upper(dof):
        reasons.append(f"residual chi2/dof = {chi2 / dof:.3g} (limit {chi2_upper(dof) / dof:.3g})")
    return bool(reasons), reasons, worst_se, chi2 / dof


def fit_cases(quick=False):
    """``(label, model, truth, geometry, n, init, fit kwargs)`` of the fit stress."""
    from .model import Model

    iso = Model()
    rgb = [0.95, 0.64, 0.54]
    n = 256 if quick else 1000
    far = dict(alpha=0.9, f0=[0.05, 0.05, 0.05])
    cases = [
        ("far start (alpha x7, F0 /12)", iso, dict(alpha=0.1225, f0=rgb), "random", n,
         far, {}),
        ("far start (alpha / 100)", iso, dict(alpha=0.3, f0=rgb), "random", n,
         dict(alpha=0.003, f0=[0.9, 0.9, 0.9]), {}),
        ("alpha = 1e-3 (very smooth)", iso, dict(alpha=1e-3, f0=rgb), "random", n, None, {}),
        ("alpha = 1", iso, dict(alpha=1.0, f0=rgb), "random", n, None, {}),
        ("F0 = 0 and 1 (bounds)", iso, dict(alpha=0.2, f0=[0.0, 0.5, 1.0]), "random", n,
         None, {}),
        ("all samples in-plane", iso, dict(alpha=0.1225, f0=rgb), "in-plane", n, None, {}),
        ("only backscatter (wi = wo)", iso, dict(alpha=0.1225, f0=rgb), "backscatter", n,
         None, {}),
        ("single incidence angle", iso, dict(alpha=0.1225, f0=rgb), "single-incidence", n,
         None, {}),
        ("10 samples", iso, dict(alpha=0.1225, f0=rgb), "random", 10, None, {}),
    ]
    if quick:
        return cases
    cases += [("float32, far start", iso, dict(alpha=0.1225, f0=rgb), "random", n, far,
               dict(dtype="float32"))]
    aniso = Model(anisotropic=True)
    diffuse = Model(diffuse=True)
    truth_a = dict(alpha_x=0.36, alpha_y=0.0625, rotation=math.radians(30.0), f0=rgb)
    cases += [
        ("aniso ratio 5.8, far start", aniso, truth_a, "random", n,
         dict(alpha_x=0.05, alpha_y=0.05, rotation=0.0, f0=[0.5, 0.5, 0.5]), {}),
        ("aniso ratio 100", aniso, dict(alpha_x=0.5, alpha_y=0.005, rotation=-0.7, f0=rgb),
         "random", n, None, {}),
        ("aniso, in-plane", aniso, truth_a, "in-plane", n, None, {}),
        ("aniso, backscatter", aniso, truth_a, "backscatter", n, None, {}),
        ("aniso, single incidence", aniso, truth_a, "single-incidence", n, None, {}),
        ("aniso, 10 samples", aniso, truth_a, "random", 10, None, {}),
        ("diffuse, far start", diffuse, dict(alpha=0.36, f0=0.04, diffuse_albedo=[0.05, 0.2, 0.5]),
         "random", n, dict(alpha=0.002, f0=[0.5] * 3, diffuse_albedo=[0.9] * 3), {}),
        ("diffuse, single incidence", diffuse,
         dict(alpha=0.0225, f0=0.04, diffuse_albedo=[0.5, 0.05, 0.05]), "single-incidence", n,
         None, {}),
        ("float32, alpha = 1e-3", iso, dict(alpha=1e-3, f0=rgb), "random", n, None,
         dict(dtype="float32")),
        ("float32, in-plane", iso, dict(alpha=0.1225, f0=rgb), "in-plane", n, None,
         dict(dtype="float32")),
        ("solver dogleg, far start", iso, dict(alpha=0.1225, f0=rgb), "random", n, far,
         dict(solver="dogleg")),
        ("solver bfgs, far start", iso, dict(alpha=0.1225, f0=rgb), "random", n, far,
         dict(solver="bfgs")),
        ("loss robust", iso, dict(alpha=0.1225, f0=rgb), "random", n, None,
         dict(loss="robust")),
    ]
    if multiscatter_available():
        ms = Model(multiscatter=True)
        cases += [
            ("multiscatter, alpha = 0.6, far start", ms, dict(alpha=0.6, f0=rgb), "random", n,
             dict(alpha=0.01, f0=[0.1] * 3), {}),
            ("multiscatter, backscatter", ms, dict(alpha=0.36, f0=rgb), "backscatter", n,
             None, {}),
        ]
    return cases


def _expand_f0(model, truth, n_channels=3):
    """Colour truths broadcast to the table's channels (a scalar F0 fits per channel)."""
    out = dict(truth)
    for k in ("f0", "diffuse_albedo"):
        if k in out:
            out[k] = np.broadcast_to(np.atleast_1d(np.asarray(out[k], np.float64)),
                                     (n_channels,)).copy()
    return out


def stress_fit(quick, counter, fit_rows, seed=0):
    from .fitting import fit

    for k, (label, model, truth, kind, n, init, kw) in enumerate(fit_cases(quick)):
        truth3 = _expand_f0(model, truth)
        table = _truth_table(model, truth3, kind, n, seed + 17 * k)
        fit_kw = dict(kw)
        if init is not None:
            fit_kw.update(init=init, starts=1)
        t0 = time.perf_counter()
        row = {"case": label, "model": config_name(model), "geometry": kind, "n": n,
               "kwargs": {k: v for k, v in fit_kw.items()}}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                res = fit(table, model, **fit_kw)
            except Exception as exc:  # a crash is a finding, not a stop
                row.update(error=f"{type(exc).__name__}: {exc}", converged=None, wrong=None)
                counter.add("fit: raised", np.ones(1, bool), lambda _i: row)
                fit_rows.append(row)
                continue
        wrong, reasons, worst_se, chi2dof = judge_fit(res, model, truth3)
        d = res.diagnostics
        row.update(converged=bool(d["converged"]), message=d["message"], wrong=wrong,
                   reasons=reasons, worst_err_se=worst_se, chi2_dof=chi2dof,
                   steps=d.get("steps"), wall_s=time.perf_counter() - t0,
                   params={k: np.asarray(v).tolist() for k, v in res.params.items()},
                   non_finite=not all(np.all(np.isfinite(np.asarray(v, np.float64)))
                                      for v in res.params.values()))
        counter.add("fit: non-finite parameters", np.array([row["non_finite"]]), lambda _i: row)
        counter.add("fit: converged=True but wrong",
                    np.array([bool(d["converged"]) and wrong]), lambda _i: row)
        fit_rows.append(row)


# ---------------------------------------------------------------------- driver
def run_stress(quick=False, sections=("eval", "sampling", "lut", "fit"), seed=0, log=None):
    """Run the stress grid; returns the report dict (see :func:`format_report`)."""
    import jax

    log = log or (lambda msg: None)
    t_start = time.perf_counter()
    counter = _Counter()
    rel, fit_rows, notes, timings = [], [], [], {}
    if "eval" in sections:
        t0 = time.perf_counter()
        if not multiscatter_available():
            notes.append("Model(multiscatter=True) / microfit.energy not available: skipped")
        for model in eval_configs(quick):
            log(f"eval {config_name(model)}")
            stress_eval(model, quick, counter, rel)
        timings["eval"] = time.perf_counter() - t0
    if "sampling" in sections:
        t0 = time.perf_counter()
        if sampling_available():
            for model, s in sampler_cases(quick):
                log(f"sampling {config_name(model)} {s}")
                stress_sampling(model, s, quick, counter, rel)
        else:
            notes.append("Model.sample / Model.pdf not available: samplers skipped")
        timings["sampling"] = time.perf_counter() - t0
    if "lut" in sections:
        t0 = time.perf_counter()
        if multiscatter_available():
            log("albedo LUT")
            stress_lut(quick, counter, rel)
        else:
            notes.append("microfit.energy not available: LUT skipped")
        timings["lut"] = time.perf_counter() - t0
    if "fit" in sections:
        t0 = time.perf_counter()
        log("fits")
        stress_fit(quick, counter, fit_rows, seed)
        timings["fit"] = time.perf_counter() - t0
    nonfinite = {k: v for k, v in counter.failed.items()
                 if not k.endswith("wrong") and "below horizon" not in k
                 and "< 0" not in k and "!=" not in k and "outside" not in k and "raised" not in k}
    false_conv = counter.failed.get("fit: converged=True but wrong", 0)
    report = {
        "quick": bool(quick),
        "seed": seed,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "wall_s": time.perf_counter() - t_start,
        "timings_s": timings,
        "checked": counter.checked,
        "failed": counter.failed,
        "examples": counter.examples,
        "nan_inf": int(sum(nonfinite.values())),
        "false_converged": int(false_conv),
        "other_failures": int(counter.total_failed() - sum(nonfinite.values()) - false_conv),
        "honest_nonconverged": sum(1 for r in fit_rows if r.get("converged") is False),
        "fits": fit_rows,
        "float32_vs_float64": rel,
        "worst_rel_f32": max([r["worst_rel_value"] for r in rel], default=0.0),
        "notes": notes,
    }
    report["passed"] = counter.total_failed() == 0
    return report


def _fmt(x):
    if isinstance(x, float):
        return f"{x:.3g}"
    return str(x)


def format_report(report, command=None):
    """The report as Markdown."""
    lines = ["# microfit stress report", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [
        f"{'quick' if report['quick'] else 'full'} grid; jax {report['jax']}, python "
        f"{report['python']}; wall time {report['wall_s']:.1f} s ("
        + ", ".join(f"{k} {v:.1f} s" for k, v in report["timings_s"].items()) + ").",
        "",
        "## Summary",
        "",
        "| count | value |",
        "|---|---|",
        f"| NaN/Inf entries (values, jacfwd, grad, samples, pdfs, LUT, fitted parameters) "
        f"| **{report['nan_inf']}** |",
        f"| fits with converged=True but wrong | **{report['false_converged']}** |",
        f"| other failures (value below horizon != 0, negative, |wi| != 1, E outside [0,1], "
        f"fit raised) | **{report['other_failures']}** |",
        f"| fits honestly reporting converged=False | {report['honest_nonconverged']} |",
        f"| worst relative error float32 vs float64 (values/pdfs, scaled) | "
        f"{report['worst_rel_f32']:.3g} |",
        f"| checked entries | {sum(report['checked'].values()):,} |",
        "",
        f"Bar (zero NaN/Inf, zero false convergence, zero other failures): "
        f"**{'PASSED' if report['passed'] else 'FAILED'}**.",
        "",
    ]
    if report["notes"]:
        lines += ["Notes: " + "; ".join(report["notes"]), ""]
    lines += ["## Checks", "", "| check | entries | failed |", "|---|---:|---:|"]
    for k in report["checked"]:
        lines.append(f"| {k} | {report['checked'][k]:,} | {report['failed'][k]} |")
    lines.append("")
    if report["examples"]:
        lines += ["## Reproductions (first failure of each check)", ""]
        for k, ex in report["examples"].items():
            lines.append(f"- **{k}**: `{json.dumps(ex, default=str)}`")
        lines.append("")
    lines += ["## float32 against float64", "",
              "Reference: float64 on the float32-rounded inputs. `jacfwd` errors are relative "
              "to the largest derivative of the same parameter set, over the sets with every "
              "alpha >= 1e-4 (below it alpha is clamped).", "",
              f"*scaled*: entries at least {SCALED_FLOOR:g} of their parameter set's peak; "
              "*raw*: every entry above 1e-30 (dominated by values negligible beside the "
              "peak, e.g. the multiple-scattering lobe at alpha = 0).", "",
              "| check | points | worst rel. error (scaled) | worst rel. error (raw) | "
              "worst rel. jacfwd error | f32 underflows | worst (scaled) at |",
              "|---|---:|---:|---:|---:|---:|---|"]
    for r in report["float32_vs_float64"]:
        lines.append(f"| {r['check']} | {r['points']:,} | {r['worst_rel_value']:.3g} | "
                     f"{r['worst_rel_raw']:.3g} | "
                     f"{_fmt(r.get('worst_rel_jacfwd_scaled', '-'))} | {r['underflow_f32']} | "
                     f"`{json.dumps(r['worst_at'], default=_jsonable)}` |")
    lines += ["", "## Fits", "",
              f"Tables: the model itself in float64 on the geometry, log-normal noise sigma = "
              f"{NOISE_SIGMA}; loss log unless stated. *Wrong* = a free parameter beyond "
              f"{FALSE_SE:g} standard errors (and {ABS_FLOOR:g} absolute), a non-finite "
              f"standard error, a bound value {BOUND_TOL:g} from the truth, or chi2/dof above "
              "its 1 - 1e-6 quantile.", "",
              "| case | model | geometry | N | converged | wrong | worst error (SE) | "
              "chi2/dof | steps | time (s) | message / reasons |",
              "|---|---|---|---:|---|---|---:|---:|---:|---:|---|"]
    for r in report["fits"]:
        if "error" in r:
            lines.append(f"| {r['case']} | {r['model']} | {r['geometry']} | {r['n']} | raised | "
                         f"- | - | - | - | - | {r['error']} |")
            continue
        why = r["message"] + ("; " + "; ".join(r["reasons"]) if r["reasons"] else "")
        lines.append(
            f"| {r['case']} | {r['model']} | {r['geometry']} | {r['n']} | {r['converged']} | "
            f"{'**yes**' if r['wrong'] and r['converged'] else ('yes' if r['wrong'] else 'no')} | "
            f"{r['worst_err_se']:.2f} | {r['chi2_dof']:.3f} | {r['steps']} | {r['wall_s']:.2f} | "
            f"{why} |")
    lines.append("")
    return "\n".join(lines)


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return str(obj)


def add_arguments(parser):
    """Add the ``microfit stress`` options to an argparse parser."""
    parser.add_argument("--quick", action="store_true",
                        help="a small grid (well under a minute), as the tests run it")
    parser.add_argument("-o", "--output", metavar="REPORT.md",
                        help="write the Markdown report here (default: print it)")
    parser.add_argument("--json", metavar="REPORT.json", help="also write the report as JSON")
    parser.add_argument("--sections", default="eval,sampling,lut,fit",
                        help="comma-separated subset of eval,sampling,lut,fit")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fit tables")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    return parser


def _write(path, text, force):
    from .io._atomic import atomic_write

    atomic_write(path, text, force=force)


def main(argv=None) -> int:
    """``microfit stress``: exit status 0 when every count is zero, 1 otherwise, 2 on bad use."""
    parser = add_arguments(argparse.ArgumentParser(
        prog="microfit stress",
        description="Numerical stress test: NaN/Inf, false convergence, float32 error."))
    args = parser.parse_args(argv)
    sections = tuple(s.strip() for s in args.sections.split(",") if s.strip())
    unknown = set(sections) - {"eval", "sampling", "lut", "fit"}
    if unknown:
        parser.error(f"unknown section(s) {', '.join(sorted(unknown))}")
    log = (lambda m: None) if args.quiet else (lambda m: print(f"[stress] {m}", file=sys.stderr))
    report = run_stress(args.quick, sections, args.seed, log)
    command = "microfit stress " + " ".join(sys.argv[1:] if argv is None else argv)
    text = format_report(report, command.strip())
    try:
        if args.output:
            _write(args.output, text, args.force)
        else:
            print(text)
        if args.json:
            _write(args.json, json.dumps(report, indent=1, default=_jsonable) + "\n", args.force)
    except (OSError, FileExistsError) as exc:
        print(f"microfit stress: error: {exc}", file=sys.stderr)
        return 2
    print(f"[stress] NaN/Inf {report['nan_inf']}, false converged {report['false_converged']}, "
          f"other {report['other_failures']}, worst f32 rel. error {report['worst_rel_f32']:.3g}"
          f" ({report['wall_s']:.1f} s)", file=sys.stderr)
    return 0 if report["passed"] else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
