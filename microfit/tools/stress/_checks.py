"""The stress checks of values, derivatives, samplers and the albedo table (see the package)."""

from __future__ import annotations

import functools

import numpy as np

from ._grid import (TINY, colour_grid, config_name, direction_grid, direction_pairs, jnp_dtype,
                    roughness_grid, stack_params, worst_rel)

__all__ = ["stress_eval", "stress_sampling", "stress_lut"]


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
    stacked = stack_params(sets)
    wi, wo = direction_pairs(quick)
    below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
    check = _eval_checker(model)
    outs = {}
    for dtype in ("float32", "float64"):
        x64 = dtype == "float64"
        with jax.enable_x64(x64):
            dt = jnp_dtype(dtype)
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
    raw, raw_idx, worst, idx, n_tiny = worst_rel(outs["float32"], outs["float64"])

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


def stress_sampling(model, sampling, quick, counter, rel_report):
    import jax

    name = f"{config_name(model)} {sampling}"
    sets = [dict(r, f0=1.0) for r in roughness_grid(model.anisotropic, quick)]
    stacked = stack_params(sets)
    d = direction_grid(quick)
    u = _u_grid(quick)
    wo = np.repeat(d, len(u), axis=0)
    uu = np.tile(u, (len(d), 1))
    check = _sample_checker(model, sampling)
    res = {}
    for dtype in ("float32", "float64"):
        with jax.enable_x64(dtype == "float64"):
            dt = jnp_dtype(dtype)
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
    raw, raw_idx, worst, idx, n_tiny = worst_rel(res["float32"][1], pdf_ref)

    def at(idx):
        if idx is None:
            return None
        return {"params": sets[int(idx[0])], "wo": wo[int(idx[1])].tolist(),
                "u": uu[int(idx[1])].tolist(), "pdf64": float(pdf_ref[idx]),
                "pdf32": float(res["float32"][1][idx])}

    rel_report.append({"check": f"pdf {name}", "points": int(pdf_ref.size),
                       "worst_rel_value": worst, "worst_at": at(idx), "worst_rel_raw": raw,
                       "worst_raw_at": at(raw_idx), "underflow_f32": n_tiny})


@functools.lru_cache(maxsize=None)
def _lut_program(ndf):
    """``(mu, alpha) -> ((E, E_avg, f_ms), their gradients)``, vmapped and jitted: one object
    per NDF, so a second run of the section (a test's) reuses its compiled programs."""
    import jax

    from microfit import energy

    def fns(mu, alpha):
        e = energy.albedo(mu, alpha, ndf=ndf)
        e_avg = energy.albedo_avg(alpha, ndf=ndf)
        fms = energy.f_ms(mu, 0.5 * (mu + 1.0), alpha, ndf=ndf)
        return e, e_avg, fms

    def grads(mu, alpha):
        out = {}
        for i, label in enumerate(("E", "E_avg", "f_ms")):
            g = jax.grad(lambda x, y, i=i: fns(x, y)[i], argnums=(0, 1))(mu, alpha)
            out[f"d{label}/dmu"], out[f"d{label}/dalpha"] = g
        return out

    return jax.jit(lambda mu, alpha: (jax.vmap(fns)(mu, alpha), jax.vmap(grads)(mu, alpha)))


def stress_lut(quick, counter, rel_report):
    import jax
    import jax.numpy as jnp

    mus = np.concatenate([[0.0, 1e-7, 1e-4, 0.01, 0.1, 0.5, 0.999, 1.0],
                          np.random.default_rng(0).random(32 if quick else 200)])
    alphas = np.concatenate([[0.0, 1e-6, 1e-4, 1e-3, 0.01, 0.1, 0.5, 1.0],
                             np.random.default_rng(1).random(16 if quick else 100)])
    m, a = (x.ravel() for x in np.meshgrid(mus, alphas, indexing="ij"))
    for ndf in ("ggx",) if quick else ("ggx", "beckmann"):
        run = _lut_program(ndf)
        vals = {}
        for dtype in ("float32", "float64"):
            with jax.enable_x64(dtype == "float64"):
                dt = jnp_dtype(dtype)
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
        raw, raw_idx, worst, idx, n_tiny = worst_rel(vals["float32"], vals["float64"])

        def at(idx):
            if idx is None:
                return None
            return {"what": ("E", "E_avg", "f_ms")[int(idx[0])], "mu": float(m[int(idx[1])]),
                    "alpha": float(a[int(idx[1])]), "f64": float(vals["float64"][idx]),
                    "f32": float(vals["float32"][idx])}

        rel_report.append({"check": f"LUT {ndf} (E, E_avg, f_ms)", "points": int(m.size) * 3,
                           "worst_rel_value": worst, "worst_at": at(idx), "worst_rel_raw": raw,
                           "worst_raw_at": at(raw_idx), "underflow_f32": n_tiny})
